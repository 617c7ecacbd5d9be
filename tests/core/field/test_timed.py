"""TimeDependentField: validation naming the input, linear in time, ends held, period wraps."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from core import InvalidFieldError
from core.field.crowd import CrowdField, uniform_field
from core.field.timed import TimeDependentField

BOUNDS = (0, 0, 10, 10)


def two_slices(period=None) -> TimeDependentField:
    a = uniform_field(BOUNDS, 1.0, (1.0, 0.0), 0.1, shape=(3, 4))
    b = uniform_field(BOUNDS, 3.0, (-1.0, 0.5), 0.3, shape=(3, 4))
    return TimeDependentField.from_slices([10.0, 20.0], [a, b], period=period)


def stacks(k=2, shape=(3, 4)):
    ones = np.ones((k, *shape))
    return ones, 0 * ones, 0 * ones, 0.1 * ones


def test_linear_in_time_between_slices_and_ends_held():
    f = two_slices()
    assert f.time_range == (10.0, 20.0)
    assert f.at(15.0).density[0, 0] == pytest.approx(2.0)
    assert f.at(12.5).velocity_x[1, 1] == pytest.approx(0.5)
    assert f.at(-1e6) is f.slices[0] and f.at(10.0) is f.slices[0]
    assert f.at(20.0) is f.slices[1] and f.at(1e9) is f.slices[1]
    assert f.bounds == f.slices[0].bounds and f.obstacles == ()


def test_period_wraps_and_is_linear_across_the_wrap():
    f = two_slices(period=40.0)
    assert f.at(15.0 + 40.0).density[0, 0] == pytest.approx(2.0)
    assert f.at(15.0 - 80.0).density[0, 0] == pytest.approx(2.0)
    # between the last slice (20) and the next period's first (50): 3 -> 1
    assert f.at(35.0).density[0, 0] == pytest.approx(2.0)
    assert f.at(49.0).density[0, 0] == pytest.approx(3.0 - 2.0 * 29 / 30)


@settings(max_examples=50, deadline=None)
@given(t=st.floats(-1e4, 1e4))
def test_snapshots_stay_between_their_slices(t):
    f = two_slices(period=40.0)
    rho = f.at(t).density
    assert np.all(rho >= 1.0 - 1e-12) and np.all(rho <= 3.0 + 1e-12)


def test_digest_covers_times_period_and_slices():
    base = two_slices()
    assert two_slices().digest == base.digest
    assert two_slices(period=100.0).digest != base.digest
    shifted = TimeDependentField.from_slices([10.0, 21.0], base.slices)
    assert shifted.digest != base.digest
    swapped = TimeDependentField.from_slices([10.0, 20.0], base.slices[::-1])
    assert swapped.digest != base.digest
    assert base.digest != base.slices[0].digest


def test_a_field_constant_in_time_with_signed_zeros_has_its_slices_snapshots():
    # The snapshot a + w (b - a) makes 0.0 of -0.0: a field constant in time must still give
    # its slices' field (digest included) at every instant, or its plans differ from the
    # static field's.
    zeros = np.zeros((3, 4))
    static = CrowdField.from_grids(BOUNDS, zeros + 1.0, -zeros, zeros, zeros + 0.1)
    timed = TimeDependentField.from_slices([-0.0, 50.0], [static, static])
    for t in (0.0, 12.5, 37.0, 50.0):
        assert timed.at(t).digest == static.digest
    assert timed.digest == TimeDependentField.from_slices([0.0, 50.0], [static] * 2).digest
    assert not np.signbit(timed.times).any()


def test_from_grids_equals_from_slices():
    rho, vx, vy, var = stacks()
    rho[1] *= 2
    g = TimeDependentField.from_grids(BOUNDS, [0, 5], rho, vx, vy, var,
                                      obstacles=[shapely.box(1, 1, 2, 2)], period=60)
    s = TimeDependentField.from_slices(
        [0, 5], [CrowdField.from_grids(BOUNDS, rho[k], vx[k], vy[k], var[k],
                                       obstacles=[shapely.box(1, 1, 2, 2)]) for k in range(2)],
        period=60)
    assert g.digest == s.digest and g.period == 60.0


@pytest.mark.parametrize("times, period, parameter, words", [
    ([0, 0], None, "times", "strictly increasing"),
    ([5, 1], None, "times", "strictly increasing"),
    ([0], None, "times", "at least 2"),
    ([[0, 1]], None, "times", "flat list"),
    ([0, float("nan")], None, "times", "finite"),
    ([0, 1, 2], None, "density", "3 instants"),
    ([0, 10], 10, "period", "too short"),
    ([0, 10], -1, "period", "positive"),
])
def test_bad_time_axis_names_its_input(times, period, parameter, words):
    with pytest.raises(InvalidFieldError) as err:
        TimeDependentField.from_grids(BOUNDS, times, *stacks(), period=period)
    assert err.value.parameter == parameter and words in err.value.message


def test_bad_slice_names_the_grid_and_slice():
    rho, vx, vy, var = stacks()
    rho[1, 2, 3] = -1
    with pytest.raises(InvalidFieldError) as err:
        TimeDependentField.from_grids(BOUNDS, [0, 1], rho, vx, vy, var)
    assert err.value.parameter == "density" and err.value.context["slice"] == 1
    with pytest.raises(InvalidFieldError) as err:
        TimeDependentField.from_grids(BOUNDS, [0, 1], rho[0], vx, vy, var)
    assert err.value.parameter == "density" and "3-D" in err.value.message


def test_from_slices_needs_one_geometry():
    a = uniform_field(BOUNDS, 1.0, shape=(3, 4))
    b = uniform_field(BOUNDS, 1.0, shape=(4, 4))
    c = uniform_field(BOUNDS, 1.0, shape=(3, 4), obstacles=[shapely.box(1, 1, 2, 2)])
    for other in (b, c):
        with pytest.raises(InvalidFieldError) as err:
            TimeDependentField.from_slices([0, 1], [a, other])
        assert err.value.parameter == "slices[1]"


def test_pickles_for_worker_processes():
    import pickle

    f = two_slices(period=40.0)
    f.at(15.0)  # a cached snapshot and a lock do not travel
    back = pickle.loads(pickle.dumps(f))
    assert back.digest == f.digest and back.period == 40.0
    assert back.at(15.0).density[0, 0] == pytest.approx(2.0)


def _stored_with_signed_zeros_digest(stacks, times) -> str:
    """The v1 digest of a time-dependent field's values exactly as written (times and slices
    with their -0.0), spelled out from its format."""
    import hashlib

    from tests.core.field.test_crowd import BOUNDS, written_digest

    hasher = hashlib.sha256(b"crowdpath-timefield-v1")
    hasher.update(np.asarray(times, dtype="<f8").tobytes())
    hasher.update(np.asarray([-1.0], dtype="<f8").tobytes())
    for k in range(len(times)):
        hasher.update(written_digest(BOUNDS, [s[k] for s in stacks], []).encode())
    return hasher.hexdigest()[:32]


def test_a_time_field_stored_with_signed_zeros_is_restored_under_the_digest_it_was_stored_with():
    # As for static fields: the digest of the values as written (times and slices with
    # their -0.0) is the id such a field was stored under before -0.0 was kept as 0.0.
    from tests.core.field.test_crowd import BOUNDS, signed_zero_grids

    g = signed_zero_grids()
    stacks = [np.stack([grid, grid + 0.5 * (k == 0)]) for k, grid in enumerate(g)]
    times = np.array([-0.0, 60.0])
    stored_id = _stored_with_signed_zeros_digest(stacks, times)
    fresh = TimeDependentField.from_grids(BOUNDS, times, *stacks)
    assert fresh.digest != stored_id
    restored = TimeDependentField.restore(stored_id, BOUNDS, times, *stacks)
    assert restored.digest == stored_id
    assert not np.signbit(restored.times).any()
    assert [s.digest for s in restored.slices] == [s.digest for s in fresh.slices]
    assert TimeDependentField.restore(fresh.digest, BOUNDS, times, *stacks).digest == fresh.digest
    stacks[2][1, 0, 0] = 0.5  # changed since it was stored
    with pytest.raises(InvalidFieldError, match="does not match its digest"):
        TimeDependentField.restore(stored_id, BOUNDS, times, *stacks)


def test_a_restored_time_field_keeps_its_stored_digest_through_pickling():
    # A build worker receives fields pickled: a field restored under the digest it was
    # stored with must arrive under that digest, as static fields do.
    import pickle

    from tests.core.field.test_crowd import BOUNDS, signed_zero_grids

    stacks = [np.stack([grid, grid]) for grid in signed_zero_grids()]
    fresh = TimeDependentField.from_grids(BOUNDS, [0.0, 60.0], *stacks)
    stored_id = _stored_with_signed_zeros_digest(stacks, np.array([-0.0, 60.0]))
    restored = TimeDependentField.restore(stored_id, BOUNDS, [-0.0, 60.0], *stacks)
    assert pickle.loads(pickle.dumps(restored)).digest == stored_id != fresh.digest
    assert pickle.loads(pickle.dumps(fresh)).digest == fresh.digest


def test_a_time_fields_size_counts_its_shared_obstacles_once():
    from core.field.crowd import obstacle_nbytes

    boxes = [shapely.box(1.0 + 0.01 * k, 0.5, 1.005 + 0.01 * k, 0.6) for k in range(100)]
    stacks = [np.ones((3, 3, 5)) for _ in range(4)]
    field_ = TimeDependentField.from_grids((0.0, 0.0, 4.0, 2.0), [0.0, 1.0, 2.0], *stacks,
                                           obstacles=boxes)
    grids_only = sum(s.grid_nbytes for s in field_.slices) + field_.times.nbytes
    assert field_.nbytes == grids_only + obstacle_nbytes(field_.slices[0].obstacles)


@settings(max_examples=60, deadline=None)
@given(t=st.floats(-100.0, 200.0), seed=st.integers(0, 2**16))
def test_sampling_at_an_instant_is_sampling_its_snapshot(t, seed):
    # The law behind point queries on time fields: blending two slices' samples is
    # sampling the blended snapshot (interpolation is linear in the grids), across the
    # ends held and the period's wrap.
    rng = np.random.default_rng(seed)
    shape = (5, 6)
    slices = [CrowdField(BOUNDS, rng.uniform(0, 2, shape), rng.normal(size=shape),
                         rng.normal(size=shape), rng.uniform(0, 1, shape)) for _ in range(3)]
    f = TimeDependentField.from_slices([0.0, 30.0, 70.0], slices, period=100.0)
    points = rng.uniform(0, 10, (40, 2))
    got, want = f.sample_at(points, t), f.at(t).sample(points)
    for name in ("density", "velocity", "variance"):
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=0,
                                   atol=1e-12)
