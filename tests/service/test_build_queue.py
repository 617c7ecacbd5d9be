"""Background roadmap builds: bounded per tenant (429) and overall (503), both with
Retry-After and a problem naming the limit; identical requests answer one job; tenants'
builds take turns, so a small build does not wait behind another tenant's backlog."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import pytest

import service.roadmaps as roadmaps_module
from service.auth import key_digest
from tests.service.conftest import SAMPLES, assert_problem, field_body

KEYS = {"alpha-key": "alpha", "beta-key": "beta", "gamma-key": "gamma"}
GRANTS = {key_digest(k): {"tenant": t, "role": "read-write"} for k, t in KEYS.items()}
ALPHA, BETA, GAMMA = ({"Authorization": f"Bearer {k}"} for k in KEYS)


class HeldBuilds:
    """Replaces the roadmap build so that each one waits for :meth:`release`, recording the
    order in which builds start (by seed)."""

    def __init__(self, monkeypatch) -> None:
        self.started: list[int] = []
        self.gate = threading.Event()
        self.one_started = threading.Semaphore(0)
        real = roadmaps_module.build_roadmap

        def held(field_, params, progress=None):
            self.started.append(params.seed)
            self.one_started.release()
            assert self.gate.wait(60)
            return real(field_, params, progress)

        monkeypatch.setattr(roadmaps_module, "build_roadmap", held)

    def wait_started(self, count: int = 1) -> None:
        for _ in range(count):
            assert self.one_started.acquire(timeout=30), self.started

    def release(self) -> None:
        self.gate.set()


def start(client, field_id: str, seed: int, headers: dict | None = None):
    return client.post(f"/v1/fields/{field_id}/roadmaps",
                       json={"samples": SAMPLES, "seed": seed}, headers=headers or {})


def upload(client, headers: dict | None = None) -> str:
    r = client.post("/v1/fields", json=field_body("blob"), headers=headers or {})
    assert r.status_code in (200, 201), r.text
    return r.json()["id"]


def wait_ready(client, href: str, headers: dict | None = None) -> None:
    import time

    deadline = time.monotonic() + 60
    while client.get(href, headers=headers or {}).json()["status"] != "ready":
        assert time.monotonic() < deadline
        time.sleep(0.05)


def test_a_tenant_over_its_build_bound_gets_429_and_others_still_build(make_client,
                                                                      monkeypatch):
    held = HeldBuilds(monkeypatch)
    client = make_client(api_keys=GRANTS, build_threads=1, max_builds_per_tenant=2)
    alpha_field, beta_field = upload(client, ALPHA), upload(client, BETA)
    assert [start(client, alpha_field, s, ALPHA).status_code for s in (1, 2)] == [202, 202]
    refused = start(client, alpha_field, 3, ALPHA)
    problem = assert_problem(refused, 429, "too_many_builds")
    assert int(refused.headers["Retry-After"]) > 0
    assert problem["maximum"] == 2 and "max_builds_per_tenant" in problem["detail"]
    assert "per tenant" in problem["limit"]
    assert start(client, beta_field, 1, BETA).status_code == 202  # beta has its own bound
    held.release()
    for seed in (1, 2):
        wait_ready(client, start(client, alpha_field, seed, ALPHA).json()["href"], ALPHA)
    assert start(client, alpha_field, 3, ALPHA).status_code == 202  # room again


def test_the_service_over_its_build_bound_gets_503_with_retry_after(make_client, monkeypatch,
                                                                    allow_5xx):
    """(allow_5xx: the 503 is the answer under test, not a bug.)"""
    held = HeldBuilds(monkeypatch)
    client = make_client(api_keys=GRANTS, build_threads=1, max_builds_per_tenant=2,
                         max_builds=3)
    alpha_field, beta_field = upload(client, ALPHA), upload(client, BETA)
    gamma_field = upload(client, GAMMA)
    assert [start(client, alpha_field, s, ALPHA).status_code for s in (1, 2)] == [202, 202]
    assert start(client, beta_field, 1, BETA).status_code == 202
    refused = start(client, gamma_field, 1, GAMMA)
    problem = assert_problem(refused, 503, "build_queue_full")
    assert int(refused.headers["Retry-After"]) > 0
    assert problem["maximum"] == 3 and "max_builds" in problem["detail"]
    held.release()
    for field_id, seed, key in ((alpha_field, 1, ALPHA), (alpha_field, 2, ALPHA),
                                (beta_field, 1, BETA)):
        wait_ready(client, start(client, field_id, seed, key).json()["href"], key)
    assert start(client, gamma_field, 1, GAMMA).status_code == 202  # room again


def test_identical_requests_answer_one_job_and_take_one_slot(make_client, monkeypatch):
    held = HeldBuilds(monkeypatch)
    client = make_client(build_threads=1, max_builds_per_tenant=1)
    field_id = upload(client)
    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(lambda _: start(client, field_id, 5), range(16)))
    assert {r.status_code for r in answers} == {202}, [r.text for r in answers]
    assert len({r.json()["href"] for r in answers}) == 1
    assert len({r.headers["Location"] for r in answers}) == 1
    held.wait_started()
    assert client.app.state.runtime.builds.pending() == 1  # one build queued, not 16
    # Parameters spelled differently but meaning the same roadmap are the same request.
    same = client.post(f"/v1/fields/{field_id}/roadmaps",
                       json={"samples": SAMPLES, "seed": 5, "sampler": "halton"})
    assert same.status_code == 202 and same.json()["href"] == answers[0].json()["href"]
    held.release()
    href = answers[0].json()["href"]
    wait_ready(client, href)
    assert held.started == [5]  # built once
    again = start(client, field_id, 5)
    assert again.status_code == 200 and again.json()["href"] == href


def test_tenants_take_turns_so_a_small_build_skips_another_tenants_backlog(make_client,
                                                                          monkeypatch):
    held = HeldBuilds(monkeypatch)
    client = make_client(api_keys=GRANTS, build_threads=1, max_builds_per_tenant=8)
    alpha_field, beta_field = upload(client, ALPHA), upload(client, BETA)
    assert start(client, alpha_field, 1, ALPHA).status_code == 202
    held.wait_started()  # alpha's first build holds the only thread
    assert all(start(client, alpha_field, s, ALPHA).status_code == 202 for s in (2, 3, 4))
    assert start(client, beta_field, 100, BETA).status_code == 202
    held.release()
    wait_ready(client, start(client, beta_field, 100, BETA).json()["href"], BETA)
    for seed in (2, 3, 4):
        wait_ready(client, start(client, alpha_field, seed, ALPHA).json()["href"], ALPHA)
    assert held.started == [1, 100, 2, 3, 4]


@pytest.mark.parametrize("name", ["max_builds_per_tenant", "max_builds"])
def test_build_bounds_refuse_nonsense_settings(make_settings, name):
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        make_settings(**{name: 0})


def test_a_build_that_finishes_before_its_answer_is_still_answered_202(client, monkeypatch):
    """A new build is accepted (202, queued), never "already built" (200), however fast it
    is: here the queue runs it before the POST has answered."""
    fid = client.post("/v1/fields", json=field_body("blob")).json()["id"]
    runtime = client.app.state.runtime
    monkeypatch.setattr(runtime.builds, "submit", lambda tenant, work: work())
    first = client.post(f"/v1/fields/{fid}/roadmaps", json={"samples": SAMPLES, "seed": 5})
    assert first.status_code == 202, first.text
    assert first.json()["status"] == "queued"
    assert client.get(first.headers["Location"]).json()["status"] == "ready"
    again = client.post(f"/v1/fields/{fid}/roadmaps", json={"samples": SAMPLES, "seed": 5})
    assert again.status_code == 200 and again.json()["status"] == "ready", again.text
