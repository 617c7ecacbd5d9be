"""A thread-safe, single-flight, least-recently-used cache bounded in bytes.

Values report their size through an ``nbytes`` attribute. Concurrent requests for a key that
is being computed wait for that one computation instead of starting their own; a failed
computation is not cached and its error reaches every waiter, except a cancelled one
(:class:`core.errors.CancelledError`): its owner's caller gave up, not the waiters, so a
waiter then computes the value itself. A value larger than the whole
budget is returned to its callers but not cached (it would have to evict everything else,
e.g. every other tenant's roadmaps): it counts as evicted on arrival, so ``on_evict`` can drop
what depends on it.

Discarding a key (``discard``, ``discard_where``) also invalidates a computation of it that is
still running: its result still reaches the callers that were waiting for it, but it is not
stored, so what was discarded (e.g. a deleted field) cannot come back. Callers that ask after
the discard start a computation of their own rather than join the stale one.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Callable, Generic, Hashable, TypeVar

from core.errors import CancelledError

V = TypeVar("V")


class _JoinedCancelled(Exception):
    """Raised to a waiter whose joined computation was cancelled by its owner's caller."""


class _Flight(Generic[V]):
    """One running computation of a key: its future, and whether its result may be stored
    (false once the key was discarded while it ran)."""

    __slots__ = ("future", "current")

    def __init__(self) -> None:
        self.future: Future[V] = Future()
        self.current = True


@dataclass(frozen=True)
class CacheStats:
    """Counters of a cache: hits, misses (computations started), evictions, bytes, entries."""

    hits: int
    misses: int
    evictions: int
    bytes: int
    entries: int
    max_bytes: int


class ByteLRUCache(Generic[V]):
    """LRU cache of values with ``nbytes``, holding at most ``max_bytes`` in total."""

    def __init__(self, max_bytes: int,
                 on_evict: Callable[[Hashable, V], None] | None = None) -> None:
        """``on_evict(key, value)`` is called (outside the lock) for every value evicted to
        make room, e.g. to drop what depends on it."""
        if max_bytes < 0:
            raise ValueError("max_bytes must be >= 0")
        self.max_bytes = int(max_bytes)
        self._on_evict = on_evict
        self._lock = threading.Lock()
        self._entries: OrderedDict[Hashable, tuple[V, int]] = OrderedDict()
        self._pending: dict[Hashable, _Flight[V]] = {}
        self._bytes = 0
        self._hits = self._misses = self._evictions = 0

    def get(self, key: Hashable) -> V | None:
        """The cached value for ``key`` (marking it recently used), or None."""
        with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                return None
            self._entries.move_to_end(key)
            self._hits += 1
            return entry[0]

    def __contains__(self, key: Hashable) -> bool:
        """Whether ``key`` is cached (does not count as a use)."""
        with self._lock:
            return key in self._entries

    def get_or_compute(self, key: Hashable, compute: Callable[[], V]) -> V:
        """The cached value for ``key``, computing it once however many threads ask at once."""
        while True:
            try:
                return self._get_or_compute(key, compute)
            except _JoinedCancelled:
                continue  # the computation we waited for was cancelled: start our own

    def _get_or_compute(self, key: Hashable, compute: Callable[[], V]) -> V:
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None:
                self._entries.move_to_end(key)
                self._hits += 1
                return entry[0]
            flight = self._pending.get(key)
            if flight is None:
                self._misses += 1
                flight = self._pending[key] = _Flight()
                owner = True
            else:
                self._hits += 1
                owner = False
        if not owner:
            try:
                return flight.future.result()
            except CancelledError:
                raise _JoinedCancelled from None
        try:
            value = compute()
        except BaseException as exc:
            with self._lock:
                self._land(key, flight)
            flight.future.set_exception(exc)
            raise
        with self._lock:
            self._land(key, flight)
            evicted = self._store(key, value) if flight.current else []
        self._notify(evicted)
        flight.future.set_result(value)
        return value

    def _land(self, key: Hashable, flight: "_Flight[V]") -> None:
        """Forget a finished flight, unless a discard already replaced it by a newer one."""
        if self._pending.get(key) is flight:
            del self._pending[key]

    def put(self, key: Hashable, value: V) -> None:
        """Store a value computed elsewhere."""
        with self._lock:
            evicted = self._store(key, value)
        self._notify(evicted)

    def _notify(self, evicted: list[tuple[Hashable, V]]) -> None:
        if self._on_evict is not None:
            for key, value in evicted:
                self._on_evict(key, value)

    def discard(self, key: Hashable) -> None:
        """Forget ``key`` if cached, and keep a computation of it now running from storing
        its result (its waiters still get it)."""
        with self._lock:
            entry = self._entries.pop(key, None)
            if entry is not None:
                self._bytes -= entry[1]
            self._invalidate(key)

    def discard_where(self, predicate: Callable[[Hashable], bool]) -> int:
        """Forget every key for which ``predicate`` is true, cached or being computed (as
        :meth:`discard`); returns how many cached entries were dropped."""
        with self._lock:
            doomed = [k for k in self._entries if predicate(k)]
            for k in doomed:
                self._bytes -= self._entries.pop(k)[1]
            for k in [k for k in self._pending if predicate(k)]:
                self._invalidate(k)
            return len(doomed)

    def _invalidate(self, key: Hashable) -> None:
        # Unlisted, the flight is not joined by later callers; marked, it is not stored.
        flight = self._pending.pop(key, None)
        if flight is not None:
            flight.current = False

    def stats(self) -> CacheStats:
        with self._lock:
            return CacheStats(self._hits, self._misses, self._evictions, self._bytes,
                              len(self._entries), self.max_bytes)

    def _store(self, key: Hashable, value: V) -> list[tuple[Hashable, V]]:
        size = int(getattr(value, "nbytes", 0))
        old = self._entries.pop(key, None)
        if old is not None:
            self._bytes -= old[1]
        evicted: list[tuple[Hashable, V]] = []
        if size > self.max_bytes:
            # Keeping it would mean evicting everything else, every other user's entries
            # included; memory stays bounded by the budget plus the values in use.
            evicted = ([] if old is None else [(key, old[0])]) + [(key, value)]
            self._evictions += len(evicted)
            return evicted
        self._entries[key] = (value, size)
        self._bytes += size
        while self._bytes > self.max_bytes and len(self._entries) > 1:
            dropped_key, (dropped, dropped_size) = self._entries.popitem(last=False)
            self._bytes -= dropped_size
            evicted.append((dropped_key, dropped))
        self._evictions += len(evicted)
        return evicted
