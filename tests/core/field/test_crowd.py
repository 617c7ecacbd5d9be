"""CrowdField: validation, bilinear sampling, superposition, digests."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from core import CrowdField, FlowComponent, InvalidFieldError, InvalidObstacleError
from core.field.crowd import uniform_field

BOUNDS = (0.0, 0.0, 4.0, 2.0)


def grids(shape=(3, 5), value=1.0):
    return [np.full(shape, value) for _ in range(4)]


def test_linear_fields_are_reproduced_exactly_between_nodes():
    # Bilinear interpolation is exact for functions a + b x + c y + d x y.
    x, y = np.meshgrid(np.linspace(0, 4, 5), np.linspace(0, 2, 3))
    f = CrowdField.from_grids(BOUNDS, 1 + x + 2 * y, x * y, -y, 0.5 * x, [])
    rng = np.random.default_rng(3)
    p = rng.random((200, 2)) * [4, 2]
    s = f.sample(p)
    np.testing.assert_allclose(s.density, 1 + p[:, 0] + 2 * p[:, 1])
    np.testing.assert_allclose(s.velocity[:, 0], p[:, 0] * p[:, 1])
    np.testing.assert_allclose(s.velocity[:, 1], -p[:, 1])
    np.testing.assert_allclose(s.variance, 0.5 * p[:, 0])


def test_node_values_and_orientation_row0_at_ymin_col0_at_xmin():
    rho = np.arange(15, dtype=float).reshape(3, 5)
    f = CrowdField.from_grids(BOUNDS, rho, *grids()[1:])
    # node (i, j) is at x = j, y = i (spacing 1 in both directions)
    nodes = np.array([[0, 0], [4, 0], [0, 2], [3, 1]], dtype=float)
    np.testing.assert_array_equal(f.sample(nodes).density, [0, 4, 10, 8])
    assert f.spacing == (1.0, 1.0)


def test_points_outside_are_clamped_to_the_border():
    rho = np.arange(15, dtype=float).reshape(3, 5)
    f = CrowdField.from_grids(BOUNDS, rho, *grids()[1:])
    np.testing.assert_array_equal(f.sample(np.array([[-5.0, -5.0], [50, 50]])).density, [0, 14])


@pytest.mark.parametrize(
    "change, parameter, words",
    [
        (lambda g: g.__setitem__(1, np.ones((3, 4))), "velocity_x", "same shape"),
        (lambda g: g[0].__setitem__((1, 2), np.nan), "density", "row 1, column 2"),
        (lambda g: g[3].__setitem__((0, 0), np.inf), "variance", "non-finite"),
        (lambda g: g[0].__setitem__((2, 4), -0.1), "density", ">= 0"),
        (lambda g: g[3].__setitem__((2, 4), -1.0), "variance", ">= 0"),
        (lambda g: g.__setitem__(2, np.ones(5)), "velocity_y", "2-D"),
        (lambda g: g.__setitem__(0, np.ones((1, 5))), "density", "at least 2 x 2"),
    ],
)
def test_invalid_grids_name_the_grid_and_say_what_is_wrong(change, parameter, words):
    g = grids()
    change(g)
    with pytest.raises(InvalidFieldError) as info:
        CrowdField.from_grids(BOUNDS, *g)
    assert info.value.parameter == parameter
    assert words in info.value.message


@pytest.mark.parametrize("bounds", [(0, 0, 0, 1), (1, 0, 0, 1), (0, 0, 1), (0, 0, 1, np.nan)])
def test_invalid_bounds(bounds):
    with pytest.raises(InvalidFieldError) as info:
        CrowdField.from_grids(bounds, *grids())
    assert info.value.parameter == "bounds"


def test_invalid_obstacles():
    bowtie = shapely.Polygon([(0, 0), (1, 1), (1, 0), (0, 1)])
    with pytest.raises(InvalidObstacleError, match="not a valid polygon") as info:
        CrowdField.from_grids(BOUNDS, *grids(), obstacles=[shapely.box(0, 0, 1, 1), bowtie])
    assert info.value.parameter == "obstacles[1]"
    with pytest.raises(InvalidObstacleError, match="Polygon"):
        CrowdField.from_grids(BOUNDS, *grids(), obstacles=[shapely.Point(1, 1)])
    with pytest.raises(InvalidObstacleError, match="empty"):
        CrowdField.from_grids(BOUNDS, *grids(), obstacles=[shapely.Polygon()])


def test_multipolygons_are_split_into_polygons():
    mp = shapely.MultiPolygon([shapely.box(0, 0, 1, 1), shapely.box(2, 0, 3, 1)])
    f = CrowdField.from_grids(BOUNDS, *grids(), obstacles=[mp])
    assert len(f.obstacles) == 2


def test_arrays_are_read_only():
    f = CrowdField.from_grids(BOUNDS, *grids())
    with pytest.raises(ValueError):
        f.density[0, 0] = 5.0


def test_digest_depends_on_content_only():
    a = CrowdField.from_grids(BOUNDS, *grids())
    b = CrowdField.from_grids(list(BOUNDS), *[g.tolist() for g in grids()])
    assert a.digest == b.digest
    g = grids()
    g[1][0, 0] = 1.0 + 1e-12
    assert CrowdField.from_grids(BOUNDS, *g).digest != a.digest
    assert CrowdField.from_grids(BOUNDS, *grids(), obstacles=[shapely.box(1, 0, 2, 1)]).digest \
        != a.digest


@settings(max_examples=40, deadline=None)
@given(signs=st.lists(st.booleans(), min_size=60, max_size=60),
       flipped_bounds=st.booleans(), flipped_obstacle=st.booleans())
def test_signed_zeros_are_one_value_and_one_digest(signs, flipped_bounds, flipped_obstacle):
    # -0.0 == 0.0, so a field whose zeros carry either sign is one field: one digest (the
    # service's field id), and its grids hold 0.0 only.
    g = grids(value=0.0)
    signed = [grid.copy() for grid in g]
    flip = np.array(signs).reshape(4, 3, 5)
    for grid, mask in zip(signed, flip):
        grid[mask] = -0.0
    g[0][:], signed[0][:] = 1.0, 1.0  # a crowd to carry the flow; variance 0 (signed) stays
    box = shapely.box(0.0, 0.0, 1.0, 1.0)
    plain = CrowdField.from_grids(BOUNDS, *g, obstacles=[box])
    bounds = (-0.0 if flipped_bounds else 0.0, 0.0, 4.0, 2.0)
    obstacle = shapely.box(-0.0, 0.0, 1.0, 1.0) if flipped_obstacle else box
    other = CrowdField.from_grids(bounds, *signed, obstacles=[obstacle])
    assert other.digest == plain.digest
    for name in ("density", "velocity_x", "velocity_y", "variance"):
        assert not np.signbit(getattr(other, name)).any()
        assert not getattr(other, name).flags.writeable
    assert not np.signbit(np.asarray(other.bounds)).any()
    assert not np.signbit(shapely.get_coordinates(list(other.obstacles))).any()


def test_superposition_of_one_component_is_that_component():
    rng = np.random.default_rng(0)
    rho, vx, vy, s2 = rng.random((4, 3, 5))
    f = CrowdField.superpose(BOUNDS, [FlowComponent(rho, vx, vy, s2)])
    np.testing.assert_allclose(f.density, rho)
    np.testing.assert_allclose(f.velocity_x, vx)
    np.testing.assert_allclose(f.variance, s2)


def test_superposition_with_zero_density_has_zero_velocity_and_variance():
    z = np.zeros((2, 2))
    f = CrowdField.superpose(BOUNDS, [FlowComponent(z, z + 1, z + 2, z + 3)] * 2)
    assert not f.velocity_x.any() and not f.variance.any()


@settings(max_examples=25, deadline=None)
@given(
    rho=st.lists(st.floats(0.05, 3.0), min_size=1, max_size=4),
    seed=st.integers(0, 2**31),
)
def test_mixture_moments_match_a_monte_carlo_crowd(rho, seed):
    """Draw individual pedestrians from each component; their moments are the mixture's."""
    rng = np.random.default_rng(seed)
    k = len(rho)
    mu = rng.normal(size=(k, 2))
    s2 = rng.uniform(0.0, 2.0, size=k)
    comps = [FlowComponent(np.full((2, 2), rho[i]), np.full((2, 2), mu[i, 0]),
                           np.full((2, 2), mu[i, 1]), np.full((2, 2), s2[i])) for i in range(k)]
    f = CrowdField.superpose(BOUNDS, comps)
    # People of component i in proportion to rho_i, each velocity ~ N(mu_i, s2_i / 2 * I).
    counts = np.round(np.array(rho) / sum(rho) * 200_000).astype(int)
    v = np.concatenate([rng.normal(mu[i], np.sqrt(s2[i] / 2), size=(counts[i], 2))
                        for i in range(k)])
    sample = f.sample(np.array([[1.0, 1.0]]))
    assert sample.density[0] == pytest.approx(sum(rho))
    np.testing.assert_allclose(sample.velocity[0], v.mean(axis=0), atol=0.02)
    spread = np.mean(np.sum((v - v.mean(axis=0)) ** 2, axis=1))
    assert sample.variance[0] == pytest.approx(spread, rel=0.02, abs=0.01)


def test_uniform_field_helper():
    f = uniform_field((0, 0, 2, 2), 0.7, (0.1, -0.2), 0.3)
    s = f.sample(np.array([[1.3, 0.4]]))
    assert s.density[0] == pytest.approx(0.7)
    np.testing.assert_allclose(s.velocity[0], [0.1, -0.2])


def written_digest(bounds, grids, obstacles) -> str:
    """The v1 field digest of values exactly as written, spelled out from its format: the
    digest fields stored before signed zeros were kept as 0.0 carry as their id."""
    import hashlib

    hasher = hashlib.sha256(b"crowdpath-field-v1")
    hasher.update(np.asarray(bounds, dtype="<f8").tobytes())
    hasher.update(np.asarray(grids[0].shape, dtype="<i8").tobytes())
    for grid in grids:
        hasher.update(np.ascontiguousarray(grid, dtype="<f8").tobytes())
    for polygon in obstacles:
        hasher.update(shapely.to_wkb(polygon, byte_order=1))
    return hasher.hexdigest()[:32]


def signed_zero_grids():
    g = grids(value=0.0)
    g[0][:] = 1.0
    g[1][0, :] = -0.0  # velocity_x: a row of -0.0, as the vortex scene's grids hold
    return g


def test_a_field_stored_with_signed_zeros_is_restored_under_the_digest_it_was_stored_with():
    # A store written before -0.0 was kept as 0.0 holds such a field under the digest of its
    # values as written; it must load again under that id (an acknowledged upload is never
    # lost), with the values any field of that content has.
    # The obstacle as a store holds it: normalised, as fields keep their obstacles.
    g, box = signed_zero_grids(), shapely.normalize(shapely.box(-0.0, 0.0, 1.0, 1.0))
    stored_id = written_digest(BOUNDS, g, [box])
    fresh = CrowdField.from_grids(BOUNDS, *g, obstacles=[box])
    assert fresh.digest != stored_id  # so a plain rebuild would not find it
    restored = CrowdField.restore(stored_id, BOUNDS, *g, obstacles=[box])
    assert restored.digest == stored_id
    for name in ("density", "velocity_x", "velocity_y", "variance"):
        np.testing.assert_array_equal(getattr(restored, name), getattr(fresh, name))
        assert not np.signbit(getattr(restored, name)).any()
    assert CrowdField.restore(fresh.digest, BOUNDS, *g, obstacles=[box]).digest == fresh.digest


def test_a_stored_field_whose_values_match_neither_digest_is_refused():
    g = signed_zero_grids()
    stored_id = written_digest(BOUNDS, g, [])
    g[3][1, 1] = 0.25  # a value changed since it was stored
    with pytest.raises(InvalidFieldError, match="does not match its digest"):
        CrowdField.restore(stored_id, BOUNDS, *g)


def test_a_fields_size_counts_its_obstacles():
    # A cache keyed by size must see what a decoded field holds: 5,000 boxes are about 3 MB
    # of GEOS memory against 2 kB of grids, and used to count as nothing.
    from core.field.crowd import POLYGON_OVERHEAD_BYTES, obstacle_nbytes

    boxes = [shapely.box(0.5 + 0.0005 * k, 0.5, 0.5002 + 0.0005 * k, 0.6) for k in range(5000)]
    plain = CrowdField.from_grids(BOUNDS, *grids())
    crowded = CrowdField.from_grids(BOUNDS, *grids(), obstacles=boxes)
    assert crowded.grid_nbytes == plain.grid_nbytes == plain.nbytes
    held = crowded.nbytes - crowded.grid_nbytes
    assert held == obstacle_nbytes(crowded.obstacles) == 5000 * (5 * 16 + POLYGON_OVERHEAD_BYTES)
    assert held > 1000 * plain.nbytes
