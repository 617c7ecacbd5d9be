"""HTTP benchmark of starts x goals matrices on a 20,000-sample roadmap (issue 15).

Run from the repository root::

    .venv/bin/python bench/matrix_bench.py                    # this checkout, ~2 minutes
    .venv/bin/python bench/matrix_bench.py --src DIR --label before
                                                              # another tree's code (e.g.
                                                              # `git archive` of a commit)

It starts one ``crowdpath serve`` worker (the harness of bench/http_bench.py: own process
group, temporary data dir, loopback only, always killed), uploads the http benchmark's
field (10 m x 10 m, 200 x 200 grid, three obstacles), builds the 20k roadmap and measures,
sequentially over kept-alive connections (client-side wall time, response read). Warm
requests are timed twice over, alternately: by a lean client (the standard library's
http.client, the body sent as ready bytes: the target figures) and by httpx (whose own
reading of a 750 kB answer adds 5-7 ms here); the server's own time per answer comes from
its /metrics. Cold requests are timed by httpx alone:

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
    LeanClient,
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


def server_seconds(c: httpx.Client) -> tuple[float, float]:
    """(sum of seconds, count) of the matrix route's answers so far, from /metrics."""
    total = count = 0.0
    for line in c.get("/metrics").text.splitlines():
        if '/matrix"' not in line:
            continue
        if line.startswith("crowdpath_request_seconds_sum"):
            total += float(line.rsplit(" ", 1)[1])
        elif line.startswith("crowdpath_request_seconds_count"):
            count += float(line.rsplit(" ", 1)[1])
    return total, count


def repeat(c: httpx.Client, lean: LeanClient, path: str, request: dict,
           n: int) -> tuple[dict, int]:
    """Time ``n`` repeats of a request that must grow no tree, sent alternately by httpx
    and by the lean client (so both see the same moments of a noisy machine); the summary
    is the lean client's, with ``httpx`` (httpx's summary) and ``server_mean_ms`` (the
    server's own time per answer, from /metrics, both clients) added; answer bytes."""
    lean_times, httpx_times, size = [], [], 0
    payload = json.dumps(request, separators=(",", ":")).encode()
    before = server_seconds(c)
    for _ in range(n):
        t, r = timed_post(c, path, request)
        if check(r, "warm matrix")["trees_grown"] != 0:
            raise RuntimeError("a repeated matrix grew trees")
        httpx_times.append(t)
        t, status, data = lean.post(path, payload)
        if status != 200 or json.loads(data)["trees_grown"] != 0:
            raise RuntimeError(f"a repeated matrix answered {status} or grew trees")
        lean_times.append(t)
        size = len(data)
    after = server_seconds(c)
    out = summary_ms(lean_times)
    out["httpx"] = summary_ms(httpx_times)
    out["server_mean_ms"] = 1e3 * (after[0] - before[0]) / max(1.0, after[1] - before[1])
    return out, size


def measure(base: str, field_id: str, quick: bool, options: bool) -> dict[str, Any]:
    rng = np.random.default_rng(15)
    path = f"/v1/fields/{field_id}/matrix"
    out: dict[str, Any] = {}
    lean = LeanClient(base)
    with httpx.Client(base_url=base, timeout=300.0) as c:
        cold = []
        for _ in range(2 if quick else 3):
            starts, goals = free_points(rng, 100), free_points(rng, 100)
            t, r = timed_post(c, path, body(starts, goals))
            cold.append({"s": t, "trees_grown": check(r, "cold matrix")["trees_grown"]})
        out["cold_100"] = cold
        print("  cold 100x100: " + ", ".join(f"{x['s']:.2f} s" for x in cold), flush=True)
        request = body(starts, goals)
        out["warm_100"], out["bytes_100"] = repeat(c, lean, path, request, 10 if quick else 40)
        # The floor: what a 1 x 1 matrix of cached points costs over this connection.
        out["warm_1"], _ = repeat(c, lean, path, body(starts[:1], goals[:1]),
                                  10 if quick else 40)
        print(f"  warm 100x100: p50 {out['warm_100']['p50_ms']:.1f} ms, "
              f"{out['bytes_100']} bytes", flush=True)
        # Overlapping: goals reordered, half the starts from an earlier request's points.
        seen = starts[:50]
        other_starts, other_goals = free_points(rng, 50), goals[::-1]
        c.post(path, json=body(other_starts, other_goals))  # grows nothing new: goals seen
        overlap = body(seen + other_starts, other_goals)
        t, r = timed_post(c, path, overlap)
        check(r, "overlapping matrix")
        out["overlap_100"] = summary_ms([t])
        out["overlap_100_then_warm"], _ = repeat(c, lean, path, overlap, 10 if quick else 20)
        print(f"  overlapping 100x100 first {out['overlap_100']['p50_ms']:.1f} ms", flush=True)
        if options:
            out["warm_100_compact"], out["bytes_100_compact"] = repeat(
                c, lean, path, body(starts, goals, **COMPACT), 10 if quick else 40)
        big_starts, big_goals = free_points(rng, 1000), free_points(rng, 100)
        t, r = timed_post(c, path, body(big_starts, big_goals))
        out["cold_1000"] = {"s": t, "trees_grown": check(r, "cold 1000")["trees_grown"]}
        big = body(big_starts, big_goals)
        out["warm_1000"], out["bytes_1000"] = repeat(c, lean, path, big, 5 if quick else 15)
        print(f"  1000x100: cold {t:.2f} s, warm p50 {out['warm_1000']['p50_ms']:.1f} ms, "
              f"{out['bytes_1000']} bytes", flush=True)
        if options:
            out["warm_1000_compact"], out["bytes_1000_compact"] = repeat(
                c, lean, path, body(big_starts, big_goals, **COMPACT), 5 if quick else 15)
    lean.close()
    return out


def met(value: float, target: float) -> str:
    return "met" if value <= target else "MISSED"


def side_rows(m: dict[str, Any], key: str, what: str) -> list[tuple[str, str, str, str]]:
    """The same requests as httpx timed them, and as the server did (older results have
    neither)."""
    if "httpx" not in m[key]:
        return []
    return [(f"{what}, the same requests by httpx, p50", f"{m[key]['httpx']['p50_ms']:.1f} ms",
             "", ""),
            (f"{what}, the server's own time (/metrics), mean",
             f"{m[key]['server_mean_ms']:.1f} ms", "", "")]


def render(results: dict[str, Any]) -> str:
    m = results["matrix"]
    cold = [x["s"] for x in m["cold_100"]]
    rows = [
        ("cold 100 x 100 (100 new trees), median of runs",
         f"{np.median(cold):.2f} s ({', '.join(f'{x:.2f}' for x in cold)})",
         f"<= {TARGETS['cold_100_s']:g} s", met(float(np.median(cold)), TARGETS["cold_100_s"])),
        ("warm 100 x 100, p50 / p90 (lean client)", f"{m['warm_100']['p50_ms']:.1f} / "
         f"{m['warm_100']['p90_ms']:.1f} ms", f"<= {TARGETS['warm_100_p50_ms']:g} ms",
         met(m["warm_100"]["p50_ms"], TARGETS["warm_100_p50_ms"])),
        *side_rows(m, "warm_100", "warm 100 x 100"),
        ("warm 1 x 1 (the floor: HTTP, parsing, auth), p50 (lean client)",
         f"{m['warm_1']['p50_ms']:.1f} ms", "", ""),
        *side_rows(m, "warm_1", "warm 1 x 1"),
        ("overlapping 100 x 100, first / then p50",
         f"{m['overlap_100']['p50_ms']:.1f} / {m['overlap_100_then_warm']['p50_ms']:.1f} ms",
         "", ""),
        ("cold 1,000 x 100 (100 new trees)", f"{m['cold_1000']['s']:.2f} s", "", ""),
        ("warm 1,000 x 100, p50 / p90 (lean client)", f"{m['warm_1000']['p50_ms']:.1f} / "
         f"{m['warm_1000']['p90_ms']:.1f} ms", f"<= {TARGETS['warm_1000_p50_ms']:g} ms",
         met(m["warm_1000"]["p50_ms"], TARGETS["warm_1000_p50_ms"])),
        *side_rows(m, "warm_1000", "warm 1,000 x 100"),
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
