"""Refinement: never worse, endpoints fixed, obstacles kept out, converges on easy cases."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from core import CostModel, FreeSpace, evaluate_path
from core.field.crowd import uniform_field
from core.plan.refine import length_cost, refine_path, social_cost, subdivide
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


# -- quick_refine: the compiled cost and the fast refinement ---------------------------------

from hypothesis import assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from core.cost.model import integrate_segments, optimal_speed  # noqa: E402
from core.cost.objective import Objective, Weighting  # noqa: E402
from core.field.crowd import CrowdField  # noqa: E402
from core.plan.refine import (  # noqa: E402
    TABLE_CELL_BYTES,
    _segment_cost,
    cost_table,
    quick_refine,
    quick_refine_scored,
)
from core.plan.refine import kernel_parameters as refine_parameters  # noqa: E402


def random_field(seed: int, obstacles=()) -> CrowdField:
    """Rough random grids (independent values at every node) on a non-square grid."""
    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(3, 30)), int(rng.integers(3, 30)))
    return CrowdField.from_grids(
        (0.0, 0.0, 10.0, 10.0), rng.uniform(0.0, 2.0, shape), rng.normal(0.0, 0.8, shape),
        rng.normal(0.0, 0.8, shape), rng.uniform(0.0, 1.0, shape), obstacles)


MODELS = (CostModel(), CostModel(max_speed=1.2), CostModel(min_speed=0.3, max_speed=1.5,
                                                            time_weight=0.7))


def kernel_parameters(field, model, w_objective=1.0, w_length=0.0):
    """The kernels' grids and parameters, with pieces of the exact rule (half a cell)."""
    ny, nx = field.shape
    table = cost_table(field, model)
    return ((table.cells, nx, ny),
            refine_parameters(field, table, w_objective, w_length, piece_scale=1.0))


def kernel_costs(field, model, a, b, w_objective=1.0, w_length=0.0):
    grids, par = kernel_parameters(field, model, w_objective, w_length)
    none = np.zeros(0)
    return np.array([_segment_cost(*grids, par, *p, *q, none) for p, q in zip(a, b)])


def random_segments(seed: int, count: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Segments inside [0, 10]^2, short to long, the first one degenerate."""
    rng = np.random.default_rng(seed + 1)
    a = rng.uniform(0, 10, (count, 2))
    b = np.clip(a + rng.normal(0.0, rng.choice([0.05, 0.5, 3.0]), (count, 2)), 0, 10)
    b[0] = a[0]  # a degenerate segment costs 0
    return a, b


def node_interpolated_costs(field: CrowdField, model: CostModel, a, b) -> np.ndarray:
    """The midpoint rule, at integrate_segments' pieces, of the per-metre cost made at the
    grid nodes with core.cost.model's optimal speed and interpolated bilinearly (numpy)."""
    rho, mux, muy = field.density, field.velocity_x, field.velocity_y
    mean_square = mux**2 + muy**2 + field.variance
    v = optimal_speed(rho, mean_square, model)
    nodes = np.stack([(rho * mean_square + model.time_weight) / v + rho * v, rho * mux,
                      rho * muy], axis=-1)
    ny, nx = field.shape
    dx, dy = field.spacing
    out = []
    for p, q in zip(a, b):
        delta = q - p
        length = float(np.hypot(*delta))
        pieces = max(int(np.ceil(np.hypot(delta[0] / (0.5 * dx), delta[1] / (0.5 * dy)))), 1)
        t = (np.arange(pieces) + 0.5) / pieces
        g = (p + t[:, None] * delta - (field.bounds.xmin, field.bounds.ymin)) / (dx, dy)
        gx, gy = np.clip(g[:, 0], 0, nx - 1), np.clip(g[:, 1], 0, ny - 1)
        col, row = np.minimum(gx.astype(int), nx - 2), np.minimum(gy.astype(int), ny - 2)
        tx, ty = (gx - col)[:, None], (gy - row)[:, None]
        value = (nodes[row, col] * (1 - tx) * (1 - ty) + nodes[row, col + 1] * tx * (1 - ty)
                 + nodes[row + 1, col] * (1 - tx) * ty + nodes[row + 1, col + 1] * tx * ty)
        per_metre = value[:, 0] - 2.0 * (value[:, 1:] @ delta) / length if length else 0.0
        out.append(float(np.sum(per_metre)) * length / pieces)
    return np.array(out)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), model=st.sampled_from(MODELS))
def test_compiled_segment_cost_is_the_midpoint_rule_of_the_node_costs(seed, model):
    f = random_field(seed)
    a, b = random_segments(seed)
    expected = node_interpolated_costs(f, model, a, b)
    assert kernel_costs(f, model, a, b) == pytest.approx(expected, rel=1e-10, abs=1e-12)
    with_length = kernel_costs(f, model, a, b, 1.0, 0.25)
    assert with_length == pytest.approx(expected + 0.25 * np.hypot(*(b - a).T), rel=1e-10,
                                        abs=1e-12)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), model=st.sampled_from(MODELS[:2]),
       flow=st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(0.0, 1.0)))
def test_compiled_segment_cost_equals_integrate_segments_over_a_uniform_flow(seed, model,
                                                                            flow):
    # Without a time weight and with mu, s2 uniform, the per-metre cost is linear in rho:
    # interpolating the node costs is then interpolating the field, and the rules agree.
    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(3, 30)), int(rng.integers(3, 30)))
    f = CrowdField.from_grids((0.0, 0.0, 10.0, 10.0), rng.uniform(0.0, 2.0, shape),
                              np.full(shape, flow[0]), np.full(shape, flow[1]),
                              np.full(shape, flow[2]))
    a, b = random_segments(seed)
    expected = integrate_segments(f, a, b, model).objective_forward
    assert kernel_costs(f, model, a, b) == pytest.approx(expected, rel=1e-10, abs=1e-12)


def smooth_field(nodes: int) -> CrowdField:
    """One smooth flow sampled on a nodes x nodes grid over [0, 10]^2."""
    x = np.linspace(0.0, 10.0, nodes)
    gx, gy = np.meshgrid(x, x)
    return CrowdField.from_grids((0.0, 0.0, 10.0, 10.0), 1.0 + 0.6 * np.sin(gx) * np.cos(gy),
                                 0.8 * np.cos(0.7 * gy), 0.5 * np.sin(0.6 * gx),
                                 0.3 + 0.2 * np.sin(gx + gy))


@pytest.mark.parametrize("model", MODELS)
def test_compiled_segment_cost_converges_to_integrate_segments_as_the_grid_refines(model):
    # The two rules differ by interpolation at the same samples: O(h^2) on a smooth field.
    a, b = random_segments(7, 200)
    errors = []
    for nodes in (21, 41, 81):
        f = smooth_field(nodes)
        exact = integrate_segments(f, a, b, model).objective_forward
        errors.append(np.abs(kernel_costs(f, model, a, b) - exact).sum() / exact.sum())
    assert errors[0] < 0.01
    assert errors[1] < errors[0] / 3 and errors[2] < errors[1] / 3


def test_cost_table_is_read_only_and_sized_by_the_grid():
    f = random_field(3)
    table = cost_table(f, CostModel())
    ny, nx = f.shape
    assert table.cells.shape == ((ny - 1) * (nx - 1), 4, 3) and not table.cells.flags.writeable
    assert (table.col0, table.row0, table.width) == (0, 0, nx - 1)
    assert table.nbytes == (ny - 1) * (nx - 1) * TABLE_CELL_BYTES


def random_window(field: CrowdField, rng: np.random.Generator) -> tuple[int, int, int, int]:
    """A random window of the grid's nodes: first column, first row, last column, last row."""
    ny, nx = field.shape
    col0, row0 = int(rng.integers(0, nx - 1)), int(rng.integers(0, ny - 1))
    return col0, row0, int(rng.integers(col0 + 1, nx)), int(rng.integers(row0 + 1, ny))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31), model=st.sampled_from(MODELS))
def test_a_table_window_holds_the_whole_tables_cells(seed, model):
    f = random_field(seed)
    ny, nx = f.shape
    col0, row0, col1, row1 = random_window(f, np.random.default_rng(seed))
    whole, part = cost_table(f, model), cost_table(f, model, (col0, row0, col1, row1))
    cells = whole.cells.reshape(ny - 1, nx - 1, 4, 3)[row0:row1, col0:col1]
    assert part.width == col1 - col0 and (part.col0, part.row0) == (col0, row0)
    assert np.array_equal(part.cells, cells.reshape(-1, 4, 3))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), model=st.sampled_from(MODELS))
def test_a_windowed_table_costs_segments_on_its_edges_as_the_whole_table(seed, model):
    # Samples on a window's edge (or a rounding outside it) read the cell inside.
    f = random_field(seed)
    ny, nx = f.shape
    rng = np.random.default_rng(seed)
    col0, row0, col1, row1 = random_window(f, rng)
    dx, dy = f.spacing
    x0, x1 = col0 * dx, col1 * dx
    y0, y1 = row0 * dy, row1 * dy
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    a = np.vstack([corners, rng.uniform((x0, y0), (x1, y1), (20, 2))])
    b = np.vstack([np.roll(corners, -1, axis=0), corners[rng.integers(0, 4, 20)]])
    none = np.zeros(0)
    costs = []
    for table in (cost_table(f, model), cost_table(f, model, (col0, row0, col1, row1))):
        par = refine_parameters(f, table, 1.0, 0.0, piece_scale=1.0)
        costs.append([_segment_cost(table.cells, nx, ny, par, *p, *q, none)
                      for p, q in zip(a, b)])
    assert costs[1] == pytest.approx(costs[0], rel=1e-12, abs=1e-12)


def test_a_window_outside_the_grid_is_refused():
    f = random_field(4)
    ny, nx = f.shape
    with pytest.raises(ValueError):
        cost_table(f, CostModel(), (0, 0, nx, ny - 1))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31), model=st.sampled_from(MODELS))
def test_refining_on_a_window_around_the_path_matches_the_whole_table(seed, model):
    # The window's cells are the whole table's, and its waypoints stay well inside it.
    obstacles = [shapely.box(3.0, 0.0, 3.4, 6.0), shapely.Point(6.5, 6.0).buffer(0.8)]
    f = random_field(seed, obstacles)
    free = FreeSpace(f)
    rng = np.random.default_rng(seed)
    path = random_free_path(free, rng, int(rng.integers(3, 12)))
    weighting = Weighting(Objective.SOCIAL, 1e-9)
    whole = quick_refine_scored(f, free, path, model, weighting, 0.3,
                                table=cost_table(f, model))
    windowed = quick_refine_scored(f, free, path, model, weighting, 0.3)
    assert whole[1].objective == pytest.approx(windowed[1].objective, rel=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), model=st.sampled_from(MODELS))
def test_compiled_gradient_matches_central_differences(seed, model):
    f = random_field(seed)
    grids, par = kernel_parameters(f, model, 1.0, 0.1)
    rng = np.random.default_rng(seed)
    ends = np.tile(rng.uniform(1, 9, 2), 2)
    ends[2:] = np.clip(ends[:2] + rng.normal(0.0, 0.7, 2), 0.5, 9.5)
    gradient = np.zeros(4)
    _segment_cost(*grids, par, *ends, gradient)
    h = 1e-7
    dx, dy = f.spacing
    for c in range(4):
        up, down = ends.copy(), ends.copy()
        up[c] += h
        down[c] -= h
        pieces = [np.ceil(np.hypot((e[2] - e[0]) / (0.5 * dx), (e[3] - e[1]) / (0.5 * dy)))
                  for e in (up, down)]
        assume(pieces[0] == pieces[1])  # the gradient holds piece counts fixed
        numeric = (_segment_cost(*grids, par, *up, np.zeros(0))
                   - _segment_cost(*grids, par, *down, np.zeros(0))) / (2 * h)
        assert gradient[c] == pytest.approx(numeric, rel=1e-4, abs=1e-6)


def random_free_path(free: FreeSpace, rng: np.random.Generator, count: int) -> np.ndarray:
    """A collision-free random walk of ``count`` waypoints from the left edge (rejection
    sampling of each next waypoint)."""
    points = [np.array([0.5, rng.uniform(0.5, 9.5)])]
    while len(points) < count:
        candidate = np.clip(points[-1] + rng.normal(0.0, 0.8, 2), 0.0, 10.0)
        if free.contains(candidate)[0] and free.segments_free(points[-1], candidate)[0]:
            points.append(candidate)
    return np.array(points)


def weight(field, model, weighting, path):
    c = integrate_segments(field, path[:-1], path[1:], model)
    return float(weighting.combine(c.objective_forward, c.length).sum())


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), model=st.sampled_from(MODELS),
       clearance=st.sampled_from([0.0, 0.15]),
       objective=st.sampled_from([Objective.SOCIAL, Objective.NAIVE]))
def test_quick_refine_never_costs_more_keeps_ends_and_stays_free(seed, model, clearance,
                                                                    objective):
    rng = np.random.default_rng(seed)
    obstacles = [shapely.box(3.0, 0.0, 3.4, 6.0), shapely.Point(6.5, 6.0).buffer(0.8),
                 shapely.box(8.0, 3.0, 9.0, 3.5)]
    f = random_field(seed, obstacles) if seed % 2 else vortex_field(obstacles=obstacles)
    free = FreeSpace(f, clearance)
    path = random_free_path(free, rng, int(rng.integers(3, 25)))
    weighting = Weighting(objective, 1e-9 if objective is Objective.SOCIAL else 0.0)
    out = quick_refine(f, free, path, model, weighting, max_segment=float(rng.uniform(0.1, 0.6)))
    assert np.array_equal(out[0], path[0]) and np.array_equal(out[-1], path[-1])
    assert free.contains(out).all()
    assert free.segments_free(out[:-1], out[1:]).all()
    if objective is Objective.NAIVE:
        assert path_cost(length_cost, out) <= path_cost(length_cost, path)
    else:
        assert weight(f, model, weighting, out) <= weight(f, model, weighting, path)


def test_quick_refine_straightens_a_zigzag_in_a_uniform_still_crowd():
    f = uniform_field((0, 0, 10, 10), 1.0, (0.0, 0.0), 1.0, shape=(11, 11))
    free = FreeSpace(f)
    zig = np.array([[1.0, 5.0], [2.0, 5.6], [3.0, 4.4], [4.0, 5.5], [5.0, 4.6], [9.0, 5.0]])
    model = CostModel()
    out = quick_refine(f, free, zig, model, Weighting(Objective.SOCIAL, 1e-9), max_segment=0.5)
    straight = 8.0 * 2.0 * 1.0  # 2 rho sqrt(s2) per metre, 8 m
    assert path_cost(social_cost(f, model), out) == pytest.approx(straight, rel=2e-3)
    assert np.abs(out[:, 1] - 5.0).max() < 0.25  # was 0.6; the cost is flat near the line


def test_quick_refine_pulls_the_shortest_path_taut_around_a_corner():
    wall = shapely.box(4.0, 0.0, 5.0, 6.0)
    f = vortex_field(obstacles=[wall])
    free = FreeSpace(f, clearance=0.2)
    path = np.array([[2.0, 2.0], [3.0, 5.0], [3.7, 6.3], [4.5, 6.6], [5.3, 6.3], [8.0, 2.0]])
    assert free.segments_free(path[:-1], path[1:]).all()
    out = quick_refine(f, free, path, CostModel(), Weighting(Objective.NAIVE, 0.0), 0.3)
    assert free.segments_free(out[:-1], out[1:]).all()
    corner_a, corner_b = np.array([3.8, 6.2]), np.array([5.2, 6.2])
    shortest = (np.hypot(*(corner_a - path[0])) + np.hypot(*(corner_b - corner_a))
                + np.hypot(*(path[-1] - corner_b)))
    assert path_cost(length_cost, out) < shortest * 1.01


def test_quick_refine_lowers_the_exact_objective_around_a_wall():
    wall = shapely.box(4.0, 0.0, 5.0, 6.0)
    f = vortex_field(obstacles=[wall])
    free = FreeSpace(f)
    path = np.array([[2.0, 2.0], [3.7, 6.3], [5.3, 6.3], [8.0, 2.0]])
    model = CostModel()
    out = quick_refine(f, free, path, model, Weighting(Objective.SOCIAL, 1e-9), 0.3)
    assert free.segments_free(out[:-1], out[1:]).all()
    assert evaluate_path(f, out, model)[1].objective < evaluate_path(f, path, model)[1].objective


def test_quick_refine_returns_a_two_point_path_unchanged():
    f = vortex_field()
    path = np.array([[1.0, 1.0], [9.0, 9.0]])
    out = quick_refine(f, FreeSpace(f), path, CostModel(), Weighting(Objective.SOCIAL, 0.0), 0.3)
    assert np.array_equal(out, path)
