"""A route class for the hot planning endpoints: FastAPI calls them without resolving their
parameters and dependencies per request."""

from __future__ import annotations

import inspect
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import Response
from starlette.types import ASGIApp, Receive, Scope, Send

from service.auth import MATCHED_KEY, principal_of, required_role
from service.routes.common import runtime, tenant_runtime, writable_runtime

#: The runtime dependencies a direct endpoint may declare (one of them).
RUNTIME_DEPENDENCIES = (runtime, writable_runtime)

#: What FastAPI could give an endpoint and a direct route does not (Dependant attributes).
_UNSUPPORTED = ("query_params", "header_params", "cookie_params", "body_params")
_UNSUPPORTED_NAMES = ("websocket_param_name", "http_connection_param_name",
                      "response_param_name", "background_tasks_param_name",
                      "security_scopes_param_name")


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
        call = _direct_call(self.endpoint.__name__, self.dependant)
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

        self.direct_handler = handler  # what FastLane calls
        return handler


class FastLane:
    """The front of the app's router: a request that :class:`service.auth.AuthGate` matched
    to a :class:`DirectRoute` goes straight to that route's handler, with the scope the
    router would have given it; any other request takes the router's own walk.

    FastAPI's router matches a request twice through each included router it tries (once
    to find the router, once inside it) and wraps the endpoint in exit stacks that a direct
    route never fills: 40-90 us of a warm plan's 1 ms in-process, measured against the
    router's walk on the same app. The gate has matched the route already, as the router
    would (the first full match), so nothing is matched twice. Errors still reach the
    app's exception handlers, which wrap the router. A direct route included with
    dependencies of the including router's is refused (TypeError) rather than answered
    without them, as route dependencies are when the route is made."""

    def __init__(self, app: ASGIApp, router: Any) -> None:
        self.app, self.router = app, router

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        matched = scope.get(MATCHED_KEY)
        handler = None if matched is None else getattr(matched.route, "direct_handler", None)
        if handler is None:  # (the gate matches HTTP requests only)
            return await self.app(scope, receive, send)
        route = matched.route
        if not matched.own_dependencies_only:
            raise TypeError(f"{route.path}: a direct route cannot be included with "
                            "dependencies (it would answer without them)")
        scope.setdefault("router", self.router)
        scope["endpoint"] = route.endpoint
        scope["path_params"] = {**scope.get("path_params", {}), **matched.path_params}
        scope["route"] = route
        response = await handler(Request(scope, receive, send))
        await response(scope, receive, send)


def _direct_call(name: str, dependant: Dependant) -> Callable[[Request], dict[str, Any]]:
    """The function giving an endpoint's keyword arguments for a request, read off the
    signature as FastAPI resolved it (TypeError for an endpoint a direct route cannot
    call). The runtime's role is the one :class:`service.auth.AuthGate` finds."""
    for kind in _UNSUPPORTED:
        for field in getattr(dependant, kind):
            raise TypeError(f"{name}: parameter {field.name!r} cannot be given by a direct "
                            "route (only path parameters, the Request and a runtime)")
    for kind in _UNSUPPORTED_NAMES:
        if getattr(dependant, kind) is not None:
            raise TypeError(f"{name}: parameter {getattr(dependant, kind)!r} cannot be given "
                            "by a direct route (only path parameters, the Request and a "
                            "runtime)")
    paths = [field.name for field in dependant.path_params]
    for field in dependant.path_params:
        if field.field_info.annotation is not str:
            raise TypeError(f"{name}: path parameter {field.name!r} of a direct route must "
                            "be a str")
    for sub in dependant.dependencies:
        if sub.call not in RUNTIME_DEPENDENCIES:
            raise TypeError(f"{name}: parameter {sub.name!r} cannot be given by a direct "
                            "route (only path parameters, the Request and a runtime)")
    if len(dependant.dependencies) > 1:
        raise TypeError(f"{name}: a direct route takes one runtime")
    if not dependant.dependencies:
        raise TypeError(f"{name}: a direct route needs a runtime dependency")
    runtime_name = dependant.dependencies[0].name
    role = required_role(dependant.dependencies[0])
    request_name = dependant.request_param_name

    def arguments(request: Request) -> dict[str, Any]:
        path_params = request.path_params
        kwargs = {key: path_params[key] for key in paths}
        kwargs[runtime_name] = tenant_runtime(request, principal_of(request, role))
        if request_name is not None:
            kwargs[request_name] = request
        return kwargs

    return arguments
