"""Matrices read with array operations: equal to a per-cell reference, bit for bit; links and
direct segments cached, counted in bytes and dropped with their roadmap; several trees in
one Dijkstra equal to one tree at a time."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import shapely

import core.plan.planner
import core.search.matrix
from core import CostModel, Objective, Planner, PlannerCache, RoadmapParams, TreeDirection
from core.cost.model import integrate_segments
from core.errors import NoConnectionError
from core.search.trees import grow_tree, grow_trees
from tests.core.conftest import blob_field, vortex_field

PARAMS = RoadmapParams(samples=400)
WALL = shapely.box(4.8, 0.0, 5.2, 7.5)
CLOSED_WALL = shapely.box(4.8, 0.0, 5.2, 10.0)


def reference_matrix(planner: Planner, starts, goals, params, model, objective) -> np.ndarray:
    """(4, S, G) objective, invasiveness, duration, length, one Python call per cell: the
    tree of each root (the goals, or the starts if they are fewer, as the matrix chooses)
    read at the other point's links (the first link of least search weight), against the
    direct segment (which wins ties), as the matrix did before it was vectorised and as
    plan compares them."""
    out = np.full((4, len(starts), len(goals)), np.nan)
    rm = planner.roadmap(params)
    weighting = planner.arc_costs(params, model).weighting(objective)
    by_goal = len(np.unique(goals, axis=0)) <= len(np.unique(starts, axis=0))
    direction = TreeDirection.TO_ROOT if by_goal else TreeDirection.FROM_ROOT

    def tree_of(point):
        try:
            return planner.tree(point, direction, params, model, objective)
        except NoConnectionError:
            return None

    def link_of(point):
        try:
            return planner.link(point, params, model)
        except NoConnectionError:
            return None

    for i, s in enumerate(starts):
        for j, g in enumerate(goals):
            if np.array_equal(s, g):
                out[:, i, j] = 0.0
                continue
            tree, link = (tree_of(g), link_of(s)) if by_goal else (tree_of(s), link_of(g))
            best_weight = np.nan
            if tree is not None and link is not None:
                weights = link.weights(weighting, by_goal) + tree.weight[link.vertices]
                k = int(np.argmin(weights))
                if np.isfinite(weights[k]):
                    v, c = link.vertices[k], link.costs
                    best_weight = weights[k]
                    objective_k = (c.objective_forward if by_goal else c.objective_backward)[k]
                    inv_k = (c.invasiveness_forward if by_goal else c.invasiveness_backward)[k]
                    out[:, i, j] = [objective_k + tree.objective_value[v],
                                    inv_k + tree.invasiveness[v],
                                    c.duration[k] + tree.duration[v],
                                    c.length[k] + tree.length[v]]
            a, b = np.array([s], float), np.array([g], float)
            if rm.free.segments_free(a, b)[0]:
                seg = integrate_segments(planner.field, a, b, model)
                direct = weighting.combine(seg.objective_forward[0], seg.length[0])
                if not best_weight < direct:
                    out[:, i, j] = [seg.objective_forward[0], seg.invasiveness_forward[0],
                                    seg.duration[0], seg.length[0]]
    return out


def free_points(rng, planner, count):
    free = planner.roadmap(PARAMS).free
    points = []
    while len(points) < count:
        p = rng.uniform(0.3, 9.7, 2)
        if free.contains(p)[0]:
            points.append([float(p[0]), float(p[1])])
    return points


@pytest.mark.parametrize("seed", range(6))
def test_vectorised_cells_equal_the_per_cell_reference_on_random_scenes(seed):
    rng = np.random.default_rng(seed)
    field = [vortex_field(obstacles=[WALL]), blob_field(obstacles=[CLOSED_WALL]),
             vortex_field()][seed % 3]
    objective = list(Objective)[seed % 2]
    model = CostModel(max_speed=1.5, time_weight=0.5) if seed % 4 == 3 else CostModel()
    planner = Planner(field)
    starts = free_points(rng, planner, int(rng.integers(1, 9)))
    goals = free_points(rng, planner, int(rng.integers(1, 9)))
    if seed % 2:
        starts.append(goals[0])  # a pair of equal points, and a repeated point
        goals.append(goals[0])
    m = planner.matrix(starts, goals, roadmap=PARAMS, model=model, objective=objective)
    ref = reference_matrix(Planner(field), starts, goals, PARAMS, model, objective)
    got = np.stack([m.objective, m.invasiveness, m.duration, m.length])
    np.testing.assert_array_equal(got, ref)  # NaN in the same cells too


@pytest.mark.parametrize("seed", range(2))
def test_cells_read_on_two_threads_equal_the_per_cell_reference(seed, monkeypatch):
    """Large matrices spread their trees over the worker threads: the same cells."""
    monkeypatch.setattr(core.search.matrix, "PARALLEL_CELLS", 1)
    rng = np.random.default_rng(100 + seed)
    field = vortex_field(obstacles=[WALL])
    planner = Planner(field, workers=2)
    starts, goals = free_points(rng, planner, 7), free_points(rng, planner, 5)
    m = planner.matrix(starts, goals, roadmap=PARAMS)
    ref = reference_matrix(Planner(field), starts, goals, PARAMS, CostModel(), Objective.SOCIAL)
    np.testing.assert_array_equal(np.stack([m.objective, m.invasiveness, m.duration,
                                            m.length]), ref)


def test_matrices_read_at_once_from_several_threads_share_the_reader_threads(monkeypatch):
    """Concurrent matrices (the service's pool threads) hand their reads to the same
    process-wide helper threads: each still gets its own cells, and none waits forever."""
    monkeypatch.setattr(core.search.matrix, "PARALLEL_CELLS", 1)
    rng = np.random.default_rng(7)
    field = vortex_field(obstacles=[WALL])
    planner = Planner(field, workers=4)  # more tasks than helper threads: they queue
    requests = [(free_points(rng, planner, 4), free_points(rng, planner, 6)) for _ in range(6)]
    alone = [planner.matrix(s, g, roadmap=PARAMS).invasiveness for s, g in requests]
    with ThreadPoolExecutor(max_workers=3) as pool:
        together = list(pool.map(lambda sg: planner.matrix(*sg, roadmap=PARAMS).invasiveness,
                                 requests * 2, timeout=120))
    for got, want in zip(together, alone * 2):
        np.testing.assert_array_equal(got, want)


def test_several_trees_in_one_dijkstra_equal_one_tree_at_a_time():
    planner = Planner(vortex_field(obstacles=[WALL]))
    arcs = planner.arc_costs(PARAMS, CostModel())
    rm = arcs.roadmap
    links = [planner.link(p, PARAMS, CostModel()) for p in [(1, 1), (9, 9), (2, 8), (8, 2)]]
    for direction in TreeDirection:
        for objective in Objective:
            together = grow_trees(rm, arcs, links, objective, direction)
            for link, tree in zip(links, together):
                alone = grow_tree(rm, arcs, link, objective, direction)
                for name in ("weight", "parent", "arc", "objective_value", "invasiveness",
                             "duration", "length"):
                    np.testing.assert_array_equal(getattr(tree, name), getattr(alone, name))


def count_calls(monkeypatch, module, name):
    calls = []
    original = getattr(module, name)

    def counted(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, counted)
    return calls


def test_a_repeated_or_overlapping_matrix_does_no_link_geometry_or_integration(monkeypatch):
    planner = Planner(vortex_field(obstacles=[WALL]))
    starts = [(1, 1), (2, 8), (3, 3), (1, 9), (4, 6)]
    goals = [(9, 9), (8, 2), (7, 7)]
    first = planner.matrix(starts, goals, roadmap=PARAMS)
    links = count_calls(monkeypatch, core.plan.planner, "link_point")
    integrals = count_calls(monkeypatch, core.search.matrix, "integrate_segments")
    free = count_calls(monkeypatch, type(planner.roadmap(PARAMS).free), "segments_free")
    again = planner.matrix(starts, goals, roadmap=PARAMS)
    assert again.trees_grown == 0 and not links and not integrals and not free
    np.testing.assert_array_equal(again.objective, first.objective)
    # Overlapping: a subset, reordered, with a repeat.
    part = planner.matrix([starts[3], starts[0], starts[3]], [goals[2], goals[0]],
                          roadmap=PARAMS)
    assert part.trees_grown == 0 and not links and not integrals and not free
    np.testing.assert_array_equal(part.length, first.length[[3, 0, 3]][:, [2, 0]])
    # A new start: one link and its direct segments, nothing else.
    planner.matrix(starts + [(6, 8)], goals, roadmap=PARAMS)  # sees (9, 9)
    assert len(links) == 1 and len(integrals) == 1


def test_plans_reuse_the_links_of_a_matrix(monkeypatch):
    planner = Planner(blob_field())
    planner.matrix([(1, 1), (2, 8)], [(9, 9)], roadmap=PARAMS)
    links = count_calls(monkeypatch, core.plan.planner, "link_point")
    planner.plan((1, 1), (9, 9), roadmap=PARAMS)
    assert not links


def test_links_and_direct_segments_are_counted_in_bytes_and_dropped_with_their_roadmap():
    from core import build_roadmap
    size = build_roadmap(vortex_field(), PARAMS).nbytes
    cache = PlannerCache(int(1.5 * size / 0.45))  # room for one roadmap, not two
    planner = Planner(vortex_field(), cache)
    planner.matrix([(1, 1), (2, 8), (3, 3)], [(9, 9), (8, 2)], roadmap=PARAMS)
    links = list(cache.links._entries.values())
    assert cache.links.stats().entries == 5  # three starts, two goals (tree roots)
    assert cache.links.stats().bytes == sum(link.nbytes for link, _ in links) > 0
    assert cache.directs.stats().entries == 3
    assert cache.directs.stats().bytes == sum(d.nbytes for d, _ in
                                              cache.directs._entries.values()) > 0
    assert links[0][0].nbytes >= links[0][0].vertices.nbytes + 6 * 8 * len(
        links[0][0].vertices)
    Planner(blob_field(), cache).matrix([(1, 1)], [(9, 9)], roadmap=PARAMS)  # evicts it
    digest = blob_field().digest
    assert cache.roadmaps.stats().entries == 1
    for part in (cache.links, cache.directs, cache.trees):
        assert part._entries and all(k[0] == digest for k in part._entries)
    planner.cache.forget_field(digest)
    assert cache.links.stats().entries == cache.directs.stats().entries == 0


def test_matrix_errors_name_the_first_bad_point_when_every_start_or_goal_is_bad():
    planner = Planner(vortex_field(obstacles=[WALL]))
    with pytest.raises(core.errors.BlockedPointError) as err:
        planner.matrix([(5.0, 3.0), (5.0, 2.0)], [(9, 9)], roadmap=PARAMS)
    assert err.value.parameter == "starts[0]"
    with pytest.raises(core.errors.OutOfBoundsError) as err:
        planner.matrix([(1, 1)], [(20, 1), (5.0, 3.0)], roadmap=PARAMS)
    assert err.value.parameter == "goals[0]"


def test_a_point_that_sees_no_vertex_is_a_null_row_and_is_not_linked_again(monkeypatch):
    # A walled courtyard of 10 cm x 10 cm: free, but no roadmap vertex lands in it.
    hole = [(1.95, 1.95), (2.05, 1.95), (2.05, 2.05), (1.95, 2.05)]
    box = shapely.Polygon([(1, 1), (3, 1), (3, 3), (1, 3)], [hole])
    planner = Planner(vortex_field(obstacles=[box]))
    starts, goals = [(2.0, 2.0), (5, 8)], [(9, 9), (8, 5)]
    first = planner.matrix(starts, goals, roadmap=PARAMS)
    assert np.isnan(first.objective[0]).all() and np.isfinite(first.objective[1]).all()
    links = count_calls(monkeypatch, core.plan.planner, "link_point")
    again = planner.matrix(starts, goals, roadmap=PARAMS)
    np.testing.assert_array_equal(again.objective, first.objective)
    with pytest.raises(NoConnectionError, match=r"start \(2, 2\) cannot see"):
        planner.plan((2.0, 2.0), (9, 9), roadmap=PARAMS)
    assert not links
