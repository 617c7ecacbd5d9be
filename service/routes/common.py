"""Helpers shared by the routers: the runtime dependency, JSON bodies read off the event
loop, and JSON responses from arrays."""

from __future__ import annotations

from datetime import datetime, timezone
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import orjson
from fastapi import Depends, Request
from pydantic import BaseModel
from starlette.responses import JSONResponse as StarletteJSONResponse

from service.auth import Principal, reader, writer
from service.convert import parse_body
from service.problems import ServiceError
from service.runtime import BuildJob, Runtime
from service.schemas import storable_text_problem

JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY

#: Bodies up to this many bytes are parsed and validated on the event loop (a fraction of a
#: millisecond, and a warm plan is answered there too); larger ones in the heavy pool, which
#: bounds how many run at once and keeps pydantic validation off the loop. orjson holds the
#: GIL while it parses one document, so the loop still pauses for that part: each route
#: therefore also bounds its body by its list limits (:func:`body_budget`, declared with
#: :func:`service.bodies.body_limit`).
INLINE_BODY_BYTES = 64 << 10

#: Bytes a planning body may spend besides its lists (options, roadmap, robot, names).
BODY_OVERHEAD = 256 << 10

#: Bytes allowed per point of a list: [x, y] at full precision is about 45 bytes; the rest
#: leaves room for indentation and longer number forms.
BYTES_PER_POINT = 128


def body_budget(points: int) -> int:
    """The largest body (bytes) of a route whose lists hold at most ``points`` points."""
    return BODY_OVERHEAD + BYTES_PER_POINT * points


M = TypeVar("M", bound=BaseModel)


async def read_json(request: Request, rt: Runtime, model: type[M],
                    precheck: Callable[[Any], None] | None = None) -> M:
    """The request's JSON body validated as ``model`` (400 / 413 / 415 / 422 problems otherwise),
    parsed off the event loop when it is larger than :data:`INLINE_BODY_BYTES`, and in a
    parse process (:class:`service.parsing.ParsePool`) when it is larger than a MiB.

    The route's :func:`service.bodies.body_limit` bounds the body as it streams in (the
    gate answers 413 before any of it is parsed). Routes read their bodies through this
    rather than declaring a body parameter, because FastAPI parses and validates body
    parameters on the event loop. Document the body with
    ``openapi_extra=json_request_body(model)``. A body that is not declared JSON is refused
    with 415 before it is read (checked here rather than by a dependency: each dependency
    costs every planning request its resolution)."""
    kind = media_type(request)
    if not is_json(kind):
        raise ServiceError(415, "unsupported_media_type", "Unsupported content type",
                           f"send the body as application/json, not {kind!r}")
    body = await request.body()
    if len(body) <= INLINE_BODY_BYTES:
        return parse_body(body, model, precheck)
    # (precheck goes to a parse process with the body: a partial of a module function)
    return await rt.heavy.run(rt.parsing.run, parse_body, body, model, precheck)


def media_type(request: Request) -> str:
    """The request body's media type, without parameters (JSON if it does not say)."""
    return request.headers.get("content-type", "application/json").split(";")[0].strip()


def is_json(kind: str) -> bool:
    """Whether a media type (of :func:`media_type`) is JSON: application/json or +json."""
    return kind == "application/json" or kind.endswith("+json")


def json_request_body(model: type[BaseModel]) -> dict[str, Any]:
    """``openapi_extra`` documenting a required JSON body of ``model`` exactly as FastAPI
    documents a body parameter (the app adds the model to the components)."""
    return {"requestBody": {"content": {"application/json": {"schema": {
        "$ref": f"#/components/schemas/{model.__name__}"}}}, "required": True}}


class JSONResponse(StarletteJSONResponse):
    """orjson-encoded JSON; numpy arrays go straight through, NaN and inf become null.

    (A starlette JSONResponse, so that FastAPI documents a route answering it with its
    response model rather than as a string.)"""

    media_type = "application/json"

    def render(self, content: Any) -> bytes:
        return orjson.dumps(content, option=JSON_OPTIONS, default=_fallback)


class GeoJSONResponse(JSONResponse):
    """A JSON body that is GeoJSON (RFC 7946), with its own media type."""

    media_type = "application/geo+json"


def _fallback(value: Any) -> Any:
    # orjson serialises C-contiguous arrays natively; views (columns) go through tolist().
    if isinstance(value, np.ndarray):
        return np.ascontiguousarray(value)
    raise TypeError(f"cannot serialise {type(value).__name__}")


# The dependencies are coroutines: they do no blocking work, and FastAPI runs a plain
# function dependency in the thread pool, a thread hop per dependency per request.
async def runtime(principal: Principal = Depends(reader), request: Request = None) -> Runtime:
    """The runtime as the request's tenant sees it (any valid key)."""
    return tenant_runtime(request, principal)


async def writable_runtime(principal: Principal = Depends(writer),
                     request: Request = None) -> Runtime:
    """The runtime as the tenant sees it, for routes that store or delete (read-write key)."""
    return tenant_runtime(request, principal)


def tenant_runtime(request: Request, principal: Principal) -> Runtime:
    """The app's runtime as ``principal``'s tenant sees it, once the request's path and
    query hold only text a store can take (:func:`check_storable_url`)."""
    check_storable_url(request)
    return request.app.state.runtime.view(principal.tenant)


def check_storable_url(request: Request) -> None:
    """Refuse (422 naming it) a path parameter (an id) or query parameter (a name) holding
    a NUL character: the PostgreSQL store cannot take one in a query and SQLite can, so it
    is refused here, alike for both. Every route with a runtime passes here, direct ones
    too; a request without NUL pays one substring test of its path and query string."""
    if "\x00" in request.scope.get("path", ""):
        for key, value in request.path_params.items():
            refuse_unstorable(value, f"/{key}", key)
    if b"%00" in request.scope.get("query_string", b""):
        for key, value in request.query_params.multi_items():
            refuse_unstorable(value, f"/{key}", key)


def refuse_unstorable(text: str | None, pointer: str, name: str) -> None:
    """A 422 naming ``pointer`` for text no store can hold (see
    :func:`service.schemas.storable_text_problem`); None passes."""
    problem = None if text is None else storable_text_problem(text)
    if problem is not None:
        raise ServiceError(422, "validation_error", "Invalid request",
                           f"{pointer}: {name} {problem}", pointer,
                           errors=[{"pointer": pointer, "detail": f"{name} {problem}"}])


async def service_runtime(request: Request) -> Runtime:
    """The whole runtime, for operations endpoints (health, metrics)."""
    return request.app.state.runtime


def iso(timestamp: float) -> str:
    return datetime.fromtimestamp(timestamp, timezone.utc).isoformat().replace("+00:00", "Z")


def job_json(job: BuildJob) -> dict[str, Any]:
    from service.convert import params_json
    return {"id": job.key, "field_id": job.field_id, "status": job.status,
            "progress": round(job.progress, 4), "stage": job.stage,
            "params": params_json(job.params), "vertices": job.vertices, "edges": job.edges,
            "build_seconds": job.seconds, "error": job.error,
            "href": f"/v1/fields/{job.field_id}/roadmaps/{job.key}"}
