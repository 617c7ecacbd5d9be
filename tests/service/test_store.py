"""SqliteStore: derived roadmaps are capped per field by last use; fields are never evicted."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from service.convert import field_record
from service.store import RoadmapRecord, SqliteStore
from tests.core.conftest import blob_field, vortex_field

TENANT = "alpha"


@pytest.fixture
def store(tmp_path):
    opened = SqliteStore(tmp_path)
    yield opened
    opened.close()


def roadmap(field_id: str, key: str) -> RoadmapRecord:
    return RoadmapRecord(key, field_id, {"seed": key}, 0.0, 2, 1, 0.0,
                         np.zeros((2, 2)), np.array([[0, 1]], dtype=np.int32))


def stored_keys(store, field_id: str, tenant: str = TENANT) -> set[str]:
    return {r.key for r in store.list_roadmaps(tenant, field_id)}


def test_storing_past_the_cap_deletes_the_least_recently_used_roadmaps_of_that_field(store):
    blob, vortex = field_record(blob_field(), "blob"), field_record(vortex_field(), "vortex")
    for record in (blob, vortex):
        store.put_field(TENANT, record)
    store.put_roadmap(TENANT, roadmap(vortex.id, "other"), keep=2)
    evicted = []
    for k in range(6):
        evicted += store.put_roadmap(TENANT, roadmap(blob.id, f"r{k}"), keep=3)
        assert len(stored_keys(store, blob.id)) == min(k + 1, 3)
    assert evicted == ["r0", "r1", "r2"]  # in order of last use
    assert stored_keys(store, blob.id) == {"r3", "r4", "r5"}
    assert stored_keys(store, vortex.id) == {"other"}  # another field's are not counted
    assert store.get_field(TENANT, blob.id) is not None  # uploads are never evicted
    assert store.get_field(TENANT, vortex.id) is not None


def test_a_used_roadmap_outlives_newer_unused_ones(store):
    blob = field_record(blob_field(), "blob")
    store.put_field(TENANT, blob)
    for key in ("old", "mid"):
        store.put_roadmap(TENANT, roadmap(blob.id, key), keep=2)
    store.touch_roadmap(TENANT, "old")
    assert store.put_roadmap(TENANT, roadmap(blob.id, "new"), keep=2) == ["mid"]
    assert stored_keys(store, blob.id) == {"old", "new"}
    restored = store.get_roadmap(TENANT, "old")
    assert restored is not None and restored.edges.tolist() == [[0, 1]]


def test_the_cap_counts_per_tenant(store):
    blob = field_record(blob_field(), "blob")
    for tenant in ("alpha", "beta"):
        store.put_field(tenant, blob)
    store.put_roadmap("beta", roadmap(blob.id, "theirs"), keep=1)
    store.put_roadmap("alpha", roadmap(blob.id, "mine"), keep=1)
    assert stored_keys(store, blob.id, "beta") == {"theirs"}


def test_a_store_from_before_eviction_is_upgraded_in_place(tmp_path):
    """Stores written before roadmaps had a last use keep their roadmaps (creation time
    stands in for last use) and take the cap from then on."""
    blob = field_record(blob_field(), "blob")
    store = SqliteStore(tmp_path)
    store.put_field(TENANT, blob)
    for created, key in ((1.0, "older"), (2.0, "newer")):
        store.put_roadmap(TENANT, RoadmapRecord(key, blob.id, {}, created, 2, 1, 0.0,
                                                np.zeros((2, 2)),
                                                np.array([[0, 1]], dtype=np.int32)))
    store.close()
    with sqlite3.connect(tmp_path / "crowdpath.sqlite3") as db:  # as the old schema was
        db.execute("ALTER TABLE roadmaps DROP COLUMN last_used")
    store = SqliteStore(tmp_path)
    try:
        assert stored_keys(store, blob.id) == {"older", "newer"}
        assert store.put_roadmap(TENANT, roadmap(blob.id, "new"), keep=2) == ["older"]
        assert stored_keys(store, blob.id) == {"newer", "new"}
    finally:
        store.close()
