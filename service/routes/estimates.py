"""Fields estimated from observed pedestrian tracks."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from core import Cancellation
from core.errors import InvalidParameterError
from core.estimate.timed import TimeEstimate, estimate_over_time
from core.estimate.tracks import (
    MAX_FRAME_INTERVAL,
    MAX_GAP,
    MIN_CELL_SIZE,
    MIN_FRAME_INTERVAL,
    Estimate,
    Tracks,
    estimate_field,
    read_csv,
    read_frames,
    tracks_from_records,
)
from service.bodies import body_limit
from service.convert import check_length, field_record, parse_body, upload_site, with_obstacles
from service.problems import ServiceError, limit_exceeded, not_found
from service.routes.common import JSONResponse, is_json, media_type, writable_runtime
from service.routes.fields import store_field, summary_json
from service.runtime import Runtime
from service.schemas import (
    EstimatedFieldOut,
    EstimateRequest,
    MAP_ID_PATTERN,
    TrackFileFormat,
)
from service.sites import Site, site_of, sites_named_in
from service.store import FieldRecord

router = APIRouter(prefix="/v1", tags=["fields"])

TEXT_TYPES = ("text/plain", "text/csv")

#: Most ``observed`` query parameters: 200 of the longest (`observed=` and two 24-character
#: floats, 60 bytes) are 12 KiB, well inside the default 32 KiB request line and headers
#: (CROWDPATH_MAX_HEADER_BYTES), so that a request the spec allows is not refused 431 by the
#: HTTP protocol before the app sees it. JSON bodies take up to MAX_OBSERVED_INTERVALS.
MAX_QUERY_OBSERVED = 200


def summary(est: Estimate | TimeEstimate) -> dict[str, Any]:
    if isinstance(est, TimeEstimate):
        return summary(est.static) | {
            "bandwidth": est.bandwidth, "slice": est.slice, "period": est.period,
            "static_bandwidth": est.static.bandwidth,
            "slices": [{"time": float(t), "start": i.start, "stop": i.stop,
                        "tracks": i.tracks, "velocity_samples": i.velocity_samples,
                        "duration": i.duration, "fallback": i.fallback}
                       for t, i in zip(est.times, est.info)]}
    return {"bandwidth": est.bandwidth, "tracks": est.tracks, "samples": est.samples,
            "velocity_samples": est.velocity_samples, "duration": est.duration,
            "observed": est.observed.tolist(),
            "prior_variance": est.prior_variance, "cell_size": list(est.field.spacing)}


@router.post(
    "/fields:estimate", status_code=201, response_model=EstimatedFieldOut,
    responses={200: {"model": EstimatedFieldOut, "description": "Already stored (same id)"}},
    openapi_extra={"requestBody": {
        "description": "Tracks as JSON (EstimateRequest), or a file: text/plain in the "
                       "ETH/UCY layout `frame ped_id x y` (give frame_interval), or text/csv "
                       "with a header naming id, t, x, y columns (`format` overrides the "
                       "layout the content type implies). For files, the grid options are "
                       "query parameters. UTF-8 text; bytes that are not are replaced.",
        "content": {"application/json": {"schema": {
            "$ref": "#/components/schemas/EstimateRequest"}},
            # text/plain last, as in the committed (sorted) spec: a generated client sends
            # a file body as the last file type listed (see openapi/client-config.yaml).
            "text/csv": {"schema": {"type": "string", "format": "binary"}},
            "text/plain": {"schema": {"type": "string", "format": "binary"}}}}},
    summary="Estimate a field from pedestrian tracks")
@body_limit(lambda settings: settings.max_body_bytes)
async def estimate(
    request: Request,
    rt: Runtime = Depends(writable_runtime),
    frame_interval: Annotated[float | None, Query(
        ge=MIN_FRAME_INTERVAL, le=MAX_FRAME_INTERVAL,
        description="text/plain files: seconds between annotated frames")] = None,
    header: Annotated[bool, Query(description="text/csv: the first row names the columns "
                                  "(else t,id,x,y)")] = True,
    cell_size: Annotated[float | None, Query(ge=MIN_CELL_SIZE, le=100, description="files: grid "
                                             "spacing, m")] = None,
    bandwidth: Annotated[float | None, Query(gt=0, le=100, description="files: kernel "
                                             "bandwidth, m")] = None,
    window_from: Annotated[float | None, Query(description="files: first time, s")] = None,
    window_to: Annotated[float | None, Query(description="files: end time, s")] = None,
    observed: Annotated[list[str] | None, Query(
        max_length=MAX_QUERY_OBSERVED,
        description="files: when the cameras ran, one `from,to` (s, the tracks' clock) per "
                    "parameter, repeated for several intervals (at most "
                    f"{MAX_QUERY_OBSERVED}, so that the request line fits the header limit; "
                    "more in a JSON body); default: inferred from the samples")] = None,
    max_gap: Annotated[float | None, Query(gt=0, le=1e9, description="files, without "
                                           "observed: a stretch longer than this (s) with no "
                                           f"sample is not observed ({MAX_GAP:g})")] = None,
    name: Annotated[str | None, Query(max_length=200, description="files: label")] = None,
    block_below: Annotated[float | None, Query(ge=0, le=1e6, description="files: turn cells "
                                               "with less support into obstacles")] = None,
    format: Annotated[TrackFileFormat | None, Query(
        description="files: the layout, overriding the one the content type implies "
                    "(text/plain: frames, text/csv: csv)")] = None,
    slice: Annotated[float | None, Query(gt=0, le=1e9, allow_inf_nan=False, description=(
        "files: a time-dependent field with slices this many seconds apart (see "
        "EstimateRequest.slice)"))] = None,
    period: Annotated[float | None, Query(gt=0, le=1e9, allow_inf_nan=False, description=(
        "files, with slice: times wrap around this period, s"))] = None,
    map_id: Annotated[str | None, Query(pattern=MAP_ID_PATTERN, max_length=64, description=(
        "files: a stored occupancy map to estimate on (its bounds, its walls as "
        "obstacles)"))] = None,
) -> Response:
    """Estimate density, mean velocity and variance on a grid (kernel smoothing, bandwidth
    by cross-validation unless given) and store the field like an upload (201, or 200 if
    the same field exists). With `slice` (s) the field is time-dependent: one slice per
    window of that width over the tracks' span (or `period`). The answer says how it was
    estimated."""
    kind = media_type(request)
    body = await request.body()
    if is_json(kind):
        sites = await run_in_threadpool(sites_named_in, rt.store, body)
        options = await rt.heavy.run(rt.parsing.run, _parse_json, body, rt.settings.max_tracks,
                                     sites)
    elif kind in TEXT_TYPES:
        layout = format.value if format else ("csv" if kind == "text/csv" else "frames")
        if layout == "frames" and frame_interval is None:
            raise ServiceError(422, "validation_error", "Invalid request",
                               "an ETH/UCY file needs frame_interval (s between frames, e.g. "
                               "0.4)", "/frame_interval")
        tracks = await rt.heavy.run(rt.parsing.run, _read_file, body, layout, frame_interval,
                                    header)
        site = None
        if map_id is not None:
            record = await run_in_threadpool(rt.store.get_map, map_id)
            if record is None:
                raise not_found("map", map_id)
            site = site_of(record)
        options = {"tracks": tracks, "cell_size": cell_size,
                   "bounds": None if site is None else list(site.bounds), "site": site,
                   "bandwidth": bandwidth, "window": (window_from, window_to), "name": name,
                   "block_below": block_below, "observed": _observed_query(observed),
                   "max_gap": max_gap, "slice": slice, "period": period}
    else:
        raise ServiceError(415, "unsupported_media_type", "Unsupported content type",
                           "send tracks as application/json, text/plain (ETH/UCY frames) or "
                           f"text/csv, not {kind!r}")
    cancellation = Cancellation()  # cancelled by the pool if it answers 504
    est, record = await rt.heavy.run(_estimate_record, options, rt, cancellation,
                                     cancellation=cancellation)
    created, stored, tag = await run_in_threadpool(store_field, rt, record)
    body_out = summary_json(stored) | {"estimate": summary(est)}
    return JSONResponse(body_out, status_code=201 if created else 200,
                        headers={"ETag": tag, "Location": body_out["href"]})


def _parse_json(body: bytes, max_tracks: int,
                sites: dict[str, Site] | None = None) -> dict[str, Any]:
    """An estimate's JSON body as its options, the tracks as arrays (blocking; run in a
    parse process for a large body, so everything here pickles). ``sites``: the maps its
    map_id may name, looked up beforehand."""
    req = parse_body(body, EstimateRequest, lambda data: check_length(
        data, "tracks", max_tracks, "tracks per estimate"))
    site = upload_site(req, sites)
    tracks = tracks_from_records(t.model_dump() for t in req.tracks)
    return {"tracks": tracks, "cell_size": req.cell_size, "site": site,
            "bounds": req.bounds if site is None else list(site.bounds),
            "bandwidth": req.bandwidth,
            "window": tuple(req.window) if req.window else (None, None), "name": req.name,
            "block_below": req.block_below,
            "observed": [i.root for i in req.observed] if req.observed else None,
            "max_gap": req.max_gap, "slice": req.slice, "period": req.period}


def _read_file(body: bytes, layout: str, frame_interval: float | None,
               header: bool) -> Tracks:
    """The tracks of a text file body: ETH/UCY ``frames`` or ``csv`` (blocking; run in a
    parse process for a large body). Bytes that are not UTF-8 are replaced."""
    text = body.decode("utf-8", errors="replace")
    return read_frames(text, frame_interval) if layout == "frames" else read_csv(text, header)


def _observed_query(values: list[str] | None) -> list[list[float]] | None:
    """Repeated ``observed=from,to`` query parameters as [from, to] pairs (s), or the 422
    naming the first that is not two numbers; core checks they are finite and ordered."""
    if not values:
        return None
    pairs = []
    for k, value in enumerate(values):
        try:
            pair = [float(v) for v in value.split(",")]
        except ValueError:
            pair = []
        if len(pair) != 2:
            raise ServiceError(422, "validation_error", "Invalid request",
                               f"observed must be `from,to` (two numbers, s), got {value!r}",
                               f"/observed/{k}")
        pairs.append(pair)
    return pairs


def _estimate_record(options: dict[str, Any], rt: Runtime, cancellation: Cancellation
                     ) -> tuple[Estimate | TimeEstimate, FieldRecord]:
    """The estimate and the record to store (blocking)."""
    est = _estimate(options, rt, cancellation)
    site = options.get("site")
    field = est.field if site is None else with_obstacles(est.field, site.polygons())
    record = field_record(field, options["name"], site)
    record.grids["support"] = np.asarray(est.support)
    return est, record


def _estimate(options: dict[str, Any], rt: Runtime,
              cancellation: Cancellation) -> Estimate | TimeEstimate:
    if options["period"] is not None and options["slice"] is None:
        # A valid period on its own: the combination is refused, not the value's schema.
        raise InvalidParameterError("period applies to a time-dependent estimate: give "
                                    "slice (s) too, or drop period", parameter="period")
    tracks = options["tracks"]
    if len(tracks.ids) > rt.settings.max_tracks:
        raise limit_exceeded("tracks per estimate", rt.settings.max_tracks, len(tracks.ids))
    common = dict(cell_size=options["cell_size"] or 0.5, bounds=options["bounds"],
                  bandwidth=options["bandwidth"], window=options["window"],
                  observed=options["observed"], max_gap=options["max_gap"] or MAX_GAP,
                  block_below=options["block_below"], max_nodes=rt.settings.max_grid_cells,
                  max_kernel_work=rt.settings.max_kernel_work, cancellation=cancellation)
    if options["slice"] is not None:
        return estimate_over_time(tracks, options["slice"], options["period"], **common)
    return estimate_field(tracks, **common)
