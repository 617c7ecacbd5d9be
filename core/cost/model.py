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
from functools import cached_property
from typing import NamedTuple

import numpy as np
from numba import njit

from core.errors import InvalidParameterError
from core.field.crowd import CrowdField

#: Default lowest robot speed (m/s). Positive so that durations stay finite where the crowd
#: is still and calm (there v* = sqrt(||mu||^2 + s2) = 0 would mean never arriving).
DEFAULT_MIN_SPEED = 0.05

#: Slowest speed a model may allow (m/s): below it, time and cost per metre overflow.
MIN_SPEED_FLOOR = 1e-3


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
        return self._token

    @cached_property
    def _token(self) -> str:  # built once: every cache lookup of a request asks for it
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
        with np.errstate(divide="ignore", over="ignore"):  # a subnormal density: inf, the limit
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
    (:func:`piece_counts`: half a grid cell, or ``step`` m) evaluated at their midpoints, in
    one compiled pass that interpolates the field, finds the optimal speed and sums the
    per-metre terms without any per-sample temporary, so memory is O(E) however many pieces
    there are. Degenerate segments cost 0.
    """
    a = np.ascontiguousarray(a, dtype=np.float64).reshape(-1, 2)
    b = np.ascontiguousarray(b, dtype=np.float64).reshape(-1, 2)
    out = np.empty((4, len(a)))
    _integrate_segments(*grid_arguments(field, step), a, b, *model_arguments(model), out)
    length, duration, inv_fwd, inv_bwd = out
    lam_time = model.time_weight * duration
    return SegmentCosts(length, duration, inv_fwd, inv_bwd, inv_fwd + lam_time, inv_bwd + lam_time)


def segment_figures(field: CrowdField, a: np.ndarray, b: np.ndarray,
                    model: CostModel) -> tuple[float, float, float, float]:
    """(objective, invasiveness, duration s, length m) of the one segment a -> b (2,) m,
    forward: :func:`integrate_segments`' figures for a single segment, in one compiled
    call."""
    length, duration, forward, _ = _segment_integral(
        *grid_arguments(field, None), float(a[0]), float(a[1]), float(b[0]), float(b[1]),
        *model_arguments(model))
    return forward + model.time_weight * duration, forward, duration, length


def integrate_arcs_into(
    field: CrowdField,
    points: np.ndarray,
    indptr: np.ndarray,
    target: np.ndarray,
    reversed_: np.ndarray,
    reverse: np.ndarray,
    rows: tuple[int, int],
    model: CostModel,
    invasiveness: np.ndarray,
    objective: np.ndarray,
    transposed: np.ndarray,
    duration: np.ndarray,
) -> None:
    """Integrate the directed arcs of a CSR graph over points (n, 2) m into given arrays.

    Arcs are both directions of straight segments: ``indptr``, ``target`` (CSR), whether
    each arc is the second direction of its segment (``reversed_``) and the position of its
    opposite (``reverse``). For the arcs leaving rows ``rows`` = (first, end) that are not
    reversed, integrates the segment once, source -> target, with the arithmetic of
    :func:`integrate_segments`, and writes both of its arcs: invasiveness, objective
    (invasiveness + lambda * duration; may be the invasiveness array itself when lambda is
    0), the opposite arc's objective (``transposed``) and duration (s). Disjoint row ranges
    write disjoint arcs, so threads can fill one set of arrays (the loop releases the GIL).
    """
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    _integrate_csr(*grid_arguments(field, None), points, indptr, target, reversed_, reverse,
                   int(rows[0]), int(rows[1]), *model_arguments(model), invasiveness,
                   objective, transposed, duration)


def grid_arguments(field: CrowdField, step: float | None) -> tuple:
    """A field's grid as compiled kernels take it: (cells, nx, ny, xmin, ymin, dx, dy,
    step), step 0 meaning pieces of half a cell."""
    ny, nx = field.shape
    dx, dy = field.spacing
    xmin, ymin, _, _ = field.bounds
    return (field.cells, nx, ny, float(xmin), float(ymin), float(dx), float(dy),
            0.0 if step is None else float(step))


def model_arguments(model: CostModel) -> tuple[float, float, float]:
    """A cost model as compiled kernels take it: (min_speed, speed cap, time weight)."""
    return float(model.min_speed), float(model.speed_cap), float(model.time_weight)


# The kernels below use error_model="numpy": their divisions skip numba's zero-divisor check
# (every divisor is a cell size, a piece count, a speed >= min_speed > 0 or a guarded
# length), which made the arc integration 6-9 % faster with the same results bit for bit.
@njit(nogil=True, cache=True, inline="always", error_model="numpy")
def field_values(cells, nx, ny, gx, gy):  # pragma: no cover - compiled
    """(rho, mu_x, mu_y, s2) at grid coordinates (gx, gy), clamped to the grid: compiled
    code's :meth:`CrowdField.interpolate_grid`, the same arithmetic in the same order."""
    gx = min(max(gx, 0.0), nx - 1.0)
    gy = min(max(gy, 0.0), ny - 1.0)
    col = min(int(gx), nx - 2)
    row = min(int(gy), ny - 2)
    tx = gx - col
    ty = gy - row
    c = row * (nx - 1) + col
    rho = cells[c, 0, 0] + cells[c, 1, 0] * tx + (cells[c, 2, 0] + cells[c, 3, 0] * tx) * ty
    mu_x = cells[c, 0, 1] + cells[c, 1, 1] * tx + (cells[c, 2, 1] + cells[c, 3, 1] * tx) * ty
    mu_y = cells[c, 0, 2] + cells[c, 1, 2] * tx + (cells[c, 2, 2] + cells[c, 3, 2] * tx) * ty
    s2 = cells[c, 0, 3] + cells[c, 1, 3] * tx + (cells[c, 2, 3] + cells[c, 3, 3] * tx) * ty
    return rho, mu_x, mu_y, s2


@njit(nogil=True, cache=True, inline="always", error_model="numpy")
def speed_at(rho, mean_square, min_speed, speed_cap, time_weight):  # pragma: no cover
    """Compiled code's :func:`optimal_speed` (m/s) for one point."""
    squared = mean_square
    if time_weight > 0:  # lambda / rho, unbounded where rho = 0
        squared = mean_square + (time_weight / rho if rho > 0 else np.inf)
    return min(max(math.sqrt(squared), min_speed), speed_cap)


@njit(nogil=True, cache=True, inline="always", error_model="numpy")
def speed_and_base(rho, mu_x, mu_y, s2, min_speed, speed_cap, time_weight):  # pragma: no cover
    """Compiled code's optimal speed v (m/s) at one point and the part of the invasiveness
    per metre there that does not depend on the direction, rho (||mu||^2 + s2) / v + rho v
    (per m): the one arithmetic of every kernel that costs a path (arc integrals, profiles,
    time-dependent passages), :func:`point_rates` its array form."""
    mean_square = mu_x * mu_x + mu_y * mu_y + s2
    speed = speed_at(rho, mean_square, min_speed, speed_cap, time_weight)
    inverse = 1.0 / speed
    return speed, rho * (mean_square * inverse + speed)


@njit(nogil=True, cache=True, inline="always", error_model="numpy")
def per_metre_along(base, rho, mu_x, mu_y, ux, uy):  # pragma: no cover - compiled
    """Invasiveness per metre (per m) moving along the unit vector (ux, uy): the point's
    :func:`speed_and_base` base less twice the crowd's flux rho mu along the motion."""
    return base - 2.0 * (rho * mu_x * ux + rho * mu_y * uy)


@njit(nogil=True, cache=True, inline="always", error_model="numpy")
def segment_pieces(delta_x, delta_y, length, dx, dy, step):  # pragma: no cover
    """:func:`piece_counts` of one segment (delta m, its length m) in compiled code: pieces
    of at most ``step`` m if it is > 0, else of half a (dx, dy) cell along each axis."""
    if step > 0:
        halves = length / step
    else:
        halves = math.hypot(delta_x / (0.5 * dx), delta_y / (0.5 * dy))
    return max(int(math.ceil(halves)), 1)


@njit(nogil=True, cache=True, error_model="numpy")
def _segment_integral(cells, nx, ny, xmin, ymin, dx, dy, step, ax, ay, bx, by, min_speed,
                      speed_cap, time_weight):  # pragma: no cover - compiled
    """(length m, duration s, invasiveness forward, backward) of the segment a -> b.

    The midpoint rule of :func:`piece_counts` pieces, with the same arithmetic in the same
    order as :meth:`CrowdField.interpolate_grid` (bilinear from the cells' 16 coefficients,
    clamped to the grid) and :func:`point_rates`; compiled because the numpy version spent
    most of its time allocating and re-reading (4, samples) temporaries.
    """
    delta_x = bx - ax
    delta_y = by - ay
    length = math.hypot(delta_x, delta_y)
    m = segment_pieces(delta_x, delta_y, length, dx, dy, step)
    # Grid units: x_grid = (a_x - xmin) / dx + t * delta_x / dx.
    ox = (ax - xmin) / dx
    oy = (ay - ymin) / dy
    sx = delta_x / dx
    sy = delta_y / dy
    base = 0.0
    pace = 0.0
    flux_x = 0.0
    flux_y = 0.0
    for p in range(m):
        t = (p + 0.5) / m
        rho, mu_x, mu_y, s2 = field_values(cells, nx, ny, ox + sx * t, oy + sy * t)
        speed, point_base = speed_and_base(rho, mu_x, mu_y, s2, min_speed, speed_cap,
                                           time_weight)
        base += point_base
        pace += 1.0 / speed
        flux_x += rho * mu_x
        flux_y += rho * mu_y
    width = length / m
    base *= width
    pace *= width
    along = (flux_x * width * delta_x + flux_y * width * delta_y) / length if length > 0 else 0.0
    # I >= 0 pointwise, so the integral is >= 0; clip away rounding below zero.
    return length, pace, max(base - 2.0 * along, 0.0), max(base + 2.0 * along, 0.0)


@njit(nogil=True, cache=True, error_model="numpy")
def _integrate_segments(cells, nx, ny, xmin, ymin, dx, dy, step, a, b, min_speed, speed_cap,
                        time_weight, out):  # pragma: no cover - compiled
    for k in range(a.shape[0]):
        length, duration, forward, backward = _segment_integral(
            cells, nx, ny, xmin, ymin, dx, dy, step, a[k, 0], a[k, 1], b[k, 0], b[k, 1],
            min_speed, speed_cap, time_weight)
        out[0, k] = length
        out[1, k] = duration
        out[2, k] = forward
        out[3, k] = backward


@njit(nogil=True, cache=True, error_model="numpy")
def _integrate_csr(cells, nx, ny, xmin, ymin, dx, dy, step, points, indptr, target, reversed_,
                   reverse, first, end, min_speed, speed_cap, time_weight, invasiveness,
                   objective, transposed, duration):  # pragma: no cover - compiled
    for v in range(first, end):
        for a in range(indptr[v], indptr[v + 1]):
            if reversed_[a]:
                continue
            j = target[a]
            b = reverse[a]
            _, time, forward, backward = _segment_integral(
                cells, nx, ny, xmin, ymin, dx, dy, step, points[v, 0], points[v, 1],
                points[j, 0], points[j, 1], min_speed, speed_cap, time_weight)
            lam_time = time_weight * time
            invasiveness[a] = forward
            invasiveness[b] = backward
            objective[a] = forward + lam_time
            objective[b] = backward + lam_time
            transposed[a] = backward + lam_time
            transposed[b] = forward + lam_time
            duration[a] = time
            duration[b] = time
