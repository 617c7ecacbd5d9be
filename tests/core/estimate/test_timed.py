"""Fields over time from tracks: stationary flows give the static field in every slice,
flows that change are followed, bad slices are named, sparse windows fall back."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import InvalidParameterError, LimitExceededError
from core.estimate.timed import estimate_over_time
from core.estimate.tracks import Tracks, estimate_field, make_tracks
from tests.core.estimate.test_tracks import simulate

BOX = (0.0, 0.0, 12.0, 10.0)


def shifted(tracks: Tracks, dt: float, prefix: str) -> tuple[list, np.ndarray, np.ndarray,
                                                              np.ndarray]:
    ids = [f"{prefix}{tracks.ids[k]}" for k in tracks.track]
    return ids, tracks.t + dt, tracks.x, tracks.y


def joined(*parts) -> Tracks:
    ids, t, x, y = [], [], [], []
    for p in parts:
        ids += p[0]
        t.append(p[1])
        x.append(p[2])
        y.append(p[3])
    return make_tracks(ids, np.concatenate(t), np.concatenate(x), np.concatenate(y))


def swapping_lanes(seconds: float = 200.0, seed: int = 0) -> Tracks:
    """Lanes y in [1, 4] and [6, 9]: +x / -x for the first ``seconds``, then swapped."""
    first = simulate([(1.0, 4.0, 1.0), (6.0, 9.0, -1.0)], present=8, seconds=seconds,
                     noise=0.1, seed=seed)
    second = simulate([(1.0, 4.0, -1.0), (6.0, 9.0, 1.0)], present=8, seconds=seconds,
                      noise=0.1, seed=seed + 1)
    return joined(shifted(first, 0.0, "a"), shifted(second, seconds, "b"))


def test_stationary_tracks_give_the_static_field_in_every_slice():
    tracks = simulate([(0.0, 10.0, 1.0)], present=20, seconds=400.0, noise=0.3)
    static = estimate_field(tracks, cell_size=0.5, bounds=BOX, bandwidth=1.0)
    est = estimate_over_time(tracks, slice=100.0, cell_size=0.5, bounds=BOX, bandwidth=1.0)
    assert len(est.slices) == 4 and est.fallback == []
    np.testing.assert_allclose(np.diff(est.times), 100.0)
    assert est.times[0] == pytest.approx(static.observed[0, 0] + 50.0)
    points = np.array([[x, y] for x in (3, 6, 9) for y in (3, 5, 7)], dtype=float)
    s = static.field.sample(points)
    for f in est.slices:
        assert f.bounds == static.field.bounds and f.shape == static.field.shape
        e = f.sample(points)
        np.testing.assert_allclose(e.density, s.density, rtol=0.2)
        np.testing.assert_allclose(e.velocity, s.velocity, atol=0.1)
        np.testing.assert_allclose(e.variance, s.variance, rtol=0.3)
    # The slices' density, averaged over time, is the static density (same presence).
    mean_density = np.mean([f.density for f in est.slices], axis=0)
    np.testing.assert_allclose(mean_density, static.field.density, rtol=0.02, atol=1e-3)


def test_lanes_that_swap_direction_are_recovered_in_each_half():
    tracks = swapping_lanes()
    est = estimate_over_time(tracks, slice=50.0, cell_size=0.5, bounds=BOX)
    assert len(est.slices) == 8
    assert est.bandwidth in est.cv_scores
    points = np.array([[6.0, 2.5], [6.0, 7.5]])
    for t, f in zip(est.times, est.slices):
        v = f.sample(points).velocity[:, 0]
        sign = 1.0 if t < 200.0 else -1.0
        assert v[0] == pytest.approx(sign * 1.0, abs=0.2), t
        assert v[1] == pytest.approx(-sign * 1.0, abs=0.2), t
    # The static field of the same tracks averages the two halves away.
    assert np.all(np.abs(est.static.field.sample(points).velocity[:, 0]) < 0.3)


def test_the_time_model_is_cross_validated_not_the_static_bandwidth_reused():
    tracks = swapping_lanes()
    est = estimate_over_time(tracks, slice=50.0, cell_size=0.5, bounds=BOX)
    # Its held-out log-likelihood beats the static field's on the same folds' criterion.
    assert max(est.cv_scores.values()) > max(est.static.cv_scores.values())


def test_period_wraps_times_and_pools_the_same_phase():
    day = 400.0
    base = simulate([(1.0, 4.0, 1.0)], present=8, seconds=200.0, noise=0.1, seed=3)
    late = simulate([(1.0, 4.0, -1.0)], present=8, seconds=200.0, noise=0.1, seed=4)
    # Two "days": +x in the first half of each, -x in the second half.
    tracks = joined(shifted(base, 0.0, "d0a"), shifted(late, 200.0, "d0b"),
                    shifted(base, day, "d1a"), shifted(late, day + 200.0, "d1b"))
    est = estimate_over_time(tracks, slice=100.0, period=day, cell_size=0.5, bounds=BOX,
                             bandwidth=1.0)
    np.testing.assert_allclose(est.times, [50.0, 150.0, 250.0, 350.0])
    assert est.period == day and est.slice == 100.0
    assert all(i.tracks > 8 for i in est.info)  # both days in every window
    v = [f.sample(np.array([[6.0, 2.5]])).velocity[0, 0] for f in est.slices]
    np.testing.assert_allclose(v, [1, 1, -1, -1], atol=0.2)
    # A slice that does not divide the period is adjusted to one that does.
    odd = estimate_over_time(tracks, slice=130.0, period=day, cell_size=0.5, bounds=BOX,
                             bandwidth=1.0)
    assert len(odd.slices) == 3 and odd.slice == pytest.approx(day / 3)


def test_a_window_without_data_falls_back_to_the_static_field():
    # Two sessions 1000 s apart, 100 s each: the windows in between saw nothing.
    a = simulate([(1.0, 4.0, 1.0)], present=8, seconds=100.0, noise=0.1, seed=5)
    b = simulate([(1.0, 4.0, -1.0)], present=8, seconds=100.0, noise=0.1, seed=6)
    tracks = joined(shifted(a, 0.0, "a"), shifted(b, 1100.0, "b"))
    est = estimate_over_time(tracks, slice=100.0, cell_size=0.5, bounds=BOX, bandwidth=1.0)
    assert len(est.slices) == 12
    assert est.fallback == list(range(1, 11))
    for k in est.fallback:
        assert est.info[k].fallback == "all" and est.info[k].duration == 0.0
        assert est.slices[k] is est.static.field
    v = [f.sample(np.array([[6.0, 2.5]])).velocity[0, 0] for f in est.slices]
    assert v[0] == pytest.approx(1.0, abs=0.2) and v[-1] == pytest.approx(-1.0, abs=0.2)


def test_a_window_with_too_few_tracks_keeps_the_static_velocity():
    a = simulate([(1.0, 4.0, 1.0)], present=8, seconds=100.0, noise=0.1, seed=7)
    lone = make_tracks(["lone"] * 20, 200.0 + np.arange(20) * 4.0, 1.0 + np.arange(20) * 0.5,
                       np.full(20, 2.5))
    tracks = joined(shifted(a, 0.0, "a"), (["lone"] * 20, lone.t, lone.x, lone.y))
    est = estimate_over_time(tracks, slice=100.0, cell_size=0.5, bounds=BOX, bandwidth=1.0,
                             observed=[[0.0, 300.0]], min_tracks=2)
    assert [i.fallback for i in est.info] == [None, "velocity", "velocity"]
    assert est.info[0].tracks > 2 and est.info[1].tracks == 0 and est.info[2].tracks == 1
    for k in (1, 2):
        np.testing.assert_array_equal(est.slices[k].velocity_x, est.static.field.velocity_x)
        np.testing.assert_array_equal(est.slices[k].variance, est.static.field.variance)
    assert est.slices[1].density.max() == 0.0  # observed, and nobody there
    assert est.slices[2].density.max() > 0  # its own density (someone was there)


@pytest.mark.parametrize("bad", [0.0, -5.0, float("nan"), float("inf"), True, "60"])
def test_bad_slice_is_named(bad):
    tracks = simulate([(0.0, 10.0, 1.0)], present=4, seconds=100.0)
    with pytest.raises(InvalidParameterError) as err:
        estimate_over_time(tracks, slice=bad, bandwidth=1.0)
    assert err.value.parameter == "slice"


def test_a_slice_longer_than_half_the_span_is_refused():
    tracks = simulate([(0.0, 10.0, 1.0)], present=4, seconds=100.0)
    with pytest.raises(InvalidParameterError, match="at least 2") as err:
        estimate_over_time(tracks, slice=150.0, bandwidth=1.0)
    assert err.value.parameter == "slice"
    with pytest.raises(InvalidParameterError) as err:
        estimate_over_time(tracks, slice=80.0, period=100.0, bandwidth=1.0)
    assert err.value.parameter == "slice"
    with pytest.raises(InvalidParameterError) as err:
        estimate_over_time(tracks, slice=10.0, period=-1.0, bandwidth=1.0)
    assert err.value.parameter == "period"


def test_too_many_slice_values_are_a_limit():
    tracks = simulate([(0.0, 10.0, 1.0)], present=4, seconds=100.0)
    with pytest.raises(LimitExceededError) as err:
        estimate_over_time(tracks, slice=1.0, cell_size=0.5, bounds=BOX, bandwidth=1.0,
                           max_nodes=10_000)
    assert err.value.parameter == "slice"


def test_the_slices_make_a_time_dependent_field():
    tracks = swapping_lanes()
    est = estimate_over_time(tracks, slice=100.0, cell_size=0.5, bounds=BOX, bandwidth=1.0)
    field = est.field
    np.testing.assert_array_equal(field.times, est.times)
    assert field.period is None and field.bounds == est.static.field.bounds
    mid = field.at(float(est.times[1]))
    np.testing.assert_allclose(mid.velocity_x, est.slices[1].velocity_x)
    halfway = field.at(float(est.times[0] + est.times[1]) / 2)
    np.testing.assert_allclose(halfway.density,
                               (est.slices[0].density + est.slices[1].density) / 2)


@pytest.mark.parametrize("period", [None, 100.0])
def test_a_vanishing_slice_is_a_limit_not_an_overflow(period):
    tracks = simulate([(0.0, 10.0, 1.0)], present=4, seconds=100.0)
    with pytest.raises(LimitExceededError) as err:
        estimate_over_time(tracks, slice=5e-324, period=period, bandwidth=1.0)
    assert err.value.parameter == "slice"
