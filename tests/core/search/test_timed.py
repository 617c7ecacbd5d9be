"""Laws of time-dependent planning (core.plan.timed, core.search.timed)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from core import CostModel, Planner, RoadmapParams
from core.field.crowd import CrowdField
from core.field.timed import TimeDependentField
from core.paper.scenarios import swapping_lanes_scenario
from core.plan import timed as timeplan
from core.search.timed import evaluate_path_at
from tests.core.conftest import EAST_BOX, assert_one_baseline, east_flow_field, vortex_field

PARAMS = RoadmapParams(samples=600, seed=3)


def blob(shape=(21, 21)) -> CrowdField:
    ny, nx = shape
    x, y = np.meshgrid(np.linspace(0, 10, nx), np.linspace(0, 10, ny))
    rho = 0.3 + 1.5 * np.exp(-((x - 5) ** 2 + (y - 5) ** 2) / 4)
    return CrowdField.from_grids((0, 0, 10, 10), rho, 0.6 * np.ones_like(x),
                                 0.3 * np.sin(x / 2), 0.2 * np.ones_like(x),
                                 obstacles=[shapely.box(4, 1, 5, 3)])


@pytest.fixture(scope="module")
def lanes():
    return swapping_lanes_scenario()


@pytest.mark.parametrize("refine", [False, True])
def test_field_constant_in_time_plans_exactly_as_the_static_field(refine):
    static = blob()
    timed = TimeDependentField.from_slices([0.0, 50.0, 100.0], [static] * 3)
    model = CostModel(max_speed=1.5)
    for depart in (0.0, 37.5):
        a = Planner(static).plan((1, 1), (9, 8), roadmap=PARAMS, model=model, refine=refine)
        b = Planner(timed).plan((1, 1), (9, 8), roadmap=PARAMS, model=model, refine=refine,
                                depart_at=depart)
        np.testing.assert_array_equal(a.path, b.path)
        for name in ("invasiveness", "objective", "length", "duration"):
            assert getattr(b.totals, name) == pytest.approx(getattr(a.totals, name), rel=1e-9)
            assert getattr(b.baseline, name) == pytest.approx(getattr(a.baseline, name),
                                                              rel=1e-9)
        assert b.depart_at == depart and b.arrive_at == pytest.approx(depart + a.totals.duration)


def test_the_snapshot_plan_is_refined_again_only_on_another_snapshot(monkeypatch, lanes):
    # The time planner refines its best candidate on the snapshot at the path's mid time.
    # The snapshot's plan is already refined on its own snapshot: refining it there again
    # would only repeat the work (or move it, which breaks the law above), but on another
    # snapshot it is the refinement the changing field calls for.
    refined_on = []
    real = timeplan.quick_refine_scored

    def recording(field, free, path, *args, **kwargs):
        refined_on.append((field.digest, np.array(path)))
        return real(field, free, path, *args, **kwargs)

    monkeypatch.setattr(timeplan, "quick_refine_scored", recording)
    static = blob()
    timed = TimeDependentField.from_slices([0.0, 50.0, 100.0], [static] * 3)
    model = CostModel(max_speed=1.5)
    static_plan = Planner(static).plan((1, 1), (9, 8), roadmap=PARAMS, model=model)
    Planner(timed).plan((1, 1), (9, 8), roadmap=PARAMS, model=model, depart_at=0.0)
    assert all(not np.array_equal(path, static_plan.path) for _, path in refined_on)
    refined_on.clear()
    Planner(lanes.field).plan(lanes.start, lanes.goal, roadmap=RoadmapParams(samples=1500),
                              depart_at=70.0)
    assert len(refined_on) == 1  # the field moves: its mid-time snapshot is another one
    assert refined_on[0][0] != lanes.field.at(70.0).digest


@pytest.mark.parametrize("depart, upper", [(0.0, True), (120.0, False), (240.0, True),
                                           (360.0, False), (480.0, True), (600.0, False)])
def test_plans_ride_the_lane_that_flows_their_way_at_departure(lanes, depart, upper):
    planner = Planner(lanes.field)
    east = planner.plan(lanes.start, lanes.goal, roadmap=RoadmapParams(samples=1500),
                        depart_at=depart)
    inner = east.path[1:-1]
    assert bool(inner[:, 1].mean() > 5.0) is upper
    west = planner.plan(lanes.goal, lanes.start, roadmap=RoadmapParams(samples=1500),
                        depart_at=depart)
    assert bool(west.path[1:-1, 1].mean() > 5.0) is (not upper)
    assert east.totals.objective <= east.baseline.objective * (1 + 1e-9)

def test_reported_totals_are_the_integral_along_the_profile_at_the_robots_times(lanes):
    field = lanes.field
    result = Planner(field).plan(lanes.start, lanes.goal, roadmap=RoadmapParams(samples=1500),
                                 depart_at=70.0)
    profile = result.profile
    assert profile.t[0] == 0.0 and profile.t[-1] == pytest.approx(result.totals.duration)
    assert profile.invasiveness[-1] == pytest.approx(result.totals.invasiveness, rel=1e-12)
    # Independently: the field's snapshot at each sample's own time, the rate I there at the
    # reported speed and heading, integrated over the profile's times (trapezoids).
    rates = []
    for k in range(len(profile.t)):
        snap = field.at(70.0 + profile.t[k])
        s = snap.sample(np.array([[profile.x[k], profile.y[k]]]))
        # The heading of the segment the sample belongs to: toward the next sample, or
        # from the previous one at a segment's end (a waypoint is sampled twice).
        d = np.zeros(2)
        if k + 1 < len(profile.t):
            d = np.array([profile.x[k + 1] - profile.x[k], profile.y[k + 1] - profile.y[k]])
        if not d.any():
            d = np.array([profile.x[k] - profile.x[k - 1], profile.y[k] - profile.y[k - 1]])
        u = d / max(np.hypot(*d), 1e-12)
        v = profile.speed[k] * u
        rates.append(float(s.density[0] * (np.sum((s.velocity[0] - v) ** 2) + s.variance[0])))
    np.testing.assert_allclose(rates, profile.invasiveness_rate, rtol=0.05, atol=0.02)
    integral = float(np.sum(np.diff(profile.t) * 0.5 * (profile.invasiveness_rate[1:]
                                                         + profile.invasiveness_rate[:-1])))
    assert integral == pytest.approx(result.totals.invasiveness, rel=0.02)
    # The exact evaluation of the same path at the same departure gives the same totals.
    _, totals = evaluate_path_at(field, result.path, result.model, 70.0)
    assert totals == result.totals
    assert result.arrive_at == pytest.approx(70.0 + result.totals.duration)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(depart=st.floats(0.0, 480.0))
def test_time_dependent_plan_is_never_worse_than_the_departure_snapshot_plan(lanes, depart):
    field = lanes.field
    params = RoadmapParams(samples=800, seed=5)
    planner = _PLANNERS.setdefault(field.digest, Planner(field, depart_bucket=0.0))
    td = planner.plan(lanes.start, lanes.goal, roadmap=params, depart_at=depart, refine=False)
    snapshot = field.at(depart)
    rm = planner.roadmap(params)
    snap_planner = Planner(snapshot, source=lambda f, p, progress=None: rm)
    snap = snap_planner.plan(lanes.start, lanes.goal, roadmap=params, refine=False)
    snap_rescored = evaluate_path_at(field, snap.path, snap.model, depart)[1]
    assert td.totals.objective <= snap_rescored.objective * (1 + 1e-9) + 1e-12


_PLANNERS: dict = {}


def _cached_planner(field):
    return _PLANNERS.setdefault(field.digest, Planner(field))


def test_matrix_and_tree_depart_at(lanes):
    planner = Planner(lanes.field)
    params = RoadmapParams(samples=1500)
    m = planner.matrix([lanes.start, lanes.goal], [lanes.goal, lanes.start], roadmap=params,
                       depart_at=0.0)
    assert m.trees_grown == 2
    plan = planner.plan(lanes.start, lanes.goal, roadmap=params, depart_at=0.0, refine=False)
    assert np.isfinite(m.invasiveness).all()
    assert m.invasiveness[1, 1] == 0.0 or m.invasiveness[0, 1] == 0.0  # start == goal cells
    assert m.length[0, 0] == pytest.approx(plan.totals.length, rel=0.02)
    tree = planner.tree(lanes.start, "from_root", params, depart_at=0.0)
    assert tree.reached > 0 and np.isfinite(tree.arrival[:tree.roadmap.vertex_count]).any()
    from core import InvalidParameterError
    with pytest.raises(InvalidParameterError) as err:
        planner.tree(lanes.start, "to_root", params, depart_at=0.0)
    assert err.value.parameter == "direction"


@pytest.mark.parametrize("depart, upper", [(0.0, True), (120.0, False)])
def test_the_time_dependent_search_itself_rides_the_right_lane(lanes, depart, upper):
    """The search alone (no snapshot plan, no refinement): its route through the tree, and
    its figures are the passage integral of that very path (the totals' rule)."""
    from core.cost.objective import Objective

    planner = Planner(lanes.field, depart_bucket=0.0)
    params = RoadmapParams(samples=1500)
    tp = planner._time
    model = CostModel()
    rm = planner.roadmap(params)
    tree = tp.tree_from(np.array(lanes.start), params, model, Objective.SOCIAL, depart)
    goal = tp.link(np.array(lanes.goal), params, model, "goal", rm)
    weighting = tp.arc_costs(params, model, rm).weighting(Objective.SOCIAL)
    path, totals, _ = tp.read_route(tree, model, goal, weighting)
    assert bool(path[1:-1, 1].mean() > 5.0) is upper
    exact = evaluate_path_at(lanes.field, path, model, depart)[1]
    assert totals.invasiveness == pytest.approx(exact.invasiveness, rel=1e-9)
    assert totals.duration == pytest.approx(exact.duration, rel=1e-9)
    assert tree.arrival[rm.query_vertex] == depart


def test_interpolated_rule_still_plans_and_agrees_on_a_constant_field():
    """The cheaper arc rule (kept for comparison, bench/time_bench.py) gives the static
    plan on a field constant in time, like the default rule."""
    static = blob()
    timed = TimeDependentField.from_slices([0.0, 50.0], [static] * 2)
    a = Planner(static).plan((1, 1), (9, 8), roadmap=PARAMS, refine=False)
    b = Planner(timed, arc_rule="interpolated").plan((1, 1), (9, 8), roadmap=PARAMS,
                                                     refine=False, depart_at=20.0)
    np.testing.assert_array_equal(a.path, b.path)
    assert b.totals.invasiveness == pytest.approx(a.totals.invasiveness, rel=1e-9)


def _turning_flow() -> TimeDependentField:
    """The east flow of :func:`east_flow_field` turning to a west flow over 30 s."""
    east = east_flow_field()
    ones = np.ones(east.shape)
    west = CrowdField.from_grids(east.bounds, ones, -ones, 0 * ones, 0.25 * ones,
                                 [EAST_BOX])
    return TimeDependentField.from_slices([0.0, 30.0], [east, west])


_TURNING: list[Planner] = []

free_points = st.tuples(st.floats(0.2, 9.8), st.floats(0.2, 9.8)).filter(
    lambda p: not EAST_BOX.buffer(0.05).contains(shapely.Point(p)))


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(start=free_points, goal=free_points, depart=st.floats(0.0, 30.0))
# Before the baseline rule: the naive answer 9.4821 m, the social one 9.4725 m.
@example(start=(2.29, 5.97), goal=(8.71, 3.56), depart=11.0)
def test_a_naive_time_dependent_plan_is_the_social_plans_baseline(start, goal, depart):
    if not _TURNING:
        _TURNING.append(Planner(_turning_flow()))
    options = {"roadmap": RoadmapParams(samples=800, seed=3),
               "model": CostModel(max_speed=1.2, time_weight=0.5), "depart_at": depart}
    social = _TURNING[0].plan(start, goal, **options)
    naive = _TURNING[0].plan(start, goal, objective="naive", **options)
    assert_one_baseline(social, naive)
    assert naive.depart_at == social.depart_at == depart


def test_a_field_constant_in_time_with_signed_zeros_plans_as_the_static_field():
    # The review's case (issue 43): vortex grids hold -0.0, the snapshot a + w (b - a) made
    # 0.0 of it, so the mid-time snapshot had another digest and the snapshot's plan was
    # refined a second time (objective 5.066 against the static 5.218).
    static = vortex_field(shape=(11, 11))
    timed = TimeDependentField.from_slices([0.0, 100.0], [static, static])
    model = CostModel(max_speed=1.0, time_weight=0.3)
    params = RoadmapParams(samples=600, seed=1)
    start, goal = (6.7441, 6.4143), (6.7714, 3.9559)
    a = Planner(static).plan(start, goal, roadmap=params, model=model)
    b = Planner(timed).plan(start, goal, roadmap=params, model=model)
    np.testing.assert_array_equal(a.path, b.path)
    assert b.totals.objective == pytest.approx(a.totals.objective, rel=1e-9)
    assert timed.at(37.5).digest == static.digest
