"""The field store on an embedded SQLite file: the default, with nothing to run.

WAL journal, synchronous=FULL and one transaction per write, so an upload that was
acknowledged survives a restart or a crash, and a write that was cut off leaves nothing
half-written behind. Grids are compressed ``.npz`` blobs; roadmaps, derivable and written on
every build, are in the fast raw form of :mod:`service.codec` (older ``.npz`` ones still
read).

Only derived data is ever evicted: a field's roadmaps can be rebuilt from it, so storing one
may delete the field's least recently used roadmaps beyond a cap (in the same transaction);
uploaded fields are deleted only by request.
"""

from __future__ import annotations

import errno
import json
import logging
import sqlite3
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from service.codec import pack_arrays, unpack_arrays
from service.store.base import (
    PROBE_BYTES,
    FieldRecord,
    FieldSummary,
    MAP_COLUMNS,
    MapRecord,
    MapSummary,
    ROADMAP_COLUMNS,
    RoadmapRecord,
    StoreFull,
    field_meta,
    map_record_from_row,
    map_summary_from_row,
    now,
    pack_grids,
    record_from_row,
    roadmap_from_row,
    summary_from_meta,
)

SCHEMA = """
CREATE TABLE IF NOT EXISTS fields (
    tenant TEXT NOT NULL,
    id TEXT NOT NULL,
    name TEXT,
    created REAL NOT NULL,
    meta TEXT NOT NULL,
    grids BLOB NOT NULL,
    PRIMARY KEY (tenant, id)
);
CREATE INDEX IF NOT EXISTS fields_by_created ON fields (tenant, created, id);
CREATE TABLE IF NOT EXISTS roadmaps (
    tenant TEXT NOT NULL,
    key TEXT NOT NULL,
    field_id TEXT NOT NULL,
    params TEXT NOT NULL,
    created REAL NOT NULL,
    vertex_count INTEGER NOT NULL,
    edge_count INTEGER NOT NULL,
    build_seconds REAL NOT NULL,
    arrays BLOB NOT NULL,
    last_used REAL NOT NULL DEFAULT 0,
    PRIMARY KEY (tenant, key),
    FOREIGN KEY (tenant, field_id) REFERENCES fields (tenant, id) ON DELETE CASCADE
);
CREATE INDEX IF NOT EXISTS roadmaps_by_field ON roadmaps (tenant, field_id);
CREATE TABLE IF NOT EXISTS crowdpath_probe (id INTEGER PRIMARY KEY, data BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS maps (
    tenant TEXT NOT NULL,
    id TEXT NOT NULL,
    name TEXT,
    frame_id TEXT NOT NULL,
    created REAL NOT NULL,
    meta TEXT NOT NULL,
    yaml TEXT NOT NULL,
    image BLOB NOT NULL,
    obstacles TEXT NOT NULL,
    PRIMARY KEY (tenant, id)
);
CREATE INDEX IF NOT EXISTS maps_by_created ON maps (tenant, created, id);
"""

log = logging.getLogger("crowdpath")


def is_full(exc: BaseException) -> bool:
    """Whether a SQLite or OS error says there is no room left to write: SQLITE_FULL (a
    full disk, or the database at its ``max_page_count``) or ENOSPC / EDQUOT."""
    if isinstance(exc, sqlite3.Error):
        return (getattr(exc, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL
                or "database or disk is full" in str(exc))
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)

#: Stores written before tenants existed: their rows become the open tenant's.
LEGACY_TENANT = "public"


class SqliteStore:
    """:class:`FieldStore` on a SQLite file ``crowdpath.sqlite3`` in ``data_dir``."""

    def __init__(self, data_dir: Path) -> None:
        data_dir = Path(data_dir)
        data_dir.mkdir(parents=True, exist_ok=True)
        self.path = data_dir / "crowdpath.sqlite3"
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None,
                                   timeout=30.0)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._migrate()
        self._db.executescript(SCHEMA)
        self._add_last_used()

    def _migrate(self) -> None:
        """Give a store from before tenants its tenant columns (one transaction)."""
        columns = [row[1] for row in self._db.execute("PRAGMA table_info(fields)")]
        if not columns or "tenant" in columns:
            return
        self._db.execute("BEGIN IMMEDIATE")
        try:
            self._db.execute("ALTER TABLE fields RENAME TO fields_v0")
            self._db.execute("ALTER TABLE roadmaps RENAME TO roadmaps_v0")
            self._db.execute("DROP INDEX IF EXISTS fields_by_created")
            self._db.execute("DROP INDEX IF EXISTS roadmaps_by_field")
            for statement in SCHEMA.split(";"):
                if statement.strip():
                    self._db.execute(statement)
            self._db.execute("INSERT INTO fields SELECT ?, id, name, created, meta, grids "
                             "FROM fields_v0", (LEGACY_TENANT,))
            self._db.execute("INSERT INTO roadmaps (tenant, key, field_id, params, created, "
                             "vertex_count, edge_count, build_seconds, arrays, last_used) "
                             "SELECT ?, key, field_id, params, created, vertex_count, "
                             "edge_count, build_seconds, arrays, created FROM roadmaps_v0",
                             (LEGACY_TENANT,))
            self._db.execute("DROP TABLE roadmaps_v0")
            self._db.execute("DROP TABLE fields_v0")
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

    def _add_last_used(self) -> None:
        """Give a store from before roadmap eviction its ``last_used`` column, the roadmaps'
        creation time standing in for their last use."""
        columns = [row[1] for row in self._db.execute("PRAGMA table_info(roadmaps)")]
        if "last_used" in columns:
            return
        with self._transaction() as db:
            db.execute("ALTER TABLE roadmaps ADD COLUMN last_used REAL NOT NULL DEFAULT 0")
            db.execute("UPDATE roadmaps SET last_used = created")

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """One write transaction; a write that finds no room raises StoreFull (with the
        SQLite error as its cause), having kept nothing."""
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    yield self._db
                    self._db.execute("COMMIT")
                except BaseException:
                    self._rollback()
                    raise
            except (sqlite3.Error, OSError) as exc:
                if is_full(exc):
                    raise StoreFull(f"the SQLite store has no room to write ({exc})") from exc
                raise

    def _rollback(self) -> None:
        # SQLite rolls a transaction back by itself after some errors, a full disk among
        # them: a ROLLBACK then fails with "no transaction is active", which would hide the
        # error that matters. A failing ROLLBACK is logged, never raised over that error.
        if not self._db.in_transaction:
            return
        try:
            self._db.execute("ROLLBACK")
        except sqlite3.Error:
            log.warning("rolling back a failed SQLite write failed too", exc_info=True)

    def _write(self, statements: list[tuple[str, tuple]]) -> list[int]:
        with self._transaction() as db:
            return [db.execute(sql, args).rowcount for sql, args in statements]

    def _read(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    def put_field(self, tenant: str, record: FieldRecord) -> bool:
        """Store a field unless the tenant has one with its id; True if it was new."""
        meta = field_meta(record)
        (count,) = self._write([(
            "INSERT OR IGNORE INTO fields (tenant, id, name, created, meta, grids) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            (tenant, record.id, record.name, record.created, meta, pack_grids(record.grids)))])
        return count == 1

    def get_field(self, tenant: str, field_id: str) -> FieldRecord | None:
        rows = self._read("SELECT id, name, created, meta, grids FROM fields "
                          "WHERE tenant = ? AND id = ?", (tenant, field_id))
        if not rows:
            return None
        ident, name, created, meta, blob = rows[0]
        return record_from_row(ident, name, created, meta, unpack_arrays(blob))

    def get_field_archive(self, tenant: str,
                          field_id: str) -> tuple[FieldRecord, bytes] | None:
        """A field's record without grids, and its grids as stored: an .npz archive."""
        rows = self._read("SELECT id, name, created, meta, grids FROM fields "
                          "WHERE tenant = ? AND id = ?", (tenant, field_id))
        if not rows:
            return None
        ident, name, created, meta, blob = rows[0]
        return record_from_row(ident, name, created, meta, {}), bytes(blob)

    def get_summary(self, tenant: str, field_id: str) -> FieldSummary | None:
        rows = self._read("SELECT id, name, created, meta FROM fields WHERE tenant = ? AND "
                          "id = ?", (tenant, field_id))
        return summary_from_meta(*rows[0]) if rows else None

    def has_field(self, tenant: str, field_id: str) -> bool:
        """Whether the tenant has the field (reads no column: for a 404 alone)."""
        return bool(self._read("SELECT 1 FROM fields WHERE tenant = ? AND id = ?",
                               (tenant, field_id)))

    def list_fields(self, tenant: str, limit: int,
                    after: tuple[float, str] | None) -> list[FieldSummary]:
        """Fields in upload order, ``limit`` at most, after position (created, id)."""
        if after is None:
            rows = self._read("SELECT id, name, created, meta FROM fields WHERE tenant = ? "
                              "ORDER BY created, id LIMIT ?", (tenant, limit))
        else:
            rows = self._read(
                "SELECT id, name, created, meta FROM fields WHERE tenant = ? AND (created > ? "
                "OR (created = ? AND id > ?)) ORDER BY created, id LIMIT ?",
                (tenant, after[0], after[0], after[1], limit))
        return [summary_from_meta(*r) for r in rows]

    def delete_field(self, tenant: str, field_id: str) -> bool:
        (count,) = self._write([("DELETE FROM fields WHERE tenant = ? AND id = ?",
                                 (tenant, field_id))])
        return count == 1

    def put_roadmap(self, tenant: str, record: RoadmapRecord,
                    keep: int | None = None) -> list[str]:
        """Store a built roadmap of the tenant's field (nothing if the field is gone), as
        just used; with ``keep``, delete in the same transaction the field's least recently
        used roadmaps beyond ``keep`` (never this one). Returns the deleted roadmaps' keys."""
        assert record.vertices is not None and record.edges is not None
        if keep is not None and keep < 1:
            raise ValueError("keep must be >= 1: the roadmap being stored stays")
        blob = pack_arrays({"vertices": record.vertices, "edges": record.edges})
        with self._transaction() as db:
            stored = db.execute(
                "INSERT OR REPLACE INTO roadmaps (tenant, key, field_id, params, created, "
                "vertex_count, edge_count, build_seconds, arrays, last_used) "
                "SELECT ?, ?, ?, ?, ?, ?, ?, ?, ?, ? "
                "WHERE EXISTS (SELECT 1 FROM fields WHERE tenant = ? AND id = ?)",
                (tenant, record.key, record.field_id, json.dumps(record.params),
                 record.created, record.vertex_count, record.edge_count,
                 record.build_seconds, blob, now(), tenant, record.field_id)).rowcount
            if keep is None or not stored:
                return []
            # rowid breaks ties of last_used: a replaced row gets a new, larger one.
            rows = db.execute(
                "DELETE FROM roadmaps WHERE tenant = ? AND field_id = ? AND key != ? "
                "AND key NOT IN (SELECT key FROM roadmaps WHERE tenant = ? AND field_id = ? "
                "AND key != ? ORDER BY last_used DESC, rowid DESC LIMIT ?) RETURNING key",
                (tenant, record.field_id, record.key, tenant, record.field_id, record.key,
                 keep - 1)).fetchall()
            return [key for (key,) in rows]

    def evict_roadmaps(self, count: int) -> list[tuple[str, str]]:
        """Delete up to ``count`` of the least recently used roadmaps of the tenant whose
        stored roadmaps take the most bytes, to make room for a write that found none:
        roadmaps are derived data (built again where they are needed), uploads are not, and
        the tenant that filled the store with them is the one that loses them first.
        Returns the (tenant, key) of those deleted, least recently used first."""
        with self._transaction() as db:
            rows = db.execute(
                "DELETE FROM roadmaps WHERE rowid IN (SELECT rowid FROM roadmaps WHERE "
                "tenant = (SELECT tenant FROM roadmaps GROUP BY tenant ORDER BY "
                "SUM(length(arrays)) DESC, tenant LIMIT 1) ORDER BY last_used, rowid LIMIT ?) "
                "RETURNING tenant, key, last_used", (count,)).fetchall()
        return [(tenant, key) for tenant, key, _ in sorted(rows, key=lambda r: (r[2], r[1]))]

    def touch_roadmap(self, tenant: str, key: str) -> None:
        """Record that a stored roadmap was just used: its field's others go before it."""
        self._write([("UPDATE roadmaps SET last_used = ? WHERE tenant = ? AND key = ?",
                      (now(), tenant, key))])

    def set_build_seconds(self, tenant: str, key: str, seconds: float) -> None:
        """Record the whole build's seconds of a stored roadmap (known only after it was
        written: an explicit build integrates its arc costs next)."""
        self._write([("UPDATE roadmaps SET build_seconds = ? WHERE tenant = ? AND key = ?",
                      (seconds, tenant, key))])

    def get_roadmap(self, tenant: str, key: str) -> RoadmapRecord | None:
        rows = self._read(f"SELECT {ROADMAP_COLUMNS}, arrays FROM roadmaps "
                          "WHERE tenant = ? AND key = ?", (tenant, key))
        return roadmap_from_row(rows[0][:-1], rows[0][-1]) if rows else None

    def list_roadmaps(self, tenant: str, field_id: str) -> list[RoadmapRecord]:
        rows = self._read(f"SELECT {ROADMAP_COLUMNS} FROM roadmaps "
                          "WHERE tenant = ? AND field_id = ? ORDER BY created", (tenant, field_id))
        return [roadmap_from_row(row) for row in rows]

    # -- maps -------------------------------------------------------------------------------
    def put_map(self, tenant: str, record: MapRecord) -> bool:
        """Store an occupancy map unless the tenant has one with its id; True if it was new."""
        (count,) = self._write([(
            "INSERT OR IGNORE INTO maps (tenant, id, name, frame_id, created, meta, yaml, "
            "image, obstacles) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (tenant, record.id, record.name, record.frame_id, record.created,
             json.dumps(record.meta), record.yaml_text, record.image,
             json.dumps(record.obstacles)))])
        return count == 1

    def get_map(self, tenant: str, map_id: str) -> MapRecord | None:
        rows = self._read(f"SELECT {MAP_COLUMNS}, yaml, image, obstacles FROM maps "
                          "WHERE tenant = ? AND id = ?", (tenant, map_id))
        return map_record_from_row(rows[0]) if rows else None

    def get_map_summary(self, tenant: str, map_id: str) -> MapSummary | None:
        rows = self._read(f"SELECT {MAP_COLUMNS} FROM maps WHERE tenant = ? AND id = ?",
                          (tenant, map_id))
        return map_summary_from_row(rows[0]) if rows else None

    def list_maps(self, tenant: str, limit: int,
                  after: tuple[float, str] | None) -> list[MapSummary]:
        """Maps in upload order, ``limit`` at most, after position (created, id)."""
        if after is None:
            rows = self._read(f"SELECT {MAP_COLUMNS} FROM maps WHERE tenant = ? "
                              "ORDER BY created, id LIMIT ?", (tenant, limit))
        else:
            rows = self._read(
                f"SELECT {MAP_COLUMNS} FROM maps WHERE tenant = ? AND (created > ? "
                "OR (created = ? AND id > ?)) ORDER BY created, id LIMIT ?",
                (tenant, after[0], after[0], after[1], limit))
        return [map_summary_from_row(r) for r in rows]

    def delete_map(self, tenant: str, map_id: str) -> bool:
        """Delete a map (fields made on it keep their copy of its bounds and walls)."""
        (count,) = self._write([("DELETE FROM maps WHERE tenant = ? AND id = ?",
                                 (tenant, map_id))])
        return count == 1

    def ping(self) -> None:
        self._read("SELECT 1")

    def probe_write(self) -> None:
        """Write (and commit) then delete a :data:`PROBE_BYTES` row: StoreFull while the
        store has no room, as for any other write."""
        self._write([("INSERT OR REPLACE INTO crowdpath_probe (id, data) VALUES (1, ?)",
                      (bytes(PROBE_BYTES),))])
        self._write([("DELETE FROM crowdpath_probe", ())])

    def close(self) -> None:
        with self._lock:
            self._db.close()

