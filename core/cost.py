"""Invasiveness, the robot's optimal speed, and vectorised integration along segments.

Model (Kiss et al., "Minimally Invasive Social Navigation", ACRA 2019): a robot moving with
velocity v through a crowd of density rho, mean velocity mu and scalar velocity variance s2
disturbs it at the rate I = rho (||mu - v||^2 + s2). A plan minimises the integral of
(I + lambda) dt with lambda >= 0 an optional time weight. Moving at speed v along unit
direction u costs per metre

    f(v) = (rho (||mu||^2 + s2) + lambda) / v + rho v - 2 rho mu.u,

which is convex in v with minimiser sqrt(||mu||^2 + s2 + lambda / rho), clamped to the
robot's speed limits. The direction enters only through the flux term rho mu.u, so one pass
over the sample points of a segment gives the costs of both of its directions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from core.errors import InvalidParameterError
from core.field import CrowdField

#: Default lowest robot speed (m/s). Positive so that durations stay finite where the crowd
#: is still and calm (there v* = sqrt(||mu||^2 + s2) = 0 would mean never arriving).
DEFAULT_MIN_SPEED = 0.05

#: Slowest speed a model may allow (m/s): below it, time and cost per metre overflow.
MIN_SPEED_FLOOR = 1e-3

#: Samples per chunk when integrating many segments: bounds temporaries to roughly 60 MB.
CHUNK_SAMPLES = 1 << 18

#: Batches with at most this many samples are integrated in one ragged pass.
RAGGED_SAMPLES = 1 << 15


@dataclass(frozen=True)
class CostModel:
    """How the robot may move and what it pays: speed limits (m/s) and time weight lambda.

    ``max_speed=None`` means unbounded (allowed only with ``time_weight == 0``).
    ``time_weight`` is in units of the invasiveness rate (people m^-2 * m^2 s^-2), so the
    objective integral of (I + lambda) dt adds lambda per second of travel; 0 gives the
    paper's objective.
    """

    min_speed: float = DEFAULT_MIN_SPEED
    max_speed: float | None = None
    time_weight: float = 0.0

    def token(self) -> str:
        """Canonical text of the model, for cache keys."""
        return f"vmin={self.min_speed!r};vmax={self.max_speed!r};lambda={self.time_weight!r}"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min_speed) and self.min_speed >= MIN_SPEED_FLOOR):
            raise InvalidParameterError(
                f"min_speed must be a finite speed >= {MIN_SPEED_FLOOR:g} m/s, got "
                f"{self.min_speed}", parameter="min_speed",
            )
        if self.max_speed is not None and not (
            math.isfinite(self.max_speed) and self.max_speed >= self.min_speed
        ):
            raise InvalidParameterError(
                f"max_speed must be finite and >= min_speed ({self.min_speed} m/s), or null for "
                f"no limit; got {self.max_speed}",
                parameter="max_speed",
            )
        if not (math.isfinite(self.time_weight) and self.time_weight >= 0):
            raise InvalidParameterError(
                f"time_weight must be a finite number >= 0, got {self.time_weight}",
                parameter="time_weight",
            )
        if self.time_weight > 0 and self.max_speed is None:
            raise InvalidParameterError(
                "a time_weight > 0 needs a max_speed: where the crowd is empty, time would be "
                "the only cost and the optimal speed would be unbounded",
                parameter="max_speed",
            )

    @property
    def speed_cap(self) -> float:
        return math.inf if self.max_speed is None else float(self.max_speed)


def optimal_speed(density: np.ndarray, mean_square_speed: np.ndarray, model: CostModel) -> np.ndarray:
    """Speed (m/s) minimising the per-metre cost, given rho (1/m^2) and ||mu||^2 + s2 (m^2/s^2).

    Unclamped it is sqrt(||mu||^2 + s2 + lambda / rho); where rho = 0 its limit is used
    (unbounded if lambda > 0, so max_speed; else sqrt(||mu||^2 + s2)); then clamped to the
    speed limits.
    """
    density = np.asarray(density, dtype=np.float64)
    lam = model.time_weight
    if lam > 0:
        with np.errstate(divide="ignore"):
            extra = np.where(density > 0, lam / np.where(density > 0, density, 1.0), np.inf)
        squared = mean_square_speed + extra
    else:
        squared = mean_square_speed
    return np.clip(np.sqrt(squared), model.min_speed, model.speed_cap)


def invasiveness_rate(
    density: np.ndarray, velocity: np.ndarray, variance: np.ndarray, robot_velocity: np.ndarray
) -> np.ndarray:
    """I = rho (||mu - v||^2 + s2) for arrays of field values and robot velocities (N, 2) m/s."""
    relative = np.asarray(velocity) - np.asarray(robot_velocity)
    return np.asarray(density) * (np.sum(relative**2, axis=-1) + np.asarray(variance))


class PointRates(NamedTuple):
    """Direction-free per-metre terms at sample points, for the optimal speed.

    ``speed`` m/s; ``base`` rho (||mu||^2 + s2) / v + rho v (invasiveness per metre without
    the flux term); ``pace`` 1/v (s/m); ``flux_x``, ``flux_y`` rho mu. Invasiveness per metre
    along unit u is base - 2 flux.u, the rate I is the speed times that, and the objective
    adds lambda * pace per metre.
    """

    speed: np.ndarray
    base: np.ndarray
    pace: np.ndarray
    flux_x: np.ndarray
    flux_y: np.ndarray

    def rate_along(self, ux: np.ndarray, uy: np.ndarray) -> np.ndarray:
        """I (per s) of the robot at the optimal speed along unit directions (ux, uy):
        v (base - 2 flux.u) = rho (||mu - v u||^2 + s2), clipped at 0 against rounding."""
        per_metre = self.base - 2.0 * (self.flux_x * ux + self.flux_y * uy)
        return np.maximum(self.speed * per_metre, 0.0)


def point_rates(values: np.ndarray, model: CostModel) -> PointRates:
    """Per-metre terms from interpolated field values (4, N): rho, mu_x, mu_y, s2."""
    rho, mu_x, mu_y, s2 = values
    mean_square = mu_x * mu_x + mu_y * mu_y + s2
    speed = optimal_speed(rho, mean_square, model)
    pace = 1.0 / speed
    base = rho * (mean_square * pace + speed)
    return PointRates(speed, base, pace, rho * mu_x, rho * mu_y)


class SegmentCosts(NamedTuple):
    """Integrals over straight segments a -> b (forward) and b -> a (backward), each (E,).

    length m; duration s (the same both ways); invasiveness = integral of I dt; objective =
    invasiveness + lambda * duration.
    """

    length: np.ndarray
    duration: np.ndarray
    invasiveness_forward: np.ndarray
    invasiveness_backward: np.ndarray
    objective_forward: np.ndarray
    objective_backward: np.ndarray


def default_step(field: CrowdField) -> float:
    """A length scale of the integration (m): half the finer grid spacing."""
    return 0.5 * min(field.spacing)


def piece_counts(field: CrowdField, delta: np.ndarray, step: float | None = None) -> np.ndarray:
    """Equal pieces (>= 1) to cut each segment (E, 2) m into for the midpoint rule.

    By default a piece spans at most half a grid cell along each axis: the number of
    pieces is the segment's length measured in half cells, so it follows the grid's
    resolution in each direction and is bounded by the grid's size (a segment within the
    bounds crosses at most about 2 (nx + ny) half cells, however thin the cells are one
    way). An explicit ``step`` (m) cuts pieces of at most that length instead.

    Accuracy, measured against a 200x finer integration: below 0.06 % per segment on smooth
    fields (a vortex and a density blob on 0.1 m cells). On rough fields (independent random
    values at every node, mean speeds near 1 m/s) about 1-2 % summed over thousands of
    segments, and up to tens of percent on single short segments where the optimal speed
    changes several-fold inside one cell: give such fields a finer grid, or pass ``step``.
    """
    delta = np.asarray(delta, dtype=np.float64).reshape(-1, 2)
    if step is None:
        dx, dy = field.spacing
        halves = np.hypot(delta[:, 0] / (0.5 * dx), delta[:, 1] / (0.5 * dy))
    else:
        halves = np.hypot(delta[:, 0], delta[:, 1]) / float(step)
    return np.maximum(np.ceil(halves), 1).astype(np.int64)


def integrate_segments(
    field: CrowdField,
    a: np.ndarray,
    b: np.ndarray,
    model: CostModel,
    step: float | None = None,
) -> SegmentCosts:
    """Integrate invasiveness, duration and objective along all segments a[k] -> b[k] at once.

    a, b are (E, 2) arrays of points in metres. Each segment is split into equal pieces
    (:func:`piece_counts`: half a grid cell, or ``step`` m) evaluated at their midpoints.
    Large batches integrate segments with the same number of pieces together as one
    rectangular array, in chunks of at most :data:`CHUNK_SAMPLES` samples (a segment with
    more pieces than that is integrated in runs of pieces), so memory stays bounded; small
    ones (a query's links, a path) in one ragged pass, which has less overhead. Degenerate
    segments cost 0.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
    delta = b - a
    length = np.hypot(delta[:, 0], delta[:, 1])
    pieces = piece_counts(field, delta, step)
    # Grid units: x_grid = (a_x - xmin) / dx + t * delta_x / dx.
    xmin, ymin, _, _ = field.bounds
    dx, dy = field.spacing
    origin = np.column_stack([(a[:, 0] - xmin) / dx, (a[:, 1] - ymin) / dy])
    span = np.column_stack([delta[:, 0] / dx, delta[:, 1] / dy])
    sums = np.empty((4, len(a)))
    total_pieces = int(pieces.sum())
    if 0 < total_pieces <= RAGGED_SAMPLES:
        sums = _integrate_ragged(field, origin, span, pieces, model)
        sums *= length / pieces
    elif len(a):
        order = np.argsort(pieces, kind="stable")
        sorted_pieces = pieces[order]
        bounds = np.flatnonzero(np.diff(sorted_pieces)) + 1
        for group in np.split(order, bounds):
            m = int(pieces[group[0]])
            if m <= CHUNK_SAMPLES:
                per_chunk = CHUNK_SAMPLES // m
                for lo in range(0, len(group), per_chunk):
                    members = group[lo:lo + per_chunk]
                    sums[:, members] = _integrate_equal_pieces(
                        field, origin[members], span[members], m, model)
                continue
            for member in group:  # longer than a chunk alone: runs of its pieces
                one = slice(member, member + 1)
                sums[:, member] = sum(
                    _integrate_equal_pieces(field, origin[one], span[one], m, model, lo,
                                            min(lo + CHUNK_SAMPLES, m))[:, 0]
                    for lo in range(0, m, CHUNK_SAMPLES))
        sums *= length / pieces
    base, pace, flux_x, flux_y = sums
    with np.errstate(invalid="ignore", divide="ignore"):
        along = np.where(length > 0, (flux_x * delta[:, 0] + flux_y * delta[:, 1]) / length, 0.0)
    # I >= 0 pointwise, so the integral is >= 0; clip away rounding below zero.
    inv_fwd = np.maximum(base - 2.0 * along, 0.0)
    inv_bwd = np.maximum(base + 2.0 * along, 0.0)
    lam_time = model.time_weight * pace
    return SegmentCosts(length, pace, inv_fwd, inv_bwd, inv_fwd + lam_time, inv_bwd + lam_time)


def _integrate_ragged(
    field: CrowdField, origin: np.ndarray, span: np.ndarray, pieces: np.ndarray,
    model: CostModel
) -> np.ndarray:
    """Sums of (base, pace, flux_x, flux_y) over each segment's piece midpoints, one pass."""
    segment = np.repeat(np.arange(len(origin)), pieces)
    first = np.cumsum(pieces) - pieces
    t = (np.arange(len(segment)) - first[segment] + 0.5) / pieces[segment]
    gx = origin[segment, 0] + span[segment, 0] * t
    gy = origin[segment, 1] + span[segment, 1] * t
    rates = point_rates(field.interpolate_grid(gx, gy), model)
    weights = np.stack([rates.base, rates.pace, rates.flux_x, rates.flux_y])
    return np.add.reduceat(weights, first, axis=1)


def _integrate_equal_pieces(
    field: CrowdField, origin: np.ndarray, span: np.ndarray, pieces: int, model: CostModel,
    first: int = 0, last: int | None = None,
) -> np.ndarray:
    """Sums of (base, pace, flux_x, flux_y) over the midpoints of pieces ``first`` to
    ``last`` (default: all) of ``pieces`` equal pieces of each segment."""
    t = (np.arange(first, pieces if last is None else last) + 0.5) / pieces
    gx = (origin[:, 0:1] + span[:, 0:1] * t).ravel()
    gy = (origin[:, 1:2] + span[:, 1:2] * t).ravel()
    rates = point_rates(field.interpolate_grid(gx, gy), model)
    shape = (len(origin), len(t))
    return np.stack([term.reshape(shape).sum(axis=1)
                     for term in (rates.base, rates.pace, rates.flux_x, rates.flux_y)])
