"""A route class for the hot planning endpoints: FastAPI calls them without resolving their
parameters and dependencies per request."""

from __future__ import annotations

import inspect
from collections.abc import Callable, Coroutine
from typing import Any

from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import Response
from starlette.types import ASGIApp, Receive, Scope, Send

from service.auth import MATCHED_KEY, principal_of, required_role
from service.fastapi_internals import HandlerRoute, Signature
from service.routes.common import runtime, tenant_runtime, writable_runtime

#: The runtime dependencies a direct endpoint may declare (one of them).
RUNTIME_DEPENDENCIES = (runtime, writable_runtime)


class DirectRoute(HandlerRoute):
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

    def make_handler(self, resolved: Signature
                     ) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        if self.dependencies:
            raise TypeError(f"{self.path}: a direct route cannot have route dependencies")
        call = _direct_call(self.endpoint.__name__, resolved)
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


def _direct_call(name: str, resolved: Signature) -> Callable[[Request], dict[str, Any]]:
    """The function giving an endpoint's keyword arguments for a request, read off the
    signature as FastAPI resolved it (TypeError for an endpoint a direct route cannot
    call). The runtime's role is the one :class:`service.auth.AuthGate` finds."""
    for other in resolved.others:
        raise TypeError(f"{name}: parameter {other!r} cannot be given by a direct "
                        "route (only path parameters, the Request and a runtime)")
    paths = [param for param, _ in resolved.path_params]
    for param, annotation in resolved.path_params:
        if annotation is not str:
            raise TypeError(f"{name}: path parameter {param!r} of a direct route must "
                            "be a str")
    for sub_name, call, _ in resolved.dependencies:
        if call not in RUNTIME_DEPENDENCIES:
            raise TypeError(f"{name}: parameter {sub_name!r} cannot be given by a direct "
                            "route (only path parameters, the Request and a runtime)")
    if len(resolved.dependencies) > 1:
        raise TypeError(f"{name}: a direct route takes one runtime")
    if not resolved.dependencies:
        raise TypeError(f"{name}: a direct route needs a runtime dependency")
    runtime_name, _, runtime_dependant = resolved.dependencies[0]
    role = required_role(runtime_dependant)
    request_name = resolved.request_name

    def arguments(request: Request) -> dict[str, Any]:
        path_params = request.path_params
        kwargs = {key: path_params[key] for key in paths}
        kwargs[runtime_name] = tenant_runtime(request, principal_of(request, role))
        if request_name is not None:
            kwargs[request_name] = request
        return kwargs

    return arguments
