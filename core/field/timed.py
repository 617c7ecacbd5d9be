"""Crowd flow fields with a time axis: K static slices, linear in time between them.

A :class:`TimeDependentField` holds K >= 2 :class:`~core.field.crowd.CrowdField` slices at strictly
increasing instants ``times`` (seconds, any clock: seconds since midnight, Unix time). All
slices share bounds, grid shape and obstacles, so one roadmap (which depends only on geometry)
serves every instant. Between slices values are linear in time (and bilinear in space within
a slice); outside ``[times[0], times[-1]]`` the end slices hold, unless a ``period`` is given,
in which case times wrap modulo the period (a daily profile: ``period=86400``) and the field
is linear in time between the last slice and the first slice of the next period.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from core.errors import InvalidFieldError
from core.field.crowd import (
    GRID_NAMES,
    Bounds,
    CrowdField,
    FlowComponent,
    FlowSample,
    _as_grid,
    _check_bounds,
    _check_free_space,
    _check_non_negative,
    _check_obstacles,
    _digest_of,
    _has_negative_zero,
    _readonly,
    obstacle_nbytes,
)

#: Largest number of slices a field may have (each slice is a full CrowdField).
MAX_SLICES = 10_000

#: How many interpolated snapshots :meth:`TimeDependentField.at` keeps per field.
SNAPSHOT_CACHE_SIZE = 16


def _check_times(times: object) -> np.ndarray:
    try:
        values = np.array(times, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidFieldError("times must be a list of numbers (seconds)",
                                parameter="times") from None
    if values.ndim != 1:
        raise InvalidFieldError(
            f"times must be a flat list of K instants in seconds, got {values.ndim} dimension(s)",
            parameter="times")
    if values.size < 2:
        raise InvalidFieldError(
            f"times needs at least 2 instants for a time axis, got {values.size}; upload a "
            "static field (without times) for a single snapshot", parameter="times")
    if values.size > MAX_SLICES:
        raise InvalidFieldError(f"times has {values.size} instants; at most {MAX_SLICES}",
                                parameter="times", maximum=MAX_SLICES)
    if not np.all(np.isfinite(values)):
        index = int(np.argwhere(~np.isfinite(values))[0][0])
        raise InvalidFieldError(f"times[{index}] is not a finite number", parameter="times",
                                index=index)
    if np.any(np.abs(values) > 1e12):
        raise InvalidFieldError("times must be within ±1e12 s", parameter="times")
    steps = np.diff(values)
    if np.any(steps <= 0):
        index = int(np.argwhere(steps <= 0)[0][0]) + 1
        raise InvalidFieldError(
            f"times must be strictly increasing, but times[{index}] = {values[index]:g} follows "
            f"times[{index - 1}] = {values[index - 1]:g}", parameter="times", index=index)
    return _readonly(np.ascontiguousarray(values))


def _check_period(period: object, times: np.ndarray) -> float | None:
    if period is None:
        return None
    try:
        value = float(period)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InvalidFieldError("period must be a number of seconds", parameter="period") from None
    if not math.isfinite(value) or value <= 0:
        raise InvalidFieldError(f"period must be a positive number of seconds, got {value:g}",
                                parameter="period")
    span = float(times[-1] - times[0])
    if not value > span:
        raise InvalidFieldError(
            f"period {value:g} s is too short: the times span {span:g} s "
            f"(times[0] = {times[0]:g} to times[-1] = {times[-1]:g}) and must be shorter than "
            "one period; drop the last slice if it repeats the first", parameter="period",
            span=span)
    return value


def _unpickled(cls: type, args: tuple, digest: str) -> "TimeDependentField":
    field_ = cls(*args)
    object.__setattr__(field_, "digest", digest)
    return field_


def _time_digest_of(times: np.ndarray, period: float | None, slice_digests: Sequence[str]
                    ) -> str:
    """The v1 digest of a time-dependent field from its instants (as given), period and
    slices' digests."""
    hasher = hashlib.sha256(b"crowdpath-timefield-v1")
    hasher.update(np.asarray(times, dtype="<f8").tobytes())
    hasher.update(np.asarray([-1.0 if period is None else period], dtype="<f8").tobytes())
    for slice_digest in slice_digests:
        hasher.update(slice_digest.encode())
    return hasher.hexdigest()[:32]


def _as_stack(name: str, values: object, count: int, shape: tuple[int, int] | None
              ) -> np.ndarray:
    """A (K, ny, nx) array, each slice validated like a static grid."""
    try:
        stack = np.array(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidFieldError(
            f"{name} must be K rectangular grids of numbers, one per instant of times ({exc})",
            parameter=name) from None
    if stack.ndim != 3:
        raise InvalidFieldError(
            f"{name} must be 3-D (K slices of ny rows of nx values) on a field with times, "
            f"got {stack.ndim} dimension(s)", parameter=name)
    if stack.shape[0] != count:
        raise InvalidFieldError(
            f"{name} has {stack.shape[0]} slices but times has {count} instants: give one "
            "grid per instant", parameter=name, slices=int(stack.shape[0]), instants=count)
    for k in range(count):
        try:
            grid = _as_grid(name, stack[k], shape)
        except InvalidFieldError as exc:
            raise InvalidFieldError(f"slice {k}: {exc.message}", parameter=exc.parameter,
                                    slice=k, **exc.context) from None
        shape = grid.shape
    return stack


@dataclass(frozen=True, eq=False)
class TimeDependentField:
    """A crowd flow field over time: K static slices at strictly increasing ``times``.

    Build one with :meth:`from_grids` or :meth:`from_slices`, which validate their input;
    :meth:`at` gives the static snapshot at any instant.
    """

    times: np.ndarray
    slices: tuple[CrowdField, ...]
    period: float | None = None
    digest: str = field(init=False)
    _lock: threading.Lock = field(init=False, repr=False)
    _snapshots: OrderedDict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if _has_negative_zero(np.asarray(self.times)):  # one instant, one digest
            object.__setattr__(self, "times", _readonly(np.asarray(self.times) + 0.0))
        object.__setattr__(self, "digest", self._compute_digest())
        object.__setattr__(self, "_lock", threading.Lock())
        object.__setattr__(self, "_snapshots", OrderedDict())

    def __reduce__(self):
        # Picklable (e.g. to a build worker process): the lock and snapshot cache are made
        # again, the slices (which pickle as CrowdFields do) kept, and so is the digest (a
        # restored field's may be the one it was stored under, not its content's today).
        return (_unpickled, (type(self), (self.times, self.slices, self.period), self.digest))

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_grids(
        cls,
        bounds: Sequence[float],
        times: object,
        density: object,
        velocity_x: object,
        velocity_y: object,
        variance: object,
        obstacles: Sequence[BaseGeometry] = (),
        period: float | None = None,
    ) -> TimeDependentField:
        """Validate (K, ny, nx) grids at K instants and build a field.

        Raises :class:`InvalidFieldError` naming the offending input (``times``, ``period``,
        a grid and slice) or :class:`~core.errors.InvalidObstacleError`.
        """
        stamps = _check_times(times)
        checked_period = _check_period(period, stamps)
        box = _check_bounds(bounds)
        count = stamps.size
        rho = _as_stack("density", density, count, None)
        shape = rho.shape[1:]
        stacks = [rho] + [_as_stack(name, values, count, shape)  # type: ignore[arg-type]
                          for name, values in zip(GRID_NAMES[1:],
                                                  (velocity_x, velocity_y, variance))]
        for k in range(count):
            for index in (0, 3):
                try:
                    _check_non_negative(GRID_NAMES[index], stacks[index][k])
                except InvalidFieldError as exc:
                    raise InvalidFieldError(f"slice {k}: {exc.message}", parameter=exc.parameter,
                                            slice=k, **exc.context) from None
        polygons = _check_obstacles(obstacles)
        _check_free_space(box, polygons)
        slices = tuple(
            CrowdField(box, *(_readonly(np.ascontiguousarray(s[k])) for s in stacks),
                       obstacles=polygons)
            for k in range(count))
        return cls(stamps, slices, checked_period)

    @classmethod
    def superpose(
        cls,
        bounds: Sequence[float],
        times: object,
        components: Sequence[FlowComponent],
        obstacles: Sequence[BaseGeometry] = (),
        period: float | None = None,
    ) -> TimeDependentField:
        """Mix component flows whose grids are (K, ny, nx) stacks over the same ``times``
        (slice by slice, as :meth:`CrowdField.superpose`)."""
        stamps = _check_times(times)
        checked_period = _check_period(period, stamps)
        if not components:
            raise InvalidFieldError("a superposition needs at least one component flow",
                                    parameter="components")
        stacks = []
        shape = None
        for c, comp in enumerate(components):
            grids = []
            for name in GRID_NAMES:
                stack = _as_stack(f"components[{c}].{name}", getattr(comp, name), stamps.size,
                                  shape)
                shape = stack.shape[1:]
                grids.append(stack)
            stacks.append(grids)
        slices = tuple(
            CrowdField.superpose(bounds, [FlowComponent(*(g[k] for g in grids))
                                          for grids in stacks], obstacles)
            for k in range(stamps.size))
        return cls(stamps, slices, checked_period)

    @classmethod
    def from_slices(
        cls, times: object, slices: Sequence[CrowdField], period: float | None = None
    ) -> TimeDependentField:
        """A field from K static slices with the same bounds, grid shape and obstacles."""
        stamps = _check_times(times)
        checked_period = _check_period(period, stamps)
        slices = tuple(slices)
        if len(slices) != stamps.size:
            raise InvalidFieldError(
                f"{len(slices)} slices but times has {stamps.size} instants: give one slice "
                "per instant", parameter="slices", slices=len(slices), instants=int(stamps.size))
        first = slices[0]
        for k, piece in enumerate(slices):
            if not isinstance(piece, CrowdField):
                raise InvalidFieldError(f"slices[{k}] is not a CrowdField",
                                        parameter=f"slices[{k}]")
            if tuple(piece.bounds) != tuple(first.bounds) or piece.shape != first.shape:
                raise InvalidFieldError(
                    f"slices[{k}] has bounds {list(piece.bounds)} and shape {piece.shape} but "
                    f"slices[0] has {list(first.bounds)} and {first.shape}: all slices must "
                    "share bounds and grid shape", parameter=f"slices[{k}]")
            if len(piece.obstacles) != len(first.obstacles) or not all(
                    a.equals_exact(b, 0.0) for a, b in zip(piece.obstacles, first.obstacles)):
                raise InvalidFieldError(
                    f"slices[{k}] has other obstacles than slices[0]: all slices must share "
                    "their obstacles", parameter=f"slices[{k}]")
        return cls(stamps, slices, checked_period)

    # -- geometry shared by every slice ---------------------------------------------------
    @property
    def bounds(self) -> Bounds:
        return self.slices[0].bounds

    @property
    def obstacles(self) -> tuple[shapely.Polygon, ...]:
        return self.slices[0].obstacles

    @property
    def shape(self) -> tuple[int, int]:
        return self.slices[0].shape

    @property
    def spacing(self) -> tuple[float, float]:
        return self.slices[0].spacing

    @property
    def time_range(self) -> tuple[float, float]:
        """(times[0], times[-1]) in seconds on the field's clock."""
        return float(self.times[0]), float(self.times[-1])

    @property
    def nbytes(self) -> int:
        """Memory the field holds, in bytes: every slice's grids, the times, and the
        obstacles once for the slices that share them (as :meth:`from_grids` makes them)."""
        shared = {id(s.obstacles): s.obstacles for s in self.slices}
        return int(sum(s.grid_nbytes for s in self.slices) + self.times.nbytes
                   + sum(obstacle_nbytes(o) for o in shared.values()))

    @property
    def stacked_cells(self) -> np.ndarray:
        """The slices' bilinear coefficients (K, cells, 4, 4), read-only, made on first use
        (what compiled code evaluating the field at any time takes)."""
        stacked = self.__dict__.get("_stacked")
        if stacked is None:
            stacked = _readonly(np.ascontiguousarray(np.stack([s.cells for s in self.slices])))
            object.__setattr__(self, "_stacked", stacked)
        return stacked

    # -- time -----------------------------------------------------------------------------
    def bracket(self, t: float) -> tuple[int, int, float]:
        """Slices (k0, k1) and weight w of slice k1 for instant ``t``: the value at t is
        (1 - w) * slice[k0] + w * slice[k1]."""
        times = self.times
        t = float(t)
        if self.period is not None:
            t0 = float(times[0])
            t = t0 + (t - t0) % self.period
            if t > times[-1]:  # between the last slice and the first one of the next period
                gap = t0 + self.period - float(times[-1])
                return len(times) - 1, 0, min(max((t - float(times[-1])) / gap, 0.0), 1.0)
        if t <= times[0]:
            return 0, 0, 0.0
        if t >= times[-1]:
            last = len(times) - 1
            return last, last, 0.0
        k1 = int(np.searchsorted(times, t, side="right"))
        k0 = k1 - 1
        w = (t - float(times[k0])) / float(times[k1] - times[k0])
        return k0, k1, w

    def at(self, t: float) -> CrowdField:
        """The static snapshot at instant ``t`` (seconds, field clock)."""
        k0, k1, w = self.bracket(t)
        if w == 0.0:
            return self.slices[k0]
        if w == 1.0:
            return self.slices[k1]
        key = (k0, k1, w)
        with self._lock:
            hit = self._snapshots.get(key)
            if hit is not None:
                self._snapshots.move_to_end(key)
                return hit
        a, b = self.slices[k0], self.slices[k1]
        # a + w (b - a): exactly a where the slices agree.
        grids = [_readonly(getattr(a, name) + w * (getattr(b, name) - getattr(a, name)))
                 for name in GRID_NAMES]
        # Convex combinations of valid slices stay valid (density, variance >= 0).
        grids[0] = _readonly(np.maximum(grids[0], 0.0))
        grids[3] = _readonly(np.maximum(grids[3], 0.0))
        snapshot = CrowdField(a.bounds, *grids, obstacles=a.obstacles)
        with self._lock:
            self._snapshots[key] = snapshot
            while len(self._snapshots) > SNAPSHOT_CACHE_SIZE:
                self._snapshots.popitem(last=False)
        return snapshot

    def sample_at(self, points: np.ndarray, t: float) -> FlowSample:
        """Field values at ``points`` (N, 2) m of the snapshot at instant ``t`` (s, field
        clock), blended from the two slices around ``t`` as the snapshot's grids are
        (interpolation is linear in the grids), so that a few points make no snapshot grid
        (a snapshot takes the memory of a decoded slice)."""
        k0, k1, w = self.bracket(t)
        a = self.slices[k0].sample(points)
        if w == 0.0 or k0 == k1:
            return a
        b = self.slices[k1].sample(points)
        if w == 1.0:
            return b
        return FlowSample(np.maximum(a.density + w * (b.density - a.density), 0.0),
                          a.velocity + w * (b.velocity - a.velocity),
                          np.maximum(a.variance + w * (b.variance - a.variance), 0.0))

    def _compute_digest(self) -> str:
        return _time_digest_of(self.times, self.period, [piece.digest for piece in self.slices])

    @classmethod
    def restore(
        cls,
        digest: str,
        bounds: Sequence[float],
        times: object,
        density: object,
        velocity_x: object,
        velocity_y: object,
        variance: object,
        obstacles: Sequence[BaseGeometry] = (),
        period: float | None = None,
    ) -> TimeDependentField:
        """Build a stored field again under the digest it was stored with (its id), as
        :meth:`CrowdField.restore` does: a field stored with -0.0 in its times or grids keeps
        the digest of the values as written. Raises :class:`InvalidFieldError` when neither
        digest is ``digest``."""
        field_ = cls.from_grids(bounds, times, density, velocity_x, velocity_y, variance,
                                obstacles, period)
        if field_.digest != digest:
            box, polygons = _check_bounds(bounds), _check_obstacles(obstacles)
            stamps = np.asarray(times, dtype=np.float64).reshape(-1)
            stacks = [np.asarray(values, dtype=np.float64)
                      for values in (density, velocity_x, velocity_y, variance)]
            written = [_digest_of(box, [stack[k] for stack in stacks], polygons)
                       for k in range(stamps.size)]
            if _time_digest_of(stamps, field_.period, written) != digest:
                raise InvalidFieldError(f"stored field {digest} does not match its digest")
            object.__setattr__(field_, "digest", digest)
        return field_


def is_time_dependent(value: object) -> bool:
    """True for a :class:`TimeDependentField`."""
    return isinstance(value, TimeDependentField)
