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
