"""Planning resources of a field: plans, batches, matrices, trees, point queries, roadmaps."""

from __future__ import annotations

from functools import partial
from typing import Any
from urllib.parse import urlencode

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.exceptions import RequestValidationError
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from core import (
    CostMatrix,
    PlanningError,
    PlanResult,
    Roadmap,
    TreeDirection,
    invasiveness_rate,
    optimal_speed,
)
from core.field.timed import TimeDependentField
from core.site import pose_count
from service.bodies import body_limit
from service.convert import (
    check_length,
    cost_model,
    list_length,
    matrix_json,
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
    BODY_OVERHEAD,
    GeoJSONResponse,
    JSONResponse,
    body_budget,
    job_json,
    json_request_body,
    read_json,
    runtime,
)
from service.routes.direct import DirectRoute
from service.nav2 import nav_path_json
from service.runtime import Runtime
from service.schemas import (
    BatchOut,
    BatchRequest,
    MatrixOut,
    MatrixRequest,
    NavPathOut,
    NavPathRequest,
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

# Direct routes: a warm plan is answered in about 2 ms, of which FastAPI resolving the
# route's signature took a seventh (service.routes.direct).
router = APIRouter(prefix="/v1/fields/{field_id}", tags=["planning"], route_class=DirectRoute)

#: Where ``/plan?format=geojson`` (the older way to ask for GeoJSON) now points.
GEOJSON_REDIRECT = {307: {
    "description": "Deprecated `format=geojson`: the same request is to be sent to "
                   "`plan.geojson` (the Location); the method and body are kept",
    "headers": {"Location": {"description": "The plan.geojson operation of the field, "
                                             "with the request's other query parameters",
                             "schema": {"type": "string"}}}}}

#: The plan route's deprecated ``format`` query parameter, as the spec documents it (the
#: route reads it itself: :class:`DirectRoute`).
FORMATS = ("json", "geojson")
_FORMAT_HELP = ("Deprecated: `geojson` answers 307 to `plan.geojson`, which answers the plan "
                "as a GeoJSON Feature")
FORMAT_QUERY = {"in": "query", "name": "format", "required": False, "deprecated": True,
                "description": _FORMAT_HELP,
                "schema": {"type": "string", "enum": list(FORMATS), "default": "json",
                           "title": "Format", "deprecated": True, "description": _FORMAT_HELP}}


@router.post("/plan", response_model=PlanOut, responses=GEOJSON_REDIRECT,
             openapi_extra={**json_request_body(PlanRequest), "parameters": [FORMAT_QUERY]},
             summary="Plan a minimally invasive path")
@body_limit(lambda settings: BODY_OVERHEAD)
async def plan(field_id: str, http_request: Request,
               rt: Runtime = Depends(runtime)) -> Response:
    """Plan from start to goal: waypoints, speed profile, totals, and the naive plan's totals
    on the same roadmap. Builds the roadmap on first use (then cached and persisted). The
    same plan as a GeoJSON Feature: ``POST .../plan.geojson``."""
    format = http_request.query_params.get("format", "json")
    if format not in FORMATS:  # the 422 FastAPI gives a query parameter out of its enum
        raise RequestValidationError([{
            "type": "literal_error", "loc": ("query", "format"), "input": format,
            "msg": "Input should be " + " or ".join(repr(f) for f in FORMATS)}])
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
@body_limit(lambda settings: BODY_OVERHEAD)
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
    profile = profile_request(request.profile)
    return await rt.planning(field_id, request).plan(
        request.start, request.goal, lambda result: response_class(formatter(result, profile)))


#: Poses of a nav_path answer built on the event loop (more: on a heavy thread).
INLINE_NAV_POSES = 1000


@router.post("/plan.nav_path", response_model=NavPathOut,
             openapi_extra=json_request_body(NavPathRequest),
             summary="Plan a minimally invasive path, as a Nav2 nav_msgs/Path")
@body_limit(lambda settings: BODY_OVERHEAD)
async def plan_nav_path(field_id: str, http_request: Request,
                        rt: Runtime = Depends(runtime)) -> Response:
    """The plan of ``POST .../plan`` as nav_msgs/Path JSON for Nav2: ``header`` (frame_id,
    the departure as stamp) and ``poses`` every ``path_density`` m along the path, each
    headed along it and stamped departure + its time on the plan's profile; ``timing`` holds
    each pose's time since departure and speed (for Open-RMF's timed paths), ``totals`` and
    ``roadmap`` are the plan's. At most ``max_nav_poses`` poses (413 beyond)."""
    request = await read_json(http_request, rt, NavPathRequest)
    max_poses = rt.settings.max_nav_poses

    def answer(result: PlanResult) -> Response:
        return JSONResponse(nav_path_json(result, request.path_density, request.frame_id,
                                          max_poses))

    result = await rt.planning(field_id, request).plan(request.start, request.goal,
                                                       lambda result: result)
    # A pose's JSON takes ~10 us to build: a warm plan's few hundred poses are answered on
    # the event loop like its plan, a long or dense path's on a heavy thread.
    if pose_count(result.totals.length, request.path_density) <= INLINE_NAV_POSES:
        return answer(result)
    return await rt.heavy.run(answer, result)


@router.post("/plans", response_model=BatchOut,
             openapi_extra=json_request_body(BatchRequest),
             summary="Plan many start/goal pairs")
@body_limit(lambda settings: body_budget(2 * settings.max_batch))
async def plan_batch(field_id: str, http_request: Request,
                     rt: Runtime = Depends(runtime)) -> Response:
    """Each pair gets its own status: a plan, or the problem detail of why not (one bad
    pair does not fail the batch). Trees are shared: one Dijkstra per distinct goal."""
    request = await read_json(http_request, rt, BatchRequest, partial(
        check_length, key="pairs", limit=rt.settings.max_batch, name="pairs per batch"))
    profile = profile_request(request.profile or request.include_profile)

    def answer(results: list[PlanResult | PlanningError]) -> Response:
        items = []
        for index, result in enumerate(results):
            if isinstance(result, PlanningError):
                status, problem = core_problem(result, f"/pairs/{index}")
                items.append({"status": status, "problem": problem})
            else:
                items.append({"status": 200, "plan": plan_json(result, profile)})
        return JSONResponse({"results": items})

    return await rt.planning(field_id, request).plan_many(
        [(p.start, p.goal) for p in request.pairs], answer)


@router.post("/matrix", response_model=MatrixOut,
             openapi_extra=json_request_body(MatrixRequest),
             summary="Invasiveness and duration matrices, starts x goals")
# starts x goals <= cells bounds starts + goals by cells + 1.
@body_limit(lambda settings: body_budget(settings.max_matrix_cells + 1))
async def matrix(field_id: str, http_request: Request,
                 rt: Runtime = Depends(runtime)) -> Response:
    """Figures of the best path for every [start][goal], null where none exists, at the cost
    of one Dijkstra per distinct goal (or start, if fewer); a repeated or overlapping request
    reuses the trees, links and direct segments it has seen. ``annotations`` chooses which
    figures to return and ``precision`` rounds them, so large matrices stay small."""
    request = await read_json(http_request, rt, MatrixRequest,
                              partial(check_cells, limit=rt.settings.max_matrix_cells))

    def answer(m: CostMatrix, rm: Roadmap) -> Response:
        return JSONResponse({**matrix_json(m, request.annotations, request.precision),
                             "roadmap": roadmap_info(rm)})

    return await rt.planning(field_id, request).matrix(request.starts, request.goals, answer)


def check_cells(data: Any, limit: int) -> None:
    """A 413 problem if a parsed matrix body asks for more than ``limit`` starts x goals."""
    cells = list_length(data, "starts") * list_length(data, "goals")
    if cells > limit:
        raise limit_exceeded("matrix cells (starts x goals)", limit, cells, "/starts")


@router.post("/tree", response_model=TreeOut,
             openapi_extra=json_request_body(TreeRequest),
             summary="The minimally invasive tree from (or to) a point")
@body_limit(lambda settings: BODY_OVERHEAD)
async def tree(field_id: str, http_request: Request,
               rt: Runtime = Depends(runtime)) -> Response:
    """Every roadmap vertex with its parent toward the root, its cost from the root
    (``from_root``, the paper's minimally invasive tree) or to it (``to_root``), and the
    cost per metre of the arc to its parent, for drawing."""
    request = await read_json(http_request, rt, TreeRequest)
    direction = TreeDirection(request.direction.value)
    return await rt.planning(field_id, request).tree(
        request.root, direction, lambda t: _tree_answer(t, direction, request))


def _tree_answer(t, direction: TreeDirection, request: TreeRequest) -> Response:
    """A tree as drawn by clients: points (the root last), parents, costs and the cost per
    metre of each arc to its parent (blocking: arrays of every kept roadmap vertex). Without
    ``max_vertices`` or ``radius`` every roadmap vertex is listed, reached or not."""
    rm = t.roadmap
    n = rm.vertex_count
    if request.max_vertices is None and request.radius is None:
        kept = np.arange(n)
    else:
        kept = t.nearest(request.max_vertices, request.radius)
    rows = np.append(kept, n)  # the root last
    points = np.vstack([rm.vertices[kept], t.root.point[None]])
    position = np.full(n + 1, -1, dtype=np.int64)
    position[rows] = np.arange(len(rows))
    tree_parent = t.parent[rows]
    parent = np.where(tree_parent >= 0, position[np.maximum(tree_parent, 0)], -1)
    cost = np.ascontiguousarray(t.cost[rows])
    body = {"root": t.root.point, "direction": direction.value, "points": points,
            "cost": cost, "reached": t.reached, "roadmap": roadmap_info(rm)}
    include = {name.value for name in request.include}
    if "parent" in include:
        body["parent"] = parent
    if "cost_per_metre" in include:
        per_metre = np.full(len(rows), np.nan)
        child = np.flatnonzero(parent >= 0)
        arc_cost = cost[child] - cost[parent[child]]
        length = np.hypot(*(points[child] - points[parent[child]]).T)
        with np.errstate(divide="ignore", invalid="ignore"):
            per_metre[child] = np.where(length > 0, arc_cost / length, 0.0)
        body["cost_per_metre"] = per_metre
    return JSONResponse(body)


@router.post("/invasiveness", response_model=PointQueryOut,
             openapi_extra=json_request_body(PointQuery),
             summary="Field values, optimal speed and invasiveness at points")
@body_limit(lambda settings: body_budget(2 * settings.max_points))  # points and velocities
async def point_query(field_id: str, http_request: Request,
                      rt: Runtime = Depends(runtime)) -> Response:
    """Density, mean velocity, variance, the optimal speed and the invasiveness rate of a
    robot moving at the given velocities (standing still if none are given)."""
    request = await read_json(http_request, rt, PointQuery, partial(
        check_length, key="points", limit=rt.settings.max_points, name="points"))
    # Decoded (if not cached) in the decode pool, waited for here without a thread.
    field_ = await rt.field_async(field_id)
    return await run_in_threadpool(_point_values, field_, request)


def _point_values(field_: Any, request: PointQuery) -> Response:
    """The point query's answer on the decoded field (blocking: sampling the points)."""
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
    s = (field_.sample_at(points, field_.times[0] if request.at is None else request.at)
         if isinstance(field_, TimeDependentField) else field_.sample(points))
    speed = optimal_speed(s.density, np.sum(s.velocity**2, axis=1) + s.variance, model)
    return JSONResponse({"density": s.density, "velocity": s.velocity, "variance": s.variance,
                         "optimal_speed": speed,
                         "invasiveness_rate": invasiveness_rate(s.density, s.velocity,
                                                                s.variance, velocity)})


@router.post("/roadmaps", status_code=202, response_model=RoadmapStatusOut,
             responses={200: {"model": RoadmapStatusOut, "description": "Already built"}},
             openapi_extra=json_request_body(RoadmapSpec),
             summary="Build a roadmap in the background")
@body_limit(lambda settings: BODY_OVERHEAD)
async def build(field_id: str, http_request: Request,
                rt: Runtime = Depends(runtime)) -> Response:
    """Start building the roadmap for these parameters (202 and a status to poll), or say
    that it is ready (200). Any key of the tenant may: a read key's cold plan builds the
    same roadmap anyway, and both are bounded alike. Requests for the same roadmap share one build: they answer the existing job and
    take no more room in the queue. Each tenant may have ``max_builds_per_tenant`` builds
    queued or running (429 beyond) and all together ``max_builds`` (503 beyond), both with
    Retry-After; tenants' builds take turns. A build runs at most ``max_build_seconds``
    (then it fails, ``build_too_slow``); DELETE on its href cancels it."""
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
    rt.require_field(field_id)  # the 404 only: nothing is decoded
    return JSONResponse([job_json(j) for j in rt.statuses(field_id)])


@router.delete("/roadmaps/{roadmap_id}", status_code=204,
               summary="Cancel a roadmap build")
def cancel_build(field_id: str, roadmap_id: str,
                 rt: Runtime = Depends(runtime)) -> Response:
    """Cancel a build started by POST .../roadmaps that is queued or building: 204, and its
    status becomes failed with the problem ``build_cancelled`` (its work stops within a
    fraction of a second, unless a plan request waits for the same roadmap). A build
    already cancelled or failed: 204, nothing changes. 409 for a roadmap that is ready
    (``roadmap_ready``: stored roadmaps go with their field), one built only for a plan
    request (``build_not_cancellable``) or by another replica (``build_elsewhere``); 404
    for an unknown field or roadmap. Any key of the tenant may (it deletes nothing stored)."""
    rt.cancel_build(field_id, roadmap_id)
    return Response(status_code=204)


@router.get("/roadmaps/{roadmap_id}", response_model=RoadmapStatusOut,
            summary="Status of a roadmap build")
def roadmap_status(field_id: str, roadmap_id: str, rt: Runtime = Depends(runtime)) -> Response:
    """queued, building (with progress), ready or failed (with the problem)."""
    rt.require_field(field_id)  # the 404 only: nothing is decoded
    job = rt.status(field_id, roadmap_id)
    if job is None:
        raise not_found("roadmap", roadmap_id)
    return JSONResponse(job_json(job))
