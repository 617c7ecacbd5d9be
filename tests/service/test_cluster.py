"""Replicas on one PostgreSQL store: any replica answers for any field, a roadmap is built
once in the cluster, deletes reach every replica, statuses agree, dead builders are replaced.

Each replica is an application of its own (own caches, pools, listener) in this process,
on one fresh database of the session's throwaway PostgreSQL server; the real-process test
with HAProxy and SIGKILL is test_replicas.py.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time

import psycopg
import pytest
from fastapi.testclient import TestClient

import service.roadmaps as roadmaps_module
from service.cluster import PostgresCoordinator
from service.settings import Settings
from tests.service.conftest import (LIMITS, SAMPLES, HeldBuild, assert_problem, field_body,
                                    metric, plan_body)

PLAN = plan_body()


@pytest.fixture
def replicas(postgres_url, tmp_path):
    """make(n) -> n TestClients on one database (closed at the end)."""
    from service.app import create_app

    opened: list[TestClient] = []

    def make(count: int = 2) -> list[TestClient]:
        for k in range(count):
            settings = Settings(data_dir=tmp_path / f"replica{len(opened)}",
                                database_url=postgres_url, **LIMITS)
            client = TestClient(create_app(settings))
            client.__enter__()
            opened.append(client)
        return opened[-count:]

    yield make
    for client in opened:
        client.__exit__(None, None, None)


def builds(client: TestClient) -> float:
    return metric(client.get("/metrics").text, "crowdpath_roadmap_build_seconds_count")


def upload(client: TestClient, name: str = "blob") -> str:
    r = client.post("/v1/fields", json=field_body(name))
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_any_replica_answers_for_a_field_another_stored(replicas):
    a, b = replicas(2)
    field_id = upload(a)
    assert b.get(f"/v1/fields/{field_id}").status_code == 200
    assert [f["id"] for f in b.get("/v1/fields").json()["items"]] == [field_id]


def test_a_roadmap_built_by_one_replica_is_loaded_not_rebuilt_by_another(replicas):
    a, b = replicas(2)
    field_id = upload(a)
    assert a.post(f"/v1/fields/{field_id}/plan", json=PLAN).status_code == 200
    assert builds(a) == 1
    plan_b = b.post(f"/v1/fields/{field_id}/plan", json=PLAN)
    assert plan_b.status_code == 200 and builds(b) == 0
    assert plan_b.json()["path"] == a.post(f"/v1/fields/{field_id}/plan",
                                           json=PLAN).json()["path"]


def test_concurrent_cold_plans_on_two_replicas_build_once(replicas, monkeypatch):
    a, b = replicas(2)
    field_id = upload(a)
    calls, started = [], threading.Event()
    real_build = roadmaps_module.build_roadmap

    def slow_build(*args, **kwargs):
        calls.append(threading.current_thread().name)
        started.set()
        time.sleep(1.0)  # long enough for the other replica to find the claim
        return real_build(*args, **kwargs)

    monkeypatch.setattr(roadmaps_module, "build_roadmap", slow_build)
    answers = {}

    def ask(name, client):
        answers[name] = client.post(f"/v1/fields/{field_id}/plan", json=PLAN)

    first = threading.Thread(target=ask, args=("a", a))
    first.start()
    assert started.wait(30)
    second = threading.Thread(target=ask, args=("b", b))
    second.start()
    first.join(60)
    second.join(60)
    assert answers["a"].status_code == answers["b"].status_code == 200
    assert len(calls) == 1 and builds(a) + builds(b) == 1


def test_a_delete_on_one_replica_is_a_404_on_every_replica_within_a_second(replicas):
    a, b, c = replicas(3)
    field_id = upload(a)
    for client in (b, c):  # each has the field decoded in its cache
        assert client.post(f"/v1/fields/{field_id}/plan", json=PLAN).status_code == 200
    assert a.delete(f"/v1/fields/{field_id}").status_code == 204
    deleted = time.monotonic()
    for client in (b, c):
        while client.post(f"/v1/fields/{field_id}/plan", json=PLAN).status_code != 404:
            assert time.monotonic() - deleted < 1.0, "a replica still plans on a deleted field"
            time.sleep(0.02)
        assert client.get(f"/v1/fields/{field_id}").status_code == 404


def test_tenants_stay_apart_across_replicas(postgres_url, tmp_path):
    from service.app import create_app
    from tests.service.test_auth import GRANTS, auth

    # Entered as contexts, so that each app's lifespan closes its runtime: a client only
    # closed left both replicas' cluster listeners running for the rest of the session.
    with contextlib.ExitStack() as stack:
        clients = [stack.enter_context(TestClient(create_app(Settings(
            data_dir=tmp_path / f"r{k}", database_url=postgres_url, api_keys=GRANTS,
            **LIMITS)))) for k in range(2)]
        field_id = clients[0].post("/v1/fields", json=field_body("blob"),
                                   headers=auth("alpha-rw")).json()["id"]
        assert clients[1].get(f"/v1/fields/{field_id}", headers=auth("alpha-ro")).status_code \
            == 200
        assert clients[1].get(f"/v1/fields/{field_id}", headers=auth("beta-rw")).status_code \
            == 404


def test_every_replica_reports_the_same_build_status(replicas, monkeypatch):
    a, b = replicas(2)
    field_id = upload(a)
    release, building = threading.Event(), threading.Event()
    real_build = roadmaps_module.build_roadmap

    def held_build(field_, params, progress=None):
        progress("sampling", 0.0)
        building.set()
        assert release.wait(30)
        return real_build(field_, params, progress)

    monkeypatch.setattr(roadmaps_module, "build_roadmap", held_build)
    spec = {"samples": SAMPLES, "seed": 7}
    started = a.post(f"/v1/fields/{field_id}/roadmaps", json=spec)
    assert started.status_code == 202
    href = started.json()["href"]
    assert building.wait(30)
    seen_b = b.get(href).json()
    assert seen_b["status"] == "building"  # the claim, before any renewal
    deadline = time.monotonic() + 15
    while seen_b["stage"] != "sampling":  # a lease renewal carries the progress
        assert time.monotonic() < deadline, seen_b
        time.sleep(0.1)
        seen_b = b.get(href).json()
    seen_a = a.get(href).json()
    assert seen_a["status"] == seen_b["status"] == "building"
    assert seen_b["id"] == seen_a["id"]
    assert [r["status"] for r in b.get(f"/v1/fields/{field_id}/roadmaps").json()] == [
        "building"]
    release.set()
    deadline = time.monotonic() + 30
    while {a.get(href).json()["status"], b.get(href).json()["status"]} != {"ready"}:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert b.get(href).json()["vertices"] == a.get(href).json()["vertices"]


def test_a_failed_build_is_reported_by_every_replica_and_can_be_retried(replicas, monkeypatch):
    from core import InvalidParameterError

    a, b = replicas(2)
    field_id = upload(a)
    real_build = roadmaps_module.build_roadmap
    monkeypatch.setattr(roadmaps_module, "build_roadmap", lambda *args: (_ for _ in ()).throw(
        InvalidParameterError("no room for samples", parameter="samples")))
    spec = {"samples": SAMPLES, "seed": 3}
    href = a.post(f"/v1/fields/{field_id}/roadmaps", json=spec).json()["href"]
    deadline = time.monotonic() + 30
    while a.get(href).json()["status"] != "failed":
        assert time.monotonic() < deadline
        time.sleep(0.05)
    failed = b.get(href).json()
    assert failed["status"] == "failed" and failed["error"]["code"] == "invalid_parameter"
    monkeypatch.setattr(roadmaps_module, "build_roadmap", real_build)
    plan = dict(PLAN, roadmap=spec)
    assert b.post(f"/v1/fields/{field_id}/plan", json=plan).status_code == 200  # retried
    assert b.get(href).json()["status"] == "ready" and builds(b) == 1


def test_a_dead_builders_claim_expires_and_another_replica_takes_the_build_over(
        replicas, postgres_url):
    from core import RoadmapParams, roadmap_key

    (a,) = replicas(1)
    field_id = upload(a)
    key = roadmap_key(field_id, RoadmapParams(samples=SAMPLES))
    with psycopg.connect(postgres_url, autocommit=True) as conn:  # a builder that died
        conn.execute(
            "INSERT INTO builds (tenant, key, field_id, params, owner, lease_until, status, "
            "progress, stage, started) VALUES ('public', %s, %s, '{}', 'gone:1:dead', "
            "clock_timestamp() + interval '1.5 seconds', 'building', 0.3, 'neighbours', 0)",
            (key, field_id))
    status = a.get(f"/v1/fields/{field_id}/roadmaps/{key}").json()
    assert status["status"] == "building" and status["stage"] == "neighbours"
    began = time.monotonic()
    assert a.post(f"/v1/fields/{field_id}/plan", json=PLAN).status_code == 200
    waited = time.monotonic() - began
    assert builds(a) == 1 and waited >= 1.0  # it waited for the lease, then built
    with psycopg.connect(postgres_url) as conn:
        assert conn.execute("SELECT count(*) FROM builds").fetchone() == (0,)


def test_an_unreachable_database_answers_503_and_the_service_recovers_by_itself(tmp_path):
    from service.app import create_app
    from tests.postgres_cluster import PostgresCluster

    own = PostgresCluster().start()  # its own server: this test stops it
    try:
        own.wait_ready()
        client = TestClient(create_app(Settings(data_dir=tmp_path, database_url=own.url,
                                                database_wait_seconds=1.0, **LIMITS)))
        with client:
            field_id = upload(client)
            own.stop("immediate")
            for r in (client.get("/v1/fields"), client.get(f"/v1/fields/{field_id}"),
                      client.post("/v1/fields", json=field_body("vortex"))):
                problem = assert_problem(r, 503, "store_unavailable")
                assert r.headers["Retry-After"] and "retry" in problem["detail"]
            assert client.get("/readyz").status_code == 503
            assert client.get("/healthz").status_code == 200
            own.start()
            own.wait_ready()
            deadline = time.monotonic() + 20
            while client.get("/readyz").status_code != 200:
                assert time.monotonic() < deadline, "the service did not recover"
                time.sleep(0.1)
            assert client.get(f"/v1/fields/{field_id}").status_code == 200
            assert client.post(f"/v1/fields/{field_id}/plan", json=PLAN).status_code == 200
    finally:
        own.destroy()


def test_the_listener_reconnects_and_then_drops_what_it_may_have_missed(postgres_url):
    from service.store.postgres import PostgresStore

    store = PostgresStore(postgres_url)
    heard: list[tuple] = []
    cluster = PostgresCoordinator(store, postgres_url)
    cluster.on_field_deleted(lambda tenant, field_id: heard.append((tenant, field_id)))
    try:
        with psycopg.connect(postgres_url, autocommit=True) as conn:
            conn.execute("SELECT pg_notify('crowdpath_fields', '[\"t\", \"f\"]')")
            deadline = time.monotonic() + 5
            while ("t", "f") not in heard:
                assert time.monotonic() < deadline
                time.sleep(0.02)
            # Cut the listener's connection: after reconnecting it reports a possible miss.
            conn.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE "
                         "query LIKE 'LISTEN%%' AND pid <> pg_backend_pid()")
        deadline = time.monotonic() + 10
        while (None, None) not in heard:
            assert time.monotonic() < deadline, heard
            time.sleep(0.05)
    finally:
        cluster.close()
        store.close()


def test_a_build_whose_replica_died_is_reported_failed_once_its_lease_lapses(
        replicas, postgres_url):
    from core import RoadmapParams, roadmap_key

    a, b = replicas(2)
    field_id = upload(a)
    key = roadmap_key(field_id, RoadmapParams(samples=SAMPLES))
    href = f"/v1/fields/{field_id}/roadmaps/{key}"
    with psycopg.connect(postgres_url, autocommit=True) as conn:  # a builder killed mid-way
        conn.execute(
            "INSERT INTO builds (tenant, key, field_id, params, owner, lease_until, status, "
            "progress, stage, started) VALUES ('public', %s, %s, %s, 'gone:1:dead', "
            "clock_timestamp() + interval '0.5 seconds', 'building', 0.3, 'neighbours', 0)",
            (key, field_id, '{"samples": %d}' % SAMPLES))
    assert a.get(href).json()["status"] == "building"
    time.sleep(0.8)
    for replica in (a, b):  # every replica says so, and the listing agrees
        status = replica.get(href).json()
        assert (status["status"], status["stage"]) == ("failed", "failed"), status
        assert status["error"]["code"] == "build_lost"
        assert "POST" in status["error"]["detail"]
        assert "gone" not in json.dumps(status)  # the lost replica's host and pid: log only
        listed = {job["id"]: job for job in replica.get(f"/v1/fields/{field_id}/roadmaps").json()}
        assert listed[key]["status"] == "failed"
    # Asking again takes the lapsed claim over and builds it.
    r = b.post(f"/v1/fields/{field_id}/roadmaps", json={"samples": SAMPLES})
    assert r.status_code in (200, 202), r.text
    deadline = time.monotonic() + 60
    while b.get(href).json()["status"] != "ready":
        assert time.monotonic() < deadline, b.get(href).json()
        time.sleep(0.1)
    assert a.get(href).json()["status"] == "ready"


def test_a_claim_marked_wanted_is_not_abandoned_and_wanting_a_released_one_fails(postgres_url):
    """Giving a claim up and another replica accepting its build are decided in one step:
    once wanted, the builder keeps it (and releases it when stored); once given up, wanting
    it fails, so the accepting replica builds it itself."""
    from service.store.postgres import PostgresStore

    store = PostgresStore(postgres_url)
    builder, accepter = (PostgresCoordinator(store, postgres_url) for _ in range(2))
    try:
        claim = builder.claim("t", "k", "f", {"samples": 1})
        assert claim is not None
        assert accepter.want("t", "k")
        assert not claim.abandon()  # wanted: built to the end
        assert accepter.build("t", "k").status == "building"
        claim.finish()
        assert accepter.build("t", "k") is None
        again = builder.claim("t", "k", "f", {"samples": 1})  # a new claim is not wanted
        assert again.abandon()
        assert accepter.build("t", "k") is None
        assert not accepter.want("t", "k")
    finally:
        for cluster in (builder, accepter):
            cluster.close()
        store.close()


def test_a_build_is_cancelled_on_its_replica_and_another_replica_says_where(replicas,
                                                                            monkeypatch):
    a, b = replicas(2)
    field_id = upload(a)
    held = HeldBuild(monkeypatch, "neighbours")
    started = a.post(f"/v1/fields/{field_id}/roadmaps", json={"samples": SAMPLES, "seed": 9})
    assert started.status_code == 202, started.text
    href = started.json()["href"]
    held.wait_entered()
    assert_problem(b.delete(href), 409, "build_elsewhere")  # B runs nothing of it
    assert a.delete(href).status_code == 204
    held.release()
    deadline = time.monotonic() + 30
    while (seen := b.get(href).json())["status"] != "failed":  # the claim carries it
        assert time.monotonic() < deadline, seen
        time.sleep(0.05)
    assert seen["error"]["code"] == "build_cancelled", seen
    assert a.get(href).json()["error"]["code"] == "build_cancelled"
