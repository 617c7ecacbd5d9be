"""Admission of work that one tenant could otherwise pile up for everyone: CPU-heavy requests
(a bounded pool shared fairly between tenants, whose timed-out work is cancelled), background
roadmap builds (bounded per tenant and overall, run fairly between tenants) and pictures (a
few at a time per tenant, a bounded number waiting their turn).

Both refuse at once, with a problem that names the limit and a Retry-After, rather than
queueing without end: a refused request costs nothing and the client knows when to retry.

While the process loads (on a cold cache: compiles, about a minute) its compiled kernels, heavy
requests and pictures first wait for them (:class:`KernelGate`), holding no thread, and their
time limit starts only then: otherwise the compilation ate it and they were answered 504.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import Counter, deque
from collections.abc import AsyncIterator, Callable
from concurrent.futures import Future
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Any

from core import Cancellation, KernelWarmUp, kernels
from service import memory
from service.auth import OPEN_TENANT
from service.problems import ServiceError

log = logging.getLogger("crowdpath")

#: Seconds a client is asked to wait after a refused build (builds take seconds).
BUILD_RETRY_AFTER = 5

#: Seconds a client is asked to wait after a refused picture.
PICTURE_RETRY_AFTER = 1

#: Longest wait of a request for the compiled kernels to load, before it is answered 503
#: (compiling them takes about a minute on two idle cores, several on a loaded machine).
KERNEL_WAIT_SECONDS = 300.0

#: Seconds a client is asked to wait after a request refused while the kernels load.
KERNEL_RETRY_AFTER = 10


class KernelGate:
    """Holds requests while the process's compiled kernels load (``kernels.loading()``), at
    most ``most`` at once of each group (None: no bound; a group is a tenant for per-tenant
    limits, or the one group ``""``) and for at most ``seconds`` each; beyond either, a 503
    problem (``overloaded``, reason ``warming_up``) with Retry-After. Once the kernels are
    loaded it costs one attribute read."""

    def __init__(self, warm_up: KernelWarmUp | None = None, most: int | None = None,
                 seconds: float = KERNEL_WAIT_SECONDS) -> None:
        self.kernels = warm_up if warm_up is not None else kernels
        self.most, self.seconds = most, seconds
        self._waiting: Counter[str] = Counter()
        self._lock = threading.Lock()

    def waiting(self, group: str | None = None) -> int:
        """Requests waiting for the kernels now (of ``group``, or of every group)."""
        return self._waiting.total() if group is None else self._waiting[group]

    async def wait(self, group: str = "") -> None:
        """Return once the kernels are loaded (at once if no warm-up runs), or raise the 503
        (``group``: whose bound the wait counts against)."""
        if not self.kernels.loading():
            return
        loop = asyncio.get_running_loop()
        loaded = loop.create_future()

        def wake() -> None:  # on the warm-up's thread
            try:
                loop.call_soon_threadsafe(_wake, loaded)
            except RuntimeError:  # its event loop has closed: nobody waits there
                pass

        with self._lock:
            if self.most is not None and self._waiting[group] >= self.most:
                raise warming_up(f"{self._waiting[group]} requests already wait for them, "
                                 f"the most that may ({self.most})")
            self._waiting[group] += 1
        try:
            if not self.kernels.call_when_loaded(wake):
                return  # loaded meanwhile
            try:
                await asyncio.wait_for(asyncio.shield(loaded), self.seconds)
            except asyncio.TimeoutError:
                raise warming_up(f"they did not load within {self.seconds:g} s") from None
        finally:
            with self._lock:
                self._waiting[group] -= 1
                if not self._waiting[group]:
                    del self._waiting[group]


def warming_up(why: str) -> ServiceError:
    """The 503 of a request that cannot wait for the compiled kernels to load."""
    return ServiceError(503, "overloaded", "Service warming up",
                        f"the service is still loading its compiled kernels (compiling them, "
                        f"after an install, takes a minute or so) and {why}; retry after the "
                        "time in Retry-After", headers={"Retry-After": str(KERNEL_RETRY_AFTER)},
                        reason="warming_up")


class BuildQueue:
    """Background roadmap builds, bounded and fair between tenants.

    Each tenant has its own first-in first-out queue, and the ``threads`` workers take the
    next build from the tenant with the fewest builds running (among equals, the one served
    longest ago: round robin): a tenant's small build waits for the builds already running and at
    most one more of each other tenant, not for everything they queued before it. A tenant
    may have at most ``per_tenant`` builds queued or running and all tenants together
    ``total``; beyond, :meth:`check` raises a 429 (the tenant's own limit) or a 503 (the
    service's) problem with Retry-After.
    """

    def __init__(self, threads: int, per_tenant: int, total: int) -> None:
        self.per_tenant, self.total = per_tenant, total
        self._queues: dict[str, deque[Callable[[], None]]] = {}
        self._turns: deque[str] = deque()  # tenants with queued builds, next one first
        self._counts: dict[str, int] = {}  # queued or running, per tenant
        self._running: dict[str, int] = {}
        self._served: dict[str, int] = {}  # when each busy tenant's last build was taken
        self._serving = 0
        self._changed = threading.Condition()
        self._closed = False
        self._workers = [threading.Thread(target=self._work, name=f"roadmap-{i}", daemon=True)
                         for i in range(threads)]
        for worker in self._workers:
            worker.start()

    def pending(self, tenant: str | None = None) -> int:
        """Builds queued or running: the tenant's, or everyone's."""
        with self._changed:
            return self._counts.get(tenant, 0) if tenant is not None else \
                sum(self._counts.values())

    def check(self, tenant: str) -> None:
        """Raise the problem that refuses one more build of ``tenant``, if it is over a
        limit (the caller serialises check and :meth:`submit` for an exact bound)."""
        with self._changed:
            mine, everyone = self._counts.get(tenant, 0), sum(self._counts.values())
        if mine >= self.per_tenant:
            raise ServiceError(
                429, "too_many_builds", "Too many roadmap builds",
                f"this key's tenant already has {mine} roadmap builds queued or running, the "
                f"most allowed (max_builds_per_tenant = {self.per_tenant}); poll their "
                "status and retry after one has finished",
                headers={"Retry-After": str(BUILD_RETRY_AFTER)},
                limit="builds queued or running per tenant", maximum=self.per_tenant,
                actual=mine)
        if everyone >= self.total:
            raise ServiceError(
                503, "build_queue_full", "Build queue full",
                f"the service has {everyone} roadmap builds queued or running, the most it "
                f"takes (max_builds = {self.total}); retry after the time in Retry-After",
                headers={"Retry-After": str(BUILD_RETRY_AFTER)},
                limit="builds queued or running", maximum=self.total, actual=everyone)

    def submit(self, tenant: str, work: Callable[[], None]) -> None:
        """Queue ``work`` (a build that records its own outcome) for ``tenant``; refused as
        :meth:`check` does if that would pass a limit."""
        self.check(tenant)
        with self._changed:
            if self._closed:
                return
            self._counts[tenant] = self._counts.get(tenant, 0) + 1
            if tenant not in self._queues:
                self._queues[tenant] = deque()
                self._turns.append(tenant)
            self._queues[tenant].append(work)
            self._changed.notify()

    def drop(self, tenant: str, work: Callable[[], None]) -> bool:
        """Take ``work`` out of ``tenant``'s queue if no thread has taken it yet (a build
        cancelled while it waited), freeing its place at once; True if it was there."""
        with self._changed:
            queue = self._queues.get(tenant)
            if queue is None or work not in queue:
                return False
            queue.remove(work)
            if not queue:
                del self._queues[tenant]
                self._turns.remove(tenant)
            self._counts[tenant] -= 1
            if not self._counts[tenant]:
                del self._counts[tenant]
                self._served.pop(tenant, None)
            return True

    def _next(self) -> tuple[str, Callable[[], None]] | None:
        with self._changed:
            while not self._closed and not self._turns:
                self._changed.wait()
            if self._closed:
                return None
            # The tenant with the fewest builds running goes next, and among equals the one
            # served longest ago (first come among those never served): a tenant whose
            # build was just taken queues behind the others.
            tenant = min(self._turns, key=lambda t: (self._running.get(t, 0),
                                                     self._served.get(t, 0)))
            self._serving += 1
            self._served[tenant] = self._serving
            self._turns.remove(tenant)
            queue = self._queues[tenant]
            work = queue.popleft()
            if queue:
                self._turns.append(tenant)  # its next build after everyone else's
            else:
                del self._queues[tenant]
            self._running[tenant] = self._running.get(tenant, 0) + 1
            return tenant, work

    def _work(self) -> None:
        while (taken := self._next()) is not None:
            tenant, work = taken
            try:
                work()
            except Exception:  # builds record their failures; this is a bug, keep serving
                log.exception("a background build raised")
            finally:
                with self._changed:
                    self._running[tenant] -= 1
                    if not self._running[tenant]:
                        del self._running[tenant]
                    self._counts[tenant] -= 1
                    if not self._counts[tenant]:
                        del self._counts[tenant]
                        self._served.pop(tenant, None)

    def close(self) -> None:
        """Drop the queued builds and let the workers end after their current one."""
        with self._changed:
            self._closed = True
            self._queues.clear()
            self._turns.clear()
            self._changed.notify_all()


class _Turns:
    """One tenant's pictures: how many are being made, and who waits for a turn."""

    def __init__(self) -> None:
        self.running = 0
        self.waiters: deque[tuple[asyncio.AbstractEventLoop, asyncio.Future]] = deque()


class TenantSlots:
    """At most ``running`` pieces of one kind of work per tenant at once, ``waiting`` more
    waiting for their turn on the event loop (holding no thread), first come first served;
    beyond, a 429 problem with Retry-After. Tenants never wait for each other here, so one
    tenant's work cannot take every thread of a pool that others share."""

    def __init__(self, running: int, waiting: int, what: str, setting: str,
                 timeout: float, warm_up: KernelWarmUp | None = None) -> None:
        self.running, self.waiting, self.what, self.setting = running, waiting, what, setting
        self.timeout = timeout
        # While the kernels load a tenant may hold as many waiting as it may run and queue.
        self.gate = KernelGate(warm_up, most=running + waiting)
        self._tenants: dict[str, _Turns] = {}
        self._lock = threading.Lock()

    @asynccontextmanager
    async def hold(self, tenant: str) -> AsyncIterator[None]:
        """A turn of ``tenant`` for the duration of the block: at once, after the tenant's
        earlier work (a 504 problem if that takes longer than ``timeout``), or the 429. While
        the compiled kernels load, it first waits for them (:class:`KernelGate`): the
        tenant's earlier work waits for them too, and that must not count as its time."""
        if self.gate.kernels.loading():
            await self.gate.wait(tenant)
        loop = asyncio.get_running_loop()
        waiter: asyncio.Future | None = None
        with self._lock:
            turns = self._tenants.setdefault(tenant, _Turns())
            if turns.running < self.running and not turns.waiters:
                turns.running += 1
            elif len(turns.waiters) >= self.waiting:
                raise ServiceError(
                    429, "too_many_requests", f"Too many {self.what}",
                    f"this key's tenant already has {turns.running} {self.what} being made "
                    f"and {len(turns.waiters)} waiting, the most allowed ({self.setting} = "
                    f"{self.waiting}); retry after the time in Retry-After",
                    headers={"Retry-After": str(PICTURE_RETRY_AFTER)},
                    limit=f"{self.what} waiting per tenant", maximum=self.waiting,
                    actual=len(turns.waiters))
            else:
                waiter = loop.create_future()
                turns.waiters.append((loop, waiter))
        if waiter is not None:
            try:
                await asyncio.wait_for(asyncio.shield(waiter), self.timeout)
            except BaseException as exc:
                with self._lock:
                    if (loop, waiter) in turns.waiters:  # never got its turn
                        turns.waiters.remove((loop, waiter))
                        handed = False
                    else:  # the turn was handed over meanwhile: pass it on
                        handed = True
                if handed:
                    self._release(tenant)
                if isinstance(exc, asyncio.TimeoutError):
                    raise ServiceError(
                        504, "timeout", "Request took too long",
                        f"this tenant's earlier {self.what} did not leave room within "
                        f"{self.timeout:g} s; retry later") from None
                raise
        try:
            yield
        finally:
            self._release(tenant)

    def _release(self, tenant: str) -> None:
        """End a turn: hand it to the tenant's next waiter, if any."""
        with self._lock:
            turns = self._tenants[tenant]
            while turns.waiters:
                loop, waiter = turns.waiters.popleft()
                try:
                    loop.call_soon_threadsafe(_wake, waiter)
                    return
                except RuntimeError:  # its event loop has closed: nobody waits there
                    continue
            turns.running -= 1
            if not turns.running:
                del self._tenants[tenant]


def _wake(waiter: asyncio.Future) -> None:
    if not waiter.done():
        waiter.set_result(None)


@dataclass(eq=False)
class _HeavyTask:
    """One admitted request's work: queued in its tenant's lane, then running, then done."""

    tenant: str
    work: Callable[..., Any]
    args: tuple
    cancellation: Cancellation | None
    future: Future = field(default_factory=Future)
    state: str = "queued"  # queued -> running -> done, or queued -> dropped


class HeavyPool:
    """A bounded, tenant-fair pool for CPU-heavy requests.

    ``threads`` run and ``queue`` more may wait, in one lane per tenant. A free thread
    takes the next request of the tenant with the fewest running, among those the one
    served longest ago (round robin), so a tenant that floods the pool waits behind its
    own requests, not in front of others'. A tenant may hold more than its share of the
    ``threads + queue`` places (the places over the tenants that hold some) only while the
    others leave them free: when the pool is full, a request of a tenant under its share takes the place of
    the newest waiting request of the tenant most over its share, which is answered 503
    with Retry-After; a request of a tenant at or over its share is the one refused.

    A request that takes longer than ``timeout`` seconds is answered 504: its work, if not
    started, is dropped, and if running, its ``cancellation`` (when it was given one) is
    cancelled so that it stops at its next check instead of holding a thread for nobody.
    While the compiled kernels load, requests wait for them before they are admitted, at
    most ``threads + queue`` of them (:class:`KernelGate`), and their timeout starts then.
    """

    def __init__(self, threads: int, queue: int, timeout: float,
                 warm_up: KernelWarmUp | None = None) -> None:
        self._capacity = threads + queue
        self.gate = KernelGate(warm_up, most=self._capacity)
        self._timeout = timeout
        self._lanes: dict[str, deque[_HeavyTask]] = {}  # the non-empty ones
        self._running: Counter[str] = Counter()
        self._admitted: Counter[str] = Counter()  # queued + running, per tenant
        self._served: dict[str, int] = {}  # turn at which a busy tenant last got a thread
        self._turn = 0
        self._closed = False
        self._cond = threading.Condition()
        # Started on first use, as a ThreadPoolExecutor's are: an app created before a
        # server forks its workers must not count on threads the fork left behind.
        self._threads = [threading.Thread(target=self._serve, name=f"heavy_{i}", daemon=True)
                         for i in range(threads)]
        self._started = False
        self._trimmer = memory.BurstTrimmer()

    def lane(self, tenant: str) -> "HeavyLane":
        """The pool as ``tenant``'s requests use it."""
        return HeavyLane(self, tenant)

    def load(self) -> tuple[int, int]:
        """(running, queued) requests, over all tenants."""
        with self._cond:
            running = sum(self._running.values())
            return running, sum(self._admitted.values()) - running

    async def run(self, work: Callable[..., Any], *args: Any,
                  cancellation: Cancellation | None = None, tenant: str = OPEN_TENANT) -> Any:
        """``work(*args)`` on a pool thread, for ``tenant``: its result, or a 503 (pool
        full, or this request's place given to a tenant under its share, or the kernels
        still loading) or 504 (took longer than the timeout, once admitted)
        :class:`ServiceError`."""
        if self.gate.kernels.loading():
            await self.gate.wait()
        task = _HeavyTask(tenant, work, args, cancellation)
        self._admit(task)
        try:
            return await asyncio.wait_for(asyncio.wrap_future(task.future), self._timeout)
        except asyncio.TimeoutError:
            self._abandon(task)
            raise ServiceError(504, "timeout", "Request took too long",
                               f"the request did not finish within {self._timeout:g} s; "
                               "ask for a smaller roadmap or batch, or build the roadmap "
                               "first with POST /v1/fields/{id}/roadmaps") from None
        except asyncio.CancelledError:  # e.g. the server shutting down: nobody waits
            self._abandon(task)
            raise

    def _admit(self, task: _HeavyTask) -> None:
        with self._cond:
            shed = None
            if sum(self._admitted.values()) >= self._capacity:
                shed = self._place_for(task.tenant)
                if shed is None:
                    raise overloaded()
                self._dequeue(shed)
            self._lanes.setdefault(task.tenant, deque()).append(task)
            self._admitted[task.tenant] += 1
            self._cond.notify()
            if not self._started:
                self._started = True
                for thread in self._threads:
                    thread.start()
        if shed is not None and shed.future.set_running_or_notify_cancel():
            shed.future.set_exception(overloaded())

    def _place_for(self, tenant: str) -> _HeavyTask | None:
        """In a full pool: the waiting request whose place a request of ``tenant`` takes
        (the newest of the tenant most over its share), or None if ``tenant`` is at or over
        its own share, or every request over a share is already running. (Lock held.)"""
        holders = {t for t, n in self._admitted.items() if n > 0} | {tenant}
        share = self._capacity / len(holders)
        if self._admitted[tenant] >= share:
            return None
        over = sorted((t for t in holders if self._admitted[t] > share and self._lanes.get(t)),
                      key=lambda t: self._admitted[t], reverse=True)
        return self._lanes[over[0]][-1] if over else None

    def _dequeue(self, task: _HeavyTask) -> None:
        """Take a waiting task out of its lane and out of the counts. (Lock held.)"""
        lane = self._lanes[task.tenant]
        lane.remove(task)
        if not lane:
            del self._lanes[task.tenant]
        task.state = "dropped"
        self._leave(task.tenant)

    def _leave(self, tenant: str) -> None:
        """One of the tenant's requests left the pool; an idle tenant is forgotten (its
        next request counts as new: it was not using its share). (Lock held.)"""
        self._admitted[tenant] -= 1
        if self._admitted[tenant] <= 0:
            del self._admitted[tenant]
            self._running.pop(tenant, None)
            self._served.pop(tenant, None)

    def _abandon(self, task: _HeavyTask) -> None:
        """Nobody waits for the task any more: drop it if it waits, stop it if it runs."""
        with self._cond:
            if task.state == "queued":
                self._dequeue(task)
                task.future.cancel()
                return
        if task.cancellation is not None:
            task.cancellation.cancel()

    def _next(self) -> _HeavyTask:
        """The next task to run: from the lane of the tenant with the fewest running, of
        those the one served longest ago (a tenant new to the pool first). (Lock held.)"""
        tenant = min(self._lanes, key=lambda t: (self._running[t], self._served.get(t, -1)))
        lane = self._lanes[tenant]
        task = lane.popleft()
        if not lane:
            del self._lanes[tenant]
        task.state = "running"
        self._running[tenant] += 1
        self._turn += 1
        self._served[tenant] = self._turn
        return task

    def _serve(self) -> None:
        while True:
            with self._cond:
                while not self._lanes and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                task = self._next()
            began = time.monotonic()
            try:
                if task.future.set_running_or_notify_cancel():
                    try:
                        result = task.work(*task.args)
                    except BaseException as exc:
                        task.future.set_exception(exc)
                    else:
                        task.future.set_result(result)
            finally:
                with self._cond:
                    task.state = "done"
                    self._running[task.tenant] -= 1
                    self._leave(task.tenant)
                    idle = not self._admitted
                self._trimmer.worked(time.monotonic() - began)
                if idle:  # a burst is over: give its temporaries back to the system
                    self._trimmer.idle()

    def close(self) -> None:
        """Stop the threads once their current work is done; waiting work is dropped."""
        with self._cond:
            self._closed = True
            waiting = [task for lane in self._lanes.values() for task in lane]
            for task in waiting:
                self._dequeue(task)
            self._cond.notify_all()
        for task in waiting:
            task.future.cancel()


class HeavyLane:
    """One tenant's use of the :class:`HeavyPool`: what a request's runtime view holds."""

    def __init__(self, pool: HeavyPool, tenant: str) -> None:
        self.pool, self.tenant = pool, tenant

    async def run(self, work: Callable[..., Any], *args: Any,
                  cancellation: Cancellation | None = None) -> Any:
        """:meth:`HeavyPool.run` for this lane's tenant."""
        return await self.pool.run(work, *args, cancellation=cancellation, tenant=self.tenant)


def overloaded() -> ServiceError:
    """The 503 of a full heavy pool."""
    return ServiceError(503, "overloaded", "Service overloaded",
                        "all planning threads are busy and the queue is full; "
                        "retry after the time in Retry-After", headers={"Retry-After": "1"})
