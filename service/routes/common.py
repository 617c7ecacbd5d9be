"""Helpers shared by the routers: the runtime dependency and JSON responses from arrays."""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

import numpy as np
import orjson
from fastapi import Depends, Request
from starlette.responses import Response

from service.auth import Principal, reader, writer
from service.runtime import BuildJob, Runtime

JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


class JSONResponse(Response):
    """orjson-encoded JSON; numpy arrays go straight through, NaN and inf become null."""

    media_type = "application/json"

    def render(self, content: Any) -> bytes:
        return orjson.dumps(content, option=JSON_OPTIONS, default=_fallback)


def _fallback(value: Any) -> Any:
    # orjson serialises C-contiguous arrays natively; views (columns) go through tolist().
    if isinstance(value, np.ndarray):
        return np.ascontiguousarray(value)
    raise TypeError(f"cannot serialise {type(value).__name__}")


def runtime(principal: Principal = Depends(reader), request: Request = None) -> Runtime:
    """The runtime as the request's tenant sees it (any valid key)."""
    return request.app.state.runtime.view(principal.tenant)


def writable_runtime(principal: Principal = Depends(writer),
                     request: Request = None) -> Runtime:
    """The runtime as the tenant sees it, for routes that store or delete (read-write key)."""
    return request.app.state.runtime.view(principal.tenant)


def service_runtime(request: Request) -> Runtime:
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
