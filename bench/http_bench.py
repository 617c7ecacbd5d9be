"""HTTP benchmark of the crowdpath service: latency of plans and matrices, warm-plan
throughput under loopback load for 1 and 2 uvicorn workers, and peak RSS of the servers.

Run from the repository root::

    .venv/bin/python bench/http_bench.py            # full run, about 5 minutes
    .venv/bin/python bench/http_bench.py --quick    # fewer requests, shorter loads, < 2 minutes

It starts its own servers (``crowdpath serve --host 127.0.0.1 --port P --workers N``, each in
its own process group, with a temporary ``CROWDPATH_DATA_DIR``) on free loopback ports,
uploads a 10 m x 10 m field on a 200 x 200 grid (a density blob, a vortex-like velocity,
three obstacles), builds a 20k-sample roadmap explicitly (POST .../roadmaps, then polls the
status href) and measures:

* warm plans: sequential POST .../plan, random free starts, goals whose trees are cached;
* cold plans: a new goal every request (two Dijkstras: the social and the naive tree);
* a 20 x 20 matrix: cold (20 new goals) and warm (the same request repeated);
* a concurrency probe: several threads mixing cold plans, warm plans and small cold matrices
  for a few seconds; does the server survive (no worker dies, no 5xx)?
* throughput of warm plans under a bounded load (fixed goals, 64 precomputed bodies with
  different starts, rotated), for 1 and for 2 uvicorn workers, each load repeated on new
  connections. Every worker is warmed first and checked warm through /metrics: each worker
  answers from its own caches and is told apart by its metrics' creation time. With 2
  workers there is also a staggered load (two client groups, the second connecting a second
  later), since which worker accepts a connection decides where its requests run;
* the CPU seconds of each worker, of the client and of everything else during each load;
* peak RSS (VmHWM) of each server process and its worker children, and the peak of their
  summed RSS sampled every 0.25 s.

``--uvicorn-site DIR`` adds DIAGNOSTIC loads with DIR on the servers' PYTHONPATH (e.g. a
``pip install --target DIR httptools uvloop``, which uvicorn then picks up): what the
service would do with ``uvicorn[standard]``. Those rows are marked; they are not the
service as installed.

Latencies are client-side wall times (perf_counter around each request, the connection
reused). The load generator is ``wrk`` with a Lua script if it is installed, else an asyncio
httpx client; which one ran is recorded. Only 127.0.0.1 is contacted and every loop is
bounded in count and time. The servers are always killed (process groups) at the end, also
on errors, SIGTERM and Ctrl-C.

Writes ``bench/results/http.json`` and ``bench/results/http.md`` (also printed).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import hashlib
import http.client
import json
import math
import os
import platform
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlsplit
from typing import Any

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from procfs import children_of, cmdline, cpu_seconds, free_port, proc_status  # noqa: E402
import shapely
import shapely.geometry

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
HOST = "127.0.0.1"

BOUNDS = (0.0, 0.0, 10.0, 10.0)
GRID = 200
SAMPLES = 20_000
OBSTACLES = [
    shapely.geometry.box(2.0, 6.0, 4.0, 7.0),  # a table
    shapely.geometry.box(6.2, 1.5, 7.0, 4.5),  # a counter
    shapely.Polygon([(5.0, 7.5), (6.5, 8.0), (6.0, 9.0), (4.8, 8.8)]),  # a kiosk
]
ROADMAP = {"samples": SAMPLES}
LOAD_GOALS = 4
LOAD_BODIES = 64

TARGETS = {
    "warm_plan_p50_ms": 5.0,
    "matrix_cold_s": 1.0,
    "matrix_warm_ms": 50.0,
    "throughput_rps": 500.0,
}


# -- the field --------------------------------------------------------------------------------

def field_body() -> dict[str, Any]:
    """A 10 m x 10 m field on a 200 x 200 node grid: a standing blob of people right of the
    centre, a crowd circling the centre (a Rankine-like vortex, 1 m/s at r = 3 m), variance
    growing with density, and three obstacles."""
    xmin, ymin, xmax, ymax = BOUNDS
    X, Y = np.meshgrid(np.linspace(xmin, xmax, GRID), np.linspace(ymin, ymax, GRID))
    dx, dy = X - 5.0, Y - 5.0
    r = np.hypot(dx, dy)
    density = 0.3 + 2.5 * np.exp(-((X - 6.0) ** 2 + (Y - 5.5) ** 2) / (2 * 1.2**2))
    speed = np.where(r < 3.0, r / 3.0, np.exp(-(r - 3.0) / 3.0))
    safe = np.where(r > 0, r, 1.0)
    ux, uy = -dy / safe * speed, dx / safe * speed
    variance = 0.05 + 0.1 * density

    def grid(a: np.ndarray) -> list:
        return np.round(a, 5).tolist()  # keeps the body near 1.3 MB

    return {
        "name": "http bench: blob + vortex",
        "bounds": list(BOUNDS),
        "density": grid(density),
        "velocity_x": grid(ux),
        "velocity_y": grid(uy),
        "variance": grid(variance),
        "obstacles": [shapely.geometry.mapping(o) for o in OBSTACLES],
    }


_BLOCKED = shapely.union_all(OBSTACLES).buffer(0.15)
shapely.prepare(_BLOCKED)  # used by the main thread only


def free_points(rng: np.random.Generator, count: int) -> list[list[float]]:
    """Random points in the field, 0.15 m clear of the obstacles and 0.3 m of the border."""
    out: list[list[float]] = []
    while len(out) < count:
        p = rng.uniform(0.3, 9.7, size=(4 * count, 2))
        ok = ~shapely.contains_xy(_BLOCKED, p[:, 0], p[:, 1])
        out.extend(np.round(p[ok], 4).tolist())
    return out[:count]


def plan_body(start, goal) -> dict[str, Any]:
    return {"start": start, "goal": goal, "roadmap": ROADMAP}


# -- statistics -------------------------------------------------------------------------------

def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, float), q)) if values else math.nan


def summary_ms(seconds: list[float]) -> dict[str, float]:
    ms = [1e3 * s for s in seconds]
    return {"n": len(ms), "p50_ms": pct(ms, 50), "p90_ms": pct(ms, 90), "p99_ms": pct(ms, 99),
            "min_ms": min(ms, default=math.nan), "max_ms": max(ms, default=math.nan),
            "mean_ms": float(np.mean(ms)) if ms else math.nan}


# -- processes --------------------------------------------------------------------------------

def machine_cpu() -> tuple[float, float]:
    """(busy, steal) CPU seconds of the whole machine so far, from /proc/stat."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    user, nice, system, _idle, _iowait, irq, softirq, steal = (v + [0] * 8)[:8]
    tick = os.sysconf("SC_CLK_TCK")
    return (user + nice + system + irq + softirq + steal) / tick, steal / tick


def segfault_lines() -> list[str]:
    """Kernel log lines about segfaults (empty if dmesg is not readable)."""
    try:
        out = subprocess.run(["dmesg"], capture_output=True, text=True, timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    return [line.strip() for line in out.splitlines() if "segfault" in line]


def source_revision() -> dict[str, Any]:
    """The git revision measured, whether core/ or service/ differ from it, and a digest of
    their sources (the service changes while people work on it)."""
    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                                  timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    digest = hashlib.sha256()
    for path in sorted([*ROOT.glob("core/**/*.py"), *ROOT.glob("service/**/*.py")]):
        digest.update(path.relative_to(ROOT).as_posix().encode())
        digest.update(path.read_bytes())
    return {"commit": git("rev-parse", "HEAD"), "subject": git("log", "-1", "--format=%s"),
            "dirty": bool(git("status", "--porcelain", "--", "core", "service")),
            "sources_sha256": digest.hexdigest()[:16]}


class ServerDied(RuntimeError):
    pass


class Server:
    """``crowdpath serve`` in its own process group, with RSS sampled in the background."""

    def __init__(self, workers: int, data_dir: Path, log_dir: Path,
                 pythonpath: str | None = None) -> None:
        self.workers = workers
        self.data_dir = data_dir
        self.pythonpath = pythonpath  # diagnostic: extra site dir (e.g. httptools + uvloop)
        self.port = free_port()
        self.base = f"http://{HOST}:{self.port}"
        self.label = f"{workers}w" + ("+uvicorn-site" if pythonpath else "")
        self.log_path = log_dir / f"server-{self.label}-{self.port}.log"
        self.proc: subprocess.Popen | None = None
        self.hwm_kb: dict[int, int] = {}
        self.names: dict[int, str] = {}
        self.peak_total_rss_kb = 0
        self.seen_workers: set[int] = set()
        self.main_died = False
        self._dmesg_before: set[str] = set()
        self._stop = threading.Event()
        self._stopped = False
        self._log = None

    def start(self, timeout: float = 60.0) -> None:
        exe = Path(sys.executable).with_name("crowdpath")
        cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "service.cli"]
        cmd += ["serve", "--host", HOST, "--port", str(self.port), "--workers",
                str(self.workers), "--log-level", "info"]  # info: uvicorn logs worker deaths
        env = dict(os.environ, CROWDPATH_DATA_DIR=str(self.data_dir))
        if self.pythonpath:
            env["PYTHONPATH"] = os.pathsep.join(
                p for p in (self.pythonpath, env.get("PYTHONPATH")) if p)
        self._dmesg_before = set(segfault_lines())
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        threading.Thread(target=self._sample, daemon=True).start()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n"
                                   + "\n".join(self.log_tail(30)))
            try:
                if httpx.get(self.base + "/healthz", timeout=1.0).status_code == 200:
                    if self.workers == 1 or len(self.worker_pids()) >= self.workers:
                        return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"server on port {self.port} did not become healthy in {timeout}s")

    def pids(self) -> list[int]:
        return [] if self.proc is None else [self.proc.pid, *children_of(self.proc.pid)]

    def worker_pids(self) -> list[int]:
        """Processes that serve requests: uvicorn's spawned worker children, or the main
        process when there is one worker."""
        if self.proc is None:
            return []
        if self.workers == 1:
            return [self.proc.pid]
        return [p for p in children_of(self.proc.pid)
                if "multiprocessing" in cmdline(p) and "resource_tracker" not in cmdline(p)]

    def _sample(self) -> None:
        while not self._stop.is_set():
            self.read_memory()
            self._stop.wait(0.25)

    def read_memory(self) -> None:
        total = 0
        if self.workers > 1:
            self.seen_workers.update(self.worker_pids())
        for pid in self.pids():
            st = proc_status(pid)
            if "VmHWM" in st:
                self.hwm_kb[pid] = max(self.hwm_kb.get(pid, 0), st["VmHWM"])
                name = cmdline(pid)  # re-read: a spawned child execs after its fork
                if name:
                    self.names[pid] = name[:160]
            total += st.get("VmRSS", 0)
        self.peak_total_rss_kb = max(self.peak_total_rss_kb, total)

    def _role(self, pid: int) -> str:
        name = self.names.get(pid, "")
        if self.proc is not None and pid == self.proc.pid:
            return "main" if self.workers == 1 else "supervisor"
        if "resource_tracker" in name:
            return "resource_tracker"
        return "worker" if "multiprocessing" in name else "child"

    def memory(self) -> dict[str, Any]:
        self.read_memory()
        procs = [{"pid": pid, "role": self._role(pid), "vm_hwm_mib": kb / 1024}
                 for pid, kb in sorted(self.hwm_kb.items())]
        return {"processes": procs,
                "sum_vm_hwm_mib": sum(p["vm_hwm_mib"] for p in procs),
                "max_vm_hwm_mib": max((p["vm_hwm_mib"] for p in procs), default=math.nan),
                "peak_sampled_total_rss_mib": self.peak_total_rss_kb / 1024,
                "worker_processes_seen": len(self.seen_workers) if self.workers > 1 else 1}

    def alive(self) -> bool:
        """Whether the main process still runs (records it if it died on its own)."""
        if self.proc is None or self.proc.poll() is not None:
            self.main_died = True
            return False
        return True

    def crashes(self) -> dict[str, Any]:
        """Deaths so far: the main process's, uvicorn's "Child process [pid] died" lines, and
        kernel segfault lines that appeared since the start (the kernel names the crashing
        thread, so they are matched by time, not pid)."""
        text = "\n".join(self.log_tail(100_000))
        return {"main_died": self.main_died,
                "main_returncode": None if self.proc is None else self.proc.returncode,
                "workers_died": len(re.findall(r"Child process \[\d+\] died", text)),
                "kernel_segfaults": [line for line in segfault_lines()
                                     if line not in self._dmesg_before],
                "tracebacks": text.count("Traceback (most recent call last)")}

    def log_tail(self, lines: int = 40) -> list[str]:
        try:
            return self.log_path.read_text(errors="replace").splitlines()[-lines:]
        except OSError:
            return []

    def stop(self) -> None:
        self._stop.set()
        if self.proc is None or self._stopped:
            return
        self._stopped = True
        self.alive()
        for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
            if self.proc.poll() is not None:
                break
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        try:  # workers orphaned by a dead supervisor are still in the group
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        if self._log is not None:
            self._log.close()


# -- sequential requests ----------------------------------------------------------------------

class LeanClient:
    """One kept-alive connection through the standard library's http.client, the body sent
    as ready bytes: what the server takes plus the socket, without httpx's own work (which,
    measured interleaved on this machine, adds 5-7 ms to reading a 750 kB answer)."""

    def __init__(self, base: str) -> None:
        parsed = urlsplit(base)
        self.conn = http.client.HTTPConnection(parsed.hostname, parsed.port, timeout=300)

    def post(self, path: str, payload: bytes) -> tuple[float, int, bytes]:
        began = time.perf_counter()
        self.conn.request("POST", path, body=payload,
                          headers={"content-type": "application/json"})
        r = self.conn.getresponse()
        data = r.read()
        return time.perf_counter() - began, r.status, data

    def close(self) -> None:
        self.conn.close()


def timed_post(client: httpx.Client, path: str, body: Any) -> tuple[float, httpx.Response]:
    began = time.perf_counter()
    r = client.post(path, json=body)
    return time.perf_counter() - began, r


def check(r: httpx.Response, what: str) -> dict[str, Any]:
    if r.status_code >= 300:
        raise RuntimeError(f"{what}: HTTP {r.status_code}: {r.text[:500]}")
    return r.json()


def plan_path(field_id: str) -> str:
    return f"/v1/fields/{field_id}/plan"


def upload_and_build(base: str, body_bytes: bytes, poll_timeout: float) -> dict[str, Any]:
    """Upload the field, POST the roadmap build, poll its status href until ready."""
    out: dict[str, Any] = {"upload_bytes": len(body_bytes)}
    with httpx.Client(base_url=base, timeout=120.0) as c:
        began = time.perf_counter()
        r = c.post("/v1/fields", content=body_bytes, headers={"content-type": "application/json"})
        out["upload_s"] = time.perf_counter() - began
        out["upload_status"] = r.status_code
        field = check(r, "upload")
        out["field_id"] = field["id"]
        began = time.perf_counter()
        r = c.post(f"/v1/fields/{field['id']}/roadmaps", json=ROADMAP)
        out["build_post_status"] = r.status_code
        job = check(r, "roadmap build")
        polls = 0
        deadline = time.monotonic() + poll_timeout
        while job["status"] in ("queued", "building"):
            if time.monotonic() > deadline:
                raise RuntimeError(f"roadmap not ready after {poll_timeout}s: {job}")
            time.sleep(0.1)
            job = check(c.get(job["href"]), "roadmap status")
            polls += 1
        if job["status"] != "ready":
            raise RuntimeError(f"roadmap build failed: {job}")
        out.update(ready_s=time.perf_counter() - began, polls=polls,
                   server_build_s=job["build_seconds"], vertices=job["vertices"],
                   edges=job["edges"])
    return out


def measure_latencies(base: str, field_id: str, rng: np.random.Generator, quick: bool,
                      results: dict[str, Any]) -> list[list[float]]:
    """Warm and cold plans and matrices, sequentially over one kept-alive connection.
    Returns the fixed goals (their trees cached) used for the loads."""
    path = plan_path(field_id)
    mpath = f"/v1/fields/{field_id}/matrix"
    goals = free_points(rng, LOAD_GOALS)
    with httpx.Client(base_url=base, timeout=120.0) as c:
        # The first plan right after "ready": does it still wait for something?
        t, r = timed_post(c, path, plan_body(free_points(rng, 1)[0], goals[0]))
        first = check(r, "first plan")
        results["first_plan_after_ready_ms"] = 1e3 * t
        results["plan_response_bytes"] = len(r.content)
        results["roadmap"] = first.get("roadmap")
        for g in goals[1:]:  # grow the trees of the other fixed goals
            check(c.post(path, json=plan_body(free_points(rng, 1)[0], g)), "warm-up plan")

        n_warm = 150 if quick else 600
        starts = free_points(rng, n_warm + 20)
        for i in range(20):  # connection and code paths warm
            check(c.post(path, json=plan_body(starts[n_warm + i], goals[i % LOAD_GOALS])),
                  "warm plan")
        times, errors = [], 0
        for i, s in enumerate(starts[:n_warm]):
            t, r = timed_post(c, path, plan_body(s, goals[i % LOAD_GOALS]))
            if r.status_code == 200:
                times.append(t)
            else:
                errors += 1
        results["warm_plan"] = {**summary_ms(times), "errors": errors}
        w = results["warm_plan"]
        print(f"  warm plan    p50 {w['p50_ms']:.2f} ms, p99 {w['p99_ms']:.2f} ms "
              f"({w['n']} ok, {errors} errors)", flush=True)

        n_cold = 8 if quick else 24
        times, errors = [], 0
        for s, g in zip(free_points(rng, n_cold), free_points(rng, n_cold)):
            t, r = timed_post(c, path, plan_body(s, g))
            if r.status_code == 200:
                times.append(t)
            else:
                errors += 1
        results["cold_plan"] = {**summary_ms(times), "errors": errors}
        w = results["cold_plan"]
        print(f"  cold plan    p50 {w['p50_ms']:.1f} ms, p99 {w['p99_ms']:.1f} ms "
              f"({w['n']} ok, {errors} errors)", flush=True)

        cold, trees = [], []
        for _ in range(2 if quick else 4):
            body = {"starts": free_points(rng, 20), "goals": free_points(rng, 20),
                    "roadmap": ROADMAP}
            t, r = timed_post(c, mpath, body)
            cold.append(t)
            trees.append(check(r, "matrix")["trees_grown"])
        warm = []
        for _ in range(10 if quick else 30):
            t, r = timed_post(c, mpath, body)
            m = check(r, "warm matrix")
            if m["trees_grown"] != 0:
                raise RuntimeError(f"a repeated matrix grew {m['trees_grown']} trees")
            warm.append(t)
        results["matrix_cold"] = {**summary_ms(cold), "trees_grown": trees}
        results["matrix_warm"] = {**summary_ms(warm), "null_cells": sum(
            v is None for row in m["invasiveness"] for v in row)}
        print(f"  matrix 20x20 cold p50 {results['matrix_cold']['p50_ms']:.0f} ms "
              f"(trees grown {trees}), warm p50 {results['matrix_warm']['p50_ms']:.1f} ms",
              flush=True)
    return goals


def concurrency_probe(server: Server, field_id: str, goals: list[list[float]],
                      rng: np.random.Generator, seconds: float, threads: int) -> dict[str, Any]:
    """``threads`` clients at once, each cycling cold plan (new goal), two warm plans, and a
    5 x 5 matrix with new goals, for ``seconds`` (at most 400 requests per thread): requests
    on the thread pool and on the event loop together. Does the server survive?"""
    path, mpath = plan_path(field_id), f"/v1/fields/{field_id}/matrix"
    plans = [(free_points(rng, 400), free_points(rng, 400)) for _ in range(threads)]
    statuses: collections.Counter = collections.Counter()
    failures: collections.Counter = collections.Counter()
    lock = threading.Lock()
    deadline = time.monotonic() + seconds

    def client(k: int) -> None:
        starts, new_goals = plans[k]
        with httpx.Client(base_url=server.base, timeout=60.0) as c:
            for i in range(400):
                if time.monotonic() > deadline:
                    return
                try:
                    if i % 4 == 0:
                        r = c.post(path, json=plan_body(starts[i], new_goals[i]))
                    elif i % 4 == 3:
                        r = c.post(mpath, json={"starts": starts[i - 3:i + 2],
                                                "goals": new_goals[i - 3:i + 2],
                                                "roadmap": ROADMAP})
                    else:
                        r = c.post(path, json=plan_body(starts[i], goals[i % len(goals)]))
                    with lock:
                        statuses[r.status_code] += 1
                except httpx.HTTPError as exc:
                    with lock:
                        failures[type(exc).__name__] += 1

    pool = [threading.Thread(target=client, args=(k,), daemon=True) for k in range(threads)]
    for t in pool:
        t.start()
    for t in pool:
        t.join(seconds + 90)
    time.sleep(1.0)
    alive = server.alive()
    crashes = server.crashes()
    survived = (alive and not crashes["workers_died"] and not failures
                and not any(code >= 500 for code in statuses))
    return {"threads": threads, "seconds": seconds, "statuses": dict(statuses),
            "transport_errors": dict(failures), "survived": survived, "crashes": crashes}


# -- load -------------------------------------------------------------------------------------

WRK_LUA = r"""
-- POST precomputed plan bodies (one JSON per line of args[1]) in rotation to path args[2];
-- print a JSON summary.
local bodies = {}
local index = 0

function init(args)
  local f = assert(io.open(args[1], "r"))
  for line in f:lines() do
    if #line > 0 then
      bodies[#bodies + 1] = wrk.format("POST", args[2],
        {["Content-Type"] = "application/json"}, line)
    end
  end
  f:close()
  index = math.random(#bodies)
end

function request()
  index = index % #bodies + 1
  return bodies[index]
end

function done(summary, latency, requests)
  local e = summary.errors
  io.write(string.format(
    'WRKJSON {"requests": %d, "duration_us": %d, "bytes": %d, "connect": %d, "read": %d, ' ..
    '"write": %d, "status": %d, "timeout": %d, "p50_us": %d, "p90_us": %d, "p99_us": %d, ' ..
    '"max_us": %d, "mean_us": %f}\n',
    summary.requests, summary.duration, summary.bytes, e.connect, e.read, e.write, e.status,
    e.timeout, latency:percentile(50), latency:percentile(90), latency:percentile(99),
    latency.max, latency.mean))
end
"""


def start_wrk(base: str, path: str, bodies: list[dict], connections: int, seconds: float,
              workdir: Path) -> subprocess.Popen:
    script = workdir / "plan.lua"
    script.write_text(WRK_LUA)
    lines = workdir / "bodies.jsonl"
    lines.write_text("".join(json.dumps(b, separators=(",", ":")) + "\n" for b in bodies))
    cmd = ["wrk", "-t1", "-c", str(connections), "-d", f"{int(round(seconds))}s", "--timeout",
           "10s", "-s", str(script), base + path, "--", str(lines), path]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish_wrk(proc: subprocess.Popen, connections: int, timeout: float) -> dict[str, Any]:
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise RuntimeError("wrk did not finish in time") from None
    match = re.search(r"WRKJSON (\{.*\})", stdout)
    if proc.returncode != 0 or match is None:
        raise RuntimeError(f"wrk failed ({proc.returncode}): {stdout}\n{stderr}")
    w = json.loads(match.group(1))
    secs = w["duration_us"] / 1e6
    detail = {k: w[k] for k in ("connect", "read", "write", "status", "timeout")}
    return {"connections": connections, "seconds": secs, "requests": w["requests"],
            "ok_rps": (w["requests"] - w["status"]) / secs, "p50_ms": w["p50_us"] / 1e3,
            "p90_ms": w["p90_us"] / 1e3, "p99_ms": w["p99_us"] / 1e3,
            "max_ms": w["max_us"] / 1e3, "errors": sum(detail.values()), "error_detail": detail}


def run_httpx(base: str, path: str, bodies: list[dict], connections: int,
              seconds: float) -> dict[str, Any]:
    """Closed-loop load: ``connections`` tasks on one pooled AsyncClient for ``seconds``."""
    payloads = [json.dumps(b).encode() for b in bodies]

    async def main() -> dict[str, Any]:
        limits = httpx.Limits(max_connections=connections,
                              max_keepalive_connections=connections)
        latencies: list[float] = []
        errors = collections.Counter()
        async with httpx.AsyncClient(base_url=base, limits=limits, timeout=10.0,
                                     headers={"content-type": "application/json"}) as c:
            began = time.perf_counter()
            deadline = began + seconds

            async def worker(k: int) -> None:
                i = k
                while time.perf_counter() < deadline:
                    t = time.perf_counter()
                    try:
                        r = await c.post(path, content=payloads[i % len(payloads)])
                        if r.status_code == 200:
                            latencies.append(time.perf_counter() - t)
                        else:
                            errors["status"] += 1
                    except httpx.HTTPError as exc:
                        errors[type(exc).__name__] += 1
                    i += connections

            await asyncio.gather(*(worker(k) for k in range(connections)))
            elapsed = time.perf_counter() - began
        s = summary_ms(latencies)
        return {"connections": connections, "seconds": elapsed,
                "requests": len(latencies) + errors["status"],
                "ok_rps": len(latencies) / elapsed, "p50_ms": s["p50_ms"],
                "p90_ms": s["p90_ms"], "p99_ms": s["p99_ms"], "max_ms": s["max_ms"],
                "errors": sum(errors.values()), "error_detail": dict(errors)}

    return asyncio.run(main())


def with_cpu(server: Server, client: str, run: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """Run a load and account for the CPU seconds of each worker, of the client and of
    everything else on the machine meanwhile."""
    workers = server.worker_pids()
    cpu0 = {p: cpu_seconds(p) for p in workers}
    who = resource.RUSAGE_CHILDREN if client == "wrk" else resource.RUSAGE_SELF
    use0 = resource.getrusage(who)
    busy0, steal0 = machine_cpu()
    wall0 = time.perf_counter()
    out = run()
    wall = time.perf_counter() - wall0
    busy1, steal1 = machine_cpu()
    use1 = resource.getrusage(who)
    cpu = [cpu_seconds(p) - cpu0[p] for p in workers]  # nan: the worker died meanwhile
    client_cpu = (use1.ru_utime - use0.ru_utime) + (use1.ru_stime - use0.ru_stime)
    server_cpu = sum(v for v in cpu if math.isfinite(v))
    out["worker_cpu_s"] = [round(v, 2) for v in cpu]
    out["cpu_s"] = {"machine_busy": round(busy1 - busy0, 2), "steal": round(steal1 - steal0, 2),
                    "workers": round(server_cpu, 2), "client": round(client_cpu, 2),
                    "other": round(busy1 - busy0 - server_cpu - client_cpu, 2),
                    "available": round(wall * (os.cpu_count() or 1), 2)}
    return out


def run_load(client: str, server: Server, path: str, bodies: list[dict], connections: int,
             seconds: float, workdir: Path) -> dict[str, Any]:
    def run() -> dict[str, Any]:
        if client == "wrk":
            return finish_wrk(start_wrk(server.base, path, bodies, connections, seconds,
                                        workdir), connections, seconds + 60)
        return run_httpx(server.base, path, bodies, connections, seconds)
    return with_cpu(server, client, run)


def run_staggered(server: Server, path: str, bodies: list[dict], connections: int,
                  seconds: float, workdir: Path, stagger: float = 1.0) -> dict[str, Any]:
    """Two wrk client groups of connections/2 each, the second connecting ``stagger`` s
    after the first; their rates are summed (they overlap for seconds - stagger)."""
    half = max(1, connections // 2)

    def run() -> dict[str, Any]:
        first = start_wrk(server.base, path, bodies, half, seconds, workdir)
        time.sleep(stagger)
        sub = workdir / "second"
        sub.mkdir(exist_ok=True)
        second = start_wrk(server.base, path, bodies, half, seconds, sub)
        groups = [finish_wrk(first, half, seconds + 60), finish_wrk(second, half, seconds + 60)]
        return {"connections": 2 * half, "groups": groups,
                "seconds": max(g["seconds"] for g in groups),
                "requests": sum(g["requests"] for g in groups),
                "ok_rps": sum(g["ok_rps"] for g in groups),
                "p50_ms": max(g["p50_ms"] for g in groups),
                "p99_ms": max(g["p99_ms"] for g in groups),
                "errors": sum(g["errors"] for g in groups),
                "error_detail": [g["error_detail"] for g in groups]}
    return with_cpu(server, "wrk", run)


def metrics_text(base: str) -> str:
    """/metrics over a fresh connection, so that any worker may answer."""
    return httpx.get(base + "/metrics", timeout=10.0, headers={"connection": "close"}).text


def cache_entries(text: str, cache: str) -> float:
    m = re.search(r'^crowdpath_cache_entries\{cache="%s"\} ([0-9.e+]+)$' % cache, text, re.MULTILINE)
    return float(m.group(1)) if m else 0.0


def worker_id(text: str) -> str:
    """Which worker answered /metrics: the creation time of its unlabelled build-time
    histogram (made once per process at startup), else of the first ``_created`` series."""
    m = (re.search(r"^crowdpath_roadmap_build_seconds_created ([0-9.e+]+)$", text, re.MULTILINE)
         or re.search(r"^crowdpath_\w+_created(?:\{[^}]*\})? ([0-9.e+]+)$", text, re.MULTILINE))
    return m.group(1) if m else "?"


def server_cpu(server: Server) -> float:
    """CPU seconds of all the server's processes (main, workers, build workers) so far."""
    return sum(v for v in map(cpu_seconds, server.pids()) if math.isfinite(v))


def settle(server: Server, quiet_s: float = 0.5, cap_s: float = 60.0) -> float:
    """Wait until the server's processes use (almost) no CPU for ``quiet_s``: work done after
    an answer, such as persisting a roadmap, or at start-up, such as the build workers'
    imports and compiled kernels, must not overlap the next measurement. Returns the seconds
    waited beyond the first quiet interval."""
    began = time.perf_counter()
    last = server_cpu(server)
    while time.perf_counter() - began < cap_s:
        time.sleep(quiet_s)
        now = server_cpu(server)
        if now - last <= 0.04:
            return max(0.0, time.perf_counter() - began - quiet_s)
        last = now
    return math.inf


def warm_every_worker(server: Server, path: str, goals: list[list[float]],
                      rng: np.random.Generator, budget_s: float) -> dict[str, Any]:
    """Plans for each fixed goal, one at a time, each over a fresh connection so that any
    worker may take it, until /metrics (asked over fresh connections too) has answered from
    ``workers`` distinct workers and each holds the arc costs and the social and naive tree
    of every goal; then until the server goes quiet (:func:`settle`: its build workers
    load their imports and compiled kernels for about 2 s of CPU each after start-up, which
    measurements right after a warm-up would share the CPUs with)."""
    began = time.perf_counter()
    rounds = errors = 0
    last_error = ""
    deadline = time.monotonic() + budget_s
    ids: dict[str, bool] = {}
    while time.monotonic() < deadline:
        rounds += 1
        for goal in goals * max(2, 2 * server.workers):
            try:
                r = httpx.post(server.base + path, json=plan_body(free_points(rng, 1)[0], goal),
                               timeout=120.0, headers={"connection": "close"})
                if r.status_code != 200:
                    errors += 1
                    last_error = f"HTTP {r.status_code}: {r.text[:300]}"
            except httpx.HTTPError as exc:
                errors += 1
                last_error = repr(exc)
            if not server.alive():
                raise ServerDied(f"server {server.label} died during the warm-up")
        ids = {}
        for _ in range(20 * server.workers):
            try:
                text = metrics_text(server.base)
            except httpx.HTTPError as exc:
                errors += 1
                last_error = repr(exc)
                continue
            ids[worker_id(text)] = (cache_entries(text, "arcs") >= 1
                                    and cache_entries(text, "trees") >= 2 * len(goals))
            if len(ids) >= server.workers and all(ids.values()):
                seconds = time.perf_counter() - began
                return {"rounds": rounds, "seconds": seconds, "workers_seen": len(ids),
                        "errors": errors, "settled_s": settle(server)}
    raise RuntimeError(f"workers not warm after {budget_s:g} s (warm by metrics id: {ids}; "
                       f"{errors} errors, last: {last_error})")


def client_ceiling(client: str, base: str, seconds: float) -> dict[str, Any]:
    """The same client on GET /healthz (no work): what the client plus uvicorn's HTTP layer
    manage on this machine, to show that the client is not what limits the plan loads."""
    if client == "wrk":
        out = subprocess.run(["wrk", "-t1", "-c16", f"-d{int(seconds)}s", base + "/healthz"],
                             capture_output=True, text=True, timeout=seconds + 30)
        m = re.search(r"Requests/sec:\s+([0-9.]+)", out.stdout)
        return {"client": "wrk -t1 -c16", "healthz_rps": float(m.group(1)) if m else math.nan}

    async def main() -> float:
        n = 0
        async with httpx.AsyncClient(base_url=base, limits=httpx.Limits(
                max_connections=16, max_keepalive_connections=16)) as c:
            began = time.perf_counter()
            deadline = began + seconds

            async def worker() -> None:
                nonlocal n
                while time.perf_counter() < deadline:
                    await c.get("/healthz")
                    n += 1
            await asyncio.gather(*(worker() for _ in range(16)))
            return n / (time.perf_counter() - began)
    return {"client": "httpx.AsyncClient x16", "healthz_rps": asyncio.run(main())}


# -- phases -----------------------------------------------------------------------------------

def load_phase(workers: int, pythonpath: str | None, ctx: dict[str, Any],
               results: dict[str, Any], servers: list[Server]) -> None:
    """A server on the stored field and roadmap: warm every worker, then load it
    ``repeats`` times (new connections each time), plus a staggered load with 2 workers."""
    s = Server(workers, ctx["data_dir"], ctx["scratch"], pythonpath)
    servers.append(s)
    print(f"server {s.label} (same store)", flush=True)
    s.start()
    path = plan_path(ctx["field_id"])
    t0 = time.perf_counter()
    with httpx.Client(base_url=s.base, timeout=120.0) as c:  # 200: already stored
        status = c.post(f"/v1/fields/{ctx['field_id']}/roadmaps", json=ROADMAP).status_code
    warm = warm_every_worker(s, path, ctx["goals"], ctx["rng"], 90.0 if ctx["quick"] else 180.0)
    print(f"  every worker warm after {time.perf_counter() - t0:.1f} s", flush=True)
    runs = []
    for k in range(ctx["repeats"]):
        runs.append(run_load(ctx["client"], s, path, ctx["bodies"], ctx["connections"],
                             ctx["seconds"], ctx["scratch"]))
        print(f"    run {k + 1}/{ctx['repeats']}: {runs[-1]['ok_rps']:.0f} req/s, worker CPU "
              f"{runs[-1]['worker_cpu_s']} s", flush=True)
    time.sleep(1.0)  # let the supervisor notice a dead worker
    s.alive()
    load = {"workers": workers, "diagnostic": bool(pythonpath), "server": s.label,
            "kind": "steady", "connections": ctx["connections"], "runs": runs,
            "seconds": sum(r["seconds"] for r in runs),
            "requests": sum(r["requests"] for r in runs),
            "errors": sum(r["errors"] for r in runs),
            "ok_rps": float(np.median([r["ok_rps"] for r in runs])),
            "p50_ms": float(np.median([r["p50_ms"] for r in runs])),
            "p99_ms": float(np.median([r["p99_ms"] for r in runs])),
            "warmup": warm, "roadmap_post_status": status, "crashes": s.crashes()}
    results["throughput"].append(load)
    print(f"  load {s.label}: median {load['ok_rps']:.0f} req/s, p50 {load['p50_ms']:.1f} ms, "
          f"p99 {load['p99_ms']:.1f} ms, errors {load['errors']}; workers died "
          f"{load['crashes']['workers_died']}", flush=True)
    if workers > 1 and ctx["client"] == "wrk":
        st = run_staggered(s, path, ctx["bodies"], ctx["connections"], ctx["seconds"],
                           ctx["scratch"])
        time.sleep(1.0)
        s.alive()
        results["throughput"].append({
            "workers": workers, "diagnostic": bool(pythonpath), "server": s.label,
            "kind": "staggered", "connections": st["connections"], "runs": [st],
            "seconds": st["seconds"], "requests": st["requests"], "errors": st["errors"],
            "ok_rps": st["ok_rps"], "p50_ms": st["p50_ms"], "p99_ms": st["p99_ms"],
            "warmup": warm, "roadmap_post_status": status, "crashes": s.crashes()})
        print(f"  staggered {s.label}: {st['ok_rps']:.0f} req/s, worker CPU "
              f"{st['worker_cpu_s']} s", flush=True)
    results["memory"].append({"server": s.label, "workers": workers,
                              "diagnostic": bool(pythonpath), "phase": "warm-up + loads",
                              **s.memory()})
    s.stop()


# -- report -----------------------------------------------------------------------------------

def met(value: float, target: float, lower_is_better: bool = True) -> str:
    if value is None or not math.isfinite(value):
        return "n/a"
    return "met" if (value <= target if lower_is_better else value >= target) else "NOT met"


def render(results: dict[str, Any]) -> str:
    wp, cp = results["warm_plan"], results["cold_plan"]
    mc, mw = results["matrix_cold"], results["matrix_warm"]
    b = results["build"]
    rows = [
        ("Warm plan latency (sequential, cached goal trees, random free starts)",
         f"p50 {wp['p50_ms']:.2f} ms, p90 {wp['p90_ms']:.2f} ms, p99 {wp['p99_ms']:.2f} ms "
         f"(n={wp['n']}, errors {wp['errors']})",
         f"p50 <= {TARGETS['warm_plan_p50_ms']:g} ms", met(wp["p50_ms"], TARGETS["warm_plan_p50_ms"])),
        ("Cold plan latency (new goal each time: social + naive Dijkstra)",
         f"p50 {cp['p50_ms']:.1f} ms, p99 {cp['p99_ms']:.1f} ms (n={cp['n']}, "
         f"errors {cp['errors']})", "-", "-"),
        ("Matrix 20 x 20, cold (20 new goals)",
         f"p50 {mc['p50_ms']:.0f} ms, max {mc['max_ms']:.0f} ms (n={mc['n']})",
         f"<= {TARGETS['matrix_cold_s']:g} s", met(mc["max_ms"] / 1e3, TARGETS["matrix_cold_s"])),
        ("Matrix 20 x 20, warm (same request repeated)",
         f"p50 {mw['p50_ms']:.1f} ms, p99 {mw['p99_ms']:.1f} ms (n={mw['n']})",
         f"<= {TARGETS['matrix_warm_ms']:g} ms", met(mw["p50_ms"], TARGETS["matrix_warm_ms"])),
    ]
    for load in results["throughput"]:
        c = load["crashes"]
        crashed = c["main_died"] or c["workers_died"]
        what = (f"{load['connections']} conns, median of {len(load['runs'])} runs"
                if load["kind"] == "steady" else
                f"2 x {load['connections'] // 2} conns, 2nd group 1 s later")
        tag = " [diagnostic: uvicorn-site]" if load["diagnostic"] else ""
        runs = ", ".join(f"{r['ok_rps']:.0f}" for r in load["runs"])
        result = (f"{load['ok_rps']:.0f} req/s (runs: {runs}), p50 {load['p50_ms']:.1f} ms, "
                  f"p99 {load['p99_ms']:.1f} ms, errors {load['errors']} "
                  f"({load['requests']} responses in {load['seconds']:.0f} s)")
        if crashed:
            result += (f"; CRASHED: main died {c['main_died']}, workers died "
                       f"{c['workers_died']}")
        rows.append((f"Warm plan throughput, {load['workers']} worker(s), {what}{tag}", result,
                     f">= {TARGETS['throughput_rps']:g} req/s" if not load["diagnostic"]
                     else "(info)",
                     met(load["ok_rps"], TARGETS["throughput_rps"], lower_is_better=False)
                     + (", crashed" if crashed else "")))
    probe = results.get("concurrency_probe")
    if probe:
        rows.append((f"Concurrency probe ({probe['threads']} threads x {probe['seconds']:g} s: "
                     "cold plans, warm plans, 5 x 5 cold matrices)",
                     f"statuses {probe['statuses']}, transport errors "
                     f"{probe['transport_errors'] or 0}, workers died "
                     f"{probe['crashes']['workers_died']}, main died "
                     f"{probe['crashes']['main_died']}", "no crash, no 5xx",
                     "met" if probe["survived"] else "NOT met"))
    for mem in results["memory"]:
        procs = ", ".join(f"{p['role']} {p['vm_hwm_mib']:.0f}" for p in mem["processes"])
        tag = " [diagnostic]" if mem["diagnostic"] else ""
        rows.append((f"Peak RSS, {mem['server']} server ({mem['phase']}){tag}",
                     f"sum of VmHWM {mem['sum_vm_hwm_mib']:.0f} MiB ({procs} MiB); peak of "
                     f"summed RSS {mem['peak_sampled_total_rss_mib']:.0f} MiB", "-", "-"))
    rows.append(("Roadmap build (POST roadmaps -> status ready)",
                 f"{b['ready_s']:.1f} s client-side ({b['server_build_s']:.1f} s build), "
                 f"{b['vertices']} vertices, {b['edges']} edges; first plan after ready "
                 f"{results['first_plan_after_ready_ms']:.0f} ms", "-", "-"))
    for err in results.get("phase_errors", []):
        rows.append((f"Load phase {err['server']}", f"FAILED: {err['error'][:300]}", "-",
                     "failed"))
    lines = ["| Measure | Result | Target | Status |", "|---|---|---|---|"]
    lines += [f"| {a} | {r} | {t} | {s} |" for a, r, t, s in rows]
    cc = results["client_ceiling"]
    rev = results["source"]
    notes = [
        "",
        f"Load client: {results['load_client_detail']}. Same client on GET /healthz (1 "
        f"worker, no work): {cc['healthz_rps']:.0f} req/s. Machine: "
        f"{results['machine']['cpus']} CPUs, {results['machine']['platform']}; client, servers "
        "and anything else running share them. Mode: " + results["mode"] + ".",
        f"Measured: commit {rev['commit'][:10]} ({rev['subject']}), core/service "
        f"{'modified' if rev['dirty'] else 'clean'}, sources sha256 {rev['sources_sha256']}.",
        f"Field: 10 m x 10 m, {GRID} x {GRID} nodes, {len(OBSTACLES)} obstacles; roadmap "
        f"{SAMPLES} samples (halton, radius); upload {b['upload_bytes'] / 1e6:.1f} MB JSON in "
        f"{b['upload_s']:.2f} s; plan response {results['plan_response_bytes'] / 1e3:.1f} kB.",
        "CPU seconds during each load (per worker process; client; everything else on the "
        "machine; available = wall x CPUs):",
    ]
    for load in results["throughput"]:
        for r in load["runs"]:
            cpu = r["cpu_s"]
            notes.append(f"- {load['server']} {load['kind']}: workers {r['worker_cpu_s']}, "
                         f"client {cpu['client']}, other {cpu['other']}, available "
                         f"{cpu['available']}; socket errors {r['error_detail']}")
        for line in load["crashes"]["kernel_segfaults"][:2]:
            notes.append(f"- {load['server']}: kernel: `{line[:150]}`")
    if results.get("diagnostic_note"):
        notes.append(results["diagnostic_note"])
    return "\n".join(lines + notes) + "\n"


# -- main -------------------------------------------------------------------------------------

class Interrupted(Exception):
    pass


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer requests, shorter loads")
    ap.add_argument("--client", choices=["auto", "wrk", "httpx"], default="auto",
                    help="load generator (auto: wrk if installed)")
    ap.add_argument("--connections", type=int, default=None,
                    help="concurrent connections of a load (default 16, quick 8; at most 64)")
    ap.add_argument("--seconds", type=float, default=None,
                    help="seconds per load run (default 20, quick 6; at most 60)")
    ap.add_argument("--repeats", type=int, default=None,
                    help="load runs per server (default 2, quick 1; at most 5)")
    ap.add_argument("--uvicorn-site", default=None, metavar="DIR",
                    help="also load servers with DIR on PYTHONPATH (diagnostic), e.g. a "
                         "`pip install --target DIR httptools uvloop`")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()
    quick = args.quick
    client = args.client
    if client == "auto":
        client = "wrk" if shutil.which("wrk") else "httpx"
    if client == "wrk" and not shutil.which("wrk"):
        ap.error("wrk is not installed (apt-get install -y wrk); or use --client httpx")
    if args.uvicorn_site and not Path(args.uvicorn_site).is_dir():
        ap.error(f"--uvicorn-site {args.uvicorn_site} is not a directory")
    connections = max(2, min(args.connections or (8 if quick else 16), 64))
    seconds = max(2.0, min(args.seconds or (6.0 if quick else 20.0), 60.0))
    repeats = max(1, min(args.repeats or (1 if quick else 2), 5))

    def on_signal(signum, frame):
        raise Interrupted(f"signal {signum}")
    signal.signal(signal.SIGTERM, on_signal)

    rng = np.random.default_rng(args.seed)
    began = time.perf_counter()
    results: dict[str, Any] = {
        "mode": "quick" if quick else "full",
        "load_client": client,
        "load_client_detail": (
            f"wrk 1 thread, {connections} connections, {seconds:g} s x {repeats} run(s) per "
            f"server, Lua script POSTing {LOAD_BODIES} precomputed plan bodies in rotation"
            if client == "wrk" else
            f"asyncio httpx.AsyncClient, {connections} pooled connections, {seconds:g} s x "
            f"{repeats} run(s) per server"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version()},
        "source": source_revision(),
        "targets": TARGETS,
        "throughput": [],
        "memory": [],
    }
    servers: list[Server] = []
    scratch = Path(tempfile.mkdtemp(prefix="crowdpath-http-bench-"))
    data_dir = scratch / "data"
    try:
        print("building the field body ...", flush=True)
        body_bytes = json.dumps(field_body(), separators=(",", ":")).encode()

        s1 = Server(1, data_dir, scratch)
        servers.append(s1)
        print(f"server {s1.label} (data {data_dir})", flush=True)
        s1.start()
        build = upload_and_build(s1.base, body_bytes, poll_timeout=300.0)
        results["build"] = build
        field_id = build["field_id"]
        print(f"  roadmap ready in {build['ready_s']:.1f} s ({build['vertices']} vertices, "
              f"{build['edges']} edges)", flush=True)
        goals = measure_latencies(s1.base, field_id, rng, quick, results)
        results["client_ceiling"] = client_ceiling(client, s1.base, 2.0 if quick else 4.0)
        print(f"  client on /healthz: {results['client_ceiling']['healthz_rps']:.0f} req/s",
              flush=True)
        probe = concurrency_probe(s1, field_id, goals, rng, 4.0 if quick else 10.0, 8)
        results["concurrency_probe"] = probe
        print(f"  concurrency probe: survived {probe['survived']}, statuses "
              f"{probe['statuses']}", flush=True)
        results["memory"].append({"server": s1.label, "workers": 1, "diagnostic": False,
                                  "phase": "build, latencies, probe", **s1.memory()})
        s1.stop()

        ctx = {"data_dir": data_dir, "scratch": scratch, "field_id": field_id, "goals": goals,
               "bodies": [plan_body(st, goals[i % LOAD_GOALS])
                          for i, st in enumerate(free_points(rng, LOAD_BODIES))],
               "client": client, "connections": connections, "seconds": seconds,
               "repeats": repeats, "rng": rng, "quick": quick}
        phases: list[tuple[int, str | None]] = [(1, None), (2, None)]
        if args.uvicorn_site:
            site = str(Path(args.uvicorn_site).resolve())
            phases += [(1, site), (2, site)]
            mods = sorted(p.name for p in Path(site).iterdir()
                          if not p.name.endswith((".dist-info", "__pycache__")))
            results["diagnostic_note"] = (
                f"[diagnostic: uvicorn-site] rows: servers with {site} on PYTHONPATH "
                f"(holding {', '.join(mods)}), which uvicorn picks up; not the service as "
                "installed.")
        for workers, site in phases:
            try:
                load_phase(workers, site, ctx, results, servers)
            except (RuntimeError, httpx.HTTPError, subprocess.SubprocessError) as exc:
                label = f"{workers}w" + ("+uvicorn-site" if site else "")
                print(f"  phase {label} failed: {exc}", flush=True)
                results.setdefault("phase_errors", []).append(
                    {"server": label, "error": str(exc)[:2000]})
                servers[-1].stop()
    except (KeyboardInterrupt, Interrupted):
        print("interrupted; stopping the servers", file=sys.stderr)
        raise
    finally:
        for s in servers:
            s.stop()
        results["server_log_tails"] = {f"{s.label}:{s.port}": s.log_tail(15) for s in servers}
        shutil.rmtree(scratch, ignore_errors=True)

    results["total_seconds"] = time.perf_counter() - began
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "http.json").write_text(json.dumps(results, indent=2, default=float) + "\n")
    table = render(results)
    (args.out / "http.md").write_text(
        f"# crowdpath HTTP benchmark ({results['mode']})\n\n"
        f"`.venv/bin/python bench/http_bench.py{' --quick' if quick else ''}"
        f"{' --uvicorn-site DIR' if args.uvicorn_site else ''}`, "
        f"{time.strftime('%Y-%m-%d %H:%M:%S')}, {results['total_seconds']:.0f} s in all.\n\n"
        + table)
    print()
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
