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

from typing import Any, Callable

from fastapi import Depends, Request
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute, iter_route_contexts
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.datastructures import Headers
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Receive, Scope, Send

from service.problems import ServiceError, problem_body, problem_response

OPEN_TENANT = "public"

#: Declares bearer authentication in the OpenAPI document; checking is done below.
BEARER = HTTPBearer(auto_error=False, description="API key: `Authorization: Bearer KEY`")


class Role(str, Enum):
    """``read``: list, read, plan, render; ``read-write``: also upload and delete."""

    read = "read"
    read_write = "read-write"


@dataclass(frozen=True)
class Principal:
    """Who a request acts for."""

    tenant: str
    role: Role

    @property
    def can_write(self) -> bool:
        return self.role is Role.read_write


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
    """:func:`authenticate`, then a 403 problem if the key's role is below ``needed``."""
    principal = authenticate(grants, authorization)
    if needed is Role.read_write and not principal.can_write:
        raise ServiceError(403, "forbidden", "Forbidden",
                           "this API key is read-only; uploading and deleting need a "
                           "read-write key")
    return principal


def _principal(request: Request, needed: Role) -> Principal:
    """The principal :class:`AuthGate` found for this request (checking the key here only
    if the gate did not run, e.g. for an app assembled without it)."""
    found = request.scope.get("state", {}).get(PRINCIPAL_KEY)
    if isinstance(found, Principal) and (needed is Role.read or found.can_write):
        return found
    return authorize(request.app.state.settings.api_keys,
                     request.headers.get("authorization", ""), needed)


async def reader(request: Request,
           _: HTTPAuthorizationCredentials | None = Depends(BEARER)) -> Principal:
    """Dependency for routes that read or compute."""
    return _principal(request, Role.read)


async def writer(request: Request,
           _: HTTPAuthorizationCredentials | None = Depends(BEARER)) -> Principal:
    """Dependency for routes that store or delete: needs the read-write role."""
    return _principal(request, Role.read_write)


#: Where the gate leaves the principal in the ASGI scope's request state.
PRINCIPAL_KEY = "principal"

#: The role each role dependency stands for.
ROLE_DEPENDENCIES: dict[Callable[..., Principal], Role] = {reader: Role.read,
                                                           writer: Role.read_write}


def required_role(dependant: Dependant) -> Role | None:
    """The highest role a route's dependencies (at any depth) ask for; None if none."""
    needed, stack = None, [dependant]
    while stack:
        item = stack.pop()
        role = ROLE_DEPENDENCIES.get(item.call)
        if role is Role.read_write:
            return role
        needed = role or needed
        stack.extend(item.dependencies)
    return needed


class AuthGate:
    """Check the API key (401) and role (403) of requests to routes that need one, before
    routing reads the body: a client without a valid key cannot make the service receive,
    parse or validate its body. The route is found as the router finds it (the first full
    match among the app's routes, through included routers, by
    ``fastapi.routing.iter_route_contexts``); routes without a :func:`reader` or
    :func:`writer` dependency (health, metrics, docs) and requests that match no route
    (404, 405) pass untouched."""

    def __init__(self, app: ASGIApp, routes: list) -> None:
        self.app, self.routes = app, routes
        self._table: list[tuple[Any, BaseRoute, Role | None]] | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        route, needed = self._match(scope)
        if needed is not None:
            grants = scope["app"].state.settings.api_keys
            try:
                principal = authorize(grants, Headers(scope=scope).get("authorization", ""),
                                      needed)
            except ServiceError as exc:
                scope["route"] = route  # so that the request timer files it under its route
                body = problem_body(exc.status, exc.code, exc.title, exc.detail, exc.pointer,
                                    Request(scope).url.path, **exc.extra)
                return await problem_response(exc.status, body, exc.headers)(scope, receive,
                                                                            send)
            scope.setdefault("state", {})[PRINCIPAL_KEY] = principal
        await self.app(scope, receive, send)

    def _match(self, scope: Scope) -> tuple[BaseRoute | None, Role | None]:
        """The route the router will pick for this request, and the role it needs."""
        if self._table is None:  # routes are complete by the first request
            self._table = [(context, context.original_route, _role_of(context))
                           for context in iter_route_contexts(self.routes)]
        for context, route, role in self._table:
            match, _ = context.matches(scope)
            if match is Match.FULL:
                return route, role
        return None, None


def _role_of(context: Any) -> Role | None:
    route = context.original_route
    if not isinstance(route, APIRoute):
        return None
    dependant = getattr(context, "dependant", None) or route.dependant
    return required_role(dependant)
