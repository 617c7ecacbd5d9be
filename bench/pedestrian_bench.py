"""Crowd fields estimated from real pedestrian tracks (ETH/UCY): validation and replay.

Run from the repository root::

    .venv/bin/python bench/pedestrian_bench.py            # full run, about 15 s
    .venv/bin/python bench/pedestrian_bench.py --quick    # fewer pairs, a few seconds

Scenes: ETH (``eth/biwi_eth.txt``, 0.667 s per row step, see the data README), Hotel,
Zara 1-3 (0.4 s). The data are read from ``--data`` (default
``/work/shared/data/pedestrians``); nothing of them is copied into the repository.

1. **Validation.** Each scene is split by time: the first 70 % of its span estimates a
   field (:func:`core.estimate.tracks.estimate_field`, 0.5 m cells, bounds = the whole scene's
   extent + 1 m, bandwidth by track-wise cross-validation), the last 30 % tests it. The
   test velocities (:func:`core.estimate.tracks.motion` on the test window) are scored by their
   mean log-likelihood under the isotropic Gaussian N(mu(x), s2(x)/2 I)
   (:func:`core.estimate.tracks.log_likelihood`) and by the mean error ||v - mu(x)||, against two
   baselines fitted on the training part: one global mean and variance, and zero velocity
   with variance mean ||v||^2.
2. **Replay.** On each scene's estimated field (no obstacles: free space = bounds), random
   start/goal pairs (seeded; >= 4 m apart; both where the estimate's support is at least
   ``SUPPORT_MIN`` kernel-weighted velocity samples) are planned with the social planner;
   the naive plan is the same PlanResult's shortest path (``baseline_path``, profiled with
   :func:`core.cost.trajectory.evaluate_path`). The robot then follows each plan with its speed
   profile through the held-out recorded pedestrians, from a random start time in the test
   window that fits both plans of the pair (the same for both). Pedestrian positions are
   linear in time between consecutive samples of one track (not across gaps of more than
   2.5 nominal steps). Every ``DT`` s (midpoint rule) we add
   ``DT * sum_{peds within R} ||v_ped - v_robot||^2 / (pi R^2)`` (realised invasiveness, the
   units of the model's integral of I dt), count distinct pedestrians that come within
   ``CLOSE`` m, and keep the minimum distance to anyone.
3. **Control** (skip with ``--no-confined``): the same replay with free space confined to
   where the training data saw people walk (cells of support < ``SUPPORT_MIN`` and the
   margin outside the data's extent are obstacles), since no obstacle maps are used and the
   social planner otherwise routes through empty places (largely that margin).

Writes ``bench/results/pedestrians.json`` (every number, per pair too),
``bench/results/pedestrians.md`` (the tables, also printed) and ``docs/pedestrians_zara2.png``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import scipy.stats
import shapely

REPO_DIR = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_DIR))

from core import (
    CostModel,
    CrowdField,
    Planner,
    PlanningError,
    RoadmapParams,
    evaluate_path,
)
from core.estimate.tracks import (
    MAX_GAP_STEPS,
    Tracks,
    estimate_field,
    fit_bounds,
    log_likelihood,
    motion,
    read_frames,
)
from core.paper.figures import plan_figure, png_bytes

DATA_DIR = Path("/work/shared/data/pedestrians")
RESULTS_DIR = REPO_DIR / "bench" / "results"
FIGURE = REPO_DIR / "docs" / "pedestrians_zara2.png"

#: name -> (file under the data directory, seconds per row step)
SCENES = {
    "eth": ("eth/biwi_eth.txt", 0.667),
    "hotel": ("hotel/biwi_hotel.txt", 0.4),
    "zara1": ("zara1/crowds_zara01.txt", 0.4),
    "zara2": ("zara2/crowds_zara02.txt", 0.4),
    "zara3": ("zara3/crowds_zara03.txt", 0.4),
}

TRAIN_FRACTION = 0.7
CELL = 0.5            # m
BOUNDS_MARGIN = 1.0   # m around the whole scene's extent
SUPPORT_MIN = 5.0     # kernel-weighted velocity samples at start and goal
MIN_PAIR_DISTANCE = 4.0  # m
POINT_MARGIN = 0.3    # m inside the bounds
DT = 0.1              # s, replay time step
RADIUS = 1.0          # m, invasiveness disc
CLOSE = 0.5           # m, close pass
MODEL = CostModel()   # the paper's objective: lambda = 0, v >= 0.05 m/s, no speed cap


@dataclass(frozen=True)
class Settings:
    pairs: int
    samples: int
    seed: int


FULL = Settings(pairs=100, samples=5000, seed=2024)
QUICK = Settings(pairs=8, samples=3000, seed=2024)


# -- data ----------------------------------------------------------------------------------
def load_scene(data_dir: Path, name: str) -> Tracks:
    path, interval = SCENES[name]
    return read_frames((data_dir / path).read_text(), interval)


def split_time(tracks: Tracks) -> float:
    t0, t1 = float(tracks.t.min()), float(tracks.t.max())
    return t0 + TRAIN_FRACTION * (t1 - t0)


# -- 1. validation -------------------------------------------------------------------------
def scores(mu: np.ndarray, s2: np.ndarray, velocity: np.ndarray) -> dict[str, float]:
    """Mean log-likelihood and mean velocity error of test velocities under (mu, s2)."""
    mu = np.broadcast_to(mu, velocity.shape)
    s2 = np.broadcast_to(s2, velocity.shape[:1])
    error = np.hypot(*(velocity - mu).T)
    return {"loglik": float(np.mean(log_likelihood(mu, s2, velocity))),
            "vel_error": float(np.mean(error)),
            "vel_rms_error": float(np.sqrt(np.mean(error**2)))}


def validate(tracks: Tracks, split: float, bounds) -> tuple[dict, object]:
    estimate = estimate_field(tracks, cell_size=CELL, bounds=bounds, bandwidth=None,
                              window=(None, split))
    train = motion(tracks.window(None, split))
    test = motion(tracks.window(split, None))
    sample = estimate.field.sample(test.position)
    mean_v = train.velocity.mean(axis=0)
    global_s2 = float(np.mean(np.sum((train.velocity - mean_v) ** 2, axis=1)))
    zero_s2 = float(np.mean(np.sum(train.velocity**2, axis=1)))
    # Support at the test positions (bilinear on the node grid), to show coverage.
    sup = _bilinear(estimate.support, estimate.field, test.position)
    row = {
        "train_s": round(split - float(tracks.t.min()), 2),
        "test_s": round(float(tracks.t.max()) - split, 2),
        "train_velocities": len(train.velocity),
        "test_velocities": len(test.velocity),
        "train_tracks": len(np.unique(tracks.window(None, split).track)),
        "test_tracks": len(np.unique(tracks.window(split, None).track)),
        "bandwidth": estimate.bandwidth,
        "cv_scores": {str(k): v for k, v in estimate.cv_scores.items()},
        "prior_variance": estimate.prior_variance,
        "test_share_supported": float(np.mean(sup >= SUPPORT_MIN)),
        "slow_share_train": float(np.mean(np.hypot(*train.velocity.T) < 0.2)),
        "slow_share_test": float(np.mean(np.hypot(*test.velocity.T) < 0.2)),
        "people_present_train": _people_present(tracks.window(None, split), float(tracks.t.min()),
                                                split),
        "people_present_test": _people_present(tracks.window(split, None), split,
                                               float(tracks.t.max())),
        "estimate": scores(sample.velocity, sample.variance, test.velocity),
        "global": scores(mean_v, np.full(len(test.velocity), global_s2), test.velocity),
        "zero": scores(np.zeros(2), np.full(len(test.velocity), zero_s2), test.velocity),
        "global_mean": mean_v.tolist(),
        "global_variance": global_s2,
        "zero_variance": zero_s2,
    }
    est, glo, zer = row["estimate"], row["global"], row["zero"]
    row["beats_baselines_loglik"] = bool(est["loglik"] > max(glo["loglik"], zer["loglik"]))
    row["beats_baselines_vel_error"] = bool(
        est["vel_error"] < min(glo["vel_error"], zer["vel_error"]))
    return row, estimate


def _people_present(tracks: Tracks, start: float, stop: float) -> float:
    """Mean number of people in view: samples x nominal step / time span."""
    same = np.diff(tracks.track) == 0
    nominal = float(np.median(np.diff(tracks.t)[same]))
    return tracks.count * nominal / (stop - start + nominal)


def _bilinear(grid: np.ndarray, field, points: np.ndarray) -> np.ndarray:
    ny, nx = grid.shape
    dx, dy = field.spacing
    gx = np.clip((points[:, 0] - field.bounds.xmin) / dx, 0, nx - 1)
    gy = np.clip((points[:, 1] - field.bounds.ymin) / dy, 0, ny - 1)
    col = np.minimum(gx.astype(np.intp), nx - 2)
    row = np.minimum(gy.astype(np.intp), ny - 2)
    tx, ty = gx - col, gy - row
    return ((grid[row, col] * (1 - tx) + grid[row, col + 1] * tx) * (1 - ty)
            + (grid[row + 1, col] * (1 - tx) + grid[row + 1, col + 1] * tx) * ty)


# -- 2. replay -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Segments:
    """Pedestrian track segments [t0, t1) with linear motion p(t) = p0 + v (t - t0)."""

    track: np.ndarray
    t0: np.ndarray
    t1: np.ndarray
    p0: np.ndarray
    v: np.ndarray


def track_segments(tracks: Tracks, after: float) -> Segments:
    """Segments between consecutive samples of one track (gaps of more than
    MAX_GAP_STEPS nominal steps not bridged) that end after ``after``: only held-out
    positions are ever interpolated into the replay, which starts at or after it."""
    same = np.diff(tracks.track) == 0
    dt = np.diff(tracks.t)
    nominal = float(np.median(dt[same]))
    i = np.flatnonzero(same & (dt <= MAX_GAP_STEPS * nominal) & (tracks.t[1:] > after))
    p0 = np.column_stack([tracks.x[i], tracks.y[i]])
    p1 = np.column_stack([tracks.x[i + 1], tracks.y[i + 1]])
    return Segments(tracks.track[i], tracks.t[i], tracks.t[i + 1], p0, (p1 - p0) / dt[i, None])


def robot_motion(t: np.ndarray, x: np.ndarray, y: np.ndarray):
    """Midpoint sample times (K,), weights (K,), positions (K, 2) and velocities (K, 2) of
    following a profile (t non-decreasing; waypoints appear twice with the same t)."""
    duration = float(t[-1])
    steps = max(round(duration / DT), 1)
    h = duration / steps
    tau = (np.arange(steps) + 0.5) * h
    moving = np.flatnonzero(np.diff(t) > 0)
    starts = t[moving]
    k = np.clip(np.searchsorted(starts, tau, side="right") - 1, 0, len(moving) - 1)
    piece = moving[k]
    span = t[piece + 1] - t[piece]
    vx = (x[piece + 1] - x[piece]) / span
    vy = (y[piece + 1] - y[piece]) / span
    frac = tau - t[piece]
    pos = np.column_stack([x[piece] + vx * frac, y[piece] + vy * frac])
    return tau, np.full(steps, h), pos, np.column_stack([vx, vy])


def replay(seg: Segments, start: float, t: np.ndarray, x: np.ndarray,
           y: np.ndarray) -> dict[str, float]:
    """Realised invasiveness, close passes and min distance of a robot following the
    profile (t, x, y) from ``start`` s through the recorded pedestrians ``seg``."""
    tau, weight, pos, vel = robot_motion(t, x, y)
    when = start + tau
    active = (seg.t1 > when[0]) & (seg.t0 <= when[-1])
    idx = np.flatnonzero(active)
    # Robot steps inside each active segment: t0 <= when[k] < t1 (half-open, so one
    # pedestrian is in at most one segment at a time).
    lo = np.searchsorted(when, seg.t0[idx], side="left")
    hi = np.searchsorted(when, seg.t1[idx], side="left")
    counts = np.maximum(hi - lo, 0)
    rep = np.repeat(np.arange(len(idx)), counts)
    if len(rep) == 0:
        return {"invasiveness": 0.0, "close": 0, "min_distance": math.inf, "peds_seen": 0}
    offsets = np.arange(len(rep)) - np.repeat(np.cumsum(counts) - counts, counts)
    step = lo[rep] + offsets
    s = idx[rep]
    ped_pos = seg.p0[s] + seg.v[s] * (when[step] - seg.t0[s])[:, None]
    distance = np.hypot(*(ped_pos - pos[step]).T)
    near = distance <= RADIUS
    rel2 = np.sum((seg.v[s] - vel[step]) ** 2, axis=1)
    inv = float(np.sum(weight[step][near] * rel2[near]) / (math.pi * RADIUS**2))
    close = len(np.unique(seg.track[s][distance <= CLOSE]))
    return {"invasiveness": inv, "close": close, "min_distance": float(distance.min()),
            "peds_seen": len(np.unique(seg.track[s]))}


def random_endpoints(estimate, rng: np.random.Generator, free=None):
    """Endless (start, goal) pairs in supported (and free) places, >= MIN_PAIR_DISTANCE apart."""
    b = estimate.field.bounds
    for _ in range(1_000_000):
        p = rng.uniform([b.xmin + POINT_MARGIN, b.ymin + POINT_MARGIN],
                        [b.xmax - POINT_MARGIN, b.ymax - POINT_MARGIN], size=(2, 2))
        if np.hypot(*(p[1] - p[0])) < MIN_PAIR_DISTANCE:
            continue
        if not np.all(_bilinear(estimate.support, estimate.field, p) >= SUPPORT_MIN):
            continue
        if free is not None and not free.contains(p).all():
            continue
        yield p[0], p[1]
    raise RuntimeError("could not find enough supported start/goal pairs")


def confined_field(estimate, extent) -> CrowdField:
    """The estimated field with every node of support < SUPPORT_MIN walled off (its cell,
    centred on the node, is an obstacle), and the margin outside the data's ``extent`` too:
    free space is where the training data saw people walk. A control for the missing
    obstacle maps."""
    f = estimate.field
    dx, dy = f.spacing
    rows, cols = np.nonzero(estimate.support < SUPPORT_MIN)
    x = f.bounds.xmin + cols * dx
    y = f.bounds.ymin + rows * dy
    boxes = shapely.box(x - dx / 2, y - dy / 2, x + dx / 2, y + dy / 2)
    outside = shapely.box(*f.bounds).difference(shapely.box(*extent))
    blocked = shapely.union_all(list(boxes) + [outside]).intersection(shapely.box(*f.bounds))
    obstacles = [] if blocked.is_empty else [
        g for g in getattr(blocked, "geoms", [blocked]) if g.geom_type == "Polygon"]
    return CrowdField.from_grids(f.bounds, f.density, f.velocity_x, f.velocity_y, f.variance,
                                 obstacles)


def path_shares(estimate, extent, path: np.ndarray) -> tuple[float, float]:
    """Shares of the path's length (a) through places with support below SUPPORT_MIN and
    (b) outside the data's extent, i.e. in the margin the bounds add around it."""
    a, b = path[:-1], path[1:]
    length = np.hypot(*(b - a).T)
    total = float(length.sum())
    if total == 0:
        return 0.0, 0.0
    n = np.maximum(np.ceil(length / 0.1), 1).astype(int)
    seg = np.repeat(np.arange(len(a)), n)
    frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + 0.5) / n[seg]
    pts = a[seg] + (b - a)[seg] * frac[:, None]
    piece = (length / n)[seg]
    low = _bilinear(estimate.support, estimate.field, pts) < SUPPORT_MIN
    outside = ((pts[:, 0] < extent[0]) | (pts[:, 1] < extent[1]) | (pts[:, 0] > extent[2])
               | (pts[:, 1] > extent[3]))
    return float(np.sum(piece[low]) / total), float(np.sum(piece[outside]) / total)


def replay_scene(tracks: Tracks, split: float, estimate, field: CrowdField, cfg: Settings,
                 rng: np.random.Generator) -> dict:
    extent = fit_bounds(tracks, 0.0)
    planner = Planner(field)
    params = RoadmapParams(samples=cfg.samples)
    t_build = time.perf_counter()
    roadmap = planner.roadmap(params)
    build_s = time.perf_counter() - t_build
    segments = track_segments(tracks, split)
    t_end = float(tracks.t.max())
    records = []
    failures = []
    t_plan = time.perf_counter()
    free = roadmap.free if field.obstacles else None
    for start, goal in random_endpoints(estimate, rng, free):
        if len(records) == cfg.pairs or len(failures) > 5 * cfg.pairs:
            break
        try:
            result = planner.plan(start, goal, roadmap=params, model=MODEL)
        except PlanningError as exc:
            failures.append({"start": start.tolist(), "goal": goal.tolist(),
                             "error": str(exc)})
            continue
        naive_profile, naive_totals = evaluate_path(field, result.baseline_path, MODEL)
        social_profile = result.profile
        longest = max(float(social_profile.t[-1]), float(naive_profile.t[-1]))
        if split + longest > t_end:
            failures.append({"start": start.tolist(), "goal": goal.tolist(),
                             "error": f"plan takes {longest:.1f} s, longer than the test window"})
            continue
        t0 = float(rng.uniform(split, t_end - longest))
        rec = {"start": start.tolist(), "goal": goal.tolist(), "t_start": t0,
               "same_path": bool(np.array_equal(result.path, result.baseline_path))}
        for name, profile, totals, path in (
                ("social", social_profile, result.totals, result.path),
                ("naive", naive_profile, naive_totals, result.baseline_path)):
            out = replay(segments, t0, profile.t, profile.x, profile.y)
            off_data, margin = path_shares(estimate, extent, path)
            out.update(predicted=totals.invasiveness, length=totals.length,
                       duration=totals.duration, off_data=off_data, margin=margin,
                       path=np.round(path, 3).tolist())
            rec[name] = out
        records.append(rec)
    plan_s = time.perf_counter() - t_plan
    return {"records": records, "failures": failures, "roadmap_build_s": build_s,
            "free_area_m2": roadmap.free.area, "roadmap_vertices": len(roadmap.vertices),
            "plan_and_replay_s": plan_s, "summary": summarise(records)}


def _stats(values) -> dict[str, float]:
    arr = np.asarray(values, dtype=float)
    arr = arr[np.isfinite(arr)]
    if len(arr) == 0:
        return {"mean": math.nan, "sd": math.nan, "n": 0}
    return {"mean": float(arr.mean()), "sd": float(arr.std(ddof=1)) if len(arr) > 1 else 0.0,
            "n": len(arr)}


def pearson(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 3 or np.std(a) == 0 or np.std(b) == 0:
        return math.nan
    return float(np.corrcoef(a, b)[0, 1])


def summarise(records: list[dict]) -> dict:
    out: dict = {"pairs": len(records),
                 "same_path": int(sum(r["same_path"] for r in records))}
    # Minimum distance only over pairs where someone was present for both plans.
    both = [r for r in records if np.isfinite(r["social"]["min_distance"])
            and np.isfinite(r["naive"]["min_distance"])]
    for name in ("social", "naive"):
        out[name] = {key: _stats([r[name][key] for r in records]) for key in
                     ("invasiveness", "predicted", "close", "length", "duration", "off_data",
                      "margin")}
        out[name]["min_distance"] = _stats([r[name]["min_distance"] for r in both])
    soc = np.array([r["social"]["invasiveness"] for r in records])
    nai = np.array([r["naive"]["invasiveness"] for r in records])
    differ = ~np.array([r["same_path"] for r in records], dtype=bool)
    out["social_lower_realised"] = int(np.sum(soc[differ] < nai[differ]))
    out["social_higher_realised"] = int(np.sum(soc[differ] > nai[differ]))
    out["pairs_differing"] = int(differ.sum())
    out["ties_at_zero"] = int(np.sum(differ & (soc == 0) & (nai == 0)))
    diff = soc[differ] - nai[differ]
    out["paired_difference"] = _stats(diff)
    out["paired_difference"]["se"] = (float(diff.std(ddof=1) / math.sqrt(len(diff)))
                                      if len(diff) > 1 else math.nan)
    nonzero = diff[diff != 0]
    out["wilcoxon_p"] = (float(scipy.stats.wilcoxon(nonzero).pvalue) if len(nonzero) >= 6
                         else math.nan)
    pred = [r[n]["predicted"] for r in records for n in ("social", "naive")]
    real = [r[n]["invasiveness"] for r in records for n in ("social", "naive")]
    out["pearson_pred_real"] = pearson(pred, real)
    for name in ("social", "naive"):
        out[f"pearson_pred_real_{name}"] = pearson([r[name]["predicted"] for r in records],
                                                   [r[name]["invasiveness"] for r in records])
    return out


# -- 3. figure and report -------------------------------------------------------------------
def write_figure(estimate, scene: dict) -> dict | None:
    """zara2's density with arrows and a typical pair: the one whose predicted relative
    saving (1 - social / naive) is the median of the scene's pairs with different plans."""
    records = [r for r in scene["records"] if not r["same_path"]] or scene["records"]
    if not records:
        return None
    saving = np.array([1 - r["social"]["predicted"] / max(r["naive"]["predicted"], 1e-12)
                       for r in records])
    pick = records[int(np.argsort(saving)[len(saving) // 2])]
    fig = plan_figure(estimate.field, np.asarray(pick["social"]["path"]),
                      np.asarray(pick["naive"]["path"]), pick["start"], pick["goal"],
                      layer="density",
                      title="zara2, first 70 %: estimated density and mean velocity; "
                            "a median pair")
    FIGURE.parent.mkdir(parents=True, exist_ok=True)
    FIGURE.write_bytes(png_bytes(fig))
    return {"file": str(FIGURE.relative_to(REPO_DIR)), "start": pick["start"],
            "goal": pick["goal"], "choice": "median predicted relative saving",
            "predicted": {"social": pick["social"]["predicted"],
                          "naive": pick["naive"]["predicted"]},
            "realised": {"social": pick["social"]["invasiveness"],
                         "naive": pick["naive"]["invasiveness"]},
            "length": {"social": pick["social"]["length"], "naive": pick["naive"]["length"]},
            "off_data": {"social": pick["social"]["off_data"],
                         "naive": pick["naive"]["off_data"]}}


def fmt(x: float, digits: int = 2) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def ms(stat: dict, digits: int = 2) -> str:
    return f"{fmt(stat['mean'], digits)} ± {fmt(stat['sd'], digits)}"


def validation_table(validation: dict) -> str:
    lines = [
        ("| scene | train / test (s) | people in view train / test | test vel. | "
        "bandwidth (m) | test in support | "
        "log-lik: estimate | global | zero | mean vel. error (m/s): estimate | global | zero | "
        "RMS error: estimate / global / zero | beats both |"),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, v in validation.items():
        e, g, z = v["estimate"], v["global"], v["zero"]
        ll, err = v["beats_baselines_loglik"], v["beats_baselines_vel_error"]
        beats = ("yes" if ll and err else
                 f"log-lik {'yes' if ll else 'no'}, mean error {'yes' if err else 'no'}")
        lines.append(
            f"| {name} | {v['train_s']:.0f} / {v['test_s']:.0f} | "
            f"{v['people_present_train']:.1f} / {v['people_present_test']:.1f} | "
            f"{v['test_velocities']} | "
            f"{v['bandwidth']:.2f} | {100 * v['test_share_supported']:.0f} % | "
            f"{e['loglik']:.3f} | {g['loglik']:.3f} | {z['loglik']:.3f} | "
            f"{e['vel_error']:.3f} | {g['vel_error']:.3f} | {z['vel_error']:.3f} | "
            f"{e['vel_rms_error']:.3f} / {g['vel_rms_error']:.3f} / {z['vel_rms_error']:.3f} | "
            f"{beats} |")
    return "\n".join(lines)


def replay_table(replays: dict) -> str:
    lines = [
        ("| scene | pairs (differ) | plan | realised inv. | predicted inv. | "
        "realised / predicted | close passes (< 0.5 m) | min distance (m) | "
        "length (m) | duration (s) | off-data share | in margin | "
        "social lower / higher / tie | "
        "paired diff. social - naive ± se (Wilcoxon p) | Pearson pred. vs real. |"),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, scene in replays.items():
        s = scene["summary"]
        for plan in ("social", "naive"):
            p = s[plan]
            ratio = (p["invasiveness"]["mean"] / p["predicted"]["mean"]
                     if p["predicted"]["mean"] else math.nan)
            first = plan == "social"
            ties = s["pairs_differing"] - s["social_lower_realised"] - s["social_higher_realised"]
            head = f"{s['pairs']} ({s['pairs_differing']})" if first else ""
            wins = (f"{s['social_lower_realised']} / {s['social_higher_realised']} / {ties}"
                    if first else "")
            corr = fmt(s["pearson_pred_real"]) if first else ""
            d = s["paired_difference"]
            paired = (f"{fmt(d['mean'])} ± {fmt(d['se'])} (p = {s['wilcoxon_p']:.1g})"
                      if first else "")
            lines.append(
                f"| {name if first else ''} | {head} | "
                f"{plan} | {ms(p['invasiveness'])} | {ms(p['predicted'])} | {fmt(ratio)} | "
                f"{ms(p['close'])} | {ms(p['min_distance'])} | {ms(p['length'], 1)} | "
                f"{ms(p['duration'], 1)} | {fmt(100 * p['off_data']['mean'], 0)} % | "
                f"{fmt(100 * p['margin']['mean'], 0)} % | "
                f"{wins} | {paired} | {corr} |")
    return "\n".join(lines)


def core_digest() -> str:
    hasher = hashlib.sha256()
    for path in sorted((REPO_DIR / "core").glob("*.py")):
        hasher.update(path.name.encode())
        hasher.update(path.read_bytes())
    return hasher.hexdigest()[:16]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer pairs, smaller roadmaps")
    parser.add_argument("--data", type=Path, default=DATA_DIR)
    parser.add_argument("--scenes", nargs="*", default=list(SCENES), choices=list(SCENES))
    parser.add_argument("--no-confined", action="store_true",
                        help="skip the control replay with free space = supported region")
    args = parser.parse_args(argv)
    cfg = QUICK if args.quick else FULL
    began = time.perf_counter()
    load_before = [round(v, 2) for v in os.getloadavg()]
    validation: dict = {}
    replays: dict = {}
    confined: dict = {}
    figure = None
    for name in args.scenes:
        k = list(SCENES).index(name)  # seeds do not depend on which scenes are run
        t0 = time.perf_counter()
        tracks = load_scene(args.data, name)
        split = split_time(tracks)
        bounds = fit_bounds(tracks, BOUNDS_MARGIN)
        validation[name], estimate = validate(tracks, split, bounds)
        validation[name]["bounds"] = list(bounds)
        rng = np.random.default_rng([cfg.seed, k])
        replays[name] = replay_scene(tracks, split, estimate, estimate.field, cfg, rng)
        if name == "zara2":
            figure = write_figure(estimate, replays[name])
        if not args.no_confined:
            rng = np.random.default_rng([cfg.seed, k, 1])
            confined[name] = replay_scene(tracks, split, estimate,
                                          confined_field(estimate, fit_bounds(tracks, 0.0)),
                                          cfg, rng)
        print(f"[{name}] {time.perf_counter() - t0:.1f} s: {replays[name]['summary']['pairs']} "
              f"pairs, {len(replays[name]['failures'])} failed"
              + (f"; confined {confined[name]['summary']['pairs']} pairs, "
                 f"{len(confined[name]['failures'])} failed" if name in confined else ""),
              file=sys.stderr, flush=True)
    elapsed = time.perf_counter() - began

    pooled_pred = [r[n]["predicted"] for s in replays.values() for r in s["records"]
                   for n in ("social", "naive")]
    pooled_real = [r[n]["invasiveness"] for s in replays.values() for r in s["records"]
                   for n in ("social", "naive")]
    all_beat = all(v["beats_baselines_loglik"] and v["beats_baselines_vel_error"]
                   for v in validation.values())
    result = {
        "meta": {
            "quick": args.quick, "settings": asdict(cfg), "elapsed_s": elapsed,
            "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.platform()}",
            "python": platform.python_version(), "numpy": np.__version__,
            "core_digest": core_digest(), "load_before": load_before,
            "load_after": [round(v, 2) for v in os.getloadavg()],
            "scenes": {n: {"file": SCENES[n][0], "frame_interval_s": SCENES[n][1]}
                       for n in args.scenes},
            "train_fraction": TRAIN_FRACTION, "cell_m": CELL, "bounds_margin_m": BOUNDS_MARGIN,
            "support_min": SUPPORT_MIN, "min_pair_distance_m": MIN_PAIR_DISTANCE,
            "replay_dt_s": DT, "radius_m": RADIUS, "close_m": CLOSE, "model": asdict(MODEL),
        },
        "validation": validation,
        "estimate_beats_both_baselines_everywhere": all_beat,
        "replay": replays,
        "pearson_pred_real_all_scenes": pearson(pooled_pred, pooled_real),
        "replay_confined": confined,
        "figure": figure,
    }
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    (RESULTS_DIR / "pedestrians.json").write_text(
        json.dumps(_finite(result), indent=1, allow_nan=False))
    md = report(result)
    (RESULTS_DIR / "pedestrians.md").write_text(md)
    print(md)
    return 0


def _finite(obj):
    """JSON-safe copy: NaN and infinities (e.g. no pedestrian in view) become null."""
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def report(result: dict) -> str:
    meta = result["meta"]
    cfg = meta["settings"]
    parts = [
        "# Crowd fields from real pedestrians (ETH/UCY): validation and replay",
        "",
        (f"`bench/pedestrian_bench.py{' --quick' if meta['quick'] else ''}`, "
        f"{meta['elapsed_s']:.0f} s on {meta['machine']} (load {meta['load_before']}), "
        f"core digest `{meta['core_digest']}`. Each scene's first 70 % of time estimates the "
        "field (0.5 m cells, bounds = whole scene + 1 m, bandwidth by track-wise "
        "cross-validation); the last 30 % is held out. ETH uses 0.667 s per row step, the "
        "others 0.4 s."),
        "",
        "## Validation: held-out velocities",
        "",
        ("Mean log-likelihood (nats per velocity, higher is better) of the test velocities "
        "under N(mu(x), s2(x)/2 I) and mean error ||v - mu(x)|| (m/s, lower is better; the "
        "RMS error is given too, since a mean velocity minimises squared, not absolute, "
        "error). *global*: one mean and variance from the training part; *zero*: mu = 0, "
        "s2 = mean ||v||^2. *test in support*: share of test velocities where the estimate "
        f"rests on >= {SUPPORT_MIN:g} kernel-weighted training samples."),
        "",
        validation_table(result["validation"]),
        "",
        ("The estimate beats both baselines on both measures (log-likelihood and mean "
        "velocity error) on every scene: "
        f"**{'yes' if result['estimate_beats_both_baselines_everywhere'] else 'no'}**."),
        "",
        "## Replay through the held-out crowd",
        "",
        (f"{cfg['pairs']} random start/goal pairs per scene (seed {cfg['seed']}; >= 4 m apart; "
        f"support >= {SUPPORT_MIN:g} at both ends), PRM* roadmap of {cfg['samples']} samples, "
        "no obstacles (free space = bounds), cost model lambda = 0 (the robot moves at the "
        "model's optimal speed, >= 0.05 m/s, no cap). Each pair's social and naive plan start "
        "at the same random time of the test window. *realised inv.*: sum over "
        f"{DT:g} s steps of dt * sum over pedestrians within {RADIUS:g} m of "
        f"||v_ped - v_robot||^2 / (pi {RADIUS:g}^2); *predicted*: the model's integral of "
        "I dt on the estimated field (PlanResult totals). Mean ± sd over pairs. *min "
        "distance*: to any pedestrian, sampled every 0.1 s, over the pairs in which someone "
        "was in view during both plans. *off-data share*: share "
        f"of path length where support < {SUPPORT_MIN:g}; *in margin*: share of path length "
        f"outside the data's extent, in the {BOUNDS_MARGIN:g} m margin that the bounds add "
        "around it (empty by construction). *social lower / higher / tie*: "
        "pairs whose two plans differ, by which one's realised invasiveness is lower (ties are "
        "pairs where nobody came within 1 m of either plan). *paired diff.*: mean over pairs "
        "of social minus naive realised invasiveness, its standard error and the Wilcoxon "
        "signed-rank p (pairs are not fully independent: they share one test window). "
        "Pearson: predicted vs realised over pairs, social and naive pooled."),
        "",
        replay_table(result["replay"]),
        "",
        (f"Pearson correlation of predicted vs realised, all scenes and both plans pooled: "
        f"{fmt(result['pearson_pred_real_all_scenes'])}."),
        "",
    ]
    if result["replay_confined"]:
        parts += [
            "### Control: free space confined to where people walked",
            "",
            ("Same protocol, but every grid cell whose node has support < "
            f"{SUPPORT_MIN:g} is an obstacle, and so is the margin outside the data's extent, "
            "so neither plan can leave the region the training data covers (a stand-in for "
            "the missing obstacle maps). Different random pairs."),
            "",
            replay_table(result["replay_confined"]),
            "",
        ]
    fig = result.get("figure")
    if fig:
        parts += [
            f"![zara2](../../{fig['file']})",
            "",
            (f"`{fig['file']}`: zara2's field estimated on the first 70 %, with the pair "
            "whose predicted saving is the median of the scene's (start "
            f"({fig['start'][0]:.1f}, {fig['start'][1]:.1f}), goal ({fig['goal'][0]:.1f}, "
            f"{fig['goal'][1]:.1f})): social {fig['length']['social']:.1f} m, predicted "
            f"{fig['predicted']['social']:.2f}, realised {fig['realised']['social']:.2f}, "
            f"{100 * fig['off_data']['social']:.0f} % off-data; naive "
            f"{fig['length']['naive']:.1f} m, predicted {fig['predicted']['naive']:.2f}, "
            f"realised {fig['realised']['naive']:.2f}."),
            "",
        ]
    parts += ["## What the numbers mean", "", interpretation(result), ""]
    return "\n".join(parts)


def _pct_list(names, values, signed=False) -> str:
    return ", ".join(f"{n} {100 * v:{'+' if signed else ''}.0f} %" for n, v in zip(names, values))


def interpretation(result: dict) -> str:
    """A short paragraph built from the numbers, so that it says what this run measured."""
    val, rep, con = result["validation"], result["replay"], result["replay_confined"]
    names = list(val)
    gain = [val[n]["estimate"]["loglik"] - max(val[n]["global"]["loglik"],
                                               val[n]["zero"]["loglik"]) for n in names]
    lost = [n for n in names if not val[n]["beats_baselines_vel_error"]]
    text = [
        "**Validation.** The estimated field gives the held-out velocities a higher "
        "likelihood than the better baseline on "
        + ("every scene" if min(gain) > 0 else
           f"{sum(g > 0 for g in gain)} of {len(gain)} scenes")
        + f" ({min(gain):.3f} to "
        f"{max(gain):.3f} nats per velocity), i.e. it captures where and how fast people go "
        "and how spread their velocities are. The mean velocity error improves less, because "
        "most cells are crossed by opposing flows, so even a perfect cell mean is far from "
        "each individual velocity."]
    if lost:
        text.append(
            " On mean error the estimate loses to a baseline on " + ", ".join(lost) + " ("
            + "; ".join(f"{n}: {val[n]['estimate']['vel_error']:.3f} vs zero "
                        f"{val[n]['zero']['vel_error']:.3f} m/s" for n in lost)
            + "), yet wins on RMS error there: the regression estimates the conditional mean, "
            "which minimises squared error, and where many pedestrians stand still the zero "
            "predictor has a smaller mean absolute error.")

    def ratios(scenes, key):
        return [1 - s["summary"]["social"][key]["mean"] / s["summary"]["naive"][key]["mean"]
                for s in scenes.values()]

    def counts(scenes):
        return [sum(s["summary"][k] for s in scenes.values()) for k in
                ("social_lower_realised", "social_higher_realised", "pairs_differing",
                 "pairs")]

    lower, higher, differ, pairs = counts(rep)
    zero_ties = sum(s["summary"]["ties_at_zero"] for s in rep.values())
    length_ratio = [s["summary"]["social"]["length"]["mean"]
                    / s["summary"]["naive"]["length"]["mean"] for s in rep.values()]
    off = [s["summary"]["social"]["off_data"]["mean"] for s in rep.values()]
    margin = [s["summary"]["social"]["margin"]["mean"] for s in rep.values()]
    text.append(
        "\n\n**Replay, free space = bounds.** The model predicts the social plans to be "
        + _pct_list(list(rep), ratios(rep, "predicted"))
        + " less invasive than the naive ones; against the held-out pedestrians the mean "
        "realised reduction is " + _pct_list(list(rep), ratios(rep, "invasiveness"), True)
        + f" (negative would mean the social plans did worse). Of {differ} pairs (of {pairs}) with different plans the social one disturbed "
        f"the recorded crowd less in {lower} and more in {higher} ("
        + ("ties: nobody within " if zero_ties == differ - lower - higher else
           "most ties: nobody within ") + f"{RADIUS:g} m of either). But this is not a fair test of social navigation: with "
        "lambda = 0 and no obstacle map the social plans are "
        f"{min(length_ratio):.1f}-{max(length_ratio):.1f} times as long as the naive ones "
        "and run " + ("mostly" if min(off) > 0.5 else "partly") + " ("
        + _pct_list(list(rep), off)
        + " of their length) where the training data saw nobody walk, much of it ("
        + _pct_list(list(rep), margin) + ") in the " + f"{BOUNDS_MARGIN:g}"
        + " m margin around the data's extent, which is empty by construction and works as "
        "a free ring road (see the figure). Elsewhere the empty places are, in reality, "
        "often walls, shop fronts, parked cars or the edge of the camera view. The model is "
        "right that nobody walks there, but a robot often could not go there either, and "
        "people just outside the camera's view are not in the data.")
    if con:
        lower, higher, differ, pairs = counts(con)
        length_ratio = [s["summary"]["social"]["length"]["mean"]
                        / s["summary"]["naive"]["length"]["mean"] for s in con.values()]
        text.append(
            " **Confined to the walked region** the model predicts "
            + _pct_list(list(con), ratios(con, "predicted")) + " and the replay realises "
            + _pct_list(list(con), ratios(con, "invasiveness"), True)
            + f"; social lower in {lower}, higher in {higher} of {differ} differing pairs"
            + "".join(f", not significant on {n} (p = {c['summary']['wilcoxon_p']:.2g})"
                      for n, c in con.items() if not c["summary"]["wilcoxon_p"] < 0.05)
            + ", "
            f"with plans {min(length_ratio):.1f}-{max(length_ratio):.1f} times as long (with "
            "lambda = 0 the objective puts no price on time, so any detour that lowers "
            "invasiveness is taken). The remaining off-data share is at cell edges, where "
            "the interpolated support falls below the threshold inside free cells.")
    r = [s["summary"]["pearson_pred_real"] for s in rep.values()]
    rn = [s["summary"]["pearson_pred_real_naive"] for s in rep.values()]
    text.append(
        "\n\n**Prediction vs realisation.** Per pair, realised invasiveness is sparse and "
        "heavy-tailed (a few close encounters dominate; sd about the mean or larger), while "
        "the model predicts a time average. The pooled correlation (" 
        + ", ".join(f"{n} {fmt(c)}" for n, c in zip(rep, r))
        + ") is partly the social-vs-naive contrast; among naive plans alone it is "
        + ", ".join(f"{n} {fmt(c)}" for n, c in zip(rep, rn))
        + ". Realised over predicted (naive plans: "
        + ", ".join(f"{n} {fmt(s['summary']['naive']['invasiveness']['mean'] / s['summary']['naive']['predicted']['mean'])}"
                    for n, s in rep.items())
        + ") mostly tracks how much busier the test period is than the training one (people "
        "in view, train / "
        "test: " + ", ".join(f"{n} {val[n]['people_present_train']:.1f} / "
                             f"{val[n]['people_present_test']:.1f}" for n in names)
        + "): the time-averaged field cannot anticipate a busier test period."
        " The replay is open loop: the recorded pedestrians do not react to the robot and "
        "the robot does not react to them, so close passes and minimum distances describe "
        "the plans' exposure, not what would happen with a real robot; the field is fitted "
        "on the first 70 % of the recording and the crowd of the last 30 % can differ (share "
        "of velocities below 0.2 m/s, train / test: "
        + ", ".join(f"{n} {100 * val[n]['slow_share_train']:.0f} / "
                    f"{100 * val[n]['slow_share_test']:.0f} %" for n in names) + ").")
    return "".join(text)


if __name__ == "__main__":
    raise SystemExit(main())
