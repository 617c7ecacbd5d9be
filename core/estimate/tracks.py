"""Crowd flow fields estimated from observed pedestrian tracks.

Input: samples (track id, time, x, y) from a perception system or a recorded data set.
Consecutive samples of a track (closer in time than ``max_gap`` nominal steps) give a
velocity at their midpoint, and the time between them is the time that pedestrian spent
there. On a grid of the caller's choice, by Gaussian kernel smoothing of binned samples:

- density = expected people per m^2 while someone was watching: the time pedestrians spent
  near a node divided by the observed time, which is the union of the intervals the samples
  cover (a stretch of more than ``max_gap`` seconds with no sample anywhere is not observed,
  so sessions recorded hours or days apart pool without their gaps diluting the density), or
  the ``observed`` intervals the caller gives, intersected with the time window;
- mean velocity and scalar variance E||V - mu||^2 by Nadaraya-Watson regression;
- where there is little data, mean velocity shrinks toward 0 and variance toward a prior
  (the pooled variance), with weight ``prior_samples``; ``support`` says, per node, how many
  kernel-weighted velocity samples backed it.

The bandwidth, unless given, is chosen by track-wise cross-validation of the held-out
Gaussian log-likelihood of the observed velocities.

Cost: each smoothing is a separable Gaussian filter whose work is about the grid cells times
the kernel radius in cells, so a wide bandwidth on fine cells over a large area costs far
more than the body that asks for it; that product is bounded (``max_kernel_work``), and a
:class:`core.compute.cancel.Cancellation` stops an estimate between smoothings.
"""

from __future__ import annotations

import csv
import io
import math
import numbers
from dataclasses import dataclass, replace
from typing import Any, Iterable, Sequence

import numpy as np
import shapely
from scipy.ndimage import gaussian_filter

from core.compute.cancel import Cancellation
from core.errors import InvalidParameterError, LimitExceededError, PlanningError
from core.field.crowd import CrowdField

#: Gaps longer than this many nominal time steps are not bridged by a velocity.
MAX_GAP_STEPS = 2.5

#: Default longest stretch (s) with no sample anywhere that still counts as observed: longer
#: than the empty spells of a sparse scene (at most 44 s in the ETH/UCY files), far shorter
#: than the time between recording sessions (hours or days).
MAX_GAP = 180.0

#: Most observed intervals an estimate accepts from the caller.
MAX_OBSERVED_INTERVALS = 10_000

#: Prior strength (kernel-weighted samples) pulling sparse nodes toward the prior.
PRIOR_SAMPLES = 3.0

#: Candidate bandwidths for cross-validation, in grid cells.
BANDWIDTH_CELLS = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)

#: Largest |x|, |y| of a track sample (m): that of any field's bounds.
MAX_COORDINATE = 1e9

#: Largest |t| of a track sample (s): about 31,700 years, room for any clock (Unix seconds
#: and milliseconds included) while differences of times stay exact enough and finite.
MAX_TIME = 1e12

#: Fastest a track may move between two samples (m/s): far above any pedestrian or tracker
#: glitch, and low enough that squares and sums of velocities stay finite.
MAX_TRACK_SPEED = 1e4

#: Smallest grid spacing an estimate accepts (m): a millimetre; bounds must be at least as
#: wide and high.
MIN_CELL_SIZE = 1e-3

#: Range of the time between annotated frames of an ETH/UCY file (s).
MIN_FRAME_INTERVAL = 1e-6
MAX_FRAME_INTERVAL = 1e6

#: Kernel mass below which a node has no velocity estimate of its own.
TINY = 1e-12

#: The Gaussian kernel is cut off at this many standard deviations (scipy's default).
TRUNCATE = 4.0

#: Smallest bandwidth, in grid cells: below it the kernel no longer smooths (cloud-in-cell
#: binning already spreads a sample over one cell), and its normalisation 1 / h^2 blows up.
MIN_BANDWIDTH_CELLS = 0.1

#: Default bound on grid cells x kernel radius (cells) per smoothing: about 0.1-0.2 s of one
#: core each; the largest cross-validation candidate (6 cells) fits it on a 4 M-cell grid.
MAX_KERNEL_WORK = 100_000_000


class TrackError(PlanningError):
    """Tracks that cannot be used: malformed rows, NaN, duplicates, unsorted times..."""

    code = "invalid_tracks"


@dataclass(frozen=True, eq=False)
class Tracks:
    """Pedestrian samples sorted by (track, time): ``track`` (N,) int index into ``ids``,
    ``t`` (N,) s, ``x``, ``y`` (N,) m."""

    ids: tuple[Any, ...]
    track: np.ndarray
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray

    @property
    def count(self) -> int:
        return len(self.t)

    def window(self, start: float | None, stop: float | None) -> "Tracks":
        """The samples with start <= t < stop (either bound optional)."""
        keep = np.ones(self.count, dtype=bool)
        if start is not None:
            keep &= self.t >= start
        if stop is not None:
            keep &= self.t < stop
        return Tracks(self.ids, self.track[keep], self.t[keep], self.x[keep], self.y[keep])

    def during(self, intervals: np.ndarray) -> Tracks:
        """The samples inside any of the sorted disjoint (K, 2) [from, to] intervals (s),
        from <= t < to (as a window)."""
        k = np.searchsorted(intervals[:, 0], self.t, side="right") - 1
        keep = (k >= 0) & (self.t < intervals[np.maximum(k, 0), 1])
        return Tracks(self.ids, self.track[keep], self.t[keep], self.x[keep], self.y[keep])


def make_tracks(ids: Sequence[Any], t: Sequence[float], x: Sequence[float],
                y: Sequence[float], where: str = "tracks") -> Tracks:
    """Validate and sort samples given as parallel arrays (one id per sample).

    Raises TrackError naming the problem: non-finite values, a track with the same time
    twice, or times that go backwards within a track (in input order).
    """
    t_arr, x_arr, y_arr = (np.asarray(a, dtype=np.float64) for a in (t, x, y))
    if not (len(ids) == len(t_arr) == len(x_arr) == len(y_arr)):
        raise TrackError(f"{where}: t, x and y must have one value per sample",
                         parameter=where)
    if len(t_arr) == 0:
        raise TrackError(f"{where}: there are no samples", parameter=where)
    for name, arr in (("t", t_arr), ("x", x_arr), ("y", y_arr)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if len(bad):
            raise TrackError(f"{where}: {name} of sample {bad[0]} (track {ids[bad[0]]!r}) is "
                             "not a finite number", parameter=where, sample=int(bad[0]))
    for name, arr, most, unit in (("t", t_arr, MAX_TIME, "s"), ("x", x_arr, MAX_COORDINATE, "m"),
                                  ("y", y_arr, MAX_COORDINATE, "m")):
        bad = np.flatnonzero(np.abs(arr) > most)
        if len(bad):
            raise TrackError(f"{where}: {name} of sample {bad[0]} (track {ids[bad[0]]!r}) is "
                             f"{arr[bad[0]]:g} {unit}, beyond ±{most:g} {unit}; give "
                             f"{'times' if name == 't' else 'positions'} within it (shift "
                             "the origin)", parameter=where, sample=int(bad[0]))
    unique, track = np.unique(np.asarray([str(i) for i in ids]), return_inverse=True)
    first_id = {}
    for i, key in zip(ids, [str(i) for i in ids]):
        first_id.setdefault(key, i)
    # Times must increase strictly within each track, in the order given.
    order = np.lexsort((np.arange(len(t_arr)), track))
    same = np.diff(track[order]) == 0
    step = np.diff(t_arr[order])
    if np.any(same & (step == 0)):
        k = int(np.flatnonzero(same & (step == 0))[0])
        raise TrackError(f"{where}: track {first_id[unique[track[order[k]]]]!r} has two samples "
                         f"at t = {t_arr[order[k]]:g} s; remove the duplicate",
                         parameter=where)
    if np.any(same & (step < 0)):
        k = int(np.flatnonzero(same & (step < 0))[0])
        raise TrackError(f"{where}: the times of track {first_id[unique[track[order[k]]]]!r} "
                         f"go backwards ({t_arr[order[k]]:g} s then {t_arr[order[k + 1]]:g} s); "
                         "give each track's samples in time order", parameter=where)
    return Tracks(tuple(first_id[u] for u in unique), track[order].astype(np.int64),
                  t_arr[order], x_arr[order], y_arr[order])


#: The byte-order mark U+FEFF, which spreadsheets and Windows editors write before UTF-8
#: text: a mark of the encoding, no part of the first column's name or number.
BYTE_ORDER_MARK = "\ufeff"


def _without_bom(text: str) -> str:
    return text[1:] if text.startswith(BYTE_ORDER_MARK) else text


def read_frames(text: str, frame_interval: float) -> Tracks:
    """ETH/UCY text: rows ``frame ped_id x y`` (whitespace separated), positions in metres.

    ``frame_interval`` is the time (s) between consecutive annotated frames (0.4 s for
    UCY and ETH Hotel, 0.667 s for the resampled ETH file); frame ids may step by any
    constant (ETH/UCY files step by 10), which is detected. A leading byte-order mark is
    ignored.
    """
    if not (math.isfinite(frame_interval)
            and MIN_FRAME_INTERVAL <= frame_interval <= MAX_FRAME_INTERVAL):
        raise InvalidParameterError(f"frame_interval must be a time between "
                                    f"{MIN_FRAME_INTERVAL:g} and {MAX_FRAME_INTERVAL:g} s "
                                    f"(0.4 for UCY and ETH Hotel), got {frame_interval:g}",
                                    parameter="frame_interval")
    rows = []
    for number, line in enumerate(_without_bom(text).splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) != 4:
            raise TrackError(f"line {number}: expected 4 columns (frame ped_id x y), got "
                             f"{len(parts)}", parameter="tracks", line=number)
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise TrackError(f"line {number}: columns must be numbers: {line.strip()!r}",
                             parameter="tracks", line=number) from None
    if not rows:
        raise TrackError("the file holds no samples", parameter="tracks")
    data = np.asarray(rows)
    frames = np.unique(data[:, 0])
    steps = np.diff(frames)
    if len(steps):
        values, counts = np.unique(steps, return_counts=True)
        step = float(values[np.argmax(counts)])  # the usual step, not a stray one
        multiples = steps / step
        if np.any(np.abs(multiples - np.round(multiples)) > 1e-6):
            odd = float(frames[1:][np.abs(multiples - np.round(multiples)) > 1e-6][0])
            raise TrackError(f"frame ids step by {step:g}, but frame {odd:g} is off that "
                             "grid; check the file (or resample it)", parameter="tracks")
    else:
        step = 1.0
    with np.errstate(over="ignore"):  # frame ids too far apart: make_tracks refuses them
        t = (data[:, 0] - frames[0]) / step * frame_interval
    ids = [int(p) if float(p).is_integer() else p for p in data[:, 1]]
    return make_tracks(ids, t, data[:, 2], data[:, 3])


COLUMN_NAMES = {"id": ("id", "track", "track_id", "ped", "ped_id", "person", "person_id"),
                "t": ("t", "time", "time_s", "timestamp"),
                "x": ("x", "x_m"), "y": ("y", "y_m")}


def read_csv(text: str, header: bool = True) -> Tracks:
    """CSV with a header naming (case-insensitively) id, t, x, y columns (aliases like
    ``track``, ``time_s``, ``x_m`` are understood; other columns are ignored). Without a
    header the first four columns are t, id, x, y (the ATC layout). A leading byte-order
    mark (as spreadsheets write) is ignored."""
    try:
        rows = [r for r in csv.reader(io.StringIO(_without_bom(text), newline=""))
                if r and not r[0].startswith("#")]
    except csv.Error as exc:
        raise TrackError(f"the CSV cannot be read: {exc}", parameter="tracks") from None
    if not rows:
        raise TrackError("the CSV holds no rows", parameter="tracks")
    if header:
        names = [c.strip().lower() for c in rows[0]]
        index = {}
        for key, aliases in COLUMN_NAMES.items():
            found = [names.index(a) for a in aliases if a in names]
            if not found:
                raise TrackError(
                    f"the CSV header {rows[0]} has no {key} column; name one of "
                    f"{', '.join(aliases)} (or send header=false for t,id,x,y columns)",
                    parameter="tracks")
            index[key] = found[0]
        rows = rows[1:]
    else:
        index = {"t": 0, "id": 1, "x": 2, "y": 3}
    try:
        t = [float(r[index["t"]]) for r in rows]
        x = [float(r[index["x"]]) for r in rows]
        y = [float(r[index["y"]]) for r in rows]
        ids = [r[index["id"]].strip() for r in rows]
    except (ValueError, IndexError) as exc:
        raise TrackError(f"a CSV row is not numeric or too short: {exc}",
                         parameter="tracks") from None
    return make_tracks(ids, t, x, y)


def tracks_from_records(records: Iterable[dict[str, Any]]) -> Tracks:
    """Tracks given as ``[{"id": ..., "t": [...], "x": [...], "y": [...]}, ...]``."""
    ids: list[Any] = []
    t: list[float] = []
    x: list[float] = []
    y: list[float] = []
    seen = set()
    for k, record in enumerate(records):
        where = f"tracks[{k}]"
        if str(record["id"]) in seen:
            raise TrackError(f"{where}: track id {record['id']!r} is used twice",
                             parameter=where)
        seen.add(str(record["id"]))
        n = len(record["t"])
        if not (len(record["x"]) == len(record["y"]) == n):
            raise TrackError(f"{where}: t, x and y must have the same length", parameter=where)
        if n < 2:
            raise TrackError(f"{where}: track {record['id']!r} has {n} sample(s); a track needs "
                             "at least 2 to give a velocity", parameter=where)
        steps = np.diff(np.asarray(record["t"], dtype=np.float64))
        if np.any(steps == 0):
            raise TrackError(f"{where}: track {record['id']!r} has two samples at the same time",
                             parameter=where)
        if np.any(steps < 0):
            raise TrackError(f"{where}: the times of track {record['id']!r} are not increasing",
                             parameter=where)
        ids += [record["id"]] * n
        t += list(record["t"])
        x += list(record["x"])
        y += list(record["y"])
    if not ids:
        raise TrackError("there are no tracks", parameter="tracks")
    return make_tracks(ids, t, x, y)


@dataclass(frozen=True, eq=False)
class Motion:
    """What the tracks say: velocity samples at segment midpoints (``position``,
    ``velocity``, ``dwell`` = the time between the two samples, ``track``), and extra
    presence at sample positions (``presence_position``, ``presence_dwell`` s): a nominal
    step for samples with no neighbour in time, half a step at both ends of each run of
    samples, so that a track of N samples accounts for N steps of presence."""

    position: np.ndarray
    velocity: np.ndarray
    dwell: np.ndarray
    track: np.ndarray
    presence_position: np.ndarray
    presence_dwell: np.ndarray
    duration: float


def nominal_step(tracks: Tracks) -> float:
    """The median time (s) between consecutive samples of a track (1 s if no track has two
    samples): the time one sample stands for."""
    same = np.diff(tracks.track) == 0
    return float(np.median(np.diff(tracks.t)[same])) if same.any() else 1.0


def observed_intervals(times: np.ndarray, max_gap: float = MAX_GAP, step: float = 0.0,
                       window: tuple[float | None, float | None] = (None, None)
                       ) -> np.ndarray:
    """The time someone was watching, inferred from sample times ``times`` (s, any order):
    (K, 2) disjoint [from, to] intervals (s) sorted by time, intersected with ``window``
    (start <= t < stop, either bound optional; times outside it are ignored).

    Sample times closer than ``max_gap`` (s) to the next one belong to the same interval,
    which reaches half a ``step`` (s, the time one sample stands for) beyond its first and
    last sample; a longer stretch with no sample anywhere is not observed. A window bound
    within ``max_gap`` of the nearest interval extends it to the bound (nobody in view at
    the start or end of a window is still observed). Raises InvalidParameterError for a
    ``max_gap`` that is not a finite time > 0 s.
    """
    if not (math.isfinite(max_gap) and max_gap > 0):
        raise InvalidParameterError(f"max_gap must be a finite time > 0 s, got {max_gap!r}",
                                    parameter="max_gap")
    t = np.unique(np.asarray(times, dtype=np.float64))
    start, stop = window
    if start is not None:
        t = t[t >= start]
    if stop is not None:
        t = t[t < stop]
    if len(t) == 0:
        return np.empty((0, 2))
    breaks = np.flatnonzero(np.diff(t) > max_gap)
    runs = np.column_stack([t[np.r_[0, breaks + 1]] - 0.5 * step,
                            t[np.r_[breaks, len(t) - 1]] + 0.5 * step])
    if start is not None and runs[0, 0] - start <= max_gap:
        runs[0, 0] = min(runs[0, 0], start)
    if stop is not None and stop - runs[-1, 1] <= max_gap:
        runs[-1, 1] = max(runs[-1, 1], stop)
    return clip_intervals(runs, window)


def clip_intervals(intervals: np.ndarray, window: tuple[float | None, float | None]
                   ) -> np.ndarray:
    """Sorted disjoint (K, 2) intervals (s) intersected with ``window`` = (start, stop) s,
    either bound optional; empty intersections are dropped."""
    out = np.array(intervals, dtype=np.float64).reshape(-1, 2)
    if window[0] is not None:
        out[:, 0] = np.maximum(out[:, 0], window[0])
    if window[1] is not None:
        out[:, 1] = np.minimum(out[:, 1], window[1])
    return out[out[:, 1] > out[:, 0]]


def merge_intervals(intervals: Sequence[Sequence[float]]) -> np.ndarray:
    """Caller-given [from, to] intervals (s) as sorted disjoint (K, 2) intervals, their
    union. Raises InvalidParameterError naming the first interval that is not two finite
    times with from < to (or if there is none), LimitExceededError if there are more than
    :data:`MAX_OBSERVED_INTERVALS`."""
    if len(intervals) > MAX_OBSERVED_INTERVALS:
        raise LimitExceededError(f"{len(intervals)} observed intervals, more than the "
                                 f"{MAX_OBSERVED_INTERVALS} allowed; merge adjacent ones",
                                 parameter="observed", limit="observed intervals",
                                 maximum=MAX_OBSERVED_INTERVALS, actual=len(intervals))
    if len(intervals) == 0:
        raise InvalidParameterError("observed must hold at least one [from, to] interval",
                                    parameter="observed")
    rows = []
    for k, pair in enumerate(intervals):
        values = list(pair)
        if not (len(values) == 2 and all(isinstance(v, numbers.Real) and math.isfinite(v)
                                         for v in values) and values[0] < values[1]):
            raise InvalidParameterError(f"observed[{k}] must be [from, to] with finite times "
                                        f"and from < to, got {values!r}",
                                        parameter=f"observed[{k}]")
        rows.append(values)
    data = np.asarray(rows, dtype=np.float64)
    data = data[np.argsort(data[:, 0], kind="stable")]
    merged = [data[0].copy()]
    for lo, hi in data[1:]:
        if lo <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], hi)
        else:
            merged.append(np.array([lo, hi]))
    return np.asarray(merged)


def motion(tracks: Tracks, max_gap_steps: float = MAX_GAP_STEPS) -> Motion:
    """Finite differences along each track, not across gaps of more than ``max_gap_steps``
    nominal steps (the median step of all tracks)."""
    same = np.diff(tracks.track) == 0
    dt = np.diff(tracks.t)
    nominal = nominal_step(tracks)
    pair = same & (dt <= max_gap_steps * nominal)
    i = np.flatnonzero(pair)
    p0 = np.column_stack([tracks.x[i], tracks.y[i]])
    p1 = np.column_stack([tracks.x[i + 1], tracks.y[i + 1]])
    with np.errstate(over="ignore"):  # samples too close in time: refused just below
        velocity = (p1 - p0) / dt[i, None]
        fast = np.flatnonzero(~(np.hypot(velocity[:, 0], velocity[:, 1]) <= MAX_TRACK_SPEED))
    if len(fast):
        k = int(i[fast[0]])
        raise TrackError(f"track {tracks.ids[tracks.track[k]]!r} moves faster than "
                         f"{MAX_TRACK_SPEED:g} m/s between t = {tracks.t[k]:g} s and "
                         f"{tracks.t[k + 1]:g} s; check its times (s) and positions (m)",
                         parameter="tracks")
    has_next = np.zeros(tracks.count, dtype=bool)
    has_prev = np.zeros(tracks.count, dtype=bool)
    has_next[i] = True
    has_prev[i + 1] = True
    extra = (0.5 * (~has_prev).astype(float) + 0.5 * (~has_next).astype(float)) * nominal
    keep = extra > 0
    span = float(tracks.t.max() - tracks.t.min()) + nominal
    return Motion(0.5 * (p0 + p1), velocity, dt[i], tracks.track[i],
                  np.column_stack([tracks.x[keep], tracks.y[keep]]), extra[keep], span)


@dataclass(frozen=True, eq=False)
class Estimate:
    """An estimated field and how it was made: ``support`` (ny, nx) kernel-weighted velocity
    samples per node, the bandwidth (m), the cross-validation scores (bandwidth ->
    mean held-out log-likelihood), counts, and the ``observed`` (K, 2) [from, to] intervals
    (s, read-only) whose total length is ``duration`` (s), the time densities are per."""

    field: CrowdField
    support: np.ndarray
    bandwidth: float
    cv_scores: dict[float, float]
    tracks: int
    samples: int
    velocity_samples: int
    duration: float
    prior_variance: float
    observed: np.ndarray


def fit_bounds(tracks: Tracks, margin: float = 1.0) -> tuple[float, float, float, float]:
    """The data's extent grown by ``margin`` metres (within ±MAX_COORDINATE)."""
    lo, hi = -MAX_COORDINATE, MAX_COORDINATE  # samples are within them: so are the bounds
    return (max(float(tracks.x.min() - margin), lo), max(float(tracks.y.min() - margin), lo),
            min(float(tracks.x.max() + margin), hi), min(float(tracks.y.max() + margin), hi))


class _Grid:
    def __init__(self, bounds: Sequence[float], cell: float, max_nodes: int) -> None:
        xmin, ymin, xmax, ymax = (float(b) for b in bounds)
        if not all(math.isfinite(v) and abs(v) <= 1e9 for v in (xmin, ymin, xmax, ymax)):
            raise InvalidParameterError("bounds must be finite and within ±1e9 m",
                                        parameter="bounds")
        if not (xmax > xmin and ymax > ymin):
            raise InvalidParameterError("bounds must have xmin < xmax and ymin < ymax",
                                        parameter="bounds")
        if not (math.isfinite(cell) and cell >= MIN_CELL_SIZE):
            raise InvalidParameterError(f"cell_size must be at least {MIN_CELL_SIZE:g} m, got "
                                        f"{cell:g}", parameter="cell_size")
        if not (xmax - xmin >= MIN_CELL_SIZE and ymax - ymin >= MIN_CELL_SIZE):
            # Narrower grids have spacings whose inverses (kernel widths in cells) overflow.
            raise InvalidParameterError(
                f"bounds [{xmin:g}, {ymin:g}, {xmax:g}, {ymax:g}] must be at least "
                f"{MIN_CELL_SIZE:g} m wide and high; give wider bounds", parameter="bounds")
        # Both below 2e12 (extents up to 2e9 m, cells from 1e-3 m): round() cannot overflow.
        nodes = (round((xmax - xmin) / cell) + 1) * (round((ymax - ymin) / cell) + 1)
        if nodes > max_nodes:
            raise LimitExceededError(f"a {cell:g} m grid over these bounds has {nodes} grid "
                                     f"cells (nx * ny), more than the {max_nodes} allowed; "
                                     "split the request (smaller bounds) or use a larger "
                                     "cell_size",
                                     parameter="cell_size", limit="grid cells (nx * ny)",
                                     maximum=max_nodes, actual=nodes)
        self.nx = max(int(round((xmax - xmin) / cell)) + 1, 2)
        self.ny = max(int(round((ymax - ymin) / cell)) + 1, 2)
        self.bounds = (xmin, ymin, xmax, ymax)
        self.dx = (xmax - xmin) / (self.nx - 1)
        self.dy = (ymax - ymin) / (self.ny - 1)

    def bin(self, points: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Linear (cloud-in-cell) binning of weighted points onto the nodes."""
        out = np.zeros(self.ny * self.nx)
        if len(points) == 0:
            return out.reshape(self.ny, self.nx)
        gx = (points[:, 0] - self.bounds[0]) / self.dx
        gy = (points[:, 1] - self.bounds[1]) / self.dy
        # Samples outside the bounds count for nothing (not piled onto the border).
        inside = (gx >= 0) & (gx <= self.nx - 1) & (gy >= 0) & (gy <= self.ny - 1)
        gx, gy, weights = gx[inside], gy[inside], weights[inside]
        col = np.minimum(gx.astype(np.intp), self.nx - 2)
        row = np.minimum(gy.astype(np.intp), self.ny - 2)
        tx, ty = gx - col, gy - row
        base = row * self.nx + col
        for offset, w in ((0, (1 - tx) * (1 - ty)), (1, tx * (1 - ty)),
                          (self.nx, (1 - tx) * ty), (self.nx + 1, tx * ty)):
            out += np.bincount(base + offset, weights=weights * w, minlength=out.size)
        return out.reshape(self.ny, self.nx)

    def smooth(self, binned: np.ndarray, bandwidth: float) -> np.ndarray:
        """Convolve with a Gaussian of ``bandwidth`` m (zero outside the grid)."""
        return gaussian_filter(binned, sigma=(bandwidth / self.dy, bandwidth / self.dx),
                               mode="constant", truncate=TRUNCATE)

    def kernel_radius(self, bandwidth: float) -> int:
        """Radius in cells of the truncated kernel of ``bandwidth`` m (as scipy cuts it)."""
        return int(TRUNCATE * bandwidth / min(self.dx, self.dy) + 0.5)

    def check_bandwidth(self, bandwidth: float, max_kernel_work: int,
                        parameter: str = "bandwidth") -> None:
        """Refuse a bandwidth (m) too small to smooth on this grid (InvalidParameterError)
        or whose smoothing would cost more than ``max_kernel_work`` grid cells x kernel
        radius in cells (LimitExceededError), naming what to change."""
        cell = max(self.dx, self.dy)
        if not (math.isfinite(bandwidth) and bandwidth >= MIN_BANDWIDTH_CELLS * cell):
            raise InvalidParameterError(
                f"bandwidth must be at least {MIN_BANDWIDTH_CELLS:g} grid cells "
                f"({MIN_BANDWIDTH_CELLS * cell:g} m on this {cell:g} m grid), got "
                f"{bandwidth:g} m: a narrower kernel does not smooth; give a larger "
                "bandwidth or omit it to choose one by cross-validation",
                parameter=parameter, minimum=MIN_BANDWIDTH_CELLS * cell)
        cells = self.nx * self.ny
        radius = self.kernel_radius(bandwidth)
        work = cells * radius
        if work > max_kernel_work:
            raise LimitExceededError(
                f"a {bandwidth:g} m bandwidth on {cell:g} m cells is a kernel of radius "
                f"{radius} cells; over {cells} grid cells that is {work} (grid cells x kernel "
                f"radius in cells), more than the {max_kernel_work} allowed; use a smaller "
                "bandwidth, a larger cell_size or smaller bounds",
                parameter=parameter, limit="grid cells x kernel radius (cells)",
                maximum=int(max_kernel_work), actual=int(work))

    def sample(self, grid: np.ndarray, points: np.ndarray) -> np.ndarray:
        gx = np.clip((points[:, 0] - self.bounds[0]) / self.dx, 0, self.nx - 1)
        gy = np.clip((points[:, 1] - self.bounds[1]) / self.dy, 0, self.ny - 1)
        col = np.minimum(gx.astype(np.intp), self.nx - 2)
        row = np.minimum(gy.astype(np.intp), self.ny - 2)
        tx, ty = gx - col, gy - row
        return ((grid[row, col] * (1 - tx) + grid[row, col + 1] * tx) * (1 - ty)
                + (grid[row + 1, col] * (1 - tx) + grid[row + 1, col + 1] * tx) * ty)


def _moments(grid: _Grid, m: Motion, bandwidth: float, prior_variance: float,
             prior_samples: float, cancellation: Cancellation) -> tuple[np.ndarray, ...]:
    """Smoothed (support, mu_x, mu_y, s2) on the grid from velocity samples."""
    ones = np.ones(len(m.position))
    area = grid.dx * grid.dy
    sums = []
    # Kernel mass per node in "samples": binned counts smoothed, per unit cell area; then
    # the kernel-weighted sums of u, v and |V|^2.
    for values in (ones, m.velocity[:, 0], m.velocity[:, 1], np.sum(m.velocity**2, axis=1)):
        cancellation.check()  # each smoothing is one long C call: check between them
        sums.append(grid.smooth(grid.bin(m.position, values), bandwidth))
    mass = sums.pop(0)
    # Shrink toward mu = 0 and s2 = prior with the weight of prior_samples samples.
    weight = mass + prior_samples * area / (2 * math.pi * bandwidth**2)
    mu_x, mu_y = sums[0] / weight, sums[1] / weight
    second = (sums[2] + (weight - mass) * prior_variance) / weight
    s2 = np.maximum(second - mu_x**2 - mu_y**2, 0.0)
    support = mass / (area / (2 * math.pi * bandwidth**2))
    return support, mu_x, mu_y, s2


def log_likelihood(mu: np.ndarray, s2: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """Log density of velocities (N, 2) under isotropic Gaussians N(mu, s2 / 2 I)."""
    s2 = np.maximum(s2, 1e-6)
    return -np.log(math.pi * s2) - np.sum((velocity - mu) ** 2, axis=1) / s2


def estimate_field(
    tracks: Tracks,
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
    cancellation: Cancellation | None = None,
) -> Estimate:
    """Estimate density, mean velocity and variance on a grid from pedestrian tracks.

    ``cell_size`` (m) and ``bounds`` (m, default: the data's extent plus 1 m) fix the grid;
    ``bandwidth`` (m) the Gaussian kernel, chosen by ``folds``-fold track-wise
    cross-validation when None; ``window`` (s) restricts the samples to start <= t < stop.
    Density is people per m^2 while observed: presence divided by the observed time (s),
    the union of the ``observed`` [from, to] intervals (s, in the tracks' clock) when given
    (samples outside them are dropped), else inferred from the samples with gaps of more
    than ``max_gap`` s unobserved (:func:`observed_intervals`), in both cases intersected
    with ``window``; so the same recording given twice, far apart in time, gives the same
    density as once.
    Places nobody was seen in have zero density, so a planner sees them as free and empty;
    ``block_below`` (kernel-weighted samples) turns the cells whose support is below it
    into obstacles instead, for scenes where unobserved means walls or out of view.

    ``bandwidth`` must be at least :data:`MIN_BANDWIDTH_CELLS` cells, and grid cells times
    the kernel radius in cells at most ``max_kernel_work`` (the cost of one smoothing);
    ``cancellation``, when cancelled, stops the estimate at its next smoothing with a
    :class:`core.errors.CancelledError`.
    """
    cancellation = cancellation or Cancellation()
    if not (math.isfinite(max_gap) and max_gap > 0):
        raise InvalidParameterError(f"max_gap must be a finite time > 0 s, got {max_gap!r}",
                                    parameter="max_gap")
    tracks = tracks.window(*window)
    if tracks.count == 0:
        raise TrackError("no samples fall in the time window", parameter="window")
    if observed is not None:
        intervals = clip_intervals(merge_intervals(observed), window)
        tracks = tracks.during(intervals)
        if tracks.count == 0:
            raise TrackError("no samples fall in the observed intervals (within the time "
                             "window); give intervals in the tracks' clock",
                             parameter="observed")
    else:
        intervals = observed_intervals(tracks.t, max_gap, nominal_step(tracks), window)
    intervals.setflags(write=False)
    m = replace(motion(tracks), duration=float(np.sum(intervals[:, 1] - intervals[:, 0])))
    if len(m.velocity) == 0:
        raise TrackError("no track has two samples close enough in time to give a velocity",
                         parameter="tracks")
    grid = _Grid(bounds if bounds is not None else fit_bounds(tracks), cell_size, max_nodes)
    speed2 = np.sum(m.velocity**2, axis=1)
    pooled_mean = np.average(m.velocity, axis=0, weights=m.dwell)
    prior_variance = float(np.average(speed2, weights=m.dwell) - pooled_mean @ pooled_mean)
    scores: dict[float, float] = {}
    if bandwidth is None:
        # The widest candidate costs the most: if it fits, they all do.
        grid.check_bandwidth(max(BANDWIDTH_CELLS) * max(grid.dx, grid.dy), max_kernel_work,
                             parameter="cell_size")
        bandwidth, scores = _cross_validate(grid, m, prior_variance, prior_samples, folds,
                                            cancellation)
    else:
        grid.check_bandwidth(bandwidth, max_kernel_work)
    support, mu_x, mu_y, s2 = _moments(grid, m, bandwidth, prior_variance, prior_samples,
                                       cancellation)
    # Density: time each pedestrian spent near each node, per second of observation.
    cancellation.check()
    presence = grid.bin(m.position, m.dwell) + grid.bin(m.presence_position,
                                                        m.presence_dwell)
    density = grid.smooth(presence, bandwidth) / (grid.dx * grid.dy) / m.duration
    obstacles = [] if block_below is None else _unsupported_cells(grid, support, block_below)
    field = CrowdField.from_grids(grid.bounds, np.maximum(density, 0.0), mu_x, mu_y, s2,
                                  obstacles)
    support.setflags(write=False)
    return Estimate(field, support, float(bandwidth), scores, len(np.unique(tracks.track)),
                    tracks.count, len(m.velocity), m.duration, prior_variance, intervals)


def _unsupported_cells(grid: _Grid, support: np.ndarray, threshold: float) -> list:
    """The grid cells all four of whose nodes have support below ``threshold``, merged
    into polygons."""
    if not (math.isfinite(threshold) and threshold >= 0):
        raise InvalidParameterError("block_below must be a support >= 0",
                                    parameter="block_below")
    low = support < threshold
    cells = low[:-1, :-1] & low[1:, :-1] & low[:-1, 1:] & low[1:, 1:]
    if cells.all():
        raise InvalidParameterError(f"block_below {threshold:g} blocks every cell (the most "
                                    f"support of any node is {float(support.max()):.3g}), "
                                    "leaving no free space; give a lower block_below",
                                    parameter="block_below")
    rows, cols = np.nonzero(cells)
    if len(rows) == 0:
        return []
    x0 = grid.bounds[0] + cols * grid.dx
    y0 = grid.bounds[1] + rows * grid.dy
    boxes = shapely.box(x0, y0, x0 + grid.dx, y0 + grid.dy)
    merged = shapely.union_all(boxes)
    parts = merged.geoms if isinstance(merged, shapely.MultiPolygon) else [merged]
    return [p for p in parts if p.area > 0]


def _cross_validate(grid: _Grid, m: Motion, prior_variance: float, prior_samples: float,
                    folds: int, cancellation: Cancellation) -> tuple[float, dict[float, float]]:
    """Bandwidth maximising the held-out log-likelihood, folds split by track."""
    fold = (m.track * 2654435761 % 2**32) % max(folds, 2)  # deterministic track hash
    scores = {}
    for cells in BANDWIDTH_CELLS:
        h = cells * max(grid.dx, grid.dy)
        total, count = 0.0, 0
        for k in range(max(folds, 2)):
            test = fold == k
            if not test.any() or test.all():
                continue
            train = Motion(m.position[~test], m.velocity[~test], m.dwell[~test],
                           m.track[~test], m.presence_position, m.presence_dwell, m.duration)
            _, mu_x, mu_y, s2 = _moments(grid, train, h, prior_variance, prior_samples,
                                         cancellation)
            p = m.position[test]
            mu = np.column_stack([grid.sample(mu_x, p), grid.sample(mu_y, p)])
            total += float(log_likelihood(mu, grid.sample(s2, p), m.velocity[test]).sum())
            count += int(test.sum())
        scores[round(h, 6)] = total / max(count, 1)
    best = max(scores, key=lambda h: scores[h])
    return best, scores
