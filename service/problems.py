"""RFC 9457 problem details: one table from core errors to HTTP, and the handlers.

Every error answer is ``application/problem+json`` with ``type``, ``title``, ``status``,
``detail``, a stable ``code`` and, when an input is to blame, a JSON ``pointer`` to it.
Unexpected exceptions become a 500 that reveals nothing of the internals.
"""

from __future__ import annotations

import json
import logging
import re
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from core import PlanningError
from service.store.base import StoreFull, StoreUnavailable

log = logging.getLogger("crowdpath")

#: Seconds a client is asked to wait after a 503 for an unreachable store.
STORE_RETRY_AFTER = 2

#: Seconds a client is asked to wait after a 507 for a full store (space is freed by hand).
STORE_FULL_RETRY_AFTER = 60

PROBLEM_TYPE_BASE = "https://crowdpath.dev/problems/"
MEDIA_TYPE = "application/problem+json"

#: core error code -> (HTTP status, title)
CORE_ERRORS: dict[str, tuple[int, str]] = {
    "invalid_field": (422, "Invalid crowd flow field"),
    "invalid_obstacle": (422, "Invalid obstacle"),
    "invalid_parameter": (422, "Invalid parameter"),
    "out_of_bounds": (422, "Point outside the field"),
    "blocked_point": (422, "Point inside an obstacle"),
    "no_connection": (422, "Point cannot reach the roadmap"),
    "no_path": (422, "No path between start and goal"),
    "limit_exceeded": (413, "Request exceeds a limit"),
    "invalid_tracks": (422, "Invalid pedestrian tracks"),
    "invalid_graph": (422, "Invalid route graph"),
    "invalid_map": (422, "Invalid occupancy map"),
    "planning_error": (422, "Planning failed"),
    # Only raised after the request was answered 504 (the pool cancels work it gave up on).
    "cancelled": (504, "Request took too long"),
}

#: Where core's parameter names live in request bodies.
PARAMETER_POINTERS = {
    "samples": "/roadmap/samples", "seed": "/roadmap/seed", "sampler": "/roadmap/sampler",
    "connection": "/roadmap/connection", "radius_factor": "/roadmap/radius_factor",
    "clearance": "/roadmap/clearance", "min_speed": "/robot/min_speed",
    "max_speed": "/robot/max_speed",
}


class ServiceError(Exception):
    """An error of the HTTP layer itself (unknown id, bad body, limit), already an answer."""

    def __init__(self, status: int, code: str, title: str, detail: str,
                 pointer: str | None = None, headers: dict[str, str] | None = None,
                 **extra: Any) -> None:
        super().__init__(detail)
        self.status, self.code, self.title, self.detail = status, code, title, detail
        self.pointer, self.headers, self.extra = pointer, headers or {}, extra


def not_found(kind: str, ident: str) -> ServiceError:
    return ServiceError(404, "not_found", f"{kind.capitalize()} not found",
                        f"there is no {kind} with id {ident!r}", id=ident)


def limit_exceeded(name: str, limit: int, got: int, pointer: str | None = None) -> ServiceError:
    return ServiceError(413, "limit_exceeded", "Request exceeds a limit",
                        f"{name} is limited to {limit}, got {got}; split the request or ask the "
                        "operator to raise the limit", pointer=pointer, limit=name,
                        maximum=limit, actual=got)


def to_pointer(parameter: str | None, prefix: str = "") -> str | None:
    """``obstacles[1]`` -> ``/obstacles/1``; ``components[0].density`` -> ``/components/0/density``."""
    if parameter is None:
        return None
    if parameter in PARAMETER_POINTERS:
        return prefix + PARAMETER_POINTERS[parameter]
    parts = [p for p in re.split(r"[.\[\]]+", parameter) if p]
    return prefix + "/" + "/".join(parts)


def problem_body(status: int, code: str, title: str, detail: str, pointer: str | None = None,
                 instance: str | None = None, **extra: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"type": PROBLEM_TYPE_BASE + code, "title": title, "status": status,
                            "detail": detail, "code": code}
    if pointer is not None:
        body["pointer"] = pointer
    if instance is not None:
        body["instance"] = instance
    body.update({k: v for k, v in extra.items() if v is not None})
    return body


def problem_response(status: int, body: dict[str, Any],
                     headers: dict[str, str] | None = None) -> Response:
    try:
        content = orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)
    except TypeError:  # e.g. an echoed integer beyond 64 bits
        content = json.dumps(body, default=str).encode()
    return Response(content, status_code=status, media_type=MEDIA_TYPE, headers=headers)


def core_problem(exc: PlanningError, pointer_prefix: str = "") -> tuple[int, dict[str, Any]]:
    """Status and body for a core error (also used for per-item errors in batches)."""
    status, title = CORE_ERRORS.get(exc.code, CORE_ERRORS["planning_error"])
    context = {k: v for k, v in exc.context.items() if _jsonable(v)}
    return status, problem_body(status, exc.code, title, exc.message,
                                to_pointer(exc.parameter, pointer_prefix), **context)


def query_problem(exc: PlanningError) -> ServiceError:
    """A core error blaming an option that a route takes as a query parameter, pointing at
    that parameter (``/samples``, ``/max_speed``) rather than into a body."""
    status, body = core_problem(exc)
    extra = {k: v for k, v in body.items()
             if k not in ("type", "title", "status", "detail", "code", "pointer")}
    return ServiceError(status, body["code"], body["title"], body["detail"],
                        f"/{exc.parameter}", **extra)


def _jsonable(value: Any) -> bool:
    return isinstance(value, (str, int, float, bool, list, tuple, type(None)))


#: Location parts pydantic adds for union members and discriminator tags (not in the body).
UNION_TAGS = {"Polygon", "MultiPolygon", "ProfileSpec", "bool"}


def validation_pointer(loc: tuple[Any, ...]) -> str:
    """A pydantic error location as a JSON pointer into the request body."""
    parts = [str(p) for p in loc if p not in ("body", "query", "path")
             and not (isinstance(p, str) and ("[" in p or p in UNION_TAGS))]
    return "/" + "/".join(parts)


#: pydantic error types that only say "this member does not take this kind of input".
TYPE_MISMATCH = {"list_type", "model_type", "dict_type", "model_attributes_type",
                 "is_instance_of"}


def _branch(loc: tuple[Any, ...]) -> str | None:
    return next((p for p in loc if isinstance(p, str) and ("[" in p or p in UNION_TAGS)),
                None)


def _matching_branch(errors: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """For a union (e.g. one geometry or a list), keep the errors of the member that got
    furthest into the input: the one the client meant."""
    branches = {_branch(tuple(e.get("loc", ()))) for e in errors}
    if len(branches) <= 1 or None in branches:
        return errors
    def score(branch: str) -> tuple[int, int]:
        mine = [e for e in errors if _branch(tuple(e.get("loc", ()))) == branch]
        # Deeper errors, and errors about content rather than the input's type, mean the
        # client's input took this member.
        depth = max(len(e.get("loc", ())) for e in mine)
        content = sum(e.get("type") not in TYPE_MISMATCH for e in mine)
        return depth, content

    best = max(sorted(branches), key=score)
    return [e for e in errors if _branch(tuple(e.get("loc", ()))) == best]


def validation_problem(errors: list[dict[str, Any]], instance: str | None = None) -> dict:
    """One 422 problem listing every validation error with its pointer."""
    errors = _matching_branch(errors)
    items = [{"pointer": validation_pointer(tuple(e.get("loc", ()))), "detail": e.get("msg", "")}
             for e in errors[:50]]
    first = items[0] if items else {"pointer": "/", "detail": "invalid request"}
    detail = f"{first['pointer']}: {first['detail']}"
    if len(items) > 1:
        detail += f" (and {len(errors) - 1} more problem(s); see errors)"
    return problem_body(422, "validation_error", "Invalid request", detail, first["pointer"],
                        instance, errors=items)


def install_handlers(app: FastAPI) -> None:
    """Answer every error as a problem detail."""

    @app.exception_handler(PlanningError)
    async def _core(request: Request, exc: PlanningError) -> Response:
        status, body = core_problem(exc)
        body["instance"] = request.url.path
        return problem_response(status, body)

    @app.exception_handler(ServiceError)
    async def _service(request: Request, exc: ServiceError) -> Response:
        body = problem_body(exc.status, exc.code, exc.title, exc.detail, exc.pointer,
                            request.url.path, **exc.extra)
        return problem_response(exc.status, body, exc.headers)

    @app.exception_handler(StoreUnavailable)
    async def _store(request: Request, exc: StoreUnavailable) -> Response:
        log.warning("store unavailable on %s %s: %s", request.method, request.url.path, exc)
        body = problem_body(503, "store_unavailable", "Store unavailable",
                            f"the database cannot be reached just now ({exc}); nothing was "
                            "lost: retry after the time in Retry-After", None,
                            request.url.path)
        return problem_response(503, body, {"Retry-After": str(STORE_RETRY_AFTER)})

    @app.exception_handler(StoreFull)
    async def _full(request: Request, exc: StoreFull) -> Response:
        # The store's own error goes to the log only (it names files and databases).
        log.warning("store full on %s %s: %s", request.method, request.url.path, exc)
        body = problem_body(507, "insufficient_storage", "Insufficient storage",
                            "the store has no room left to write, so nothing of this request "
                            "was stored; retry after the time in Retry-After (the operator "
                            "must free space on the store's disk)", None, request.url.path)
        return problem_response(507, body, {"Retry-After": str(STORE_FULL_RETRY_AFTER)})

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> Response:
        errors = list(exc.errors())
        if errors and errors[0].get("type") == "json_invalid":
            error = errors[0]
            reason = (error.get("ctx") or {}).get("error", error.get("msg"))
            where = error.get("loc", ())
            position = f" at position {where[-1]}" if where and isinstance(where[-1],
                                                                            int) else ""
            body = problem_body(400, "malformed_json", "Malformed JSON",
                                f"the body is not valid JSON{position}: {reason}", "/",
                                request.url.path)
            return problem_response(400, body)
        return problem_response(422, validation_problem(errors, request.url.path))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        code = {404: "not_found", 405: "method_not_allowed", 406: "not_acceptable",
                415: "unsupported_media_type"}.get(exc.status_code, "http_error")
        title = {404: "Not found", 405: "Method not allowed"}.get(exc.status_code, "Error")
        detail = exc.detail if isinstance(exc.detail, str) else title
        if exc.status_code == 400 and "parsing the body" in detail:
            return problem_response(400, problem_body(
                400, "malformed_json", "Malformed JSON",
                "the body is not valid JSON (not UTF-8 text, nested too "
                "deeply, or holding a number too large to read); send a JSON object",
                "/", request.url.path))
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no resource at {request.url.path}; see /docs for the API"
        return problem_response(exc.status_code, problem_body(
            exc.status_code, code, title, detail, instance=request.url.path),
            getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> Response:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(500, problem_body(
            500, "internal_error", "Internal server error",
            "the service failed to answer; the error was logged", instance=request.url.path))
