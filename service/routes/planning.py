"""Planning resources of a field: plans, batches, matrices, trees, point queries, roadmaps."""

from __future__ import annotations

from typing import Annotated, Literal
from urllib.parse import urlencode

import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from core import Cancellation, PlanningError, TreeDirection, invasiveness_rate, optimal_speed
from service.convert import (
    check_length,
    cost_model,
    list_length,
    matrix_json,
    plan_arguments,
    plan_feature_json,
    plan_json,
    profile_request,
    roadmap_info,
    roadmap_params,
)
from service.problems import (
    ServiceError,
    core_problem,
    limit_exceeded,
    not_found,
)
from service.routes.common import (
    GeoJSONResponse,
    JSONResponse,
    body_budget,
    job_json,
    json_request_body,
    read_json,
    runtime,
)
from service.runtime import Runtime
from service.schemas import (
    BatchOut,
    BatchRequest,
    MatrixOut,
    MatrixRequest,
    PlanFeatureOut,
    PlanOut,
    PlanRequest,
    PointQuery,
    PointQueryOut,
    RoadmapSpec,
    RoadmapStatusOut,
    TreeOut,
    TreeRequest,
)

async def require_json(request: Request) -> None:
    """Bodies of these routes are JSON: say so instead of failing validation obscurely."""
    if request.method != "POST":
        return
    kind = request.headers.get("content-type", "application/json").split(";")[0].strip()
    if kind != "application/json" and not kind.endswith("+json"):
        raise ServiceError(415, "unsupported_media_type", "Unsupported content type",
                           f"send the body as application/json, not {kind!r}")


router = APIRouter(prefix="/v1/fields/{field_id}", tags=["planning"],
                   dependencies=[Depends(require_json)])

#: Where ``/plan?format=geojson`` (the older way to ask for GeoJSON) now points.
GEOJSON_REDIRECT = {307: {
    "description": "Deprecated `format=geojson`: the same request is to be sent to "
                   "`plan.geojson` (the Location); the method and body are kept",
    "headers": {"Location": {"description": "The plan.geojson operation of the field, "
                                             "with the request's other query parameters",
                             "schema": {"type": "string"}}}}}


@router.post("/plan", response_model=PlanOut, responses=GEOJSON_REDIRECT,
             openapi_extra=json_request_body(PlanRequest),
             summary="Plan a minimally invasive path")
async def plan(
    field_id: str,
    http_request: Request,
    rt: Runtime = Depends(runtime),
    format: Annotated[Literal["json", "geojson"], Query(
        deprecated=True,
        description="Deprecated: `geojson` answers 307 to `plan.geojson`, which answers the "
                    "plan as a GeoJSON Feature")] = "json",
) -> Response:
    """Plan from start to goal: waypoints, speed profile, totals, and the naive plan's totals
    on the same roadmap. Builds the roadmap on first use (then cached and persisted). The
    same plan as a GeoJSON Feature: ``POST .../plan.geojson``."""
    if format == "geojson":
        query = [(k, v) for k, v in http_request.query_params.multi_items() if k != "format"]
        target = "plan.geojson"  # relative to .../plan: no Host, prefix or id to echo
        if query:
            target += "?" + urlencode(query)
        return Response(status_code=307, headers={"Location": target})
    return await _answer_plan(field_id, http_request, rt, plan_json, JSONResponse)


@router.post("/plan.geojson", response_model=PlanFeatureOut, response_class=GeoJSONResponse,
             openapi_extra=json_request_body(PlanRequest),
             summary="Plan a minimally invasive path, as a GeoJSON Feature")
async def plan_geojson(field_id: str, http_request: Request,
                       rt: Runtime = Depends(runtime)) -> Response:
    """The plan of ``POST .../plan`` as an ``application/geo+json`` Feature (RFC 7946): its
    geometry is the path (a LineString, metres in the field's frame), its properties the
    rest of the plan (totals, naive totals, profile, roadmap)."""
    return await _answer_plan(field_id, http_request, rt, plan_feature_json, GeoJSONResponse)


async def _answer_plan(field_id: str, http_request: Request, rt: Runtime, formatter,
                       response_class: type[JSONResponse]) -> Response:
    """Read a PlanRequest, plan it and answer ``formatter(result, profile)``."""
    request = await read_json(http_request, rt, PlanRequest)
    args = plan_arguments(request, rt.settings)
    profile = profile_request(request.profile)

    def formatted(result) -> Response:
        return response_class(formatter(result, profile))

    # A plan whose trees are cached takes about a millisecond: answering it on the event loop
    # spares a thread hop and GIL contention. warm_plan holds what it finds in the caches and
    # answers None rather than compute, so anything that may search or build goes to the
    # thread pool, formatting included, and the loop (and health checks) never wait on it.
    warm = rt.cached_planner(field_id)
    result = None if warm is None else warm.warm_plan(request.start, request.goal, **args)
    if result is not None:
        return formatted(result)

    cancellation = Cancellation()  # cancelled by the pool if it answers 504

    def answer() -> Response:
        planner = rt.planner(field_id, cancellation)
        return formatted(planner.plan(request.start, request.goal, **args))

    return await rt.heavy.run(answer, cancellation=cancellation)


@router.post("/plans", response_model=BatchOut,
             openapi_extra=json_request_body(BatchRequest),
             summary="Plan many start/goal pairs")
async def plan_batch(field_id: str, http_request: Request,
                     rt: Runtime = Depends(runtime)) -> Response:
    """Each pair gets its own status: a plan, or the problem detail of why not (one bad
    pair does not fail the batch). Trees are shared: one Dijkstra per distinct goal."""
    request = await read_json(http_request, rt, BatchRequest, lambda data: check_length(
        data, "pairs", rt.settings.max_batch, "pairs per batch"),
        body_budget(2 * rt.settings.max_batch))
    args = plan_arguments(request, rt.settings)
    profile = profile_request(request.profile or request.include_profile)

    cancellation = Cancellation()  # cancelled by the pool if it answers 504

    def work() -> Response:
        planner = rt.planner(field_id, cancellation)
        planner.roadmap(args["roadmap"])  # a bad roadmap fails the whole request, once
        results = planner.plan_many([(p.start, p.goal) for p in request.pairs], **args)
        items = []
        for index, result in enumerate(results):
            if isinstance(result, PlanningError):
                status, problem = core_problem(result, f"/pairs/{index}")
                items.append({"status": status, "problem": problem})
            else:
                items.append({"status": 200,
                              "plan": plan_json(result, profile)})
        return JSONResponse({"results": items})

    return await rt.heavy.run(work, cancellation=cancellation)


@router.post("/matrix", response_model=MatrixOut,
             openapi_extra=json_request_body(MatrixRequest),
             summary="Invasiveness and duration matrices, starts x goals")
async def matrix(field_id: str, http_request: Request,
                 rt: Runtime = Depends(runtime)) -> Response:
    """Figures of the best path for every [start][goal], null where none exists, at the cost
    of one Dijkstra per distinct goal (or start, if fewer); a repeated or overlapping request
    reuses the trees, links and direct segments it has seen. ``annotations`` chooses which
    figures to return and ``precision`` rounds them, so large matrices stay small."""
    def check_cells(data) -> None:
        cells = list_length(data, "starts") * list_length(data, "goals")
        if cells > rt.settings.max_matrix_cells:
            raise limit_exceeded("matrix cells (starts x goals)", rt.settings.max_matrix_cells,
                                 cells, "/starts")

    # starts x goals <= cells bounds starts + goals by cells + 1.
    request = await read_json(http_request, rt, MatrixRequest, check_cells,
                              body_budget(rt.settings.max_matrix_cells + 1))
    args = plan_arguments(request, rt.settings)

    cancellation = Cancellation()  # cancelled by the pool if it answers 504

    def work() -> Response:
        planner = rt.planner(field_id, cancellation)
        m = planner.matrix(request.starts, request.goals, roadmap=args["roadmap"],
                           model=args["model"], objective=args["objective"])
        rm = planner.roadmap(args["roadmap"])
        return JSONResponse({**matrix_json(m, request.annotations, request.precision),
                             "roadmap": roadmap_info(rm)})

    return await rt.heavy.run(work, cancellation=cancellation)


@router.post("/tree", response_model=TreeOut,
             openapi_extra=json_request_body(TreeRequest),
             summary="The minimally invasive tree from (or to) a point")
async def tree(field_id: str, http_request: Request,
               rt: Runtime = Depends(runtime)) -> Response:
    """Every roadmap vertex with its parent toward the root, its cost from the root
    (``from_root``, the paper's minimally invasive tree) or to it (``to_root``), and the
    cost per metre of the arc to its parent, for drawing."""
    request = await read_json(http_request, rt, TreeRequest)
    args = plan_arguments(request, rt.settings)
    direction = TreeDirection(request.direction.value)

    cancellation = Cancellation()  # cancelled by the pool if it answers 504

    def work() -> Response:
        t = rt.planner(field_id, cancellation).tree(request.root, direction, args["roadmap"],
                                                    args["model"], args["objective"], "root")
        return _tree_answer(t, direction)

    return await rt.heavy.run(work, cancellation=cancellation)


def _tree_answer(t, direction: TreeDirection) -> Response:
    """A tree as drawn by clients: points (the root last), parents, costs and the cost per
    metre of each arc to its parent (blocking: arrays of every roadmap vertex)."""
    rm = t.roadmap
    points = np.vstack([rm.vertices, t.root.point[None]])
    parent = t.parent
    has_parent = parent >= 0
    per_metre = np.full(len(parent), np.nan)
    child = np.flatnonzero(has_parent)
    arc_cost = t.cost[child] - t.cost[parent[child]]
    length = np.hypot(*(points[child] - points[parent[child]]).T)
    with np.errstate(divide="ignore", invalid="ignore"):
        per_metre[child] = np.where(length > 0, arc_cost / length, 0.0)
    return JSONResponse({"root": t.root.point, "direction": direction.value, "points": points,
                         "parent": parent, "cost": t.cost, "cost_per_metre": per_metre,
                         "roadmap": roadmap_info(rm)})


@router.post("/invasiveness", response_model=PointQueryOut,
             openapi_extra=json_request_body(PointQuery),
             summary="Field values, optimal speed and invasiveness at points")
async def point_query(field_id: str, http_request: Request,
                      rt: Runtime = Depends(runtime)) -> Response:
    """Density, mean velocity, variance, the optimal speed and the invasiveness rate of a
    robot moving at the given velocities (standing still if none are given)."""
    request = await read_json(http_request, rt, PointQuery, lambda data: check_length(
        data, "points", rt.settings.max_points, "points"),
        body_budget(2 * rt.settings.max_points))  # points and their velocities
    return await run_in_threadpool(_point_values, field_id, request, rt)


def _point_values(field_id: str, request: PointQuery, rt: Runtime) -> Response:
    """The point query's answer (blocking: the field may be decoded from the store)."""
    field_ = rt.field(field_id)
    points = np.asarray(request.points, dtype=float)
    b = field_.bounds
    outside = np.flatnonzero((points[:, 0] < b.xmin) | (points[:, 0] > b.xmax)
                             | (points[:, 1] < b.ymin) | (points[:, 1] > b.ymax))
    if len(outside):
        i = int(outside[0])
        raise ServiceError(422, "out_of_bounds", "Point outside the field",
                           f"points[{i}] ({points[i, 0]:g}, {points[i, 1]:g}) is outside the "
                           f"field's bounds [{b.xmin:g}, {b.ymin:g}, {b.xmax:g}, {b.ymax:g}] "
                           f"({len(outside)} point(s) outside); move them inside",
                           f"/points/{i}")
    velocity = np.zeros_like(points)
    if request.velocities is not None:
        if len(request.velocities) != len(points):
            raise ServiceError(422, "validation_error", "Invalid request",
                               f"give one velocity per point: {len(points)} points but "
                               f"{len(request.velocities)} velocities", "/velocities")
        velocity = np.asarray(request.velocities, dtype=float)
    model = cost_model(request.robot, request.time_weight)
    s = field_.sample(points)
    speed = optimal_speed(s.density, np.sum(s.velocity**2, axis=1) + s.variance, model)
    return JSONResponse({"density": s.density, "velocity": s.velocity, "variance": s.variance,
                         "optimal_speed": speed,
                         "invasiveness_rate": invasiveness_rate(s.density, s.velocity,
                                                                s.variance, velocity)})


@router.post("/roadmaps", status_code=202, response_model=RoadmapStatusOut,
             responses={200: {"model": RoadmapStatusOut, "description": "Already built"}},
             openapi_extra=json_request_body(RoadmapSpec),
             summary="Build a roadmap in the background")
async def build(field_id: str, http_request: Request, rt: Runtime = Depends(runtime)) -> Response:
    """Start building the roadmap for these parameters (202 and a status to poll), or say
    that it is ready (200). Requests for the same roadmap share one build: they answer the
    existing job and take no more room in the queue. Each tenant may have
    ``max_builds_per_tenant`` builds queued or running (429 beyond) and all together
    ``max_builds`` (503 beyond), both with Retry-After; tenants' builds take turns."""
    spec = await read_json(http_request, rt, RoadmapSpec)
    params = roadmap_params(spec, rt.settings, pointer_prefix="")
    job = await run_in_threadpool(rt.request_build, field_id, params)
    body = job_json(job)
    return JSONResponse(body, status_code=200 if job.status == "ready" else 202,
                        headers={"Location": body["href"]})


@router.get("/roadmaps", response_model=list[RoadmapStatusOut],
            summary="Roadmaps of a field")
def list_roadmaps(field_id: str, rt: Runtime = Depends(runtime)) -> Response:
    """Stored roadmaps and builds in progress."""
    rt.field(field_id)
    return JSONResponse([job_json(j) for j in rt.statuses(field_id)])


@router.get("/roadmaps/{roadmap_id}", response_model=RoadmapStatusOut,
            summary="Status of a roadmap build")
def roadmap_status(field_id: str, roadmap_id: str, rt: Runtime = Depends(runtime)) -> Response:
    """queued, building (with progress), ready or failed (with the problem)."""
    rt.field(field_id)
    job = rt.status(field_id, roadmap_id)
    if job is None:
        raise not_found("roadmap", roadmap_id)
    return JSONResponse(job_json(job))
