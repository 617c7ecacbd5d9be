"""Nav2's inputs from a field: the speed mask of its speed filter. (A plan as nav_msgs/Path
is a planning route: ``POST .../plan.nav_path`` in :mod:`service.routes.planning`.)"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query
from starlette.responses import Response

from core import CostModel
from core.field.timed import TimeDependentField
from core.site import speed_mask
from core.site.speed_mask import mask_shape
from service.nav2 import speed_mask_zip
from service.problems import ServiceError
from service.routes.common import runtime
from service.runtime import Runtime

router = APIRouter(prefix="/v1/fields/{field_id}", tags=["nav2"])

ZIP_MEDIA_TYPE = "application/zip"


@router.get("/speed_mask.zip", summary="A speed mask for Nav2's speed filter",
            response_class=Response,
            responses={200: {"content": {ZIP_MEDIA_TYPE: {"schema": {
                "type": "string", "format": "binary"}}},
                "description": "A zip of speed_mask.pgm (8-bit binary PGM, row 0 the top), "
                               "speed_mask.yaml (its map_server YAML, mode scale) and "
                               "filter_info.yaml (the CostmapFilterInfo server's parameters: "
                               "type 1, base 0, multiplier 1)"}})
async def get_speed_mask(
    field_id: str,
    max_speed: Annotated[float, Query(ge=0.001, le=100.0, allow_inf_nan=False, examples=[1.5],
                                      description=(
        "The robot's maximum speed, m/s: the 100 % of the mask (at least min_speed)"))],
    rt: Runtime = Depends(runtime),
    min_speed: Annotated[float, Query(ge=0.001, le=100.0, allow_inf_nan=False, description=(
        "The robot's minimum speed, m/s (0.05): v* is clamped to [min_speed, max_speed]"))]
        = 0.05,
    resolution: Annotated[float | None, Query(gt=0.0, le=1e6, allow_inf_nan=False,
                                              examples=[0.5], description=(
        "Cell side, m (default: the field's grid spacing, the smaller of dx and dy); at most "
        "max_mask_pixels cells (413 beyond)"))] = None,
    depart_at: Annotated[float | None, Query(ge=-1e12, le=1e12, allow_inf_nan=False,
                                             description=(
        "Seconds on a time-dependent field's clock: the mask of its snapshot then (default "
        "its first time). A static field accepts and ignores it."))] = None,
) -> Response:
    """Each cell holds the optimal speed v* = sqrt(|mu|^2 + s2) at its centre (clamped to
    the robot's limits) in percent of ``max_speed``, rounded, 1..100 (Nav2's speed filter
    reads 0 as no limit); cells whose centre is in an obstacle hold 0. The PGM's pixels are
    chosen so that map_server, in scale mode with thresholds 0 and 1, reads each cell back
    as exactly that percentage; the YAML's origin is the field's lower-left corner. Built in
    the heavy pool."""
    if min_speed > max_speed:
        raise ServiceError(422, "invalid_parameter", "Invalid parameter",
                           f"max_speed ({max_speed:g} m/s) must be at least min_speed "
                           f"({min_speed:g} m/s)", "/max_speed")
    model = CostModel(min_speed=min_speed, max_speed=max_speed)
    field_ = await rt.field_async(field_id)
    if resolution is None:
        resolution = min(field_.spacing)
    width, height = field_.bounds.width, field_.bounds.height
    limit = rt.settings.max_mask_pixels
    # Each side has at least one cell, so a side over the limit is over it in all; checked
    # in floats first, since a tiny resolution (5e-324) makes the sides infinite.
    if max(width, height) / resolution <= limit:
        ny, nx = mask_shape(width, height, resolution)
        cells = nx * ny
    else:
        estimate = width / resolution * (height / resolution)  # may be inf
        cells = int(estimate) if estimate < 2.0**63 else 2**63 - 1
    if cells > limit:
        raise ServiceError(413, "limit_exceeded", "Request exceeds a limit",
                           f"a speed mask is limited to {limit} cells (max_mask_pixels), "
                           f"this one would have about {cells} at resolution {resolution:g} "
                           "m; ask for a coarser resolution", "/resolution",
                           limit="max_mask_pixels", maximum=limit, actual=cells)
    del field_  # not held while queued: the cache may evict it meanwhile
    content = await rt.heavy.run(_mask_zip, rt, field_id, model, resolution, depart_at)
    return Response(content, media_type=ZIP_MEDIA_TYPE, headers={
        "Content-Disposition": f'attachment; filename="{field_id}_speed_mask.zip"'})


def _mask_zip(rt: Runtime, field_id: str, model: CostModel, resolution: float,
              depart_at: float | None) -> bytes:
    """The speed mask archive of a field (blocking: a snapshot, the sampling, the zip)."""
    field_ = rt.field(field_id)
    if isinstance(field_, TimeDependentField):
        field_ = field_.at(field_.times[0] if depart_at is None else depart_at)
    return speed_mask_zip(speed_mask(field_, model, resolution))
