"""Invasiveness, optimal speed and segment integration: closed forms and laws."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from core import CostModel, InvalidParameterError, integrate_segments, optimal_speed
from core.cost.model import invasiveness_rate, piece_counts, segment_figures
from core.field.crowd import uniform_field
from tests.core.conftest import blob_field, vortex_field

speeds = st.floats(0.0, 3.0)


def brute_force_speed(rho, mu, s2, lam, vmin, vmax, u):
    """Minimise the per-metre cost (I + lambda) / v over a fine grid of speeds."""
    v = np.linspace(vmin, vmax, 200_001)
    rate = rho * (np.sum((np.asarray(mu)[None] - v[:, None] * np.asarray(u)[None]) ** 2, axis=1)
                  + s2)
    cost = (rate + lam) / v
    best = np.argmin(cost)
    return v[best], cost[best]


@settings(max_examples=60, deadline=None)
@given(rho=st.floats(0.01, 3.0), mx=speeds, my=speeds, s2=st.floats(0.0, 2.0),
       lam=st.floats(0.0, 2.0), vmin=st.floats(0.05, 0.5), span=st.floats(0.1, 3.0),
       angle=st.floats(0, 2 * math.pi))
def test_optimal_speed_and_cost_match_brute_force(rho, mx, my, s2, lam, vmin, span, angle):
    vmax = vmin + span
    model = CostModel(min_speed=vmin, max_speed=vmax, time_weight=lam)
    u = (math.cos(angle), math.sin(angle))
    v = optimal_speed(np.array([rho]), np.array([mx * mx + my * my + s2]), model)[0]
    v_bf, cost_bf = brute_force_speed(rho, (mx, my), s2, lam, vmin, vmax, u)
    assert v == pytest.approx(v_bf, abs=2 * span / 200_000 + 1e-9) or \
        abs(((rho * ((mx - v * u[0]) ** 2 + (my - v * u[1]) ** 2 + s2) + lam) / v) - cost_bf) \
        <= 1e-9 * max(cost_bf, 1)
    # The segment integral on a uniform field is exactly that per-metre cost times length.
    f = uniform_field((0, 0, 10, 10), rho, (mx, my), s2)
    seg = integrate_segments(f, np.array([[2.0, 2.0]]), np.array([[2 + 3 * u[0], 2 + 3 * u[1]]]),
                             model)
    assert seg.objective_forward[0] == pytest.approx(3 * cost_bf, rel=1e-6, abs=1e-9)


def test_unbounded_speed_gives_the_papers_closed_form():
    rho, mu, s2 = 1.3, np.array([0.6, -0.8]), 0.25
    f = uniform_field((0, 0, 10, 10), rho, tuple(mu), s2)
    a, b = np.array([[1.0, 1.0]]), np.array([[4.0, 5.0]])
    u = (b - a)[0] / 5.0
    seg = integrate_segments(f, a, b, CostModel(min_speed=1e-3))
    v_star = math.sqrt(1.0 + s2)
    assert seg.invasiveness_forward[0] == pytest.approx(5 * 2 * rho * (v_star - mu @ u))
    assert seg.invasiveness_backward[0] == pytest.approx(5 * 2 * rho * (v_star + mu @ u))
    assert seg.duration[0] == pytest.approx(5 / v_star)
    assert seg.objective_forward[0] == seg.invasiveness_forward[0]


def test_clamping_to_speed_limits():
    model = CostModel(min_speed=0.5, max_speed=0.8)
    rho = np.array([1.0, 1.0, 1.0])
    assert optimal_speed(rho, np.array([0.01, 0.49, 4.0]), model).tolist() == [0.5, 0.7, 0.8]


def test_time_weight_raises_speed_and_empty_crowd_goes_at_max_speed():
    model = CostModel(max_speed=2.0, time_weight=1.0)
    v = optimal_speed(np.array([1.0, 0.0]), np.array([0.25, 0.25]), model)
    assert v[0] == pytest.approx(math.sqrt(1.25))
    assert v[1] == 2.0


@pytest.mark.parametrize("kwargs, parameter", [
    ({"min_speed": 0.0}, "min_speed"),
    ({"min_speed": 1.0, "max_speed": 0.5}, "max_speed"),
    ({"time_weight": -1.0}, "time_weight"),
    ({"time_weight": 1.0}, "max_speed"),
    ({"max_speed": math.inf}, "max_speed"),
])
def test_invalid_cost_models(kwargs, parameter):
    with pytest.raises(InvalidParameterError) as info:
        CostModel(**kwargs)
    assert info.value.parameter == parameter


def test_invasiveness_rate():
    i = invasiveness_rate(np.array([2.0]), np.array([[1.0, 0.0]]), np.array([0.5]),
                          np.array([[0.0, 1.0]]))
    assert i[0] == pytest.approx(2.0 * (2.0 + 0.5))


def random_segments(rng, count, low=0.5, high=9.5, max_length=1.0):
    a = rng.uniform(low, high, size=(count, 2))
    angle = rng.uniform(0, 2 * np.pi, count)
    length = rng.uniform(0.0, max_length, count)
    b = np.clip(a + length[:, None] * np.column_stack([np.cos(angle), np.sin(angle)]), 0, 10)
    return a, b


@pytest.mark.parametrize("make", [vortex_field, blob_field])
def test_integration_error_against_a_very_fine_integration_is_below_0_1_percent(make):
    f = make(shape=(101, 101))
    rng = np.random.default_rng(1)
    a, b = random_segments(rng, 2000, max_length=2.0)
    model = CostModel()
    coarse = integrate_segments(f, a, b, model)
    fine = integrate_segments(f, a, b, model, step=0.5 * min(f.spacing) / 200)
    for name in ("invasiveness_forward", "invasiveness_backward", "duration"):
        c, r = getattr(coarse, name), getattr(fine, name)
        scale = np.maximum(r, 1e-9)
        assert np.max(np.abs(c - r) / scale) < 1e-3, name


def test_rough_grids_converge_as_the_step_shrinks():
    rng = np.random.default_rng(2)
    shape = (30, 30)
    from core import CrowdField
    f = CrowdField.from_grids((0, 0, 10, 10), rng.random(shape), rng.normal(size=shape),
                              rng.normal(size=shape), rng.random(shape))
    a, b = random_segments(rng, 300)
    ref = integrate_segments(f, a, b, CostModel(), step=1e-4).invasiveness_forward
    errors = [np.abs(integrate_segments(f, a, b, CostModel(), step=h).invasiveness_forward
                     - ref).sum() for h in (0.2, 0.1, 0.05, 0.025)]
    assert all(e2 < e1 for e1, e2 in zip(errors, errors[1:]))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), lam=st.floats(0.0, 3.0))
def test_segment_laws(seed, lam):
    """Costs finite and >= 0; reversing swaps the two directions; splitting adds up."""
    rng = np.random.default_rng(seed)
    f = vortex_field()
    model = CostModel(max_speed=2.0, time_weight=lam)
    a, b = random_segments(rng, 50)
    fwd = integrate_segments(f, a, b, model)
    bwd = integrate_segments(f, b, a, model)
    for arr in fwd:
        assert np.all(np.isfinite(arr)) and np.all(arr >= 0)
    np.testing.assert_allclose(fwd.objective_forward, bwd.objective_backward, rtol=1e-9)
    np.testing.assert_allclose(fwd.invasiveness_backward, bwd.invasiveness_forward, rtol=1e-9)
    m = 0.5 * (a + b)
    halves = [integrate_segments(f, a, m, model, step=0.01),
              integrate_segments(f, m, b, model, step=0.01)]
    whole = integrate_segments(f, a, b, model, step=0.01)
    np.testing.assert_allclose(halves[0].objective_forward + halves[1].objective_forward,
                               whole.objective_forward, rtol=2e-3, atol=1e-9)


def test_still_crowd_costs_the_same_both_ways_and_moving_crowd_does_not():
    still = blob_field()
    a, b = np.array([[1.0, 1.0]]), np.array([[8.0, 3.0]])
    s = integrate_segments(still, a, b, CostModel())
    assert s.objective_forward[0] == pytest.approx(s.objective_backward[0], rel=1e-12)
    m = integrate_segments(vortex_field(), a, b, CostModel())
    assert abs(m.objective_forward[0] - m.objective_backward[0]) > 0.1 * m.objective_forward[0]


def test_degenerate_segment_costs_zero():
    f = vortex_field()
    p = np.array([[3.0, 3.0]])
    seg = integrate_segments(f, p, p, CostModel())
    assert all(float(x[0]) == 0.0 for x in seg)


@given(seed=st.integers(0, 10_000), lam=st.sampled_from([0.0, 0.7]))
@settings(max_examples=30, deadline=None)
def test_one_segments_figures_are_its_batch_figures(seed, lam):
    f = vortex_field()
    model = CostModel(time_weight=lam, max_speed=1.5 if lam else None)
    a, b = random_segments(np.random.default_rng(seed), 20, max_length=3.0)
    batch = integrate_segments(f, a, b, model)
    for k in range(len(a)):
        assert segment_figures(f, a[k], b[k], model) == (
            batch.objective_forward[k], batch.invasiveness_forward[k], batch.duration[k],
            batch.length[k])


def test_batching_does_not_change_a_segments_cost():
    f = vortex_field()
    rng = np.random.default_rng(5)
    a, b = random_segments(rng, 40000, max_length=0.5)  # large: the grouped path
    big = integrate_segments(f, a, b, CostModel()).objective_forward
    small = integrate_segments(f, a[:100], b[:100], CostModel()).objective_forward  # ragged
    np.testing.assert_allclose(big[:100], small, rtol=1e-12)


def test_rough_fields_stay_within_the_documented_summed_error():
    # core.cost.model.piece_counts documents about 1-2 % summed over many segments on rough fields.
    rng = np.random.default_rng(0)
    shape = (30, 30)
    from core import CrowdField
    f = CrowdField.from_grids((0, 0, 10, 10), rng.random(shape), rng.normal(size=shape),
                              rng.normal(size=shape), rng.random(shape))
    a, b = random_segments(rng, 2000, max_length=3.0)
    coarse = integrate_segments(f, a, b, CostModel())
    fine = integrate_segments(f, a, b, CostModel(), step=0.5 * min(f.spacing) / 200)
    for name in ("invasiveness_forward", "invasiveness_backward", "duration"):
        c, r = getattr(coarse, name), getattr(fine, name)
        assert np.abs(c - r).sum() / r.sum() < 0.03, name


def numpy_midpoint_rule(f, a, b, model, step=None):
    """The midpoint rule in plain numpy, one sample per piece: interpolate_grid, then
    point_rates (the code path of profiles), summed per segment."""
    from core.cost.model import point_rates

    delta = b - a
    length = np.hypot(delta[:, 0], delta[:, 1])
    pieces = piece_counts(f, delta, step)
    segment = np.repeat(np.arange(len(a)), pieces)
    first = np.cumsum(pieces) - pieces
    t = (np.arange(len(segment)) - first[segment] + 0.5) / pieces[segment]
    xy = a[segment] + delta[segment] * t[:, None]
    (xmin, ymin, _, _), (dx, dy) = f.bounds, f.spacing
    rates = point_rates(f.interpolate_grid((xy[:, 0] - xmin) / dx, (xy[:, 1] - ymin) / dy),
                        model)
    sums = [np.add.reduceat(term, first) * length / pieces
            for term in (rates.base, rates.pace, rates.flux_x, rates.flux_y)]
    along = (sums[2] * delta[:, 0] + sums[3] * delta[:, 1]) / length
    return sums[1], np.maximum(sums[0] - 2 * along, 0), np.maximum(sums[0] + 2 * along, 0)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), lam=st.sampled_from([0.0, 0.7]),
       step=st.sampled_from([None, 0.013]), max_length=st.sampled_from([0.5, 12.0]))
def test_the_compiled_integral_is_the_numpy_midpoint_rule(seed, lam, step, max_length):
    """Long segments (hundreds of pieces) and short ones, with and without a time weight:
    the compiled loop does the same arithmetic as interpolate_grid and point_rates."""
    f = vortex_field()
    model = CostModel(max_speed=1.5 if lam else None, time_weight=lam)
    a, b = random_segments(np.random.default_rng(seed), 300, max_length=max_length)
    seg = integrate_segments(f, a, b, model, step=step)
    duration, forward, backward = numpy_midpoint_rule(f, a, b, model, step)
    np.testing.assert_allclose(seg.duration, duration, rtol=1e-12)
    np.testing.assert_allclose(seg.invasiveness_forward, forward, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(seg.invasiveness_backward, backward, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(seg.objective_forward, forward + lam * duration, rtol=1e-12)


def test_pieces_follow_each_axis_so_thin_cells_do_not_explode_the_work():
    # 1,000 km by 1 mm with a 2 x 2 grid: a piece of half the finer spacing would cut the
    # long side into 2e12 pieces; half a cell along each axis needs 2 (and 4 diagonally).
    from core import CrowdField
    ones = np.ones((2, 2))
    f = CrowdField.from_grids((0, 0, 1e6, 1e-3), ones, ones, 0 * ones, ones)
    delta = np.array([[1e6, 0.0], [0.0, 1e-3], [1e6, 1e-3]])
    np.testing.assert_array_equal(piece_counts(f, delta), [2, 2, 3])
    costs = integrate_segments(f, np.zeros((1, 2)), np.array([[1e6, 0.0]]), CostModel())
    v = math.sqrt(2.0)
    assert costs.invasiveness_forward[0] == pytest.approx(1e6 * 2 * (v - 1.0), rel=1e-9)


# -- one arithmetic: the array form and the compiled form of the cost per metre agree exactly
@settings(max_examples=200, deadline=None)
# A subnormal density makes lambda / rho overflow to inf: the limit, max_speed, in both forms.
@example(5e-324, 0.0, 0.0, 0.0, 0.0, (0.2, 1.2, 0.3))
@given(st.floats(0.0, 8.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(0.0, 2.0),
       st.floats(-math.pi, math.pi), st.sampled_from([(0.05, None, 0.0), (0.1, 1.5, 0.0),
                                                      (0.2, 1.2, 0.3)]))
def test_the_compiled_cost_per_metre_is_the_array_forms_bit_for_bit(rho, mx, my, s2, heading,
                                                                     options):
    """Every kernel that costs a path goes through speed_and_base and per_metre_along; the
    array form (point_rates, used by the exact checks) must give the same bits, and the
    rate must be rho (||mu - v u||^2 + s2) at the optimal speed v."""
    from core.cost.model import per_metre_along, point_rates, speed_and_base

    min_speed, max_speed, time_weight = options
    model = CostModel(min_speed=min_speed, max_speed=max_speed, time_weight=time_weight)
    ux, uy = math.cos(heading), math.sin(heading)
    rates = point_rates(np.array([[rho], [mx], [my], [s2]]), model)
    speed, base = speed_and_base(rho, mx, my, s2, model.min_speed, model.speed_cap,
                                 model.time_weight)
    assert speed == rates.speed[0] and base == rates.base[0]
    rate = max(speed * per_metre_along(base, rho, mx, my, ux, uy), 0.0)
    assert rate == rates.rate_along(np.array([ux]), np.array([uy]))[0]
    direct = rho * ((mx - speed * ux) ** 2 + (my - speed * uy) ** 2 + s2)
    assert rate == pytest.approx(direct, rel=1e-9, abs=1e-9)
