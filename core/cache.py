"""A thread-safe, single-flight, least-recently-used cache bounded in bytes.

Values report their size through an ``nbytes`` attribute. Concurrent requests for a key that
is being computed wait for that one computation instead of starting their own; a failed
computation is not cached and its error reaches every waiter. A value larger than the whole
budget evicts everything else and is kept alone.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Callable, Generic, Hashable, TypeVar

V = TypeVar("V")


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
        self._pending: dict[Hashable, Future[V]] = {}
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
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None:
                self._entries.move_to_end(key)
                self._hits += 1
                return entry[0]
            pending = self._pending.get(key)
            if pending is None:
                self._misses += 1
                future: Future[V] = Future()
                self._pending[key] = future
                owner = True
            else:
                self._hits += 1
                future = pending
                owner = False
        if not owner:
            return future.result()
        try:
            value = compute()
        except BaseException as exc:
            with self._lock:
                del self._pending[key]
            future.set_exception(exc)
            raise
        with self._lock:
            del self._pending[key]
            evicted = self._store(key, value)
        self._notify(evicted)
        future.set_result(value)
        return value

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
        """Forget ``key`` if cached."""
        with self._lock:
            entry = self._entries.pop(key, None)
            if entry is not None:
                self._bytes -= entry[1]

    def discard_where(self, predicate: Callable[[Hashable], bool]) -> int:
        """Forget every key for which ``predicate`` is true; returns how many were dropped."""
        with self._lock:
            doomed = [k for k in self._entries if predicate(k)]
            for k in doomed:
                self._bytes -= self._entries.pop(k)[1]
            return len(doomed)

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
            # Larger than the whole budget: keep it alone rather than not at all, or every
            # use would rebuild it. Memory stays bounded by max(budget, largest value).
            evicted = [(k, v) for k, (v, _) in self._entries.items()]
            self._entries.clear()
            self._bytes = 0
        self._entries[key] = (value, size)
        self._bytes += size
        while self._bytes > self.max_bytes and len(self._entries) > 1:
            dropped_key, (dropped, dropped_size) = self._entries.popitem(last=False)
            self._bytes -= dropped_size
            evicted.append((dropped_key, dropped))
        self._evictions += len(evicted)
        return evicted
