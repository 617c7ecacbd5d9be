"""Occupancy maps: upload a Nav2 map_server map (YAML + image), list, read, its obstacles
as GeoJSON, its picture, delete. Fields are put on a map with ``map_id`` (routes/fields.py)."""

from __future__ import annotations

import io
import math
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from PIL import Image
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import FormData, UploadFile
from starlette.exceptions import HTTPException
from starlette.responses import Response

from core.site import read_map
from core.site.occupancy import UNKNOWN_AS
from service.bodies import body_limit
from service.problems import ServiceError, not_found
from service.routes.common import (
    GeoJSONResponse,
    JSONResponse,
    media_type,
    refuse_unstorable,
    runtime,
    writable_runtime,
)
from service.routes.fields import decode_cursor, encode_cursor
from service.runtime import Runtime
from service.schemas import MAX_NAME_LENGTH, MapOut, MapPage
from service.settings import Settings
from service.sites import map_json, map_record
from service.store import MapRecord, MapSummary

router = APIRouter(prefix="/v1/maps", tags=["maps"])

#: Bytes a map upload may spend besides its image's pixels (the YAML, the form's other
#: parts, the image's header and palette).
MAP_BODY_OVERHEAD = 1 << 20
#: Bytes an image may take per pixel: RGBA uncompressed (BMP, PAM); PGM and PNG take less.
MAP_BYTES_PER_PIXEL = 4
#: Most bytes of the YAML part (a map_server YAML is a few hundred bytes).
MAX_YAML_BYTES = 64 << 10


#: A whole map as the spec's example: a 6 x 4 plain (ASCII) PGM with a wall, 0.5 m pixels.
MAP_EXAMPLE = {
    "yaml": "image: example.pgm\nresolution: 0.5\norigin: [0.0, 0.0, 0]\nnegate: 0\n"
            "occupied_thresh: 0.65\nfree_thresh: 0.196\n",
    "image": "P2\n6 4\n255\n255 255 0 255 255 255\n255 255 0 255 255 255\n"
             "255 255 0 255 255 255\n255 255 255 255 255 255\n",
    "frame_id": "map",
}


def map_body_budget(settings: Settings) -> int:
    """The largest map upload body (bytes): the largest image allowed uncompressed, and
    room for the rest (within max_body_bytes, which bounds every route)."""
    return MAP_BODY_OVERHEAD + MAP_BYTES_PER_PIXEL * settings.max_map_pixels


def invalid_part(pointer: str, detail: str) -> ServiceError:
    return ServiceError(422, "validation_error", "Invalid request", f"{pointer}: {detail}",
                        pointer, errors=[{"pointer": pointer, "detail": detail}])


@router.post(
    "", status_code=201, response_model=MapOut,
    responses={200: {"model": MapOut, "description": "Already stored (same id)"}},
    openapi_extra={"requestBody": {"required": True, "content": {"multipart/form-data": {
        "schema": {"$ref": "#/components/schemas/MapUpload"}, "example": MAP_EXAMPLE}}}},
    summary="Upload a Nav2 occupancy map",
)
@body_limit(map_body_budget)
async def upload_map(request: Request, rt: Runtime = Depends(writable_runtime)) -> Response:
    """Store a map_server map: the YAML and the image it names, as multipart/form-data
    parts ``yaml`` and ``image``. It is read by map_server's rules (trinary, scale or raw)
    and its blocked pixels become obstacle polygons, in the heavy pool; the id is a digest
    of the files and options, so uploading it again is idempotent (201, then 200)."""
    kind = media_type(request)
    if kind != "multipart/form-data":
        raise ServiceError(415, "unsupported_media_type", "Unsupported content type",
                           "send the map as multipart/form-data with parts yaml and image "
                           f"(curl -F yaml=@map.yaml -F image=@map.pgm), not {kind!r}")
    try:
        form = await request.form(max_files=2, max_fields=8, max_part_size=MAX_YAML_BYTES)
    except HTTPException as exc:  # starlette's answer to a malformed multipart body
        raise ServiceError(400, "malformed_multipart", "Malformed multipart body",
                           f"the body is not readable multipart/form-data: {exc.detail}"
                           ) from None
    try:
        parts = await read_parts(form)
    finally:
        await form.close()
    record = await rt.heavy.run(map_record, *parts, rt.settings.max_map_pixels)
    created, summary = await run_in_threadpool(store_map, rt, record)
    return JSONResponse(map_json(summary), status_code=201 if created else 200,
                        headers={"Location": f"/v1/maps/{summary.id}"})


async def read_parts(form: FormData) -> tuple[bytes, bytes, str, str, str | None, float | None]:
    """(yaml bytes, image bytes, frame_id, unknown, name, simplify) of an upload's form, or
    the 422 naming the part that is missing or wrong."""
    yaml_bytes = await _file_or_text(form, "yaml", MAX_YAML_BYTES)
    image = await _file_or_text(form, "image", None)  # (a text part: a plain PGM, say)
    frame_id = _text(form, "frame_id", "map")
    if not frame_id:
        raise invalid_part("/frame_id", "frame_id must not be empty")
    unknown = _text(form, "unknown", "obstacle")
    if unknown not in UNKNOWN_AS:
        raise invalid_part("/unknown", f"unknown must be one of {', '.join(UNKNOWN_AS)}, "
                           f"not {unknown!r}")
    name = _text(form, "name", None)
    simplify_text = _text(form, "simplify", None)
    simplify = None
    if simplify_text is not None:
        try:
            simplify = float(simplify_text)
        except ValueError:
            simplify = math.nan
        if not 0 < simplify <= 10:
            raise invalid_part("/simplify", "simplify must be a number of metres in (0, 10], "
                               f"got {simplify_text!r}")
    return yaml_bytes, image, frame_id, unknown, name, simplify


async def _file_or_text(form: FormData, key: str, limit: int | None) -> bytes:
    value = form.get(key)
    if value is None:
        raise invalid_part(f"/{key}", f"the {key} part is required (a file part named "
                           f"{key}: curl -F {key}=@...)")
    data = await value.read() if isinstance(value, UploadFile) else value.encode()
    if not data:
        raise invalid_part(f"/{key}", f"the {key} part is empty")
    if limit is not None and len(data) > limit:
        raise invalid_part(f"/{key}", f"the {key} part takes at most {limit} bytes, got "
                           f"{len(data)}")
    return data


def _text(form: FormData, key: str, default: str | None) -> str | None:
    value = form.get(key)
    if value is None:
        return default
    if not isinstance(value, str):
        raise invalid_part(f"/{key}", f"{key} must be a form field, not a file")
    if len(value) > MAX_NAME_LENGTH:
        raise invalid_part(f"/{key}", f"{key} takes at most {MAX_NAME_LENGTH} characters")
    refuse_unstorable(value, f"/{key}", key)
    return value


def store_map(rt: Runtime, record: MapRecord) -> tuple[bool, MapSummary]:
    """Store a map (blocking): whether it is new, and its summary as stored (the first
    upload's name and time)."""
    created = rt.store.put_map(record)
    summary = rt.store.get_map_summary(record.id)
    assert summary is not None
    return created, summary


@router.get("", response_model=MapPage, summary="List maps")
def list_maps(
    rt: Runtime = Depends(runtime),
    limit: Annotated[int, Query(ge=1, le=1000, description="Page size")] = 50,
    after: Annotated[str | None, Query(max_length=200, description="The `next` cursor of the "
                                       "previous page")] = None,
) -> Response:
    """Maps in upload order, a page at a time (cursors as GET /v1/fields)."""
    limit = min(limit, rt.settings.max_page)
    position = decode_cursor(after) if after is not None else None
    items = rt.store.list_maps(limit + 1, position)
    more = len(items) > limit
    items = items[:limit]
    return JSONResponse({"items": [map_json(s) for s in items],
                         "next": encode_cursor(items[-1]) if more else None})


@router.get("/{map_id}", response_model=MapOut, summary="Read a map")
def get_map(map_id: str, rt: Runtime = Depends(runtime)) -> Response:
    """A map's metadata."""
    summary = rt.store.get_map_summary(map_id)
    if summary is None:
        raise not_found("map", map_id)
    return JSONResponse(map_json(summary))


@router.get("/{map_id}/obstacles.geojson", summary="A map's obstacles as GeoJSON",
            response_class=GeoJSONResponse,
            responses={200: {"content": {"application/geo+json": {"schema": {
                "type": "object"}}}, "description": "A FeatureCollection of Polygon "
                "features (metres, the map's frame), one per blocked region"}})
def get_map_obstacles(map_id: str, rt: Runtime = Depends(runtime)) -> Response:
    """The map's obstacle polygons, which fields made on it take as obstacles."""
    record = rt.store.get_map(map_id)
    if record is None:
        raise not_found("map", map_id)
    features = [{"type": "Feature", "geometry": geometry, "properties": {"index": index}}
                for index, geometry in enumerate(record.obstacles)]
    return GeoJSONResponse({"type": "FeatureCollection", "features": features,
                            "properties": {"map_id": record.id, "frame_id": record.frame_id}})


#: Shades of the picture: free white, occupied black, unknown grey.
FREE_SHADE, OCCUPIED_SHADE, UNKNOWN_SHADE = 255, 0, 205


@router.get("/{map_id}/render.png", summary="Draw a map", response_class=Response,
            responses={200: {"content": {"image/png": {"schema": {
                "type": "string", "format": "binary"}}}, "description": "A PNG picture"}})
async def render_map(map_id: str, rt: Runtime = Depends(runtime)) -> Response:
    """The occupancy picture, one pixel per map pixel, top row up: free white, occupied
    black, unknown grey, scale mode's probabilities in between (drawn in the heavy pool)."""
    record = await run_in_threadpool(rt.store.get_map, map_id)
    if record is None:
        raise not_found("map", map_id)
    content = await rt.heavy.run(map_png, record)
    return Response(content, media_type="image/png")


def map_png(record: MapRecord) -> bytes:
    """The PNG of a stored map's occupancy (blocking: decodes the stored image again)."""
    occupancy = read_map(record.yaml_text, record.image, record.meta["unknown"])
    values = np.flipud(occupancy.values).astype(np.int16)  # image row 0 is the top
    shades = np.where(values < 0, UNKNOWN_SHADE,
                      FREE_SHADE - (values * (FREE_SHADE - OCCUPIED_SHADE)) // 100)
    buffer = io.BytesIO()
    Image.fromarray(shades.astype(np.uint8), "L").save(buffer, format="PNG")
    return buffer.getvalue()


@router.delete("/{map_id}", status_code=204, summary="Delete a map")
def delete_map(map_id: str, rt: Runtime = Depends(writable_runtime)) -> Response:
    """Delete a map; fields made on it stay (they hold its bounds and walls)."""
    if not rt.store.delete_map(map_id):
        raise not_found("map", map_id)
    return Response(status_code=204)


