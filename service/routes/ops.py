"""Operations: liveness, readiness, Prometheus metrics."""

from __future__ import annotations

import logging

from fastapi import APIRouter, Depends
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from pydantic import BaseModel, Field

from core import kernels
from service.admission import KERNEL_RETRY_AFTER, KernelGate
from service.auth import Principal, metrics_reader
from service.problems import ServiceError, problem_body, problem_response
from service.routes.common import JSONResponse, service_runtime
from service.runtime import Runtime

router = APIRouter(tags=["operations"])
log = logging.getLogger("crowdpath")

#: Seconds /readyz waits for compiled kernels that are loading before it answers 503: from a
#: warm cache they load in a second or two, so a fresh process is ready at its first check
#: (a probe that gives up sooner counts it not ready, as the 503 would).
READY_GRACE_SECONDS = 5.0


@router.get("/healthz", summary="Liveness")
async def healthz() -> dict[str, str]:
    """200 while the process answers (runs on the event loop, touches nothing else)."""
    return {"status": "ok"}


class ReadyOut(BaseModel):
    status: str = Field(description="ready")


@router.get("/readyz", summary="Readiness", response_model=ReadyOut)
async def readyz(rt: Runtime = Depends(service_runtime)) -> Response:
    """200 when the store answers and can write, 503 otherwise (the store's error is
    logged, not answered: its text can name hosts, users and paths; after a write found the
    store full, each call probes with a small write until one succeeds)."""
    # (The docstring is the API's description: openapi/openapi.json repeats it.) Not ready
    # either while the process loads its compiled kernels, reason warming_up (compiling them
    # after an install takes a minute or so; heavy requests wait for them meanwhile): a load
    # that ends within READY_GRACE_SECONDS is waited for.
    if kernels.loading():
        try:
            await KernelGate(kernels, seconds=READY_GRACE_SECONDS).wait()
        except ServiceError:
            return problem_response(503, problem_body(
                503, "not_ready", "Not ready", "the service is loading its compiled kernels "
                "(compiling them, after an install, takes a minute or so); retry after the "
                "time in Retry-After", instance="/readyz", reason="warming_up"),
                headers={"Retry-After": str(KERNEL_RETRY_AFTER)})
    try:
        await run_in_threadpool(rt.store.ping)
    except Exception:  # any store failure means not ready
        log.warning("readyz: the store does not answer", exc_info=True)
        return problem_response(503, problem_body(
            503, "not_ready", "Not ready", "the store does not answer; the service log "
            "says why", instance="/readyz"))
    full = await run_in_threadpool(rt.store_write_problem)
    if full is not None:
        return problem_response(503, problem_body(503, "not_ready", "Not ready", full,
                                                  instance="/readyz", reason="store_full"))
    return JSONResponse({"status": "ready"})


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
def metrics(rt: Runtime = Depends(service_runtime),
            _: Principal = Depends(metrics_reader)) -> Response:
    """Request latency histograms, cache counters, roadmap build times and sizes. They count
    every tenant's activity, so with keys configured they need a key whose role is
    `metrics` (which reads nothing else)."""
    return Response(generate_latest(rt.metrics.registry), media_type=CONTENT_TYPE_LATEST)
