"""What the service needs from storage, and the records it keeps: one contract, two backends.

:class:`FieldStore` is the protocol; :mod:`service.store.sqlite` implements it on an
embedded SQLite file (the default: nothing to run) and :mod:`service.store.postgres` on a
PostgreSQL database shared by replicas. Both keep the same promises: an acknowledged write
survives a restart or a crash, nothing half-written is ever visible, only derived data
(roadmaps) is ever evicted, and nothing of one tenant's is visible through another's calls.
The contract tests (tests/service/test_store.py) run against both.
"""

from __future__ import annotations

import io
import json
import time
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from service.codec import geojson_positions, unpack_arrays


@dataclass(frozen=True)
class FieldRecord:
    """Stored field: id (content digest), metadata, grids (ny, nx) and obstacle GeoJSON."""

    id: str
    name: str | None
    created: float
    bounds: tuple[float, float, float, float]
    grids: dict[str, np.ndarray]
    obstacles: list[dict[str, Any]]
    #: Memory the field takes once decoded (``CrowdField.nbytes``), in bytes: known from its
    #: metadata, before any grid is read (None: not known, see :func:`decoded_bytes_of`).
    decoded_bytes: int | None = None
    #: The stored occupancy map the field was made on (its bounds, its walls among the
    #: obstacles) and that map's frame, or None (records from before maps too).
    map_id: str | None = None
    frame_id: str | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx); a time-dependent field's grids are (K, ny, nx)."""
        return self.grids["density"].shape[-2:]  # type: ignore[return-value]

    @property
    def times(self) -> np.ndarray | None:
        """A time-dependent field's instants (K,), stored as the grid ``times``; else None."""
        return self.grids.get("times")


@dataclass(frozen=True)
class FieldSummary:
    """A field's metadata without its grids, for listings."""

    id: str
    name: str | None
    created: float
    bounds: tuple[float, float, float, float]
    shape: tuple[int, int]
    obstacle_count: int
    time_range: tuple[float, float] | None = None
    period: float | None = None
    slices: int | None = None
    #: Memory the field takes once decoded, in bytes (``CrowdField.nbytes``; for a record
    #: written before it was kept, estimated from its shape and obstacles the same way).
    decoded_bytes: int = 0
    map_id: str | None = None
    frame_id: str | None = None


@dataclass(frozen=True)
class MapSummary:
    """A stored occupancy map's metadata: ``meta`` holds resolution (m/pixel), origin [x, y]
    (m), width and height (pixels), bounds [xmin, ymin, xmax, ymax] (m), free_area (m^2),
    obstacle_count, mode, unknown and simplify (m or None), as computed at upload."""

    id: str
    name: str | None
    created: float
    frame_id: str
    meta: dict[str, Any]


@dataclass(frozen=True)
class MapRecord:
    """A stored occupancy map: its summary's columns, the map_server YAML text and image
    bytes as uploaded, and its obstacle polygons (GeoJSON geometries, m) as computed."""

    id: str
    name: str | None
    created: float
    frame_id: str
    meta: dict[str, Any]
    yaml_text: str
    image: bytes
    obstacles: list[dict[str, Any]]

    @property
    def summary(self) -> MapSummary:
        return MapSummary(self.id, self.name, self.created, self.frame_id, self.meta)


@dataclass(frozen=True)
class RoadmapRecord:
    """A stored roadmap: its key, field, parameters (JSON object), vertices and edges."""

    key: str
    field_id: str
    params: dict[str, Any]
    created: float
    vertex_count: int
    edge_count: int
    build_seconds: float
    vertices: np.ndarray | None = None
    edges: np.ndarray | None = None


class FieldStore(Protocol):
    """What the service needs from storage; another backend can implement the same.

    Every field and roadmap belongs to a tenant: the same content uploaded by two tenants is
    two records, and nothing of one tenant's is visible through another's calls.
    """

    def put_field(self, tenant: str, record: FieldRecord) -> bool: ...
    def get_field(self, tenant: str, field_id: str) -> FieldRecord | None: ...
    def get_summary(self, tenant: str, field_id: str) -> FieldSummary | None: ...
    def has_field(self, tenant: str, field_id: str) -> bool: ...
    def get_field_archive(self, tenant: str,
                          field_id: str) -> tuple[FieldRecord, bytes] | None: ...
    def list_fields(self, tenant: str, limit: int,
                    after: tuple[float, str] | None) -> list[FieldSummary]: ...
    def delete_field(self, tenant: str, field_id: str) -> bool: ...
    def put_roadmap(self, tenant: str, record: RoadmapRecord,
                    keep: int | None = None) -> list[str]: ...
    def evict_roadmaps(self, count: int) -> list[tuple[str, str]]: ...
    def touch_roadmap(self, tenant: str, key: str) -> None: ...
    def set_build_seconds(self, tenant: str, key: str, seconds: float) -> None: ...
    def get_roadmap(self, tenant: str, key: str) -> RoadmapRecord | None: ...
    def list_roadmaps(self, tenant: str, field_id: str) -> list[RoadmapRecord]: ...
    def put_map(self, tenant: str, record: MapRecord) -> bool: ...
    def get_map(self, tenant: str, map_id: str) -> MapRecord | None: ...
    def get_map_summary(self, tenant: str, map_id: str) -> MapSummary | None: ...
    def list_maps(self, tenant: str, limit: int,
                  after: tuple[float, str] | None) -> list[MapSummary]: ...
    def delete_map(self, tenant: str, map_id: str) -> bool: ...
    def ping(self) -> None: ...
    def probe_write(self) -> None: ...
    def close(self) -> None: ...


class TenantStore:
    """A store seen by one tenant: the FieldStore calls without the tenant argument."""

    def __init__(self, store: FieldStore, tenant: str) -> None:
        self._store, self.tenant = store, tenant

    def __getattr__(self, name: str):
        method = getattr(self._store, name)
        if name in ("ping", "probe_write", "close"):
            return method
        return lambda *args, **kwargs: method(self.tenant, *args, **kwargs)


class StoreUnavailable(Exception):
    """The store cannot be reached or gave no connection in time: retry later (503)."""


class StoreFull(Exception):
    """The store cannot write for lack of space (a full disk, a database at its size limit):
    nothing of the write was kept (507 for an upload; a derived write is kept in memory)."""


#: Bytes :meth:`FieldStore.probe_write` writes: enough to need fresh pages on disk, so that
#: a store with no room left fails it, and small next to any upload.
PROBE_BYTES = 64 << 10


def field_meta(record: FieldRecord) -> str:
    """The JSON metadata column of a field: bounds, shape, obstacles."""
    meta: dict[str, Any] = {"bounds": list(record.bounds), "shape": list(record.shape),
                            "obstacles": record.obstacles}
    if record.decoded_bytes is not None:
        meta["decoded_bytes"] = int(record.decoded_bytes)
    if record.map_id is not None:
        meta["map_id"], meta["frame_id"] = record.map_id, record.frame_id
    times = record.times
    if times is not None:  # a time-dependent field: its time axis, for summaries
        period = record.grids.get("period")
        meta["time_range"] = [float(times[0]), float(times[-1])]
        meta["slices"] = int(len(times))
        meta["period"] = None if period is None else float(np.asarray(period).reshape(-1)[0])
    return json.dumps(meta)


def summary_from_meta(ident: str, name: str | None, created: float, meta: str) -> FieldSummary:
    """A field's summary from its id, name, upload time and metadata column."""
    parsed = json.loads(meta)
    time_range = parsed.get("time_range")
    return FieldSummary(ident, name, created, tuple(parsed["bounds"]), tuple(parsed["shape"]),
                        len(parsed["obstacles"]),
                        None if time_range is None else tuple(time_range),
                        parsed.get("period"), parsed.get("slices"), decoded_bytes_of(parsed),
                        parsed.get("map_id"), parsed.get("frame_id"))


def record_from_row(ident: str, name: str | None, created: float, meta: str,
                    grids: dict[str, np.ndarray]) -> FieldRecord:
    """A field record from its columns and decoded grids."""
    parsed = json.loads(meta)
    return FieldRecord(ident, name, created, tuple(parsed["bounds"]), grids,
                       parsed["obstacles"], decoded_bytes_of(parsed), parsed.get("map_id"),
                       parsed.get("frame_id"))


#: The columns of a map's summary, in the order :class:`MapSummary` takes them.
MAP_COLUMNS = "id, name, created, frame_id, meta"


def map_summary_from_row(row: tuple) -> MapSummary:
    """A map's summary from its :data:`MAP_COLUMNS`."""
    ident, name, created, frame_id, meta = row
    return MapSummary(ident, name, created, frame_id, json.loads(meta))


def map_record_from_row(row: tuple) -> MapRecord:
    """A map's record from its :data:`MAP_COLUMNS`, YAML text, image and obstacles columns."""
    *columns, yaml_text, image, obstacles = row
    summary = map_summary_from_row(tuple(columns))
    return MapRecord(summary.id, summary.name, summary.created, summary.frame_id,
                     summary.meta, yaml_text, bytes(image), json.loads(obstacles))


#: Bytes a decoded field holds per grid node (its four float64 grids) and per cell (its
#: 16 float64 bilinear coefficients): ``CrowdField.grid_nbytes``.
NODE_BYTES, CELL_BYTES = 32, 128
#: Bytes an obstacle vertex and an obstacle polygon count (core.field.crowd.obstacle_nbytes).
VERTEX_BYTES, POLYGON_BYTES = 16, 600


def decoded_nbytes(shape: tuple[int, ...], vertices: int, polygons: int) -> int:
    """Memory a field of grid ``shape`` ((ny, nx), or (K, ny, nx) for K time slices) with
    ``polygons`` obstacles of ``vertices`` vertices in all takes once decoded, in bytes:
    ``CrowdField.nbytes`` (or ``TimeDependentField.nbytes``: each slice's grids and cells,
    the K times, the shared obstacles once), computed without decoding. 0 for a shape that
    is no grid (validation refuses it later)."""
    if len(shape) not in (2, 3) or min(shape) < 1:
        return 0
    slices = int(shape[0]) if len(shape) == 3 else 1
    ny, nx = int(shape[-2]), int(shape[-1])
    grid = NODE_BYTES * ny * nx + CELL_BYTES * max(ny - 1, 0) * max(nx - 1, 0)
    times = 8 * slices if len(shape) == 3 else 0
    return slices * grid + times + VERTEX_BYTES * vertices + POLYGON_BYTES * polygons


def decoded_bytes_of(meta: dict[str, Any]) -> int:
    """A stored field's decoded size from its parsed metadata column: as written at upload,
    or (a record from before it was written) from its shape, slices and obstacles."""
    known = meta.get("decoded_bytes")
    if known is not None:
        return int(known)
    shape = tuple(meta["shape"])
    if meta.get("slices") is not None:
        shape = (int(meta["slices"]), *shape)
    obstacles = meta["obstacles"]
    return decoded_nbytes(shape, sum(geojson_positions(o) for o in obstacles), len(obstacles))




#: The columns of a roadmap's metadata, in the order :func:`roadmap_from_row` reads them.
ROADMAP_COLUMNS = "key, field_id, params, created, vertex_count, edge_count, build_seconds"


def roadmap_from_row(row: tuple, blob: bytes | None = None) -> RoadmapRecord:
    """A roadmap record from its :data:`ROADMAP_COLUMNS` and, if given, its arrays' blob."""
    key, field_id, params, created, vertices, edges, seconds = row
    record = RoadmapRecord(key, field_id, json.loads(params), created, vertices, edges, seconds)
    if blob is None:
        return record
    arrays = unpack_arrays(blob)
    return replace(record, vertices=arrays["vertices"], edges=arrays["edges"])


def pack_grids(grids: dict[str, np.ndarray]) -> bytes:
    """A field's grids, compressed (an upload is written once and may be large)."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **grids)
    return buffer.getvalue()


def now() -> float:
    return time.time()
