"""API keys, tenants and roles.

Keys are configured as SHA-256 digests (never the keys themselves) mapped to a tenant and a
role. A request presents ``Authorization: Bearer KEY``; its digest is compared with every
configured digest in constant time. Without configured keys the service runs open: every
request acts for the tenant ``public`` with full rights.
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass
from enum import Enum

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.problems import ServiceError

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


def authenticate(request: Request) -> Principal:
    """The request's principal, or a 401 problem (no or unknown key)."""
    grants = request.app.state.settings.api_keys
    if not grants:
        return Principal(OPEN_TENANT, Role.read_write)
    header = request.headers.get("authorization", "")
    scheme, _, key = header.partition(" ")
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


def reader(request: Request,
           _: HTTPAuthorizationCredentials | None = Depends(BEARER)) -> Principal:
    """Dependency for routes that read or compute."""
    return authenticate(request)


def writer(request: Request,
           _: HTTPAuthorizationCredentials | None = Depends(BEARER)) -> Principal:
    """Dependency for routes that store or delete: needs the read-write role."""
    principal = authenticate(request)
    if not principal.can_write:
        raise ServiceError(403, "forbidden", "Forbidden",
                           "this API key is read-only; uploading and deleting need a "
                           "read-write key")
    return principal
