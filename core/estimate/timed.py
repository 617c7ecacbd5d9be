"""Time-dependent crowd flow fields estimated from pedestrian tracks.

:func:`estimate_over_time` cuts the tracks' time span into windows ``slice`` seconds wide
and estimates one :class:`core.field.crowd.CrowdField` per window, centred on the slice times,
all on the grid, bounds and obstacles of the static estimate of all the tracks
(:func:`core.estimate.tracks.estimate_field`, which it also returns: the *static prior*).

Choices (and why):

- **Windows.** Slice ``k`` holds the samples with ``times[k] - w/2 <= t < times[k] + w/2``,
  ``w`` the slice width (``slice`` adjusted so that a whole number of windows tiles the
  observed span, or the period): the windows tile it without overlap, so every sample is used once and
  the slices are independent estimates; the field interpolates linearly between their
  centres. Finite differences are taken within a window (a track crossing a boundary loses
  the one velocity that straddles it). Densities are per second observed *in the window*
  (the observed intervals of the static estimate intersected with it).
- **Period.** With ``period`` (s) sample times are taken modulo it: slice centres are
  ``(k + 1/2) * period / K`` for ``K = round(period / slice)`` (so the slices tile the
  period exactly; the slice actually used, ``period / K``, is reported), and a window
  gathers the samples of every period (e.g. every day) whose phase falls in it.
- **Bandwidth.** One bandwidth for every slice, chosen once over all the data by the static
  estimator's criterion, track-wise cross-validation of the held-out Gaussian
  log-likelihood of the velocities, but of the *time-dependent* model: each held-out
  velocity is scored under the slice of its own window (estimated from the other folds).
  Per-slice cross-validation would be noisy on windows with few tracks and would give
  neighbouring slices different smoothness, which the linear interpolation in time then
  mixes; and the bandwidth best for the full hour is too narrow for a window holding a
  twelfth of it, which is why the static bandwidth is not reused.
- **Sparse windows.** Where a window has few velocity samples its mean velocity and
  variance shrink toward the *static* estimate (not toward zero as the static estimator
  does), with the weight of ``prior_samples`` kernel-weighted samples; so a slice departs
  from the static field only where its window says so. A window with fewer than
  ``min_tracks`` tracks giving a velocity takes the static velocity and variance outright,
  and a window with no observed time (no sample within ``max_gap`` of it: a gap in the
  recording, or a phase never recorded) is the static field outright; both are listed in
  :attr:`TimeEstimate.fallback`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from core.compute.cancel import Cancellation
from core.errors import InvalidParameterError, LimitExceededError
from core.estimate.tracks import (
    BANDWIDTH_CELLS,
    MAX_GAP,
    MAX_KERNEL_WORK,
    PRIOR_SAMPLES,
    Estimate,
    Motion,
    Tracks,
    _Grid,
    clip_intervals,
    estimate_field,
    log_likelihood,
    motion,
)
from core.field.crowd import CrowdField

#: Most slices one estimate makes (before the grid-size bound applies).
MAX_SLICES = 10_000

#: Fewest tracks giving a velocity in a window for the window's own velocity and variance.
MIN_TRACKS = 2


@dataclass(frozen=True, eq=False)
class SliceInfo:
    """What one window held: its [start, stop) s (in the phase clock with a period), the
    tracks and velocity samples in it, the observed time (s) and what fell back."""

    start: float
    stop: float
    tracks: int
    velocity_samples: int
    duration: float
    fallback: str | None  # None, "velocity" (too few tracks) or "all" (nothing observed)


@dataclass(frozen=True, eq=False)
class TimeEstimate:
    """Slices of a time-dependent field (``times`` (K,) s, ``slices`` K CrowdFields on one
    grid with the same obstacles), the slice width actually used (s), the period (s or
    None), the common bandwidth (m) and its cross-validation scores (bandwidth -> mean
    held-out log-likelihood of the time-dependent model), the static estimate of all the
    tracks the slices fall back to, and per-slice counts."""

    times: np.ndarray
    slices: tuple[CrowdField, ...]
    slice: float
    period: float | None
    bandwidth: float
    cv_scores: dict[float, float]
    static: Estimate
    info: tuple[SliceInfo, ...]
    support: np.ndarray  # (K, ny, nx) kernel-weighted velocity samples per node and slice

    @property
    def fallback(self) -> list[int]:
        """Indices of the slices that took (part of) the static estimate outright."""
        return [k for k, i in enumerate(self.info) if i.fallback is not None]

    @property
    def field(self):  # -> core.field.timed.TimeDependentField
        """The slices as a :class:`core.field.timed.TimeDependentField`."""
        from core.field.timed import TimeDependentField

        return TimeDependentField.from_slices(self.times, self.slices, period=self.period)


def estimate_over_time(
    tracks: Tracks,
    slice: float,
    period: float | None = None,
    cell_size: float = 0.5,
    bounds: Sequence[float] | None = None,
    bandwidth: float | None = None,
    window: tuple[float | None, float | None] = (None, None),
    observed: Sequence[Sequence[float]] | None = None,
    max_gap: float = MAX_GAP,
    prior_samples: float = PRIOR_SAMPLES,
    folds: int = 5,
    block_below: float | None = None,
    max_nodes: int = 4_000_000,
    max_kernel_work: int = MAX_KERNEL_WORK,
    min_tracks: int = MIN_TRACKS,
    max_slices: int = MAX_SLICES,
    cancellation: Cancellation | None = None,
) -> TimeEstimate:
    """Estimate a time-dependent field: one slice per ``slice`` seconds of the tracks.

    ``slice`` (s, > 0) is the window width and the spacing of the slice times. Without a
    period ``K = round(span / slice)`` windows (at least 2) of width ``span / K`` tile the
    observed span exactly (first to last observed instant, after ``window`` and
    ``observed``), so that no window is a sliver; with ``period`` (s, > 0) times are taken
    modulo the period and ``K = round(period / slice)`` windows tile [0, period). The width
    used, within a factor (K +- 1/2) / K of ``slice``, is :attr:`TimeEstimate.slice`.

    The other options are those of :func:`core.estimate.tracks.estimate_field` (``cell_size`` and
    ``bounds`` m fix the one grid, ``bandwidth`` m is the common kernel, cross-validated on
    the time-dependent model when None, ``block_below`` obstacles come from the static
    support so that every slice has the same ones); ``min_tracks`` is the fewest tracks in a
    window for it to have its own velocity and variance. The slices' values in total (K x
    grid nodes) are bounded by ``max_nodes``, and K by ``max_slices``.

    Raises InvalidParameterError (``slice``, ``period``, ``min_tracks``) for values that
    are not finite and positive or that give fewer than 2 slices, LimitExceededError
    (``slice``) for too many slices, and whatever :func:`estimate_field` raises for the
    tracks and the grid.
    """
    cancellation = cancellation or Cancellation()
    if isinstance(slice, bool) or not (isinstance(slice, (int, float)) and math.isfinite(slice)
                                       and slice > 0):
        raise InvalidParameterError(f"slice must be a finite time > 0 s, got {slice!r}",
                                    parameter="slice")
    if period is not None and (isinstance(period, bool) or not (
            isinstance(period, (int, float)) and math.isfinite(period) and period > 0)):
        raise InvalidParameterError(f"period must be a finite time > 0 s, got {period!r}",
                                    parameter="period")
    if isinstance(min_tracks, bool) or not (isinstance(min_tracks, int) and min_tracks >= 1):
        raise InvalidParameterError(f"min_tracks must be an integer >= 1, got {min_tracks!r}",
                                    parameter="min_tracks")
    slice, period = float(slice), (None if period is None else float(period))
    static = estimate_field(tracks, cell_size=cell_size, bounds=bounds, bandwidth=bandwidth,
                            window=window, observed=observed, max_gap=max_gap,
                            prior_samples=prior_samples, folds=folds, block_below=block_below,
                            max_nodes=max_nodes, max_kernel_work=max_kernel_work,
                            cancellation=cancellation)
    observed_all = static.observed  # the time someone watched, within the window
    # The slice times and their windows.
    if period is None:
        start, stop = float(observed_all[0, 0]), float(observed_all[-1, 1])
        span = stop - start
        count = _slice_count(span / slice, slice, max_slices)
        if count < 2:
            raise InvalidParameterError(
                f"the tracks span {span:g} s: slices of {slice:g} s give {max(count, 1)} "
                f"slice, a time-dependent field needs at least 2; give slice <= {span / 2:g} s",
                parameter="slice")
        width = span / count
        times = start + (np.arange(count) + 0.5) * width
    else:
        count = _slice_count(period / slice, slice, max_slices)
        if count < 2:
            raise InvalidParameterError(
                f"a period of {period:g} s holds {period / slice:.3g} slices of {slice:g} s; "
                f"a time-dependent field needs at least 2: give slice <= {period / 2:g} s",
                parameter="slice")
        width = period / count
        times = (np.arange(count) + 0.5) * width
    grid = _Grid(static.field.bounds, cell_size, max_nodes)
    nodes = grid.nx * grid.ny
    if count * nodes > max_nodes:
        raise LimitExceededError(
            f"{count} slices of {grid.nx} x {grid.ny} grid nodes are {count * nodes} values per "
            f"grid, more than the {max_nodes} allowed; give a longer slice, a larger cell_size "
            "or smaller bounds", parameter="slice", limit="slices x grid cells",
            maximum=max_nodes, actual=count * nodes)
    windows = [_window_intervals(float(c) - width / 2, float(c) + width / 2, period,
                                 observed_all) for c in times]
    # Samples and velocities per window (each sample in at most one window).
    parts: list[tuple[Motion | None, float]] = []
    for intervals in windows:
        cancellation.check()
        duration = float(np.sum(intervals[:, 1] - intervals[:, 0])) if len(intervals) else 0.0
        inside = tracks.during(intervals) if len(intervals) else None
        if inside is None or inside.count == 0:
            parts.append((None, duration))
            continue
        parts.append((motion(inside), duration))
    scores: dict[float, float] = {}
    if bandwidth is None:
        bandwidth, scores = _cross_validate(grid, static, parts, prior_samples, min_tracks,
                                            folds, max_kernel_work, cancellation)
    prior = _prior_moments(static.field)
    slices, info, supports = [], [], []
    for k, ((m, duration), intervals) in enumerate(zip(parts, windows)):
        cancellation.check()
        lo, hi = float(times[k] - width / 2), float(times[k] + width / 2)
        f = static.field
        if duration <= 0:
            slices.append(f)
            supports.append(np.zeros((grid.ny, grid.nx)))
            info.append(SliceInfo(lo, hi, 0, 0, duration, "all"))
            continue
        n_tracks = 0 if m is None else len(np.unique(m.track))
        n_vel = 0 if m is None else len(m.velocity)
        if m is None or n_tracks < min_tracks:
            mu_x, mu_y, s2 = f.velocity_x, f.velocity_y, f.variance
            support = (np.zeros((grid.ny, grid.nx)) if m is None or n_vel == 0 else
                       _shrunk(grid, m, bandwidth, prior, prior_samples)[0])
            fallback = "velocity"
        else:
            support, mu_x, mu_y, s2 = _shrunk(grid, m, bandwidth, prior, prior_samples)
            fallback = None
        if m is None:
            density = np.zeros((grid.ny, grid.nx))
        else:
            presence = grid.bin(m.position, m.dwell) + grid.bin(m.presence_position,
                                                                m.presence_dwell)
            density = np.maximum(grid.smooth(presence, bandwidth) / (grid.dx * grid.dy)
                                 / duration, 0.0)
        slices.append(CrowdField.from_grids(f.bounds, density, mu_x, mu_y, s2, f.obstacles))
        supports.append(support)
        info.append(SliceInfo(lo, hi, n_tracks, n_vel, duration, fallback))
    support_all = np.stack(supports)
    support_all.setflags(write=False)
    times = np.asarray(times, dtype=np.float64)
    times.setflags(write=False)
    return TimeEstimate(times, tuple(slices), width, period, float(bandwidth), scores, static,
                        tuple(info), support_all)


def _slice_count(ratio: float, slice: float, max_slices: int) -> int:
    """round(ratio): the number of windows, or LimitExceededError (``slice``) past
    ``max_slices`` (also when a tiny slice overflows the ratio to infinity)."""
    if not ratio < max_slices + 0.5:
        actual = int(ratio) if math.isfinite(ratio) else None
        raise LimitExceededError(f"slices of {slice:g} s make "
                                 f"{'about %d' % actual if actual else 'too many'} slices, "
                                 f"more than the {max_slices} allowed; give a longer slice",
                                 parameter="slice", limit="slices", maximum=max_slices,
                                 actual=actual)
    return round(ratio)


def _window_intervals(lo: float, hi: float, period: float | None,
                      observed: np.ndarray) -> np.ndarray:
    """The observed (K, 2) intervals (s, the tracks' clock) whose instants fall in the
    window [lo, hi): itself, or with a period every copy lo + n * period."""
    if period is None:
        return clip_intervals(observed, (lo, hi))
    first = math.floor((float(observed[0, 0]) - hi) / period)
    last = math.ceil((float(observed[-1, 1]) - lo) / period)
    out = [clip_intervals(observed, (lo + n * period, hi + n * period))
           for n in range(first, last + 1)]
    merged = np.concatenate(out) if out else np.empty((0, 2))
    return merged[np.argsort(merged[:, 0], kind="stable")] if len(merged) else merged


def _prior_moments(f: CrowdField) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The static field as a prior: mean velocity and second moment E||V||^2 per node."""
    return (np.asarray(f.velocity_x), np.asarray(f.velocity_y),
            np.asarray(f.variance) + np.asarray(f.velocity_x) ** 2
            + np.asarray(f.velocity_y) ** 2)


def _shrunk(grid: _Grid, m: Motion, bandwidth: float,
            prior: tuple[np.ndarray, np.ndarray, np.ndarray],
            prior_samples: float) -> tuple[np.ndarray, ...]:
    """Smoothed (support, mu_x, mu_y, s2) from a window's velocities, shrunk toward the
    prior (static) moments with the weight of ``prior_samples`` samples."""
    area = grid.dx * grid.dy
    ones = np.ones(len(m.position))
    mass, su, sv, sq = (grid.smooth(grid.bin(m.position, v), bandwidth)
                        for v in (ones, m.velocity[:, 0], m.velocity[:, 1],
                                  np.sum(m.velocity**2, axis=1)))
    w0 = prior_samples * area / (2 * math.pi * bandwidth**2)
    weight = mass + w0
    mu_x = (su + w0 * prior[0]) / weight
    mu_y = (sv + w0 * prior[1]) / weight
    second = (sq + w0 * prior[2]) / weight
    s2 = np.maximum(second - mu_x**2 - mu_y**2, 0.0)
    return mass / w0 * prior_samples, mu_x, mu_y, s2


def _subset(m: Motion, keep: np.ndarray) -> Motion:
    return Motion(m.position[keep], m.velocity[keep], m.dwell[keep], m.track[keep],
                  m.presence_position, m.presence_dwell, m.duration)


def _cross_validate(grid: _Grid, static: Estimate,
                    parts: list[tuple[Motion | None, float]], prior_samples: float,
                    min_tracks: int, folds: int, max_kernel_work: int,
                    cancellation: Cancellation) -> tuple[float, dict[float, float]]:
    """The common bandwidth maximising the held-out log-likelihood of the time-dependent
    model: folds split by track (the static estimator's hash); for each fold the static
    prior is re-estimated without it (at the static bandwidth), each window's slice from
    its other folds, and each held-out velocity scored under its own window's slice."""
    from core.estimate.tracks import _moments

    grid.check_bandwidth(max(BANDWIDTH_CELLS) * max(grid.dx, grid.dy), max_kernel_work,
                         parameter="cell_size")
    n_folds = max(folds, 2)
    every = [m for m, _ in parts if m is not None]
    if not every:
        return static.bandwidth, {}
    pooled = Motion(np.concatenate([m.position for m in every]),
                    np.concatenate([m.velocity for m in every]),
                    np.concatenate([m.dwell for m in every]),
                    np.concatenate([m.track for m in every]),
                    every[0].presence_position, every[0].presence_dwell, 1.0)
    fold_of = [(m.track * 2654435761 % 2**32) % n_folds if m is not None else None
               for m, _ in parts]
    pooled_fold = (pooled.track * 2654435761 % 2**32) % n_folds
    priors = []
    for k in range(n_folds):
        train = pooled_fold != k
        if not train.any() or train.all():
            priors.append(None)
            continue
        _, mx, my, s2 = _moments(grid, _subset(pooled, train), static.bandwidth,
                                 static.prior_variance, prior_samples, cancellation)
        priors.append((mx, my, s2 + mx**2 + my**2))
    scores: dict[float, float] = {}
    for cells in BANDWIDTH_CELLS:
        h = cells * max(grid.dx, grid.dy)
        total, count = 0.0, 0
        for (m, _), fold in zip(parts, fold_of):
            if m is None or len(m.velocity) == 0:
                continue
            for k in range(n_folds):
                test = fold == k
                if priors[k] is None or not test.any():
                    continue
                cancellation.check()
                prior = priors[k]
                p = m.position[test]
                train = _subset(m, ~test)
                if len(np.unique(train.track)) < min_tracks:
                    mx, my, second = prior
                    mu = np.column_stack([grid.sample(mx, p), grid.sample(my, p)])
                    s2 = grid.sample(second, p) - np.sum(mu**2, axis=1)
                else:
                    _, mx, my, s2g = _shrunk(grid, train, h, prior, prior_samples)
                    mu = np.column_stack([grid.sample(mx, p), grid.sample(my, p)])
                    s2 = grid.sample(s2g, p)
                total += float(log_likelihood(mu, np.maximum(s2, 0.0), m.velocity[test]).sum())
                count += int(test.sum())
        scores[round(h, 6)] = total / max(count, 1)
    best = max(scores, key=lambda h: scores[h])
    return best, scores
