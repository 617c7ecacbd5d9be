"""Planning on a built roadmap by its id (``roadmap_id``), and truthful build statuses.

A roadmap built with POST .../roadmaps (or by a plan) is used as it was built by plan,
plan.geojson, plans, matrix and tree requests that name its id: after a restart and on
another replica sharing the PostgreSQL store, too. An id still building answers 409 with
Retry-After, a failed one 409 with the build's problem, an unknown one 404; giving both
``roadmap`` and ``roadmap_id`` is a 422 naming ``/roadmap_id``.
"""

from __future__ import annotations

import threading
import time

import pytest
from fastapi.testclient import TestClient

import service.roadmaps as roadmaps_module
from service.app import create_app
from service.schemas import BuildStageName
from service.settings import Settings
from tests.service.conftest import LIMITS, assert_problem, field_body, metric, upload

#: A roadmap unlike the service default (500 samples, seed 0), so that an answer on the
#: default roadmap cannot pass for one on it.
SPEC = {"samples": 700, "seed": 3, "sampler": "uniform"}
STAGES = {s.value for s in BuildStageName}


def builds(client: TestClient) -> float:
    return metric(client.get("/metrics").text, "crowdpath_roadmap_build_seconds_count")


def wait_ready(client: TestClient, href: str, seconds: float = 60) -> dict:
    deadline = time.monotonic() + seconds
    while True:
        status = client.get(href).json()
        assert status["stage"] in STAGES, status
        assert (status["stage"] == "done") == (status["status"] == "ready"), status
        if status["status"] in ("ready", "failed"):
            return status
        assert time.monotonic() < deadline, status
        time.sleep(0.02)


def build(client: TestClient, field_id: str, spec=SPEC) -> dict:
    r = client.post(f"/v1/fields/{field_id}/roadmaps", json=spec)
    assert r.status_code in (200, 202), r.text
    return wait_ready(client, r.json()["href"])


@pytest.fixture
def built(client, vortex_id):
    status = build(client, vortex_id)
    assert status["status"] == "ready", status
    return vortex_id, status["id"]


REQUESTS = {
    "plan": {"start": [1, 1], "goal": [9, 9]},
    "plan.geojson": {"start": [1, 1], "goal": [9, 9]},
    "plans": {"pairs": [{"start": [1, 1], "goal": [9, 9]}, {"start": [2, 8], "goal": [8, 2]}]},
    "matrix": {"starts": [[1, 1], [2, 8]], "goals": [[9, 9]]},
    "tree": {"root": [1, 5]},
}


def roadmap_of(operation: str, body: dict) -> dict:
    if operation == "plan.geojson":
        return body["properties"]["roadmap"]
    if operation == "plans":
        return body["results"][0]["plan"]["roadmap"]
    return body["roadmap"]


@pytest.mark.parametrize("operation", sorted(REQUESTS))
def test_a_roadmap_id_plans_on_that_roadmap_exactly_as_its_parameters_do(client, built,
                                                                         operation):
    field_id, roadmap_id = built
    url = f"/v1/fields/{field_id}/{operation}"
    by_id = client.post(url, json={**REQUESTS[operation], "roadmap_id": roadmap_id})
    assert by_id.status_code == 200, by_id.text
    info = roadmap_of(operation, by_id.json())
    assert info["id"] == roadmap_id
    assert (info["samples"], info["seed"], info["sampler"]) == (700, 3, "uniform")
    by_spec = client.post(url, json={**REQUESTS[operation], "roadmap": SPEC}).json()
    by_spec.pop("trees_grown", None)  # the second matrix reads the first one's trees
    assert by_spec == {k: v for k, v in by_id.json().items() if k != "trees_grown"}
    assert builds(client) == 1  # the explicit build only


def test_the_roadmap_id_of_a_plans_answer_can_be_planned_on(client, vortex_id):
    first = client.post(f"/v1/fields/{vortex_id}/plan",
                        json={"start": [1, 1], "goal": [9, 9], "roadmap": {"seed": 5}})
    assert first.status_code == 200, first.text
    roadmap_id = first.json()["roadmap"]["id"]
    again = client.post(f"/v1/fields/{vortex_id}/plan",
                        json={"start": [2, 8], "goal": [8, 2], "roadmap_id": roadmap_id})
    assert again.status_code == 200, again.text
    assert again.json()["roadmap"] == first.json()["roadmap"]


def test_roadmap_and_roadmap_id_together_are_a_422_naming_roadmap_id(client, built):
    field_id, roadmap_id = built
    for operation, body in REQUESTS.items():
        r = client.post(f"/v1/fields/{field_id}/{operation}",
                        json={**body, "roadmap_id": roadmap_id, "roadmap": SPEC})
        p = assert_problem(r, 422, "validation_error", "/roadmap_id")
        assert "not both" in p["detail"], operation


def test_an_unknown_roadmap_id_is_a_404_naming_the_roadmap(client, vortex_id):
    unknown = "0123456789abcdef01234567"
    for operation, body in REQUESTS.items():
        r = client.post(f"/v1/fields/{vortex_id}/{operation}",
                        json={**body, "roadmap_id": unknown})
        p = assert_problem(r, 404, "not_found", "/roadmap_id")
        assert unknown in p["detail"] and p["id"] == unknown, operation
        assert "POST .../roadmaps" in p["detail"]


def test_a_roadmap_id_of_another_field_is_a_404(client, built, blob_id):
    _, roadmap_id = built
    r = client.post(f"/v1/fields/{blob_id}/plan", json={**REQUESTS["plan"],
                                                       "roadmap_id": roadmap_id})
    assert_problem(r, 404, "not_found", "/roadmap_id")


def test_a_malformed_roadmap_id_is_a_422(client, vortex_id):
    r = client.post(f"/v1/fields/{vortex_id}/plan", json={**REQUESTS["plan"],
                                                         "roadmap_id": "../../etc"})
    assert_problem(r, 422, "validation_error", "/roadmap_id")


def test_a_roadmap_id_on_an_unknown_field_is_a_404_about_the_field(client):
    r = client.post("/v1/fields/ffffffffffffffffffffffffffffffff/plan",
                    json={**REQUESTS["plan"], "roadmap_id": "0123456789abcdef01234567"})
    p = assert_problem(r, 404, "not_found")
    assert "field" in p["detail"]


@pytest.fixture
def held_build(monkeypatch):
    """Builds wait in their sampling stage until ``release`` is set."""
    release, building = threading.Event(), threading.Event()
    real_build = roadmaps_module.build_roadmap

    def held(field_, params, progress=None):
        progress("sampling", 0.0)
        building.set()
        assert release.wait(30)
        return real_build(field_, params, progress)

    monkeypatch.setattr(roadmaps_module, "build_roadmap", held)
    yield building, release
    release.set()


def test_a_roadmap_id_still_building_is_a_409_with_retry_after(client, vortex_id, held_build):
    building, release = held_build
    started = client.post(f"/v1/fields/{vortex_id}/roadmaps", json=SPEC)
    assert started.status_code == 202, started.text
    href, roadmap_id = started.json()["href"], started.json()["id"]
    assert building.wait(30)
    status = client.get(href).json()
    assert (status["status"], status["stage"]) == ("building", "sampling"), status
    for operation, body in REQUESTS.items():
        r = client.post(f"/v1/fields/{vortex_id}/{operation}",
                        json={**body, "roadmap_id": roadmap_id})
        p = assert_problem(r, 409, "roadmap_not_ready", "/roadmap_id")
        assert int(r.headers["Retry-After"]) >= 1, operation
        assert p["href"] == href and "still being built" in p["detail"]
    release.set()
    assert wait_ready(client, href)["status"] == "ready"
    r = client.post(f"/v1/fields/{vortex_id}/plan",
                    json={**REQUESTS["plan"], "roadmap_id": roadmap_id})
    assert r.status_code == 200, r.text


def test_a_roadmap_id_whose_build_failed_is_a_409_carrying_the_builds_problem(
        client, vortex_id, monkeypatch):
    from core import InvalidParameterError

    def failing(*args, **kwargs):
        raise InvalidParameterError("no room for samples", parameter="samples")

    monkeypatch.setattr(roadmaps_module, "build_roadmap", failing)
    started = client.post(f"/v1/fields/{vortex_id}/roadmaps", json=SPEC)
    status = wait_ready(client, started.json()["href"])
    assert (status["status"], status["stage"]) == ("failed", "failed"), status
    r = client.post(f"/v1/fields/{vortex_id}/matrix",
                    json={**REQUESTS["matrix"], "roadmap_id": status["id"]})
    p = assert_problem(r, 409, "roadmap_failed", "/roadmap_id")
    assert "failed" in p["detail"] and "no room for samples" in p["detail"]
    assert p["error"]["code"] == "invalid_parameter"


def test_a_roadmap_id_plans_after_a_restart_without_building(tmp_path):
    settings = Settings(data_dir=tmp_path / "store", **LIMITS)
    with TestClient(create_app(settings)) as first:
        field_id = upload(first, field_body("vortex"))
        status = build(first, field_id)
        plan = first.post(f"/v1/fields/{field_id}/plan",
                          json={**REQUESTS["plan"], "roadmap_id": status["id"]}).json()
    with TestClient(create_app(settings)) as second:
        r = second.post(f"/v1/fields/{field_id}/plan",
                        json={**REQUESTS["plan"], "roadmap_id": status["id"]})
        assert r.status_code == 200, r.text
        assert r.json()["path"] == plan["path"]
        assert builds(second) == 0
        again = second.get(status["href"]).json()
        assert again["build_seconds"] == pytest.approx(status["build_seconds"])
        assert again["stage"] == "done" and again["params"] == status["params"]


# -- build statuses ---------------------------------------------------------------------------
def test_status_params_are_the_typed_roadmap_parameters(client, vortex_id):
    status = build(client, vortex_id)
    assert status["params"] == {"samples": 700, "seed": 3, "sampler": "uniform",
                                "connection": "radius", "radius_factor": 1.1,
                                "clearance": 0.0}


def test_build_seconds_cover_the_arc_costs_and_the_store_write(client, vortex_id,
                                                               monkeypatch):
    from core import Planner

    real_arcs, real_put = Planner.arc_costs, roadmaps_module.RoadmapRegistry._put_roadmap
    pause = 0.4

    def slow_arcs(self, *args, **kwargs):
        time.sleep(pause)
        return real_arcs(self, *args, **kwargs)

    def slow_put(self, *args, **kwargs):
        time.sleep(pause)
        return real_put(self, *args, **kwargs)

    monkeypatch.setattr(Planner, "arc_costs", slow_arcs)
    monkeypatch.setattr(roadmaps_module.RoadmapRegistry, "_put_roadmap", slow_put)
    started = client.post(f"/v1/fields/{vortex_id}/roadmaps", json=SPEC)
    seen = []
    deadline = time.monotonic() + 60
    while True:
        status = client.get(started.json()["href"]).json()
        if not seen or seen[-1] != (status["status"], status["stage"]):
            seen.append((status["status"], status["stage"]))
        assert (status["stage"] == "done") == (status["status"] == "ready"), seen
        assert status["progress"] < 1 or status["status"] == "ready", status
        if status["status"] == "ready":
            break
        assert time.monotonic() < deadline, seen
        time.sleep(0.01)
    assert ("building", "storing") in seen and ("building", "arc_costs") in seen, seen
    order = [stage for _, stage in seen]
    assert order.index("storing") < order.index("arc_costs") < order.index("done"), seen
    assert status["build_seconds"] >= 2 * pause, status
    listed = client.get(f"/v1/fields/{vortex_id}/roadmaps").json()
    assert [r["build_seconds"] for r in listed] == [status["build_seconds"]]


# -- replicas on one PostgreSQL store -------------------------------------------------------
@pytest.fixture
def replicas(postgres_url, tmp_path):
    opened: list[TestClient] = []
    for k in range(2):
        settings = Settings(data_dir=tmp_path / f"replica{k}", database_url=postgres_url,
                            **LIMITS)
        client = TestClient(create_app(settings))
        client.__enter__()
        opened.append(client)
    yield opened
    for client in opened:
        client.__exit__(None, None, None)


def test_a_roadmap_id_built_on_one_replica_plans_on_another(replicas):
    a, b = replicas
    field_id = upload(a, field_body("vortex"))
    status = build(a, field_id)
    for operation, body in REQUESTS.items():
        r = b.post(f"/v1/fields/{field_id}/{operation}",
                   json={**body, "roadmap_id": status["id"]})
        assert r.status_code == 200, (operation, r.text)
        assert roadmap_of(operation, r.json())["id"] == status["id"]
    assert builds(b) == 0
    assert b.get(status["href"]).json()["build_seconds"] == pytest.approx(
        status["build_seconds"])
