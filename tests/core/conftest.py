"""Fields shared by the core tests: small, smooth, with closed forms where possible."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from core import CrowdField


def grid_coordinates(bounds, shape):
    """Node coordinates (X, Y) of a (ny, nx) grid spanning ``bounds`` inclusively."""
    xmin, ymin, xmax, ymax = bounds
    ny, nx = shape
    return np.meshgrid(np.linspace(xmin, xmax, nx), np.linspace(ymin, ymax, ny))


def vortex_field(shape=(41, 41), obstacles=()) -> CrowdField:
    """A crowd circling (5, 5) at up to 1 m/s, density 1, variance 0.25, on 10 m x 10 m."""
    bounds = (0.0, 0.0, 10.0, 10.0)
    x, y = grid_coordinates(bounds, shape)
    dx, dy = x - 5.0, y - 5.0
    r = np.hypot(dx, dy)
    speed = np.tanh(r)  # smooth core, unit speed further out
    with np.errstate(invalid="ignore", divide="ignore"):
        ux = np.where(r > 0, -dy / r, 0.0)
        uy = np.where(r > 0, dx / r, 0.0)
    ones = np.ones(shape)
    return CrowdField.from_grids(bounds, ones, speed * ux, speed * uy, 0.25 * ones, obstacles)


def blob_field(shape=(41, 41), obstacles=()) -> CrowdField:
    """A standing crowd, denser around (5, 5): rho = 0.5 + exp(-r^2 / 2), variance 1."""
    bounds = (0.0, 0.0, 10.0, 10.0)
    x, y = grid_coordinates(bounds, shape)
    rho = 0.5 + np.exp(-((x - 5.0) ** 2 + (y - 5.0) ** 2) / 2.0)
    zeros = np.zeros(shape)
    return CrowdField.from_grids(bounds, rho, zeros, zeros, np.ones(shape), obstacles)


@pytest.fixture
def vortex() -> CrowdField:
    return vortex_field()


@pytest.fixture
def blob() -> CrowdField:
    return blob_field()


@pytest.fixture
def walled_blob() -> CrowdField:
    """The blob with a wall across x = 5 that leaves a gap at the top."""
    wall = shapely.box(4.8, 0.0, 5.2, 7.5)
    return blob_field(obstacles=[wall])


#: The obstacle of :func:`east_flow_field`.
EAST_BOX = shapely.box(4.0, 2.0, 6.0, 8.0)


def east_flow_field(obstacles=(EAST_BOX,)) -> CrowdField:
    """A uniform crowd walking east (density 1, velocity (1, 0) m/s, variance 0.25) on an
    11 x 11 grid over 10 m x 10 m, with a box (4, 2)-(6, 8) in the middle: plans against
    the flow swing round the box, and refinement (local) often leaves the social path
    shorter than the naive one."""
    ones = np.ones((11, 11))
    return CrowdField.from_grids((0, 0, 10, 10), ones, ones, 0 * ones, 0.25 * ones,
                                 list(obstacles))


def assert_one_baseline(social, naive) -> None:
    """The baseline laws between the social and the naive answer of the same request: the
    naive answer is the social answer's baseline (path and totals), it is no longer than the
    social answer, and both report it as their baseline."""
    assert naive.totals.length <= social.totals.length
    assert social.baseline.length <= social.totals.length
    np.testing.assert_array_equal(naive.path, social.baseline_path)
    assert naive.totals == social.baseline
    np.testing.assert_array_equal(naive.baseline_path, social.baseline_path)
    assert naive.baseline == social.baseline
