"""Refinement: never worse, endpoints fixed, obstacles kept out, converges on easy cases."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from core import CostModel, FreeSpace, evaluate_path
from core.field import uniform_field
from core.refine import length_cost, refine_path, social_cost, subdivide

from tests.core.conftest import vortex_field


def path_cost(cost, path):
    return float(cost(path[:-1], path[1:]).sum())


def test_subdivide_keeps_the_polyline():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.5]])
    out = subdivide(path, 0.4)
    assert np.all(np.hypot(*np.diff(out, axis=0).T) <= 0.4 + 1e-12)
    assert path_cost(length_cost, out) == pytest.approx(3.5)
    assert np.array_equal(out[0], path[0]) and np.array_equal(out[-1], path[-1])


def test_zigzag_on_a_uniform_field_straightens_to_the_closed_form():
    f = uniform_field((0, 0, 10, 10), 1.0, (0.0, 0.0), 1.0, shape=(11, 11))
    free = FreeSpace(f)
    zig = np.array([[1.0, 5.0], [2.0, 5.6], [3.0, 4.4], [4.0, 5.5], [5.0, 4.6], [9.0, 5.0]])
    cost = social_cost(f, CostModel())
    out = refine_path(f, free, zig, cost, max_segment=0.5)
    straight = 8.0 * 2.0 * 1.0  # 2 rho sqrt(s2) per metre, 8 m
    assert path_cost(cost, out) == pytest.approx(straight, rel=2e-3)
    assert path_cost(cost, out) <= path_cost(cost, zig)


def test_refinement_never_crosses_obstacles_and_never_costs_more():
    wall = shapely.box(4.0, 0.0, 5.0, 6.0)
    f = vortex_field(obstacles=[wall])
    free = FreeSpace(f, clearance=0.2)
    path = np.array([[2.0, 2.0], [3.7, 6.3], [5.3, 6.3], [8.0, 2.0]])
    assert free.segments_free(path[:-1], path[1:]).all()
    for cost in (social_cost(f, CostModel()), length_cost):
        out = refine_path(f, free, path, cost, max_segment=0.3)
        assert free.contains(out).all()
        assert free.segments_free(out[:-1], out[1:]).all()
        assert path_cost(cost, out) <= path_cost(cost, path)
        assert np.array_equal(out[0], path[0]) and np.array_equal(out[-1], path[-1])
    # The taut string hugs the inflated corner: close to the true shortest length.
    out = refine_path(f, free, path, length_cost, max_segment=0.3)
    corner_a, corner_b = np.array([3.8, 6.2]), np.array([5.2, 6.2])
    shortest = (np.hypot(*(corner_a - path[0])) + np.hypot(*(corner_b - corner_a))
                + np.hypot(*(path[-1] - corner_b)))
    assert path_cost(length_cost, out) < shortest * 1.01


def test_refined_profile_is_cheaper_under_the_exact_evaluation():
    f = vortex_field()
    free = FreeSpace(f)
    path = np.array([[1.0, 5.0], [5.0, 9.5], [9.0, 5.0]])
    model = CostModel()
    out = refine_path(f, free, path, social_cost(f, model), max_segment=0.4)
    assert evaluate_path(f, out, model)[1].objective < evaluate_path(f, path, model)[1].objective
