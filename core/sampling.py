"""Seeded samplers of points in free space: uniform random, scrambled Halton, and a lattice.

All randomness comes from a ``numpy.random.Generator`` passed in, so the same seed gives
bit-identical samples. Points are drawn in the bounding box and rejected when blocked.
"""

from __future__ import annotations

import math
from enum import Enum

import numpy as np
from scipy.stats import qmc

from core.errors import InvalidParameterError
from core.obstacles import FreeSpace


class Sampler(str, Enum):
    """How roadmap vertices are placed: ``uniform`` random, ``halton`` (low-discrepancy,
    scrambled with the seed), or ``lattice`` (a square grid, useful as a reference)."""

    UNIFORM = "uniform"
    HALTON = "halton"
    LATTICE = "lattice"


def sample_free(free: FreeSpace, count: int, sampler: Sampler, rng: np.random.Generator) -> np.ndarray:
    """Return about ``count`` free points (exactly ``count`` unless ``lattice``) as (n, 2) m.

    Rejection sampling in the bounds; a lattice uses spacing sqrt(free area / count), so its
    number of free points is close to, not equal to, ``count``.
    """
    if count < 2:
        raise InvalidParameterError(f"samples must be >= 2, got {count}", parameter="samples")
    b = free.bounds
    box_area = (b.xmax - b.xmin) * (b.ymax - b.ymin)
    if free.area <= 1e-12 * box_area:
        raise InvalidParameterError(
            "there is no free space: the (inflated) obstacles cover the whole field; reduce the "
            "clearance or the obstacles", parameter="clearance")
    if sampler is Sampler.LATTICE:
        return _lattice(free, count)
    accept = free.area / box_area
    if sampler is Sampler.HALTON:
        engine = qmc.Halton(d=2, scramble=True, seed=rng)
        draw = engine.random
    else:
        draw = lambda k: rng.random((k, 2))  # noqa: E731
    chosen: list[np.ndarray] = []
    have = 0
    while have < count:
        want = count - have
        batch = draw(int(math.ceil(want / accept * 1.05)) + 16)
        points = np.column_stack(
            [b.xmin + batch[:, 0] * (b.xmax - b.xmin), b.ymin + batch[:, 1] * (b.ymax - b.ymin)]
        )
        points = points[free.contains(points)][:want]
        chosen.append(points)
        have += len(points)
    return np.concatenate(chosen)


def _lattice(free: FreeSpace, count: int) -> np.ndarray:
    b = free.bounds
    spacing = math.sqrt(free.area / count)
    nx = max(int(round((b.xmax - b.xmin) / spacing)) + 1, 2)
    ny = max(int(round((b.ymax - b.ymin) / spacing)) + 1, 2)
    x, y = np.meshgrid(np.linspace(b.xmin, b.xmax, nx), np.linspace(b.ymin, b.ymax, ny))
    points = np.column_stack([x.ravel(), y.ravel()])
    return points[free.contains(points)]
