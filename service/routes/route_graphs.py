"""Nav2 route graphs scored by a field's crowd: the graph comes back as sent, with each edge's
cost and figures (see docs/route-graphs.md)."""

from __future__ import annotations

from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Depends, Query, Request
from starlette.responses import Response

from core import ByteLRUCache, CostModel, FreeSpace, PlanningError
from core.field.timed import is_time_dependent
from core.site import annotate_route_graph, parse_route_graph
from core.site import route_graph as site
from service.bodies import body_limit
from service.problems import ServiceError, query_problem
from service.routes.common import GeoJSONResponse, is_json, media_type, runtime
from service.runtime import Runtime
from service.schemas import RouteGraphOut

router = APIRouter(prefix="/v1/fields/{field_id}", tags=["planning"])

#: The body's media types (a Nav2 graph file is GeoJSON; plain JSON is taken alike).
BODY_TYPES = ("application/geo+json", "application/json")

#: Query parameters whose core errors point at themselves (a plan's body has the speeds
#: under /robot, so core's own pointers for them would be wrong here).
QUERY_PARAMETERS = ("min_speed", "max_speed", "time_weight", "clearance", "cost_scale",
                    "depart_at")

#: Bytes of free spaces kept between requests. A field's free space (its obstacles inflated by
#: the clearance, and their index) took 8-11 ms to make on the warehouse bench's 40 pillars,
#: and its index built anew on each request another 100 ms with a clearance: a warm request
#: reuses both. Keyed by the field's content digest and the clearance, so a snapshot of a
#: time-dependent field shares its field's free space, and so does any tenant with the same
#: field (a free space is geometry only).
FREE_SPACE_BYTES = 64 << 20

_free_spaces: ByteLRUCache[FreeSpace] = ByteLRUCache(FREE_SPACE_BYTES)

_BODY = {"requestBody": {"required": True, "content": {
    kind: {"schema": {"$ref": "#/components/schemas/RouteGraphIn"}} for kind in BODY_TYPES}}}


@router.post("/route_graph", response_class=GeoJSONResponse, response_model=RouteGraphOut,
             openapi_extra=_BODY, summary="Score a Nav2 route graph's edges with the crowd")
@body_limit(lambda settings: settings.max_route_graph_bytes)
async def score_route_graph(
    field_id: str,
    request: Request,
    rt: Runtime = Depends(runtime),
    min_speed: Annotated[float, Query(ge=0.001, le=100.0, description="Robot's least speed, "
                                      "m/s")] = 0.05,
    max_speed: Annotated[float | None, Query(ge=0.001, le=100.0, description="Robot's "
                                             "greatest speed, m/s (default: unbounded; "
                                             "needed if time_weight > 0)")] = None,
    time_weight: Annotated[float, Query(ge=0.0, le=1e6, description="lambda: each edge's "
                                        "objective adds lambda per second of travel")] = 0.0,
    depart_at: Annotated[float | None, Query(ge=-1e12, le=1e12, allow_inf_nan=False,
                                             description="Seconds on a time-dependent "
                                             "field's clock: every edge is scored on the "
                                             "field at this instant (default its first "
                                             "time); a static field ignores it")] = None,
    cost_scale: Annotated[float, Query(gt=0.0, le=1e12, allow_inf_nan=False,
                                       description="Each edge's cost is cost_scale x its "
                                       "objective (to match the units of Nav2's other edge "
                                       "costs)")] = 1.0,
    clearance: Annotated[float, Query(ge=0.0, le=1e3, allow_inf_nan=False,
                                      description="Robot radius, m: an edge whose segment "
                                      "comes closer to an obstacle is blocked")] = 0.0,
) -> Response:
    """Score every edge of a Nav2 route-server graph (the GeoJSON file its
    ``graph_filepath`` names) with this field's crowd, and answer the same document with
    each edge's ``properties.cost`` set to cost_scale x the objective of crossing it from
    its start node to its end node in a straight line at the optimal speed (as Nav2 places
    an edge: by its nodes, never its geometry), and its ``properties.metadata`` gaining
    ``invasiveness``, ``duration`` (s), ``length`` (m), ``mean_speed`` (m/s) and
    ``blocked``. A blocked edge (leaving the field's bounds, or closer than ``clearance``
    to an obstacle) costs 1e30. Directed: A -> B and B -> A are scored apart. Everything
    else in the document is kept as sent."""
    kind = media_type(request)
    if not is_json(kind):
        raise ServiceError(415, "unsupported_media_type", "Unsupported content type",
                           f"send the route graph as application/geo+json or "
                           f"application/json, not {kind!r}")
    try:  # checked before the body is read or the field decoded
        model = CostModel(min_speed=min_speed, max_speed=max_speed, time_weight=time_weight)
    except PlanningError as exc:
        raise query_problem(exc) from None
    body = await request.body()
    field_ = await rt.field_async(field_id)  # decoded off the event loop
    limit = rt.settings.max_route_graph_features

    def work() -> bytes:
        document = _load(body)
        graph = parse_route_graph(document, max_features=limit)
        free = _free_spaces.get_or_compute((field_.digest, float(clearance)),
                                           lambda: FreeSpace(_static(field_), clearance))
        scores = site.score_route_graph(field_, model, graph, clearance, depart_at, free)
        return orjson.dumps(annotate_route_graph(document, graph, scores, cost_scale))

    try:
        content = await rt.heavy.run(work)
    except PlanningError as exc:
        if exc.parameter in QUERY_PARAMETERS:
            raise query_problem(exc) from None
        raise
    return Response(content, media_type="application/geo+json")


def _static(field_: Any) -> Any:
    """A static field with ``field_``'s bounds and obstacles (a time-dependent field's first
    slice: its slices share them)."""
    return field_.slices[0] if is_time_dependent(field_) else field_


def _load(body: bytes) -> Any:
    """The parsed body (orjson), or the 400 problem of malformed JSON."""
    try:
        return orjson.loads(body)
    except orjson.JSONDecodeError as exc:
        raise ServiceError(400, "malformed_json", "Malformed JSON",
                           f"the body is not valid JSON: {exc}", "/") from None
