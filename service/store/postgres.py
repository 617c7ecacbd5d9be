"""The field store on PostgreSQL, shared by every replica of the service.

Selected by ``CROWDPATH_DATABASE_URL``. The schema is created and migrated at start-up in
one transaction under an advisory lock, so replicas that start together neither race nor
half-migrate. Every write is one transaction (committed with PostgreSQL's default
``synchronous_commit``: an acknowledged write is on disk), so nothing half-written is ever
visible. Arrays are ``bytea`` values in the fast raw form of :mod:`service.codec`, stored
without TOAST compression (``STORAGE EXTERNAL``): float arrays barely compress, and trying
costs time on every write.

A delete announces itself with ``NOTIFY crowdpath_fields`` in its own transaction, so every
replica that listens learns of it exactly when it becomes true.
"""

from __future__ import annotations

import json
from contextlib import contextmanager
from typing import Iterator

import psycopg
from psycopg_pool import ConnectionPool, PoolTimeout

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
    StoreUnavailable,
    field_meta,
    map_record_from_row,
    map_summary_from_row,
    now,
    pack_grids,
    record_from_row,
    roadmap_from_row,
    summary_from_meta,
)

#: The advisory lock key under which the schema is migrated (any constant shared by all
#: replicas; "crowdpath" in ASCII).
MIGRATION_LOCK = 0x63726F7764706174

#: The channel on which deletes are announced: payload "tenant field_id" (JSON).
FIELDS_CHANNEL = "crowdpath_fields"

#: Schema versions, applied in order; each runs once, inside the migration transaction.
MIGRATIONS: list[str] = [
    """
    CREATE TABLE fields (
        tenant TEXT NOT NULL,
        id TEXT NOT NULL,
        name TEXT,
        created DOUBLE PRECISION NOT NULL,
        meta TEXT NOT NULL,
        grids BYTEA NOT NULL,
        PRIMARY KEY (tenant, id)
    );
    CREATE INDEX fields_by_created ON fields (tenant, created, id);
    CREATE TABLE roadmaps (
        tenant TEXT NOT NULL,
        key TEXT NOT NULL,
        field_id TEXT NOT NULL,
        params TEXT NOT NULL,
        created DOUBLE PRECISION NOT NULL,
        vertex_count INTEGER NOT NULL,
        edge_count INTEGER NOT NULL,
        build_seconds DOUBLE PRECISION NOT NULL,
        arrays BYTEA NOT NULL,
        last_used DOUBLE PRECISION NOT NULL,
        PRIMARY KEY (tenant, key),
        FOREIGN KEY (tenant, field_id) REFERENCES fields (tenant, id) ON DELETE CASCADE
    );
    CREATE INDEX roadmaps_by_field ON roadmaps (tenant, field_id, last_used);
    ALTER TABLE fields ALTER COLUMN grids SET STORAGE EXTERNAL;
    ALTER TABLE roadmaps ALTER COLUMN arrays SET STORAGE EXTERNAL;
    """,
    # Build claims of service.cluster: one row per roadmap being built somewhere.
    """
    CREATE TABLE builds (
        tenant TEXT NOT NULL,
        key TEXT NOT NULL,
        field_id TEXT NOT NULL,
        params TEXT NOT NULL,
        owner TEXT NOT NULL,
        lease_until TIMESTAMPTZ NOT NULL,
        status TEXT NOT NULL,
        progress DOUBLE PRECISION NOT NULL,
        stage TEXT,
        error TEXT,
        started DOUBLE PRECISION NOT NULL,
        PRIMARY KEY (tenant, key)
    );
    """,
    # The row PostgresStore.probe_write writes to learn whether the disk has room again.
    """
    CREATE TABLE crowdpath_probe (id INTEGER PRIMARY KEY, data BYTEA NOT NULL);
    ALTER TABLE crowdpath_probe ALTER COLUMN data SET STORAGE EXTERNAL;
    """,
    # An explicit build accepted (202) on one replica for a build another replica runs:
    # the builder completes it even if the plan that began it gives up.
    """
    ALTER TABLE builds ADD COLUMN wanted BOOLEAN NOT NULL DEFAULT false;
    """,
    # Occupancy maps (Nav2 map_server YAML and image) that fields are made on.
    """
    CREATE TABLE maps (
        tenant TEXT NOT NULL,
        id TEXT NOT NULL,
        name TEXT,
        frame_id TEXT NOT NULL,
        created DOUBLE PRECISION NOT NULL,
        meta TEXT NOT NULL,
        yaml TEXT NOT NULL,
        image BYTEA NOT NULL,
        obstacles TEXT NOT NULL,
        PRIMARY KEY (tenant, id)
    );
    CREATE INDEX maps_by_created ON maps (tenant, created, id);
    """,
]


class PostgresStore:
    """:class:`service.store.FieldStore` on a PostgreSQL database, through a connection pool.

    ``pool_size`` bounds the connections of this process; a request that waits longer than
    ``wait_seconds`` for one, or finds the server unreachable, raises StoreUnavailable
    (503 with Retry-After), and the pool reconnects by itself once the server is back.
    """

    def __init__(self, url: str, pool_size: int = 8, wait_seconds: float = 5.0) -> None:
        self.url = url
        self._pool = ConnectionPool(url, min_size=1, max_size=pool_size, timeout=wait_seconds,
                                    kwargs={"connect_timeout": max(int(wait_seconds), 1)},
                                    check=ConnectionPool.check_connection, open=False,
                                    name="crowdpath")
        self._pool.open(wait=False)
        with self.transaction() as conn:
            migrate(conn)

    @contextmanager
    def transaction(self) -> Iterator[psycopg.Connection]:
        """A pooled connection inside one transaction (committed when the block ends);
        outages become StoreUnavailable."""
        try:
            with self._pool.connection() as conn:
                with conn.transaction():
                    yield conn
        except PoolTimeout as exc:
            raise StoreUnavailable("no database connection came free in time") from exc
        except psycopg.errors.DiskFull as exc:  # an OperationalError, but not an outage
            raise StoreFull(f"the database has no room to write ({exc.sqlstate}: "
                            f"{str(exc).strip()})") from exc
        except psycopg.OperationalError as exc:
            reason = exc.sqlstate or "no connection"
            raise StoreUnavailable(f"the database does not answer ({reason})") from exc

    def _rows(self, sql: str, args: tuple = (), binary: bool = False) -> list[tuple]:
        with self.transaction() as conn:
            return conn.execute(sql, args, binary=binary).fetchall()

    # -- fields -------------------------------------------------------------------------------
    def put_field(self, tenant: str, record: FieldRecord) -> bool:
        """Store a field unless the tenant has one with its id; True if it was new."""
        with self.transaction() as conn:
            cursor = conn.execute(
                "INSERT INTO fields (tenant, id, name, created, meta, grids) "
                "VALUES (%s, %s, %s, %s, %s, %s) ON CONFLICT DO NOTHING",
                (tenant, record.id, record.name, record.created, field_meta(record),
                 pack_grids(record.grids)))
            return cursor.rowcount == 1

    def get_field(self, tenant: str, field_id: str) -> FieldRecord | None:
        rows = self._rows("SELECT id, name, created, meta, grids FROM fields "
                          "WHERE tenant = %s AND id = %s", (tenant, field_id), binary=True)
        if not rows:
            return None
        ident, name, created, meta, blob = rows[0]
        return record_from_row(ident, name, created, meta, unpack_arrays(blob))

    def get_field_archive(self, tenant: str,
                          field_id: str) -> tuple[FieldRecord, bytes] | None:
        """A field's record without grids, and its grids as stored: an .npz archive."""
        rows = self._rows("SELECT id, name, created, meta, grids FROM fields "
                          "WHERE tenant = %s AND id = %s", (tenant, field_id), binary=True)
        if not rows:
            return None
        ident, name, created, meta, blob = rows[0]
        return record_from_row(ident, name, created, meta, {}), bytes(blob)

    def get_summary(self, tenant: str, field_id: str) -> FieldSummary | None:
        rows = self._rows("SELECT id, name, created, meta FROM fields WHERE tenant = %s AND "
                          "id = %s", (tenant, field_id))
        return summary_from_meta(*rows[0]) if rows else None

    def has_field(self, tenant: str, field_id: str) -> bool:
        """Whether the tenant has the field (reads no column: for a 404 alone)."""
        return bool(self._rows("SELECT 1 FROM fields WHERE tenant = %s AND id = %s",
                               (tenant, field_id)))

    def list_fields(self, tenant: str, limit: int,
                    after: tuple[float, str] | None) -> list[FieldSummary]:
        """Fields in upload order, ``limit`` at most, after position (created, id)."""
        if after is None:
            rows = self._rows("SELECT id, name, created, meta FROM fields WHERE tenant = %s "
                              "ORDER BY created, id LIMIT %s", (tenant, limit))
        else:
            rows = self._rows(
                "SELECT id, name, created, meta FROM fields WHERE tenant = %s AND "
                "(created, id) > (%s, %s) ORDER BY created, id LIMIT %s",
                (tenant, after[0], after[1], limit))
        return [summary_from_meta(*row) for row in rows]

    def delete_field(self, tenant: str, field_id: str) -> bool:
        """Delete a field and its roadmaps, and announce it to every listening replica."""
        with self.transaction() as conn:
            deleted = conn.execute("DELETE FROM fields WHERE tenant = %s AND id = %s",
                                   (tenant, field_id)).rowcount == 1
            if deleted:  # claims on its roadmaps too (a failed one would stay reported)
                conn.execute("DELETE FROM builds WHERE tenant = %s AND field_id = %s",
                             (tenant, field_id))
                conn.execute("SELECT pg_notify(%s, %s)",
                             (FIELDS_CHANNEL, json.dumps([tenant, field_id])))
            return deleted

    # -- roadmaps -----------------------------------------------------------------------------
    def put_roadmap(self, tenant: str, record: RoadmapRecord,
                    keep: int | None = None) -> list[str]:
        """Store a built roadmap of the tenant's field (nothing if the field is gone), as
        just used; with ``keep``, delete in the same transaction the field's least recently
        used roadmaps beyond ``keep`` (never this one). Returns the deleted roadmaps' keys."""
        assert record.vertices is not None and record.edges is not None
        if keep is not None and keep < 1:
            raise ValueError("keep must be >= 1: the roadmap being stored stays")
        blob = pack_arrays({"vertices": record.vertices, "edges": record.edges})
        with self.transaction() as conn:
            stored = conn.execute(
                "INSERT INTO roadmaps (tenant, key, field_id, params, created, vertex_count, "
                "edge_count, build_seconds, arrays, last_used) "
                "SELECT %s, %s, %s, %s, %s, %s, %s, %s, %s, %s WHERE EXISTS "
                "(SELECT 1 FROM fields WHERE tenant = %s AND id = %s) "
                "ON CONFLICT (tenant, key) DO UPDATE SET params = EXCLUDED.params, "
                "created = EXCLUDED.created, vertex_count = EXCLUDED.vertex_count, "
                "edge_count = EXCLUDED.edge_count, build_seconds = EXCLUDED.build_seconds, "
                "arrays = EXCLUDED.arrays, last_used = EXCLUDED.last_used",
                (tenant, record.key, record.field_id, json.dumps(record.params),
                 record.created, record.vertex_count, record.edge_count,
                 record.build_seconds, blob, now(), tenant, record.field_id)).rowcount
            if keep is None or not stored:
                return []
            rows = conn.execute(
                "DELETE FROM roadmaps WHERE tenant = %s AND field_id = %s AND key <> %s "
                "AND key NOT IN (SELECT key FROM roadmaps WHERE tenant = %s AND field_id = %s "
                "AND key <> %s ORDER BY last_used DESC, key LIMIT %s) RETURNING key, last_used",
                (tenant, record.field_id, record.key, tenant, record.field_id, record.key,
                 keep - 1)).fetchall()
            return [key for key, _ in sorted(rows, key=lambda row: (row[1], row[0]))]

    def evict_roadmaps(self, count: int) -> list[tuple[str, str]]:
        """Delete up to ``count`` of the least recently used roadmaps of the tenant whose
        stored roadmaps take the most bytes, to make room for a write that found none:
        roadmaps are derived data (built again where they are needed), uploads are not, and
        the tenant that filled the store with them is the one that loses them first.
        Returns the (tenant, key) of those deleted, least recently used first."""
        with self.transaction() as conn:
            rows = conn.execute(
                "DELETE FROM roadmaps WHERE (tenant, key) IN (SELECT tenant, key FROM "
                "roadmaps WHERE tenant = (SELECT tenant FROM roadmaps GROUP BY tenant ORDER BY "
                "SUM(octet_length(arrays)) DESC, tenant LIMIT 1) ORDER BY last_used, key "
                "LIMIT %s) RETURNING tenant, key, last_used", (count,)).fetchall()
        return [(tenant, key) for tenant, key, _ in sorted(rows, key=lambda r: (r[2], r[1]))]

    def touch_roadmap(self, tenant: str, key: str) -> None:
        """Record that a stored roadmap was just used: its field's others go before it."""
        with self.transaction() as conn:
            conn.execute("UPDATE roadmaps SET last_used = %s WHERE tenant = %s AND key = %s",
                         (now(), tenant, key))

    def set_build_seconds(self, tenant: str, key: str, seconds: float) -> None:
        """Record the whole build's seconds of a stored roadmap (known only after it was
        written: an explicit build integrates its arc costs next)."""
        with self.transaction() as conn:
            conn.execute("UPDATE roadmaps SET build_seconds = %s WHERE tenant = %s AND "
                         "key = %s", (seconds, tenant, key))

    def get_roadmap(self, tenant: str, key: str) -> RoadmapRecord | None:
        rows = self._rows(f"SELECT {ROADMAP_COLUMNS}, arrays FROM roadmaps "
                          "WHERE tenant = %s AND key = %s", (tenant, key), binary=True)
        return roadmap_from_row(rows[0][:-1], rows[0][-1]) if rows else None

    def list_roadmaps(self, tenant: str, field_id: str) -> list[RoadmapRecord]:
        rows = self._rows(f"SELECT {ROADMAP_COLUMNS} FROM roadmaps "
                          "WHERE tenant = %s AND field_id = %s ORDER BY created",
                          (tenant, field_id))
        return [roadmap_from_row(row) for row in rows]

    # -- maps -------------------------------------------------------------------------------
    def put_map(self, tenant: str, record: MapRecord) -> bool:
        """Store an occupancy map unless the tenant has one with its id; True if it was new."""
        with self.transaction() as conn:
            cursor = conn.execute(
                "INSERT INTO maps (tenant, id, name, frame_id, created, meta, yaml, image, "
                "obstacles) VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s) ON CONFLICT DO NOTHING",
                (tenant, record.id, record.name, record.frame_id, record.created,
                 json.dumps(record.meta), record.yaml_text, record.image,
                 json.dumps(record.obstacles)))
            return cursor.rowcount == 1

    def get_map(self, tenant: str, map_id: str) -> MapRecord | None:
        rows = self._rows(f"SELECT {MAP_COLUMNS}, yaml, image, obstacles FROM maps "
                          "WHERE tenant = %s AND id = %s", (tenant, map_id), binary=True)
        return map_record_from_row(rows[0]) if rows else None

    def get_map_summary(self, tenant: str, map_id: str) -> MapSummary | None:
        rows = self._rows(f"SELECT {MAP_COLUMNS} FROM maps WHERE tenant = %s AND id = %s",
                          (tenant, map_id))
        return map_summary_from_row(rows[0]) if rows else None

    def list_maps(self, tenant: str, limit: int,
                  after: tuple[float, str] | None) -> list[MapSummary]:
        """Maps in upload order, ``limit`` at most, after position (created, id)."""
        if after is None:
            rows = self._rows(f"SELECT {MAP_COLUMNS} FROM maps WHERE tenant = %s "
                              "ORDER BY created, id LIMIT %s", (tenant, limit))
        else:
            rows = self._rows(
                f"SELECT {MAP_COLUMNS} FROM maps WHERE tenant = %s AND "
                "(created, id) > (%s, %s) ORDER BY created, id LIMIT %s",
                (tenant, after[0], after[1], limit))
        return [map_summary_from_row(row) for row in rows]

    def delete_map(self, tenant: str, map_id: str) -> bool:
        """Delete a map (fields made on it keep their copy of its bounds and walls)."""
        with self.transaction() as conn:
            return conn.execute("DELETE FROM maps WHERE tenant = %s AND id = %s",
                                (tenant, map_id)).rowcount == 1

    def ping(self) -> None:
        self._rows("SELECT 1")

    def probe_write(self) -> None:
        """Write (and commit) then delete a :data:`PROBE_BYTES` row: StoreFull while the
        database has no room, as for any other write."""
        with self.transaction() as conn:
            conn.execute("INSERT INTO crowdpath_probe (id, data) VALUES (1, %s) ON CONFLICT "
                         "(id) DO UPDATE SET data = EXCLUDED.data", (bytes(PROBE_BYTES),))
        with self.transaction() as conn:
            conn.execute("DELETE FROM crowdpath_probe")

    def close(self) -> None:
        self._pool.close()


def migrate(conn: psycopg.Connection) -> int:
    """Bring the schema to the newest version under an advisory lock (one transaction);
    returns the version. Safe when several replicas start at once: the others wait for the
    lock and then find nothing left to do."""
    conn.execute("SELECT pg_advisory_xact_lock(%s)", (MIGRATION_LOCK,))
    conn.execute("CREATE TABLE IF NOT EXISTS crowdpath_schema (version INTEGER NOT NULL)")
    row = conn.execute("SELECT version FROM crowdpath_schema").fetchone()
    version = row[0] if row else 0
    for number, statements in enumerate(MIGRATIONS[version:], start=version + 1):
        conn.execute(statements)
        version = number
    if row is None:
        conn.execute("INSERT INTO crowdpath_schema (version) VALUES (%s)", (version,))
    else:
        conn.execute("UPDATE crowdpath_schema SET version = %s", (version,))
    return version


