"""Shortest-path trees: the Bellman equations hold, totals add up, links behave."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import csr_array
from scipy.sparse.csgraph import bellman_ford

from core import (
    CostModel,
    NoConnectionError,
    Objective,
    RoadmapParams,
    TreeDirection,
    build_roadmap,
    integrate_arcs,
)
from core.search.trees import _best_link, grow_tree, link_point
from tests.core.conftest import vortex_field

MODEL = CostModel()


@pytest.fixture(scope="module")
def setting():
    field = vortex_field(obstacles=[shapely.box(4, 2, 4.4, 8)])
    rm = build_roadmap(field, RoadmapParams(samples=700, seed=1))
    return field, rm, integrate_arcs(rm, field, MODEL)


def arc_endpoints(rm):
    n1 = rm.vertex_count + 1
    return rm.arc_key // n1, rm.arc_key % n1


@pytest.mark.parametrize("direction", list(TreeDirection))
def test_tree_costs_match_an_independent_bellman_ford(setting, direction):
    field, rm, arcs = setting
    root = link_point(rm, field, MODEL, np.array([1.0, 1.0]), "root")
    tree = grow_tree(rm, arcs, root, Objective.SOCIAL, direction)
    n = rm.vertex_count
    src, dst = arc_endpoints(rm)
    leaving = direction is TreeDirection.FROM_ROOT

    def distances(arc_w, link_forward, link_backward):
        if leaving:
            w = np.concatenate([arc_w, link_forward])
            rows = np.concatenate([src, np.full(len(root.vertices), n)])
            cols = np.concatenate([dst, root.vertices])
            graph = csr_array((w, (rows, cols)), shape=(n + 1, n + 1))
        else:
            # cost-to-go: arcs v -> root point, shortest distances to n in the original graph
            w = np.concatenate([arc_w, link_backward])
            rows = np.concatenate([src, root.vertices])
            cols = np.concatenate([dst, np.full(len(root.vertices), n)])
            graph = csr_array((w, (cols, rows)), shape=(n + 1, n + 1))  # transpose by hand
        return bellman_ford(graph, directed=True, indices=n)

    weighting = arcs.weighting(Objective.SOCIAL)
    searched = distances(arcs.weights(Objective.SOCIAL), root.weights(weighting, True),
                         root.weights(weighting, False))
    np.testing.assert_allclose(tree.weight, searched, rtol=1e-9)
    # The tie-break moves the objective by far less than anything integration resolves.
    pure = distances(arcs.objective, root.costs.objective_forward,
                     root.costs.objective_backward)
    np.testing.assert_allclose(tree.cost, pure, rtol=1e-7)
    assert np.all(tree.cost[np.isfinite(pure)] >= pure[np.isfinite(pure)] * (1 - 1e-12))


@pytest.mark.parametrize("direction", list(TreeDirection))
def test_every_tree_arc_satisfies_the_bellman_equation_and_totals_add_up(setting, direction):
    field, rm, arcs = setting
    root = link_point(rm, field, MODEL, np.array([8.0, 5.0]), "root")
    tree = grow_tree(rm, arcs, root, Objective.SOCIAL, direction)
    n = rm.vertex_count
    v = np.flatnonzero(tree.parent >= 0)
    p = tree.parent[v]
    inner = p < n
    w = np.empty(len(v))
    w[inner] = arcs.weights(Objective.SOCIAL)[tree.arc[v[inner]]]
    link_index = -1 - tree.arc[v[~inner]]
    leaving = direction is TreeDirection.FROM_ROOT
    w[~inner] = root.weights(tree.weighting, leaving)[link_index]
    np.testing.assert_allclose(tree.weight[v], tree.weight[p] + w, rtol=1e-9, atol=1e-12)
    # The search weight is the accumulated objective plus the tie term on the length.
    np.testing.assert_allclose(tree.weight[v], tree.weighting.combine(tree.cost[v],
                               tree.length[v]), rtol=1e-9, atol=1e-12)
    # Accumulated invasiveness equals the objective when there is no time weight.
    np.testing.assert_allclose(tree.invasiveness[v], tree.cost[v], rtol=1e-9, atol=1e-12)
    # Length along the chain of one vertex, recomputed by walking it.
    far = int(v[np.argmax(tree.cost[v])])
    chain = tree.chain(far)
    pts = np.vstack([rm.vertices[chain], root.point])
    assert tree.length[far] == pytest.approx(np.hypot(*np.diff(pts, axis=0).T).sum())


@pytest.mark.parametrize("objective", list(Objective))
@pytest.mark.parametrize("direction", list(TreeDirection))
def test_the_best_link_and_its_route_are_the_array_rule(setting, objective, direction):
    """best_link is argmin(link weights + tree weights beyond them), and route_points the
    point, the chain (reversed in a tree from a start) and the other point: for every free
    query point of a grid, exactly."""
    field, rm, arcs = setting
    root = link_point(rm, field, MODEL, np.array([8.0, 5.0]), "root")
    tree = grow_tree(rm, arcs, root, objective, direction)
    leaving = direction is TreeDirection.TO_ROOT
    grid = np.stack(np.meshgrid(np.linspace(0.3, 9.7, 9), np.linspace(0.3, 9.7, 9)), -1)
    points = [p for p in grid.reshape(-1, 2) if rm.free.contains(p[None])[0]]
    assert len(points) > 40
    for p in points:
        other = link_point(rm, field, MODEL, p, "point")
        weights = other.weights(tree.weighting, leaving) + tree.weight[other.vertices]
        best, weight = tree.best_link(other, tree.weighting)
        assert best == int(np.argmin(weights)) and weight == float(weights.min())
        vertex = int(other.vertices[best])
        chain = rm.vertices[tree.chain(vertex)]
        if not leaving:
            chain = chain[::-1]
        ends = (p, root.point) if leaving else (root.point, p)
        assert np.array_equal(tree.route_points(vertex, *ends), np.vstack([ends[0], chain,
                                                                           ends[1]]))


@given(values=st.lists(st.sampled_from([0.0, 1.0, 2.5, np.inf, np.nan]), min_size=1,
                       max_size=12), tie=st.sampled_from([0.0, 1e-9, 0.5]))
@settings(max_examples=200, deadline=None)
def test_the_compiled_best_link_is_np_argmin(values, tie):
    """Ties to the first minimum, infinities, and the first NaN winning, as np.argmin."""
    primary = np.array(values)
    secondary = primary[::-1].copy()
    vertices = np.arange(len(values))[::-1].copy()
    tree_weight = np.linspace(0.0, 1.0, len(values))
    with np.errstate(invalid="ignore"):  # 0 * inf
        weights = (primary + tie * secondary) + tree_weight[vertices]
    best, weight = _best_link(primary, secondary, tie, vertices, tree_weight)
    assert best == int(np.argmin(weights))
    assert weight == weights[best] or (np.isnan(weight) and np.isnan(weights[best]))


def test_arc_direction_is_respected_in_each_tree(setting):
    field, rm, arcs = setting
    root = link_point(rm, field, MODEL, np.array([2.0, 5.0]), "root")
    out = grow_tree(rm, arcs, root, Objective.SOCIAL, TreeDirection.FROM_ROOT)
    back = grow_tree(rm, arcs, root, Objective.SOCIAL, TreeDirection.TO_ROOT)
    reached = np.isfinite(out.cost[:-1])
    assert np.mean(np.abs(out.cost[:-1][reached] - back.cost[:-1][reached]) > 1e-6) > 0.5


def test_naive_trees_are_shortest_length_trees(setting):
    field, rm, arcs = setting
    root = link_point(rm, field, MODEL, np.array([2.0, 5.0]), "root")
    tree = grow_tree(rm, arcs, root, Objective.NAIVE, TreeDirection.TO_ROOT)
    n = rm.vertex_count
    src, dst = arc_endpoints(rm)
    rows = np.concatenate([src, root.vertices])
    cols = np.concatenate([dst, np.full(len(root.vertices), n)])
    lengths = np.concatenate([rm.arc_length, root.costs.length])
    graph = csr_array((lengths, (cols, rows)), shape=(n + 1, n + 1))
    shortest = bellman_ford(graph, directed=True, indices=n)
    np.testing.assert_allclose(tree.cost, shortest, rtol=1e-7)


def test_links_see_only_visible_vertices_within_the_radius(setting):
    field, rm, _ = setting
    p = np.array([3.8, 5.0])  # just left of the wall
    link = link_point(rm, field, MODEL, p, "start")
    ends = rm.vertices[link.vertices]
    assert np.all(np.hypot(*(ends - p).T) <= rm.radius + 1e-12)
    assert np.all(ends[:, 0] < 4.0)  # nothing behind the wall
    assert np.all(np.diff(link.vertices) > 0)


def test_walled_in_point_cannot_connect():
    # A walled courtyard of 10 cm x 10 cm: free, but no roadmap vertex lands in it.
    hole = [(1.95, 1.95), (2.05, 1.95), (2.05, 2.05), (1.95, 2.05)]
    box = shapely.Polygon([(1, 1), (3, 1), (3, 3), (1, 3)], [hole])
    field = vortex_field(obstacles=[box])
    rm = build_roadmap(field, RoadmapParams(samples=300))
    assert rm.free.contains(np.array([[2.0, 2.0]]))[0]
    assert not (np.abs(rm.vertices - 2).max(axis=1) < 0.05).any()
    with pytest.raises(NoConnectionError, match="cannot see"):
        link_point(rm, field, MODEL, np.array([2.0, 2.0]), "start")
