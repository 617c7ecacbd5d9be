"""Decoding stored fields: one bounded pool with a memory budget, shared by every route.

A stored field is a compressed archive of its grids; planning needs it decoded (a
:class:`core.CrowdField`: its grids and their bilinear cell coefficients, about 160 bytes a
grid node). Decoding a 4 M-cell field uploaded as a 0.15 MiB ``.npz`` takes ~640 MB, and
at its peak ~2.25 times that (measured: 360 B a node for a static field, 1.46 times the
decoded size for a time-dependent one). So every decode goes through :class:`DecodePool`:

* at most ``threads`` decodes run at once, on the pool's own threads (never on the event
  loop nor the default thread pool);
* the decodes running together are charged their peak (:data:`DECODE_PEAK_FACTOR` times
  the decoded size, known from the record's metadata before anything is read), and their
  sum never passes ``budget`` bytes; the others wait in order of arrival, holding no thread
  when the caller is a coroutine;
* requests for the same field share one decode (single flight), and the decoded field goes
  to the field cache, where later requests find it;
* a request whose decode did not get memory within ``wait_seconds`` is answered 503 with
  Retry-After (and its decode is dropped if nobody else waits for it).

A field too large for the field cache would be decoded anew on every request; such fields
are refused at upload (:func:`check_decodable`, 413) and, if one was stored before that
rule, planning on it answers :func:`too_large_stored` (413) without decoding it, while its
metadata and its ``grids.npz`` download still work (neither decodes).
"""

from __future__ import annotations

import asyncio
import math
import threading
from collections import deque
from collections.abc import Callable, Hashable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Generic, TypeVar

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from core import ByteLRUCache
from service.problems import ServiceError

V = TypeVar("V")

#: A decode's peak memory over the decoded field's size: measured 2.25 for a 1 M-cell static
#: field (the record's grids, their validated copies, the stack and the cell coefficients
#: being made) and 1.46 for a time-dependent one; rounded up.
DECODE_PEAK_FACTOR = 2.3

#: Seconds a client is asked to wait after a decode refused for want of memory.
DECODE_RETRY_AFTER = 2


def decode_budget(settings) -> int:
    """The pool's memory budget in bytes: ``decode_budget_bytes``, or if unset the peak of
    decoding one field as large as the field cache holds (so any cacheable field can be
    decoded, one at a time at worst)."""
    if settings.decode_budget_bytes is not None:
        return int(settings.decode_budget_bytes)
    return math.ceil(DECODE_PEAK_FACTOR * settings.field_cache_bytes)


def decode_cost(decoded_bytes: int) -> int:
    """Bytes a decode of a field of ``decoded_bytes`` is charged against the budget while it
    runs: its measured peak."""
    return math.ceil(DECODE_PEAK_FACTOR * decoded_bytes)


def decodable_bytes(settings) -> int:
    """The largest decoded size (bytes) a field may have to be stored: it must fit the field
    cache (``field_cache_bytes``), else every request would decode it again, and its decode
    must fit the pool's budget."""
    return min(int(settings.field_cache_bytes),
               int(decode_budget(settings) / DECODE_PEAK_FACTOR))


def _mib(n: int) -> str:
    return f"{n / (1 << 20):.1f} MiB"


def check_decodable(settings, decoded_bytes: int, pointer: str | None = "/density") -> None:
    """Refuse (413) a field whose decoded size is over :func:`decodable_bytes`, saying what
    to change: a coarser grid (or fewer slices or obstacle vertices), or the operator raises
    ``CROWDPATH_FIELD_CACHE_BYTES``."""
    limit = decodable_bytes(settings)
    if decoded_bytes <= limit:
        return
    raise ServiceError(
        413, "limit_exceeded", "Field too large to serve",
        f"this field takes {decoded_bytes} bytes ({_mib(decoded_bytes)}) once decoded, about "
        f"160 bytes a grid node, and the service decodes fields of at most {limit} bytes "
        f"({_mib(limit)}: the field cache, CROWDPATH_FIELD_CACHE_BYTES = "
        f"{settings.field_cache_bytes}, and the decode budget, CROWDPATH_DECODE_BUDGET_BYTES); "
        "upload a coarser grid (fewer nodes, slices or obstacle vertices), or ask the "
        "operator to raise CROWDPATH_FIELD_CACHE_BYTES", pointer,
        limit="decoded field bytes", maximum=limit, actual=int(decoded_bytes))


def too_large_stored(settings, field_id: str, decoded_bytes: int) -> ServiceError:
    """The 413 of a request that needs a stored field decoded that is over
    :func:`decodable_bytes` (stored before that limit, or under a larger setting): it is
    kept, its metadata and grids.npz download work, but it is not decoded."""
    limit = decodable_bytes(settings)
    return ServiceError(
        413, "limit_exceeded", "Stored field too large to serve",
        f"field {field_id!r} takes {decoded_bytes} bytes ({_mib(decoded_bytes)}) once "
        f"decoded, more than the service decodes ({limit} bytes: CROWDPATH_FIELD_CACHE_BYTES "
        f"= {settings.field_cache_bytes}); it is kept and GET /v1/fields/{field_id}/grids.npz "
        "still downloads it: upload a coarser version of it, or ask the operator to raise "
        "CROWDPATH_FIELD_CACHE_BYTES", None, id=field_id, limit="decoded field bytes",
        maximum=limit, actual=int(decoded_bytes))


def shutting_down() -> ServiceError:
    """The 503 of a decode still queued when the service stops."""
    return ServiceError(503, "overloaded", "Shutting down",
                        "the service is shutting down; retry after the time in Retry-After",
                        headers={"Retry-After": str(DECODE_RETRY_AFTER)}, reason="shutting_down")


def no_memory(wait_seconds: float, cost: int, budget: int, in_flight: int) -> ServiceError:
    """The 503 of a request whose decode got no memory within ``wait_seconds``."""
    return ServiceError(
        503, "overloaded", "Service overloaded",
        f"decoding this field needs {_mib(cost)} of the {_mib(budget)} the service gives "
        f"decodes, and other decodes held {_mib(in_flight)} of it for {wait_seconds:g} s; "
        "retry after the time in Retry-After",
        headers={"Retry-After": str(DECODE_RETRY_AFTER)}, reason="decode_memory")


@dataclass(eq=False)
class _Decode(Generic[V]):
    """One field's decode: queued until it gets a thread and memory, then running."""

    key: Hashable
    cost: int
    load: Callable[[], V]
    future: Future = field(default_factory=Future)
    state: str = "queued"  # queued -> running -> done, or queued -> dropped
    waiters: int = 1


class DecodePool(Generic[V]):
    """The one way stored fields are decoded (see the module docstring): ``threads`` at once,
    their peaks within ``budget`` bytes, first come first served, single flight per key, the
    result kept in ``cache``. ``wait_seconds``: how long a request waits for its decode to
    start before the 503."""

    def __init__(self, cache: ByteLRUCache[V], threads: int, budget: int,
                 wait_seconds: float) -> None:
        self.cache, self.threads, self.budget = cache, threads, budget
        self.wait_seconds = wait_seconds
        self._lock = threading.Lock()
        self._flights: dict[Hashable, _Decode[V]] = {}
        self._queue: deque[_Decode[V]] = deque()
        self._running = 0
        self._in_flight = 0  # bytes charged by running decodes
        self.peak_bytes = 0  # the most ever charged at once
        self.decodes = 0  # decodes run (each a store read and a field built)
        self.refused = 0  # requests answered 503 for want of memory
        self._executor = ThreadPoolExecutor(threads, thread_name_prefix="decode")

    # -- asking for a field -------------------------------------------------------------------
    def get(self, key: Hashable, decoded_bytes: Callable[[], int],
            load: Callable[[], V], wait_seconds: float | None) -> V:
        """The value of ``key``: cached, or decoded by ``load()`` in the pool (blocking: for
        worker threads). ``decoded_bytes()`` says what the decode will hold (a metadata
        read, called only on a cache miss); it may raise (e.g. a 404). ``wait_seconds``:
        how long to wait for the decode to start before the 503 (None: no limit)."""
        wait = wait_seconds
        joined = self._join(key, decoded_bytes, load)
        if not isinstance(joined, _Decode):
            return joined
        try:
            return joined.future.result(wait)
        except TimeoutError:
            pass
        self._gave_up(joined)  # raises the 503 unless the decode is running
        return joined.future.result()

    async def get_async(self, key: Hashable, decoded_bytes: Callable[[], int],
                        load: Callable[[], V]) -> V:
        """:meth:`get` for a coroutine: waits on the event loop, holding no thread (the
        metadata read runs in the default pool: it reads no grid)."""
        joined = self._joined(key)
        if joined is None:
            size = await asyncio.to_thread(decoded_bytes)
            joined = self._join(key, lambda: size, load)
        if not isinstance(joined, _Decode):
            return joined
        waited = asyncio.wrap_future(joined.future)
        try:
            return await asyncio.wait_for(asyncio.shield(waited), self.wait_seconds)
        except TimeoutError:
            self._gave_up(joined)
        except asyncio.CancelledError:  # the client left: nobody waits for it here
            self._left(joined)
            raise
        # Shielded: cancelling this waiter must not cancel the decode others wait for.
        return await asyncio.shield(waited)

    def _join(self, key: Hashable, decoded_bytes: Callable[[], int],
              load: Callable[[], V]) -> V | _Decode[V]:
        """The cached value, or the decode of ``key`` to wait for (joined or queued)."""
        joined = self._joined(key)
        if joined is not None:
            return joined
        cost = decode_cost(decoded_bytes())  # outside the lock: it reads the store
        with self._lock:
            flight = self._flights.get(key)
            if flight is not None:
                flight.waiters += 1
                return flight
            cached = self.cache.get(key)  # decoded meanwhile
            if cached is not None:
                return cached
            flight = self._flights[key] = _Decode(key, cost, load)
            self._queue.append(flight)
            self._dispatch()
        return flight

    def _joined(self, key: Hashable) -> V | _Decode[V] | None:
        """The cached value, or the decode of ``key`` under way (joined), or None."""
        cached = self.cache.get(key)
        if cached is not None:
            return cached
        with self._lock:
            flight = self._flights.get(key)
            if flight is not None:
                flight.waiters += 1
            return flight

    def _gave_up(self, flight: _Decode[V]) -> None:
        """A waiter's time ran out: if its decode has not started, it leaves (the decode is
        dropped when nobody else waits) and gets the 503; if it runs, it waits on."""
        with self._lock:
            if flight.state != "queued":
                return
            self._leave(flight)
            self.refused += 1
            in_flight = self._in_flight
        raise no_memory(self.wait_seconds, flight.cost, self.budget, in_flight)

    def _left(self, flight: _Decode[V]) -> None:
        with self._lock:
            if flight.state == "queued":
                self._leave(flight)

    def _leave(self, flight: _Decode[V]) -> None:
        """(Lock held.) One waiter fewer for a queued decode; drop it if it was the last."""
        flight.waiters -= 1
        if flight.waiters <= 0:
            flight.state = "dropped"
            self._queue.remove(flight)
            if self._flights.get(flight.key) is flight:
                del self._flights[flight.key]
            self._dispatch()  # a smaller decode behind it may fit now

    # -- running decodes ----------------------------------------------------------------------
    def _dispatch(self) -> None:
        """(Lock held.) Start queued decodes, in order, while a thread and memory are free.
        The first in line goes when it fits even if a later, smaller one would fit sooner:
        a large field is never starved by a stream of small ones."""
        while self._queue and self._running < self.threads:
            head = self._queue[0]
            if self._running and self._in_flight + head.cost > self.budget:
                return  # (alone, a decode always runs: the upload bound keeps it in budget)
            self._queue.popleft()
            # From here its future cannot be cancelled: a waiter that leaves, or is
            # cancelled, leaves the decode to the others who wait for it.
            if not head.future.set_running_or_notify_cancel():
                head.state = "dropped"  # cancelled while queued: nobody wants it
                if self._flights.get(head.key) is head:
                    del self._flights[head.key]
                continue
            head.state = "running"
            self._running += 1
            self._in_flight += head.cost
            self.peak_bytes = max(self.peak_bytes, self._in_flight)
            self._executor.submit(self._run, head)

    def _run(self, flight: _Decode[V]) -> None:
        def counted() -> V:
            with self._lock:
                self.decodes += 1
            return flight.load()

        try:
            # Through the cache's own single flight: a discard while it runs keeps a
            # deleted field from being stored.
            value = self.cache.get_or_compute(flight.key, counted)
        except BaseException as exc:  # noqa: BLE001 - every waiter gets the decode's error
            flight.future.set_exception(exc)
        else:
            flight.future.set_result(value)
        finally:
            with self._lock:
                flight.state = "done"
                self._running -= 1
                self._in_flight -= flight.cost
                if self._flights.get(flight.key) is flight:
                    del self._flights[flight.key]
                self._dispatch()

    # -- upkeep -------------------------------------------------------------------------------
    def discard_where(self, predicate: Callable[[Hashable], bool]) -> None:
        """Requests from now on do not join the decodes of keys ``predicate`` holds true for
        (e.g. a deleted field's: they read the store again, and answer its 404)."""
        with self._lock:
            for key in [k for k in self._flights if predicate(k)]:
                del self._flights[key]

    def load(self) -> tuple[int, int, int]:
        """(decodes running, decodes queued, bytes charged now)."""
        with self._lock:
            return self._running, len(self._queue), self._in_flight

    def close(self) -> None:
        """Stop taking decodes; queued ones fail, running ones finish."""
        with self._lock:
            queued = list(self._queue)
            self._queue.clear()
            self._flights.clear()
            self._running = self.threads  # nothing more is dispatched
        for flight in queued:  # a 503 for whoever waits, not a cancellation (a 500)
            flight.future.set_running_or_notify_cancel()
            flight.future.set_exception(shutting_down())
        self._executor.shutdown(wait=False, cancel_futures=True)


class DecodeCollector(Collector):
    """The decode pool's numbers, read when scraped."""

    def __init__(self, pool: DecodePool) -> None:
        self.pool = pool

    def collect(self) -> Iterable:
        running, queued, charged = self.pool.load()
        return [
            CounterMetricFamily("crowdpath_field_decodes", "Stored fields decoded (each a "
                                "store read and a field built: cache misses that ran)",
                                value=self.pool.decodes),
            CounterMetricFamily("crowdpath_field_decode_refusals", "Requests answered 503 "
                                "because their decode got no memory in time",
                                value=self.pool.refused),
            GaugeMetricFamily("crowdpath_field_decodes_running", "Field decodes running",
                              value=running),
            GaugeMetricFamily("crowdpath_field_decodes_queued", "Field decodes waiting for "
                              "a thread or memory", value=queued),
            GaugeMetricFamily("crowdpath_field_decode_bytes", "Bytes charged by the decodes "
                              "running (their estimated peaks)", value=charged),
            GaugeMetricFamily("crowdpath_field_decode_bytes_peak", "The most bytes decodes "
                              "were ever charged at once", value=self.pool.peak_bytes),
            GaugeMetricFamily("crowdpath_field_decode_budget_bytes", "Bytes decodes may be "
                              "charged at once", value=self.pool.budget),
        ]
