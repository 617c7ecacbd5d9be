"""Flow fields from tracks: known fields are recovered; bad tracks are named; real data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.errors import InvalidParameterError, LimitExceededError
from core.estimate.tracks import (
    BANDWIDTH_CELLS,
    MAX_OBSERVED_INTERVALS,
    PRIOR_SAMPLES,
    TrackError,
    estimate_field,
    log_likelihood,
    make_tracks,
    motion,
    observed_intervals,
    read_csv,
    read_frames,
    tracks_from_records,
)

DATA = Path(__file__).resolve().parents[4] / "shared" / "data" / "pedestrians"


def simulate(lanes, present=6, seconds=400.0, dt=0.4, noise=0.3, seed=0, box=(0, 0, 12, 10)):
    """Pedestrians crossing a box, ``present`` at a time per lane: lane = (y0, y1, vx).

    Each walks straight at its own velocity (lane velocity + N(0, noise^2) per axis); the
    lane wraps around (leaving on one side, re-entering on the other as a new track), so the
    density stays uniform at present / lane area.
    """
    rng = np.random.default_rng(seed)
    xmin, ymin, xmax, ymax = box
    width = xmax - xmin
    ids, t, x, y = [], [], [], []
    steps = int(seconds / dt)
    next_id = 0
    for y0, y1, vx in lanes:
        for _ in range(present):
            pos = np.array([rng.uniform(xmin, xmax), rng.uniform(y0, y1)])
            vel = np.array([vx, 0.0]) + rng.normal(0, noise, 2)
            ident = next_id
            next_id += 1
            for k in range(steps):
                moved = pos + vel * dt
                pos = np.array([xmin + (moved[0] - xmin) % width, y0 + (moved[1] - y0) % (y1 - y0)])
                if not np.allclose(pos, moved):
                    ident = next_id
                    next_id += 1
                ids.append(ident)
                t.append(k * dt)
                x.append(pos[0])
                y.append(pos[1])
    return make_tracks(ids, t, x, y)


def test_uniform_flow_is_recovered():
    noise = 0.3
    tracks = simulate([(0.0, 10.0, 1.0)], present=20, noise=noise)
    est = estimate_field(tracks, cell_size=0.5, bounds=(0, 0, 12, 10), bandwidth=1.0)
    interior = est.field.sample(np.array([[x, y] for x in (3, 6, 9) for y in (3, 5, 7)]))
    assert np.allclose(interior.density, 20 / 120, rtol=0.15)
    np.testing.assert_allclose(interior.velocity[:, 0], 1.0, atol=0.1)
    np.testing.assert_allclose(interior.velocity[:, 1], 0.0, atol=0.1)
    np.testing.assert_allclose(interior.variance, 2 * noise**2, rtol=0.3)


def test_two_opposite_lanes_are_recovered():
    tracks = simulate([(1.0, 4.0, 1.0), (6.0, 9.0, -1.0)], present=10, noise=0.1)
    est = estimate_field(tracks, cell_size=0.5, bounds=(0, 0, 12, 10))
    s = est.field.sample(np.array([[6.0, 2.5], [6.0, 7.5], [6.0, 5.0]]))
    assert s.velocity[0, 0] == pytest.approx(1.0, abs=0.15)
    assert s.velocity[1, 0] == pytest.approx(-1.0, abs=0.15)
    assert s.density[2] < 0.3 * s.density[0]  # the gap between the lanes is nearly empty
    assert est.bandwidth in est.cv_scores
    assert est.support[est.support.shape[0] // 4, est.support.shape[1] // 2] > 1.0


def test_sparse_places_shrink_toward_zero_density_and_the_prior_variance():
    tracks = simulate([(1.0, 3.0, 1.0)], present=5, noise=0.2)
    est = estimate_field(tracks, cell_size=0.5, bounds=(0, 0, 12, 10), bandwidth=0.5)
    far = est.field.sample(np.array([[6.0, 9.5]]))
    assert far.density[0] < 1e-6
    assert far.velocity[0] == pytest.approx([0, 0], abs=1e-3)
    assert far.variance[0] == pytest.approx(est.prior_variance, rel=0.05)
    assert est.support[-1, est.support.shape[1] // 2] < 1e-3


def test_unsupported_cells_can_be_blocked():
    tracks = simulate([(1.0, 3.0, 1.0)], present=5, noise=0.2)
    free = estimate_field(tracks, cell_size=0.5, bounds=(0, 0, 12, 10), bandwidth=0.5)
    blocked = estimate_field(tracks, cell_size=0.5, bounds=(0, 0, 12, 10), bandwidth=0.5,
                             block_below=1.0)
    assert free.field.obstacles == ()
    import shapely
    walls = shapely.union_all(list(blocked.field.obstacles))
    assert walls.contains(shapely.Point(6, 8)) and not walls.intersects(shapely.Point(6, 2))


def test_window_selects_a_period():
    tracks = simulate([(0.0, 10.0, 1.0)], present=5, seconds=100)
    est = estimate_field(tracks, bounds=(0, 0, 12, 10), bandwidth=1.0, window=(10.0, 50.0))
    assert est.duration == pytest.approx(40.0, abs=0.5)
    with pytest.raises(TrackError, match="time window"):
        estimate_field(tracks, window=(500.0, 600.0))


@pytest.mark.parametrize("records, words", [
    ([{"id": 1, "t": [0.0], "x": [1.0], "y": [1.0]}], "at least 2"),
    ([{"id": 1, "t": [0.0, 0.0], "x": [1, 2], "y": [1, 1]}], "same time"),
    ([{"id": 1, "t": [1.0, 0.0], "x": [1, 2], "y": [1, 1]}], "not increasing"),
    ([{"id": 1, "t": [0.0, 1.0], "x": [1, float("nan")], "y": [1, 1]}], "not a finite"),
    ([{"id": 1, "t": [0, 1], "x": [1, 2], "y": [1, 1]},
      {"id": 1, "t": [0, 1], "x": [1, 2], "y": [1, 1]}], "used twice"),
])
def test_bad_tracks_are_named(records, words):
    with pytest.raises(TrackError, match=words):
        tracks_from_records(records)


def test_file_readers_and_their_errors():
    text = "0 1 1.0 2.0\n10 1 1.4 2.0\n20 1 1.8 2.0\n0 2 5.0 5.0\n"
    tracks = read_frames(text, frame_interval=0.4)
    assert tracks.count == 4 and len(tracks.ids) == 2
    m = motion(tracks)
    np.testing.assert_allclose(m.velocity, [[1.0, 0.0], [1.0, 0.0]])
    # Presence adds up to one nominal step (0.4 s) per sample: 3 for pedestrian 1 (two
    # segments plus two half steps), 1 for pedestrian 2 (seen once: presence, no velocity).
    assert m.dwell.sum() + m.presence_dwell.sum() == pytest.approx(4 * 0.4)
    with pytest.raises(TrackError, match="off that grid"):
        read_frames("0 1 1 1\n10 1 2 1\n20 1 3 1\n30 1 4 1\n40 1 5 1\n45 2 1 1\n", 0.4)
    with pytest.raises(TrackError, match="4 columns"):
        read_frames("0 1 2\n", 0.4)
    with pytest.raises(TrackError, match="numbers"):
        read_frames("0 1 a b\n", 0.4)
    csv_tracks = read_csv("time_s,person,x_m,y_m,extra\n0,a,0,0,9\n1,a,1,0,9\n")
    assert csv_tracks.count == 2
    with pytest.raises(TrackError, match="no id column"):
        read_csv("time,x,y\n0,1,2\n")
    headerless = read_csv("0.0,7,1.0,2.0\n1.0,7,2.0,2.0\n", header=False)
    assert headerless.ids == ("7",)


BOM = "\ufeff"


@pytest.mark.parametrize(("read", "text"), [
    (lambda text: read_csv(text), "id,t,x,y\na,0,0,0\na,1,1,0\nb,0,5,5\nb,1,5,6\n"),
    (lambda text: read_csv(text, header=False), "0,a,0,0\n1,a,1,0\n0,b,5,5\n1,b,5,6\n"),
    (lambda text: read_frames(text, 0.4), "0 1 0 0\n10 1 1 0\n0 2 5 5\n10 2 5 6\n"),
])
def test_a_byte_order_mark_does_not_change_what_a_file_reads_as(read, text):
    """Spreadsheets and Windows editors save UTF-8 text with a byte-order mark (U+FEFF)
    first: it marks the encoding and is no part of the first column's name or number."""
    plain, marked = read(text), read(BOM + text)
    assert marked.ids == plain.ids
    for name in ("t", "x", "y"):
        np.testing.assert_array_equal(getattr(marked, name), getattr(plain, name))


def test_log_likelihood_is_the_isotropic_gaussian():
    v = np.array([[1.0, 0.0]])
    got = log_likelihood(np.zeros((1, 2)), np.array([2.0]), v)[0]
    # N(0, sigma^2 I) with sigma^2 = s2 / 2 = 1 in 2-D at distance 1: -log(2 pi) - 1/2
    assert got == pytest.approx(-np.log(2 * np.pi) - 0.5)


@pytest.mark.skipif(not DATA.exists(), reason=f"pedestrian data not found at {DATA}")
@pytest.mark.parametrize("name, interval", [("zara2/crowds_zara02.txt", 0.4),
                                            ("hotel/biwi_hotel.txt", 0.4)])
def test_real_scene_estimate_beats_both_baselines_on_held_out_data(name, interval):
    tracks = read_frames((DATA / name).read_text(), interval)
    split = tracks.t.min() + 0.7 * (tracks.t.max() - tracks.t.min())
    est = estimate_field(tracks, cell_size=0.5, window=(None, split),
                         bounds=(tracks.x.min() - 1, tracks.y.min() - 1,
                                 tracks.x.max() + 1, tracks.y.max() + 1))
    train, test = motion(tracks.window(None, split)), motion(tracks.window(split, None))
    s = est.field.sample(test.position)
    ours = log_likelihood(s.velocity, s.variance, test.velocity).mean()
    mean = train.velocity.mean(axis=0)
    spread = np.mean(np.sum((train.velocity - mean) ** 2, axis=1))
    n = len(test.velocity)
    global_ll = log_likelihood(np.tile(mean, (n, 1)), np.full(n, spread), test.velocity).mean()
    still = np.mean(np.sum(train.velocity**2, axis=1))
    zero_ll = log_likelihood(np.zeros((n, 2)), np.full(n, still), test.velocity).mean()
    assert ours > global_ll and ours > zero_ll


# -- cost bounds and cancellation -----------------------------------------------------------
def few_tracks():
    return tracks_from_records([{"id": k, "t": [0, 1, 2], "x": [1, 2, 3], "y": [k, k, k]}
                                for k in range(1, 4)])


@pytest.mark.parametrize("bandwidth", [5e-324, 1e-10, 0.049, -1.0, float("nan")])
def test_bandwidths_below_a_tenth_of_a_cell_are_refused_naming_the_minimum(bandwidth):
    from core import InvalidParameterError

    with pytest.raises(InvalidParameterError) as caught:
        estimate_field(few_tracks(), cell_size=0.5, bandwidth=bandwidth)
    assert caught.value.parameter == "bandwidth"
    assert "0.05 m" in caught.value.message and "grid cells" in caught.value.message


def test_the_smallest_allowed_bandwidth_gives_a_finite_field():
    est = estimate_field(few_tracks(), cell_size=0.5, bandwidth=0.05)
    for grid in (est.field.density, est.field.velocity_x, est.field.variance, est.support):
        assert np.all(np.isfinite(grid))


def test_a_wide_kernel_on_a_large_fine_grid_is_refused_before_smoothing(monkeypatch):
    """A few hundred bytes must not buy tens of seconds of CPU: 100 m of bandwidth on 0.5 m
    cells is an 800-cell kernel radius."""
    import core.estimate.tracks
    from core import LimitExceededError

    monkeypatch.setattr(core.estimate.tracks, "gaussian_filter",
                        lambda *a, **k: pytest.fail("smoothed before refusing"))
    with pytest.raises(LimitExceededError) as caught:
        estimate_field(few_tracks(), cell_size=0.5, bounds=(0, 0, 400, 400), bandwidth=100.0,
                       max_kernel_work=100_000_000)
    err = caught.value
    assert err.parameter == "bandwidth" and err.context["maximum"] == 100_000_000
    assert err.context["actual"] == 801 * 801 * 800
    assert "cell_size" in err.message and "bandwidth" in err.message


def test_the_kernel_bound_scales_with_cells_times_radius():
    from core import LimitExceededError

    grid = dict(cell_size=0.5, bounds=(0, 0, 20, 20), bandwidth=2.0)  # 41 x 41, radius 16
    estimate_field(few_tracks(), **grid, max_kernel_work=41 * 41 * 16)
    with pytest.raises(LimitExceededError):
        estimate_field(few_tracks(), **grid, max_kernel_work=41 * 41 * 16 - 1)
    with pytest.raises(LimitExceededError) as caught:  # cross-validation's widest candidate
        estimate_field(few_tracks(), cell_size=0.5, bounds=(0, 0, 20, 20),
                       max_kernel_work=41 * 41 * 24 - 1)
    assert caught.value.parameter == "cell_size"


class CancelAfter:
    """A Cancellation that cancels itself at its ``limit``-th check, counting checks."""

    def __init__(self, limit: int) -> None:
        from core import Cancellation

        self.token, self.limit, self.checks = Cancellation(), limit, 0

    def check(self) -> None:
        self.checks += 1
        if self.checks >= self.limit:
            self.token.cancel()
        self.token.check()


def test_a_cancelled_estimate_stops_at_its_next_smoothing():
    from core import CancelledError

    tracks = simulate([(0.0, 10.0, 1.0)], present=5, seconds=40.0)
    finished = CancelAfter(10**9)
    estimate_field(tracks, cell_size=0.5, cancellation=finished)
    # Cross-validation smooths per candidate and fold: the checks run inside its loops.
    assert finished.checks > 4 * len(BANDWIDTH_CELLS)
    for limit in (1, 7, finished.checks // 2, finished.checks):
        token = CancelAfter(limit)
        with pytest.raises(CancelledError):
            estimate_field(tracks, cell_size=0.5, cancellation=token)
        assert token.checks == limit  # not one smoothing more


# -- observation time: gaps between sessions are not observed -------------------------------
def shifted(tracks, seconds, relabel=""):
    """The same samples ``seconds`` later (ids prefixed by ``relabel`` when given)."""
    ids = [f"{relabel}{tracks.ids[k]}" if relabel else tracks.ids[k] for k in tracks.track]
    return ids, tracks.t + seconds, tracks.x, tracks.y


def joined(*parts):
    ids, t, x, y = ([], [], [], [])
    for part in parts:
        for out, values in zip((ids, t, x, y), part):
            out.extend(list(values))
    return make_tracks(ids, t, x, y)


@pytest.mark.parametrize("relabel", ["", "copy-"])
def test_the_same_recording_twice_far_apart_gives_the_same_field_as_once(relabel):
    once = simulate([(0.0, 5.0, 1.0), (5.0, 10.0, -1.0)], present=10, seconds=200)
    twice = joined(shifted(once, 0.0), shifted(once, 7 * 3600.0, relabel))
    options = {"cell_size": 0.5, "bounds": (0, 0, 12, 10), "bandwidth": 1.0}
    a, b = estimate_field(once, **options), estimate_field(twice, **options)
    assert b.duration == pytest.approx(2 * a.duration)
    assert len(b.observed) == 2 and len(a.observed) == 1
    np.testing.assert_allclose(b.field.density, a.field.density, rtol=1e-9, atol=1e-12)
    # Velocity and variance: the same kernel-weighted means of the same samples; only the
    # prior's pull toward 0 (weight prior_samples against a node's support) halves, as twice
    # the samples back each node. Without a prior they agree exactly ...
    bare = [estimate_field(tr, prior_samples=0.0, **options) for tr in (once, twice)]
    seen = a.support > 1.0
    assert seen.mean() > 0.9
    for name in ("velocity_x", "velocity_y", "variance"):
        np.testing.assert_allclose(getattr(bare[1].field, name)[seen],
                                   getattr(bare[0].field, name)[seen], rtol=1e-9, atol=1e-12)
    # ... and with it they differ by at most the relative pull prior / (2 support).
    bound = PRIOR_SAMPLES / (2 * a.support[seen])
    for name in ("velocity_x", "velocity_y"):
        got, want = getattr(b.field, name)[seen], getattr(a.field, name)[seen]
        assert np.all(np.abs(got - want) <= bound * np.abs(want) + 1e-12)


def test_a_recording_with_a_hole_gives_the_density_of_the_observed_part():
    full = simulate([(0.0, 10.0, 1.0)], present=12, seconds=400)
    hole = (full.t >= 100.0) & (full.t < 300.0)
    holed = make_tracks([full.ids[k] for k in full.track[~hole]], full.t[~hole],
                        full.x[~hole], full.y[~hole])
    options = {"cell_size": 0.5, "bounds": (0, 0, 12, 10), "bandwidth": 1.0}
    est = estimate_field(holed, **options)
    assert est.duration == pytest.approx(200.0)
    np.testing.assert_allclose(est.observed, [[-0.2, 99.8], [299.8, 399.8]], atol=1e-9)
    # People seconds add up: the holed estimate is the time-weighted mean of its parts.
    first = estimate_field(full, window=(None, 100.0), **options)
    last = estimate_field(full, window=(300.0, None), **options)
    pooled = (first.field.density * first.duration + last.field.density * last.duration) / (
        first.duration + last.duration)
    np.testing.assert_allclose(est.field.density, pooled, rtol=1e-9, atol=1e-12)
    # And the uniform crowd has its density, not half of it: 12 people on 120 m^2.
    inner = est.field.density[4:-4, 4:-4]
    assert inner.mean() == pytest.approx(12 / 120, rel=0.05)


def test_given_observed_intervals_override_the_inference():
    full = simulate([(0.0, 10.0, 1.0)], present=12, seconds=400)
    options = {"cell_size": 0.5, "bounds": (0, 0, 12, 10), "bandwidth": 1.0}
    inferred = estimate_field(full, **options)
    # The cameras ran twice as long as the samples show: half the density.
    longer = estimate_field(full, observed=[[-0.2, 399.8], [1000.0, 1400.0]], **options)
    assert longer.duration == pytest.approx(2 * inferred.duration)
    np.testing.assert_allclose(longer.field.density, inferred.field.density / 2, rtol=1e-9)
    # Samples outside the given intervals are dropped, as by a window; overlapping and
    # unsorted intervals are merged; the window intersects them.
    part = estimate_field(full, observed=[[50.0, 100.0], [0.0, 60.0]], **options)
    windowed = estimate_field(full, window=(0.0, 100.0), **options)
    np.testing.assert_allclose(part.observed, [[0.0, 100.0]])
    np.testing.assert_allclose(part.field.density, windowed.field.density, rtol=1e-6)
    clipped = estimate_field(full, observed=[[0.0, 100.0]], window=(20.0, None), **options)
    np.testing.assert_allclose(clipped.observed, [[20.0, 100.0]])


def test_observed_intervals_are_the_samples_coverage_split_at_long_gaps():
    t = np.array([0.0, 1.0, 2.0, 10.0, 11.0, 500.0])
    np.testing.assert_allclose(observed_intervals(t, max_gap=5.0, step=1.0),
                               [[-0.5, 2.5], [9.5, 11.5], [499.5, 500.5]])
    np.testing.assert_allclose(observed_intervals(t, max_gap=100.0, step=1.0),
                               [[-0.5, 11.5], [499.5, 500.5]])
    # A window bound within max_gap of the data extends the coverage to it; one further
    # away does not; intervals outside the window are dropped.
    np.testing.assert_allclose(observed_intervals(t, 100.0, 1.0, window=(-50.0, 20.0)),
                               [[-50.0, 20.0]])
    np.testing.assert_allclose(observed_intervals(t, 5.0, 1.0, window=(-50.0, 20.0)),
                               [[-0.5, 2.5], [9.5, 11.5]])


@pytest.mark.parametrize("observed, words", [
    ([], "at least one"),
    ([[0.0, 0.0]], r"observed\[0\].*from < to"),
    ([[0.0, 1.0], [5.0, float("inf")]], r"observed\[1\].*finite"),
    ([[0.0, 1.0, 2.0]], r"observed\[0\]"),
])
def test_bad_observed_intervals_are_named(observed, words):
    with pytest.raises(InvalidParameterError, match=words):
        estimate_field(few_tracks(), bandwidth=1.0, observed=observed)


def test_too_many_observed_intervals_and_bad_gaps_are_refused():
    many = [[2.0 * k, 2.0 * k + 1] for k in range(MAX_OBSERVED_INTERVALS + 1)]
    with pytest.raises(LimitExceededError, match="observed intervals"):
        estimate_field(few_tracks(), bandwidth=1.0, observed=many)
    with pytest.raises(TrackError, match="observed intervals"):
        estimate_field(few_tracks(), bandwidth=1.0, observed=[[100.0, 200.0]])
    for gap in (0.0, -1.0, float("nan")):
        with pytest.raises(InvalidParameterError, match="max_gap"):
            estimate_field(few_tracks(), bandwidth=1.0, max_gap=gap)


@pytest.mark.skipif(not DATA.exists(), reason=f"pedestrian data not found at {DATA}")
def test_two_real_hours_pool_to_the_time_weighted_mean_of_their_densities():
    """ATC, 10:00 and 14:00 the same day: four hours apart, one estimate per hour and one of
    both together (train + test = the complete hour)."""
    hours = []
    for hour in ("10", "14"):
        text = "".join((DATA / "atc" / f"atc-1024-{hour}_{part}.csv").read_text()
                       for part in ("train", "test"))
        hours.append(text)
    options = {"cell_size": 1.0, "bounds": (-42, -29, 49, 26), "bandwidth": 1.5}
    each = [estimate_field(read_csv(text, header=False), **options) for text in hours]
    both = estimate_field(read_csv("".join(hours), header=False), **options)
    assert [len(e.observed) for e in each] == [1, 1] and len(both.observed) == 2
    assert both.duration == pytest.approx(each[0].duration + each[1].duration)
    assert 3500 < each[0].duration < 3700 and 3500 < each[1].duration < 3700
    pooled = sum(e.field.density * e.duration for e in each) / both.duration
    np.testing.assert_allclose(both.field.density, pooled, rtol=1e-9, atol=1e-12)
