"""A path's dense profile (where the robot is, how fast, how invasive) and its totals.

The robot follows a polyline at the optimal speed of the cost model at every point. Each
segment is cut into pieces of at most half a grid cell, exactly as roadmap arcs are, and the
profile is reported at the piece ends. Time and cumulative invasiveness at each sample are
the integrals up to it by the same midpoint rule that costs arcs, so a plan's totals agree
with the matrix and tree figures of the same path, and the totals are the profile's last
cumulative values.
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
    of the segment before it, once at the start of the next; ``s`` is non-decreasing. ``t``
    and ``invasiveness`` are the integrals of pace and of I dt up to each sample.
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
    # Piece midpoints: half a piece after every node except each segment's last one.
    inner = np.ones(len(segment), dtype=bool)
    inner[first + pieces] = False
    midpoint = fraction[inner] + 0.5 / pieces[segment[inner]]
    heading = delta / length[:, None]
    x, y, speed, rate = _rates(field, model, a, delta, heading, segment, fraction)
    _, _, mid_speed, mid_rate = _rates(field, model, a, delta, heading, segment[inner],
                                       midpoint)
    s = np.concatenate([[0.0], np.cumsum(length)[:-1]])[segment] + fraction * length[segment]
    ds = (length / pieces)[segment[inner]]
    # Per piece (midpoint rule), then laid on the samples: nothing accrues at a waypoint.
    step_time = np.zeros(len(segment))
    step_inv = np.zeros(len(segment))
    after = np.flatnonzero(inner) + 1
    step_time[after] = ds / mid_speed
    step_inv[after] = ds / mid_speed * mid_rate
    t = np.cumsum(step_time)
    cumulative = np.cumsum(step_inv)
    profile = Profile(s, t, x, y, speed, rate, cumulative)
    duration = float(t[-1])
    invasiveness = float(cumulative[-1])
    totals = Totals(invasiveness, invasiveness + model.time_weight * duration, float(s[-1]),
                    duration)
    return profile, totals


def _rates(field: CrowdField, model: CostModel, a: np.ndarray, delta: np.ndarray,
           heading: np.ndarray, segment: np.ndarray, fraction: np.ndarray):
    """Position, optimal speed and invasiveness rate at fractions along segments."""
    x = a[segment, 0] + fraction * delta[segment, 0]
    y = a[segment, 1] + fraction * delta[segment, 1]
    xmin, ymin, _, _ = field.bounds
    dx, dy = field.spacing
    rho, mu_x, mu_y, s2 = field.interpolate_grid((x - xmin) / dx, (y - ymin) / dy)
    speed = optimal_speed(rho, mu_x * mu_x + mu_y * mu_y + s2, model)
    # I = rho (||mu - v u||^2 + s2) with the robot at the optimal speed along the segment.
    rel_x = mu_x - speed * heading[segment, 0]
    rel_y = mu_y - speed * heading[segment, 1]
    return x, y, speed, rho * (rel_x * rel_x + rel_y * rel_y + s2)
