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

from numba import njit

from core.cost import (CostModel, field_values, grid_arguments, integrate_segments,
                       model_arguments, piece_counts, speed_at)
from core.errors import InvalidParameterError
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


    def sampled(self, max_points: int | None = None, spacing: float | None = None) -> "Profile":
        """At most ``max_points`` of these samples (default :data:`DEFAULT_PROFILE_POINTS`),
        spread evenly in arc length, or about ``spacing`` m apart if that needs no more.

        The samples kept are samples of this profile, so their times and cumulative
        invasiveness stay the exact integrals up to them, and the first and last are always
        kept: the last still carries the path's totals. Never finer than the integration
        pieces (half a grid cell).
        """
        max_points = DEFAULT_PROFILE_POINTS if max_points is None else int(max_points)
        if max_points < 2:
            raise InvalidParameterError(
                f"a profile needs at least 2 points (its first and last), got {max_points}",
                parameter="profile.max_points")
        count = len(self.s)
        length = float(self.s[-1])
        if count <= 2 or length <= 0:
            return self
        if spacing is not None and length / spacing <= max_points - 1:
            wanted = np.append(np.arange(0.0, length, spacing), length)
        else:
            wanted = np.linspace(0.0, length, max_points)
        # The sample nearest each wanted arc length.
        right = np.clip(np.searchsorted(self.s, wanted), 1, count - 1)
        nearer_left = (wanted - self.s[right - 1]) <= (self.s[right] - wanted)
        keep = np.unique(np.concatenate([[0], right - nearer_left, [count - 1]]))
        return Profile(*(np.take(column, keep) for column in (
            self.s, self.t, self.x, self.y, self.speed, self.invasiveness_rate,
            self.invasiveness)))


#: Profile samples a plan answer carries unless asked otherwise: enough for a robot's
#: controller to follow speed and position along a room-sized path.
DEFAULT_PROFILE_POINTS = 200

def path_totals(field: CrowdField, path: np.ndarray, model: CostModel) -> Totals:
    """The totals of following ``path`` (K, 2) m at the model's optimal speed, without its
    profile: the sums of its segments' integrals (one compiled pass), the same figures
    :func:`evaluate_path` reports up to the order of summation."""
    path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    if len(path) < 2:
        return Totals(0.0, 0.0, 0.0, 0.0)
    c = integrate_segments(field, path[:-1], path[1:], model)
    invasiveness = float(c.invasiveness_forward.sum())
    duration = float(c.duration.sum())
    return Totals(invasiveness, invasiveness + model.time_weight * duration,
                  float(c.length.sum()), duration)


def evaluate_path(
    field: CrowdField, path: np.ndarray, model: CostModel, step: float | None = None
) -> tuple[Profile, Totals]:
    """Profile and totals of following ``path`` (K, 2) m at the model's optimal speed.

    Segments are cut into pieces as arcs are (:func:`core.cost.piece_counts`, ``step`` m if
    given); one compiled pass fills every sample's columns, so the cost is a few
    nanoseconds per sample however many segments the path has.
    """
    path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    a, b = path[:-1], path[1:]
    delta = b - a
    length = np.hypot(delta[:, 0], delta[:, 1])
    keep = length > 0
    a, delta, length = a[keep], delta[keep], length[keep]
    if len(a) == 0:  # start == goal
        zero = np.zeros(1)
        profile = Profile(zero, zero, path[:1, 0].copy(), path[:1, 1].copy(), zero, zero, zero)
        return profile, Totals(0.0, 0.0, 0.0, 0.0)
    pieces = piece_counts(field, delta, step)
    columns = np.empty((_COLUMNS, int(pieces.sum() + len(pieces))))
    cells, nx, ny, xmin, ymin, dx, dy, _ = grid_arguments(field, step)
    _sample_path(cells, nx, ny, xmin, ymin, dx, dy, np.ascontiguousarray(a),
                 np.ascontiguousarray(delta), length, pieces, *model_arguments(model), columns)
    x, y, speed, rate, step_s, step_time, step_inv = columns
    s = np.cumsum(step_s)
    t = np.cumsum(step_time)
    cumulative = np.cumsum(step_inv)
    profile = Profile(s, t, x, y, speed, rate, cumulative)
    duration = float(t[-1])
    invasiveness = float(cumulative[-1])
    totals = Totals(invasiveness, invasiveness + model.time_weight * duration,
                    float(length.sum()), duration)
    return profile, totals


#: Rows _sample_path fills: x, y, speed, rate at each sample, and the arc length, time and
#: invasiveness that accrue just before it.
_COLUMNS = 7


@njit(nogil=True, cache=True)
def _sample_path(cells, nx, ny, xmin, ymin, dx, dy, a, delta, length, pieces, min_speed,
                 speed_cap, time_weight, out):  # pragma: no cover - compiled
    """Fill ``out`` (7, samples) for consecutive segments a[k] -> a[k] + delta[k], each cut
    into pieces[k] equal pieces sampled at their ends (so pieces[k] + 1 samples, the
    waypoints twice). A piece accrues by the midpoint rule, as in arc costs; nothing
    accrues at a waypoint."""
    i = 0
    for k in range(a.shape[0]):
        m = pieces[k]
        ux = delta[k, 0] / length[k]
        uy = delta[k, 1] / length[k]
        ds = length[k] / m
        for p in range(2 * m + 1):  # even p: a sample at p / 2m; odd p: a piece's midpoint
            f = p / (2.0 * m)
            x = a[k, 0] + f * delta[k, 0]
            y = a[k, 1] + f * delta[k, 1]
            rho, mu_x, mu_y, s2 = field_values(cells, nx, ny, (x - xmin) / dx, (y - ymin) / dy)
            mean_square = mu_x * mu_x + mu_y * mu_y + s2
            speed = speed_at(rho, mean_square, min_speed, speed_cap, time_weight)
            inverse = 1.0 / speed
            per_metre = (rho * (mean_square * inverse + speed)
                         - 2.0 * (rho * mu_x * ux + rho * mu_y * uy))
            rate = max(speed * per_metre, 0.0)
            if p % 2 == 1:  # the piece's figures accrue on the sample that ends it
                out[4, i + 1] = ds
                out[5, i + 1] = ds / speed
                out[6, i + 1] = ds / speed * rate
                continue
            if p > 0:
                i += 1
            out[0, i] = x
            out[1, i] = y
            out[2, i] = speed
            out[3, i] = rate
            if p == 0:
                out[4, i] = 0.0
                out[5, i] = 0.0
                out[6, i] = 0.0
        i += 1
