"""A path's dense profile (where the robot is, how fast, how invasive) and its totals.

The robot follows a polyline at the optimal speed of the cost model at every point. Each
segment is cut into pieces of at most half a grid cell, exactly as roadmap arcs are, and the
profile is reported at the piece ends. Time and cumulative invasiveness at each sample are
the integrals up to it by the same midpoint rule that costs arcs, so a plan's totals agree
with the matrix and tree figures of the same path, and the totals are the profile's last
cumulative values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from core.cost.model import (
    CostModel,
    _segment_integral,
    field_values,
    grid_arguments,
    model_arguments,
    per_metre_along,
    segment_pieces,
    speed_and_base,
)
from core.errors import InvalidParameterError
from core.field.crowd import CrowdField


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
        max_points = _points_wanted(max_points)
        count = len(self.s)
        length = float(self.s[-1])
        if count <= 2 or length <= 0:
            return self
        return Profile(*_sampled_rows(self.s, self.t, self.x, self.y, self.speed,
                                      self.invasiveness_rate, self.invasiveness, max_points,
                                      0.0 if spacing is None else float(spacing)))


@njit(nogil=True, cache=True)
def _sampled_rows(s, t, x, y, speed, rate, cumulative, max_points,
                  spacing):  # pragma: no cover - compiled
    """(7, kept) rows of the profile columns at :func:`_nearest_samples`' indices, gathered
    in one compiled call (stacking and taking in numpy cost a plan answer 20 us)."""
    keep = _nearest_samples(s, max_points, spacing)
    out = np.empty((7, keep.shape[0]))
    for j in range(keep.shape[0]):
        i = keep[j]
        out[0, j] = s[i]
        out[1, j] = t[i]
        out[2, j] = x[i]
        out[3, j] = y[i]
        out[4, j] = speed[i]
        out[5, j] = rate[i]
        out[6, j] = cumulative[i]
    return out


@njit(nogil=True, cache=True, error_model="numpy")
def _nearest_samples(s, max_points, spacing):  # pragma: no cover - compiled
    """Indices, increasing and distinct, of the sample of arc lengths ``s`` (non-decreasing)
    nearest each wanted arc length: every ``spacing`` m and the end, if that needs no more
    than ``max_points``, else ``max_points`` evenly spread; the first and last always."""
    count = s.shape[0]
    length = s[count - 1]
    if spacing > 0 and length / spacing <= max_points - 1:
        wanted = int(math.ceil(length / spacing))  # 0, spacing, ... below length, then length
        gap = spacing
    else:
        wanted = max_points - 1
        gap = length / wanted
    keep = np.empty(wanted + 2, dtype=np.int64)
    keep[0] = 0
    kept = 1
    right = 1
    for w in range(1, wanted + 1):
        target = length if w == wanted else w * gap
        while right < count - 1 and s[right] < target:  # first sample at or past target
            right += 1
        index = right - 1 if target - s[right - 1] <= s[right] - target else right
        if index > keep[kept - 1]:
            keep[kept] = index
            kept += 1
    if keep[kept - 1] != count - 1:
        keep[kept] = count - 1
        kept += 1
    return keep[:kept]


#: Profile samples a plan answer carries unless asked otherwise: enough for a robot's
#: controller to follow speed and position along a room-sized path.
DEFAULT_PROFILE_POINTS = 200


def _points_wanted(max_points: int | None) -> int:
    """The number of profile points asked for (default :data:`DEFAULT_PROFILE_POINTS`);
    InvalidParameterError naming ``profile.max_points`` below 2."""
    max_points = DEFAULT_PROFILE_POINTS if max_points is None else int(max_points)
    if max_points < 2:
        raise InvalidParameterError(
            f"a profile needs at least 2 points (its first and last), got {max_points}",
            parameter="profile.max_points")
    return max_points


def path_totals(field: CrowdField, path: np.ndarray, model: CostModel) -> Totals:
    """The totals of following ``path`` (K, 2) m at the model's optimal speed, without its
    profile: the sums of its segments' integrals as arcs are integrated
    (:func:`core.cost.model.integrate_segments`), in one compiled pass; the figures
    :func:`evaluate_path` reports, up to the order of summation."""
    path = np.ascontiguousarray(path, dtype=np.float64).reshape(-1, 2)
    if len(path) < 2:
        return Totals(0.0, 0.0, 0.0, 0.0)
    invasiveness, duration, length = _path_sums(*grid_arguments(field, None), path,
                                                *model_arguments(model))
    return Totals(invasiveness, invasiveness + model.time_weight * duration, length, duration)


def evaluate_path(
    field: CrowdField, path: np.ndarray, model: CostModel, step: float | None = None
) -> tuple[Profile, Totals]:
    """Profile and totals of following ``path`` (K, 2) m at the model's optimal speed.

    Segments are cut into pieces as arcs are (:func:`core.cost.model.piece_counts`, ``step`` m if
    given); one compiled pass fills every sample's columns and their running integrals, so
    the cost is a few nanoseconds per sample however many segments the path has.
    """
    path = np.ascontiguousarray(path, dtype=np.float64).reshape(-1, 2)
    rows, length = _profile_rows(*grid_arguments(field, step), path, *model_arguments(model),
                                 0, 0.0)
    profile = _profile_of(rows, path)
    if rows.shape[1] == 0:  # start == goal
        return profile, Totals(0.0, 0.0, 0.0, 0.0)
    duration = float(profile.t[-1])
    invasiveness = float(profile.invasiveness[-1])
    return profile, Totals(invasiveness, invasiveness + model.time_weight * duration, length,
                           duration)


def sampled_path_profile(field: CrowdField, path: np.ndarray, model: CostModel,
                         max_points: int | None = None, spacing: float | None = None) -> Profile:
    """``evaluate_path(field, path, model)[0].sampled(max_points, spacing)``, the same
    samples bit for bit, without the dense profile: the field is read at every piece's
    midpoint (the integrals need them all) but only at the kept piece ends, and only the kept
    samples are stored (200 points of a 614-sample path: 76-82 against 106-110 us)."""
    path = np.ascontiguousarray(path, dtype=np.float64).reshape(-1, 2)
    rows, _ = _profile_rows(*grid_arguments(field, None), path, *model_arguments(model),
                            _points_wanted(max_points), 0.0 if spacing is None else float(spacing))
    return _profile_of(rows, path)


def _profile_of(rows: np.ndarray, path: np.ndarray) -> Profile:
    """The Profile of :func:`_profile_rows`' rows; one zero sample at the start if there are
    none (a path that never leaves its start)."""
    if rows.shape[1] == 0:
        zero = np.zeros(1)
        return Profile(zero, zero, path[:1, 0].copy(), path[:1, 1].copy(), zero, zero, zero)
    return Profile(*rows)


@njit(nogil=True, cache=True, error_model="numpy")
def _profile_rows(cells, nx, ny, xmin, ymin, dx, dy, step, path, min_speed, speed_cap,
                  time_weight, max_points, spacing):  # pragma: no cover - compiled
    """(7, samples) rows s, t, x, y, speed, rate, cumulative invasiveness of the polyline
    ``path``, and its length (m). Each segment of positive length is cut into m pieces
    sampled at their ends (m + 1 samples, the waypoints twice); a piece accrues by the
    midpoint rule, as arcs do, on the sample that ends it; nothing accrues at a waypoint.

    ``max_points`` > 0 keeps only the samples :meth:`Profile.sampled` would keep (chosen by
    :func:`_nearest_samples` from the arc lengths, which need no field values), and reads
    the field at no other piece end."""
    s = _arc_lengths(path, dx, dy, step)
    total = s.shape[0]
    if max_points > 0 and total > 2:
        keep = _nearest_samples(s, max_points, spacing)
    else:
        keep = np.arange(total)
    out = np.empty((7, keep.shape[0]))
    i = 0  # the sample
    j = 0  # the next kept sample
    t = 0.0
    cumulative = 0.0
    path_length = 0.0
    for k in range(path.shape[0] - 1):
        ax = path[k, 0]
        ay = path[k, 1]
        delta_x = path[k + 1, 0] - ax
        delta_y = path[k + 1, 1] - ay
        length = math.hypot(delta_x, delta_y)
        if not length > 0:
            continue
        path_length += length
        m = segment_pieces(delta_x, delta_y, length, dx, dy, step)
        ux = delta_x / length
        uy = delta_y / length
        ds = length / m
        for p in range(2 * m + 1):  # even p: a sample at p / 2m; odd p: a piece's midpoint
            if p % 2 == 0:
                if p > 0:
                    i += 1
                if j >= keep.shape[0] or keep[j] != i:
                    continue
            f = p / (2.0 * m)
            x = ax + f * delta_x
            y = ay + f * delta_y
            rho, mu_x, mu_y, s2 = field_values(cells, nx, ny, (x - xmin) / dx, (y - ymin) / dy)
            speed, base = speed_and_base(rho, mu_x, mu_y, s2, min_speed, speed_cap,
                                         time_weight)
            rate = max(speed * per_metre_along(base, rho, mu_x, mu_y, ux, uy), 0.0)
            if p % 2 == 1:  # the piece's figures accrue on the sample that ends it
                t += ds / speed
                cumulative += ds / speed * rate
                continue
            out[0, j] = s[i]
            out[1, j] = t
            out[2, j] = x
            out[3, j] = y
            out[4, j] = speed
            out[5, j] = rate
            out[6, j] = cumulative
            j += 1
        i += 1
    return out, path_length


@njit(nogil=True, cache=True, error_model="numpy")
def _arc_lengths(path, dx, dy, step):  # pragma: no cover - compiled
    """Arc length s (m) of every sample of :func:`_profile_rows`: m + 1 samples for each
    segment of positive length cut into m pieces, s growing by a piece's length at each."""
    total = 0
    for k in range(path.shape[0] - 1):
        delta_x = path[k + 1, 0] - path[k, 0]
        delta_y = path[k + 1, 1] - path[k, 1]
        length = math.hypot(delta_x, delta_y)
        if length > 0:
            total += segment_pieces(delta_x, delta_y, length, dx, dy, step) + 1
    out = np.empty(total)
    i = 0
    s = 0.0
    for k in range(path.shape[0] - 1):
        delta_x = path[k + 1, 0] - path[k, 0]
        delta_y = path[k + 1, 1] - path[k, 1]
        length = math.hypot(delta_x, delta_y)
        if not length > 0:
            continue
        m = segment_pieces(delta_x, delta_y, length, dx, dy, step)
        ds = length / m
        out[i] = s
        for _ in range(m):
            s += ds
            i += 1
            out[i] = s
        i += 1
    return out


@njit(nogil=True, cache=True, error_model="numpy")
def _path_sums(cells, nx, ny, xmin, ymin, dx, dy, step, path, min_speed, speed_cap,
               time_weight):  # pragma: no cover - compiled
    """(invasiveness, duration s, length m) of the polyline ``path``: its segments' arc
    integrals (:func:`core.cost.model._segment_integral`), summed in order."""
    invasiveness = 0.0
    duration = 0.0
    length = 0.0
    for k in range(path.shape[0] - 1):
        segment, time, forward, _ = _segment_integral(
            cells, nx, ny, xmin, ymin, dx, dy, step, path[k, 0], path[k, 1], path[k + 1, 0],
            path[k + 1, 1], min_speed, speed_cap, time_weight)
        invasiveness += forward
        duration += time
        length += segment
    return invasiveness, duration, length
