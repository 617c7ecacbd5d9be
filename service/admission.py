"""Admission of work that one tenant could otherwise pile up for everyone: background roadmap
builds (bounded per tenant and overall, run fairly between tenants) and pictures (a few at
a time per tenant, a bounded number waiting their turn).

Both refuse at once, with a problem that names the limit and a Retry-After, rather than
queueing without end: a refused request costs nothing and the client knows when to retry.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections import deque
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

from service.problems import ServiceError

log = logging.getLogger("crowdpath")

#: Seconds a client is asked to wait after a refused build (builds take seconds).
BUILD_RETRY_AFTER = 5

#: Seconds a client is asked to wait after a refused picture.
PICTURE_RETRY_AFTER = 1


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
                 timeout: float) -> None:
        self.running, self.waiting, self.what, self.setting = running, waiting, what, setting
        self.timeout = timeout
        self._tenants: dict[str, _Turns] = {}
        self._lock = threading.Lock()

    @asynccontextmanager
    async def hold(self, tenant: str) -> AsyncIterator[None]:
        """A turn of ``tenant`` for the duration of the block: at once, after the tenant's
        earlier work (a 504 problem if that takes longer than ``timeout``), or the 429."""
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
