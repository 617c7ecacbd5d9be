"""ByteLRUCache: byte-bounded LRU eviction, single flight, errors not cached."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import pytest

from core import ByteLRUCache


@dataclass
class Blob:
    nbytes: int


def test_evicts_least_recently_used_by_bytes():
    cache = ByteLRUCache(100)
    cache.put("a", Blob(40))
    cache.put("b", Blob(40))
    assert cache.get("a") is not None  # a is now the most recent
    cache.put("c", Blob(40))
    assert cache.get("b") is None and cache.get("a") is not None and cache.get("c") is not None
    stats = cache.stats()
    assert stats.bytes == 80 and stats.entries == 2 and stats.evictions == 1


def test_a_value_larger_than_the_budget_is_returned_but_evicts_nothing():
    """One oversized value (e.g. one tenant's huge roadmap) must not push out everything
    else: it reaches its caller, is not cached, and is reported as evicted on arrival so
    that what depends on it can be dropped."""
    seen = []
    cache = ByteLRUCache(10, on_evict=lambda k, v: seen.append(k))
    small = Blob(5)
    cache.put("small", small)
    calls = []
    big = lambda: calls.append(1) or Blob(50)  # noqa: E731
    assert cache.get_or_compute("x", big).nbytes == 50
    assert cache.get("small") is small and "x" not in cache
    assert seen == ["x"]
    stats = cache.stats()
    assert stats.entries == 1 and stats.bytes == 5 and stats.bytes <= stats.max_bytes
    assert cache.get_or_compute("x", big).nbytes == 50 and calls == [1, 1]
    cache.put("small", Blob(50))  # replacing a key by an oversized value drops the old one
    assert "small" not in cache and cache.stats().bytes == 0


def test_concurrent_requests_compute_once():
    cache = ByteLRUCache(1000)
    calls = []
    gate = threading.Event()

    def slow():
        calls.append(1)
        gate.wait(5)
        return Blob(1)

    results = []
    threads = [threading.Thread(target=lambda: results.append(cache.get_or_compute("k", slow)))
               for _ in range(8)]
    for t in threads:
        t.start()
    time.sleep(0.1)
    gate.set()
    for t in threads:
        t.join()
    assert len(calls) == 1
    assert len(results) == 8 and all(r is results[0] for r in results)


def test_failures_reach_every_waiter_and_are_not_cached():
    cache = ByteLRUCache(1000)

    def boom():
        raise RuntimeError("no")

    with pytest.raises(RuntimeError):
        cache.get_or_compute("k", boom)
    assert cache.get_or_compute("k", lambda: Blob(3)).nbytes == 3


def test_discard_where():
    cache = ByteLRUCache(1000)
    cache.put(("f1", 1), Blob(1))
    cache.put(("f2", 1), Blob(1))
    assert cache.discard_where(lambda k: k[0] == "f1") == 1
    assert cache.get(("f1", 1)) is None and cache.get(("f2", 1)) is not None


def test_evictions_are_reported_to_the_hook():
    seen = []
    cache = ByteLRUCache(100, on_evict=lambda k, v: seen.append(k))
    cache.put("a", Blob(60))
    cache.put("b", Blob(60))
    assert seen == ["a"]
    cache.put("huge", Blob(500))
    assert seen == ["a", "huge"] and cache.get("b") is not None


def test_planner_cache_drops_trees_and_arcs_of_an_evicted_roadmap():
    """They reference their roadmap: kept, they would pin it outside the budget."""
    from core import Planner, PlannerCache, RoadmapParams, build_roadmap
    from tests.core.conftest import blob_field, vortex_field

    params = RoadmapParams(samples=400)
    size = build_roadmap(vortex_field(), params).nbytes
    cache = PlannerCache(int(1.5 * size / 0.45))  # room for one roadmap, not two
    Planner(vortex_field(), cache).plan((1, 1), (9, 9), roadmap=params)
    assert cache.trees.stats().entries == 2 and cache.arcs.stats().entries == 1
    Planner(blob_field(), cache).plan((1, 1), (9, 9), roadmap=params)  # evicts the first
    assert cache.roadmaps.stats().entries == 1
    digest = blob_field().digest
    assert all(k[0] == digest for k in cache.trees._entries)
    assert all(k[0] == digest for k in cache.arcs._entries)


def _start_blocked_compute(cache, key, value):
    """Start get_or_compute(key) on a thread whose compute blocks until released; returns
    (thread, release event, list receiving the result) once the compute is running."""
    running, release, results = threading.Event(), threading.Event(), []

    def compute():
        running.set()
        assert release.wait(10), "the test never released the computation"
        return value

    thread = threading.Thread(target=lambda: results.append(cache.get_or_compute(key, compute)))
    thread.start()
    assert running.wait(10)
    return thread, release, results


@pytest.mark.parametrize("forget", [
    lambda cache, key: cache.discard(key),
    lambda cache, key: cache.discard_where(lambda k: k == key),
], ids=["discard", "discard_where"])
def test_a_computation_discarded_in_flight_reaches_its_waiters_but_is_not_stored(forget):
    """A key discarded while its value is being computed (e.g. a field deleted during its
    decode) must not come back when the computation finishes."""
    cache = ByteLRUCache(1000)
    value = Blob(1)
    thread, release, results = _start_blocked_compute(cache, "k", value)
    forget(cache, "k")
    release.set()
    thread.join(10)
    assert results == [value]  # the caller that asked before the discard gets its answer
    assert "k" not in cache and cache.get("k") is None
    assert cache.stats().entries == 0 and cache.stats().bytes == 0
    recomputed = Blob(2)
    assert cache.get_or_compute("k", lambda: recomputed) is recomputed


def test_a_request_after_an_in_flight_discard_does_not_join_the_stale_computation():
    cache = ByteLRUCache(1000)
    stale, fresh = Blob(1), Blob(2)
    thread, release, _ = _start_blocked_compute(cache, "k", stale)
    cache.discard("k")
    assert cache.get_or_compute("k", lambda: fresh) is fresh  # not the pending stale one
    release.set()
    thread.join(10)
    assert cache.get("k") is fresh  # the stale result did not overwrite the fresh one


def test_discarding_other_keys_leaves_a_computation_in_flight_alone():
    cache = ByteLRUCache(1000)
    value = Blob(1)
    thread, release, _ = _start_blocked_compute(cache, ("f1", 1), value)
    cache.discard(("f2", 1))
    cache.discard_where(lambda k: k[0] == "f2")
    release.set()
    thread.join(10)
    assert cache.get(("f1", 1)) is value
