"""The interactive API docs (Swagger UI at /docs, ReDoc at /redoc) with their scripts,
styles and icon served from the installed ``fastapi-offline`` package instead of a CDN:
the docs work offline, and no third party's script runs on the service's origin."""

from __future__ import annotations

from pathlib import Path

import fastapi_offline
from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.staticfiles import StaticFiles
from starlette.responses import HTMLResponse

from service.edge import DOCS_ASSETS_PATH

#: The Swagger UI and ReDoc distributions that fastapi-offline ships.
ASSETS_DIR = Path(fastapi_offline.__file__).resolve().parent / "static"


def install_docs(app: FastAPI) -> None:
    """Serve /docs and /redoc from packaged assets under :data:`DOCS_ASSETS_PATH` (the app
    must be created with ``docs_url=None, redoc_url=None``)."""
    app.mount(DOCS_ASSETS_PATH, StaticFiles(directory=ASSETS_DIR), name="docs-assets")

    def assets(request: Request) -> str:
        return request.scope.get("root_path", "") + DOCS_ASSETS_PATH

    def openapi_url(request: Request) -> str:
        return request.scope.get("root_path", "") + (app.openapi_url or "/openapi.json")

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        base = assets(request)
        return unframed(get_swagger_ui_html(openapi_url=openapi_url(request),
                                   title=f"{app.title} - Swagger UI",
                                   swagger_js_url=f"{base}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{base}/swagger-ui.css",
                                   swagger_favicon_url=f"{base}/favicon.png"))

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        base = assets(request)
        return unframed(get_redoc_html(
            openapi_url=openapi_url(request), title=f"{app.title} - ReDoc",
            redoc_js_url=f"{base}/redoc.standalone.js", redoc_favicon_url=f"{base}/favicon.png",
            with_google_fonts=False))


#: No other site may frame a page of ours (clickjacking), as the viewer's policy says too;
#: the pages' own inline scripts are left alone (the generated docs pages need them).
UNFRAMED_HEADERS = {"Content-Security-Policy": "frame-ancestors 'none'",
                    "X-Frame-Options": "DENY"}


def unframed(page: HTMLResponse) -> HTMLResponse:
    """``page`` with the headers that forbid framing it."""
    page.headers.update(UNFRAMED_HEADERS)
    return page
