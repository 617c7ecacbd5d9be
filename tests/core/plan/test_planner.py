"""The planning facade: closed forms, convergence, baselines, matrices, caching, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from core import (
    BlockedPointError,
    CostModel,
    NoPathError,
    Objective,
    OutOfBoundsError,
    Planner,
    PlanningError,
    RoadmapParams,
    Sampler,
    TreeDirection,
)
from core.compute.cache import ByteLRUCache
from core.field.crowd import CrowdField, uniform_field
from core.plan.cache import PlannerCache
from core.plan.refine import TABLE_CELL_BYTES, refine_path, social_cost
from tests.core.conftest import (
    EAST_BOX,
    assert_one_baseline,
    blob_field,
    east_flow_field,
    vortex_field,
)

WALL = shapely.box(4.8, 0.0, 5.2, 7.5)


def roadmap_cost(planner, start, goal, params, model=CostModel()):
    """Best cost through the roadmap alone (no direct segment), read off a goal tree."""
    tree = planner.tree(goal, TreeDirection.TO_ROOT, params, model)
    link = planner.link(start, params, model, "start")
    return float(np.min(link.costs.objective_forward + tree.cost[link.vertices]))


def crosses(path, obstacles):
    line = shapely.LineString(path)
    return any(line.intersects(o) for o in obstacles)


def test_uniform_field_plan_is_the_straight_line_with_the_closed_form_cost():
    rho, mu, s2 = 1.0, np.array([0.5, 0.0]), 0.5
    f = uniform_field((0, 0, 10, 10), rho, tuple(mu), s2)
    result = Planner(f).plan((1, 2), (9, 8), roadmap=RoadmapParams(samples=300))
    u = np.array([0.8, 0.6])
    v = math.sqrt(0.25 + 0.5)
    assert result.path.tolist() == [[1, 2], [9, 8]]
    assert result.totals.invasiveness == pytest.approx(10 * 2 * rho * (v - mu @ u), rel=1e-9)


def test_uniform_field_roadmap_cost_converges_to_the_closed_form():
    f = uniform_field((0, 0, 10, 10), 1.0, (0.0, 0.0), 1.0)
    exact = 2.0 * math.hypot(8, 6)
    planner = Planner(f)
    excess = []
    for n in (250, 1000, 4000):
        costs = [roadmap_cost(planner, (1, 2), (9, 8), RoadmapParams(samples=n, seed=s))
                 for s in range(3)]
        excess.append(np.mean(costs) / exact - 1)
    assert excess[0] > excess[1] > excess[2] > 0
    assert excess[2] < 0.03


@pytest.fixture(scope="module")
def blob_reference():
    """Near-optimal cost on the blob: a dense lattice roadmap, then refinement."""
    f = blob_field()
    planner = Planner(f)
    params = RoadmapParams(samples=10000, sampler=Sampler.LATTICE, radius_factor=2.5)
    lattice = planner.plan((1, 5), (9, 5), roadmap=params, refine=True)
    return f, lattice.totals.objective


def test_prm_star_cost_decreases_toward_a_dense_lattice_reference(blob_reference):
    f, reference = blob_reference
    planner = Planner(f)
    means = []
    for n in (300, 1200, 4800):
        means.append(np.mean([roadmap_cost(planner, (1, 5), (9, 5),
                                           RoadmapParams(samples=n, seed=s)) for s in range(3)]))
    assert means[0] > means[1] > means[2] >= reference * 0.999
    assert means[2] < reference * 1.03
    refined = planner.plan((1, 5), (9, 5), roadmap=RoadmapParams(samples=4800), refine=True)
    assert refined.totals.objective < means[2]
    assert refined.totals.objective == pytest.approx(reference, rel=5e-3)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), refine=st.booleans())
@example(seed=397, refine=True)  # the refined social path came out shorter than the naive one
def test_social_plan_never_worse_than_naive_and_never_crosses_obstacles(seed, refine):
    obstacles = [WALL, shapely.Point(2.5, 7.0).buffer(0.7)]
    f = vortex_field(obstacles=obstacles)
    planner = Planner(f, cache=SHARED_CACHE)
    rng = np.random.default_rng(seed)
    free = planner.roadmap(PARAMS).free
    pts = rng.uniform(0.2, 9.8, size=(20, 2))
    start, goal = pts[free.contains(pts)][:2]
    result = planner.plan(start, goal, roadmap=PARAMS, refine=refine)
    for path in (result.path, result.baseline_path):
        assert not crosses(path, obstacles)
        assert np.array_equal(path[0], start) and np.array_equal(path[-1], goal)
    assert result.totals.invasiveness <= result.baseline.invasiveness + 1e-12
    assert result.baseline.length <= result.totals.length + 1e-9


SHARED_CACHE = None
PARAMS = RoadmapParams(samples=1500, seed=2)


@pytest.fixture(autouse=True, scope="module")
def _shared_cache():
    global SHARED_CACHE
    from core import PlannerCache
    SHARED_CACHE = PlannerCache()
    yield


def test_moving_crowd_makes_plans_asymmetric_and_follow_the_flow():
    planner = Planner(vortex_field())
    there = planner.plan((2, 5), (5, 8), roadmap=PARAMS)
    back = planner.plan((5, 8), (2, 5), roadmap=PARAMS)
    assert there.totals.invasiveness != pytest.approx(back.totals.invasiveness, rel=0.05)
    # Going either way, the social plan travels with the crowd: positive mean mu . u.
    for result in (there, back):
        p = result.path
        mid = 0.5 * (p[1:] + p[:-1])
        heading = np.diff(p, axis=0)
        flow = planner.field.sample(mid).velocity
        assert np.sum(np.einsum("ij,ij->i", flow, heading)) > 0


def test_same_inputs_give_bit_identical_plans():
    a = Planner(vortex_field()).plan((1, 1), (9, 7), roadmap=PARAMS, refine=True)
    b = Planner(vortex_field()).plan((1, 1), (9, 7), roadmap=PARAMS, refine=True)
    assert np.array_equal(a.path, b.path)
    assert a.totals == b.totals


def test_warm_queries_reuse_the_cached_tree():
    planner = Planner(vortex_field(obstacles=[WALL]))
    planner.plan((1, 1), (9, 9), roadmap=PARAMS)
    grown = planner.cache.trees.stats().misses
    for start in [(2, 3), (3, 8), (1, 6)]:
        planner.plan(start, (9, 9), roadmap=PARAMS)
    assert planner.cache.trees.stats().misses == grown


def test_matrix_grows_one_tree_per_distinct_goal_and_matches_plans():
    planner = Planner(vortex_field(obstacles=[WALL]))
    starts = [(1, 1), (2, 8), (3, 3), (1, 9), (4, 6)]
    goals = [(9, 9), (8, 2), (9, 9)]
    m = planner.matrix(starts, goals, roadmap=PARAMS)
    assert m.trees_grown == 2
    assert m.objective.shape == (5, 3)
    np.testing.assert_array_equal(m.objective[:, 0], m.objective[:, 2])
    for i, s in enumerate(starts):
        for j, g in enumerate(goals):
            plan = planner.plan(s, g, roadmap=PARAMS, refine=False)
            # Matrix figures (tree sums of arc integrals) equal the roadmap plan's totals,
            # and refinement only ever lowers them.
            assert m.invasiveness[i, j] == pytest.approx(plan.totals.invasiveness, rel=1e-9)
            assert m.length[i, j] == pytest.approx(plan.totals.length, rel=1e-9)
            assert m.duration[i, j] == pytest.approx(plan.totals.duration, rel=1e-9)
            refined = planner.plan(s, g, roadmap=PARAMS)
            assert refined.totals.objective <= m.objective[i, j] * (1 + 1e-9)
    # More goals than starts: trees grow from the starts instead.
    wide = planner.matrix(starts[:1], goals + [(7, 7), (6, 9)], roadmap=PARAMS)
    assert wide.trees_grown == 1
    np.testing.assert_allclose(wide.objective[0, :3], m.objective[0], rtol=1e-9)


def test_matrix_marks_unreachable_pairs_with_nan():
    # A wall across the whole field: the right side cannot be reached from the left.
    f = blob_field(obstacles=[shapely.box(4.8, 0.0, 5.2, 10.0)])
    m = Planner(f).matrix([(1, 1), (8, 8)], [(2, 9), (9, 2)], roadmap=PARAMS)
    assert np.isfinite(m.objective[0, 0]) and np.isfinite(m.objective[1, 1])
    assert np.isnan(m.objective[0, 1]) and np.isnan(m.objective[1, 0])
    with pytest.raises(NoPathError, match="no path"):
        Planner(f).plan((1, 1), (9, 2), roadmap=PARAMS)


def test_plan_many_equals_repeated_plans_and_reports_each_failure():
    planner = Planner(vortex_field(obstacles=[WALL]))
    pairs = [((1, 1), (9, 9)), ((2, 2), (5.0, 3.0)), ((3, 8), (9, 9)), ((20, 1), (9, 9))]
    results = planner.plan_many(pairs, roadmap=PARAMS)
    assert isinstance(results[1], BlockedPointError) and results[1].parameter == "goal"
    assert isinstance(results[3], OutOfBoundsError) and results[3].parameter == "start"
    for (s, g), r in zip(pairs, results):
        if not isinstance(r, PlanningError):
            alone = Planner(vortex_field(obstacles=[WALL])).plan(s, g, roadmap=PARAMS)
            assert np.array_equal(alone.path, r.path)


def test_time_weight_trades_invasiveness_for_speed():
    planner = Planner(blob_field())
    slow = planner.plan((1, 5), (9, 5), roadmap=PARAMS, model=CostModel(max_speed=3.0))
    fast = planner.plan((1, 5), (9, 5), roadmap=PARAMS,
                        model=CostModel(max_speed=3.0, time_weight=2.0))
    assert fast.totals.duration < slow.totals.duration
    assert fast.totals.invasiveness >= slow.totals.invasiveness
    assert fast.totals.objective == pytest.approx(
        fast.totals.invasiveness + 2.0 * fast.totals.duration)


def test_naive_objective_returns_the_baseline():
    planner = Planner(blob_field())
    r = planner.plan((1, 5), (9, 5), roadmap=PARAMS, objective=Objective.NAIVE)
    assert np.array_equal(r.path, r.baseline_path) and r.totals == r.baseline
    social = planner.plan((1, 5), (9, 5), roadmap=PARAMS)
    assert social.totals.invasiveness < 0.9 * r.totals.invasiveness  # it avoids the blob


def test_refined_plans_match_a_lattice_reference_vortex():
    f = vortex_field()
    start, goal = (2, 2), (8, 8)
    cost = social_cost(f, CostModel())
    lattice = Planner(f).plan(start, goal, refine=True, roadmap=RoadmapParams(
        samples=10000, sampler=Sampler.LATTICE, radius_factor=2.5))
    # A finer second refinement of the lattice path finds little more: a near-optimum.
    reference_path = refine_path(f, lattice.roadmap.free, lattice.path, cost, 0.1)
    reference = cost(reference_path[:-1], reference_path[1:]).sum()
    assert reference > 0.995 * cost(lattice.path[:-1], lattice.path[1:]).sum()
    unrefined = Planner(f).plan(start, goal, roadmap=RoadmapParams(samples=3000),
                                refine=False)
    refined = Planner(f).plan(start, goal, roadmap=RoadmapParams(samples=3000), refine=True)
    assert reference <= refined.totals.objective * (1 + 1e-3)
    assert refined.totals.objective < unrefined.totals.objective
    assert refined.totals.objective == pytest.approx(reference, rel=1e-2)


def test_warm_plan_answers_from_caches_only():
    planner = Planner(vortex_field())
    assert planner.warm_plan((1, 1), (9, 9), roadmap=PARAMS) is None  # nothing built
    assert planner.cached_roadmap(PARAMS) is None
    planner.plan((1, 1), (9, 9), roadmap=PARAMS)
    warm = planner.warm_plan((3, 2), (9, 9), roadmap=PARAMS)   # tree to the goal
    cold = planner.plan((3, 2), (9, 9), roadmap=PARAMS)
    np.testing.assert_array_equal(warm.path, cold.path)
    assert warm.totals == cold.totals
    misses = planner.cache.trees.stats().misses
    assert planner.warm_plan((3, 2), (4, 8), roadmap=PARAMS) is None  # neither tree
    raw = planner.warm_plan((3, 2), (9, 9), roadmap=PARAMS, refine=False)
    assert raw.totals.objective >= warm.totals.objective and not raw.refined
    assert planner.warm_plan((3, 2), (9, 9), roadmap=PARAMS,
                             model=CostModel(min_speed=0.2)) is None  # no arc costs
    assert planner.cache.trees.stats().misses == misses
    planner.plan((1, 1), (2, 9), roadmap=PARAMS, prefer=TreeDirection.FROM_ROOT)
    assert planner.warm_plan((1, 1), (4, 8), roadmap=PARAMS) is not None  # tree from start


def test_warm_plan_after_an_eviction_computes_nothing():
    planner = Planner(vortex_field())
    planner.plan((1, 1), (9, 9), roadmap=PARAMS)
    planner.cache.roadmaps.discard_where(lambda key: True)
    stats = [c.stats().misses for c in (planner.cache.roadmaps, planner.cache.arcs,
                                         planner.cache.trees)]
    assert planner.warm_plan((3, 2), (9, 9), roadmap=PARAMS) is None
    assert [c.stats().misses for c in (planner.cache.roadmaps, planner.cache.arcs,
                                       planner.cache.trees)] == stats


def test_a_refined_plan_makes_its_cost_table_once_and_a_warm_plan_needs_it():
    planner = Planner(vortex_field(obstacles=[WALL]))
    planner.plan((1, 1), (9, 9), roadmap=PARAMS)
    tables = planner.cache.tables.stats()
    assert (tables.misses, tables.entries) == (1, 1)
    planner.plan((2, 1), (9, 9), roadmap=PARAMS)
    assert planner.cache.tables.stats().misses == 1
    planner.cache.tables.discard_where(lambda key: True)
    assert planner.warm_plan((3, 2), (9, 9), roadmap=PARAMS) is None  # no table: not warm
    assert planner.warm_plan((3, 2), (9, 9), roadmap=PARAMS, refine=False) is not None
    planner.cache.forget_field(planner.field.digest)
    assert planner.cache.tables.stats().entries == 0


def test_a_grid_too_large_for_the_tables_budget_refines_on_tables_of_its_paths():
    field = vortex_field(obstacles=[WALL])
    ny, nx = field.shape
    small = PlannerCache(64 << 20)
    small.tables = ByteLRUCache((ny - 1) * (nx - 1) * TABLE_CELL_BYTES - 1)
    planner, reference = Planner(field, small), Planner(field)
    for start in [(1, 1), (2, 8), (3, 2)]:
        plan = planner.plan(start, (9, 9), roadmap=PARAMS)
        assert plan.refined
        assert plan.totals.objective == pytest.approx(
            reference.plan(start, (9, 9), roadmap=PARAMS).totals.objective, rel=1e-9)
        warm = planner.warm_plan(start, (9, 9), roadmap=PARAMS)
        assert warm is not None and warm.totals == plan.totals
    assert small.tables.stats().entries == 0


DENSE_STILL = uniform_field((0, 0, 10, 10), density=2.0, velocity=(0.0, 0.0), variance=0.5)
EMPTY = uniform_field((0, 0, 10, 10), density=0.0, velocity=(0.0, 0.0), variance=0.0)


@pytest.mark.parametrize("objective", list(Objective))
@pytest.mark.parametrize("field", [DENSE_STILL, EMPTY, vortex_field(obstacles=[WALL])],
                         ids=["dense-still", "empty", "walled-vortex"])
def test_matrix_cells_are_the_plans_figures_for_every_objective(objective, field):
    # Pairs with a free straight segment (the direct path competes) and pairs behind a wall.
    planner = Planner(field)
    starts = [(1.0, 1.0), (2.0, 8.0), (1.5, 5.0)]
    goals = [(9.0, 9.0), (9.0, 1.0)]
    m = planner.matrix(starts, goals, roadmap=PARAMS, objective=objective)
    for i, s in enumerate(starts):
        for j, g in enumerate(goals):
            plan = planner.plan(s, g, roadmap=PARAMS, objective=objective, refine=False)
            assert m.objective[i, j] == pytest.approx(plan.totals.objective, rel=1e-9, abs=1e-12)
            assert m.invasiveness[i, j] == pytest.approx(plan.totals.invasiveness, rel=1e-9,
                                                         abs=1e-12)
            assert m.duration[i, j] == pytest.approx(plan.totals.duration, rel=1e-9)
            assert m.length[i, j] == pytest.approx(plan.totals.length, rel=1e-9)


def test_naive_matrix_of_a_straight_pair_is_the_straight_segment():
    m = Planner(DENSE_STILL).matrix([(1, 5)], [(9, 5)], roadmap=PARAMS,
                                    objective=Objective.NAIVE)
    v = math.sqrt(0.5)
    assert m.length[0, 0] == pytest.approx(8.0, rel=1e-12)
    assert m.objective[0, 0] == pytest.approx(8.0 * 2.0 * 2 * v, rel=1e-9)  # 2 rho v* / m


@pytest.mark.parametrize("objective", list(Objective))
def test_ties_in_an_empty_crowd_go_to_the_shortest_path(objective):
    # Every path costs 0: the social plan must still be the naive one in length, through
    # the search itself (trees, matrices) and not only in the final comparison.
    planner = Planner(uniform_field((0, 0, 10, 10), 0.0, (0.0, 0.0), 0.0, obstacles=[WALL]))
    plan = planner.plan((2, 2), (8, 2), roadmap=PARAMS, objective=objective)
    assert plan.totals.invasiveness == 0.0
    assert plan.totals.length <= plan.baseline.length * (1 + 1e-9)
    tree = planner.tree((8, 2), TreeDirection.TO_ROOT, PARAMS)
    naive = planner.tree((8, 2), TreeDirection.TO_ROOT, PARAMS, objective=Objective.NAIVE)
    reached = np.isfinite(naive.length)
    np.testing.assert_allclose(tree.length[reached], naive.length[reached], rtol=1e-9)
    m = planner.matrix([(2, 2), (1, 9)], [(8, 2)], roadmap=PARAMS, objective=objective)
    np.testing.assert_allclose(
        m.length[:, 0], [planner.plan(s, (8, 2), roadmap=PARAMS, refine=False,
                                      objective=Objective.NAIVE).totals.length
                         for s in [(2, 2), (1, 9)]], rtol=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.tuples(st.floats(0.5, 9.5), st.floats(0.5, 9.5)),
       st.tuples(st.floats(0.5, 9.5), st.floats(0.5, 9.5)))
def test_a_zero_density_region_never_lengthens_a_social_path(start, goal):
    # Empty everywhere except a dense band along the top, with a wall in between: wherever
    # the baseline meets nobody, the social plan must be no longer than it.
    x, y = np.meshgrid(np.linspace(0, 10, 21), np.linspace(0, 10, 21))
    rho = np.where(y > 9.8, 3.0, 0.0)
    zeros = np.zeros_like(rho)
    field = CrowdField.from_grids((0, 0, 10, 10), rho, zeros, zeros, zeros + 0.5, [WALL])
    start, goal = (start[0], min(start[1], 9.0)), (goal[0], min(goal[1], 9.0))
    assume(not any(WALL.buffer(0.05).contains(shapely.Point(p)) for p in (start, goal)))
    plan = _EMPTY_BAND_PLANNERS.setdefault(field.digest, Planner(field)).plan(
        start, goal, roadmap=PARAMS)
    if plan.baseline.invasiveness == 0.0:
        assert plan.totals.length <= plan.baseline.length * (1 + 1e-9)


_EMPTY_BAND_PLANNERS: dict[str, Planner] = {}


def test_nothing_outlives_an_evicted_roadmap(monkeypatch):
    # Arc costs and trees whose roadmap is evicted while they are computed (e.g. by another
    # tenant's build) must not be kept: they would hold the roadmap outside the budget.
    import core.plan.planner as planner_module

    planner = Planner(vortex_field())
    planner.roadmap(PARAMS)
    evict = lambda: planner.cache.roadmaps.discard_where(lambda key: True)  # noqa: E731

    def evicting(real):
        def run(*args, **kwargs):
            out = real(*args, **kwargs)
            evict()
            return out
        return run

    monkeypatch.setattr(planner_module, "integrate_arcs",
                        evicting(planner_module.integrate_arcs))
    arcs = planner.arc_costs(PARAMS, CostModel())
    assert planner.cache.arcs.stats().entries == 0
    monkeypatch.undo()
    planner.roadmap(PARAMS)
    planner.cache.arcs.put((*planner._scope, arcs.roadmap.key, CostModel().token()), arcs)
    monkeypatch.setattr(planner_module, "grow_tree", evicting(planner_module.grow_tree))
    tree = planner.tree((9, 9), TreeDirection.TO_ROOT, PARAMS)
    assert tree.roadmap is arcs.roadmap
    assert planner.cache.trees.stats().entries == 0


EAST_PARAMS = RoadmapParams(samples=800, seed=3)
EAST_MODEL = CostModel(max_speed=1.2, time_weight=0.5)
_EAST_PLANNER: list[Planner] = []


def east_planner() -> Planner:
    if not _EAST_PLANNER:
        _EAST_PLANNER.append(Planner(east_flow_field()))
    return _EAST_PLANNER[0]


free_points = st.tuples(st.floats(0.2, 9.8), st.floats(0.2, 9.8)).filter(
    lambda p: not EAST_BOX.buffer(0.05).contains(shapely.Point(p)))


@settings(max_examples=30, deadline=None)
@given(start=free_points, goal=free_points, refine=st.booleans())
# The review's case (issue 43): the naive answer was 7.155 m, the social one 6.957 m.
@example(start=(8.013, 4.68), goal=(2.823, 2.95), refine=True)
def test_a_naive_plan_is_the_social_plans_baseline_and_never_longer(start, goal, refine):
    planner = east_planner()
    options = {"roadmap": EAST_PARAMS, "model": EAST_MODEL, "refine": refine}
    social = planner.plan(start, goal, **options)
    naive = planner.plan(start, goal, objective=Objective.NAIVE, **options)
    assert_one_baseline(social, naive)
    # Under its own objective the social answer never loses to its baseline.
    def weight(t):
        return t.objective + 1e-9 * t.length

    assert weight(social.totals) <= weight(social.baseline) * (1 + 1e-9)


def test_a_naive_matrix_is_never_longer_than_the_social_matrix():
    # Unrefined answers are roadmap paths: the naive roadmap path is the shortest one, so
    # the naive matrix (and the naive plan its cells equal) is no longer in any cell.
    planner = east_planner()
    rng = np.random.default_rng(43)
    points = rng.uniform(0.2, 9.8, size=(40, 2))
    points = points[~shapely.contains_xy(EAST_BOX.buffer(0.05), *points.T)]
    starts, goals = points[:6], points[6:12]
    naive = planner.matrix(starts, goals, roadmap=EAST_PARAMS, model=EAST_MODEL,
                           objective=Objective.NAIVE)
    social = planner.matrix(starts, goals, roadmap=EAST_PARAMS, model=EAST_MODEL)
    assert np.all(naive.length <= social.length * (1 + 1e-12))
    plan = planner.plan(starts[0], goals[0], roadmap=EAST_PARAMS, model=EAST_MODEL,
                        objective=Objective.NAIVE, refine=False)
    assert naive.length[0, 0] == pytest.approx(plan.totals.length, rel=1e-12)
