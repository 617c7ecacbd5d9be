"""Everything the service takes from FastAPI beyond its documented API, in one place.

The key gate (:class:`service.auth.AuthGate`) finds a request's route as FastAPI's router
would, the direct routes (:mod:`service.routes.direct`) call their endpoints without
FastAPI resolving their signatures, and the router gets a front that skips its walk. For
that they read FastAPI's route contexts (``fastapi.routing.iter_route_contexts``, first in
0.138; included routers are no longer flattened into the app's routes), its resolved
signatures (``fastapi.dependencies.models.Dependant``), the ``get_route_handler`` hook of
``APIRoute``, and the router's ``middleware_stack``; the app itself is made with
``FastAPI(telemetry=...)`` (first in 0.142). None of that is promised between releases, so
it is read here and nowhere else (``tests/test_architecture.py`` keeps it so), and the
versions it is known to work with are named: :data:`FASTAPI_VERSIONS`, the bound
``pyproject.toml`` declares, tested at both ends (``make test`` on the pinned version,
``make test-lowest`` on the lowest). A FastAPI outside it needs this module checked, and
the bound moved, first.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine, Iterator
from typing import Any, NamedTuple

from fastapi import FastAPI
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute, iter_route_contexts
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import BaseRoute, Match, Mount
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Scope

#: The FastAPI releases this module is known to work with (a pip requirement specifier):
#: the lowest is ``make test-lowest``'s, the highest ``constraints.txt``'s.
FASTAPI_VERSIONS = ">=0.142,<0.169"

__all__ = ["FASTAPI_VERSIONS", "STATIC_FILE_METHODS", "HandlerRoute", "RouteInfo", "Signature",
           "dependency_calls", "install_router_front", "match", "methods_on_path",
           "openapi_extras", "route_list", "router_front", "set_router_front", "signature"]


#: The methods starlette's StaticFiles answers.
STATIC_FILE_METHODS = frozenset({"GET", "HEAD"})


class RouteInfo(NamedTuple):
    """One route as the router sees it (an included router's routes with their prefix and
    the including router's dependencies). ``methods`` is None for a mount whose app's
    methods are not known (it names its own in its 405s). ``context`` is FastAPI's own object, to hand back to
    :func:`match`; ``resolved`` is to hand to :func:`dependency_calls`."""

    path: str
    methods: frozenset[str] | None
    route: BaseRoute
    resolved: Dependant | None  # the endpoint's resolved signature (None: not an APIRoute)
    own_dependencies_only: bool
    context: Any


def route_list(routes: FastAPI | list) -> list[RouteInfo]:
    """The routes a request is matched against, in the router's order (an app's, or a
    list such as ``app.router.routes``). A mount of static files takes GET and HEAD
    (starlette names them in its 405 only from 1.x on)."""
    if isinstance(routes, FastAPI):
        routes = routes.router.routes
    out = []
    for context in iter_route_contexts(routes):
        route = context.original_route
        methods = getattr(context, "methods", None)
        if isinstance(route, Mount) and isinstance(route.app, StaticFiles):
            methods = STATIC_FILE_METHODS
        dependant = None
        if isinstance(route, APIRoute):
            dependant = getattr(context, "dependant", None) or route.dependant
        own = list(getattr(context, "dependencies", None) or []) == list(
            getattr(route, "dependencies", None) or [])
        out.append(RouteInfo(context.path or getattr(route, "path", ""),
                             None if methods is None else frozenset(methods), route,
                             dependant, own, context))
    return out


def match(info: RouteInfo, scope: Scope) -> tuple[Match, dict[str, Any]]:
    """How the router matches ``scope`` to this route: (FULL, PARTIAL: the path but not the
    method, or NONE; the child scope, with ``path_params``)."""
    return info.context.matches(scope)


def methods_on_path(routes: list[RouteInfo], scope: Scope) -> set[str]:
    """Every method the routes whose path matches ``scope`` take (mounts of unknown apps
    left out: they name their own)."""
    allowed: set[str] = set()
    for info in routes:
        if info.methods is not None and match(info, scope)[0] is not Match.NONE:
            allowed |= info.methods
    return allowed


def dependency_calls(dependant: Dependant) -> Iterator[Callable[..., Any]]:
    """The callables of a resolved signature's dependencies, at any depth (and its own)."""
    stack = [dependant]
    while stack:
        item = stack.pop()
        yield item.call
        stack.extend(item.dependencies)


class Signature(NamedTuple):
    """What FastAPI resolved from an endpoint's signature, as a direct route reads it."""

    path_params: list[tuple[str, Any]]  # (name, annotation)
    request_name: str | None
    dependencies: list[tuple[str, Callable[..., Any], Dependant]]  # (name, call, dependant)
    others: list[str]  # parameters of any other kind (query, header, body, ...)


#: Parameter kinds of a Dependant other than path parameters, the request and dependencies.
_OTHER_LISTS = ("query_params", "header_params", "cookie_params", "body_params")
_OTHER_NAMES = ("websocket_param_name", "http_connection_param_name",
                "response_param_name", "background_tasks_param_name",
                "security_scopes_param_name")


def signature(dependant: Dependant) -> Signature:
    """An endpoint's resolved signature (see :class:`Signature`)."""
    others = [field.name for kind in _OTHER_LISTS for field in getattr(dependant, kind)]
    others += [getattr(dependant, kind) for kind in _OTHER_NAMES
               if getattr(dependant, kind) is not None]
    return Signature([(field.name, field.field_info.annotation)
                      for field in dependant.path_params],
                     dependant.request_param_name,
                     [(sub.name, sub.call, sub) for sub in dependant.dependencies], others)


class HandlerRoute(APIRoute):
    """An APIRoute whose request handler :meth:`make_handler` makes from the endpoint's
    resolved signature (FastAPI's ``get_route_handler`` hook)."""

    def make_handler(self, resolved: Signature
                     ) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        raise NotImplementedError

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        return self.make_handler(signature(self.dependant))


def install_router_front(app: FastAPI, front: Callable[[ASGIApp, Any], ASGIApp]) -> None:
    """Put ``front(router's app, router)`` before the router's walk, inside the app's
    exception handlers."""
    app.router.middleware_stack = front(app.router.middleware_stack, app.router)


def router_front(app: FastAPI) -> ASGIApp:
    """What :func:`install_router_front` put before the router (or the router's walk)."""
    return app.router.middleware_stack


def set_router_front(app: FastAPI, front: ASGIApp) -> None:
    """Replace what runs before the router's walk (tests compare with and without it)."""
    app.router.middleware_stack = front


def openapi_extras(app: FastAPI) -> Iterator[dict[str, Any]]:
    """Each route's ``openapi_extra`` (those that have one), in route order."""
    for info in route_list(app):
        extra = getattr(info.route, "openapi_extra", None)
        if extra:
            yield extra
