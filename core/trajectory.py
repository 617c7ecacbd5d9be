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

from core.cost import CostModel, integrate_segments, piece_counts, point_rates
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

#: Most profile samples evaluated at once: bounds the temporaries of a long path.
CHUNK_SAMPLES = 1 << 17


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
    given). Runs of whole segments of at most :data:`CHUNK_SAMPLES` samples are evaluated at
    a time, so temporaries stay bounded however long the path.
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
    nodes = pieces + 1
    ends = np.cumsum(nodes)
    runs = []
    lo = 0
    while lo < len(a):
        # Whole segments up to the chunk size, and always at least one.
        hi = max(int(np.searchsorted(ends, ends[lo] - nodes[lo] + CHUNK_SAMPLES, "right")),
                 lo + 1)
        runs.append(_sample_segments(field, model, a[lo:hi], delta[lo:hi], length[lo:hi],
                                     pieces[lo:hi]))
        lo = hi
    x, y, speed, rate, step_s, step_time, step_inv = (np.concatenate(column)
                                                      for column in zip(*runs))
    s = np.cumsum(step_s)
    t = np.cumsum(step_time)
    cumulative = np.cumsum(step_inv)
    profile = Profile(s, t, x, y, speed, rate, cumulative)
    duration = float(t[-1])
    invasiveness = float(cumulative[-1])
    totals = Totals(invasiveness, invasiveness + model.time_weight * duration,
                    float(length.sum()), duration)
    return profile, totals


def _sample_segments(field: CrowdField, model: CostModel, a: np.ndarray, delta: np.ndarray,
                     length: np.ndarray, pieces: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-sample position, speed and rate, and the arc length, time and invasiveness that
    accrue just before each sample, for consecutive whole segments."""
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
    ds = (length / pieces)[segment[inner]]
    # Per piece (midpoint rule), then laid on the samples: nothing accrues at a waypoint.
    step_s = np.zeros(len(segment))
    step_time = np.zeros(len(segment))
    step_inv = np.zeros(len(segment))
    after = np.flatnonzero(inner) + 1
    step_s[after] = ds
    step_time[after] = ds / mid_speed
    step_inv[after] = ds / mid_speed * mid_rate
    return x, y, speed, rate, step_s, step_time, step_inv


def _rates(field: CrowdField, model: CostModel, a: np.ndarray, delta: np.ndarray,
           heading: np.ndarray, segment: np.ndarray, fraction: np.ndarray):
    """Position, optimal speed and invasiveness rate at fractions along segments."""
    x = a[segment, 0] + fraction * delta[segment, 0]
    y = a[segment, 1] + fraction * delta[segment, 1]
    xmin, ymin, _, _ = field.bounds
    dx, dy = field.spacing
    rates = point_rates(field.interpolate_grid((x - xmin) / dx, (y - ymin) / dy), model)
    return x, y, rates.speed, rates.rate_along(heading[segment, 0], heading[segment, 1])
