"""One owner for a roadmap's life (service/roadmaps.py): a build's state is one record, the
same whatever the planners' cache holds, on both stores.

- A build reported ready is stored: also when the roadmap was still in memory after the
  store had evicted it (another app on the store, restarted or a replica, finds it).
- A build accepted (202) while a plan is building the same roadmap completes when that
  plan gives up (504).
- A static field equal to a slice of a time-dependent field is served its own roadmap, and
  the departures of a time-dependent field share one roadmap in the cache.

Builds are held at a stage by events (``HeldBuild``), never by how fast the machine is.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fastapi.testclient import TestClient

from core import RoadmapParams, roadmap_key
from service.app import create_app
from service.settings import Settings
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
