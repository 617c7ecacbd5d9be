"""Time-dependent planning: the arc rule's error against a fine reference, and plan latency.

Error: arcs of a roadmap on a time-dependent field, each entered at a random time; each
rule's invasiveness and duration of the arc compared with a fine reference, the arc
integrated with the field at the robot's own time at every point, in pieces of 1/20 of a
grid cell. Rules: ``interpolated`` (the slices' arc integrals interpolated at the entry
time), ``entry snapshot`` (the arc integrated on the snapshot at the entry time) and
``passage`` (the field at the robot's own time along the arc, half-cell pieces, the rule
the planner uses and its totals report).

Latency: in-process plans on a 20,000-sample roadmap of the swapping lanes demo: cold (the
roadmap cached, nothing else), warm (the same query again) and a new departure bucket.

    .venv/bin/python bench/time_bench.py            # writes bench/results/time_bench.json
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from core import CostModel, Planner, RoadmapParams, integrate_segments
from core.field.timed import TimeDependentField
from core.paper.scenarios import swapping_lanes_scenario
from core.search.timed import evaluate_path_at, passage_segments, slice_arc_costs


def smooth_field() -> TimeDependentField:
    """A slowly changing crowd: a blob growing from 0.5 to 1.5 people/m^2 while the flow
    turns through 90 degrees, over 600 s in 4 slices (0.2 m cells, 20 m x 20 m)."""
    x, y = np.meshgrid(np.linspace(0, 20, 101), np.linspace(0, 20, 101))
    slices = []
    for k in range(4):
        f = k / 3
        rho = 0.3 + (0.5 + f) * np.exp(-((x - 10) ** 2 + (y - 10) ** 2) / 20)
        angle = f * np.pi / 2
        slices.append((rho, np.cos(angle) * np.ones_like(x), np.sin(angle) * np.ones_like(x),
                       0.2 * np.ones_like(x)))
    return TimeDependentField.from_grids((0, 0, 20, 20), [0, 200, 400, 600],
                                         *[np.stack(g) for g in zip(*slices)])


def arc_errors(field: TimeDependentField, samples: int, arcs: int, seed: int = 1) -> dict:
    model = CostModel(max_speed=1.5)
    planner = Planner(field)
    rm = planner.roadmap(RoadmapParams(samples=samples))
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(rm.edges), size=min(arcs, len(rm.edges)), replace=False)
    a, b = rm.vertices[rm.edges[pick, 0]], rm.vertices[rm.edges[pick, 1]]
    span = field.times[-1] - field.times[0]
    t = field.times[0] + rng.uniform(0, span + (field.period - span if field.period else 0),
                                     len(a))
    step = min(field.spacing) / 20
    reference = [evaluate_path_at(field, np.vstack([p, q]), model, s, step)[1]
                 for p, q, s in zip(a, b, t)]
    ref_inv = np.array([r.invasiveness for r in reference])
    ref_dur = np.array([r.duration for r in reference])
    # interpolated: the slice integrals at the entry time
    per = slice_arc_costs(rm, field, model, workers=2)
    pos = rm.arc_positions(rm.edges[pick, 0], rm.edges[pick, 1])
    from core.search.timed import bracket_many
    k0, k1, w = bracket_many(field.times, field.period or 0.0, t)
    interp_inv = per.invasiveness[k0, pos] + w * (per.invasiveness[k1, pos]
                                                   - per.invasiveness[k0, pos])
    interp_dur = per.duration[k0, pos] + w * (per.duration[k1, pos] - per.duration[k0, pos])
    snap_inv = np.empty(len(a))
    snap_dur = np.empty(len(a))
    for i in range(len(a)):
        c = integrate_segments(field.at(t[i]), a[i:i + 1], b[i:i + 1], model)
        snap_inv[i], snap_dur[i] = c.invasiveness_forward[0], c.duration[0]
    passage = passage_segments(field, a, b, model, t)
    out = {}
    for name, inv, dur in (("interpolated", interp_inv, interp_dur),
                           ("entry snapshot", snap_inv, snap_dur),
                           ("passage", passage[1], passage[2])):
        err = np.abs(inv - ref_inv) / np.maximum(ref_inv, 1e-12)
        out[name] = {"invasiveness_median_rel": float(np.median(err)),
                     "invasiveness_p95_rel": float(np.percentile(err, 95)),
                     "invasiveness_sum_rel": float(np.abs(inv - ref_inv).sum() / ref_inv.sum()),
                     "duration_p95_rel": float(np.percentile(np.abs(dur - ref_dur) / ref_dur,
                                                             95))}
    return {"arcs": len(a), "samples": samples, "rules": out}


def latency(samples: int = 20_000, repeats: int = 3) -> dict:
    scene = swapping_lanes_scenario()
    out = {}
    for rule in ("passage", "interpolated"):
        planner = Planner(scene.field, arc_rule=rule)
        params = RoadmapParams(samples=samples)
        began = time.perf_counter()
        planner.roadmap(params)
        build = time.perf_counter() - began
        cold, warm, bucket = [], [], []
        for r in range(repeats):
            depart = 1000.0 * r + 3.25
            began = time.perf_counter()
            planner.plan(scene.start, scene.goal, roadmap=params, depart_at=depart)
            cold.append(time.perf_counter() - began)
            began = time.perf_counter()
            planner.plan(scene.start, scene.goal, roadmap=params, depart_at=depart + 0.5)
            warm.append(time.perf_counter() - began)
            began = time.perf_counter()
            planner.plan(scene.start, scene.goal, roadmap=params, depart_at=depart + 7.0)
            bucket.append(time.perf_counter() - began)
        out[rule] = {"roadmap_build_s": build, "first_plan_s": cold[0],
                     "cold_bucket_s_median": statistics.median(cold[1:] + bucket),
                     "warm_ms_median": 1e3 * statistics.median(warm)}
    return out


def main() -> None:
    results = {"lanes": arc_errors(swapping_lanes_scenario().field, 5000, 400),
               "smooth": arc_errors(smooth_field(), 5000, 400)}
    for name, r in results.items():
        for rule, e in r["rules"].items():
            print(f"{name:7s} {rule:15s} inv median {100 * e['invasiveness_median_rel']:.3f} % "
                  f"p95 {100 * e['invasiveness_p95_rel']:.3f} % sum "
                  f"{100 * e['invasiveness_sum_rel']:.3f} %  duration p95 "
                  f"{100 * e['duration_p95_rel']:.3f} %")
    results["latency_20k"] = latency(int(sys.argv[1]) if len(sys.argv) > 1 else 20_000)
    for rule, lat in results["latency_20k"].items():
        print(rule, {k: round(v, 4) for k, v in lat.items()})
    path = Path(__file__).parent / "results" / "time_bench.json"
    path.write_text(json.dumps(results, indent=2))
    print("wrote", path)


if __name__ == "__main__":
    main()
