"""One owner for a roadmap's life (service/roadmaps.py): a build's state is one record, the
same whatever the planners' cache holds, on both stores.

- A build reported ready is stored: also when the roadmap was still in memory after the
  store had evicted it (another app on the store, restarted or a replica, finds it).
- A build accepted (202) while a plan is building the same roadmap completes when that
  plan gives up (504), also when the plan runs on another replica; an identical POST there
  is never refused for this replica's build queue.
- A build asked for while the roadmap a plan built waits for its store write (or its write
  failed) is ready only once stored; one the store has no room for fails, not ready, and
  its kept roadmap is stored (then ready) once there is room. The write is never the plan's.
- A static field equal to a slice of a time-dependent field is served its own roadmap, and
  the departures of a time-dependent field share one roadmap in the cache.

Builds are held at a stage by events (``HeldBuild``), never by how fast the machine is.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fastapi.testclient import TestClient

from core import RoadmapParams, roadmap_key
from service.app import create_app
from service.settings import Settings
from service.store import StoreFull
from tests.service.conftest import LIMITS, HeldBuild, assert_problem, field_body, upload
from tests.service.servers import wait_for

SPEC = {"samples": 600, "seed": 5, "sampler": "uniform"}


@pytest.fixture(params=["sqlite", "postgres"])
def apps(request, tmp_path):
    """``make(**overrides)`` opens an app on the test's store: on SQLite the n-th one is
    the same store after a restart (the app before it closed first), on PostgreSQL another
    replica (the one before it stays up)."""
    url = request.getfixturevalue("postgres_url") if request.param == "postgres" else None
    opened: list[TestClient] = []

    def make(**overrides) -> TestClient:
        if url is None:
            for client in opened:
                client.__exit__(None, None, None)
            opened.clear()
        values = dict(LIMITS, data_dir=tmp_path / f"app{len(opened)}", database_url=url)
        if url is None:
            values["data_dir"] = tmp_path / "store"
        values.update(overrides)
        client = TestClient(create_app(Settings(**values)), raise_server_exceptions=False)
        client.__enter__()
        opened.append(client)
        return client

    yield make
    for client in opened:
        client.__exit__(None, None, None)


def wait_finished(client: TestClient, href: str) -> dict:
    def finished():
        r = client.get(href)
        assert r.status_code == 200, r.text
        return r.json() if r.json()["status"] in ("ready", "failed") else None
    return wait_for(finished, 120, 0.02, f"the build at {href} to finish")


def build(client: TestClient, field_id: str, spec: dict) -> dict:
    r = client.post(f"/v1/fields/{field_id}/roadmaps", json=spec)
    assert r.status_code in (200, 202), r.text
    return wait_finished(client, r.json()["href"])


# -- item 5: a build reported ready is stored --------------------------------------------------
def test_a_roadmap_built_again_while_in_memory_after_its_eviction_is_stored(apps):
    client = apps(max_roadmaps_per_field=1)
    field_id = upload(client, field_body("vortex"))
    first = build(client, field_id, SPEC)
    assert first["status"] == "ready", first
    other = build(client, field_id, {**SPEC, "seed": 6})  # the store evicts the first
    assert other["status"] == "ready", other
    assert client.get(first["href"]).status_code == 404  # evicted: build it again
    again = build(client, field_id, SPEC)  # its roadmap is still in this app's memory
    assert again["status"] == "ready" and again["id"] == first["id"], again
    client.app.state.runtime.flush(60)
    elsewhere = apps(max_roadmaps_per_field=1)
    r = elsewhere.get(first["href"])
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "ready"
    plan = elsewhere.post(f"/v1/fields/{field_id}/plan",
                          json={"start": [1, 1], "goal": [9, 9], "roadmap_id": first["id"]})
    assert plan.status_code == 200, plan.text


class StoreWrites:
    """The roadmap writes of a client's store (its backend, under the runtime's watch), held
    until :meth:`release` (``hold``) or refused as a full store refuses them (``full``)."""

    def __init__(self, monkeypatch, client: TestClient, mode: str) -> None:
        self.mode, self.entered, self.gate = mode, threading.Event(), threading.Event()
        self.backend = client.app.state.runtime.raw_store._store
        real = self.backend.put_roadmap

        def put_roadmap(*args, **kwargs):
            if self.mode == "full":
                raise StoreFull("no room to write (a full store, in a test)")
            if self.mode == "hold":
                self.entered.set()
                assert self.gate.wait(60)
            return real(*args, **kwargs)

        monkeypatch.setattr(self.backend, "put_roadmap", put_roadmap)

    def wait_entered(self) -> None:
        assert self.entered.wait(60), "no roadmap write began"

    def release(self) -> None:
        """Let the writes through (the held one and every later one)."""
        self.mode = "pass"
        self.gate.set()


def stored(client: TestClient, key: str):
    rt = client.app.state.runtime
    return rt.raw_store.get_roadmap(rt.tenant, key)


PLAN = {"start": [1, 1], "goal": [9, 9], "roadmap": SPEC}


def test_a_build_asked_for_while_a_plans_roadmap_waits_for_its_write_is_ready_once_stored(
        apps, monkeypatch):
    client = apps()
    field_id = upload(client, field_body("vortex"))
    writes = StoreWrites(monkeypatch, client, "hold")
    assert client.post(f"/v1/fields/{field_id}/plan", json=PLAN).status_code == 200
    writes.wait_entered()  # the plan's roadmap is built, its write held
    accepted = client.post(f"/v1/fields/{field_id}/roadmaps", json=SPEC)
    assert accepted.status_code == 202, accepted.text  # not ready: it is not stored yet
    assert accepted.json()["stage"] == "storing", accepted.json()
    key = accepted.json()["id"]
    assert stored(client, key) is None
    assert client.get(accepted.json()["href"]).json()["status"] != "ready"
    writes.release()
    status = wait_finished(client, accepted.json()["href"])
    assert status["status"] == "ready", status
    assert stored(client, key) is not None
    client.app.state.runtime.flush(60)
    assert apps().get(accepted.json()["href"]).json()["status"] == "ready"


def test_a_build_asked_for_after_a_plans_write_found_no_room_is_not_ready_until_stored(
        apps, monkeypatch):
    client = apps()
    field_id = upload(client, field_body("vortex"))
    writes = StoreWrites(monkeypatch, client, "full")
    assert client.post(f"/v1/fields/{field_id}/plan", json=PLAN).status_code == 200
    assert client.app.state.runtime.flush(60)  # its write failed: kept in memory
    accepted = client.post(f"/v1/fields/{field_id}/roadmaps", json=SPEC)
    assert accepted.status_code == 202, accepted.text
    status = wait_finished(client, accepted.json()["href"])
    assert status["status"] == "failed", status  # still no room: not ready
    assert status["error"]["code"] == "insufficient_storage", status
    assert stored(client, accepted.json()["id"]) is None
    writes.release()  # room again: asked again, it is stored, then ready
    again = client.post(f"/v1/fields/{field_id}/roadmaps", json=SPEC)
    assert again.status_code == 202, again.text
    assert wait_finished(client, again.json()["href"])["status"] == "ready"
    assert stored(client, again.json()["id"]) is not None
    client.app.state.runtime.flush(60)
    assert apps().get(again.json()["href"]).json()["status"] == "ready"


def test_an_explicit_build_the_store_has_no_room_for_fails_and_is_ready_once_stored_later(
        apps, monkeypatch):
    client = apps()
    field_id = upload(client, field_body("vortex"))
    writes = StoreWrites(monkeypatch, client, "full")
    accepted = client.post(f"/v1/fields/{field_id}/roadmaps", json=SPEC)
    assert accepted.status_code == 202, accepted.text
    status = wait_finished(client, accepted.json()["href"])
    assert status["status"] == "failed", status
    assert status["error"]["code"] == "insufficient_storage", status
    assert stored(client, accepted.json()["id"]) is None
    writes.release()
    assert client.get("/readyz").status_code == 200  # its probe write gets through ...
    assert client.app.state.runtime.flush(60)  # ... and the kept roadmap is written
    assert stored(client, accepted.json()["id"]) is not None
    assert client.get(accepted.json()["href"]).json()["status"] == "ready"
    assert apps().get(accepted.json()["href"]).json()["status"] == "ready"


def test_a_joined_build_leaves_the_store_write_to_the_writer_not_to_the_plan(
        apps, monkeypatch):
    """The plan answers while its roadmap's write is held: before, a joined explicit build
    made the plan's thread write it, and the plan could only answer 504 meanwhile."""
    held = HeldBuild(monkeypatch, "neighbours")
    client = apps(request_timeout=20)
    field_id = upload(client, field_body("vortex"))
    writes = StoreWrites(monkeypatch, client, "hold")
    try:
        with ThreadPoolExecutor(1) as pool:
            plan = pool.submit(client.post, f"/v1/fields/{field_id}/plan", json=PLAN)
            held.wait_entered()
            accepted = client.post(f"/v1/fields/{field_id}/roadmaps", json=SPEC)
            assert accepted.status_code == 202, accepted.text
            held.release()
            answer = plan.result(timeout=60)
            assert answer.status_code == 200, answer.text  # the write is still held
            assert not writes.gate.is_set()
    finally:
        held.release()
        writes.release()
    status = wait_finished(client, accepted.json()["href"])
    assert status["status"] == "ready", status
    assert stored(client, accepted.json()["id"]) is not None


# -- item 4: an accepted build is never dropped -------------------------------------------------
def test_a_build_accepted_while_a_plan_builds_it_completes_when_the_plan_gives_up(
        apps, monkeypatch, allow_5xx):
    held = HeldBuild(monkeypatch, "neighbours")
    client = apps(request_timeout=0.3)
    field_id = upload(client, field_body("vortex"))
    with ThreadPoolExecutor(1) as pool:
        plan = pool.submit(client.post, f"/v1/fields/{field_id}/plan",
                           json={"start": [1, 1], "goal": [9, 9], "roadmap": SPEC})
        held.wait_entered()  # the plan is building the roadmap, and stays so
        accepted = client.post(f"/v1/fields/{field_id}/roadmaps", json=SPEC)
        assert accepted.status_code == 202, accepted.text
        assert_problem(plan.result(timeout=60), 504, "timeout")  # the plan gave up
    held.release()
    status = wait_finished(client, accepted.json()["href"])
    assert status["status"] == "ready", status
    client.app.state.runtime.flush(60)
    elsewhere = apps()
    assert elsewhere.get(accepted.json()["href"]).json()["status"] == "ready"


@pytest.mark.parametrize("apps", ["postgres"], indirect=True)
def test_a_build_accepted_on_another_replica_completes_when_the_plan_gives_up(
        apps, monkeypatch, allow_5xx):
    held = HeldBuild(monkeypatch, "neighbours")
    builder, other = apps(request_timeout=0.3), apps()
    field_id = upload(builder, field_body("vortex"))
    with ThreadPoolExecutor(1) as pool:
        plan = pool.submit(builder.post, f"/v1/fields/{field_id}/plan", json=PLAN)
        held.wait_entered()  # the builder's plan is building the roadmap, and stays so
        accepted = other.post(f"/v1/fields/{field_id}/roadmaps", json=SPEC)
        assert accepted.status_code == 202, accepted.text
        assert_problem(plan.result(timeout=60), 504, "timeout")  # the plan gave up
    held.release()
    status = wait_finished(other, accepted.json()["href"])  # never a 404 meanwhile
    assert status["status"] == "ready", status
    assert stored(other, accepted.json()["id"]) is not None
    assert wait_finished(builder, accepted.json()["href"])["status"] == "ready"


@pytest.mark.parametrize("apps", ["postgres"], indirect=True)
def test_an_identical_build_request_for_another_replicas_build_is_not_refused_here(
        apps, monkeypatch):
    held = HeldBuild(monkeypatch, "neighbours")
    builder, other = apps(), apps()
    field_id = upload(builder, field_body("vortex"))

    def full(tenant: str) -> None:
        raise AssertionError("a build another replica runs takes no place in this queue")

    monkeypatch.setattr(other.app.state.runtime.builds, "check", full)
    with ThreadPoolExecutor(1) as pool:
        plan = pool.submit(builder.post, f"/v1/fields/{field_id}/plan", json=PLAN)
        held.wait_entered()
        try:
            accepted = other.post(f"/v1/fields/{field_id}/roadmaps", json=SPEC)
        finally:
            held.release()
        assert accepted.status_code == 202, accepted.text
        assert plan.result(timeout=60).status_code == 200
    assert wait_finished(other, accepted.json()["href"])["status"] == "ready"


# -- item 3: a static field equal to a snapshot has its own roadmap ----------------------------
SHAPE = (11, 21)


def lanes(times=(0.0, 100.0)) -> tuple[dict, dict]:
    """A time-dependent field of two lanes that swap, and the static field equal to its
    first slice."""
    ny, nx = SHAPE
    y = np.linspace(0, 10, ny)[:, None] * np.ones((1, nx))
    east = np.where(y > 5, 1.0, -1.0)
    wall = {"type": "Polygon", "coordinates": [[[2.0, 4.6], [8.0, 4.6], [8.0, 5.4],
                                                [2.0, 5.4], [2.0, 4.6]]]}
    slices = [east, -east][:len(times)]
    timed = {"bounds": [0.0, 0.0, 10.0, 10.0], "times": list(times), "obstacles": [wall],
             "density": [np.ones(SHAPE).tolist()] * len(times),
             "velocity_x": [s.tolist() for s in slices],
             "velocity_y": [np.zeros(SHAPE).tolist()] * len(times),
             "variance": [(0.1 * np.ones(SHAPE)).tolist()] * len(times), "period": 200.0}
    static = {"bounds": [0.0, 0.0, 10.0, 10.0], "obstacles": [wall],
              "density": np.ones(SHAPE).tolist(), "velocity_x": east.tolist(),
              "velocity_y": np.zeros(SHAPE).tolist(),
              "variance": (0.1 * np.ones(SHAPE)).tolist()}
    return timed, static


def test_a_static_field_equal_to_a_slice_is_served_its_own_roadmap(apps):
    client = apps()
    timed_body, static_body = lanes()
    timed, static = upload(client, timed_body), upload(client, static_body)
    rt = client.app.state.runtime
    assert rt.field(timed).slices[0].digest == static  # the snapshot at 0 s is the field
    plan = {"start": [1, 5], "goal": [9, 5], "roadmap": SPEC}
    r = client.post(f"/v1/fields/{timed}/plan", json={**plan, "depart_at": 0})
    assert r.status_code == 200, r.text
    assert r.json()["roadmap"]["id"] == roadmap_key(timed, RoadmapParams(**SPEC))
    r = client.post(f"/v1/fields/{static}/plan", json=plan)
    assert r.status_code == 200, r.text
    own = roadmap_key(static, RoadmapParams(**SPEC))
    assert r.json()["roadmap"]["id"] == own
    by_id = client.post(f"/v1/fields/{static}/plan",
                        json={"start": [1, 5], "goal": [9, 5], "roadmap_id": own})
    assert by_id.status_code == 200, by_id.text
    status = build(client, static, SPEC)
    assert status["status"] == "ready" and status["id"] == own, status
    rt.flush(60)
    elsewhere = apps()
    assert elsewhere.get(f"/v1/fields/{static}/roadmaps/{own}").json()["status"] == "ready"


def test_the_departures_of_a_time_dependent_field_share_one_cached_roadmap(client):
    timed_body, _ = lanes()
    timed = upload(client, timed_body)
    rt = client.app.state.runtime
    plan = {"start": [1, 5], "goal": [9, 5], "roadmap": SPEC}
    for depart in (0.0, 30.0, 60.0):
        r = client.post(f"/v1/fields/{timed}/plan", json={**plan, "depart_at": depart})
        assert r.status_code == 200, r.text
    stats = rt.cache.roadmaps.stats()
    assert stats.entries == 1, stats
    rm = rt.planner(timed).cached_roadmap(RoadmapParams(**SPEC))
    assert rm is not None and stats.bytes == rm.nbytes


# -- item 15: a build nobody wants any more is cancelled, whatever stage it is at ---------------
@pytest.mark.parametrize("stage", ["neighbours", "graph", "done"])
def test_a_plan_answered_504_cancels_its_build_at_any_stage(make_client, monkeypatch,
                                                            allow_5xx, stage):
    from tests.service.conftest import assert_cancelled_build_left_nothing

    held = HeldBuild(monkeypatch, stage)
    client = make_client(request_timeout=0.3)
    field_id = upload(client, field_body("vortex"))
    with ThreadPoolExecutor(1) as pool:
        plan = pool.submit(client.post, f"/v1/fields/{field_id}/plan",
                           json={"start": [1, 1], "goal": [9, 9], "roadmap": SPEC})
        held.wait_entered()
        assert_problem(plan.result(timeout=60), 504, "timeout")
    held.release()
    assert_cancelled_build_left_nothing(client, field_id, SPEC["samples"])
    assert client.app.state.runtime.flush(60)
    assert client.get(f"/v1/fields/{field_id}/roadmaps").json() == []
