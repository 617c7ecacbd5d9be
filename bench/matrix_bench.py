"""HTTP benchmark of starts x goals matrices on a 20,000-sample roadmap (issue 15).

Run from the repository root::

    .venv/bin/python bench/matrix_bench.py                    # this checkout, ~2 minutes
    .venv/bin/python bench/matrix_bench.py --src DIR --label before
                                                              # another tree's code (e.g.
                                                              # `git archive` of a commit)

It starts one ``crowdpath serve`` worker (the harness of bench/http_bench.py: own process
group, temporary data dir, loopback only, always killed), uploads the http benchmark's
field (10 m x 10 m, 200 x 200 grid, three obstacles), builds the 20k roadmap and measures,
sequentially over one kept-alive connection (client-side wall time, response read):

* cold 100 x 100: new random starts and goals, so 100 new trees (and 200 new links);
* warm 100 x 100: the same request repeated (every tree, link and direct segment cached);
* warm 1 x 1: the cost of a request that does almost nothing (HTTP, parsing, auth);
* overlapping 100 x 100: the same points, goals shuffled and half the starts replaced by
  starts seen in another request;
* 1,000 x 100: cold once, then warm repeated;
* answer sizes: all four annotations at full precision, and ``annotations=["duration",
  "invasiveness"]`` with ``precision=3`` (skipped with ``--no-options`` or against code
  without the options).

Writes ``bench/results/matrix[-LABEL].json`` and ``.md`` (also printed).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from http_bench import (  # noqa: E402
    ROADMAP,
    Server,
    check,
    field_body,
    free_points,
    machine_cpu,
    source_revision,
    summary_ms,
    timed_post,
    upload_and_build,
)

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"

TARGETS = {"warm_100_p50_ms": 25.0, "warm_1000_p50_ms": 250.0, "cold_100_s": 1.5}
COMPACT = {"annotations": ["duration", "invasiveness"], "precision": 3}


def body(starts, goals, **extra) -> dict[str, Any]:
    return {"starts": starts, "goals": goals, "roadmap": ROADMAP, **extra}


def repeat(c: httpx.Client, path: str, request: dict, n: int) -> tuple[dict, int]:
    """Time ``n`` repeats of a request that must grow no tree; (summary, answer bytes)."""
    times, size = [], 0
    for _ in range(n):
        t, r = timed_post(c, path, request)
        if check(r, "warm matrix")["trees_grown"] != 0:
            raise RuntimeError("a repeated matrix grew trees")
        times.append(t)
        size = len(r.content)
    return summary_ms(times), size


def measure(base: str, field_id: str, quick: bool, options: bool) -> dict[str, Any]:
    rng = np.random.default_rng(15)
    path = f"/v1/fields/{field_id}/matrix"
    out: dict[str, Any] = {}
    with httpx.Client(base_url=base, timeout=300.0) as c:
        cold = []
        for _ in range(2 if quick else 3):
            starts, goals = free_points(rng, 100), free_points(rng, 100)
            t, r = timed_post(c, path, body(starts, goals))
            cold.append({"s": t, "trees_grown": check(r, "cold matrix")["trees_grown"]})
        out["cold_100"] = cold
        print("  cold 100x100: " + ", ".join(f"{x['s']:.2f} s" for x in cold), flush=True)
        request = body(starts, goals)
        out["warm_100"], out["bytes_100"] = repeat(c, path, request, 10 if quick else 40)
        # The floor: what a 1 x 1 matrix of cached points costs over this connection.
        out["warm_1"], _ = repeat(c, path, body(starts[:1], goals[:1]), 10 if quick else 40)
        print(f"  warm 100x100: p50 {out['warm_100']['p50_ms']:.1f} ms, "
              f"{out['bytes_100']} bytes", flush=True)
        # Overlapping: goals reordered, half the starts from an earlier request's points.
        seen = starts[:50]
        other_starts, other_goals = free_points(rng, 50), goals[::-1]
        c.post(path, json=body(other_starts, other_goals))  # grows nothing new: goals seen
        overlap = body(seen + other_starts, other_goals)
        out["overlap_100"], _ = repeat(c, path, overlap, 1)
        out["overlap_100_then_warm"], _ = repeat(c, path, overlap, 10 if quick else 20)
        print(f"  overlapping 100x100 first {out['overlap_100']['p50_ms']:.1f} ms", flush=True)
        if options:
            out["warm_100_compact"], out["bytes_100_compact"] = repeat(
                c, path, body(starts, goals, **COMPACT), 10 if quick else 40)
        big_starts, big_goals = free_points(rng, 1000), free_points(rng, 100)
        t, r = timed_post(c, path, body(big_starts, big_goals))
        out["cold_1000"] = {"s": t, "trees_grown": check(r, "cold 1000")["trees_grown"]}
        big = body(big_starts, big_goals)
        out["warm_1000"], out["bytes_1000"] = repeat(c, path, big, 5 if quick else 15)
        print(f"  1000x100: cold {t:.2f} s, warm p50 {out['warm_1000']['p50_ms']:.1f} ms, "
              f"{out['bytes_1000']} bytes", flush=True)
        if options:
            out["warm_1000_compact"], out["bytes_1000_compact"] = repeat(
                c, path, body(big_starts, big_goals, **COMPACT), 5 if quick else 15)
    return out


def met(value: float, target: float) -> str:
    return "met" if value <= target else "MISSED"


def render(results: dict[str, Any]) -> str:
    m = results["matrix"]
    cold = [x["s"] for x in m["cold_100"]]
    rows = [
        ("cold 100 x 100 (100 new trees), median of runs",
         f"{np.median(cold):.2f} s ({', '.join(f'{x:.2f}' for x in cold)})",
         f"<= {TARGETS['cold_100_s']:g} s", met(float(np.median(cold)), TARGETS["cold_100_s"])),
        ("warm 100 x 100, p50 / p90", f"{m['warm_100']['p50_ms']:.1f} / "
         f"{m['warm_100']['p90_ms']:.1f} ms", f"<= {TARGETS['warm_100_p50_ms']:g} ms",
         met(m["warm_100"]["p50_ms"], TARGETS["warm_100_p50_ms"])),
        ("warm 1 x 1 (the floor: HTTP, parsing, auth), p50", f"{m['warm_1']['p50_ms']:.1f} ms",
         "", ""),
        ("overlapping 100 x 100, first / then p50",
         f"{m['overlap_100']['p50_ms']:.1f} / {m['overlap_100_then_warm']['p50_ms']:.1f} ms",
         "", ""),
        ("cold 1,000 x 100 (100 new trees)", f"{m['cold_1000']['s']:.2f} s", "", ""),
        ("warm 1,000 x 100, p50 / p90", f"{m['warm_1000']['p50_ms']:.1f} / "
         f"{m['warm_1000']['p90_ms']:.1f} ms", f"<= {TARGETS['warm_1000_p50_ms']:g} ms",
         met(m["warm_1000"]["p50_ms"], TARGETS["warm_1000_p50_ms"])),
        ("answer 100 x 100, all four, full precision", f"{m['bytes_100'] / 1e3:.0f} kB", "", ""),
        ("answer 1,000 x 100, all four, full precision", f"{m['bytes_1000'] / 1e3:.0f} kB",
         "", ""),
    ]
    if "bytes_1000_compact" in m:
        rows += [
            ("warm 100 x 100, 2 annotations, precision 3, p50",
             f"{m['warm_100_compact']['p50_ms']:.1f} ms", "", ""),
            ("answer 100 x 100, 2 annotations, precision 3",
             f"{m['bytes_100_compact'] / 1e3:.0f} kB", "", ""),
            ("warm 1,000 x 100, 2 annotations, precision 3, p50",
             f"{m['warm_1000_compact']['p50_ms']:.1f} ms", "", ""),
            ("answer 1,000 x 100, 2 annotations, precision 3",
             f"{m['bytes_1000_compact'] / 1e3:.0f} kB", "", ""),
        ]
    lines = [f"Matrix benchmark ({results['label']}; {results['machine']}, load average "
             f"{results['load_average']}), 20k samples, one worker, over HTTP", "",
             "| measure | value | target | |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--src", type=Path, help="serve this source tree's code instead")
    parser.add_argument("--label", default="", help="suffix of the result files")
    parser.add_argument("--no-options", action="store_true",
                        help="skip annotations/precision (code that has not got them)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    # 1,000 x 100 is over the default max_matrix_cells (40,000).
    os.environ["CROWDPATH_MAX_MATRIX_CELLS"] = "100000"
    results: dict[str, Any] = {
        "label": args.label or "this checkout", "source": source_revision(),
        "src": str(args.src) if args.src else None, "machine": platform.processor()
        or platform.machine(), "cpus": os.cpu_count(),
        "load_average": " ".join(f"{x:.1f}" for x in os.getloadavg())}
    cpu_before = machine_cpu()
    with tempfile.TemporaryDirectory(prefix="crowdpath-matrix-bench-") as tmp:
        server = Server(1, Path(tmp) / "data", Path(tmp),
                        str(args.src.resolve()) if args.src else None)
        try:
            server.start()
            body_bytes = json.dumps(field_body(), separators=(",", ":")).encode()
            built = upload_and_build(server.base, body_bytes, 600.0)
            results["roadmap"] = {k: built[k] for k in ("vertices", "edges", "server_build_s")}
            began = time.perf_counter()
            results["matrix"] = measure(server.base, built["field_id"], args.quick,
                                        not args.no_options)
            results["seconds"] = time.perf_counter() - began
            results["memory"] = server.memory()
        finally:
            server.stop()
    cpu_after = machine_cpu()
    results["machine_cpu_s"] = cpu_after[0] - cpu_before[0]
    results["load_average_after"] = " ".join(f"{x:.1f}" for x in os.getloadavg())
    name = "matrix" + (f"-{args.label}" if args.label else "")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{name}.json").write_text(json.dumps(results, indent=2, default=float) + "\n")
    table = render(results)
    (args.out / f"{name}.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
