"""Laws of a tree's nearest part (what a trimmed tree answer lists) and of free space at
field construction."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from core import CrowdField, Planner, RoadmapParams, TreeDirection
from core.errors import InvalidObstacleError
from tests.core.conftest import vortex_field

PARAMS = RoadmapParams(samples=400)
WALL = shapely.box(4.8, 0.0, 5.2, 10.0)  # closes the field: the right half is unreached


@pytest.fixture(scope="module")
def trees():
    planner = Planner(vortex_field(obstacles=[WALL]))
    return [planner.tree(root, direction, PARAMS) for root in ((1.0, 5.0), (3.0, 2.0))
            for direction in TreeDirection]


def ancestors_kept(tree, kept: np.ndarray) -> bool:
    n = tree.roadmap.vertex_count
    parent = tree.parent[kept]
    inside = parent[(parent >= 0) & (parent < n)]
    return bool(np.isin(inside, kept).all() and (parent >= 0).all())


@pytest.mark.parametrize("count", [1, 7, 50, 10_000])
def test_max_vertices_keeps_the_least_weight_vertices_and_their_ancestors(trees, count):
    for tree in trees:
        kept = tree.nearest(max_vertices=count)
        n = tree.roadmap.vertex_count
        reached = np.flatnonzero(np.isfinite(tree.weight[:n]))
        assert len(kept) == min(count, len(reached)) and len(reached) == tree.reached
        assert np.all(np.diff(kept) > 0)
        assert ancestors_kept(tree, kept)
        left_out = np.setdiff1d(reached, kept)
        if len(left_out):
            assert tree.weight[kept].max() <= tree.weight[left_out].min()


@pytest.mark.parametrize("radius", [0.0, 0.5, 2.0, 1e6])
def test_radius_keeps_the_vertices_whose_tree_path_is_that_short(trees, radius):
    for tree in trees:
        kept = tree.nearest(max_length=radius)
        n = tree.roadmap.vertex_count
        within = np.flatnonzero(np.isfinite(tree.weight[:n]) & (tree.length[:n] <= radius))
        np.testing.assert_array_equal(kept, within)
        assert ancestors_kept(tree, kept)
        straight = np.hypot(*(tree.roadmap.vertices[kept] - tree.root.point).T)
        assert np.all(straight <= radius + 1e-9)


def test_both_limits_keep_the_nearest_of_those_within_the_radius(trees):
    for tree in trees:
        both = tree.nearest(max_vertices=5, max_length=3.0)
        assert set(both) <= set(tree.nearest(max_length=3.0)) and len(both) <= 5
        assert ancestors_kept(tree, both)


GRID = np.ones((3, 3))


@pytest.mark.parametrize("obstacles", [
    [shapely.box(-1, -1, 11, 11)],                            # one polygon over everything
    [shapely.box(0, 0, 10, 10)],                              # exactly the bounds
    [shapely.box(-1, -1, 5, 11), shapely.box(5, -1, 11, 11)],  # two halves together
])
def test_obstacles_covering_the_whole_field_are_refused_naming_obstacles(obstacles):
    with pytest.raises(InvalidObstacleError) as err:
        CrowdField.from_grids((0, 0, 10, 10), GRID, 0 * GRID, 0 * GRID, GRID, obstacles)
    assert err.value.parameter == "obstacles" and "no free space" in err.value.message


@pytest.mark.parametrize("obstacles", [
    [shapely.box(-1, -1, 11, 9.99)],                          # a strip left free
    [shapely.box(-1, -1, 5, 11), shapely.box(5.01, -1, 11, 11)],  # a gap between two
    [shapely.box(-1, -1, 6, 11), shapely.box(4, -1, 8, 11)],  # overlapping, x > 8 free
])
def test_obstacles_leaving_any_free_space_are_accepted(obstacles):
    field = CrowdField.from_grids((0, 0, 10, 10), GRID, 0 * GRID, 0 * GRID, GRID, obstacles)
    assert len(field.obstacles) == len(obstacles)
