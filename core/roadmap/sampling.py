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
from core.roadmap.free_space import FreeSpace

#: Most candidate points drawn in the bounding box for one roadmap: sampling a free space
#: that is a sliver of its bounds is refused rather than allowed to take without limit.
MAX_DRAWS = 1 << 24

#: Most candidates drawn and tested at once (bounds the temporaries, about 16 MB).
DRAW_BATCH = 1 << 20


class Sampler(str, Enum):
    """How roadmap vertices are placed: ``uniform`` random, ``halton`` (low-discrepancy,
    scrambled with the seed), or ``lattice`` (a square grid, useful as a reference)."""

    UNIFORM = "uniform"
    HALTON = "halton"
    LATTICE = "lattice"


def sample_free(free: FreeSpace, count: int, sampler: Sampler, rng: np.random.Generator) -> np.ndarray:
    """Return about ``count`` free points (exactly ``count`` unless ``lattice``) as (n, 2) m.

    Rejection sampling in the bounds, in batches of at most :data:`DRAW_BATCH` candidates;
    a lattice uses spacing sqrt(free area / count), so its number of free points is close
    to, not equal to, ``count``. Raises InvalidParameterError when the free space is so small
    a part of the bounds that ``count`` points would take more than :data:`MAX_DRAWS`
    candidates (expected, or actually drawn).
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
    if count / accept > MAX_DRAWS:
        raise _too_small(free, count, accept, count / accept)
    if sampler is Sampler.HALTON:
        engine = qmc.Halton(d=2, scramble=True, seed=rng)
        draw = engine.random
    else:
        draw = lambda k: rng.random((k, 2))  # noqa: E731
    chosen: list[np.ndarray] = []
    have = drawn = 0
    while have < count:
        if drawn > 2 * MAX_DRAWS:  # far beyond the expectation: the area estimate misled
            raise _too_small(free, count, accept, drawn)
        want = count - have
        size = min(int(math.ceil(want / accept * 1.05)) + 16, DRAW_BATCH)
        batch = draw(size)
        drawn += size
        points = np.column_stack(
            [b.xmin + batch[:, 0] * (b.xmax - b.xmin), b.ymin + batch[:, 1] * (b.ymax - b.ymin)]
        )
        points = points[free.contains(points)][:want]
        chosen.append(points)
        have += len(points)
    return np.concatenate(chosen)


def _too_small(free: FreeSpace, count: int, accept: float,
               draws: float) -> InvalidParameterError:
    b = free.bounds
    return InvalidParameterError(
        f"the free space ({free.area:.3g} m^2) is only {accept:.3g} of the field's bounds "
        f"({(b.xmax - b.xmin):.3g} m x {(b.ymax - b.ymin):.3g} m): {count} samples would take "
        f"about {draws:.3g} random draws, more than the {MAX_DRAWS} allowed; crop the bounds "
        "to where the robot can go, shrink the obstacles or the clearance, or ask for fewer "
        "samples", parameter="samples", free_fraction=accept, maximum=MAX_DRAWS)


def _lattice(free: FreeSpace, count: int) -> np.ndarray:
    b = free.bounds
    spacing = math.sqrt(free.area / count)
    nx = max(int(round((b.xmax - b.xmin) / spacing)) + 1, 2)
    ny = max(int(round((b.ymax - b.ymin) / spacing)) + 1, 2)
    x, y = np.meshgrid(np.linspace(b.xmin, b.xmax, nx), np.linspace(b.ymin, b.ymax, ny))
    points = np.column_stack([x.ravel(), y.ravel()])
    return points[free.contains(points)]
