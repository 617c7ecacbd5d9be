"""A route class for the hot planning endpoints: FastAPI calls them without resolving their
parameters and dependencies per request."""

from __future__ import annotations

import inspect
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import params
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import Response

from service.auth import Role, principal_of
from service.routes.common import runtime, writable_runtime

#: The runtime dependencies a direct endpoint may declare, and the role each needs.
RUNTIME_ROLES: dict[Callable[..., Any], Role] = {runtime: Role.read,
                                                 writable_runtime: Role.read_write}


class DirectRoute(APIRoute):
    """An APIRoute whose endpoint is called with its path parameters, the request and the
    tenant's runtime, without FastAPI resolving its signature on every request.

    That resolution (parameters, the runtime -> key -> bearer dependency chain, their
    cache) cost a warm plan about 0.3 ms of its 2.1 ms, measured in-process against the
    same handler on a bare Starlette route; this route does the same work in a few
    microseconds. The endpoint's signature still says
    everything FastAPI derives from it: the spec (path parameters, the bearer key of the
    runtime dependency) and the role :class:`service.auth.AuthGate` checks. So a direct
    endpoint may take only path parameters (strings), the Request, and one runtime
    dependency (:func:`runtime` or :func:`writable_runtime`); it reads anything else (its
    body, a query parameter) from the request itself, documents it in ``openapi_extra``,
    and answers a Response. Anything else in the signature is refused when the route is
    made, rather than silently left unresolved."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        if self.dependencies:
            raise TypeError(f"{self.path}: a direct route cannot have route dependencies")
        path_names = {field.name for field in self.dependant.path_params}
        call = _direct_call(self.endpoint, path_names)
        endpoint = self.endpoint
        blocking = not inspect.iscoroutinefunction(endpoint)

        async def handler(request: Request) -> Response:
            kwargs = call(request)
            if blocking:
                response = await run_in_threadpool(endpoint, **kwargs)
            else:
                response = await endpoint(**kwargs)
            if not isinstance(response, Response):  # FastAPI would have serialised it
                raise TypeError(f"{endpoint.__name__} answered {type(response).__name__}, "
                                "not a Response: a direct route does not serialise answers")
            return response

        return handler


def _direct_call(endpoint: Callable[..., Any],
                 path_names: set[str]) -> Callable[[Request], dict[str, Any]]:
    """The function giving an endpoint's keyword arguments for a request (TypeError for an
    endpoint a direct route cannot call)."""
    paths: list[str] = []
    request_name: str | None = None
    runtime_name: str | None = None
    role: Role | None = None
    for name, parameter in inspect.signature(endpoint).parameters.items():
        default = parameter.default
        if name in path_names:
            if parameter.annotation not in (str, "str"):
                raise TypeError(f"{endpoint.__name__}: path parameter {name!r} of a direct "
                                "route must be a str")
            paths.append(name)
        elif isinstance(default, params.Depends) and default.dependency in RUNTIME_ROLES:
            if runtime_name is not None:
                raise TypeError(f"{endpoint.__name__}: a direct route takes one runtime")
            runtime_name, role = name, RUNTIME_ROLES[default.dependency]
        elif parameter.annotation in (Request, "Request"):
            request_name = name
        else:
            raise TypeError(f"{endpoint.__name__}: parameter {name!r} cannot be given by a "
                            "direct route (only path parameters, the Request and a runtime)")
    if runtime_name is None:
        raise TypeError(f"{endpoint.__name__}: a direct route needs a runtime dependency")

    def arguments(request: Request) -> dict[str, Any]:
        path_params = request.path_params
        kwargs = {name: path_params[name] for name in paths}
        kwargs[runtime_name] = request.app.state.runtime.view(
            principal_of(request, role).tenant)
        if request_name is not None:
            kwargs[request_name] = request
        return kwargs

    return arguments
