"""The store contract, against both backends (SQLite and PostgreSQL): durable, atomic,
tenant-isolated; derived roadmaps are capped per field by last use; fields never evicted."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from service.convert import field_record
from service.store import RoadmapRecord, SqliteStore
from tests.core.conftest import blob_field, vortex_field

TENANT = "alpha"


def open_backend(backend: str, tmp_path, request):
    if backend == "sqlite":
        return SqliteStore(tmp_path)
    from service.store.postgres import PostgresStore

    url = getattr(request.node, "_database_url", None) or request.getfixturevalue(
        "postgres_url")
    request.node._database_url = url  # reopening a store finds the same database
    return PostgresStore(url, pool_size=4, wait_seconds=2.0)


@pytest.fixture(params=["sqlite", "postgres"])
def backend(request) -> str:
    return request.param


@pytest.fixture
def reopen(backend, tmp_path, request):
    """Open (again) the test's store of its backend, as a restarted replica would."""
    opened = []

    def make():
        opened.append(open_backend(backend, tmp_path, request))
        return opened[-1]
    yield make
    for store in opened:
        store.close()


@pytest.fixture
def store(reopen):
    return reopen()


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


# -- the whole contract, on both backends ------------------------------------------------------
def test_a_field_reads_back_bit_for_bit_and_survives_a_reopen(store, reopen):
    record = field_record(vortex_field(obstacles=[]), "vortex")
    assert store.put_field(TENANT, record) is True
    assert store.put_field(TENANT, record) is False  # same content, same id: kept once
    store.close()
    again = reopen().get_field(TENANT, record.id)
    assert again is not None and again.name == "vortex" and again.bounds == record.bounds
    for name, grid in record.grids.items():
        assert again.grids[name].dtype == grid.dtype
        assert again.grids[name].tobytes() == grid.tobytes()
    assert again.obstacles == record.obstacles


def test_listing_pages_in_upload_order_and_tenants_are_apart(store):
    records = [field_record(blob_field(shape=(5 + k, 5)), f"f{k}") for k in range(5)]
    for k, record in enumerate(records):
        store.put_field(TENANT, type(record)(record.id, record.name, 100.0 + k, record.bounds,
                                             record.grids, record.obstacles))
    first = store.list_fields(TENANT, 2, None)
    rest = store.list_fields(TENANT, 10, (first[-1].created, first[-1].id))
    assert [s.name for s in first + rest] == [f"f{k}" for k in range(5)]
    assert first[0].shape == (5, 5) and first[0].obstacle_count == 0
    assert store.list_fields("beta", 10, None) == []
    assert store.get_field("beta", records[0].id) is None
    assert store.get_summary("beta", records[0].id) is None
    assert store.get_summary(TENANT, records[0].id).name == "f0"
    assert store.delete_field("beta", records[0].id) is False


def test_deleting_a_field_deletes_its_roadmaps_and_roadmaps_need_their_field(store):
    blob = field_record(blob_field(), "blob")
    store.put_field(TENANT, blob)
    store.put_roadmap(TENANT, roadmap(blob.id, "r"))
    assert store.put_roadmap(TENANT, roadmap("no-such-field", "orphan"), keep=2) == []
    assert store.get_roadmap(TENANT, "orphan") is None
    assert store.delete_field(TENANT, blob.id) is True
    assert store.get_roadmap(TENANT, "r") is None and store.list_roadmaps(TENANT, blob.id) == []
    assert store.delete_field(TENANT, blob.id) is False


def test_roadmap_arrays_read_back_exactly(store):
    blob = field_record(blob_field(), "blob")
    store.put_field(TENANT, blob)
    rng = np.random.default_rng(0)
    vertices = rng.random((1000, 2))
    edges = rng.integers(0, 1000, size=(5000, 2)).astype(np.int32)
    store.put_roadmap(TENANT, RoadmapRecord("big", blob.id, {"samples": 1000}, 1.0, 1000, 5000,
                                            0.5, vertices, edges))
    back = store.get_roadmap(TENANT, "big")
    assert back.params == {"samples": 1000} and (back.vertex_count, back.edge_count) == (1000,
                                                                                        5000)
    np.testing.assert_array_equal(back.vertices, vertices)
    np.testing.assert_array_equal(back.edges, edges)
    assert back.edges.dtype == np.int32
    listed = store.list_roadmaps(TENANT, blob.id)
    assert [r.key for r in listed] == ["big"] and listed[0].vertices is None


def test_two_stores_on_one_postgres_database_see_each_others_writes(postgres_url):
    from service.store.postgres import PostgresStore

    one, two = PostgresStore(postgres_url), PostgresStore(postgres_url)
    try:
        blob = field_record(blob_field(), "blob")
        one.put_field(TENANT, blob)
        assert two.get_field(TENANT, blob.id) is not None
        two.put_roadmap(TENANT, roadmap(blob.id, "r"))
        assert one.get_roadmap(TENANT, "r") is not None
        assert two.delete_field(TENANT, blob.id)
        assert one.get_field(TENANT, blob.id) is None
    finally:
        one.close()
        two.close()


def test_replicas_starting_together_migrate_once(postgres_url):
    import threading

    from service.store.postgres import MIGRATIONS, PostgresStore

    stores, errors = [], []

    def start():
        try:
            stores.append(PostgresStore(postgres_url, pool_size=1))
        except Exception as exc:  # collected: every start must succeed
            errors.append(exc)

    threads = [threading.Thread(target=start) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        assert errors == [] and len(stores) == 6
        with stores[0].transaction() as conn:
            assert conn.execute("SELECT version FROM crowdpath_schema").fetchall() == [
                (len(MIGRATIONS),)]
    finally:
        for s in stores:
            s.close()


def test_an_unreachable_database_is_a_retryable_error_and_the_store_recovers():
    import time

    from service.store import StoreUnavailable
    from service.store.postgres import PostgresStore
    from tests.postgres_cluster import PostgresCluster

    own = PostgresCluster().start()  # its own server: this test stops it
    try:
        own.wait_ready()
        store = PostgresStore(own.url, pool_size=2, wait_seconds=1.0)
        blob = field_record(blob_field(), "blob")
        store.put_field(TENANT, blob)
        own.stop("immediate")
        with pytest.raises(StoreUnavailable):
            store.get_field(TENANT, blob.id)
        with pytest.raises(StoreUnavailable):
            store.ping()
        own.start()
        own.wait_ready()
        deadline = time.monotonic() + 20
        while True:  # the pool reconnects by itself; no new store
            try:
                store.ping()
                break
            except StoreUnavailable:
                assert time.monotonic() < deadline, "the store never recovered"
        assert store.get_field(TENANT, blob.id).grids["density"].tobytes() == \
            blob.grids["density"].tobytes()
        store.close()
    finally:
        own.destroy()


def test_existence_and_decoded_size_are_read_without_the_grids(store, reopen):
    """``has_field`` answers per tenant and forgets a deleted field; a field's summary and
    its record carry its decoded size (``nbytes``), also after a reopen."""
    field = blob_field()
    record = field_record(field, "b")
    assert not store.has_field(TENANT, record.id)
    store.put_field(TENANT, record)
    assert store.has_field(TENANT, record.id) and not store.has_field("beta", record.id)
    again = reopen()
    assert again.get_summary(TENANT, record.id).decoded_bytes == field.nbytes
    assert again.get_field(TENANT, record.id).decoded_bytes == field.nbytes
    assert again.delete_field(TENANT, record.id)
    assert not again.has_field(TENANT, record.id)


# -- maps ------------------------------------------------------------------------------------
def small_map_record(seed: int = 0, frame_id: str = "map"):
    import io

    from PIL import Image

    from service.sites import map_record

    pixels = np.full((12, 16), 255, dtype=np.uint8)
    pixels[:, seed % 16] = 0
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="PNG")
    yaml_text = (b"image: m.png\nresolution: 0.1\norigin: [0, 0, 0]\nnegate: 0\n"
                 b"occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return map_record(yaml_text, buffer.getvalue(), frame_id, "obstacle", f"m{seed}", None,
                      10_000)


def test_a_map_round_trips_and_survives_a_reopen(reopen):
    store = reopen()
    record = small_map_record()
    assert store.put_map(TENANT, record) is True
    assert store.put_map(TENANT, record) is False  # content-addressed: stored once
    again = reopen()
    stored = again.get_map(TENANT, record.id)
    assert stored == record
    assert again.get_map_summary(TENANT, record.id) == record.summary
    assert again.get_map_summary("beta", record.id) is None  # another tenant's is not ours
    assert again.get_map("beta", record.id) is None
    assert again.delete_map("beta", record.id) is False
    assert again.delete_map(TENANT, record.id) is True
    assert again.get_map(TENANT, record.id) is None


def test_maps_list_in_upload_order_after_a_position(store):
    records = [small_map_record(seed) for seed in range(5)]
    for record in records:
        store.put_map(TENANT, record)
    store.put_map("beta", small_map_record(9))
    listed = store.list_maps(TENANT, 3, None)
    assert [m.id for m in listed] == [r.id for r in records[:3]]
    rest = store.list_maps(TENANT, 10, (listed[-1].created, listed[-1].id))
    assert [m.id for m in rest] == [r.id for r in records[3:]]


def test_a_field_record_keeps_its_map_and_old_records_read_as_on_none(store):
    from dataclasses import replace

    blob = field_record(blob_field(), "blob")
    on_map = replace(field_record(vortex_field(), "vortex"), map_id="ab" * 16, frame_id="site")
    store.put_field(TENANT, blob)
    store.put_field(TENANT, on_map)
    assert store.get_summary(TENANT, blob.id).map_id is None
    summary = store.get_summary(TENANT, on_map.id)
    assert (summary.map_id, summary.frame_id) == ("ab" * 16, "site")
    assert store.get_field(TENANT, on_map.id).map_id == "ab" * 16
