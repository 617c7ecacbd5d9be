"""A full store: uploads answer 507, plans and builds still answer, /readyz tells, all recover.

The full disk is real to SQLite: ``PRAGMA max_page_count`` at the database's current size
makes every write that needs a new page fail with SQLITE_FULL ("database or disk is full"),
exactly the error a full disk gives (the cap is per connection, so the store's own
connection gets it). Raising the cap again is freeing space.
"""

from __future__ import annotations

import sqlite3
import time

import numpy as np
import psycopg
import pytest

from service.store import SqliteStore, StoreFull
from service.store.base import FieldRecord
from tests.service.conftest import (
    assert_problem,
    field_body,
    metric,
    plan_body,
    upload,
)


def backend(client):
    """The client's SQLite store itself, under the runtime's wrapper."""
    store = client.app.state.runtime.raw_store
    return getattr(store, "_store", store)


def fill_up(client) -> sqlite3.Connection:
    """Cap the client's SQLite store at its current size: from now on it is full."""
    db = backend(client)._db
    (pages,) = db.execute("PRAGMA page_count").fetchone()
    db.execute(f"PRAGMA max_page_count = {pages}")
    return db


def free_space(db: sqlite3.Connection) -> None:
    db.execute("PRAGMA max_page_count = 1000000")


def noisy_field(seed: int) -> dict:
    """A 30 x 30 field whose grids barely compress: its upload needs new pages."""
    body = field_body("blob", shape=(30, 30))
    rng = np.random.default_rng(seed)
    body["density"] = (np.asarray(body["density"]) + rng.random((30, 30))).tolist()
    return body


@pytest.fixture
def full_client(make_client, allow_5xx):
    """A client on a store that is about to be filled; its only 5xx answers must be the
    507s of uploads and the 503s of /readyz (the usual check is off because 507 >= 500)."""
    client = make_client()
    statuses: list[tuple[str, int]] = []
    client.event_hooks["response"].append(
        lambda r: statuses.append((r.request.url.path, r.status_code)))
    yield client
    bugs = [(path, status) for path, status in statuses if status >= 500
            and status != 507 and not (path == "/readyz" and status == 503)]
    assert not bugs, f"the service answered 5xx (a bug): {bugs}"


def test_a_full_sqlite_store_raises_store_full_with_the_real_error(tmp_path):
    store = SqliteStore(tmp_path)
    (pages,) = store._db.execute("PRAGMA page_count").fetchone()
    store._db.execute(f"PRAGMA max_page_count = {pages}")
    grids = {name: np.random.default_rng(1).random((40, 40)) for name in
             ("density", "velocity_x", "velocity_y", "variance")}
    record = FieldRecord("f" * 32, None, 1.0, (0.0, 0.0, 1.0, 1.0), grids, [])
    with pytest.raises(StoreFull) as caught:
        store.put_field("t", record)
    assert "database or disk is full" in str(caught.value)
    assert isinstance(caught.value.__cause__, sqlite3.OperationalError)
    assert "rollback" not in str(caught.value).lower()
    with pytest.raises(StoreFull):
        store.probe_write()
    assert store.get_summary("t", record.id) is None  # nothing half-written
    store._db.execute("PRAGMA max_page_count = 1000000")
    store.probe_write()
    assert store.put_field("t", record)
    store.close()


def test_an_upload_to_a_full_store_answers_507_and_keeps_nothing(full_client):
    db = fill_up(full_client)
    answer = full_client.post("/v1/fields", json=noisy_field(1))
    problem = assert_problem(answer, 507, "insufficient_storage")
    assert "no room" in problem["detail"] and "nothing" in problem["detail"]
    assert int(answer.headers["Retry-After"]) > 0
    assert "sqlite" not in problem["detail"].lower()  # the store's error is logged only
    assert full_client.get("/v1/fields").json()["items"] == []
    free_space(db)
    assert full_client.post("/v1/fields", json=noisy_field(1)).status_code == 201


def test_an_estimate_to_a_full_store_answers_507(full_client):
    fill_up(full_client)
    t = [0.4 * i for i in range(20)]
    tracks = [{"id": f"p{k}", "t": t, "x": [1.0 + ti for ti in t], "y": [1.0 + 0.5 * k] * 20}
              for k in range(8)]
    answer = full_client.post("/v1/fields:estimate",
                              json={"tracks": tracks, "cell_size": 0.5, "bounds": [0, 0, 10, 5]})
    assert_problem(answer, 507, "insufficient_storage")
    assert full_client.get("/v1/fields").json()["items"] == []


def test_plans_and_builds_answer_on_a_full_store_and_their_roadmaps_are_stored_later(
        full_client):
    fid = upload(full_client, field_body("blob"))
    runtime = full_client.app.state.runtime
    db = fill_up(full_client)
    planned = full_client.post(f"/v1/fields/{fid}/plan", json=plan_body())
    assert planned.status_code == 200, planned.text
    built = full_client.post(f"/v1/fields/{fid}/roadmaps", json={"samples": 400})
    assert built.status_code == 202, built.text
    for _ in range(600):
        status = full_client.get(built.headers["Location"]).json()
        if status["status"] != "building" and status["status"] != "queued":
            break
        time.sleep(0.05)
    # Built, but not ready: a ready build is stored. Its roadmap is kept to be stored later.
    assert status["status"] == "failed", status
    assert status["error"]["code"] == "insufficient_storage", status
    assert runtime.flush(60)
    text = full_client.get("/metrics").text
    assert metric(text, "crowdpath_roadmaps_unsaved") == 2
    assert metric(text, "crowdpath_roadmap_store_failures_total") == 2
    assert metric(text, "crowdpath_store_full") == 1
    assert runtime.raw_store.list_roadmaps("public", fid) == []
    # A retry plans from memory: no rebuild.
    again = full_client.post(f"/v1/fields/{fid}/plan", json=plan_body(start=(2.0, 1.0)))
    assert again.status_code == 200, again.text
    assert metric(full_client.get("/metrics").text,
                  "crowdpath_roadmap_build_seconds_count") == 2

    free_space(db)
    assert full_client.get("/readyz").status_code == 200  # its probe write gets through
    assert runtime.flush(60)
    stored = {r.key for r in runtime.raw_store.list_roadmaps("public", fid)}
    assert stored == {planned_key(full_client, fid, 500), status["id"]}
    later = full_client.get(built.headers["Location"]).json()  # stored now: ready
    assert later["status"] == "ready", later
    text = full_client.get("/metrics").text
    assert metric(text, "crowdpath_roadmaps_unsaved") == 0
    assert metric(text, "crowdpath_store_full") == 0


def planned_key(client, fid: str, samples: int) -> str:
    listed = client.get(f"/v1/fields/{fid}/roadmaps").json()
    return next(r["id"] for r in listed if r["params"]["samples"] == samples)


def test_readyz_reports_a_full_store_until_it_has_room(full_client):
    assert full_client.get("/readyz").status_code == 200
    db = fill_up(full_client)
    assert full_client.post("/v1/fields", json=noisy_field(2)).status_code == 507
    for _ in range(2):  # every probe finds it still full
        problem = assert_problem(full_client.get("/readyz"), 503, "not_ready")
        assert problem["reason"] == "store_full" and "no room" in problem["detail"]
        assert "sqlite" not in problem["detail"].lower()
    free_space(db)
    assert full_client.get("/readyz").json() == {"status": "ready"}
    assert full_client.get("/readyz").status_code == 200


def test_the_log_names_the_full_disk_once_not_the_rollback(full_client, caplog):
    fid = upload(full_client, field_body("blob"))
    fill_up(full_client)
    for seed in (4, 5):
        assert full_client.post("/v1/fields", json=noisy_field(seed)).status_code == 507
    assert full_client.post(f"/v1/fields/{fid}/plan", json=plan_body()).status_code == 200
    assert full_client.app.state.runtime.flush(60)
    assert "database or disk is full" in caplog.text
    assert "cannot rollback" not in caplog.text
    assert caplog.text.count("the store has no room to write:") == 1  # once, not per write
    assert "could not store roadmap" in caplog.text


def test_a_restored_roadmap_serves_when_recording_its_use_finds_no_room(make_client,
                                                                      monkeypatch):
    one = make_client()
    fid = upload(one, field_body("blob"))
    assert one.post(f"/v1/fields/{fid}/plan", json=plan_body()).status_code == 200
    assert one.app.state.runtime.flush(60)
    two = make_client()  # same store, cold caches: it restores the roadmap

    def full(*args, **kwargs):
        raise StoreFull("the SQLite store has no room to write (database or disk is full)")

    monkeypatch.setattr(backend(two), "touch_roadmap", full)
    answer = two.post(f"/v1/fields/{fid}/plan", json=plan_body())
    assert answer.status_code == 200, answer.text
    assert metric(two.get("/metrics").text, "crowdpath_roadmap_build_seconds_count") == 0


def test_a_full_postgres_database_raises_store_full_not_unavailable(postgres_url):
    from service.store.postgres import PostgresStore

    store = PostgresStore(postgres_url, pool_size=1)
    try:
        with pytest.raises(StoreFull) as caught:
            with store.transaction():
                raise psycopg.errors.DiskFull("could not extend file: No space left on device")
        assert "No space left" in str(caught.value)
        store.probe_write()  # room: the probe row is written and deleted
        with store.transaction() as conn:
            assert conn.execute("SELECT count(*) FROM crowdpath_probe").fetchone() == (0,)
    finally:
        store.close()


def test_plans_and_builds_answer_when_the_store_has_no_room_for_build_claims(full_client,
                                                                           monkeypatch):
    """With PostgreSQL, a build's claim is a row: on a full disk it cannot be written, and
    the plan or build goes on without one rather than failing."""
    fid = upload(full_client, field_body("blob"))
    runtime = full_client.app.state.runtime

    def full(*args, **kwargs):
        raise StoreFull("the database has no room to write (53100: could not extend file)")

    monkeypatch.setattr(runtime.cluster, "claim", full)
    planned = full_client.post(f"/v1/fields/{fid}/plan", json=plan_body())
    assert planned.status_code == 200, planned.text
    built = full_client.post(f"/v1/fields/{fid}/roadmaps", json={"samples": 400})
    assert built.status_code == 202, built.text
    for _ in range(600):
        status = full_client.get(built.headers["Location"]).json()
        if status["status"] not in ("building", "queued"):
            break
        time.sleep(0.05)
    assert status["status"] == "ready", status
