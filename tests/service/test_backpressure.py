"""The bounded pool for CPU-heavy work: 503 with Retry-After when full, 504 past the
deadline, and health answering throughout."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from service.problems import ServiceError
from service.admission import HeavyPool
from tests.service.conftest import assert_problem, field_body


def test_pool_refuses_beyond_threads_plus_queue_and_times_out():
    pool = HeavyPool(threads=1, queue=1, timeout=0.5)
    gate = threading.Event()

    async def scenario():
        slow = [asyncio.create_task(pool.run(gate.wait, 5)) for _ in range(2)]
        await asyncio.sleep(0.05)
        with pytest.raises(ServiceError) as full:
            await pool.run(lambda: None)
        assert full.value.status == 503 and full.value.headers["Retry-After"] == "1"
        gate.set()
        assert await asyncio.gather(*slow) == [True, True]
        with pytest.raises(ServiceError) as late:
            await pool.run(time.sleep, 1.0)
        assert late.value.status == 504
        await asyncio.sleep(0.6)  # the slow work finishes and frees its slot
        assert await pool.run(lambda: 7) == 7

    try:
        asyncio.run(scenario())
    finally:
        pool.close()


def test_a_request_past_its_deadline_is_504(make_client, allow_5xx):
    client = make_client(request_timeout=0.05, max_samples=50_000)
    fid = client.post("/v1/fields", json=field_body("blob")).json()["id"]
    r = client.post(f"/v1/fields/{fid}/plan",
                    json={"start": [1, 1], "goal": [9, 9], "roadmap": {"samples": 40000}})
    p = assert_problem(r, 504, "timeout")
    assert "roadmaps" in p["detail"]  # says what to do instead
    assert client.get("/healthz").status_code == 200


def test_a_full_pool_answers_503_while_health_answers(make_client, allow_5xx):
    client = make_client(heavy_threads=1, heavy_queue=0, max_samples=50_000)
    fid = client.post("/v1/fields", json=field_body("blob")).json()["id"]
    statuses: list[int] = []

    def cold(k: int) -> None:
        body = {"start": [1, 1], "goal": [9, 9], "roadmap": {"samples": 20000 + k}}
        statuses.append(client.post(f"/v1/fields/{fid}/plan", json=body).status_code)

    threads = [threading.Thread(target=cold, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    time.sleep(0.2)
    assert client.get("/healthz").status_code == 200
    for t in threads:
        t.join()
    assert 503 in statuses and 200 in statuses, statuses


def test_the_pool_cancels_the_work_it_answered_504_for():
    from core import Cancellation, CancelledError

    pool = HeavyPool(threads=1, queue=0, timeout=0.2)
    running, answered, stopped = threading.Event(), threading.Event(), threading.Event()
    outcome = []

    def work(cancellation: Cancellation) -> str:
        running.set()
        assert answered.wait(30)
        try:
            cancellation.check()
        except CancelledError as exc:
            outcome.append(exc)
            raise
        finally:
            stopped.set()
        return "finished for nobody"

    async def scenario():
        token = Cancellation()
        with pytest.raises(ServiceError) as late:
            await pool.run(work, token, cancellation=token)
        assert late.value.status == 504 and running.is_set() and token.cancelled
        answered.set()
        assert stopped.wait(30)
        deadline = time.monotonic() + 30  # the thread hands its place back just after
        while pool.load() != (0, 0) and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        uncancelled = Cancellation()
        assert await pool.run(lambda c: c.cancelled, uncancelled,
                              cancellation=uncancelled) is False

    try:
        asyncio.run(scenario())
    finally:
        pool.close()
    assert len(outcome) == 1


# -- while the compiled kernels load (issue 43, item 12) -------------------------------------
@pytest.fixture
def loading():
    """A warm-up that runs until the test sets the event: (state, event); ended after the
    test whatever it did."""
    from core import KernelWarmUp

    state, release, entered = KernelWarmUp(), threading.Event(), threading.Event()

    def warm() -> None:
        entered.set()
        assert release.wait(30)

    thread = threading.Thread(target=state.run, args=(warm,), daemon=True)
    thread.start()
    assert entered.wait(10) and state.loading()
    yield state, release
    release.set()
    thread.join(10)


def test_work_waits_for_the_kernels_without_its_timeout_running(loading):
    state, release = loading
    pool = HeavyPool(threads=1, queue=1, timeout=0.2, warm_up=state)

    async def scenario():
        held = asyncio.create_task(pool.run(lambda: 7))
        await asyncio.sleep(0.5)  # longer than the timeout: the wait is not counted
        assert not held.done() and pool.gate.waiting() == 1
        release.set()
        assert await held == 7
        assert pool.gate.waiting() == 0
        assert await pool.run(lambda: 8) == 8  # loaded: straight through

    try:
        asyncio.run(scenario())
    finally:
        pool.close()


def test_more_requests_than_the_pool_holds_waiting_for_the_kernels_get_503_retry_after(loading):
    state, release = loading
    pool = HeavyPool(threads=1, queue=1, timeout=5.0, warm_up=state)

    async def scenario():
        held = [asyncio.create_task(pool.run(lambda: 1)) for _ in range(2)]
        while pool.gate.waiting() < 2:  # both have reached the gate
            await asyncio.sleep(0)
        with pytest.raises(ServiceError) as refused:
            await pool.run(lambda: 2)
        err = refused.value
        assert err.status == 503 and err.extra["reason"] == "warming_up"
        assert int(err.headers["Retry-After"]) > 0
        release.set()
        assert await asyncio.gather(*held) == [1, 1]

    try:
        asyncio.run(scenario())
    finally:
        pool.close()


def test_pictures_waiting_for_the_kernels_are_bounded_per_tenant(loading):
    # A tenant may hold as many pictures waiting for the kernels as it may make and queue
    # (1 + 1 here); the next is refused at once, and another tenant still waits its turn.
    from service.admission import TenantSlots

    state, release = loading
    slots = TenantSlots(1, 1, "pictures", "max_waiting_pictures_per_tenant", 5.0,
                        warm_up=state)

    async def held(tenant: str) -> str:
        async with slots.hold(tenant):
            return tenant

    async def scenario():
        alpha = [asyncio.create_task(held("alpha")) for _ in range(2)]
        while slots.gate.waiting("alpha") < 2:
            await asyncio.sleep(0)
        with pytest.raises(ServiceError) as refused:
            await held("alpha")
        assert refused.value.status == 503 and refused.value.extra["reason"] == "warming_up"
        beta = asyncio.create_task(held("beta"))
        while slots.gate.waiting("beta") < 1:
            await asyncio.sleep(0)
        release.set()
        assert await asyncio.gather(*alpha, beta) == ["alpha", "alpha", "beta"]

    asyncio.run(scenario())


def test_a_warm_up_started_on_a_thread_is_loading_before_start_returns():
    # A request arriving while the warm-up's thread is still starting must wait like the
    # others: loading() is true from the call on, not from when the thread first runs.
    from core import KernelWarmUp

    state, release, entered = KernelWarmUp(), threading.Event(), threading.Event()
    began_loading = []

    def warm() -> None:
        entered.set()
        assert release.wait(30)

    thread = state.start(warm)
    began_loading.append(state.loading())
    assert entered.wait(10)
    assert began_loading == [True] and state.loading()
    release.set()
    thread.join(10)
    assert state.loaded and not state.loading()


def test_the_build_workers_start_once_the_kernels_have_loaded(monkeypatch, loading):
    # Started before, a worker compiled the build kernels a second time at a lower
    # priority while the gate already let builds through to it.
    import service.app as app_module

    state, release = loading
    monkeypatch.setattr(app_module, "kernels", state)
    monkeypatch.setattr(app_module, "_warm_up_started", True)  # this process's one is state
    started = threading.Event()
    app_module._warm_up_once(then=started.set)
    assert not started.is_set()
    release.set()
    assert started.wait(10)
    again = threading.Event()
    app_module._warm_up_once(then=again.set)  # loaded: at once
    assert again.is_set()


def test_a_wait_for_the_kernels_past_its_bound_is_503_not_504(loading):
    from service.admission import KernelGate

    gate = KernelGate(loading[0], seconds=0.1)
    with pytest.raises(ServiceError) as refused:
        asyncio.run(gate.wait())
    assert refused.value.status == 503 and "Retry-After" in refused.value.headers


def test_readyz_is_503_warming_up_while_the_kernels_load(client, monkeypatch, allow_5xx,
                                                          loading):
    from core import KernelWarmUp
    from service.routes import ops

    state, release = loading
    monkeypatch.setattr(ops, "kernels", state)
    monkeypatch.setattr(ops, "READY_GRACE_SECONDS", 0.1)
    r = client.get("/readyz")
    p = assert_problem(r, 503, "not_ready")
    assert p["reason"] == "warming_up" and int(r.headers["retry-after"]) > 0
    # A load that ends within the grace is waited for: ready at the first check.
    monkeypatch.setattr(ops, "READY_GRACE_SECONDS", 10.0)
    threading.Timer(0.3, release.set).start()
    assert client.get("/readyz").json() == {"status": "ready"}
    monkeypatch.setattr(ops, "kernels", KernelWarmUp())  # nobody warming up: ready
    assert client.get("/readyz").json() == {"status": "ready"}
