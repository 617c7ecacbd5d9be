"""One tenant's builds must never stop everyone's heavy requests (issue 42, items 2 and 6).

Builds are shared handles in one queue, taken tenant by tenant: another tenant's first
build goes before a tenant's queued ones; a request answered 504 frees its heavy thread
while the build it waited for is still running (also when an explicit build joined it,
which then waits for it itself); a queued build whose waiters left is dropped without
costing a worker restart; builds are bounded in time (max_build_seconds) and explicit ones
can be cancelled (DELETE .../roadmaps/{id}); the worker's field cache is per tenant; and
only read-write keys start explicit builds. Checked by behaviour (statuses, pool load,
worker process ids, messages sent), never by timing.
"""

from __future__ import annotations

import threading

import pytest

from service import build_workers
from service.auth import key_digest
from tests.service.conftest import HeldBuild, assert_problem, field_body
from tests.service.servers import wait_for

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

KEYS = {"alpha-rw": ("alpha", "read-write"), "alpha-ro": ("alpha", "read"),
        "beta-rw": ("beta", "read-write")}
GRANTS = {key_digest(k): {"tenant": t, "role": r} for k, (t, r) in KEYS.items()}

#: A build that takes a worker process a few seconds (about 1 s per 60k samples here).
BIG = 120_000


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def upload_as(client, key: str, shape=(11, 11)) -> str:
    r = client.post("/v1/fields", json=field_body("blob", shape), headers=auth(key))
    assert r.status_code in (200, 201), r.text
    return r.json()["id"]


def plan(client, key: str, field_id: str, samples: int = 300, seed: int = 0):
    return client.post(f"/v1/fields/{field_id}/plan", headers=auth(key), json={
        "start": [1, 1], "goal": [9, 9], "roadmap": {"samples": samples, "seed": seed}})


def status(client, key: str, href: str) -> dict:
    return client.get(href, headers=auth(key)).json()


class HeldWorkerBuild:
    """Holds the first build sent to a build worker, in the server before it is sent,
    until :meth:`release`: a test then does not depend on how long a build takes (a
    120k-sample build of these fields takes 0.3 s on a quiet machine)."""

    def __init__(self, monkeypatch) -> None:
        self.taken, self.gate = threading.Event(), threading.Event()
        real = build_workers._Worker.build

        def held(worker, *args, **kwargs):
            if not self.taken.is_set():
                self.taken.set()
                assert self.gate.wait(60)
            return real(worker, *args, **kwargs)

        monkeypatch.setattr(build_workers._Worker, "build", held)

    def wait_taken(self) -> None:
        assert self.taken.wait(60), "no build reached a worker"

    def release(self) -> None:
        self.gate.set()


def worker_settings(**overrides):
    return {"api_keys": GRANTS, "build_processes": 1, "max_samples": BIG,
            "request_timeout": 60} | overrides


# -- fairness: another tenant's first build goes first --------------------------------------
def test_another_tenants_cold_plan_goes_before_a_tenants_queued_builds(make_client,
                                                                      monkeypatch):
    # Alpha's first build holds the worker (held here, in the server, before it is sent)
    # while alpha's second and then beta's cold plan queue: the worker takes beta's next.
    # (Timing cannot show it: a 120k build of these fields takes 0.3 s on a quiet machine.)
    taken: list[tuple[str, int]] = []
    first_taken, release = threading.Event(), threading.Event()
    real = build_workers._Worker.build

    def spied(self, field_, params, progress, check, cache_key):
        taken.append((cache_key.split("/")[0], params.seed))
        if len(taken) == 1:
            first_taken.set()
            assert release.wait(60)
        return real(self, field_, params, progress, check, cache_key)

    monkeypatch.setattr(build_workers._Worker, "build", spied)
    client = make_client(**worker_settings())
    workers = client.app.state.runtime.build_workers
    alpha, beta = upload_as(client, "alpha-rw"), upload_as(client, "beta-rw", (12, 12))
    hrefs = []
    for seed in (1, 2):
        r = client.post(f"/v1/fields/{alpha}/roadmaps", headers=auth("alpha-rw"),
                        json={"samples": BIG, "seed": seed})
        assert r.status_code == 202, r.text
        hrefs.append(r.json()["href"])
    assert first_taken.wait(60)
    wait_for(lambda: True if workers.pending("alpha") == (1, 1) else None, 60, 0.02,
             "alpha's second build to queue")
    answers: list = []
    beta_plan = threading.Thread(target=lambda: answers.append(plan(client, "beta-rw", beta)))
    beta_plan.start()
    try:
        wait_for(lambda: True if workers.pending("beta")[1] == 1 else None, 60, 0.02,
                 "beta's build to queue")
    finally:
        release.set()
    beta_plan.join(120)
    assert answers and answers[0].status_code == 200, answers
    for href in hrefs:
        wait_for(lambda href=href: True if status(client, "alpha-rw", href)["status"]
                 == "ready" else None, 120, 0.1, "alpha's builds to finish")
    assert [tenant for tenant, _ in taken] == ["alpha", "beta", "alpha"], taken
    # Alpha's two builds start on their own threads, so either may reach the worker first;
    # whichever queued second goes after beta's.
    assert {taken[0][1], taken[2][1]} == {1, 2}, taken


def test_an_abandoned_queued_cold_plan_costs_no_worker_restart(make_client, allow_5xx,
                                                                monkeypatch):
    # Alpha's build holds the worker while beta's cold plan waits and is answered 504.
    held = HeldWorkerBuild(monkeypatch)
    client = make_client(**worker_settings(request_timeout=1.5))
    alpha, beta = upload_as(client, "alpha-rw"), upload_as(client, "beta-rw", (12, 12))
    r = client.post(f"/v1/fields/{alpha}/roadmaps", headers=auth("alpha-rw"),
                    json={"samples": BIG})
    assert r.status_code == 202, r.text
    href = r.json()["href"]
    held.wait_taken()
    workers = client.app.state.runtime.build_workers
    before = workers.worker_pids()
    try:
        assert_problem(plan(client, "beta-rw", beta), 504, "timeout")  # queued behind alpha's
    finally:
        held.release()
    wait_for(lambda: True if status(client, "alpha-rw", href)["status"] == "ready" else None,
             120, 0.1, "alpha's build to finish")
    assert plan(client, "beta-rw", beta).status_code == 200
    assert workers.worker_pids() == before  # nobody killed the worker


def test_a_tenant_may_queue_only_so_many_builds_for_the_workers(make_client, monkeypatch):
    held = HeldWorkerBuild(monkeypatch)
    client = make_client(**worker_settings(max_waiting_builds_per_tenant=1))
    alpha = upload_as(client, "alpha-rw")
    first = client.post(f"/v1/fields/{alpha}/roadmaps", headers=auth("alpha-rw"),
                        json={"samples": BIG}).json()["href"]
    held.wait_taken()
    try:
        second = client.post(f"/v1/fields/{alpha}/roadmaps", headers=auth("alpha-rw"),
                             json={"samples": BIG, "seed": 1}).json()["href"]
        wait_for(lambda: True if client.app.state.runtime.build_workers.pending("alpha")
                 == (1, 1) else None, 60, 0.05, "alpha's second build to queue")
        assert_problem(plan(client, "alpha-rw", alpha), 429, "too_many_builds")
        client.delete(second, headers=auth("alpha-rw"))
        client.delete(first, headers=auth("alpha-rw"))
    finally:
        held.release()


# -- a 504 frees its heavy thread -------------------------------------------------------------
def cold_plan_in_background(client, field_id: str, answers: list) -> threading.Thread:
    thread = threading.Thread(target=lambda: answers.append(plan(client, "alpha-rw",
                                                                 field_id, samples=200)))
    thread.start()
    return thread


@pytest.mark.parametrize("explicit", [False, True], ids=["plan alone", "explicit joined"])
def test_a_cold_plan_answered_504_frees_its_heavy_thread_while_the_build_runs(
        make_client, monkeypatch, allow_5xx, explicit):
    client = make_client(api_keys=GRANTS, request_timeout=1.0)
    field_id = upload_as(client, "alpha-rw")
    held = HeldBuild(monkeypatch, "neighbours")
    answers: list = []
    thread = cold_plan_in_background(client, field_id, answers)
    held.wait_entered()
    if explicit:
        r = client.post(f"/v1/fields/{field_id}/roadmaps", headers=auth("alpha-rw"),
                        json={"samples": 200})
        assert r.status_code == 202, r.text
    thread.join(60)
    assert_problem(answers[0], 504, "timeout")
    pool = client.app.state.runtime.heavy_pool
    wait_for(lambda: True if pool.load() == (0, 0) else None, 10, 0.02,
             "the heavy thread to be free")
    assert not held.gate.is_set()  # the build is still held, so still running
    held.release()
    if explicit:  # it went on without the plan, waited for by the build's own thread
        href = r.json()["href"]
        done = wait_for(lambda: s if (s := status(client, "alpha-rw", href))["status"]
                        in ("ready", "failed") else None, 60, 0.05, "the explicit build")
        assert done["status"] == "ready", done
    assert plan(client, "alpha-rw", field_id, samples=200).status_code == 200


# -- the worker's field cache is per tenant ---------------------------------------------------
def test_a_field_another_tenant_sent_to_the_worker_is_sent_again(make_client, monkeypatch):
    sent: list[str] = []
    real = build_workers._Worker._send

    def counted(self, message):
        sent.append(message[0])
        return real(self, message)

    monkeypatch.setattr(build_workers._Worker, "_send", counted)
    client = make_client(**worker_settings())
    alpha, beta = upload_as(client, "alpha-rw"), upload_as(client, "beta-rw")
    assert plan(client, "alpha-rw", alpha).status_code == 200
    assert plan(client, "alpha-rw", alpha, seed=1).status_code == 200  # held: not sent
    assert sent.count("field") == 1
    assert plan(client, "beta-rw", beta).status_code == 200  # same content, other tenant
    assert sent.count("field") == 2, sent


# -- builds are bounded in time ---------------------------------------------------------------
def test_a_build_longer_than_max_build_seconds_fails_with_what_to_change(make_client):
    # A 120k-sample build of this field takes 0.3 s and more from its first report on a
    # quiet machine (and 0.5 s was not always too long): 0.02 s always is.
    client = make_client(**worker_settings(max_build_seconds=0.02))
    field_id = upload_as(client, "alpha-rw")
    href = client.post(f"/v1/fields/{field_id}/roadmaps", headers=auth("alpha-rw"),
                       json={"samples": BIG}).json()["href"]
    done = wait_for(lambda: s if (s := status(client, "alpha-rw", href))["status"]
                    == "failed" else None, 120, 0.05, "the build to be stopped")
    assert done["error"]["code"] == "build_too_slow", done
    assert "max_build_seconds" in done["error"]["detail"]
    assert "fewer samples" in done["error"]["detail"]
    # A cold plan's build is bounded too, and the service goes on.
    problem = assert_problem(plan(client, "alpha-rw", field_id, samples=BIG, seed=3), 422,
                             "build_too_slow")
    assert "CROWDPATH_MAX_BUILD_SECONDS" in problem["detail"]
    client.app.state.runtime.build_workers.max_seconds = None  # (a small build may take 0.02 s)
    assert plan(client, "alpha-rw", field_id).status_code == 200


# -- explicit builds can be cancelled ---------------------------------------------------------
@pytest.fixture
def keyed_store(request, make_client):
    """An app with the three keys, on sqlite and on a throwaway PostgreSQL."""
    if request.param == "sqlite":
        return make_client(api_keys=GRANTS)
    return make_client(api_keys=GRANTS, database_url=request.getfixturevalue("postgres_url"))


@pytest.mark.parametrize("keyed_store", ["sqlite", "postgres"], indirect=True)
def test_delete_cancels_an_explicit_build_in_progress(keyed_store, monkeypatch):
    client = keyed_store
    field_id = upload_as(client, "alpha-rw")
    held = HeldBuild(monkeypatch, "neighbours")
    r = client.post(f"/v1/fields/{field_id}/roadmaps", headers=auth("alpha-rw"),
                    json={"samples": 200})
    assert r.status_code == 202, r.text
    href = r.json()["href"]
    held.wait_entered()
    assert_problem(client.delete(href, headers=auth("beta-rw")), 404)  # another tenant's
    assert client.delete(href, headers=auth("alpha-rw")).status_code == 204
    cancelled = status(client, "alpha-rw", href)
    assert cancelled["status"] == "failed" and cancelled["error"]["code"] == "build_cancelled"
    held.release()
    rt = client.app.state.runtime
    wait_for(lambda: True if rt.build_workers.pending() == (0, 0) else None, 60, 0.02,
             "the cancelled build to stop")
    assert status(client, "alpha-rw", href)["error"]["code"] == "build_cancelled"
    assert rt.cache.roadmaps.stats().entries == 0  # stopped, not finished
    assert client.delete(href, headers=auth("alpha-rw")).status_code == 204  # idempotent
    assert_problem(client.delete(f"/v1/fields/{field_id}/roadmaps/nope",
                                 headers=auth("alpha-rw")), 404, "not_found")
    # Asked for again, it builds; a ready roadmap has no build to cancel.
    again = client.post(f"/v1/fields/{field_id}/roadmaps", headers=auth("alpha-rw"),
                        json={"samples": 200})
    assert again.status_code == 202, again.text
    wait_for(lambda: True if status(client, "alpha-rw", href)["status"] == "ready" else None,
             60, 0.05, "the build asked for again")
    assert_problem(client.delete(href, headers=auth("alpha-rw")), 409, "roadmap_ready")
    # Another tenant cannot see (or cancel) it.
    assert_problem(client.delete(href, headers=auth("beta-rw")), 404)


def test_a_build_being_stored_is_not_cancelled_behind_its_back(make_client, monkeypatch):
    # Storing and the arc costs take no cancellation: a DELETE then answered 204 and said
    # "cancelled" while the build went on to ready. Now it is a 409, and the build ends ready.
    from service.roadmaps import RoadmapRegistry

    client = make_client(api_keys=GRANTS)
    field_id = upload_as(client, "alpha-rw")
    storing, release = threading.Event(), threading.Event()
    store_it = RoadmapRegistry._ensure_stored

    def held_store(self, *args, **kwargs):
        storing.set()
        release.wait(30)
        return store_it(self, *args, **kwargs)

    monkeypatch.setattr(RoadmapRegistry, "_ensure_stored", held_store)
    r = client.post(f"/v1/fields/{field_id}/roadmaps", headers=auth("alpha-rw"),
                    json={"samples": 200})
    assert r.status_code == 202, r.text
    href = r.json()["href"]
    assert storing.wait(30)
    try:
        p = assert_problem(client.delete(href, headers=auth("alpha-rw")), 409,
                           "build_not_cancellable")
        assert "storing" in p["detail"]
    finally:
        release.set()
    wait_for(lambda: True if status(client, "alpha-rw", href)["status"] == "ready" else None,
             60, 0.05, "the build to be ready")


def test_delete_of_a_build_in_a_worker_stops_the_worker(make_client, monkeypatch):
    held = HeldWorkerBuild(monkeypatch)
    client = make_client(**worker_settings())
    field_id = upload_as(client, "alpha-rw")
    href = client.post(f"/v1/fields/{field_id}/roadmaps", headers=auth("alpha-rw"),
                       json={"samples": BIG}).json()["href"]
    held.wait_taken()
    workers = client.app.state.runtime.build_workers
    (pid,) = workers.worker_pids()
    try:
        assert client.delete(href, headers=auth("alpha-rw")).status_code == 204
    finally:
        held.release()  # sent to the worker now, its first report stops it
    wait_for(lambda: True if pid not in workers.worker_pids() else None, 10, 0.05,
             "the worker to be stopped")
    assert status(client, "alpha-rw", href)["error"]["code"] == "build_cancelled"


# -- read keys --------------------------------------------------------------------------------
def test_a_read_key_may_plan_build_and_cancel_but_not_store_a_field(make_client):
    # The decision: a read key's cold plan builds a roadmap anyway, so explicit builds (what
    # the viewer shows progress of) are open to it on the same bounds; deleting or
    # uploading stored data is not.
    client = make_client(api_keys=GRANTS)
    field_id = upload_as(client, "alpha-rw")
    r = client.post(f"/v1/fields/{field_id}/roadmaps", headers=auth("alpha-ro"),
                    json={"samples": 200})
    assert r.status_code in (200, 202), r.text
    assert client.delete(r.json()["href"], headers=auth("alpha-ro")).status_code in (204, 409)
    assert plan(client, "alpha-ro", field_id).status_code == 200
    assert_problem(client.delete(f"/v1/fields/{field_id}", headers=auth("alpha-ro")), 403)


# -- roadmaps make room for uploads -----------------------------------------------------------
def build_ready(client, key: str, field_id: str, samples: int, seed: int = 0) -> str:
    r = client.post(f"/v1/fields/{field_id}/roadmaps", headers=auth(key),
                    json={"samples": samples, "seed": seed})
    assert r.status_code in (200, 202), r.text
    href = r.json()["href"]
    wait_for(lambda: True if status(client, key, href)["status"] == "ready" else None, 60,
             0.05, "the build")
    return r.json()["id"]


@pytest.mark.parametrize("keyed_store", ["sqlite", "postgres"], indirect=True)
def test_eviction_takes_the_least_recently_used_roadmaps_of_the_biggest_tenant(keyed_store):
    client = keyed_store
    alpha, beta = upload_as(client, "alpha-rw"), upload_as(client, "beta-rw")
    old, new = (build_ready(client, "alpha-rw", alpha, 2000, seed) for seed in (1, 2))
    beta_one = build_ready(client, "beta-rw", beta, 300)
    store = client.app.state.runtime.raw_store
    assert store.evict_roadmaps(1) == [("alpha", old)]  # alpha's take the most bytes
    assert [r.key for r in store.list_roadmaps("alpha", alpha)] == [new]
    assert [r.key for r in store.list_roadmaps("beta", beta)] == [beta_one]


def test_an_upload_to_a_store_full_of_roadmaps_evicts_roadmaps_not_the_upload(make_client):
    from tests.service.test_disk_full import fill_up

    client = make_client(api_keys=GRANTS)
    alpha = upload_as(client, "alpha-rw")
    built = [build_ready(client, "alpha-rw", alpha, 3000, seed)
             for seed in range(4)]
    fill_up(client)
    r = client.post("/v1/fields", json=field_body("vortex", (20, 20)), headers=auth("beta-rw"))
    assert r.status_code == 201, r.text  # not 507: alpha's roadmaps made room
    left = [rec.key for rec in client.app.state.runtime.raw_store.list_roadmaps("alpha", alpha)]
    assert len(left) < len(built)
    listed = {j["id"] for j in client.get(f"/v1/fields/{alpha}/roadmaps",
                                          headers=auth("alpha-rw")).json()}
    assert listed == set(left)  # evicted ones are not listed as ready


def test_a_build_cancelled_while_it_waits_for_a_thread_frees_its_place(make_client,
                                                                        monkeypatch):
    client = make_client(api_keys=GRANTS, build_threads=1, max_builds_per_tenant=2)
    field_id = upload_as(client, "alpha-rw")
    held = HeldBuild(monkeypatch, "neighbours")

    def post(seed: int):
        return client.post(f"/v1/fields/{field_id}/roadmaps", headers=auth("alpha-rw"),
                           json={"samples": 200, "seed": seed})

    running = post(1).json()["href"]
    held.wait_entered()  # the one build thread is busy with it
    waiting = post(2).json()["href"]
    assert_problem(post(3), 429, "too_many_builds")
    assert client.delete(waiting, headers=auth("alpha-rw")).status_code == 204
    assert status(client, "alpha-rw", waiting)["error"]["code"] == "build_cancelled"
    assert post(3).status_code == 202  # its place was freed at once, not when a thread came
    held.release()
    wait_for(lambda: True if status(client, "alpha-rw", running)["status"] == "ready"
             else None, 60, 0.05, "the running build")
