"""Does a big roadmap build stall the server? /healthz and warm plans during a 100k build.

For each setting of ``CROWDPATH_BUILD_PROCESSES`` (0: the build runs in the serving process;
1: in a worker process), one real server (``crowdpath serve``, one uvicorn worker) gets the
bench field, a warm 20k roadmap and its trees for four goals; then a 100,000-sample build is
asked for (``POST .../roadmaps``) while one client probes ``/healthz`` and another sends warm
plans, each every 20 ms, until the build is ready. The two settings alternate, ``--repeats``
times. Writes ``bench/results/build.json`` and ``build.md``.

Targets (issue: builds out of the serving process): /healthz never above 50 ms and warm
plans p99 <= 50 ms during a 100k build.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from http_bench import (
    Server,
    check,
    field_body,
    free_points,
    plan_body,
    plan_path,
    source_revision,
)

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
BIG = {"samples": 100_000, "seed": 7}
PROBE_INTERVAL_S = 0.02
TARGET_MS = 50.0


def probe(base: str, send, stop: threading.Event, out: list[float], errors: list[str]) -> None:
    with httpx.Client(base_url=base, timeout=30.0) as http:
        while not stop.is_set():
            began = time.perf_counter()
            try:
                r = send(http)
                if r.status_code != 200:
                    errors.append(f"{r.status_code}: {r.text[:120]}")
            except httpx.HTTPError as exc:
                errors.append(repr(exc))
            out.append(time.perf_counter() - began)
            stop.wait(PROBE_INTERVAL_S)


def summary(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1e3
    if not len(ms):
        return {"n": 0}
    return {"n": int(len(ms)), "p50_ms": float(np.percentile(ms, 50)),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max())}


def one_run(processes: int, log_dir: Path) -> dict[str, Any]:
    os.environ["CROWDPATH_BUILD_PROCESSES"] = str(processes)
    server = Server(1, Path(tempfile.mkdtemp(prefix="build-bench-")), log_dir)
    server.start(timeout=120.0)
    try:
        with httpx.Client(base_url=server.base, timeout=300.0) as http:
            fid = check(http.post("/v1/fields", json=field_body()), "upload")["id"]
            rng = np.random.default_rng(3)
            goals = free_points(rng, 4)
            starts = free_points(rng, 5000)
            for goal in goals:
                check(http.post(plan_path(fid), json=plan_body(starts[0], goal)), "warm-up")
            time.sleep(2.0)  # the warm roadmap's store write and trims settle
            stop = threading.Event()
            health: list[float] = []
            plans: list[float] = []
            errors: list[str] = []
            count = iter(range(10**9))

            def warm_plan(c: httpx.Client):
                i = next(count)
                return c.post(plan_path(fid), json=plan_body(starts[i % len(starts)],
                                                             goals[i % len(goals)]))

            threads = [threading.Thread(target=probe, args=(server.base, lambda c: c.get(
                "/healthz"), stop, health, errors), daemon=True),
                threading.Thread(target=probe, args=(server.base, warm_plan, stop, plans,
                                                     errors), daemon=True)]
            began = time.perf_counter()
            job = check(http.post(f"/v1/fields/{fid}/roadmaps", json=BIG), "build")
            for thread in threads:
                thread.start()
            while True:
                status = http.get(job["href"]).json()
                if status["status"] in ("ready", "failed"):
                    break
                time.sleep(0.1)
            build_s = time.perf_counter() - began
            stop.set()
            for thread in threads:
                thread.join(30.0)
        return {"build_processes": processes, "status": status["status"],
                "build_s": build_s, "edges": status.get("edges"),
                "healthz": summary(health), "warm_plans": summary(plans),
                "errors": errors[:5], "error_count": len(errors)}
    finally:
        server.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    log_dir = Path(tempfile.mkdtemp(prefix="build-bench-logs-"))
    runs = []
    for repeat in range(args.repeats):
        for processes in (0, 1):
            run = one_run(processes, log_dir)
            run["repeat"] = repeat
            runs.append(run)
            print(f"processes={processes} repeat={repeat}: build {run['build_s']:.1f} s, "
                  f"healthz {run['healthz']}, plans {run['warm_plans']}, "
                  f"errors {run['error_count']}", flush=True)
    out = {"revision": source_revision(), "runs": runs, "target_ms": TARGET_MS}
    (RESULTS / "build.json").write_text(json.dumps(out, indent=2))
    lines = ["| build in | repeat | 100k build s | /healthz p50 / p99 / max ms | "
             "warm plan p50 / p99 / max ms | errors |", "|---|---|---|---|---|---|"]
    for run in runs:
        h, p = run["healthz"], run["warm_plans"]
        where = "serving process" if run["build_processes"] == 0 else "worker process"
        lines.append(f"| {where} | {run['repeat']} | {run['build_s']:.1f} | "
                     f"{h['p50_ms']:.1f} / {h['p99_ms']:.1f} / {h['max_ms']:.1f} | "
                     f"{p['p50_ms']:.1f} / {p['p99_ms']:.1f} / {p['max_ms']:.1f} | "
                     f"{run['error_count']} |")
    table = "\n".join(lines)
    (RESULTS / "build.md").write_text(f"# Builds and the serving process\n\n"
                                      f"revision {out['revision'].get('commit', '?')[:10]}\n\n{table}\n")
    print(table)


if __name__ == "__main__":
    main()
