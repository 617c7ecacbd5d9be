"""The FastAPI application: ``create_app(settings)`` wires store, runtime, routes, errors."""

from __future__ import annotations

import logging
import threading
import time
from contextlib import asynccontextmanager
from typing import Any, Callable

from fastapi import FastAPI
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from core import kernels, warm_up
from service import memory, schemas
from service.auth import OPEN_TENANT, AuthGate
from service.bodies import BodyGate, UnreadBodyCloser
from service.edge import CrossSiteWrites, EdgeHeaders, TrustedHosts
from service.fastapi_internals import (RouteInfo, install_router_front, methods_on_path,
                                       openapi_extras, route_list)
from service.metrics import CLIENT_CLOSED_REQUEST
from service.openapi_problems import document_problems
from service.problems import install_handlers
from service.routes import (estimates, fields, maps, nav2, ops, planning, render,
                            route_graphs, viewer)
from service.routes.docs import install_docs
from service.routes.direct import FastLane
from service.runtime import Runtime
from service.settings import Settings
from service.cluster import open_cluster
from service.store import open_store

API_VERSION = "1.0.0"

log = logging.getLogger("crowdpath")
DESCRIPTION = """Plans for robots that cross pedestrian crowds while disturbing people as
little as possible. Upload a crowd flow field (density, mean velocity, velocity variance on a
grid, obstacles as GeoJSON), then ask for minimally invasive plans, batches, starts x goals
matrices and trees. Units: metres, seconds. Errors are RFC 9457 problem details."""


#: The order Allow lists methods in (others after these, alphabetically).
METHOD_ORDER = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


class EveryMethodAllowed:
    """Make every 405 list every method its path serves (RFC 9110: Allow names the
    resource's methods), not just those of the first route whose path matched.

    The router answers a method a path lacks with the methods of the first route whose
    path matches; a path served by several routes (``GET`` and ``DELETE
    /v1/fields/{id}``) said ``Allow: GET``. Here, around the router's walk, a 405 gets the
    methods of every route whose path matches, with those it named itself (a mount's app
    names its own). Only 405s pay for it: other answers pass untouched."""

    def __init__(self, app: ASGIApp, router: Any) -> None:
        self.app, self.router = app, router
        self._routes: list[RouteInfo] | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path, root_path = scope.get("path"), scope.get("root_path", "")
        try:
            await self.app(scope, receive, send)
        except HTTPException as exc:
            if exc.status_code != 405 or scope["type"] != "http":
                raise
            if self._routes is None:  # routes are complete by the first request
                self._routes = route_list(self.router.routes)
            headers = dict(exc.headers or {})
            named = {m.strip() for m in headers.pop("Allow", "").split(",") if m.strip()}
            allowed = named | methods_on_path(self._routes, {
                **scope, "path": path, "root_path": root_path})
            headers["Allow"] = ", ".join(sorted(allowed, key=_method_rank))
            raise HTTPException(405, exc.detail, headers) from None


def _method_rank(method: str) -> tuple[int, str]:
    return (METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER),
            method)


class RequestTimer:
    """Observe each request's latency by method, route template and status (pure ASGI: the
    decorator-style middleware cost more than a warm plan's own work).

    A client that leaves before its request has been answered (it closed the connection
    while sending its body) is a client abort, not a server error: it is counted under
    status :data:`service.metrics.CLIENT_CLOSED_REQUEST` (499, as nginx counts it) and
    logged once at INFO. Reading the rest of such a body raises starlette's
    ``ClientDisconnect``, which would otherwise reach the server's error handler: a 500 in
    the metrics and two ERROR records with a traceback (the handler's and uvicorn's)."""

    def __init__(self, app: ASGIApp, histogram) -> None:
        self.app, self.histogram = app, histogram

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        began = time.perf_counter()
        status = None
        left = False

        async def recording_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        async def watching_receive() -> Message:
            nonlocal left
            message = await receive()
            if message["type"] == "http.disconnect":
                left = True
            return message

        failed = False
        try:
            await self.app(scope, watching_receive, recording_send)
        except ClientDisconnect:
            left = True
        except BaseException:
            failed = True  # the server's error handler answers (500) and logs it
            raise
        finally:
            if status is None:  # nothing answered: the client left, or the app failed
                status = CLIENT_CLOSED_REQUEST if left and not failed else 500
                if status == CLIENT_CLOSED_REQUEST:
                    log.info("client closed the connection before its request was answered: "
                             "%s %s (counted as %d)", scope["method"], scope.get("path"),
                             CLIENT_CLOSED_REQUEST)
            route = scope.get("route")
            self.histogram.labels(scope["method"], getattr(route, "path", "unmatched"),
                                  str(status)).observe(time.perf_counter() - began)


_warm_up_lock = threading.Lock()
_warm_up_started = False


def _warm_up_once(then: Callable[[], object] | None = None) -> None:
    """Load core's compiled kernels on a background thread, once per process, so that the
    first plans do not pay for it (a second or so from the disk cache; compiling them on a
    fresh install takes a minute or more). Meanwhile /readyz answers 503 and heavy work waits
    for them (``kernels.loading()`` is true before this returns). ``then`` is called once
    they are loaded (at once if they already are): the build workers start then, so that
    they load the kernels from a warm cache in a second or two, instead of compiling them
    again at their lower priority after the gate has begun to send them builds."""
    global _warm_up_started
    with _warm_up_lock:
        first, _warm_up_started = not _warm_up_started, True

    def run() -> None:
        try:
            log.info("crowdpath: compiled kernels ready in %.1f s", warm_up())
        except Exception:  # never fatal: the first plans load the kernels themselves
            log.exception("crowdpath: warming up the compiled kernels failed")

    if first:
        kernels.start(run)
    if then is not None and not kernels.call_when_loaded(then):
        then()


def _log_to_stderr(level: str) -> None:
    """Give the service's log records a time and a level on stderr, at ``level`` (uvicorn's
    names; its ``trace`` is debug here), unless the process has configured logging itself.
    uvicorn configures only its own loggers, so without this the service's warnings reached
    stderr bare (Python's last-resort handler) and its info records not at all."""
    if log.handlers or logging.getLogger().handlers:
        return
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    log.addHandler(handler)
    name = level.upper()
    value = logging.DEBUG if name == "TRACE" else logging.getLevelName(name)
    log.setLevel(value if isinstance(value, int) else logging.INFO)


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new application with its own store, caches and metrics."""
    settings = settings or Settings()
    _log_to_stderr(settings.log_level)
    memory.limit_arenas()
    store = open_store(settings)
    runtime = Runtime(settings, store, open_cluster(settings, store))

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if settings.api_keys:
            log.info("crowdpath: %d API key(s) for %d tenant(s)", len(settings.api_keys),
                     len(runtime.tenants()))
        else:
            log.warning("crowdpath: no API keys configured: the service is OPEN (every "
                        "request acts for tenant %r with read-write rights); set "
                        "CROWDPATH_API_KEYS for anything but local use", OPEN_TENANT)
        if settings.demo:
            await run_in_threadpool(runtime.load_demo)
        _warm_up_once(then=runtime.build_workers.start if runtime.build_workers.processes
                      else None)
        yield
        runtime.close()

    app = FastAPI(title="crowdpath", version=API_VERSION, description=DESCRIPTION,
                  lifespan=lifespan, generate_unique_id_function=lambda route: route.name,
                  docs_url=None, redoc_url=None, telemetry=_telemetry(settings))
    # The key gate redirects trailing slashes itself, relatively and after the key check
    # (the router's own redirect is absolute, built from the request's Host).
    app.router.redirect_slashes = False
    app.state.runtime = runtime
    app.state.settings = settings
    install_handlers(app)
    # The router tries routes in this order and no two of them match one path. Planning
    # requests go past it (FastLane, below), but its 404s and 405s do not: planning first.
    app.include_router(planning.router)
    app.include_router(route_graphs.router)
    app.include_router(estimates.router)
    app.include_router(fields.router)
    app.include_router(render.router)
    app.include_router(maps.router)
    app.include_router(nav2.router)
    app.include_router(ops.router)
    app.include_router(viewer.router)
    install_docs(app)

    # Outermost first: time everything; close connections answered before their body was
    # all received; label every answer (refusals too); refuse untrusted
    # hosts; check the key before the body is touched (a client without a key cannot make
    # us read its body); refuse cross-site writes in open mode; then hold the body to its
    # route's budget and a floor pace as the route reads it.
    app.add_middleware(BodyGate, settings=settings)
    app.add_middleware(CrossSiteWrites, enabled=not settings.api_keys)
    app.add_middleware(AuthGate, routes=app.router.routes)
    app.add_middleware(TrustedHosts, patterns=settings.trusted_hosts)
    app.add_middleware(EdgeHeaders, authenticated=bool(settings.api_keys))
    app.add_middleware(UnreadBodyCloser)
    app.add_middleware(RequestTimer, histogram=runtime.metrics.requests)
    # Innermost, inside the exception handlers: direct routes skip the router's walk, and
    # the walk's 405s name every method of their path.
    install_router_front(app, lambda walk, router: FastLane(EveryMethodAllowed(walk, router),
                                                            router))
    _document_body_schemas(app)
    return app


def _telemetry(settings: Settings) -> dict[str, bool]:
    """FastAPI's OpenTelemetry switches: all off unless asked for, since with them on every
    request looks up three global providers (about 2 % of a warm plan in-process, under the
    profiler)."""
    on = settings.opentelemetry
    return {"tracing": on, "metrics": on, "logs": on}


def _document_body_schemas(app: FastAPI) -> None:
    """Routes that read their bodies themselves (uploads take JSON or files; planning
    routes parse large bodies off the event loop) document them in ``openapi_extra`` by a
    ``$ref`` to a model of :mod:`service.schemas`: add those models to the components. Then
    add the links between operations (:data:`LINKS`), then the error responses and optional
    security of :mod:`service.openapi_problems`."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = generate()
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for model in _body_models(app):
                body = model.model_json_schema(ref_template="#/components/schemas/{model}")
                components.update(body.pop("$defs", {}))
                components[model.__name__] = body
            _add_links(schema)
            document_problems(schema)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


#: Operations that use a new field's id (the ``id`` of an upload's or estimate's answer).
FIELD_USERS = ("get_field", "plan", "plan_geojson", "plan_batch", "matrix", "tree",
               "point_query", "build", "list_roadmaps", "render", "delete_field",
               "score_route_graph")

#: OpenAPI links (3.0 ``links``): {operationId: ({status: {link name: link}})}. They tell
#: clients and stateful fuzzers what an answer's ids lead to: upload -> plan, build ->
#: roadmap status.
LINKS: dict[str, dict[str, dict[str, dict[str, Any]]]] = {
    producer: {status: {user: {"operationId": user,
                               "parameters": {"field_id": "$response.body#/id"}}
                        for user in FIELD_USERS} for status in ("200", "201")}
    for producer in ("upload_field", "estimate")
} | {
    "build": {status: {"roadmap_status": {
        "operationId": "roadmap_status",
        "parameters": {"field_id": "$request.path.field_id",
                       "roadmap_id": "$response.body#/id"}}} for status in ("200", "202")},
}


def _add_links(schema: dict[str, Any]) -> None:
    """Lay :data:`LINKS` on the responses of the operations they start from."""
    for operations in schema.get("paths", {}).values():
        for operation in operations.values():
            for status, links in LINKS.get(operation.get("operationId"), {}).items():
                operation["responses"][status]["links"] = links


def _body_models(app: FastAPI) -> list[type[BaseModel]]:
    """The models the routes' documented request bodies refer to, in route order."""
    models: dict[str, type[BaseModel]] = {}
    for extra in openapi_extras(app):
        for media in extra.get("requestBody", {}).get("content", {}).values():
            ref = media.get("schema", {}).get("$ref", "")
            if ref.startswith("#/components/schemas/"):
                name = ref.rsplit("/", 1)[-1]
                models[name] = getattr(schemas, name)
    return list(models.values())
