"""The cell index of points (core/field/cells.py) against a k-d tree's ball query."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from core.field.cells import point_cells


def kd_within(points: np.ndarray, point: np.ndarray, radius: float) -> np.ndarray:
    tree = cKDTree(points)
    return np.asarray(tree.query_ball_point(point, radius, return_sorted=True), dtype=np.int64)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), count=st.sampled_from([1, 2, 50, 3000]),
       size=st.sampled_from([0.05, 0.3, 2.0, 50.0]),
       radius=st.sampled_from([0.0, 0.05, 0.3, 1.0, 30.0]),
       layout=st.sampled_from(["spread", "line", "clumps"]))
def test_within_gives_the_k_d_trees_ball(seed, count, size, radius, layout):
    """Any cell size and radius (smaller or larger than a cell), query points inside and
    outside the points' extent, points on one line (a zero-height extent) or repeated."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(0, 10, (count, 2))
    if layout == "line":
        points[:, 1] = 3.0
    elif layout == "clumps":
        points = np.round(points)  # many points share a position
    cells = point_cells(points, size)
    for query in rng.uniform(-2, 12, (20, 2)):
        np.testing.assert_array_equal(cells.within(query, radius),
                                      kd_within(points, query, radius))
    for query in points[:5]:  # a point itself, at distance 0
        found = cells.within(query, radius)
        np.testing.assert_array_equal(found, kd_within(points, query, radius))
        assert len(found) >= 1


def test_the_index_stays_linear_in_memory():
    rng = np.random.default_rng(1)
    points = rng.uniform(0, 100, (1000, 2))
    cells = point_cells(points, 1e-3)  # a million cells asked for
    ny, nx = cells.shape
    assert nx * ny <= len(points)
    assert cells.nbytes <= 12 * (len(points) + 1)
    query = points[7]
    np.testing.assert_array_equal(cells.within(query, 5.0), kd_within(points, query, 5.0))


def test_an_unbounded_radius_finds_every_point():
    points = np.random.default_rng(2).uniform(0, 10, (40, 2))
    np.testing.assert_array_equal(point_cells(points, 0.5).within(points[0], np.inf),
                                  np.arange(40))


def test_no_points():
    cells = point_cells(np.zeros((0, 2)), 0.5)
    assert cells.within(np.array([1.0, 1.0]), 10.0).shape == (0,)
