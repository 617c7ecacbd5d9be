"""A path's dense profile (where the robot is, how fast, how invasive) and its totals.

The robot follows a polyline at the optimal speed of the cost model at every point. Each
segment is sampled at both ends and at least every half grid cell; integrals are trapezoid
sums over these samples, so the totals are exactly the integrals of the reported profile.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.cost import CostModel, default_step, optimal_speed
from core.field import CrowdField


@dataclass(frozen=True)
class Totals:
    """Whole-path figures: invasiveness (integral of I dt), objective (invasiveness + lambda *
    duration), length (m) and duration (s)."""

    invasiveness: float
    objective: float
    length: float
    duration: float


@dataclass(frozen=True, eq=False)
class Profile:
    """Samples along a path, each an (m,) array: arc length s (m), time t (s), position x, y
    (m), speed (m/s), invasiveness rate I (per s) and cumulative invasiveness.

    At a waypoint the heading changes, so it is sampled twice (same s and t): once at the end
    of the segment before it, once at the start of the next; ``s`` is non-decreasing.
    """

    s: np.ndarray
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    speed: np.ndarray
    invasiveness_rate: np.ndarray
    invasiveness: np.ndarray


def evaluate_path(
    field: CrowdField, path: np.ndarray, model: CostModel, step: float | None = None
) -> tuple[Profile, Totals]:
    """Profile and totals of following ``path`` (K, 2) m at the model's optimal speed."""
    path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    step = default_step(field) if step is None else step
    a, b = path[:-1], path[1:]
    delta = b - a
    length = np.hypot(delta[:, 0], delta[:, 1])
    keep = length > 0
    a, delta, length = a[keep], delta[keep], length[keep]
    if len(a) == 0:  # start == goal
        zero = np.zeros(1)
        profile = Profile(zero, zero, path[:1, 0].copy(), path[:1, 1].copy(), zero, zero, zero)
        return profile, Totals(0.0, 0.0, 0.0, 0.0)
    pieces = np.maximum(np.ceil(length / step), 1).astype(np.int64)
    nodes = pieces + 1
    segment = np.repeat(np.arange(len(a)), nodes)
    first = np.cumsum(nodes) - nodes
    fraction = (np.arange(int(nodes.sum())) - first[segment]) / pieces[segment]
    x = a[segment, 0] + fraction * delta[segment, 0]
    y = a[segment, 1] + fraction * delta[segment, 1]
    s = np.concatenate([[0.0], np.cumsum(length)[:-1]])[segment] + fraction * length[segment]
    xmin, ymin, _, _ = field.bounds
    dx, dy = field.spacing
    rho, mu_x, mu_y, s2 = field.interpolate_grid((x - xmin) / dx, (y - ymin) / dy)
    speed = optimal_speed(rho, mu_x * mu_x + mu_y * mu_y + s2, model)
    # I = rho (||mu - v u||^2 + s2) with the robot at the optimal speed along the segment.
    rel_x = mu_x - speed * (delta[:, 0] / length)[segment]
    rel_y = mu_y - speed * (delta[:, 1] / length)[segment]
    rate = rho * (rel_x * rel_x + rel_y * rel_y + s2)
    pace = 1.0 / speed
    ds = np.diff(s)
    t = np.concatenate([[0.0], np.cumsum(ds * 0.5 * (pace[:-1] + pace[1:]))])
    dt = np.diff(t)
    cumulative = np.concatenate([[0.0], np.cumsum(dt * 0.5 * (rate[:-1] + rate[1:]))])
    profile = Profile(s, t, x, y, speed, rate, cumulative)
    duration = float(t[-1])
    invasiveness = float(cumulative[-1])
    totals = Totals(invasiveness, invasiveness + model.time_weight * duration, float(s[-1]),
                    duration)
    return profile, totals
