"""Detour budget (max_detour): capped plan latency and the invasiveness / detour trade-off.

Run from the repository root::

    .venv/bin/python bench/detour_bench.py            # about two minutes
    .venv/bin/python bench/detour_bench.py --pairs 10 # quicker

Scene: Zara 2 (UCY, a real street, ``zara2/crowds_zara02.txt`` read from ``--data``, default
``/work/shared/data/pedestrians``, nothing copied into the repository), its whole span
estimated by :func:`core.estimate.tracks.estimate_field` (0.5 m cells, 1 m bandwidth). Roadmap:
20,000 samples, built and integrated once (cached) before timing.

1. **Latency.** For random start/goal pairs (seeded, >= 6 m apart) with cap 1.15: the capped
   plan with no tree of the pair cached (its social, naive and Lagrangian trees all grown:
   the trees cache is cleared before each pair) and the same plan repeated (warm).
2. **Trade-off.** For each cap, over the same pairs: mean invasiveness of the capped plan
   relative to the naive one, mean achieved detour, mean searches. Also a time-weight sweep
   (the old knob) on the same pairs, for comparison.

Writes ``bench/results/detour.md`` and ``docs/detour_curve.png``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO_DIR = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_DIR))

from core import CostModel, Planner, RoadmapParams  # noqa: E402
from core.estimate.tracks import estimate_field, read_frames  # noqa: E402

CAPS = [1.0, 1.02, 1.05, 1.1, 1.15, 1.2, 1.3, 1.5, 2.0, 3.0]
TIME_WEIGHTS = [0.005, 0.02, 0.05, 0.1, 0.3, 1.0]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="/work/shared/data/pedestrians")
    ap.add_argument("--pairs", type=int, default=30)
    ap.add_argument("--samples", type=int, default=20000)
    args = ap.parse_args()
    tracks = read_frames((Path(args.data) / "zara2/crowds_zara02.txt").read_text(), 0.4)
    field = estimate_field(tracks, cell_size=0.5, bandwidth=1.0).field
    planner = Planner(field)
    params = RoadmapParams(samples=args.samples, seed=1)
    model = CostModel(max_speed=1.5)
    planner.arc_costs(params, model)
    b = field.bounds
    rng = np.random.default_rng(7)
    pairs = []
    while len(pairs) < args.pairs:
        s, g = rng.uniform([b[0] + 1, b[1] + 1], [b[2] - 1, b[3] - 1], (2, 2))
        if np.hypot(*(g - s)) >= 6.0:
            pairs.append((s, g))
    planner.plan(*pairs[0], roadmap=params, model=model, max_detour=1.15)  # compile
    cold, warm, searches = [], [], []
    for s, g in pairs:
        planner.cache.trees.discard_where(lambda key: True)
        t = time.perf_counter()
        r = planner.plan(s, g, roadmap=params, model=model, max_detour=1.15)
        cold.append(time.perf_counter() - t)
        t = time.perf_counter()
        planner.plan(s, g, roadmap=params, model=model, max_detour=1.15)
        warm.append(time.perf_counter() - t)
        searches.append(r.detour.searches)
    rows = []
    for cap in [None, *CAPS]:
        inv, det, ser = [], [], []
        for s, g in pairs:
            r = planner.plan(s, g, roadmap=params, model=model, max_detour=cap)
            if r.baseline.invasiveness > 0:
                inv.append(r.totals.invasiveness / r.baseline.invasiveness)
            det.append(r.totals.length / r.baseline.length)
            ser.append(0 if r.detour is None else r.detour.searches)
        rows.append((cap, float(np.mean(inv)), float(np.mean(det)), float(np.max(det)),
                     float(np.mean(ser))))
    sweep = []
    for w in TIME_WEIGHTS:
        m = CostModel(max_speed=1.5, time_weight=w)
        inv, det = [], []
        for s, g in pairs:
            r = planner.plan(s, g, roadmap=params, model=m)
            if r.baseline.invasiveness > 0:
                inv.append(r.totals.invasiveness / r.baseline.invasiveness)
            det.append(r.totals.length / r.baseline.length)
        sweep.append((w, float(np.mean(inv)), float(np.mean(det))))
    ms = lambda xs, q: 1e3 * float(np.percentile(xs, q))  # noqa: E731
    lines = ["# Detour budget (max_detour)", "",
             f"Zara 2 estimated field, {args.samples} samples, {len(pairs)} pairs >= 6 m "
             "apart, robot max speed 1.5 m/s, refinement on. `bench/detour_bench.py`.", "",
             "## Latency, cap 1.15 (roadmap and arc costs cached)", "",
             "| case | p50 ms | p90 ms | max ms |", "|---|---|---|---|",
             f"| no tree of the pair cached | {ms(cold, 50):.0f} | {ms(cold, 90):.0f} | "
             f"{1e3 * max(cold):.0f} |",
             f"| repeated (warm) | {ms(warm, 50):.1f} | {ms(warm, 90):.1f} | "
             f"{1e3 * max(warm):.1f} |", "",
             f"Dijkstras of the multiplier search per pair: mean {np.mean(searches):.1f}, "
             f"max {max(searches)} (plus the social and naive trees).", "",
             "## Trade-off: invasiveness against the cap", "",
             "| max_detour | invasiveness / naive (mean) | detour mean | detour max | "
             "searches mean |", "|---|---|---|---|---|"]
    for cap, inv, det, dmax, ser in rows:
        lines.append(f"| {'none' if cap is None else cap} | {inv:.3f} | {det:.3f} | "
                     f"{dmax:.3f} | {ser:.1f} |")
    lines += ["", "Time-weight sweep (no cap), same pairs:", "",
              "| time_weight | invasiveness / naive (mean) | detour mean |", "|---|---|---|"]
    for w, inv, det in sweep:
        lines.append(f"| {w} | {inv:.3f} | {det:.3f} |")
    text = "\n".join(lines) + "\n"
    (REPO_DIR / "bench/results/detour.md").write_text(text)
    print(text)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=100)
    capped = [r for r in rows if r[0] is not None]
    ax.plot([r[2] for r in capped], [r[1] for r in capped], "o-", label="max_detour (cap)")
    for r in capped:
        ax.annotate(f"{r[0]:g}", (r[2], r[1]), textcoords="offset points", xytext=(4, 4),
                    fontsize=7)
    ax.plot([w[2] for w in sweep], [w[1] for w in sweep], "s--", label="time_weight sweep")
    ax.axhline(rows[0][1], color="grey", lw=0.8, ls=":", label="uncapped social")
    ax.set_xlabel("mean detour (length / naive length)")
    ax.set_ylabel("mean invasiveness / naive invasiveness")
    ax.set_title("Zara 2: invasiveness against the detour cap")
    ax.legend()
    fig.tight_layout()
    fig.savefig(REPO_DIR / "docs/detour_curve.png")


if __name__ == "__main__":
    main()
