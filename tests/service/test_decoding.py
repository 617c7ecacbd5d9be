"""Decoding stored fields (issue 42, item 3): metadata reads decode nothing, every decode runs
in the one bounded pool (single flight, within its memory budget, a 503 with Retry-After when
it has no memory in time), and a field too large for the field cache is refused at upload and,
if stored already, kept but never decoded.

Decodes are counted by the ``crowdpath_field_decodes`` metric and, on any version, by the
field cache's misses (every decode is one): the tests read both through ``GET /metrics``.
Most tests use two apps on one store (:func:`store_apps`), so that the second has the field
in its store but not in its cache, as a restarted server or another replica does.
"""

from __future__ import annotations

import io
import threading
import zipfile
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

import service.runtime as runtime_module
from core.field.crowd import CrowdField
from core.field.timed import TimeDependentField
from service.convert import field_from_record, field_record
from service.settings import Settings
from tests.service.conftest import (
    BLOCK,
    assert_problem,
    field_body,
    field_npz,
    grids,
    metric,
    plan_body,
    upload,
)
from tests.service.servers import wait_for

#: What an 11 x 11 test field takes decoded: 121 nodes x 32 B + 100 cells x 128 B.
SMALL_DECODED = 121 * 32 + 100 * 128


def decodes(client) -> tuple[float, float]:
    """(decodes the pool ran, field cache misses) so far, from /metrics."""
    text = client.get("/metrics").text
    return metric(text, "crowdpath_field_decodes"), metric(text, "crowdpath_cache_misses",
                                                           cache="fields")


def built_roadmap(client, field_id: str) -> str:
    """Build a small roadmap of the field and wait until it is ready; its id."""
    r = client.post(f"/v1/fields/{field_id}/roadmaps", json={"samples": 200})
    assert r.status_code in (200, 202), r.text
    rid = r.json()["id"]
    wait_for(lambda: True if client.get(f"/v1/fields/{field_id}/roadmaps/{rid}").json()[
        "status"] == "ready" else None, 120, 0.05, "the roadmap build")
    return rid


# -- the size of a decoded field, known before decoding -------------------------------------
@pytest.mark.parametrize("obstacles", [None, [BLOCK], [BLOCK, {
    "type": "Polygon", "coordinates": [[[1, 1], [2, 1], [2, 2], [1.5, 2.5], [1, 2], [1, 1]],
                                       [[1.2, 1.2], [1.8, 1.2], [1.5, 1.6], [1.2, 1.2]]]}]])
@pytest.mark.parametrize("timed", [False, True])
def test_decoded_size_is_known_from_the_metadata(obstacles, timed):
    """Law: the decoded size written with a record, and the one estimated for a record from
    before it was written (shape, slices and obstacle GeoJSON alone), are the decoded field's
    ``nbytes``, for static and time-dependent fields, with or without obstacles (holes
    too)."""
    import json

    import shapely.geometry

    from service.store.base import decoded_bytes_of, decoded_nbytes, field_meta

    g = grids("vortex", (7, 9))
    polygons = [shapely.geometry.shape(o) for o in obstacles or []]
    if timed:
        field_ = TimeDependentField.from_grids(
            (0, 0, 10, 10), [0.0, 5.0, 20.0], *(np.stack([g[n]] * 3) for n in g),
            obstacles=polygons)
    else:
        field_ = CrowdField.from_grids((0, 0, 10, 10), *g.values(), obstacles=polygons)
    record = field_record(field_, "x")
    assert record.decoded_bytes == field_.nbytes == field_from_record(record).nbytes
    meta = json.loads(field_meta(record))
    assert decoded_bytes_of(meta) == field_.nbytes
    del meta["decoded_bytes"]  # a record stored before the size was
    assert decoded_bytes_of(meta) == field_.nbytes
    vertices = sum(len(ring) for p in record.obstacles for ring in p["coordinates"])
    shape = record.grids["density"].shape
    assert decoded_nbytes(shape, vertices, len(record.obstacles)) == field_.nbytes


# -- metadata reads never decode ------------------------------------------------------------
def test_listing_roadmaps_and_a_status_decode_nothing(store_apps):
    """A field's roadmap listing, a roadmap's status, its metadata and a roadmap_id lookup of
    an unknown roadmap answer from the store's records: on an app that has not decoded the
    field they decode 0 times (and the field is not cached after); a point query then
    decodes it once (the counter counts)."""
    first = store_apps()
    field_id = upload(first, field_body("blob"))
    rid = built_roadmap(first, field_id)
    client = store_apps()  # the same store, empty caches
    before = decodes(client)
    for _ in range(3):
        listing = client.get(f"/v1/fields/{field_id}/roadmaps")
        assert listing.status_code == 200 and [j["id"] for j in listing.json()] == [rid]
        status = client.get(f"/v1/fields/{field_id}/roadmaps/{rid}")
        assert status.status_code == 200 and status.json()["status"] == "ready"
        assert client.get(f"/v1/fields/{field_id}").status_code == 200
        assert_problem(client.get(f"/v1/fields/{field_id}/roadmaps/{'0' * 16}"), 404,
                       "not_found")
    assert decodes(client) == before
    assert client.app.state.runtime.fields.stats().entries == 0
    assert_problem(client.get(f"/v1/fields/{'f' * 32}/roadmaps"), 404, "not_found")
    r = client.post(f"/v1/fields/{field_id}/invasiveness", json={"points": [[5, 5]]})
    assert r.status_code == 200, r.text
    assert decodes(client) == (before[0] + 1, before[1] + 1)


def test_a_build_request_decodes_on_a_decode_thread(store_apps, monkeypatch):
    """POST .../roadmaps does not decode the field on the request's thread: the build's
    thread has it decoded by the decode pool, once."""
    first = store_apps()
    field_id = upload(first, field_body("vortex"))
    client = store_apps()
    threads = record_decode_threads(monkeypatch)
    before = decodes(client)
    built_roadmap(client, field_id)
    assert threads and all(name.startswith("decode") for name in threads), threads
    assert decodes(client)[0] == before[0] + 1


def record_decode_threads(monkeypatch) -> list[str]:
    """Record the name of the thread of every decode of a stored field from now on."""
    names: list[str] = []

    def decode(record):
        names.append(threading.current_thread().name)
        return field_from_record(record)

    monkeypatch.setattr(runtime_module, "field_from_record", decode)
    return names


# -- every decode runs in the pool ------------------------------------------------------------
def test_every_route_decodes_in_the_decode_pool(store_apps, monkeypatch):
    """Plans, batches, matrices, trees, point queries, pictures and builds, on static and
    time-dependent fields: each decode runs on one of the decode pool's threads, never on the
    event loop, the default thread pool or a heavy thread."""
    from tests.service.test_time_fields import lanes_body

    first = store_apps()
    static = upload(first, field_body("blob"))
    timed = upload(first, lanes_body())
    client = store_apps()
    rt = client.app.state.runtime
    threads = record_decode_threads(monkeypatch)
    pair = {"start": [1.0, 1.0], "goal": [9.0, 9.0]}
    roadmap = {"roadmap": {"samples": 300}}
    calls = [
        ("post", "plan", plan_body(samples=300)),
        ("post", "plans", {"pairs": [pair]} | roadmap),
        ("post", "matrix", {"starts": [[1.0, 1.0]], "goals": [[9.0, 9.0]]} | roadmap),
        ("post", "tree", {"root": [1.0, 1.0]} | roadmap),
        ("post", "invasiveness", {"points": [[5.0, 5.0]]}),
        ("get", "render.png?samples=300&width=300", None),
    ]
    for field_id in (static, timed):
        for method, path, body in calls:
            # Quiet first: no earlier request's background work (a roadmap's store write)
            # may decode, or fill the cache, once it is emptied.
            assert rt.flush(30)
            wait_for(lambda: True if rt.decoder.load() == (0, 0, 0)
                     and rt.heavy_pool.load() == (0, 0) else None, 30, 0.02, "a quiet service")
            rt.fields.discard_where(lambda key: True)  # each route decodes anew
            seen = len(threads)
            r = client.request(method, f"/v1/fields/{field_id}/{path}", json=body)
            assert r.status_code == 200, (path, r.text)
            # At least its own decode (a previous request's background work, such as a
            # roadmap's store write, may decode too once the cache was emptied).
            assert len(threads) >= seen + 1, path
    assert all(name.startswith("decode") for name in threads), threads


def test_concurrent_point_queries_on_one_uncached_field_decode_once(store_apps, monkeypatch):
    """Eight point queries at once on a field no cache holds share one decode (they all
    wait for it before it is let go, so they surely overlap)."""
    first = store_apps()
    field_id = upload(first, field_body("blob"))
    client = store_apps()
    pool = client.app.state.runtime.decoder
    gate = threading.Event()

    def held(record):
        assert gate.wait(60)
        return field_from_record(record)

    monkeypatch.setattr(runtime_module, "field_from_record", held)
    before = decodes(client)
    count = 8
    with ThreadPoolExecutor(count) as threads:
        answers = [threads.submit(client.post, f"/v1/fields/{field_id}/invasiveness",
                                  json={"points": [[5, 5]]}) for _ in range(count)]
        wait_for(lambda: True if sum(f.waiters for f in pool._flights.values()) == count
                 else None, 60, 0.01, "every query to wait for the decode")
        gate.set()
        statuses = [a.result(60).status_code for a in answers]
    assert statuses == [200] * count
    assert decodes(client) == (before[0] + 1, before[1] + 1)


# -- the memory budget ------------------------------------------------------------------------
def test_decodes_in_flight_stay_within_the_budget(store_apps, monkeypatch):
    """With a budget that holds one small decode (at its peak) but not two, and two decode
    threads, concurrent point queries on six uncached fields decode each once, one at a
    time: the bytes charged at once, read at every decode and as the pool's high-water mark,
    never pass the budget."""
    budget = 50_000  # 2.3 x 16,672 B = 38,346 B fits once, not twice
    first = store_apps()
    ids = [upload(first, field_body("blob", scale=1 + k / 10)) for k in range(6)]
    client = store_apps(decode_threads=2, decode_budget_bytes=budget,
                        decode_wait_seconds=120)
    pool = client.app.state.runtime.decoder
    charged: list[int] = []

    def watched(record):
        charged.append(pool.load()[2])
        return field_from_record(record)

    monkeypatch.setattr(runtime_module, "field_from_record", watched)
    before = decodes(client)
    with ThreadPoolExecutor(12) as threads:
        answers = [threads.submit(client.post, f"/v1/fields/{fid}/invasiveness",
                                  json={"points": [[5, 5]]}) for fid in ids * 2]
        assert [a.result(120).status_code for a in answers] == [200] * 12
    text = client.get("/metrics").text
    peak = metric(text, "crowdpath_field_decode_bytes_peak")
    cost = 2.3 * SMALL_DECODED  # a decode's charge: its peak (service.decoding)
    assert len(charged) == 6 and max(charged) <= budget, charged
    assert cost <= peak <= budget
    assert metric(text, "crowdpath_field_decode_budget_bytes") == budget
    assert decodes(client) == (before[0] + 6, before[1] + 6)


def test_a_decode_without_memory_in_time_answers_503_with_retry_after(store_apps, monkeypatch,
                                                                     allow_5xx):
    """While a decode holds the whole budget, a request needing another field decoded waits
    decode_wait_seconds and is answered 503 (overloaded, Retry-After): its decode never ran;
    once the first is done, the same request succeeds."""
    first = store_apps()
    held_id, other_id = (upload(first, field_body("blob", scale=s)) for s in (1.0, 2.0))
    client = store_apps(decode_threads=2, decode_budget_bytes=50_000,
                        decode_wait_seconds=0.5)
    gate, entered = threading.Event(), threading.Event()

    def held(record):
        if record.id == held_id:
            entered.set()
            assert gate.wait(60)
        return field_from_record(record)

    monkeypatch.setattr(runtime_module, "field_from_record", held)
    with ThreadPoolExecutor(1) as thread:
        holding = thread.submit(client.post, f"/v1/fields/{held_id}/invasiveness",
                                json={"points": [[5, 5]]})
        assert entered.wait(60)
        for path, body in (("invasiveness", {"points": [[5, 5]]}), ("plan", plan_body())):
            r = client.post(f"/v1/fields/{other_id}/{path}", json=body)
            problem = assert_problem(r, 503, "overloaded")
            assert int(r.headers["Retry-After"]) >= 1, r.headers
            assert "decod" in problem["detail"], problem
        gate.set()
        assert holding.result(60).status_code == 200
    assert metric(client.get("/metrics").text, "crowdpath_field_decode_refusals") == 2
    r = client.post(f"/v1/fields/{other_id}/invasiveness", json={"points": [[5, 5]]})
    assert r.status_code == 200, r.text


# -- fields too large for the cache -----------------------------------------------------------
@pytest.mark.parametrize("form", ["json", "npz"])
def test_a_field_over_the_cache_is_refused_at_upload(store_apps, form):
    """A field that would decode to more than the field cache holds is refused (413) before
    it is built or stored, naming its decoded size and CROWDPATH_FIELD_CACHE_BYTES; one that
    fits is stored as before."""
    client = store_apps(field_cache_bytes=SMALL_DECODED - 1)

    def send(shape):
        if form == "json":
            return client.post("/v1/fields", json=field_body("blob", shape))
        return client.post("/v1/fields", content=field_npz("blob", shape),
                           headers={"content-type": "application/octet-stream"})

    problem = assert_problem(send((11, 11)), 413, "limit_exceeded")
    assert str(SMALL_DECODED) in problem["detail"], problem
    assert "CROWDPATH_FIELD_CACHE_BYTES" in problem["detail"], problem
    assert "coarser grid" in problem["detail"], problem
    assert problem["actual"] == SMALL_DECODED and problem["maximum"] == SMALL_DECODED - 1
    assert client.get("/v1/fields").json()["items"] == []
    assert send((10, 11)).status_code == 201


def test_a_stored_field_over_the_cache_is_kept_and_never_decoded(store_apps):
    """A field stored under a larger field cache, served by an app whose cache is too small
    for it: its metadata, roadmap listing and grids.npz download still answer (the archive
    is the one the first app gives), while a point query, a plan and a build answer 413
    saying so; nothing is decoded."""
    first = store_apps()
    field_id = upload(first, field_body("blob"))
    archive = first.get(f"/v1/fields/{field_id}/grids.npz")
    assert archive.status_code == 200
    client = store_apps(field_cache_bytes=SMALL_DECODED // 2)
    before = decodes(client)
    assert client.get(f"/v1/fields/{field_id}").status_code == 200
    assert client.get(f"/v1/fields/{field_id}/roadmaps").json() == []
    download = client.get(f"/v1/fields/{field_id}/grids.npz")
    assert download.status_code == 200 and download.content == archive.content
    with zipfile.ZipFile(io.BytesIO(download.content)) as z:
        assert "density.npy" in z.namelist()
    for path, body in (("invasiveness", {"points": [[5, 5]]}), ("plan", plan_body()),
                       ("roadmaps", {"samples": 200})):
        problem = assert_problem(client.post(f"/v1/fields/{field_id}/{path}", json=body),
                                 413, "limit_exceeded")
        assert "grids.npz" in problem["detail"] and str(SMALL_DECODED) in problem["detail"]
    assert decodes(client) == before


def test_the_default_settings_refuse_what_the_cache_cannot_hold():
    """At the defaults the field cache (256 MiB) binds before max_grid_cells: the largest
    decodable static field is about 1.6 M nodes, and the default decode budget takes one
    decode of it at its peak."""
    from service.decoding import decodable_bytes

    settings = Settings()
    limit = decodable_bytes(settings)
    assert limit == settings.field_cache_bytes
    assert 1_600_000 < limit / 160 < settings.max_grid_cells


def test_time_field_point_queries_make_no_snapshot_grid(client):
    """Law: a point query on a time-dependent field at any instant (between slices, on one,
    past the end, wrapped by the period) answers the values of the field's snapshot at that
    instant, to rounding, and makes no snapshot: a snapshot grid takes what a decoded slice
    does, for a handful of points."""
    rng = np.random.default_rng(7)
    body = {"bounds": [0, 0, 10, 10], "times": [0.0, 40.0, 100.0], "period": 150.0}
    for name, scale in (("density", 2.0), ("velocity_x", 1.0), ("velocity_y", 1.0),
                        ("variance", 0.5)):
        values = rng.random((3, 9, 11)) * scale
        body[name] = (values - 0.5 if name.startswith("velocity") else values).tolist()
    field_id = upload(client, body)
    field_ = client.app.state.runtime.field(field_id)
    points = rng.random((20, 2)) * 10
    for at in (None, 0.0, 13.7, 40.0, 77.0, 100.0, 120.0, 301.3):
        r = client.post(f"/v1/fields/{field_id}/invasiveness",
                        json={"points": points.tolist()} | ({} if at is None else {"at": at}))
        assert r.status_code == 200, r.text
        got = r.json()
        assert not field_._snapshots, at
        expected = field_.at(0.0 if at is None else at).sample(points)
        field_._snapshots.clear()  # (made by the expectation, not by the service)
        np.testing.assert_allclose(got["density"], expected.density, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got["velocity"], expected.velocity, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got["variance"], expected.variance, rtol=0, atol=1e-12)


def test_a_cancelled_waiter_leaves_a_shared_decode_to_the_others():
    # One request for a field is cancelled (its client left) while the decode it shares
    # runs: the others waiting for the same decode still get the field, and it is cached.
    import asyncio

    from core import ByteLRUCache
    from service.decoding import DecodePool

    cache = ByteLRUCache(1 << 30)
    pool = DecodePool(cache, threads=2, budget=1 << 40, wait_seconds=0.05)
    started, release = threading.Event(), threading.Event()

    def load():
        started.set()
        release.wait(10)
        return [1, 2, 3]

    other: dict[str, object] = {}

    def second_request() -> None:
        try:
            other["value"] = pool.get("k", lambda: 10, load, None)
        except BaseException as exc:  # noqa: BLE001 - what it got is the assertion
            other["value"] = exc

    async def first_request_cancelled() -> None:
        task = asyncio.create_task(pool.get_async("k", lambda: 10, load))
        while not started.is_set():
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)  # past its wait: it now waits for the running decode
        thread = threading.Thread(target=second_request)
        thread.start()
        while pool._flights.get("k") is None or pool._flights["k"].waiters < 2:
            await asyncio.sleep(0.01)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        release.set()
        await asyncio.to_thread(thread.join, 10)

    asyncio.run(first_request_cancelled())
    assert other["value"] == [1, 2, 3]
    assert cache.get("k") == [1, 2, 3]
    pool.close()
