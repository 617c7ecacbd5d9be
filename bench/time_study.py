"""Does a time axis help on real crowds? ATC shopping centre, 10:00 and 14:00 hours.

Run from the repository root (3-7 minutes on 2 shared cores; not part of ``make test``)::

    .venv/bin/python bench/time_study.py            # full run
    .venv/bin/python bench/time_study.py --quick    # fewer pairs, a smaller roadmap

Data: ``atc/atc-1024-{10,14}_{train,test}.csv`` under ``--data`` (default
``/work/shared/data/pedestrians``), read in place (nothing is copied into the repository).
The two files of an hour hold disjoint persons (about 90 % / 10 %, split by the data's
publishers); times are Unix seconds, positions metres in the ATC map frame.

For each hour, on one grid (0.5 m cells over the extent of train and test + 1 m):

1. **Fields from the train persons only**: the static hour field
   (:func:`core.estimate.tracks.estimate_field`, bandwidth by track-wise cross-validation), the
   same static estimator at the time model's bandwidth (to separate the bandwidth from the
   time axis), and time-dependent fields with 10 and 5 minute slices
   (:func:`core.estimate.timed.estimate_over_time`, one bandwidth cross-validated on the
   time model, sparse windows shrunk toward the static field).
2. **Held-out log-likelihood** of the test persons' velocities (finite differences of
   consecutive samples, not across gaps of more than 2.5 nominal steps, at the segment's
   midpoint and mid-time) under N(mu, s2/2 I) of each field (the time-dependent one at
   the velocity's own time, linear between slices as the field is). Reported per velocity
   (mean) and **paired per test person** (mean over a person's velocities of time-dependent
   minus static, then mean, sd, standard error, bootstrap 95 % interval over persons, the
   share of persons better off, and a Wilcoxon signed-rank p).
3. **Replay.** Free space is where the train persons walked (nodes with static support
   below ``SUPPORT_MIN`` walled off, as in ``bench/pedestrian_bench.py``'s control; ATC
   has no obstacle map and the unvisited cells are largely walls and shops); the static
   and the time-dependent fields share it, so both plan on the same roadmap. Random
   start/goal pairs (>= ``MIN_PAIR_DISTANCE`` m apart, both supported) and departure
   times (uniform in the hour, the plan fitting in it) are planned on the static field and
   on each time-dependent field (``depart_at``). Each plan is then *replayed* against the
   test persons actually present: the robot follows its plan's own speed profile from the
   departure, and every 0.1 s we add ``0.1 * sum_{test persons within 1 m}
   ||v_person - v_robot||^2 / (pi m^2)`` (the realised invasiveness, the units of the
   model's integral), with pedestrian positions linear between their samples. This scores
   the plans by what they would have done to real held-out people, with no model in the
   scoring; its price is that the test persons are few (about 1.3-1.8 in view at a time over
   the whole centre), so most replays meet nobody. We also report what the model predicts:
   every plan re-scored under the time-dependent field at the robot's own times.

Writes ``bench/results/time_study.json`` (every number, per pair too) and
``bench/results/time_study.md`` (the tables, also printed).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.stats

REPO_DIR = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_DIR))
sys.path.insert(0, str(REPO_DIR / "bench"))

import pedestrian_bench as pb  # noqa: E402  (the replay machinery, shared)

from core import CostModel, CrowdField, Planner, PlanningError, RoadmapParams  # noqa: E402
from core.cost.trajectory import evaluate_path  # noqa: E402
from core.estimate.timed import TimeEstimate, estimate_over_time  # noqa: E402
from core.estimate.tracks import (  # noqa: E402
    MAX_GAP_STEPS,
    Tracks,
    estimate_field,
    fit_bounds,
    log_likelihood,
    make_tracks,
    read_csv,
)
from core.field.timed import TimeDependentField  # noqa: E402
from core.search.timed import evaluate_path_at  # noqa: E402

DATA_DIR = Path("/work/shared/data/pedestrians")
RESULTS_DIR = REPO_DIR / "bench" / "results"
HOURS = ("10", "14")
SLICES = (600.0, 300.0)  # s: 10 and 5 minutes
CELL = 0.5
SUPPORT_MIN = 5.0
MIN_PAIR_DISTANCE = 10.0  # m
MODEL = CostModel()
BOOTSTRAP = 2000


@dataclass(frozen=True)
class Settings:
    pairs: int
    samples: int
    seed: int


FULL = Settings(pairs=120, samples=5000, seed=2026)
QUICK = Settings(pairs=20, samples=3000, seed=2026)


# -- data ----------------------------------------------------------------------------------
def load(data_dir: Path, hour: str, part: str) -> Tracks:
    return read_csv((data_dir / "atc" / f"atc-1024-{hour}_{part}.csv").read_text(),
                    header=False)


def velocities(tracks: Tracks) -> dict[str, np.ndarray]:
    """Finite differences of consecutive samples of a track (as core.estimate.tracks.motion: not
    across gaps of more than MAX_GAP_STEPS nominal steps), at midpoints and mid-times."""
    same = np.diff(tracks.track) == 0
    dt = np.diff(tracks.t)
    nominal = float(np.median(dt[same]))
    i = np.flatnonzero(same & (dt <= MAX_GAP_STEPS * nominal))
    p0 = np.column_stack([tracks.x[i], tracks.y[i]])
    p1 = np.column_stack([tracks.x[i + 1], tracks.y[i + 1]])
    return {"position": 0.5 * (p0 + p1), "velocity": (p1 - p0) / dt[i, None],
            "t": 0.5 * (tracks.t[i] + tracks.t[i + 1]), "track": tracks.track[i]}


# -- 2. held-out log-likelihood -----------------------------------------------------------
def ll_static(field: CrowdField, v: dict) -> np.ndarray:
    s = field.sample(v["position"])
    return log_likelihood(s.velocity, s.variance, v["velocity"])


def ll_time(est: TimeEstimate, v: dict) -> np.ndarray:
    """Log-likelihood under the slices, linear in time between them, ends held."""
    k = len(est.times)
    u = np.interp(v["t"], est.times, np.arange(k, dtype=float))
    k0 = np.minimum(np.floor(u).astype(int), k - 2)
    w = u - k0
    mu = np.zeros((len(u), 2))
    s2 = np.zeros(len(u))
    for j, f in enumerate(est.slices):
        weight = np.where(k0 == j, 1 - w, 0.0) + np.where(k0 + 1 == j, w, 0.0)
        if not weight.any():
            continue
        s = f.sample(v["position"])
        mu += weight[:, None] * s.velocity
        s2 += weight * s.variance
    return log_likelihood(mu, s2, v["velocity"])


def paired(diff_by_sample: np.ndarray, track: np.ndarray, rng: np.random.Generator) -> dict:
    """Per-person means of a per-velocity difference, and their spread."""
    persons, inverse = np.unique(track, return_inverse=True)
    per = np.bincount(inverse, weights=diff_by_sample) / np.bincount(inverse)
    boot = rng.choice(per, size=(BOOTSTRAP, len(per)), replace=True).mean(axis=1)
    nonzero = per[per != 0]
    return {"persons": len(per), "mean": float(per.mean()), "sd": float(per.std(ddof=1)),
            "se": float(per.std(ddof=1) / math.sqrt(len(per))),
            "ci95": [float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))],
            "share_better": float(np.mean(per > 0)),
            "wilcoxon_p": float(scipy.stats.wilcoxon(nonzero).pvalue) if len(nonzero) >= 6
            else math.nan,
            "per_sample_mean": float(diff_by_sample.mean())}


# -- 3. replay ------------------------------------------------------------------------------
def confined(est_static, extent) -> tuple:
    """The walls of the replay: pb.confined_field's obstacles (support < SUPPORT_MIN)."""
    return pb.confined_field(est_static, extent).obstacles


def time_field(est: TimeEstimate, obstacles) -> TimeDependentField:
    stack = {name: np.stack([getattr(f, name) for f in est.slices])
             for name in ("density", "velocity_x", "velocity_y", "variance")}
    return TimeDependentField.from_grids(est.static.field.bounds, est.times, **stack,
                                         obstacles=obstacles, period=est.period)


def replay_hour(static_field: CrowdField, fields: dict[str, TimeDependentField],
                est_static, test: Tracks, t_range: tuple[float, float], cfg: Settings,
                rng: np.random.Generator) -> dict:
    params = RoadmapParams(samples=cfg.samples, seed=cfg.seed)
    planners = {"static": Planner(static_field)} | {k: Planner(f) for k, f in fields.items()}
    t_build = time.perf_counter()
    for p in planners.values():
        p.roadmap(params)
    build_s = time.perf_counter() - t_build
    free = planners["static"].roadmap(params).free
    segments = pb.track_segments(test, -math.inf)
    records, failures = [], []
    t_plan = time.perf_counter()
    pb_min = pb.MIN_PAIR_DISTANCE
    pb.MIN_PAIR_DISTANCE = MIN_PAIR_DISTANCE
    try:
        pairs = pb.random_endpoints(est_static, rng, free)
        for start, goal in pairs:
            if len(records) == cfg.pairs or len(failures) > 3 * cfg.pairs:
                break
            depart = float(rng.uniform(*t_range))
            try:
                plans = {"static": planners["static"].plan(start, goal, roadmap=params,
                                                           model=MODEL)}
                for name in fields:
                    plans[name] = planners[name].plan(start, goal, roadmap=params,
                                                      model=MODEL, depart_at=depart)
            except PlanningError as exc:
                failures.append({"start": start.tolist(), "goal": goal.tolist(),
                                 "error": str(exc)})
                continue
            longest = max(float(p.totals.duration) for p in plans.values())
            if depart + longest > t_range[1]:
                failures.append({"start": start.tolist(), "goal": goal.tolist(),
                                 "error": f"departing at {depart:.0f} the plan ends after the "
                                          "hour"})
                continue
            rec = {"start": start.tolist(), "goal": goal.tolist(), "depart_at": depart}
            for name, result in plans.items():
                prof = result.profile
                out = pb.replay(segments, depart, prof.t, prof.x, prof.y)
                out.update(length=result.totals.length, duration=result.totals.duration,
                           planned=result.totals.invasiveness)
                # The model's view: the path re-scored under each time-dependent field at the
                # robot's own times (optimal speed along the path at the time of passage).
                for fname, f in fields.items():
                    out[f"predicted_{fname}"] = evaluate_path_at(f, result.path, MODEL,
                                                                 depart)[1].invasiveness
                out["predicted_static"] = evaluate_path(static_field, result.path,
                                                        MODEL)[1].invasiveness
                rec[name] = out
            records.append(rec)
    finally:
        pb.MIN_PAIR_DISTANCE = pb_min
    plan_s = time.perf_counter() - t_plan
    return {"records": records, "failures": failures[:20], "failure_count": len(failures),
            "roadmap_build_s": build_s, "plan_and_replay_s": plan_s,
            "roadmap_vertices": len(planners["static"].roadmap(params).vertices),
            "free_area_m2": float(free.area), "summary": summarise(records, list(fields))}


def _stats(values) -> dict:
    arr = np.asarray(values, dtype=float)
    return {"mean": float(arr.mean()) if len(arr) else math.nan,
            "sd": float(arr.std(ddof=1)) if len(arr) > 1 else math.nan, "n": len(arr)}


def summarise(records: list[dict], names: list[str]) -> dict:
    out: dict = {"pairs": len(records)}
    for name in ["static"] + names:
        out[name] = {key: _stats([r[name][key] for r in records])
                     for key in ("invasiveness", "close", "length", "duration", "planned")
                     + tuple(f"predicted_{n}" for n in names)}
        out[name]["met_someone"] = int(sum(r[name]["peds_seen"] > 0 and r[name]["invasiveness"]
                                           > 0 for r in records))
    for name in names:
        td = np.array([r[name]["invasiveness"] for r in records])
        st = np.array([r["static"]["invasiveness"] for r in records])
        diff = td - st
        nonzero = diff[diff != 0]
        pred = np.array([r[name][f"predicted_{name}"] for r in records])
        pred_st = np.array([r["static"][f"predicted_{name}"] for r in records])
        out[f"{name}_vs_static"] = {
            "realised_diff": _stats(diff) | {
                "se": float(diff.std(ddof=1) / math.sqrt(len(diff))) if len(diff) > 1
                else math.nan},
            "realised_lower": int(np.sum(diff < 0)), "realised_higher": int(np.sum(diff > 0)),
            "realised_ties": int(np.sum(diff == 0)),
            "wilcoxon_p": float(scipy.stats.wilcoxon(nonzero).pvalue) if len(nonzero) >= 6
            else math.nan,
            "predicted_diff": _stats(pred - pred_st),
            "predicted_ratio_mean": float(np.mean(pred) / np.mean(pred_st))
            if np.mean(pred_st) > 0 else math.nan,
        }
    return out


# -- tables ---------------------------------------------------------------------------------
def fmt(x: float, digits: int = 3) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def ll_table(result: dict) -> str:
    lines = ["| hour | field | bandwidth (m) | slices | held-out log-lik / velocity | "
             "paired per person vs static: mean (se) [95 % CI] | persons better | Wilcoxon p |",
             "|---|---|---|---|---|---|---|---|"]
    for hour, h in result["hours"].items():
        for name, row in h["loglik"].items():
            pair = row.get("vs_static")
            lines.append(
                f"| {hour}:00 | {name} | {row['bandwidth']:.3f} | {row['slices']} | "
                f"{fmt(row['mean'])} | "
                + (f"{pair['mean']:+.4f} ({pair['se']:.4f}) [{pair['ci95'][0]:+.4f}, "
                   f"{pair['ci95'][1]:+.4f}] | {pair['share_better']:.0%} of "
                   f"{pair['persons']} | {pair['wilcoxon_p']:.2g} |" if pair else "- | - | - |"))
    return "\n".join(lines)


def replay_table(result: dict) -> str:
    lines = ["| hour | field | pairs | realised invasiveness (test persons): mean (sd) | "
             "met someone | paired diff vs static: mean (se) | lower / higher / tied | "
             "Wilcoxon p | length (m) / duration (s) | predicted under the TD field: TD / "
             "static plan |", "|---|---|---|---|---|---|---|---|---|---|"]
    for hour, h in result["hours"].items():
        rep = h.get("replay")
        if not rep:
            continue
        s = rep["summary"]
        lines.append(f"| {hour}:00 | static | {s['pairs']} | "
                     f"{fmt(s['static']['invasiveness']['mean'], 4)} "
                     f"({fmt(s['static']['invasiveness']['sd'], 4)}) | "
                     f"{s['static']['met_someone']} | - | - | - | "
                     f"{fmt(s['static']['length']['mean'], 1)} / "
                     f"{fmt(s['static']['duration']['mean'], 1)} | - |")
        for name in h["time_fields"]:
            c = s[f"{name}_vs_static"]
            d = c["realised_diff"]
            lines.append(
                f"| {hour}:00 | {name} | {s['pairs']} | {fmt(s[name]['invasiveness']['mean'], 4)}"
                f" ({fmt(s[name]['invasiveness']['sd'], 4)}) | {s[name]['met_someone']} | "
                f"{d['mean']:+.4f} ({fmt(d['se'], 4)}) | {c['realised_lower']} / "
                f"{c['realised_higher']} / {c['realised_ties']} | {fmt(c['wilcoxon_p'], 2)} | "
                f"{fmt(s[name]['length']['mean'], 1)} / {fmt(s[name]['duration']['mean'], 1)} | "
                f"{fmt(s[name][f'predicted_{name}']['mean'], 3)} / "
                f"{fmt(s['static'][f'predicted_{name}']['mean'], 3)} |")
    return "\n".join(lines)


# -- main -----------------------------------------------------------------------------------
def study_hour(data_dir: Path, hour: str, cfg: Settings, replay: bool) -> dict:
    rng = np.random.default_rng(cfg.seed + int(hour))
    train, test = load(data_dir, hour, "train"), load(data_dir, hour, "test")
    both = make_tracks(list(np.array(train.ids, dtype=object)[train.track])
                       + [f"test-{test.ids[k]}" for k in test.track],
                       np.r_[train.t, test.t], np.r_[train.x, test.x], np.r_[train.y, test.y])
    bounds = fit_bounds(both, 1.0)
    extent = fit_bounds(both, 0.0)
    timings = {}
    t0 = time.perf_counter()
    static = estimate_field(train, cell_size=CELL, bounds=bounds)
    timings["static_s"] = time.perf_counter() - t0
    ests = {}
    for s in SLICES:
        t0 = time.perf_counter()
        ests[f"{s / 60:g} min"] = estimate_over_time(train, slice=s, cell_size=CELL,
                                                     bounds=bounds)
        timings[f"time_{s / 60:g}min_s"] = time.perf_counter() - t0
    v = velocities(test)
    base = ll_static(static.field, v)
    loglik = {"static (hour)": {"bandwidth": static.bandwidth, "slices": 1,
                                "mean": float(base.mean())}}
    # The static estimator at the time model's bandwidth: is any gain the bandwidth's?
    for name, est in ests.items():
        if not math.isclose(est.bandwidth, static.bandwidth):
            other = estimate_field(train, cell_size=CELL, bounds=bounds,
                                   bandwidth=est.bandwidth)
            ll = ll_static(other.field, v)
            key = f"static at {est.bandwidth:.3g} m"
            if key not in loglik:
                loglik[key] = {"bandwidth": est.bandwidth, "slices": 1,
                               "mean": float(ll.mean()),
                               "vs_static": paired(ll - base, v["track"], rng)}
    for name, est in ests.items():
        ll = ll_time(est, v)
        loglik[name] = {"bandwidth": est.bandwidth, "slices": len(est.slices),
                        "slice_s": est.slice, "fallback": est.fallback,
                        "cv_best": max(est.cv_scores.values()) if est.cv_scores else None,
                        "mean": float(ll.mean()),
                        "vs_static": paired(ll - base, v["track"], rng)}
    out = {"train_persons": len(train.ids), "test_persons": len(test.ids),
           "test_velocities": len(v["t"]), "bounds": list(bounds),
           "span_s": [float(static.observed[0, 0]), float(static.observed[-1, 1])],
           "static_cv_best": max(static.cv_scores.values()), "loglik": loglik,
           "time_fields": list(ests), "timings": timings}
    if replay:
        obstacles = confined(static, extent)
        sf = static.field
        static_field = CrowdField.from_grids(sf.bounds, sf.density, sf.velocity_x,
                                             sf.velocity_y, sf.variance, obstacles)
        fields = {name: time_field(est, obstacles) for name, est in ests.items()}
        t_range = (float(static.observed[0, 0]), float(static.observed[-1, 1]))
        out["replay"] = replay_hour(static_field, fields, static, test, t_range, cfg, rng)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer pairs, smaller roadmap")
    parser.add_argument("--data", type=Path, default=DATA_DIR)
    parser.add_argument("--no-replay", action="store_true", help="log-likelihood only")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR)
    args = parser.parse_args(argv)
    cfg = QUICK if args.quick else FULL
    started = time.perf_counter()
    result = {"settings": {"pairs": cfg.pairs, "samples": cfg.samples, "seed": cfg.seed,
                           "slices_s": list(SLICES), "cell_m": CELL,
                           "support_min": SUPPORT_MIN, "min_pair_distance_m": MIN_PAIR_DISTANCE,
                           "replay_radius_m": pb.RADIUS, "replay_dt_s": pb.DT,
                           "quick": args.quick},
              "machine": {"python": platform.python_version(), "platform": platform.platform()},
              "hours": {}}
    for hour in HOURS:
        t0 = time.perf_counter()
        result["hours"][hour] = study_hour(args.data, hour, cfg, not args.no_replay)
        result["hours"][hour]["seconds"] = time.perf_counter() - t0
        print(f"{hour}:00 done in {result['hours'][hour]['seconds']:.1f} s", file=sys.stderr)
    result["seconds"] = time.perf_counter() - started
    text = ("# Time-dependent fields on ATC (bench/time_study.py)\n\n"
            f"Settings: {json.dumps(result['settings'])}; ran in {result['seconds']:.0f} s.\n\n"
            "## Held-out log-likelihood of the test persons' velocities\n\n"
            + ll_table(result) + "\n")
    if not args.no_replay:
        text += ("\n## Replay against the test persons at their times\n\n"
                 + replay_table(result) + "\n")
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    suffix = "_quick" if args.quick else ""
    (args.out / f"time_study{suffix}.md").write_text(text)
    (args.out / f"time_study{suffix}.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
