"""The detour budget (max_detour): laws of capped plans (core/plan/detour.py, Planner.plan)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from core import CostModel, CrowdField, InvalidParameterError, Planner, RoadmapParams
from core.plan.detour import Candidate, search_multiplier
from tests.core.conftest import EAST_BOX, assert_one_baseline, vortex_field

PARAMS = RoadmapParams(samples=1500, seed=3)
START, GOAL = (0.5, 5.0), (9.5, 5.0)


def blob_field() -> CrowdField:
    """A dense crowd standing across the middle of a 10 m x 10 m field: the social plan
    walks far around it, the naive one straight through."""
    x, y = np.meshgrid(np.linspace(0, 10, 41), np.linspace(0, 10, 41))
    density = 2.0 * np.exp(-((x - 5) ** 2 / 2.0 + (y - 5) ** 2 / 18.0))
    zero = np.zeros_like(density)
    return CrowdField.from_grids((0, 0, 10, 10), density, zero, zero, zero + 0.5)


@pytest.fixture(scope="module")
def planner() -> Planner:
    return Planner(blob_field())


def plan(planner, cap, refine=True, time_weight=0.0, start=START, goal=GOAL):
    model = CostModel(max_speed=1.5, time_weight=time_weight) if time_weight else CostModel()
    return planner.plan(start, goal, roadmap=PARAMS, model=model, refine=refine,
                        max_detour=cap)


def test_the_uncapped_plan_is_a_long_detour(planner):
    """The scene is one where the cap matters (else the laws below prove nothing)."""
    r = plan(planner, None)
    assert r.detour is None
    assert r.totals.length > 1.3 * r.baseline.length


@pytest.mark.parametrize("refine", [True, False])
@pytest.mark.parametrize("cap", [1.0, 1.02, 1.1, 1.2, 1.35, 2.0])
def test_every_capped_plan_is_within_its_cap(planner, cap, refine):
    r = plan(planner, cap, refine)
    assert r.totals.length <= cap * r.baseline.length * (1 + 1e-12)
    assert r.detour.max_detour == cap
    assert math.isclose(r.detour.detour, r.totals.length / r.baseline.length)
    assert np.allclose(r.path[[0, -1]], [START, GOAL])


@pytest.mark.parametrize("refine", [True, False])
def test_a_cap_of_one_gives_the_naive_path(planner, refine):
    r = plan(planner, 1.0, refine)
    assert r.totals.length == pytest.approx(r.baseline.length, rel=1e-12)
    assert r.detour.naive_only and r.detour.binding


@pytest.mark.parametrize("refine", [True, False])
def test_a_large_cap_gives_the_uncapped_plan(planner, refine):
    free, capped = plan(planner, None, refine), plan(planner, 100.0, refine)
    np.testing.assert_array_equal(capped.path, free.path)
    assert capped.totals == free.totals
    assert capped.detour.multiplier == 0.0 and not capped.detour.binding


def test_invasiveness_does_not_grow_with_the_cap(planner):
    caps = [1.0, 1.03, 1.06, 1.1, 1.15, 1.2, 1.3, 1.4, 1.6, 2.0, 3.0]
    objective = [plan(planner, c, refine=False).totals.objective for c in caps]
    assert all(b <= a * (1 + 1e-9) for a, b in zip(objective, objective[1:])), objective
    assert objective[-1] < objective[0]


@pytest.mark.parametrize("cap", [1.1, 1.25])
def test_capped_plan_beats_every_time_weighted_plan_within_the_cap(planner, cap):
    """The reference: a sweep of time weights (the operator's old knob); a weighted plan
    that happens to respect the cap is no less invasive than the capped plan (both scored by
    invasiveness alone, on unrefined roadmap paths)."""
    capped = plan(planner, cap, refine=False)
    within = 0
    for weight in [0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0]:
        weighted = plan(planner, None, refine=False, time_weight=weight)
        if weighted.totals.length <= cap * capped.baseline.length:
            within += 1
            assert capped.totals.invasiveness <= weighted.totals.invasiveness * (1 + 1e-6)
    assert within  # the sweep met the cap at least once


def test_refinement_keeps_the_cap_and_helps(planner):
    raw, refined = plan(planner, 1.15, refine=False), plan(planner, 1.15, refine=True)
    assert refined.totals.length <= 1.15 * refined.baseline.length * (1 + 1e-12)
    assert refined.refined and raw.detour.binding


def test_capped_plans_work_in_batches(planner):
    pairs = [(START, GOAL), ((0.5, 3.0), GOAL), ((0.5, 7.0), (9.5, 6.0))]
    many = planner.plan_many(pairs, roadmap=PARAMS, max_detour=1.2)
    for (s, g), r in zip(pairs, many):
        one = planner.plan(s, g, roadmap=PARAMS, max_detour=1.2)
        assert r.totals.length <= 1.2 * r.baseline.length * (1 + 1e-12)
        assert r.totals.objective == pytest.approx(one.totals.objective, rel=1e-9)


def test_a_repeated_capped_plan_is_warm(planner):
    first = plan(planner, 1.12)
    warm = planner.warm_plan(START, GOAL, roadmap=PARAMS, max_detour=1.12)
    assert warm is not None
    np.testing.assert_array_equal(warm.path, first.path)


@pytest.mark.parametrize("bad", [0.99, 0.0, -1.0, math.nan, math.inf])
def test_a_cap_below_one_is_refused_naming_max_detour(planner, bad):
    with pytest.raises(InvalidParameterError) as info:
        plan(planner, bad)
    assert info.value.parameter == "max_detour"


# -- the multiplier search on made-up paths ------------------------------------------------
paths = st.lists(st.tuples(st.floats(0.0, 100.0), st.floats(1.0, 10.0)), min_size=1,
                 max_size=30)


@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(paths, st.floats(1.0, 12.0))
# Lengths an ulp apart make the multiplier ~1e16: the bound must not lose units to rounding.
@example([(0.0, 1.0000000000000002), (3.0, 1.0)], 1.0)
def test_the_search_answers_a_path_within_the_budget(points, budget):
    """On any finite set of (weight, length) paths, with the shortest and the lightest as
    the ends, the answer fits the budget, no fitting path met is lighter, and the lower
    bound is below the true optimum."""
    cands = [Candidate(w, l, i) for i, (w, l) in enumerate(points)]
    naive = min(cands, key=lambda c: (c.length, c.weight))
    social = min(cands, key=lambda c: (c.weight, c.length))

    def solve(mu):
        return min(cands, key=lambda c: (c.weight + mu * c.length, c.length))

    best, mu, searches, lower = search_multiplier(solve, social, naive, budget)
    fitting = [c for c in cands if c.length <= budget]
    if not fitting:
        assert best is None
        return
    assert best.length <= budget
    optimum = min(c.weight for c in fitting)
    assert lower <= optimum + 1e-9 * max(1.0, abs(optimum))
    assert best.weight >= optimum


_BOXED_VORTEX: list[Planner] = []

free_points = st.tuples(st.floats(0.2, 9.8), st.floats(0.2, 9.8)).filter(
    lambda p: not EAST_BOX.buffer(0.05).contains(shapely.Point(p)))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(start=free_points, goal=free_points, cap=st.sampled_from([1.0, 1.01, 1.03, 1.1]))
# Before the baseline rule the capped plan came out shorter than its baseline (detour 0.980):
# its refinement under the relaxed cost beat the refined naive path.
@example(start=(7.288, 3.32), goal=(2.048, 3.533), cap=1.01)
def test_a_capped_plan_is_never_shorter_than_its_baseline(start, goal, cap):
    if not _BOXED_VORTEX:
        _BOXED_VORTEX.append(Planner(vortex_field(obstacles=[EAST_BOX])))
    planner = _BOXED_VORTEX[0]
    options = {"roadmap": RoadmapParams(samples=800, seed=3), "max_detour": cap}
    social = planner.plan(start, goal, **options)
    naive = planner.plan(start, goal, objective="naive", **options)
    assert 1.0 <= social.detour.detour <= cap * (1 + 1e-12)
    assert social.totals.length <= cap * social.baseline.length * (1 + 1e-12)
    if social.baseline.length > 0:  # (start == goal: both paths have length 0, detour 1)
        assert math.isclose(social.detour.detour,
                            social.totals.length / social.baseline.length)
    assert_one_baseline(social, naive)
    assert naive.detour.detour == 1.0 and naive.detour.naive_only
