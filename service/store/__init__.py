"""Durable storage of fields and roadmaps: the contract and its two backends.

``open_store(settings)`` chooses once: PostgreSQL when ``CROWDPATH_DATABASE_URL`` is set
(replicas share it), else the embedded SQLite file in ``CROWDPATH_DATA_DIR``.
"""

from service.store.base import (
    FieldRecord,
    FieldStore,
    FieldSummary,
    MapRecord,
    MapSummary,
    RoadmapRecord,
    StoreFull,
    StoreUnavailable,
    TenantStore,
    now,
)
from service.store.sqlite import SqliteStore

__all__ = ["FieldRecord", "FieldStore", "FieldSummary", "MapRecord", "MapSummary",
           "RoadmapRecord", "SqliteStore",
           "StoreFull", "StoreUnavailable", "TenantStore", "now", "open_store"]


def open_store(settings) -> FieldStore:
    """The store ``settings`` select (a :class:`service.settings.Settings`)."""
    if settings.database_url:
        from service.store.postgres import PostgresStore

        return PostgresStore(settings.database_url, settings.database_pool_size,
                             settings.database_wait_seconds)
    return SqliteStore(settings.data_dir)
