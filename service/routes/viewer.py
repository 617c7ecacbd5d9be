"""The viewer: ``GET /viewer``, a page that shows fields, plans, speed profiles and trees.

The page and its script and style are package data (``service/viewer/``), served from
memory with a Content-Security-Policy that allows only the service's own origin: no inline
script, no third party. They need no API key (no role dependency, so the key gate lets them
through); everything the page shows it reads through the public API, with the key the user
types when the API answers 401 (kept in the tab's sessionStorage, sent as a Bearer token).
The routes are left out of the OpenAPI document: they are a client of the API, not part of it.
"""

from __future__ import annotations

from functools import cache
from importlib import resources

from fastapi import APIRouter
from starlette.responses import Response

from service.problems import ServiceError

router = APIRouter(include_in_schema=False)

#: Only the service's own origin, for everything; no inline script or style, no frames, no
#: plugins, no form posts elsewhere, no <base> rewriting.
CONTENT_SECURITY_POLICY = ("default-src 'self'; script-src 'self'; style-src 'self'; "
                           "img-src 'self' data:; connect-src 'self'; object-src 'none'; "
                           "base-uri 'none'; form-action 'self'; frame-ancestors 'none'")

#: The viewer's files: name -> media type.
ASSETS = {"index.html": "text/html; charset=utf-8",
          "viewer.js": "text/javascript; charset=utf-8",
          "viewer.css": "text/css; charset=utf-8"}


@cache
def asset(name: str) -> bytes:
    """A packaged viewer file's bytes (read once)."""
    return resources.files("service").joinpath("viewer", name).read_bytes()


def asset_response(name: str) -> Response:
    return Response(asset(name), media_type=ASSETS[name], headers={
        "Content-Security-Policy": CONTENT_SECURITY_POLICY, "X-Frame-Options": "DENY",
        "Referrer-Policy": "no-referrer"})


@router.api_route("/viewer", methods=["GET", "HEAD"])
async def viewer() -> Response:
    """The viewer's page (query ``field=ID&start=x,y&goal=x,y`` opens a plan directly)."""
    return asset_response("index.html")


@router.api_route("/viewer/{name}", methods=["GET", "HEAD"])
async def viewer_asset(name: str) -> Response:
    """The viewer's script and style."""
    if name not in ASSETS or name == "index.html":
        raise ServiceError(404, "not_found", "Not found",
                           f"the viewer has no file {name!r}; open /viewer")
    return asset_response(name)
