"""Cooperative cancellation of a planner's long loops: a cancelled computation stops at its
next check with CancelledError, leaves nothing half-made in the caches, and a computation
that other threads joined is computed again for them rather than failed."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from core import (
    Cancellation,
    CancelledError,
    CostModel,
    Planner,
    PlannerCache,
    RoadmapParams,
    TreeDirection,
)
from core.compute.cache import ByteLRUCache
from tests.core.conftest import vortex_field

PARAMS = RoadmapParams(samples=300, seed=1)


class CancelAfter(Cancellation):
    """A cancellation that cancels itself at its ``checks``-th check (as a request timing out
    in the middle of its work would), counting the checks made."""

    def __init__(self, checks: int) -> None:
        super().__init__()
        self.left, self.made = checks, 0

    def check(self) -> None:
        self.made += 1
        self.left -= 1
        if self.left <= 0:
            self.cancel()
        super().check()


def pairs(count: int, seed: int = 0) -> list[tuple[list[float], list[float]]]:
    rng = np.random.default_rng(seed)
    return [(rng.uniform(1, 9, 2).tolist(), rng.uniform(1, 9, 2).tolist())
            for _ in range(count)]


def warm_planner(cancellation: Cancellation | None = None) -> Planner:
    """A planner whose roadmap and arc costs are cached: what is left to do is trees."""
    cache = PlannerCache(64 << 20)
    Planner(vortex_field(), cache, workers=1).arc_costs(PARAMS, CostModel())
    return Planner(vortex_field(), cache, workers=1, cancellation=cancellation)


def test_an_uncancelled_planner_answers_as_one_without_a_cancellation():
    checked = warm_planner(Cancellation()).plan_many(pairs(3), roadmap=PARAMS)
    plain = warm_planner().plan_many(pairs(3), roadmap=PARAMS)
    assert [r.totals for r in checked] == [r.totals for r in plain]


def test_a_batch_stops_at_the_pair_after_the_cancel_not_at_its_end():
    cancellation = CancelAfter(3)
    planner = warm_planner(cancellation)
    with pytest.raises(CancelledError):
        planner.plan_many(pairs(20), roadmap=PARAMS)
    # Two pairs planned (two trees each at most), then it stopped: nothing like 20 pairs.
    assert planner.cache.trees.stats().entries <= 2 * 2
    assert cancellation.made <= 10


def test_a_cancelled_matrix_grows_no_more_trees_and_caches_none():
    planner = warm_planner(CancelAfter(1))
    with pytest.raises(CancelledError):
        planner.matrix([[1, 1], [2, 2]], [[9, 9], [8, 8], [7, 7], [6, 6]], roadmap=PARAMS)
    assert planner.cache.trees.stats().entries == 0


def test_a_cancelled_tree_is_not_cached_and_grows_later_for_anyone():
    planner = warm_planner(CancelAfter(1))
    with pytest.raises(CancelledError):
        planner.tree([1, 1], TreeDirection.FROM_ROOT, PARAMS)
    assert planner.cache.trees.stats().entries == 0
    again = Planner(planner.field, planner.cache, workers=1)
    assert again.tree([1, 1], TreeDirection.FROM_ROOT, PARAMS).roadmap.vertex_count > 0


@pytest.mark.parametrize("checks", [1, 2, 3])
def test_a_cancelled_build_stops_between_stages_and_caches_nothing(checks):
    cancellation = CancelAfter(checks)
    planner = Planner(vortex_field(), PlannerCache(64 << 20), workers=1,
                      cancellation=cancellation)
    with pytest.raises(CancelledError):
        planner.roadmap(PARAMS)
    assert cancellation.made == checks  # it stopped at the check that saw the cancel
    assert planner.cached_roadmap(PARAMS) is None


def test_a_cancelled_arc_integration_is_not_cached():
    cache = PlannerCache(64 << 20)
    Planner(vortex_field(), cache, workers=1).roadmap(PARAMS)
    planner = Planner(vortex_field(), cache, workers=2, cancellation=CancelAfter(1))
    with pytest.raises(CancelledError):
        planner.arc_costs(PARAMS, CostModel())
    assert cache.arcs.stats().entries == 0


def test_waiters_of_a_cancelled_computation_compute_it_themselves():
    cache: ByteLRUCache = ByteLRUCache(1 << 20)
    owner_started, waiter_joined = threading.Event(), threading.Event()
    outcome: dict[str, object] = {}

    class Value:
        nbytes = 8

    def cancelled() -> Value:
        owner_started.set()
        assert waiter_joined.wait(10)
        raise CancelledError("its request timed out")

    def owner() -> None:
        try:
            cache.get_or_compute("key", cancelled)
        except CancelledError as exc:
            outcome["owner"] = exc

    thread = threading.Thread(target=owner)
    thread.start()
    assert owner_started.wait(10)
    value = Value()

    def waiter() -> None:
        outcome["waiter"] = cache.get_or_compute("key", lambda: value)

    joined = threading.Thread(target=waiter)
    joined.start()
    # The waiter is blocked on the owner's flight (a hit, not a second computation).
    while cache.stats().hits == 0:
        time.sleep(0.001)
    waiter_joined.set()
    thread.join(10)
    joined.join(10)
    assert isinstance(outcome["owner"], CancelledError)
    assert outcome["waiter"] is value and cache.get("key") is value
