"""Samplers: the right count, all free, reproducible from the seed."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from core import FreeSpace, InvalidParameterError, Sampler
from core.field.crowd import uniform_field
from core.roadmap.sampling import sample_free

FREE = FreeSpace(uniform_field((0, 0, 10, 5), 1.0, obstacles=[shapely.box(2, 0, 3, 4)]))


@pytest.mark.parametrize("sampler", [Sampler.UNIFORM, Sampler.HALTON])
def test_random_samplers_give_count_free_points_reproducibly(sampler):
    a = sample_free(FREE, 1000, sampler, np.random.default_rng(7))
    b = sample_free(FREE, 1000, sampler, np.random.default_rng(7))
    c = sample_free(FREE, 1000, sampler, np.random.default_rng(8))
    assert a.shape == (1000, 2) and FREE.contains(a).all()
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_halton_covers_more_evenly_than_uniform():
    """Low discrepancy: the largest empty cell of a 20 x 10 histogram is rarer for Halton."""
    def empty_cells(sampler):
        p = sample_free(FREE, 800, sampler, np.random.default_rng(1))
        h, _, _ = np.histogram2d(p[:, 0], p[:, 1], bins=[20, 10], range=[[3, 10], [0, 5]])
        return h.std()
    assert empty_cells(Sampler.HALTON) < empty_cells(Sampler.UNIFORM)


def test_lattice_is_a_square_grid_of_about_count_points():
    p = sample_free(FREE, 2000, Sampler.LATTICE, np.random.default_rng(0))
    assert 0.8 * 2000 < len(p) < 1.25 * 2000
    assert FREE.contains(p).all()


def test_too_few_samples_and_no_free_space_are_errors():
    with pytest.raises(InvalidParameterError):
        sample_free(FREE, 1, Sampler.UNIFORM, np.random.default_rng(0))
    # A field whose obstacles cover it is refused when it is made (tests/core/
    # test_tree_nearest.py); a clearance can still inflate them over the last free strip.
    strip = uniform_field((0, 0, 1, 1), 1.0, obstacles=[shapely.box(-1, -1, 2, 0.9)])
    full = FreeSpace(strip, clearance=0.5)
    with pytest.raises(InvalidParameterError, match="no free space"):
        sample_free(full, 10, Sampler.UNIFORM, np.random.default_rng(0))


def test_a_free_space_too_small_to_sample_is_refused_before_drawing(monkeypatch):
    # A 0.1 mm hole in a 10 m field: rejection sampling would need ~1e13 draws (terabytes).
    hole = shapely.box(5.0, 5.0, 5.0001, 5.0001)
    walls = shapely.box(0, 0, 10, 10).difference(hole)
    free = FreeSpace(uniform_field((0, 0, 10, 10), 1.0, obstacles=[walls]))
    assert 0 < free.area < 1e-7
    monkeypatch.setattr(free, "contains", lambda points: pytest.fail("drew points"))
    with pytest.raises(InvalidParameterError, match="crop the bounds") as err:
        sample_free(free, 1000, Sampler.HALTON, np.random.default_rng(0))
    assert err.value.parameter == "samples"


@pytest.mark.parametrize("sampler", [Sampler.UNIFORM, Sampler.HALTON])
def test_small_batches_give_the_same_count_of_free_points(sampler, monkeypatch):
    import core.roadmap.sampling as sampling

    monkeypatch.setattr(sampling, "DRAW_BATCH", 64)
    points = sample_free(FREE, 500, sampler, np.random.default_rng(3))
    assert points.shape == (500, 2) and FREE.contains(points).all()
