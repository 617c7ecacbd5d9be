"""A fair heavy pool and work that stops: one tenant's flood must not starve another tenant,
and a request answered 504 must free its thread soon after.

The pool's laws are tested in process with gated work (no timing): turns between tenants,
shares, who a full pool refuses, and what an abandoned request leaves behind. The flood is
tested against a real uvicorn process with two API keys for two tenants, asserting outcomes
(the quiet tenant's answers are 200, the flooder is the one refused) and bounding how long
the heavy threads stay busy after the flood's 504s by the configured timeout.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from service.problems import ServiceError
from service.admission import HeavyPool
from tests.service.conftest import (HeldBuild, assert_cancelled_build_left_nothing,
                                    assert_problem,
                                    field_body, plan_body, upload)
from tests.service.servers import CrashServer, wait_for

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


# -- the pool's laws, in process -------------------------------------------------------------
class Gates:
    """Work that records when it starts and waits until the test lets it finish."""

    def __init__(self) -> None:
        self.started: list[str] = []
        self.release: dict[str, threading.Event] = {}
        self.lock = threading.Lock()

    def work(self, name: str) -> str:
        with self.lock:
            self.started.append(name)
            gate = self.release.setdefault(name, threading.Event())
        assert gate.wait(30), f"{name} was never released"
        return name

    def open(self, name: str) -> None:
        with self.lock:
            self.release.setdefault(name, threading.Event()).set()

    async def until_started(self, count: int) -> None:
        for _ in range(3000):
            if len(self.started) >= count:
                return
            await asyncio.sleep(0.01)
        raise AssertionError(f"only {self.started} started")


def run_scenario(pool: HeavyPool, scenario) -> None:
    try:
        asyncio.run(scenario())
    finally:
        pool.close()


def test_a_free_thread_takes_turns_between_tenants_not_arrival_order():
    pool = HeavyPool(threads=1, queue=10, timeout=60)
    gates = Gates()

    async def scenario():
        tasks = [asyncio.create_task(pool.run(gates.work, f"flood{i}", tenant="flood"))
                 for i in range(4)]
        await gates.until_started(1)  # flood0 runs; flood1..3 wait
        tasks += [asyncio.create_task(pool.run(gates.work, f"quiet{i}", tenant="quiet"))
                  for i in range(2)]
        await asyncio.sleep(0.05)
        for started in range(2, 7):  # finish the running one, wait for the next to start
            gates.open(gates.started[-1])
            await gates.until_started(started)
        gates.open(gates.started[-1])
        assert await asyncio.gather(*tasks) == [f"flood{i}" for i in range(4)] + [
            "quiet0", "quiet1"]
        # The quiet tenant arrived behind three waiting flood requests yet went next, and
        # the two tenants then alternated.
        assert gates.started == ["flood0", "quiet0", "flood1", "quiet1", "flood2", "flood3"]

    run_scenario(pool, scenario)


def test_one_tenant_may_use_every_place_while_the_others_are_idle():
    pool = HeavyPool(threads=1, queue=3, timeout=60)
    gates = Gates()

    async def scenario():
        tasks = [asyncio.create_task(pool.run(gates.work, f"a{i}", tenant="a"))
                 for i in range(4)]
        await gates.until_started(1)
        assert pool.load() == (1, 3)
        with pytest.raises(ServiceError) as full:  # its own fifth is refused...
            await pool.run(gates.work, "a4", tenant="a")
        assert full.value.status == 503 and full.value.headers["Retry-After"] == "1"
        for name in ("a0", "a1", "a2", "a3"):
            gates.open(name)
        assert await asyncio.gather(*tasks) == ["a0", "a1", "a2", "a3"]

    run_scenario(pool, scenario)


def test_a_full_pool_refuses_the_tenant_over_its_share_not_the_one_under_it():
    pool = HeavyPool(threads=1, queue=3, timeout=60)
    gates = Gates()

    async def scenario():
        flood = [asyncio.create_task(pool.run(gates.work, f"flood{i}", tenant="flood"))
                 for i in range(4)]
        await gates.until_started(1)
        # Full: a quiet request takes the place of the flood's newest waiting one...
        quiet = [asyncio.create_task(pool.run(gates.work, "quiet0", tenant="quiet"))]
        await asyncio.sleep(0.05)
        assert flood[3].done() and isinstance(flood[3].exception(), ServiceError)
        assert flood[3].exception().status == 503
        # ... and a second one too (2 places each of 4); the third is over its share.
        quiet.append(asyncio.create_task(pool.run(gates.work, "quiet1", tenant="quiet")))
        await asyncio.sleep(0.05)
        assert flood[2].done() and flood[2].exception().status == 503
        with pytest.raises(ServiceError) as refused:
            await pool.run(gates.work, "quiet2", tenant="quiet")
        assert refused.value.status == 503
        assert pool.load() == (1, 3)  # never more than threads + queue
        for name in ("flood0", "quiet0", "flood1", "quiet1"):
            gates.open(name)
        assert await asyncio.gather(*quiet) == ["quiet0", "quiet1"]
        assert await asyncio.gather(*flood[:2]) == ["flood0", "flood1"]
        assert "flood2" not in gates.started and "flood3" not in gates.started

    run_scenario(pool, scenario)


def test_a_request_that_times_out_waiting_gives_its_place_back_and_never_runs():
    pool = HeavyPool(threads=1, queue=1, timeout=0.3)
    gates = Gates()

    async def scenario():
        running = asyncio.create_task(pool.run(gates.work, "first", tenant="a"))
        await gates.until_started(1)
        with pytest.raises(ServiceError) as late:
            await pool.run(gates.work, "waiting", tenant="b")
        assert late.value.status == 504
        assert pool.load() == (1, 0)  # its place is free at once, not when it would run
        with pytest.raises(ServiceError):
            await running  # the running one timed out too
        gates.open("first")
        assert await pool.run(lambda: "after", tenant="b") == "after"
        assert gates.started == ["first"]

    run_scenario(pool, scenario)


# -- a flood against a real server ------------------------------------------------------------
KEYS = {"flood-key": "flood", "quiet-key": "quiet"}
GRANTS = {hashlib.sha256(key.encode()).hexdigest(): {"tenant": tenant}
          for key, tenant in KEYS.items()}
#: /metrics counts every tenant: it takes a key of the metrics role.
METRICS_KEY = "metrics-key"
GRANTS[hashlib.sha256(METRICS_KEY.encode()).hexdigest()] = {"tenant": "ops", "role": "metrics"}

#: The flooder's roadmap: large enough that a pair of a batch (two Dijkstras) takes a good
#: fraction of a second on a loaded test machine, so a 1,000-pair batch would take minutes.
FLOOD_SAMPLES = 20_000
#: The quiet tenant's cold plans build roadmaps this size (a fraction of a second).
QUIET_SAMPLES = 1_000


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def serve(tmp_path: Path, **settings: str) -> CrashServer:
    env = {"CROWDPATH_API_KEYS": json.dumps(GRANTS), "CROWDPATH_INTEGRATION_THREADS": "1",
           "CROWDPATH_MAX_SAMPLES": str(FLOOD_SAMPLES)}
    env.update({f"CROWDPATH_{name.upper()}": value for name, value in settings.items()})
    return CrashServer(tmp_path / "data", tmp_path / "server.log", env).start()


def heavy_running(server: CrashServer) -> int:
    metrics = httpx.get(server.url + "/metrics", headers=auth(METRICS_KEY), timeout=10).text
    line = next(l for l in metrics.splitlines() if l.startswith("crowdpath_heavy_running "))
    return int(float(line.split()[1]))


def flood_field(server: CrashServer) -> str:
    """The flooder's field, its roadmap built in the background (no request timeout)."""
    client = httpx.Client(base_url=server.url, headers=auth("flood-key"), timeout=60)
    fid = client.post("/v1/fields", json=field_body("blob")).json()["id"]
    r = client.post(f"/v1/fields/{fid}/roadmaps", json={"samples": FLOOD_SAMPLES})
    assert r.status_code in (200, 202), r.text
    href = r.json()["href"]
    wait_for(lambda: True if client.get(href).json()["status"] == "ready" else None, 300,
             0.2, "the flood roadmap")
    return fid


def batch(rng: np.random.Generator, pairs: int) -> dict:
    """A batch of new random pairs (new goals: nothing cached, every pair grows trees)."""
    return {"pairs": [{"start": rng.uniform(0.5, 9.5, 2).tolist(),
                       "goal": rng.uniform(0.5, 9.5, 2).tolist()} for _ in range(pairs)],
            "roadmap": {"samples": FLOOD_SAMPLES}}


def quiet_field(server: CrashServer) -> str:
    """The quiet tenant's field (uploaded before the flood)."""
    r = httpx.post(server.url + "/v1/fields", json=field_body("vortex"),
                   headers=auth("quiet-key"), timeout=60)
    assert r.status_code in (200, 201), r.text
    return r.json()["id"]


def quiet_plans(server: CrashServer, fid: str, count: int) -> list[int]:
    """The quiet tenant's cold plans, one after another: each builds a new roadmap."""
    client = httpx.Client(base_url=server.url, headers=auth("quiet-key"), timeout=120)
    return [client.post(f"/v1/fields/{fid}/plan", json={
        "start": [1, 1], "goal": [9, 9],
        "roadmap": {"samples": QUIET_SAMPLES, "seed": 100 + k}}).status_code
        for k in range(count)]


def test_a_flooding_tenant_is_refused_while_a_quiet_tenant_is_served(tmp_path, allow_5xx):
    # Many more flood requests than places, each shorter than the timeout: before the pool
    # was fair, the quiet tenant found the pool full (503) or waited behind the whole
    # flood (504).
    server = serve(tmp_path, heavy_threads="2", heavy_queue="6", request_timeout="10")
    try:
        fid, quiet_fid = flood_field(server), quiet_field(server)
        stop = threading.Event()
        flood_statuses: Counter[int] = Counter()

        def flood(seed: int) -> None:
            rng = np.random.default_rng(seed)
            with httpx.Client(base_url=server.url, headers=auth("flood-key"),
                              timeout=120) as client:
                while not stop.is_set():
                    status = client.post(f"/v1/fields/{fid}/plans",
                                         json=batch(rng, 3)).status_code
                    flood_statuses[status] += 1
                    if status == 503:
                        time.sleep(0.05)  # as told by Retry-After, only sooner

        flooders = [threading.Thread(target=flood, args=(seed,)) for seed in range(16)]
        for thread in flooders:
            thread.start()
        try:
            wait_for(lambda: True if flood_statuses[503] else None, 60, 0.05,
                     "the flood to fill the pool")
            quiet = quiet_plans(server, quiet_fid, 4)
        finally:
            stop.set()
            for thread in flooders:
                thread.join(120)
        assert quiet == [200] * 4, (quiet, flood_statuses)
        assert flood_statuses[200] > 0 and flood_statuses[503] > 0, flood_statuses
    finally:
        server.stop()


def test_work_answered_504_stops_and_frees_its_thread(tmp_path, allow_5xx):
    # Two 1,000-pair batches, one per heavy thread, each minutes of work here: both are
    # answered 504 after the timeout. Before cancellation reached the loops their threads
    # went on for minutes and the quiet tenant's plans answered 504 meanwhile.
    timeout = 3.0
    server = serve(tmp_path, heavy_threads="2", heavy_queue="4",
                   request_timeout=str(timeout))
    try:
        fid, quiet_fid = flood_field(server), quiet_field(server)
        # What a pair costs on this machine now, so that "promptly" below is a share of the
        # batch's own uncancelled length, not seconds that a busy machine may exceed.
        with httpx.Client(base_url=server.url, headers=auth("flood-key"), timeout=120) as c:
            began = time.monotonic()
            assert c.post(f"/v1/fields/{fid}/plans",
                          json=batch(np.random.default_rng(99), 4)).status_code == 200
            pair_seconds = (time.monotonic() - began) / 4
        answers: list[tuple[int, float]] = []

        def flood(seed: int) -> None:
            rng = np.random.default_rng(seed)
            with httpx.Client(base_url=server.url, headers=auth("flood-key"),
                              timeout=120) as client:
                status = client.post(f"/v1/fields/{fid}/plans",
                                     json=batch(rng, 1000)).status_code
                answers.append((status, time.monotonic()))

        flooders = [threading.Thread(target=flood, args=(seed,)) for seed in range(2)]
        for thread in flooders:
            thread.start()
        for thread in flooders:
            thread.join(120)
        assert [status for status, _ in answers] == [504, 504], answers
        last_504 = max(at for _, at in answers)
        # A cancelled batch stops at its next pair: the threads are free within a small
        # share of the time the batch would still have run uncancelled (1,000 pairs).
        uncancelled = 1000 * pair_seconds - timeout
        wait_for(lambda: True if heavy_running(server) == 0 else None, 300, 0.05,
                 "the heavy threads to become free")
        freed_after = time.monotonic() - last_504
        assert freed_after < uncancelled / 4, (
            f"threads busy {freed_after:.1f} s after the 504s, of {uncancelled:.1f} s the "
            "batches had left")
        assert quiet_plans(server, quiet_fid, 2) == [200, 200]
    finally:
        server.stop()


# -- a cold plan's build, in process ----------------------------------------------------------
#: Samples of the roadmap a cold plan builds while held (small: the hold, not its size, makes
#: the request time out).
HELD_SAMPLES = 600


def test_a_cold_plan_answered_504_stops_its_build_without_failing_it(make_client, monkeypatch,
                                                                       allow_5xx):
    # The build is held at its neighbour search until the 504 has been answered, so the
    # request gives up mid-build however fast the machine is.
    held = HeldBuild(monkeypatch, "neighbours")
    client = make_client(request_timeout=0.3)
    fid = upload(client, field_body("blob"))
    with ThreadPoolExecutor(1) as pool:
        answer = pool.submit(client.post, f"/v1/fields/{fid}/plan",
                             json=plan_body(samples=HELD_SAMPLES))
        held.wait_entered()
        assert_problem(answer.result(timeout=60), 504, "timeout")
    held.release()
    # Nothing failed (the request gave up), so no build is reported failed; the roadmap
    # was not finished, so none is cached or stored.
    assert_cancelled_build_left_nothing(client, fid, HELD_SAMPLES)
    # Its claim was given up: an explicit build of the same roadmap runs and is ready.
    r = client.post(f"/v1/fields/{fid}/roadmaps", json={"samples": HELD_SAMPLES})
    assert r.status_code == 202, r.text
    href = r.json()["href"]
    assert wait_for(lambda: client.get(href).json()["status"] in ("ready", "failed") or None,
                    300, 0.1, "the explicit build")
    assert client.get(href).json()["status"] == "ready"
