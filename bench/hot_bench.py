"""Hot paths over HTTP (issue 10, targets 1 and 2): cold plans from nothing, OMPL's PRM* build
at equal n, and warm plans unloaded and under load, against /healthz of the same server.

Run from the repository root::

    .venv/bin/python bench/hot_bench.py                  # this checkout, with OMPL
    .venv/bin/python bench/hot_bench.py --quick          # < ~4 minutes apart from OMPL
    .venv/bin/python bench/hot_bench.py --no-ompl        # skip OMPL
    git worktree add --detach /tmp/old COMMIT            # another tree's code:
    .venv/bin/python bench/hot_bench.py --src /tmp/old --label before --no-ompl

Two runs minutes apart do not compare code on this machine; bench/ab_bench.py serves two
trees side by side and alternates its measurements between them.

It starts its own ``crowdpath serve`` servers through bench/http_bench.py's harness (own
process group, temporary data dir, 127.0.0.1 only, always killed), uploads http_bench's field
(10 m x 10 m, 200 x 200 grid, a density blob, a vortex, three obstacles) and builds its
20,000-sample roadmap (seed 0). Then:

1. **Cold plans from nothing**: POST .../plan with ``roadmap: {samples: n, seed: k}`` for a
   seed whose roadmap does not exist yet, so each request builds the roadmap, integrates its
   arc costs, grows both trees and answers; n = 20,000 and 5,000, 5 repeats each (3 with
   --quick), client wall time. Before each request the server is let go quiet (no CPU), and
   how long it kept working after answering (e.g. persisting the roadmap) is recorded.
2. **OMPL's PRM*** (pip ``ompl``, optional) grows its roadmap on the same field to 5,000
   milestones, and to 20,000 if the 5,000 run extrapolates (as n log n) to under 8 minutes,
   each in a child process with a timeout (bench/ompl_prm.py's adapter: Python validity and
   the same invasiveness objective). Reported as OMPL build time / our cold plan time.
3. **Warm plans** on a new 1-worker server on the same store, every goal's trees cached
   (checked through /metrics) and the server quiet (its build workers' start-up done):
   500 sequential plans (200 with --quick), random free starts, 4 fixed goals, sent in
   alternate blocks of 25 by a lean client (http.client, one kept-alive connection, ready
   bytes: the target figures) and by httpx (reported beside them: on this shared 2-core
   machine its own JSON work between requests adds to the wall time and leaves the server
   idle, and a server woken from idle answers more slowly), with the default answer and
   with ``"profile": false`` (sent only if the server's OpenAPI PlanRequest has
   ``profile``); then wrk (16 connections, 10 s, 5 s with --quick, 2 runs, 64 bodies in
   rotation) on plans and on GET /healthz of that server, alternately, and on plans of a
   2-worker server (both workers warmed and checked first, and quiet).

Writes ``bench/results/hot[-LABEL].json`` (every number, the machine, the revisions) and
``hot[-LABEL].md`` (the table, also printed).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import shapely.geometry

sys.path.insert(0, str(Path(__file__).resolve().parent))
from http_bench import (
    SAMPLES,
    LeanClient,
    Server,
    check,
    field_body,
    free_points,
    machine_cpu,
    metrics_text,
    plan_body,
    plan_path,
    run_load,
    server_cpu,
    settle,
    source_revision,
    summary_ms,
    timed_post,
    upload_and_build,
    warm_every_worker,
    with_cpu,
)

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
Row = dict[str, Any]
Point = list[float]

TARGETS = {
    "cold_20k_s": 0.45,
    "ompl_ratio_20k": 25.0,
    "warm_p50_ms": 2.0,
    "healthz_pct": 17.0,
    "two_workers_rps": 1600.0,
}
COLD_SIZES = (20_000, 5_000)
GOALS = 4
BODIES = 64
CONNECTIONS = 16
OMPL_SIZES = (5_000, 20_000)
OMPL_BUDGET_S = 480.0  # run 20k only if 5k extrapolates to less than this
RESULT_MARKER = "HOT-OMPL "


@dataclass(frozen=True)
class Config:
    """Repeat counts and durations of one run."""

    quick: bool
    cold_repeats: int
    warm_requests: int
    load_seconds: float
    load_repeats: int
    warm_budget_s: float


def config(quick: bool) -> Config:
    if quick:
        return Config(True, cold_repeats=3, warm_requests=200, load_seconds=5.0,
                      load_repeats=2, warm_budget_s=90.0)
    return Config(False, cold_repeats=5, warm_requests=500, load_seconds=10.0, load_repeats=2,
                  warm_budget_s=180.0)


def log(message: str) -> None:
    print(message, flush=True)


# -- the machine and the code measured ------------------------------------------------------

def python_loop_seconds(iterations: int = 2_000_000) -> float:
    """Seconds of a plain Python loop of 10M additions (timed on ``iterations``, scaled)."""
    began = time.perf_counter()
    total = 0
    for i in range(iterations):
        total += i
    return (time.perf_counter() - began) * 10_000_000 / iterations


def git_revision(tree: Path) -> Row:
    def git(*args: str) -> str:
        done = subprocess.run(["git", "-C", str(tree), *args], capture_output=True, text=True,
                              timeout=10, check=False)
        return done.stdout.strip()
    return {"tree": str(tree), "commit": git("rev-parse", "HEAD"),
            "subject": git("log", "-1", "--format=%s"),
            "dirty": bool(git("status", "--porcelain", "--", "core", "service"))}


def machine() -> Row:
    return {"cpus": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "load_average": list(os.getloadavg()),
            "python_loop_10M_s": python_loop_seconds()}


# -- server helpers ---------------------------------------------------------------------------

def has_profile_option(base: str) -> bool:
    """Whether the server's OpenAPI PlanRequest has a ``profile`` property."""
    schema = httpx.get(base + "/openapi.json", timeout=30.0).json()
    plan_request = schema.get("components", {}).get("schemas", {}).get("PlanRequest", {})
    return "profile" in plan_request.get("properties", {})


def cache_counter(text: str, family: str, cache: str) -> float:
    pattern = rf'^crowdpath_cache_{family}(?:_total)?\{{cache="{cache}"\}} ([0-9.e+]+)$'
    m = re.search(pattern, text, re.MULTILINE)
    return float(m.group(1)) if m else math.nan


# -- 1. cold plans ----------------------------------------------------------------------------

def distant_pairs(rng: np.random.Generator, count: int, min_m: float = 4.0) -> list[tuple]:
    """Free start/goal pairs at least ``min_m`` apart (the same in every run)."""
    pairs: list[tuple[Point, Point]] = []
    while len(pairs) < count:
        a, b = free_points(rng, 2)
        if math.dist(a, b) >= min_m:
            pairs.append((a, b))
    return pairs


def cold_plans(server: Server, field_id: str, samples: int, seeds: list[int],
               pairs: list[tuple[Point, Point]]) -> Row:
    """One plan per new seed (each builds its own roadmap), the server quiet before each."""
    runs = []
    with httpx.Client(base_url=server.base, timeout=600.0) as c:
        settle(server)
        for seed, (start, goal) in zip(seeds, pairs):
            body = {"start": start, "goal": goal, "roadmap": {"samples": samples, "seed": seed}}
            cpu = server_cpu(server)
            seconds, r = timed_post(c, plan_path(field_id), body)
            cpu = server_cpu(server) - cpu
            roadmap = check(r, f"cold plan n={samples}").get("roadmap") or {}
            runs.append({"seed": seed, "s": seconds, "server_cpu_s": cpu,
                         "busy_after_answer_s": settle(server),
                         "bytes": len(r.content), "vertices": roadmap.get("vertices"),
                         "edges": roadmap.get("edges")})
            log(f"  cold n={samples} seed {seed}: {seconds:.3f} s, server CPU {cpu:.2f} s (busy "
                f"{runs[-1]['busy_after_answer_s']:.2f} s after answering)")
    times = [r["s"] for r in runs]
    return {"samples": samples, "runs": runs, "median_s": float(np.median(times)),
            "min_s": min(times), "max_s": max(times),
            "server_cpu_median_s": float(np.median([r["server_cpu_s"] for r in runs])),
            "busy_after_answer_median_s": float(np.median(
                [r["busy_after_answer_s"] for r in runs]))}


def cold_phase(server: Server, field_id: str, cfg: Config) -> Row:
    """A throw-away cold plan (first-use costs of the process, e.g. JIT), then each size."""
    rng = np.random.default_rng(10)
    first = cold_plans(server, field_id, 5_000, [999], distant_pairs(rng, 1))
    out: Row = {"process_first_cold_plan_5k_s": first["runs"][0]["s"]}
    for k, samples in enumerate(COLD_SIZES):
        seeds = [1000 * (k + 1) + i for i in range(cfg.cold_repeats)]
        out[str(samples)] = cold_plans(server, field_id, samples, seeds,
                                       distant_pairs(rng, cfg.cold_repeats))
    return out


# -- 2. OMPL ----------------------------------------------------------------------------------

def core_field(body: Row):
    """The uploaded field as a core CrowdField (the same rounded grids and obstacles)."""
    from core import CrowdField

    grids = [np.asarray(body[k], dtype=np.float64)
             for k in ("density", "velocity_x", "velocity_y", "variance")]
    obstacles = [shapely.geometry.shape(o) for o in body["obstacles"]]
    return CrowdField.from_grids(body["bounds"], *grids, obstacles=obstacles)


def child_ompl(samples: int, seed: int) -> Row:
    """In a fresh process: grow OMPL's PRM* on the HTTP field to ``samples`` milestones."""
    import ompl_prm  # optional dependency: imported only in this child process

    from core import CostModel

    field = core_field(field_body())
    cpu = time.process_time()
    roadmap = ompl_prm.grow_prm_star(field, CostModel(), samples, seed)
    cpu = time.process_time() - cpu
    return {"samples": samples, "milestones": roadmap.milestones, "build_cpu_s": cpu,
            "connected_vertices": len(roadmap.vertices), "edges": len(roadmap.edges),
            "build_s": roadmap.seconds, "callbacks": roadmap.callbacks}


def run_ompl_child(samples: int, timeout: float) -> Row:
    """This script as ``--child-ompl samples`` in its own process group, killed on timeout."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child-ompl", str(samples)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    began = time.perf_counter()
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"samples": samples, "status": "timeout", "timeout_s": timeout}
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    lines = [ln for ln in stdout.splitlines() if ln.startswith(RESULT_MARKER)]
    if proc.returncode != 0 or not lines:
        tail = [ln for ln in stderr.splitlines() if not ln.startswith(("nanobind:", " - "))]
        return {"samples": samples, "status": f"failed ({proc.returncode})",
                "stderr": "\n".join(tail[-15:])}
    return {"status": "ok", "timeout_s": timeout, "child_wall_s": time.perf_counter() - began,
            **json.loads(lines[-1][len(RESULT_MARKER):])}


def n_log_n(n: int) -> float:
    return n * math.log(n)


def ompl_phase() -> Row:
    """OMPL at 5k, then at 20k if 5k extrapolates (n log n) to under OMPL_BUDGET_S."""
    from core_bench import ompl_installed

    installed, version = ompl_installed()
    out: Row = {"installed": installed, "version_or_error": version, "runs": []}
    if not installed:
        log(f"  OMPL not importable ({version[-200:]}); `.venv/bin/pip install ompl` adds it")
        return out
    small, large = OMPL_SIZES
    run = run_ompl_child(small, timeout=600.0)
    out["runs"].append(run)
    log(f"  OMPL n={small}: {run['status']}"
        + (f", build {run['build_s']:.1f} s" if run["status"] == "ok" else ""))
    if run["status"] != "ok":
        return out
    predicted = run["build_s"] * n_log_n(large) / n_log_n(small)
    out["predicted_20k_s"] = predicted
    if predicted >= OMPL_BUDGET_S:
        log(f"  OMPL n={large} skipped: {predicted:.0f} s predicted")
        return out
    run = run_ompl_child(large, timeout=min(1800.0, 2.5 * predicted + 120.0))
    out["runs"].append(run)
    log(f"  OMPL n={large}: {run['status']}"
        + (f", build {run['build_s']:.1f} s (predicted {predicted:.0f} s)"
           if run["status"] == "ok" else ""))
    return out


def ompl_ratios(ompl: Row, cold: Row) -> dict[str, dict[str, float]]:
    """OMPL build / our median cold plan, per n that both ran: wall seconds, and CPU
    seconds (OMPL's process against the server's, less sensitive to a busy machine)."""
    out = {}
    for run in ompl.get("runs", []):
        ours = cold.get(str(run["samples"]))
        if run.get("status") == "ok" and ours:
            out[str(run["samples"])] = {
                "wall": run["build_s"] / ours["median_s"],
                "cpu": run["build_cpu_s"] / ours["server_cpu_median_s"]}
    return out


# -- 3. warm plans ----------------------------------------------------------------------------

#: Sequential plans per block of one client. Blocks rather than single alternate requests:
#: a server left idle while httpx reads an answer answers the next request more slowly
#: (measured back-to-back against 5 ms apart on one server: 2.3 against 3.8 ms of CPU a
#: plan), which is the client's doing, not the service's.
BLOCK = 25


def sequential(server: Server, field_id: str, goals: list[Point], starts: list[Point],
               extra: Row) -> Row:
    """Plans one after another (20 untimed first), each from a new start, sent in
    alternate blocks of :data:`BLOCK` by a lean client (http.client over one kept-alive
    connection, the body as ready bytes: the target figures) and by httpx (``httpx``: its
    summary, which adds the client's own encoding and reading), so both see the same
    stretches of a noisy machine and the lean client's requests follow each other as
    closely as the server answers them; with the trees cache's misses before and after (a
    warm plan grows no tree)."""
    base, path = server.base, plan_path(field_id)
    lean_times, httpx_times, sizes, statuses = [], [], [], {}
    misses_before = cache_counter(metrics_text(base), "misses", "trees")
    lean = LeanClient(base)
    with httpx.Client(base_url=base, timeout=60.0) as c:
        for i, start in enumerate(starts[:20]):
            c.post(path, json={**plan_body(start, goals[i % len(goals)]), **extra})
        cpu = server_cpu(server)
        for i, start in enumerate(starts[20:]):
            body = {**plan_body(start, goals[i % len(goals)]), **extra}
            if (i // BLOCK) % 2 == 0:
                seconds, status, content = lean.post(path, json.dumps(body).encode())
                times = lean_times
            else:
                seconds, r = timed_post(c, path, body)
                status, content, times = r.status_code, r.content, httpx_times
            statuses[status] = statuses.get(status, 0) + 1
            if status == 200:
                times.append(seconds)
                sizes.append(len(content))
        cpu = server_cpu(server) - cpu
    lean.close()
    misses_after = cache_counter(metrics_text(base), "misses", "trees")
    return {**summary_ms(lean_times), "httpx": summary_ms(httpx_times), "statuses": statuses,
            "errors": sum(n for code, n in statuses.items() if code != 200),
            "bytes_median": float(np.median(sizes)) if sizes else math.nan,
            "bytes_max": max(sizes, default=0), "options": extra,
            "server_cpu_ms_per_plan": 1e3 * cpu / max(1, len(starts) - 20),
            "tree_misses_during": misses_after - misses_before}


def wrk_healthz(server: Server, seconds: float) -> Row:
    """wrk on GET /healthz, the same thread and connection counts as the plan loads, with
    the CPU seconds of the server meanwhile."""
    cmd = ["wrk", "-t1", "-c", str(CONNECTIONS), "-d", f"{round(seconds)}s", "--timeout",
           "10s", server.base + "/healthz"]

    def run() -> Row:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 60,
                             check=False).stdout
        rps = re.search(r"Requests/sec:\s+([0-9.]+)", out)
        total = re.search(r"(\d+) requests in", out)
        bad = re.search(r"Non-2xx or 3xx responses:\s+(\d+)", out)
        socket = re.search(r"Socket errors: (.*)", out)
        return {"rps": float(rps.group(1)) if rps else math.nan,
                "requests": int(total.group(1)) if total else 0,
                "non_2xx": int(bad.group(1)) if bad else 0,
                "socket_errors": socket.group(1) if socket else ""}
    return with_cpu(server, "wrk", run)


def cpu_ms_per_request(loads: list[Row]) -> float:
    """Median over loads of the workers' CPU milliseconds per request answered."""
    return float(np.median([1e3 * x["cpu_s"]["workers"] / max(1, x["requests"])
                            for x in loads])) if loads else math.nan


def start_warm_server(workers: int, ctx: Row, servers: list[Server]) -> Server:
    """A server on the stored field and roadmap, every worker warm for every goal."""
    server = Server(workers, ctx["data_dir"], ctx["scratch"], ctx["src"])
    servers.append(server)
    server.start()
    began = time.perf_counter()
    warm = warm_every_worker(server, plan_path(ctx["field_id"]), ctx["goals"], ctx["rng"],
                             ctx["cfg"].warm_budget_s)
    log(f"server {workers}w on :{server.port}: every worker warm after "
        f"{time.perf_counter() - began:.1f} s ({warm['rounds']} round(s)), quiet "
        f"{warm['settled_s']:.1f} s later")
    ctx.setdefault("warmups", {})[f"{workers}w"] = warm
    return server


def plan_load(server: Server, ctx: Row) -> Row:
    return run_load("wrk", server, plan_path(ctx["field_id"]), ctx["bodies"], CONNECTIONS,
                    ctx["cfg"].load_seconds, ctx["scratch"])


def one_worker_phase(ctx: Row, servers: list[Server]) -> Row:
    """Sequential latencies, then plan and /healthz loads alternately, on one worker."""
    cfg: Config = ctx["cfg"]
    server = start_warm_server(1, ctx, servers)
    starts = free_points(ctx["rng"], cfg.warm_requests + 20)
    out: Row = {"profile_option": has_profile_option(server.base)}
    out["default"] = sequential(server, ctx["field_id"], ctx["goals"], starts, {})
    log(f"  warm default: p50 {out['default']['p50_ms']:.2f} ms, "
        f"{out['default']['bytes_median']:.0f} bytes")
    if out["profile_option"]:
        # New starts: the first phase's links are cached, and a plan from a cached start
        # skips linking it (about 0.2 ms here), which is not what "profile": false saves.
        fresh = free_points(ctx["rng"], cfg.warm_requests + 20)
        out["no_profile"] = sequential(server, ctx["field_id"], ctx["goals"], fresh,
                                       {"profile": False})
        log(f"  warm profile=false: p50 {out['no_profile']['p50_ms']:.2f} ms, "
            f"{out['no_profile']['bytes_median']:.0f} bytes")
    out["plan_loads"], out["healthz_loads"] = [], []
    for _ in range(cfg.load_repeats):
        out["plan_loads"].append(plan_load(server, ctx))
        out["healthz_loads"].append(wrk_healthz(server, cfg.load_seconds))
        log(f"  1w: plans {out['plan_loads'][-1]['ok_rps']:.0f}/s, healthz "
            f"{out['healthz_loads'][-1]['rps']:.0f}/s")
    finish(server, out)
    return out


def two_worker_phase(ctx: Row, servers: list[Server]) -> Row:
    server = start_warm_server(2, ctx, servers)
    out: Row = {"plan_loads": []}
    for _ in range(ctx["cfg"].load_repeats):
        out["plan_loads"].append(plan_load(server, ctx))
        log(f"  2w: plans {out['plan_loads'][-1]['ok_rps']:.0f}/s, worker CPU "
            f"{out['plan_loads'][-1]['worker_cpu_s']} s")
    finish(server, out)
    return out


def log_exceptions(server: Server) -> dict[str, int]:
    """The exceptions that ended tracebacks in the server's log, by name (wrk cutting its
    connections at the end of a run shows as starlette's ClientDisconnect)."""
    names: dict[str, int] = {}
    for line in server.log_tail(1_000_000):
        m = re.match(r"([A-Za-z_][\w.]*(?:Error|Exception|Disconnect|Exit))(?::|$)", line)
        if m:
            names[m.group(1)] = names.get(m.group(1), 0) + 1
    return names


def finish(server: Server, out: Row) -> None:
    """Record deaths, logged exceptions and memory of a server, then stop it."""
    time.sleep(1.0)  # let the supervisor notice a dead worker
    server.alive()
    out["crashes"] = server.crashes()
    out["exceptions"] = log_exceptions(server)
    out["memory"] = server.memory()
    server.stop()


def median_of(loads: list[Row], key: str) -> float:
    return float(np.median([x[key] for x in loads])) if loads else math.nan


# -- report -----------------------------------------------------------------------------------

def verdict(value: float, target: float, higher_is_better: bool = False) -> str:
    if not math.isfinite(value):
        return "n/a"
    return "met" if (value >= target if higher_is_better else value <= target) else "MISSED"


def latency_text(s: Row) -> str:
    by_httpx = (f"; by httpx p50 {s['httpx']['p50_ms']:.2f} ms" if "httpx" in s else "")
    return (f"p50 {s['p50_ms']:.2f} / p90 {s['p90_ms']:.2f} / p99 {s['p99_ms']:.2f} ms "
            f"(n={s['n']}, errors {s['errors']}){by_httpx}, {s['bytes_median'] / 1e3:.1f} kB, "
            f"server CPU {s['server_cpu_ms_per_plan']:.1f} ms/plan")


def runs_text(values: list[float]) -> str:
    return f"{np.median(values):.0f}/s (runs {', '.join(f'{x:.0f}' for x in values)})"


def cold_rows(cold: Row) -> list[tuple[str, str, str, str]]:
    out = []
    for n in COLD_SIZES:
        c = cold[str(n)]
        measured = (f"median {c['median_s']:.3f} s, min {c['min_s']:.3f} s "
                    f"(n={len(c['runs'])}); server CPU {c['server_cpu_median_s']:.2f} s")
        if n == 20_000:
            out.append((f"cold plan from nothing, {n:,} samples (new seed each)", measured,
                        f"<= {TARGETS['cold_20k_s']:g} s",
                        verdict(c["median_s"], TARGETS["cold_20k_s"])))
        else:
            out.append((f"cold plan from nothing, {n:,} samples (new seed each)", measured,
                        "-", ""))
    out.append(("server busy after a cold 20k answer (persisting etc.), median",
                f"{cold['20000']['busy_after_answer_median_s']:.2f} s", "-", ""))
    return out


def ompl_rows(ompl: Row, ratios: Row) -> list[tuple[str, str, str, str]]:
    out = []
    target = f">= {TARGETS['ompl_ratio_20k']:g}x at 20k"
    for run in ompl.get("runs", []):
        what = f"OMPL PRM* build, {run['samples']:,} milestones / our cold plan"
        if run["status"] != "ok":
            out.append((what, run["status"], target, ""))
            continue
        ratio = ratios.get(str(run["samples"]), {"wall": math.nan, "cpu": math.nan})
        measured = (f"{run['build_s']:.1f} s (CPU {run['build_cpu_s']:.1f} s): "
                    f"{ratio['wall']:.0f}x ours by wall time, {ratio['cpu']:.0f}x by CPU")
        ok = verdict(ratio["wall"], TARGETS["ompl_ratio_20k"], True)
        out.append((what, measured, target, ok if run["samples"] == 20_000 else ""))
    if "predicted_20k_s" in ompl and len(ompl["runs"]) == 1:
        predicted = f"not run: {ompl['predicted_20k_s']:.0f} s predicted from 5,000 (n log n)"
        out.append(("OMPL PRM* build, 20,000 milestones", predicted, target, ""))
    if not ompl.get("runs"):
        reason = ompl.get("skipped") or ompl.get("version_or_error", "")[-120:]
        out.append(("OMPL PRM* build", f"not run: {reason}", target, ""))
    return out


def warm_rows(results: Row) -> list[tuple[str, str, str, str]]:
    one, two = results["one_worker"], results["two_workers"]
    out = [("warm plan, default answer, sequential", latency_text(one["default"]),
            f"p50 <= {TARGETS['warm_p50_ms']:g} ms",
            verdict(one["default"]["p50_ms"], TARGETS["warm_p50_ms"]))]
    if "no_profile" in one:
        out.append(('warm plan, "profile": false, sequential', latency_text(one["no_profile"]),
                    "-", ""))
    plans = runs_text([x["ok_rps"] for x in one["plan_loads"]])
    health = runs_text([x["rps"] for x in one["healthz_loads"]])
    out.append(("warm plans/s, 1 worker, 16 connections (wrk)",
                f"{plans}; worker CPU {results['plan_cpu_ms_1w']:.2f} ms/plan", "-", ""))
    out.append(("GET /healthz/s, same worker, same wrk settings",
                f"{health}; worker CPU {results['healthz_cpu_ms']:.3f} ms/request", "-", ""))
    pct = results["healthz_pct"]
    out.append(("warm plans/s as % of /healthz/s, 1 worker",
                f"{pct:.1f} % by rate ({results['healthz_pct_by_cpu']:.1f} % by CPU/request)",
                f">= {TARGETS['healthz_pct']:g} %", verdict(pct, TARGETS["healthz_pct"], True)))
    two_rps = runs_text([x["ok_rps"] for x in two["plan_loads"]])
    out.append(("warm plans/s, 2 workers, 16 connections (wrk)",
                f"{two_rps}; worker CPU {results['plan_cpu_ms_2w']:.2f} ms/plan",
                f">= {TARGETS['two_workers_rps']:,.0f}/s (normal machine)",
                verdict(results["two_workers_plans_rps"], TARGETS["two_workers_rps"], True)))
    return out


def rows(results: Row) -> list[tuple[str, str, str, str]]:
    return (cold_rows(results["cold"]) + ompl_rows(results["ompl"], results["ompl_ratio"])
            + warm_rows(results))


def render(results: Row) -> str:
    m, src = results["machine"], results["served"]
    changes = " + changes" if src["dirty"] else ""
    title = (f"Hot paths ({results['label']}, {'quick' if results['quick'] else 'full'}): "
             f"commit {src['commit'][:10]} ({src['subject']}){changes}, {m['cpus']} CPUs, "
             f"load average {m['load_average'][0]:.1f} -> "
             f"{results['load_average_after'][0]:.1f}, 10M-iteration Python loop "
             f"{m['python_loop_10M_s']:.1f} s")
    lines = [title, "", "| what | measured | target | |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows(results)]
    cpu_note = ("CPU seconds during the plan loads (the machine is shared: 'other' is "
                "everything but the servers and wrk):")
    lines += ["", f"Errors: {results['errors']}.", "", cpu_note]
    phases = (("1 worker", results["one_worker"]), ("2 workers", results["two_workers"]))
    for label, phase in phases:
        for load in phase["plan_loads"]:
            cpu = load["cpu_s"]
            lines.append(f"- {label}: workers {load['worker_cpu_s']}, wrk {cpu['client']}, "
                         f"other {cpu['other']}, of {cpu['available']} available")
    return "\n".join(lines) + "\n"


def error_summary(results: Row) -> str:
    """Non-200 answers, socket errors and deaths across the run, in one line."""
    parts = []
    one, two = results["one_worker"], results["two_workers"]
    for name in ("default", "no_profile"):
        if name in one and one[name]["errors"]:
            parts.append(f"sequential {name}: {one[name]['statuses']}")
        if name in one and one[name]["tree_misses_during"]:
            parts.append(f"sequential {name} grew {one[name]['tree_misses_during']:g} trees")
    for label, phase in (("1w", one), ("2w", two)):
        for load in phase["plan_loads"]:
            if load["errors"]:
                parts.append(f"{label} plan load: {load['error_detail']}")
        c = phase["crashes"]
        if c["main_died"] or c["workers_died"]:
            parts.append(f"{label}: main died {c['main_died']}, workers died "
                         f"{c['workers_died']}")
        if phase["exceptions"]:
            parts.append(f"{label} server log: {c['tracebacks']} tracebacks, ending in "
                         + ", ".join(f"{k} x {n}" for k, n in phase["exceptions"].items()))
    for load in one["healthz_loads"]:
        if load["non_2xx"] or re.search(r"[1-9]", load["socket_errors"]):
            parts.append(f"healthz: non-2xx {load['non_2xx']}, {load['socket_errors']}")
    return "; ".join(parts) or "none (no non-200 answer, socket error or worker death)"


# -- main -------------------------------------------------------------------------------------

class Interrupted(Exception):
    pass


def on_signal(signum: int, frame: object) -> None:
    raise Interrupted(f"signal {signum}")


def measure(args: argparse.Namespace, cfg: Config, results: Row, servers: list[Server],
            scratch: Path) -> None:
    """Every phase, servers started and stopped in turn (``servers`` lists them for the
    caller, which kills what is left)."""
    ctx: Row = {"cfg": cfg, "scratch": scratch, "data_dir": scratch / "data",
                "src": str(args.src.resolve()) if args.src else None,
                "rng": np.random.default_rng(args.seed)}
    body_bytes = json.dumps(field_body(), separators=(",", ":")).encode()
    server = Server(1, ctx["data_dir"], scratch, ctx["src"])
    servers.append(server)
    server.start()
    log(f"server 1w on :{server.port}: uploading the field, building the {SAMPLES:,} roadmap")
    results["build"] = upload_and_build(server.base, body_bytes, poll_timeout=600.0)
    ctx["field_id"] = results["build"]["field_id"]
    results["profile_option"] = has_profile_option(server.base)
    results["cold"] = cold_phase(server, ctx["field_id"], cfg)
    server.stop()

    ctx["goals"] = free_points(ctx["rng"], GOALS)
    ctx["bodies"] = [plan_body(start, ctx["goals"][i % GOALS])
                     for i, start in enumerate(free_points(ctx["rng"], BODIES))]
    results["one_worker"] = one_worker_phase(ctx, servers)
    results["two_workers"] = two_worker_phase(ctx, servers)
    results["warmups"] = ctx.get("warmups", {})

    if args.no_ompl:
        results["ompl"] = {"skipped": "--no-ompl", "runs": []}
    else:
        log("OMPL PRM* on the same field (child processes)")
        results["ompl"] = ompl_phase()


def summarise(results: Row) -> None:
    one = results["one_worker"]
    results["ompl_ratio"] = ompl_ratios(results["ompl"], results["cold"])
    results["one_worker_plans_rps"] = median_of(one["plan_loads"], "ok_rps")
    results["healthz_rps"] = median_of(one["healthz_loads"], "rps")
    results["healthz_pct"] = 100 * results["one_worker_plans_rps"] / results["healthz_rps"]
    results["plan_cpu_ms_1w"] = cpu_ms_per_request(one["plan_loads"])
    results["healthz_cpu_ms"] = cpu_ms_per_request(one["healthz_loads"])
    # What the share would be if the worker had a core to itself: CPU per request compared.
    results["healthz_pct_by_cpu"] = 100 * results["healthz_cpu_ms"] / results["plan_cpu_ms_1w"]
    results["plan_cpu_ms_2w"] = cpu_ms_per_request(results["two_workers"]["plan_loads"])
    results["two_workers_plans_rps"] = median_of(results["two_workers"]["plan_loads"], "ok_rps")
    results["errors"] = error_summary(results)


def write(results: Row, out_dir: Path, command: str) -> str:
    name = "hot" + (f"-{results['label']}" if results["label"] != "current" else "")
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{name}.json").write_text(json.dumps(results, indent=2, default=float) + "\n")
    table = render(results)
    (out_dir / f"{name}.md").write_text(
        f"# Hot paths ({results['label']})\n\n`{command}`, {time.strftime('%Y-%m-%d %H:%M')}, "
        f"{results['seconds']:.0f} s in all.\n\n" + table)
    return table


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, shorter loads")
    parser.add_argument("--no-ompl", action="store_true", help="skip OMPL's PRM*")
    parser.add_argument("--src", type=Path, help="serve this source tree's code instead")
    parser.add_argument("--label", default="", help="suffix of the result files")
    parser.add_argument("--seed", type=int, default=1, help="random starts and goals")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--child-ompl", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child_ompl:
        sys.path.insert(0, str(ROOT))
        print(RESULT_MARKER + json.dumps(child_ompl(args.child_ompl, args.seed)), flush=True)
        return 0
    if args.src and not (args.src / "service").is_dir():
        parser.error(f"--src {args.src} has no service/ folder")
    signal.signal(signal.SIGTERM, on_signal)
    cfg = config(args.quick)
    began = time.perf_counter()
    results: Row = {"label": args.label or "current", "quick": args.quick,
                    "config": asdict(cfg), "targets": TARGETS, "machine": machine(),
                    "bench_source": source_revision(),
                    "served": git_revision(args.src.resolve() if args.src else ROOT),
                    "src": str(args.src) if args.src else None,
                    "load_client": f"wrk -t1 -c{CONNECTIONS}, {BODIES} bodies in rotation"}
    cpu_before = machine_cpu()
    servers: list[Server] = []
    with tempfile.TemporaryDirectory(prefix="crowdpath-hot-bench-") as tmp:
        try:
            measure(args, cfg, results, servers, Path(tmp))
        finally:
            for server in servers:
                server.stop()
            results["server_log_tails"] = {f"{s.label}:{s.port}": s.log_tail(10)
                                           for s in servers}
    results["machine_cpu_s"] = machine_cpu()[0] - cpu_before[0]
    results["load_average_after"] = list(os.getloadavg())
    results["seconds"] = time.perf_counter() - began
    summarise(results)
    table = write(results, args.out, "python bench/hot_bench.py " + " ".join(sys.argv[1:]))
    print()
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
