"""Occupancy maps between their upload, their stored record and the fields made on them.

An upload (a map_server YAML and image, and options) is read by :mod:`core.site` into an
occupancy grid and its obstacle polygons once, at upload; the record keeps the files as
given and the polygons as GeoJSON. A field made on a map (``map_id``) takes a
:class:`Site`: the map's bounds and polygons, plain data that pickles into a parse process.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any

import shapely
import shapely.geometry

from core.errors import InvalidMapError
from core.site import blocked_polygons, read_map
from service.problems import not_found
from service.store import MapRecord, MapSummary, now


def map_digest(yaml_bytes: bytes, image: bytes, frame_id: str, unknown: str,
               simplify: float | None) -> str:
    """A map's id: sha256 over its YAML bytes, image bytes, frame_id and unknown option
    (and simplify, when given: it changes the obstacles), each part length-prefixed so that
    no two uploads run together, truncated to 32 hex digits as field ids are."""
    hasher = hashlib.sha256(b"crowdpath-map-v1")
    parts = [yaml_bytes, image, frame_id.encode(), unknown.encode()]
    if simplify is not None:
        parts.append(repr(float(simplify)).encode())
    for part in parts:
        hasher.update(len(part).to_bytes(8, "little"))
        hasher.update(part)
    return hasher.hexdigest()[:32]


def map_record(yaml_bytes: bytes, image: bytes, frame_id: str, unknown: str,
               name: str | None, simplify: float | None, max_pixels: int) -> MapRecord:
    """The record to store of a map upload (blocking, CPU-heavy: decoding the image and
    polygonising its blocked pixels; the warehouse map takes ~0.4 s). core's errors
    (invalid_map naming the key or the image, limit_exceeded over ``max_pixels``) pass."""
    occupancy = read_map(yaml_bytes, image, unknown, max_pixels=max_pixels)
    try:  # (kept as text: a YAML in UTF-16, which PyYAML reads too, would not be)
        yaml_text = yaml_bytes.decode("utf-8")
    except UnicodeDecodeError:
        raise InvalidMapError("the map YAML must be UTF-8 text (map_saver writes it so)",
                              parameter="yaml") from None
    polygons = blocked_polygons(occupancy.blocked, occupancy.resolution, occupancy.origin,
                                simplify)
    meta = {"resolution": occupancy.resolution, "origin": list(occupancy.origin),
            "width": occupancy.width, "height": occupancy.height,
            "bounds": list(occupancy.bounds), "free_area": occupancy.free_area,
            "obstacle_count": len(polygons), "mode": occupancy.mode, "unknown": unknown,
            "simplify": simplify}
    obstacles = [shapely.geometry.mapping(p) for p in polygons]
    return MapRecord(map_digest(yaml_bytes, image, frame_id, unknown, simplify), name, now(),
                     frame_id, meta, yaml_text, image,
                     _plain(obstacles))


def _plain(value: Any) -> Any:
    """GeoJSON of shapely's mapping (tuples) as lists, as the store gives it back."""
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


@dataclass(frozen=True)
class Site:
    """What a field made on a map takes from it: its id, frame, bounds (m) and obstacle
    polygons (GeoJSON geometries, m)."""

    map_id: str
    frame_id: str
    bounds: tuple[float, float, float, float]
    obstacles: list[dict[str, Any]]

    def polygons(self) -> list[shapely.Polygon]:
        return [shapely.geometry.shape(o) for o in self.obstacles]


def site_of(record: MapRecord) -> Site:
    return Site(record.id, record.frame_id, tuple(record.meta["bounds"]),  # type: ignore[arg-type]
                record.obstacles)


#: A map_id in a raw JSON body: found before the body is parsed (in a parse process,
#: which has no store), so that the map can go with it.
MAP_ID_IN_BODY = re.compile(rb'"map_id"\s*:\s*"([0-9a-f]{1,64})"')


def sites_named_in(store: Any, body: bytes) -> dict[str, Site]:
    """The stored maps (of the store's tenant) whose ids a JSON body's ``map_id`` may name
    (blocking: a store read per candidate, usually none or one). Ids the tenant has no map
    of are left out: the parse answers their 404 once the body is valid."""
    if b'"map_id"' not in body:
        return {}
    sites = {}
    for candidate in {m.decode() for m in MAP_ID_IN_BODY.findall(body)[:4]}:
        record = store.get_map(candidate)
        if record is not None:
            sites[candidate] = site_of(record)
    return sites


def require_site(sites: dict[str, Site] | None, map_id: str) -> Site:
    """The site of ``map_id`` among those looked up, or the 404 of an unknown map."""
    site = (sites or {}).get(map_id)
    if site is None:
        raise not_found("map", map_id)
    return site


def map_json(summary: MapSummary) -> dict[str, Any]:
    """A map's answer (POST, GET one, each item of the listing)."""
    meta = summary.meta
    return {"id": summary.id, "name": summary.name, "frame_id": summary.frame_id,
            "resolution": meta["resolution"], "origin": meta["origin"],
            "width": meta["width"], "height": meta["height"], "bounds": meta["bounds"],
            "free_area": meta["free_area"], "obstacles": meta["obstacle_count"],
            "mode": meta["mode"], "unknown": meta["unknown"], "created": _iso(summary.created),
            "href": f"/v1/maps/{summary.id}"}


def _iso(timestamp: float) -> str:
    return datetime.fromtimestamp(timestamp, timezone.utc).isoformat().replace("+00:00", "Z")
