"""Fields: upload (JSON or .npz), list, read (JSON, or the grids as .npz), delete."""

from __future__ import annotations

import base64
import binascii
import hashlib
import io
import json
import math
import re
import zipfile
from typing import Annotated, Any, Literal

import numpy as np
import orjson
from fastapi import APIRouter, Depends, Header, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from core.roadmap.free_space import check_area
from service.bodies import body_limit
from service.convert import field_record, parse_json_field, parse_npz_field
from service.decoding import check_decodable
from service.problems import ServiceError, not_found
from service.routes.common import (
    JSON_OPTIONS,
    JSONResponse,
    is_json,
    iso,
    job_json,
    media_type,
    refuse_unstorable,
    runtime,
    writable_runtime,
)
from service.runtime import Runtime
from service.schemas import FieldOut, FieldPage, FieldSummaryOut
from service.sites import Site, sites_named_in
from service.store import FieldRecord, FieldSummary

router = APIRouter(prefix="/v1/fields", tags=["fields"])

NPZ_TYPES = ("application/octet-stream", "application/x-npz", "application/zip")
NPZ_MEDIA_TYPE = "application/x-npz"


def summary_json(s: FieldSummary) -> dict[str, Any]:
    ny, nx = s.shape
    xmin, ymin, xmax, ymax = s.bounds
    return {"id": s.id, "name": s.name, "bounds": list(s.bounds), "shape": [ny, nx],
            "spacing": [(xmax - xmin) / (nx - 1), (ymax - ymin) / (ny - 1)],
            "obstacle_count": s.obstacle_count, "created": iso(s.created),
            "href": f"/v1/fields/{s.id}",
            "time_range": None if s.time_range is None else list(s.time_range),
            "period": s.period, "slices": s.slices, "map_id": s.map_id, "frame_id": s.frame_id}


def field_etag(body: dict[str, Any], include: str | None = None) -> str:
    """A strong entity tag of the answer to GET /v1/fields/{id}: the field id, then a digest
    of the metadata and roadmap statuses in ``body`` (a build, its progress or its end
    changes it) and of ``include``. The grids and obstacles need no hashing: the id is
    their content digest."""
    state = {key: value for key, value in body.items() if key not in GRID_PARTS}
    digest = hashlib.sha256(orjson.dumps([state, include])).hexdigest()[:16]
    return f'"{body["id"]}-{digest}"'


#: Parts of a field's answer fixed by its id (a digest of them), left out of its tag.
GRID_PARTS = frozenset(("density", "velocity_x", "velocity_y", "variance", "obstacles"))


def field_answer(s: FieldSummary, rt: Runtime) -> dict[str, Any]:
    """What GET /v1/fields/{id} answers without ``include``: metadata and roadmaps
    (blocking: roadmaps are listed from the store)."""
    return summary_json(s) | {"roadmaps": [job_json(j) for j in rt.statuses(s.id)]}


@router.post(
    "", status_code=201, response_model=FieldSummaryOut,
    responses={200: {"model": FieldSummaryOut, "description": "Already stored (same id)"}},
    # Not marked required: openapi-python-client 0.29 generates an unimportable module for a
    # required body with two media types (its issue 1451). The route requires one anyway.
    openapi_extra={"requestBody": {
        "description": "The field as JSON (FieldUpload), or as an np.savez_compressed archive "
                       "(application/octet-stream) with arrays bounds, density, velocity_x, "
                       "velocity_y, variance and optional 0-d string arrays name and obstacles "
                       "(GeoJSON text)",
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/FieldUpload"}},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}},
    summary="Upload a crowd flow field",
)
@body_limit(lambda settings: settings.max_body_bytes)
async def upload_field(request: Request, rt: Runtime = Depends(writable_runtime)) -> Response:
    """Store a field; its id is a digest of its content, so uploading it again is idempotent
    (201 the first time, 200 after). JSON or a compressed .npz archive."""
    kind = media_type(request)
    body = await request.body()
    if is_json(kind):
        parse = parse_json_field
    elif kind in NPZ_TYPES:
        parse = parse_npz_field
    else:
        raise ServiceError(415, "unsupported_media_type", "Unsupported content type",
                           f"send the field as application/json or application/x-npz, not "
                           f"{kind!r}")
    record = await rt.heavy.run(parse_upload, rt, body, parse)
    created, summary, tag = await run_in_threadpool(store_field, rt, record)
    headers = {"ETag": tag, "Location": f"/v1/fields/{record.id}"}
    return JSONResponse(summary_json(summary), status_code=201 if created else 200,
                        headers=headers)


def parse_upload(rt: Runtime, body: bytes, parse) -> FieldRecord:
    """The record to store of an upload body (blocking): the maps its map_id may name are
    read from the store first, then the body is parsed, in a parse process if it is large."""
    sites = sites_named_in(rt.store, body) if parse is parse_json_field else {}
    return rt.parsing.run(parse_record, body, parse, rt.settings, sites)


def parse_record(body: bytes, parse, settings, sites: dict[str, Site] | None = None
                 ) -> FieldRecord:
    """The record to store of an upload body (blocking: parsing, validation, and the
    obstacles' GeoJSON, which takes ~0.5 s for 200 000 vertices)."""
    field, name, site = parse(body, settings, sites)
    refuse_unstorable(name, "/name", "name")  # (a JSON name is checked by its schema)
    check_area(field.bounds)  # else accepted, and every plan would blame the clearance
    return field_record(field, name, site)


def store_field(rt: Runtime, record: FieldRecord) -> tuple[bool, FieldSummary, str]:
    """Store a field (blocking): whether it is new, its summary as stored (the first upload's
    name and time), and the entity tag GET /v1/fields/{id} now answers with. A field too
    large to decode (over the field cache) is refused with a 413 saying what to change."""
    if record.decoded_bytes is not None:  # (uploads are refused so before being built)
        check_decodable(rt.settings, record.decoded_bytes, None)
    created = rt.put_field(record)
    summary = rt.store.get_summary(record.id)
    assert summary is not None
    return created, summary, field_etag(field_answer(summary, rt))


@router.get("", response_model=FieldPage, summary="List fields")
def list_fields(
    rt: Runtime = Depends(runtime),
    limit: Annotated[int, Query(ge=1, le=1000, description="Page size")] = 50,
    after: Annotated[str | None, Query(max_length=200, description="The `next` cursor of the "
                                       "previous page")] = None,
) -> Response:
    """Fields in upload order, a page at a time; the cursor stays valid even if the field it
    was taken from is deleted."""
    limit = min(limit, rt.settings.max_page)
    position = decode_cursor(after) if after is not None else None
    items = rt.store.list_fields(limit + 1, position)
    more = len(items) > limit
    items = items[:limit]
    return JSONResponse({"items": [summary_json(s) for s in items],
                         "next": encode_cursor(items[-1]) if more else None})


def encode_cursor(summary: FieldSummary) -> str:
    raw = json.dumps([summary.created, summary.id]).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


#: What a cursor's field id may be (ids are content digests in lower-case hex).
CURSOR_ID = re.compile(r"[0-9a-f]{1,64}")


def decode_cursor(cursor: str) -> tuple[float, str]:
    """The (created, id) position a ``next`` cursor stands for, or a 422 naming ``after``
    for anything else: the position goes to the store as it is, so it must be exactly what
    :func:`encode_cursor` writes (a lone surrogate in the id once reached the store's
    encoder and answered 500)."""
    try:
        position = json.loads(base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)))
        if (isinstance(position, list) and len(position) == 2
                and isinstance(position[0], (int, float)) and not isinstance(position[0], bool)
                and math.isfinite(float(position[0])) and isinstance(position[1], str)
                and CURSOR_ID.fullmatch(position[1])):
            return float(position[0]), position[1]
    except (ValueError, TypeError, OverflowError, RecursionError, binascii.Error):
        pass
    raise ServiceError(422, "validation_error", "Invalid request",
                       "after must be the `next` value of a previous page, unchanged",
                       "/after")


@router.get("/{field_id}", response_model=FieldOut, summary="Read a field",
            responses={304: {"description": "Not modified"}})
async def get_field(
    field_id: str,
    rt: Runtime = Depends(runtime),
    include: Annotated[Literal["grids"] | None, Query(description="grids: include the grids "
                                                      "and obstacle geometries (fields of at "
                                                      "most max_json_grid_cells cells; any "
                                                      "field's grids: GET "
                                                      "/v1/fields/{id}/grids.npz)")] = None,
    if_none_match: Annotated[str | None, Header()] = None,
) -> Response:
    """A field's metadata and roadmaps; with ``include=grids`` also its data, encoded in the
    heavy pool (a large field's JSON is many times its grids' size)."""
    summary, body = await run_in_threadpool(summary_answer, rt, field_id)
    tag = field_etag(body, include)
    if if_none_match is not None and _matches(if_none_match, tag):
        return Response(status_code=304, headers={"ETag": tag})
    if include != "grids":
        return JSONResponse(body, headers={"ETag": tag})
    ny, nx = summary.shape
    ny *= summary.slices or 1  # a time-dependent field answers every slice
    limit = rt.settings.max_json_grid_cells
    if ny * nx > limit:
        raise ServiceError(413, "limit_exceeded", "Request exceeds a limit",
                           f"include=grids answers JSON for fields of at most {limit} grid "
                           f"cells (nx * ny; CROWDPATH_MAX_JSON_GRID_CELLS), this one has "
                           f"{ny * nx}: read its grids as .npz from "
                           f"/v1/fields/{field_id}/grids.npz", "/include",
                           limit="grid cells (nx * ny) of a JSON answer", maximum=limit,
                           actual=ny * nx, npz=f"/v1/fields/{field_id}/grids.npz")
    content = await rt.heavy.run(grids_json, rt, field_id, body)
    return Response(content, media_type="application/json", headers={"ETag": tag})


def summary_answer(rt: Runtime, field_id: str) -> tuple[FieldSummary, dict[str, Any]]:
    """A field's summary and its answer without grids, or a 404 (blocking)."""
    summary = rt.store.get_summary(field_id)
    if summary is None:
        raise not_found("field", field_id)
    return summary, field_answer(summary, rt)


def grids_json(rt: Runtime, field_id: str, body: dict[str, Any]) -> bytes:
    """The answer of include=grids, encoded (blocking, CPU-heavy: for the heavy pool)."""
    record = rt.store.get_field(field_id)
    if record is None:  # deleted since its summary was read
        raise not_found("field", field_id)
    body = body | {name: np.ascontiguousarray(grid) for name, grid in record.grids.items()
                   if name != "period"}  # the summary's period is the number
    body["obstacles"] = record.obstacles
    return orjson.dumps(body, option=JSON_OPTIONS)


@router.get("/{field_id}/grids.npz", summary="Download a field as .npz",
            response_class=Response,
            responses={200: {"content": {NPZ_MEDIA_TYPE: {"schema": {
                "type": "string", "format": "binary"}}},
                "description": "An np.savez_compressed archive in the upload's form: "
                               "bounds, density, velocity_x, velocity_y, variance (and any "
                               "other grid, e.g. an estimate's support), name and obstacles "
                               "(GeoJSON text) when the field has them. Uploading it again "
                               "gives the same field id."},
                       304: {"description": "Not modified"}})
async def get_field_npz(
    field_id: str,
    rt: Runtime = Depends(runtime),
    if_none_match: Annotated[str | None, Header()] = None,
) -> Response:
    """A field's grids and obstacles as a compressed .npz archive, built in the heavy pool:
    the form to read any field's data, however large (include=grids is for small ones)."""
    if if_none_match is not None:
        summary = await run_in_threadpool(rt.store.get_summary, field_id)
        if summary is not None and _matches(if_none_match, npz_etag(summary)):
            return Response(status_code=304, headers={"ETag": npz_etag(summary)})
    content, tag = await rt.heavy.run(field_npz, rt, field_id)
    return Response(content, media_type=NPZ_MEDIA_TYPE, headers={
        "ETag": tag, "Content-Disposition": f'attachment; filename="{field_id}.npz"'})


def npz_etag(stored: FieldSummary | FieldRecord) -> str:
    """The entity tag of a stored field's .npz archive. The id fixes the grids and
    obstacles (it is their digest) but not the rest of the archive: the name, and which
    other grids (an estimate's support) the record holds, can change when the field is
    deleted and uploaded again. Every upload has a new ``created`` time, so the tag hashes
    it with the name; the same record always gives the same tag, on every replica."""
    digest = hashlib.sha256(orjson.dumps([stored.name, stored.created])).hexdigest()[:16]
    return f'"{stored.id}-npz-{digest}"'


def field_npz(rt: Runtime, field_id: str) -> tuple[bytes, str]:
    """A stored field as the .npz archive an upload takes, and its tag (blocking). The grids
    are stored as a compressed .npz already: the other arrays are appended to that archive,
    which leaves the grids' compressed entries as they are (compressing a 4M-cell field
    again took 13 s; appending takes a copy)."""
    stored = rt.store.get_field_archive(field_id)
    if stored is None:
        raise not_found("field", field_id)
    record, grids = stored
    arrays: dict[str, np.ndarray] = {"bounds": np.asarray(record.bounds, dtype=np.float64)}
    if record.obstacles:
        arrays["obstacles"] = np.array(json.dumps(record.obstacles))
    if record.name is not None:
        arrays["name"] = np.array(record.name)
    buffer = io.BytesIO(grids)
    buffer.seek(0, io.SEEK_END)
    with zipfile.ZipFile(buffer, "a", zipfile.ZIP_DEFLATED) as archive:
        for name, array in arrays.items():
            with archive.open(f"{name}.npy", "w") as member:
                np.lib.format.write_array(member, array, allow_pickle=False)
    return buffer.getvalue(), npz_etag(record)


def _matches(header: str, tag: str) -> bool:
    """If-None-Match by weak comparison (RFC 9110 13.1.2): ``*``, ``"x"`` or ``W/"x"``."""
    candidates = [t.strip() for t in header.split(",")]
    return "*" in candidates or tag in [c[2:] if c.startswith("W/") else c for c in candidates]


@router.delete("/{field_id}", status_code=204, summary="Delete a field")
def delete_field(field_id: str, rt: Runtime = Depends(writable_runtime)) -> Response:
    """Delete a field with its roadmaps."""
    if not rt.store.delete_field(field_id):
        raise not_found("field", field_id)
    rt.forget(field_id)
    return Response(status_code=204)
