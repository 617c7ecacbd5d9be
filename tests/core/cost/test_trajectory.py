"""Path profiles: totals are the integrals of the profile; closed forms on uniform fields."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from core import CostModel, evaluate_path, integrate_segments
from core.cost.model import point_rates
from core.cost.trajectory import _nearest_samples, path_totals, sampled_path_profile
from core.errors import InvalidParameterError
from core.field.crowd import uniform_field
from tests.core.conftest import vortex_field


def test_uniform_straight_line_matches_the_closed_form():
    rho, mu, s2 = 0.8, np.array([1.0, 0.0]), 0.25
    f = uniform_field((0, 0, 10, 10), rho, tuple(mu), s2)
    path = np.array([[1.0, 1.0], [7.0, 9.0]])
    profile, totals = evaluate_path(f, path, CostModel())
    u = np.array([0.6, 0.8])
    v = math.sqrt(1.25)
    assert totals.length == pytest.approx(10.0)
    assert totals.duration == pytest.approx(10.0 / v)
    assert totals.invasiveness == pytest.approx(10.0 * 2 * rho * (v - mu @ u))
    assert np.allclose(profile.speed, v)


def test_totals_are_the_integrals_of_the_profile():
    f = vortex_field()
    path = np.array([[1.0, 1.0], [4.0, 2.0], [6.0, 7.0], [9.0, 9.0]])
    model = CostModel(max_speed=1.5, time_weight=0.3)
    p, totals = evaluate_path(f, path, model)
    assert totals.invasiveness == p.invasiveness[-1]
    # The cumulative arrays integrate the reported rates (up to the quadrature error).
    assert totals.invasiveness == pytest.approx(np.trapezoid(p.invasiveness_rate, p.t), rel=1e-3)
    assert totals.duration == p.t[-1]
    assert totals.objective == pytest.approx(totals.invasiveness + 0.3 * totals.duration)
    assert totals.length == pytest.approx(np.hypot(*np.diff(path, axis=0).T).sum())
    np.testing.assert_allclose(np.trapezoid(1 / p.speed, p.s), p.t[-1], rtol=1e-3)
    assert np.all(np.diff(p.s) >= 0) and np.all(np.diff(p.t) >= 0)
    assert np.all(np.diff(p.invasiveness) >= 0)
    # Ends exactly at the start and goal.
    assert (p.x[0], p.y[0]) == (1.0, 1.0) and (p.x[-1], p.y[-1]) == (9.0, 9.0)
    # ... and is exactly the midpoint integration used for roadmap arcs.
    seg = integrate_segments(f, path[:-1], path[1:], model)
    assert totals.objective == pytest.approx(seg.objective_forward.sum(), rel=1e-12)
    assert totals.duration == pytest.approx(seg.duration.sum(), rel=1e-12)


def test_coarse_flowing_field_plan_totals_match_arc_integrals():
    """On a 1 m grid in a vortex the profile still agrees with the arc costs exactly."""
    f = vortex_field(shape=(11, 11))
    path = np.array([[1.0, 1.0], [3.0, 6.5], [8.0, 8.5], [9.0, 2.0]])
    _, totals = evaluate_path(f, path, CostModel())
    seg = integrate_segments(f, path[:-1], path[1:], CostModel())
    assert totals.invasiveness == pytest.approx(seg.invasiveness_forward.sum(), rel=1e-12)


def test_a_point_path_is_all_zero():
    f = vortex_field()
    p, totals = evaluate_path(f, np.array([[2.0, 2.0], [2.0, 2.0]]), CostModel())
    assert totals.length == totals.duration == totals.invasiveness == 0.0
    assert len(p.s) == 1


@given(seed=st.integers(0, 10_000),
       limits=st.sampled_from([(None, 0.0), (0.8, 0.0), (1.5, 0.4)]))
@settings(max_examples=30, deadline=None)
def test_every_sample_is_the_field_evaluated_where_it_lies(seed, limits):
    """Each sample's position, speed and rate are the (numpy) field and cost model at that
    point, and each step accrues its piece's midpoint figures."""
    f = vortex_field()
    cap, lam = limits
    model = CostModel(max_speed=cap, time_weight=lam)
    rng = np.random.default_rng(seed)
    path = rng.uniform(0.2, 9.8, (int(rng.integers(2, 6)), 2))
    p, _ = evaluate_path(f, path, model)
    xmin, ymin, _, _ = f.bounds
    dx, dy = f.spacing

    def rates_at(x, y, ux, uy):
        r = point_rates(f.interpolate_grid((x - xmin) / dx, (y - ymin) / dy), model)
        return r.speed, r.rate_along(ux, uy)

    # The heading of each sample: from its segment (a waypoint's second sample starts
    # the next one, and consecutive samples at equal s share a waypoint).
    ds = np.diff(p.s)
    moving = ds > 0
    hx = np.diff(p.x)[moving] / ds[moving]
    hy = np.diff(p.y)[moving] / ds[moving]
    speed, rate = rates_at(p.x[1:][moving], p.y[1:][moving], hx, hy)
    np.testing.assert_allclose(p.speed[1:][moving], speed, rtol=1e-12)
    np.testing.assert_allclose(p.invasiveness_rate[1:][moving], rate, rtol=1e-9, atol=1e-12)
    mid_speed, mid_rate = rates_at((p.x[:-1] + p.x[1:])[moving] / 2,
                                   (p.y[:-1] + p.y[1:])[moving] / 2, hx, hy)
    np.testing.assert_allclose(np.diff(p.t)[moving], ds[moving] / mid_speed, rtol=1e-9)
    np.testing.assert_allclose(np.diff(p.invasiveness)[moving],
                               ds[moving] / mid_speed * mid_rate, rtol=1e-7, atol=1e-12)
    # Nothing accrues at a waypoint.
    assert np.all(np.diff(p.t)[~moving] == 0) and np.all(np.diff(p.invasiveness)[~moving] == 0)


@given(points=st.integers(2, 400), spacing=st.one_of(st.none(), st.floats(0.001, 20.0)),
       seed=st.integers(0, 1000))
@settings(max_examples=40, deadline=None)
def test_a_sampled_profile_is_a_subset_that_keeps_the_ends_and_the_bound(points, spacing,
                                                                         seed):
    f = vortex_field()
    rng = np.random.default_rng(seed)
    path = rng.uniform(0.5, 9.5, (int(rng.integers(2, 8)), 2))
    dense, totals = evaluate_path(f, path, CostModel())
    coarse = dense.sampled(points, spacing)
    assert 2 <= len(coarse.s) <= max(points, 2) or len(dense.s) < 2
    assert len(coarse.s) <= len(dense.s)
    # Every kept sample is a dense one, with the exact integrals up to it.
    names = ("s", "t", "x", "y", "speed", "invasiveness_rate", "invasiveness")
    rows = {tuple(r) for r in np.column_stack([getattr(dense, n) for n in names])}
    assert all(tuple(r) in rows
               for r in np.column_stack([getattr(coarse, n) for n in names]))
    assert coarse.invasiveness[-1] == totals.invasiveness and coarse.t[-1] == totals.duration
    assert (coarse.x[0], coarse.y[0]) == (path[0, 0], path[0, 1])
    gaps = np.diff(coarse.s)
    if spacing is not None and totals.length / spacing <= points - 1:
        # About ``spacing`` apart: within one integration piece of it.
        piece = np.diff(dense.s).max()
        assert np.all(gaps[:-1] <= spacing + 2 * piece + 1e-12)


def _nearest_by_searchsorted(s: np.ndarray, points: int, spacing: float | None) -> np.ndarray:
    """The selection rule of Profile.sampled written with numpy: the sample nearest each
    wanted arc length (ties to the earlier one), the ends always, no repeats."""
    length = float(s[-1])
    if spacing is not None and length / spacing <= points - 1:
        wanted = np.append(np.arange(0.0, length, spacing), length)
    else:
        wanted = np.linspace(0.0, length, points)
    right = np.clip(np.searchsorted(s, wanted), 1, len(s) - 1)
    nearer_left = (wanted - s[right - 1]) <= (s[right] - wanted)
    return np.unique(np.concatenate([[0], right - nearer_left, [len(s) - 1]]))


@given(gaps=st.lists(st.sampled_from([0.0, 0.01, 0.05, 0.1, 0.37, 1.0]), min_size=2,
                     max_size=300),
       points=st.integers(2, 400), spacing=st.one_of(st.none(), st.floats(0.001, 20.0)))
@example(gaps=[0.5, 1.0, 0.5], points=3, spacing=None)  # 1.0 is as near 0.5 as 1.5
@example(gaps=[0.25, 0.5, 0.0, 0.25], points=5, spacing=0.5)
@settings(max_examples=200, deadline=None)
def test_the_compiled_selection_is_the_nearest_sample_rule(gaps, points, spacing):
    # Repeated arc lengths (a waypoint's two samples) and exact ties included.
    s = np.concatenate([[0.0], np.cumsum(gaps)])
    if s[-1] <= 0:
        return
    assert np.array_equal(_nearest_samples(s, points, 0.0 if spacing is None else spacing),
                          _nearest_by_searchsorted(s, points, spacing))


@given(points=st.integers(2, 400), spacing=st.one_of(st.none(), st.floats(0.001, 20.0)),
       seed=st.integers(0, 1000), repeat=st.booleans(),
       model=st.sampled_from([CostModel(), CostModel(max_speed=1.2, time_weight=0.7)]))
@settings(max_examples=60, deadline=None)
def test_a_profile_sampled_on_the_way_is_the_dense_one_sampled(points, spacing, seed, repeat,
                                                               model):
    """Integrating straight to the kept samples gives the dense profile's samples, bit for
    bit, paths with a repeated waypoint (a zero-length segment) and one point included."""
    f = vortex_field()
    rng = np.random.default_rng(seed)
    path = rng.uniform(0.5, 9.5, (int(rng.integers(1, 8)), 2))
    if repeat:
        path = np.insert(path, 0, path[0], axis=0)
    expected = evaluate_path(f, path, model)[0].sampled(points, spacing)
    got = sampled_path_profile(f, path, model, points, spacing)
    for name in ("s", "t", "x", "y", "speed", "invasiveness_rate", "invasiveness"):
        assert np.array_equal(getattr(got, name), getattr(expected, name)), name


def test_sampling_asks_for_the_first_and_last_points():
    profile, _ = evaluate_path(vortex_field(), np.array([[1.0, 1.0], [9.0, 9.0]]), CostModel())
    with pytest.raises(InvalidParameterError) as info:
        profile.sampled(1)
    assert info.value.parameter == "profile.max_points"
    with pytest.raises(InvalidParameterError) as info:
        sampled_path_profile(vortex_field(), np.array([[1.0, 1.0], [9.0, 9.0]]), CostModel(), 1)
    assert info.value.parameter == "profile.max_points"


@given(seed=st.integers(0, 10_000), model=st.sampled_from(
    [CostModel(), CostModel(max_speed=1.2, time_weight=0.7), CostModel(min_speed=0.3)]))
@settings(max_examples=40, deadline=None)
def test_path_totals_are_the_totals_of_the_profile(seed, model):
    rng = np.random.default_rng(seed)
    path = rng.uniform(0.5, 9.5, (int(rng.integers(2, 9)), 2))
    _, totals = evaluate_path(vortex_field(), path, model)
    quick = path_totals(vortex_field(), path, model)
    for name in ("invasiveness", "objective", "length", "duration"):
        assert getattr(quick, name) == pytest.approx(getattr(totals, name), rel=1e-12), name
