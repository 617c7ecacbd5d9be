"""API keys, tenants and roles.

Keys are configured as SHA-256 digests (never the keys themselves) mapped to a tenant and a
role. A request presents ``Authorization: Bearer KEY``; its digest is compared with every
configured digest in constant time. Without configured keys the service runs open: every
request acts for the tenant ``public`` with full rights.

Keys are checked by :class:`AuthGate`, a pure ASGI middleware in front of routing, so that a
request without a valid key is answered 401 (or 403) before anything reads or parses its
body. Each route still declares its role with the :func:`reader` or :func:`writer`
dependency: the gate reads the role from there, and the dependency hands the route the
principal the gate found (and documents bearer security in the OpenAPI document).
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass
from enum import Enum

from typing import Any, Callable, NamedTuple

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.datastructures import Headers
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Receive, Scope, Send

from service.fastapi_internals import RouteInfo, dependency_calls, match, route_list
from service.problems import ServiceError, problem_body, problem_response

OPEN_TENANT = "public"

#: Declares bearer authentication in the OpenAPI document; checking is done below.
BEARER = HTTPBearer(auto_error=False, description="API key: `Authorization: Bearer KEY`")


class Role(str, Enum):
    """``read``: list, read, plan, render; ``read-write``: also upload and delete;
    ``metrics``: scrape /metrics and nothing else (metrics count every tenant's activity, so
    no tenant's key may read them, and a scraper's key reads no tenant's data)."""

    read = "read"
    read_write = "read-write"
    metrics = "metrics"


@dataclass(frozen=True)
class Principal:
    """Who a request acts for."""

    tenant: str
    role: Role

    @property
    def can_write(self) -> bool:
        return self.role is Role.read_write

    def may(self, needed: Role) -> bool:
        """Whether this principal's role covers ``needed``."""
        if needed is Role.metrics or self.role is Role.metrics:
            return self.role is needed
        return needed is Role.read or self.can_write


def key_digest(key: str) -> str:
    """The SHA-256 hex digest under which a key is configured."""
    return hashlib.sha256(key.encode()).hexdigest()


def authenticate(grants: dict[str, Any], authorization: str) -> Principal:
    """The principal an ``Authorization`` header value stands for, or a 401 problem (no or
    unknown key); ``grants`` are the configured key digests."""
    if not grants:
        return Principal(OPEN_TENANT, Role.read_write)
    scheme, _, key = authorization.partition(" ")
    if scheme.lower() != "bearer" or not key.strip():
        raise ServiceError(401, "unauthorized", "Unauthorized",
                           "send an API key as 'Authorization: Bearer KEY'",
                           headers={"WWW-Authenticate": "Bearer"})
    digest = key_digest(key.strip())
    match = None
    for known, grant in grants.items():  # no early exit: same work whichever key matches
        if hmac.compare_digest(known, digest):
            match = grant
    if match is None:
        raise ServiceError(401, "unauthorized", "Unauthorized", "the API key is not valid",
                           headers={"WWW-Authenticate": 'Bearer error="invalid_token"'})
    return Principal(match.tenant, Role(match.role))


def authorize(grants: dict[str, Any], authorization: str, needed: Role) -> Principal:
    """:func:`authenticate`, then a 403 problem if the key's role does not cover ``needed``
    (in open mode, with no keys configured, everything is allowed)."""
    principal = authenticate(grants, authorization)
    if not grants or principal.may(needed):
        return principal
    if needed is Role.metrics:
        detail = ("/metrics needs a key with the metrics role (crowdpath hash-key KEY "
                  "--role metrics)")
    elif principal.role is Role.metrics:
        detail = "this API key may only read /metrics; use a tenant's read or read-write key"
    else:
        detail = "this API key is read-only; uploading and deleting need a read-write key"
    raise ServiceError(403, "forbidden", "Forbidden", detail)


def principal_of(request: Request, needed: Role) -> Principal:
    """The principal :class:`AuthGate` found for this request (checking the key here only
    if the gate did not run, e.g. for an app assembled without it)."""
    found = request.scope.get("state", {}).get(PRINCIPAL_KEY)
    if isinstance(found, Principal) and found.may(needed):
        return found
    return authorize(request.app.state.settings.api_keys,
                     request.headers.get("authorization", ""), needed)


async def reader(request: Request,
           _: HTTPAuthorizationCredentials | None = Depends(BEARER)) -> Principal:
    """Dependency for routes that read or compute."""
    return principal_of(request, Role.read)


async def writer(request: Request,
           _: HTTPAuthorizationCredentials | None = Depends(BEARER)) -> Principal:
    """Dependency for routes that store or delete: needs the read-write role."""
    return principal_of(request, Role.read_write)


async def metrics_reader(request: Request,
                         _: HTTPAuthorizationCredentials | None = Depends(BEARER)) -> Principal:
    """Dependency for /metrics: needs a key with the metrics role when keys are configured."""
    return principal_of(request, Role.metrics)


#: Where the gate leaves the principal in the ASGI scope's request state.
PRINCIPAL_KEY = "principal"

#: The role each role dependency stands for.
ROLE_DEPENDENCIES: dict[Callable[..., Principal], Role] = {
    reader: Role.read, writer: Role.read_write, metrics_reader: Role.metrics}

#: Which role wins when a route's dependencies ask for several.
ROLE_RANK = {Role.read: 0, Role.read_write: 1, Role.metrics: 2}


def required_role(dependant: Any) -> Role | None:
    """The highest role a route's dependencies (at any depth; FastAPI's resolved
    signature) ask for; None if none."""
    needed = None
    for call in dependency_calls(dependant):
        role = ROLE_DEPENDENCIES.get(call)
        if role is not None and (needed is None or ROLE_RANK[role] > ROLE_RANK[needed]):
            needed = role
    return needed


#: Paths whose route AuthGate remembers before it starts over.
MATCH_MEMO_SIZE = 4096

#: What the gate's memo answers for a path it has not matched yet (None: no route matches).
_NOT_MATCHED_YET = object()

#: Where the gate leaves the :class:`MatchedRoute` of a request it lets through, so that the
#: router's front (:class:`service.routes.direct.FastLane`) need not match it again.
MATCHED_KEY = "crowdpath.matched"


class MatchedRoute(NamedTuple):
    """The route the router will pick for a request, as the gate found it: the route, the
    role its dependencies ask for, its path parameters (the path's own, so remembered with
    it), and whether the route runs with its own dependencies alone (no including router
    adds any)."""

    route: BaseRoute
    role: Role | None
    path_params: dict[str, Any]
    own_dependencies_only: bool


class AuthGate:
    """Check the API key (401) and role (403) of requests to routes that need one, before
    routing reads the body: a client without a valid key cannot make the service receive,
    parse or validate its body. A path with a trailing slash that matches no route but
    would without it is redirected here (307, with a relative ``Location``, after the key
    check of the route it leads to), so that no redirect is built from the request's
    ``Host`` and none is given to a client without a valid key. The route is found as the
    router finds it (the first full match among the app's routes, through included
    routers, by :func:`service.fastapi_internals.route_list`); routes without a role dependency
    (:func:`reader`, :func:`writer`, :func:`metrics_reader`; e.g. health and docs) pass
    untouched, and requests that match no route (404, 405) need a valid key of any role when
    keys are configured (401 before the 404)."""

    def __init__(self, app: ASGIApp, routes: list) -> None:
        self.app, self.routes = app, routes
        self._table: list[tuple[RouteInfo, Role | None]] | None = None
        self._memo: dict[tuple, MatchedRoute | None] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        matched = self._match(scope)
        redirect = None
        if matched is None:
            redirect = _without_trailing_slash(scope)
            if redirect is not None:
                matched = self._match({**scope, "path": redirect})
                if matched is None:
                    redirect = None
        route = None if matched is None else matched.route
        needed = None if matched is None else matched.role
        grants = scope["app"].state.settings.api_keys
        if needed is not None or (matched is None and grants):
            try:
                authorization = Headers(scope=scope).get("authorization", "")
                # A request no route takes (404, 405) still needs a key when keys are
                # configured: no client without one learns which paths exist, and none
                # may send a body anywhere before it has shown a key.
                principal = (authorize(grants, authorization, needed) if needed is not None
                             else authenticate(grants, authorization))
            except ServiceError as exc:
                scope["route"] = route  # so that the request timer files it under its route
                body = problem_body(exc.status, exc.code, exc.title, exc.detail, exc.pointer,
                                    Request(scope).url.path, **exc.extra)
                return await problem_response(exc.status, body, exc.headers)(scope, receive,
                                                                            send)
            scope.setdefault("state", {})[PRINCIPAL_KEY] = principal
        if redirect is not None:
            return await _redirect(scope, receive, send)
        if matched is not None:
            scope[MATCHED_KEY] = matched
        await self.app(scope, receive, send)

    def _match(self, scope: Scope) -> MatchedRoute | None:
        """The route the router will pick for this request (None if none fully matches).

        Remembered per (type, method, root path, path): a fleet sends the same few paths
        over and over, and trying every route's pattern on each request cost more than a
        warm plan's search. The memo is cleared when full, so odd paths cannot grow it."""
        key = (scope["type"], scope.get("method"), scope.get("root_path", ""), scope["path"])
        known = self._memo.get(key, _NOT_MATCHED_YET)
        if known is not _NOT_MATCHED_YET:
            return known
        if self._table is None:  # routes are complete by the first request
            self._table = [(info, None if info.resolved is None
                            else required_role(info.resolved))
                           for info in route_list(self.routes)]
        found = None
        for info, role in self._table:
            matched, child_scope = match(info, scope)
            if matched is Match.FULL:
                found = MatchedRoute(info.route, role, child_scope.get("path_params", {}),
                                     info.own_dependencies_only)
                break
        if len(self._memo) >= MATCH_MEMO_SIZE:
            self._memo.clear()
        self._memo[key] = found
        return found


def _without_trailing_slash(scope: Scope) -> str | None:
    """The request's path without its trailing slash, if it has one to drop."""
    path, raw = scope.get("path", ""), scope.get("raw_path") or b""
    if (len(path) > 1 and path.endswith("/") and raw.endswith(b"/")
            and not path.startswith("//") and not raw.startswith(b"//")):
        return path[:-1]
    return None


async def _redirect(scope: Scope, receive: Receive, send: Send) -> None:
    """307 to the same path without its trailing slash, as a relative reference (the raw
    path as sent, so nothing decoded is echoed; never ``//...``, which would name a host)."""
    target = scope["raw_path"][:-1]  # checked by _without_trailing_slash
    if scope.get("query_string"):
        target += b"?" + scope["query_string"]
    await send({"type": "http.response.start", "status": 307,
                "headers": [(b"location", target), (b"content-length", b"0")]})
    await send({"type": "http.response.body", "body": b""})

