"""Load benchmark of the crowdpath service: a mixed multi-tenant load, and whether memory
stays bounded over a long run of distinct fields and queries.

Run from the repository root::

    .venv/bin/python bench/load_bench.py            # full run, about 6 minutes
    .venv/bin/python bench/load_bench.py --quick    # shorter phases, about 90 seconds

Part 1, mixed load: 60 s with 1 uvicorn worker, then 30 s with 2 workers whose client
connections open together, and 30 s with 2 workers whose connections open 0.25 s apart
(uvicorn's workers share one listening socket and asyncio accepts every pending connection
at once, so a burst of connections may all land on one worker); quick: 15 s with 1 worker
and 10 s with 2 (staggered). Each server has two tenants (two API keys,
``CROWDPATH_API_KEYS``), each with a preloaded 10 m x 10 m field (101 x 101 nodes, three box
obstacles) and an explicitly built 5000-sample roadmap. Several asyncio httpx clients (8 by default, one connection each, half per tenant) loop over a
weighted mix of

* ``upload``: a new distinct 41 x 41 field (random blobs, flow and one obstacle per upload);
* ``cold_plan``: a plan to a new random goal on the preloaded roadmap (two Dijkstras);
* ``warm_plan``: a plan from a random start to one of four fixed goals planned before;
* ``matrix``: a 5 x 5 matrix of new random starts and goals (five Dijkstras).

Per kind: requests, requests/s, p50/p99 latency of the 2xx answers, status counts. 503 is
the service's intended back-pressure (heavy pool full, Retry-After) and is counted apart;
any other non-2xx, and transport errors, are errors. A separate process samples
``GET /healthz`` every 100 ms meanwhile (p50/p99), so its latencies are not distorted by
the load generator's own event loop. Peak RSS is VmHWM from /proc/PID/status (summed over
the worker processes with 2 workers; the supervisor is shown apart).

Part 2, memory stays bounded (180 s; quick 40 s): one worker with
``CROWDPATH_CACHE_BYTES`` 200 MB and ``CROWDPATH_FIELD_CACHE_BYTES`` 50 MB; one client
uploads distinct 100 x 100 fields one after another and plans once on each (every plan
needs a new 3000-sample roadmap, its arc costs and two trees). The server's RSS is sampled
every 0.5 s, with the caches' accounted bytes from /metrics every table row; reported: a
table of time / requests done / RSS, and the least-squares slope of RSS over the second
half of the run in MB per minute.

Only 127.0.0.1 is contacted; every loop is bounded in count and time; servers run in their
own process groups and are killed in ``finally`` (also on SIGTERM and Ctrl-C).

Writes ``bench/results/load.json`` and ``bench/results/load.md`` (also printed).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import math
import multiprocessing
import os
import platform
import random
import re
import resource
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from procfs import children_of, cmdline, cpu_seconds, free_port, proc_status  # noqa: E402
import orjson

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
HOST = "127.0.0.1"
MB = 1e6  # RSS is reported in MB (10^6 bytes); MiB where it says so

# -- part 1 settings --------------------------------------------------------------------------
BASE_BOUNDS = (0.0, 0.0, 10.0, 10.0)
BASE_GRID = 101
BASE_OBSTACLES = [(2.0, 6.0, 4.0, 7.0), (6.2, 1.5, 7.0, 4.5), (4.5, 8.0, 6.0, 9.0)]
MIX_SAMPLES = 5000
MIX_ROADMAP = {"samples": MIX_SAMPLES}
WARM_GOALS = 4
UPLOAD_GRID = 41
KINDS = ("upload", "cold_plan", "warm_plan", "matrix")
WEIGHTS = {"upload": 0.15, "cold_plan": 0.20, "warm_plan": 0.50, "matrix": 0.15}
MATRIX_SIDE = 5
MAX_REQUESTS_PER_CLIENT = 200_000  # a bound besides the deadline
HEALTHZ_INTERVAL = 0.1

# -- part 2 settings --------------------------------------------------------------------------
MEM_GRID = 100
MEM_SAMPLES = 3000
MEM_CACHE_BYTES = 200_000_000
MEM_FIELD_CACHE_BYTES = 50_000_000
MEM_MAX_FIELDS = 5000  # a bound besides the deadline


# -- processes --------------------------------------------------------------------------------

def machine_cpu() -> dict[str, float]:
    """CPU seconds of the whole machine so far by state, from /proc/stat."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    user, nice, system, idle, iowait, irq, softirq, steal = (v + [0] * 8)[:8]
    tick = os.sysconf("SC_CLK_TCK")
    return {"busy": (user + nice + system + irq + softirq) / tick, "idle": idle / tick,
            "iowait": iowait / tick, "steal": steal / tick}


def api_keys() -> tuple[dict[str, str], str]:
    """Two fresh keys (tenant -> key) and the CROWDPATH_API_KEYS JSON, via `crowdpath hash-key`."""
    exe = Path(sys.executable).with_name("crowdpath")
    keys, grants = {}, {}
    for tenant in ("t1", "t2"):
        key = secrets.token_urlsafe(24)
        cmd = ([str(exe)] if exe.exists() else [sys.executable, "-m", "service.cli"])
        out = subprocess.run([*cmd, "hash-key", key, "--tenant", tenant], cwd=ROOT,
                             capture_output=True, text=True, timeout=60, check=True).stdout
        grants.update(json.loads(out))
        keys[tenant] = key
    return keys, json.dumps(grants)


class Server:
    """``crowdpath serve`` in its own process group; memory sampled in the background."""

    def __init__(self, label: str, workers: int, data_dir: Path, log_dir: Path,
                 env: dict[str, str], sample_every: float = 0.25) -> None:
        self.label, self.workers, self.data_dir = label, workers, data_dir
        self.extra_env = env
        self.port = free_port()
        self.base = f"http://{HOST}:{self.port}"
        self.log_path = log_dir / f"server-{label}-{self.port}.log"
        self.proc: subprocess.Popen | None = None
        self.hwm_kb: dict[int, int] = {}
        self.names: dict[int, str] = {}
        self.rss_samples: list[tuple[float, float]] = []  # (monotonic, sum of worker RSS kB)
        self.peak_worker_rss_kb = 0
        self.sample_every = sample_every
        self._stop = threading.Event()
        self._log = None
        self._sampler: threading.Thread | None = None

    def start(self, timeout: float = 90.0) -> None:
        exe = Path(sys.executable).with_name("crowdpath")
        cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "service.cli"]
        cmd += ["serve", "--host", HOST, "--port", str(self.port), "--workers",
                str(self.workers), "--log-level", "info"]
        env = dict(os.environ, CROWDPATH_DATA_DIR=str(self.data_dir), **self.extra_env)
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        self._sampler = threading.Thread(target=self._sample, daemon=True)
        self._sampler.start()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server {self.label} exited with {self.proc.returncode}:\n"
                                   + "\n".join(self.log_tail(30)))
            try:
                if httpx.get(self.base + "/healthz", timeout=1.0).status_code == 200:
                    if self.workers == 1 or len(self.worker_pids()) >= self.workers:
                        return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"server {self.label} did not become healthy in {timeout:g} s")

    def pids(self) -> list[int]:
        return [] if self.proc is None else [self.proc.pid, *children_of(self.proc.pid)]

    def worker_pids(self) -> list[int]:
        """The processes that serve requests: the main one with 1 worker, else uvicorn's
        spawned children (not the multiprocessing resource tracker)."""
        if self.proc is None:
            return []
        if self.workers == 1:
            return [self.proc.pid]
        return [p for p in children_of(self.proc.pid)
                if "multiprocessing" in cmdline(p) and "resource_tracker" not in cmdline(p)]

    def _sample(self) -> None:
        while not self._stop.is_set():
            self.read_memory()
            self._stop.wait(self.sample_every)

    def read_memory(self) -> float:
        """Read every process's status; returns the summed RSS of the workers (kB)."""
        workers = set(self.worker_pids())
        total = 0
        for pid in self.pids():
            st = proc_status(pid)
            if "VmHWM" in st:
                self.hwm_kb[pid] = max(self.hwm_kb.get(pid, 0), st["VmHWM"])
                name = cmdline(pid)
                if name:
                    self.names[pid] = name[:160]
            if pid in workers:
                total += st.get("VmRSS", 0)
        self.peak_worker_rss_kb = max(self.peak_worker_rss_kb, total)
        self.rss_samples.append((time.monotonic(), total))
        return total

    def role(self, pid: int) -> str:
        name = self.names.get(pid, "")
        if self.proc is not None and pid == self.proc.pid:
            return "main" if self.workers == 1 else "supervisor"
        if "resource_tracker" in name:
            return "resource_tracker"
        return "worker" if "multiprocessing" in name else "child"

    def memory(self) -> dict[str, Any]:
        self.read_memory()
        procs = [{"pid": pid, "role": self.role(pid), "vm_hwm_mib": round(kb / 1024, 1)}
                 for pid, kb in sorted(self.hwm_kb.items())]
        serving = [p for p in procs if p["role"] in ("main", "worker")]
        return {"processes": procs,
                "workers_vm_hwm_sum_mib": round(sum(p["vm_hwm_mib"] for p in serving), 1),
                "all_vm_hwm_sum_mib": round(sum(p["vm_hwm_mib"] for p in procs), 1),
                "peak_sampled_workers_rss_mib": round(self.peak_worker_rss_kb / 1024, 1)}

    def log_tail(self, lines: int = 40) -> list[str]:
        try:
            return self.log_path.read_text(errors="replace").splitlines()[-lines:]
        except OSError:
            return []

    def log_problems(self) -> dict[str, Any]:
        text = "\n".join(self.log_tail(1_000_000))
        tracebacks = [m.start() for m in re.finditer(r"Traceback \(most recent call last\)",
                                                     text)]
        excerpt = []
        if tracebacks:
            excerpt = text[tracebacks[0]:].splitlines()[:40]
        return {"tracebacks": len(tracebacks),
                "workers_died": len(re.findall(r"Child process \[\d+\] died", text)),
                "main_returncode": None if self.proc is None else self.proc.poll(),
                "first_traceback": excerpt}

    def stop(self) -> None:
        self._stop.set()
        if self.proc is not None and self.proc.poll() is None:
            for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
                try:
                    os.killpg(self.proc.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    self.proc.wait(wait)
                    break
                except subprocess.TimeoutExpired:
                    continue
        if self.proc is not None:
            try:  # workers orphaned by a dead supervisor are still in the group
                os.killpg(self.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        if self._sampler is not None:
            self._sampler.join(2.0)
        if self._log is not None:
            self._log.close()
            self._log = None


# -- fields and queries -----------------------------------------------------------------------

def box_geojson(b: tuple[float, float, float, float]) -> dict[str, Any]:
    x0, y0, x1, y1 = b
    return {"type": "Polygon",
            "coordinates": [[[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]]}


def make_field(rng: np.random.Generator, n: int, bounds, obstacles, name: str) -> bytes:
    """A field on n x n nodes: 1-3 Gaussian crowds, a uniform flow plus a swirl, variance
    rising with density; JSON bytes ready to POST."""
    xmin, ymin, xmax, ymax = bounds
    X, Y = np.meshgrid(np.linspace(xmin, xmax, n), np.linspace(ymin, ymax, n))
    density = np.full(X.shape, rng.uniform(0.05, 0.4))
    for _ in range(int(rng.integers(1, 4))):
        cx, cy = rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)
        s = rng.uniform(0.8, 2.5)
        density += rng.uniform(0.5, 2.5) * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * s * s))
    cx, cy = rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)
    dx, dy = X - cx, Y - cy
    r = np.hypot(dx, dy) + 1e-9
    w = rng.uniform(-1, 1) * np.exp(-r / 4.0)
    ux = rng.uniform(-0.6, 0.6) - dy / r * w
    uy = rng.uniform(-0.6, 0.6) + dx / r * w
    variance = 0.05 + 0.1 * density
    body = {"name": name, "bounds": list(bounds),
            "density": np.round(density, 4), "velocity_x": np.round(ux, 4),
            "velocity_y": np.round(uy, 4), "variance": np.round(variance, 4),
            "obstacles": [box_geojson(b) for b in obstacles]}
    return orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)


def free_points(rng: np.random.Generator, count: int, obstacles, bounds=BASE_BOUNDS,
                margin: float = 0.3) -> list[list[float]]:
    """Random points 0.3 m inside the bounds and at least 0.2 m off the box obstacles."""
    xmin, ymin, xmax, ymax = bounds
    out: list[list[float]] = []
    for _ in range(100):  # bounded rejection sampling
        p = rng.uniform([xmin + margin, ymin + margin], [xmax - margin, ymax - margin],
                        size=(4 * count + 8, 2))
        ok = np.ones(len(p), bool)
        for x0, y0, x1, y1 in obstacles:
            ok &= ~((p[:, 0] > x0 - 0.2) & (p[:, 0] < x1 + 0.2)
                    & (p[:, 1] > y0 - 0.2) & (p[:, 1] < y1 + 0.2))
        out.extend(np.round(p[ok], 4).tolist())
        if len(out) >= count:
            return out[:count]
    raise RuntimeError("could not sample free points")


def pct(values, q: float) -> float | None:
    return float(np.percentile(np.asarray(values, float), q)) if len(values) else None


def ms(v: float | None) -> float | None:
    return None if v is None else round(1e3 * v, 2)


def metrics_caches(base: str) -> dict[str, dict[str, float]]:
    """Cache bytes / entries / evictions per cache from /metrics (of the worker answering)."""
    out: dict[str, dict[str, float]] = collections.defaultdict(dict)
    try:
        text = httpx.get(base + "/metrics", timeout=10.0).text
    except httpx.HTTPError:
        return {}
    pattern = re.compile(r'^crowdpath_cache_(bytes|entries|evictions_total|misses_total)'
                         r'\{cache="(\w+)"\} ([0-9.e+]+)$')
    for line in text.splitlines():
        m = pattern.match(line)
        if m:
            out[m.group(2)][m.group(1).replace("_total", "")] = float(m.group(3))
    return dict(out)


# -- part 1: mixed load -----------------------------------------------------------------------

def healthz_probe(base: str, started, seconds: float, interval: float, queue) -> None:
    """(Separate process) Once ``started`` is set, GET /healthz every ``interval`` s for
    ``seconds``; puts the latencies and statuses on ``queue``."""
    lat, statuses = [], collections.Counter()
    with httpx.Client(base_url=base, timeout=10.0) as c:
        c.get("/healthz")  # connect before the load starts
        if started.wait(180.0):
            end_at = time.monotonic() + seconds
            for _ in range(int(seconds / interval) + 10):
                now = time.monotonic()
                if now >= end_at:
                    break
                t = time.perf_counter()
                try:
                    r = c.get("/healthz")
                    statuses[str(r.status_code)] += 1
                    if r.status_code == 200:
                        lat.append(time.perf_counter() - t)
                except httpx.HTTPError as exc:
                    statuses[type(exc).__name__] += 1
                time.sleep(max(0.0, interval - (time.monotonic() - now)))
    queue.put({"latencies": lat, "statuses": dict(statuses)})


def setup_tenant(base: str, key: str, rng: np.random.Generator) -> dict[str, Any]:
    """Upload the tenant's base field, build its 5000-sample roadmap, plan the warm goals."""
    headers = {"Authorization": f"Bearer {key}"}
    out: dict[str, Any] = {}
    with httpx.Client(base_url=base, timeout=120.0, headers=headers) as c:
        body = make_field(np.random.default_rng(12345), BASE_GRID, BASE_BOUNDS,
                          BASE_OBSTACLES, "load bench base field")
        r = c.post("/v1/fields", content=body, headers={"content-type": "application/json"})
        if r.status_code not in (200, 201):
            raise RuntimeError(f"base upload: HTTP {r.status_code}: {r.text[:300]}")
        fid = r.json()["id"]
        began = time.perf_counter()
        r = c.post(f"/v1/fields/{fid}/roadmaps", json=MIX_ROADMAP)
        if r.status_code not in (200, 202):
            raise RuntimeError(f"roadmap build: HTTP {r.status_code}: {r.text[:300]}")
        job = r.json()
        for _ in range(600):  # at most 60 s
            if job["status"] not in ("queued", "building"):
                break
            time.sleep(0.1)
            job = c.get(job["href"]).json()
        if job["status"] != "ready":
            raise RuntimeError(f"roadmap not ready: {job}")
        out["roadmap_ready_s"] = round(time.perf_counter() - began, 2)
        out["roadmap_vertices"], out["roadmap_edges"] = job["vertices"], job["edges"]
        goals = free_points(rng, WARM_GOALS, BASE_OBSTACLES)
        for g in goals:
            start = free_points(rng, 1, BASE_OBSTACLES)[0]
            r = c.post(f"/v1/fields/{fid}/plan",
                       json={"start": start, "goal": g, "roadmap": MIX_ROADMAP})
            if r.status_code != 200:
                raise RuntimeError(f"warm-goal plan: HTTP {r.status_code}: {r.text[:300]}")
        out.update(field_id=fid, goals=goals)
    return out


def mixed_load(base: str, tenants: dict[str, dict[str, Any]], keys: dict[str, str],
               clients: int, seconds: float, seed: int, on_start=None,
               stagger: float = 0.0) -> dict[str, Any]:
    """The asyncio clients: per-client warm-up (its own connection), then the timed mix."""
    records: list[tuple[str, float, float, str]] = []  # kind, began (rel), latency, status
    names = sorted(tenants)
    kinds = list(KINDS)
    weights = [WEIGHTS[k] for k in kinds]
    upload_counter = [0]

    def request(rng: random.Random, nprng: np.random.Generator, tenant: str, kind: str):
        t = tenants[tenant]
        fid = t["field_id"]
        if kind == "upload":
            upload_counter[0] += 1
            n = upload_counter[0]
            ox, oy = nprng.uniform(1.0, 7.0, 2)
            body = make_field(nprng, UPLOAD_GRID, (0.0, 0.0, 8.0, 8.0),
                              [(ox, oy, ox + 0.6, oy + 0.6)], f"load upload {seed}-{n}")
            return "/v1/fields", body
        if kind == "cold_plan":
            s, g = free_points(nprng, 2, BASE_OBSTACLES)
            return f"/v1/fields/{fid}/plan", {"start": s, "goal": g, "roadmap": MIX_ROADMAP}
        if kind == "warm_plan":
            s = free_points(nprng, 1, BASE_OBSTACLES)[0]
            return f"/v1/fields/{fid}/plan", {"start": s, "goal": rng.choice(t["goals"]),
                                              "roadmap": MIX_ROADMAP}
        pts = free_points(nprng, 2 * MATRIX_SIDE, BASE_OBSTACLES)
        return f"/v1/fields/{fid}/matrix", {"starts": pts[:MATRIX_SIDE],
                                            "goals": pts[MATRIX_SIDE:], "roadmap": MIX_ROADMAP}

    async def post(c: httpx.AsyncClient, path: str, body) -> tuple[str, httpx.Response | None]:
        try:
            if isinstance(body, bytes):
                r = await c.post(path, content=body,
                                 headers={"content-type": "application/json"})
            else:
                r = await c.post(path, json=body)
            return str(r.status_code), r
        except httpx.HTTPError as exc:
            return type(exc).__name__, None

    async def main() -> dict[str, Any]:
        barrier = asyncio.Event()
        ready = [0]
        timing: dict[str, float] = {}
        warmup_problems = collections.Counter()

        async def client(i: int) -> None:
            tenant = names[i % len(names)]
            rng, nprng = random.Random(seed * 1000 + i), np.random.default_rng(seed * 1000 + i)
            limits = httpx.Limits(max_connections=1, max_keepalive_connections=1,
                                  keepalive_expiry=30.0)
            if stagger:  # open this client's connection later than the previous one's
                await asyncio.sleep(i * stagger)
            async with httpx.AsyncClient(base_url=base, limits=limits, timeout=60.0,
                                         headers={"Authorization": f"Bearer {keys[tenant]}"}
                                         ) as c:
                # warm-up on this connection: with 2 workers, the worker it reaches gets the
                # roadmap, arc costs and the warm goals' trees too
                for g in tenants[tenant]["goals"]:
                    s = free_points(nprng, 1, BASE_OBSTACLES)[0]
                    status, _ = await post(c, f"/v1/fields/{tenants[tenant]['field_id']}/plan",
                                           {"start": s, "goal": g, "roadmap": MIX_ROADMAP})
                    if status != "200":
                        warmup_problems[status] += 1
                ready[0] += 1
                if ready[0] == clients:
                    timing["began"] = time.perf_counter()
                    timing["deadline"] = timing["began"] + seconds
                    if on_start is not None:
                        on_start()
                    barrier.set()
                await barrier.wait()
                began, deadline = timing["began"], timing["deadline"]
                for _ in range(MAX_REQUESTS_PER_CLIENT):
                    if time.perf_counter() >= deadline:
                        break
                    kind = rng.choices(kinds, weights)[0]
                    path, body = request(rng, nprng, tenant, kind)
                    t = time.perf_counter()
                    status, r = await post(c, path, body)
                    records.append((kind, t - began, time.perf_counter() - t, status))
                    if status == "503" and r is not None:  # honour Retry-After (capped)
                        try:
                            wait = float(r.headers.get("retry-after", "1"))
                        except ValueError:
                            wait = 1.0
                        await asyncio.sleep(min(wait, 1.0, max(0.0, deadline
                                                               - time.perf_counter())))

        await asyncio.gather(*(client(i) for i in range(clients)))
        return {"elapsed": time.perf_counter() - timing["began"],
                "warmup_problems": dict(warmup_problems)}

    out = asyncio.run(main())
    out["records"] = records
    return out


def summarise_mixed(run: dict[str, Any]) -> dict[str, Any]:
    elapsed = run["elapsed"]
    per_kind: dict[str, Any] = {}
    for kind in (*KINDS, "all"):
        rows = [r for r in run["records"] if kind == "all" or r[0] == kind]
        statuses = collections.Counter(r[3] for r in rows)
        ok = [r[2] for r in rows if r[3].isdigit() and 200 <= int(r[3]) < 300]
        n503 = statuses.get("503", 0)
        errors = sum(v for s, v in statuses.items()
                     if not (s.isdigit() and 200 <= int(s) < 300) and s != "503")
        per_kind[kind] = {
            "requests": len(rows), "rps": round(len(rows) / elapsed, 2),
            "ok": len(ok), "ok_rps": round(len(ok) / elapsed, 2),
            "p50_ms": ms(pct(ok, 50)), "p99_ms": ms(pct(ok, 99)), "max_ms": ms(max(ok, default=None)),
            "status_503": n503, "errors": errors,
            "statuses": dict(sorted(statuses.items()))}
    return {"seconds": round(elapsed, 2), "kinds": per_kind}


def mixed_phase(label: str, workers: int, seconds: float, clients: int, keys: dict[str, str],
                keys_env: str, scratch: Path, seed: int, extra_env: dict[str, str],
                servers: list[Server], stagger: float = 0.0) -> dict[str, Any]:
    data_dir = Path(tempfile.mkdtemp(prefix=f"data-{label}-", dir=scratch))
    env = {"CROWDPATH_API_KEYS": keys_env, **extra_env}
    server = Server(label, workers, data_dir, scratch, env)
    servers.append(server)
    print(f"[mixed {label}] starting server ({workers} worker(s)) on {server.base}", flush=True)
    t0 = time.perf_counter()
    server.start()
    rng = np.random.default_rng(seed)
    tenants = {t: setup_tenant(server.base, k, rng) for t, k in keys.items()}
    setup_s = time.perf_counter() - t0
    print(f"[mixed {label}] setup {setup_s:.1f} s (roadmaps: "
          + ", ".join(f"{t}: {v['roadmap_vertices']} vertices, {v['roadmap_edges']} edges, "
                      f"ready in {v['roadmap_ready_s']} s" for t, v in tenants.items())
          + f"); load {seconds:g} s x {clients} clients", flush=True)

    ctx = multiprocessing.get_context("spawn")
    queue, started = ctx.Queue(), ctx.Event()
    probe = ctx.Process(target=healthz_probe, args=(server.base, started,
                                                    max(1.0, seconds - 1.0),
                                                    HEALTHZ_INTERVAL, queue), daemon=True)
    probe.start()
    time.sleep(2.0)  # let the probe import httpx and connect, so it does not compete later
    marks: dict[str, Any] = {}

    def on_start() -> None:  # the timed load begins (after every client's warm-up)
        started.set()
        marks["cpu0"] = {p: cpu_seconds(p) for p in server.worker_pids()}
        marks["use0"] = resource.getrusage(resource.RUSAGE_SELF)
        marks["machine0"] = machine_cpu()

    run = mixed_load(server.base, tenants, keys, clients, seconds, seed, on_start, stagger)
    use1, use0 = resource.getrusage(resource.RUSAGE_SELF), marks["use0"]
    cpu = {p: round(cpu_seconds(p) - c, 2) for p, c in marks["cpu0"].items()}
    machine = {k: round(v - marks["machine0"][k], 2) for k, v in machine_cpu().items()}
    # everything else on the machine (the healthz probe is a few tenths of a second)
    machine["other"] = round(machine["busy"] - sum(v for v in cpu.values() if math.isfinite(v))
                             - ((use1.ru_utime - use0.ru_utime) + (use1.ru_stime - use0.ru_stime)),
                             2)
    probe_out: dict[str, Any] = {"latencies": [], "statuses": {}}
    try:
        probe_out = queue.get(timeout=30.0)
    except Exception:  # the probe died: report no samples
        pass
    probe.join(10.0)
    if probe.is_alive():
        probe.kill()
    summary = summarise_mixed(run)
    lat = probe_out["latencies"]
    summary.update(
        label=label, workers=workers, clients=clients, setup_s=round(setup_s, 1),
        connect_stagger_s=stagger,
        weights=dict(WEIGHTS), warmup_problems=run["warmup_problems"],
        healthz={"samples": len(lat), "p50_ms": ms(pct(lat, 50)), "p99_ms": ms(pct(lat, 99)),
                 "max_ms": ms(max(lat, default=None)), "statuses": probe_out["statuses"],
                 "interval_s": HEALTHZ_INTERVAL},
        memory=server.memory(), caches=metrics_caches(server.base),
        worker_cpu_s=list(cpu.values()), machine_cpu_s=machine,
        client_cpu_s=round((use1.ru_utime - use0.ru_utime) + (use1.ru_stime - use0.ru_stime), 2),
        roadmaps={t: {k: v[k] for k in ("roadmap_vertices", "roadmap_edges", "roadmap_ready_s")}
                  for t, v in tenants.items()})
    summary["server_log"] = server.log_problems()
    server.stop()
    print(mixed_table(summary), flush=True)
    return summary


# -- part 2: memory ---------------------------------------------------------------------------

def memory_phase(seconds: float, row_every: float, keys: dict[str, str], keys_env: str,
                 scratch: Path, seed: int, servers: list[Server]) -> dict[str, Any]:
    data_dir = Path(tempfile.mkdtemp(prefix="data-memory-", dir=scratch))
    env = {"CROWDPATH_API_KEYS": keys_env, "CROWDPATH_CACHE_BYTES": str(MEM_CACHE_BYTES),
           "CROWDPATH_FIELD_CACHE_BYTES": str(MEM_FIELD_CACHE_BYTES)}
    server = Server("memory", 1, data_dir, scratch, env, sample_every=0.5)
    servers.append(server)
    print(f"[memory] starting server (1 worker, cache {MEM_CACHE_BYTES / MB:g} MB, field cache "
          f"{MEM_FIELD_CACHE_BYTES / MB:g} MB) on {server.base}; {seconds:g} s of distinct "
          f"{MEM_GRID} x {MEM_GRID} fields, one {MEM_SAMPLES}-sample plan each", flush=True)
    server.start()
    rng = np.random.default_rng(seed + 7)
    tenant = "t1"
    headers = {"Authorization": f"Bearer {keys[tenant]}"}
    progress = {"requests": 0, "fields": 0, "plans": 0}
    rows: list[dict[str, Any]] = []
    statuses = collections.Counter()
    upload_s, plan_s = [], []
    stop = threading.Event()
    began = time.monotonic()
    obstacles_zone = (3.0, 7.0)

    def rows_thread() -> None:
        nxt = 0.0
        for _ in range(100_000):
            if stop.is_set():
                break
            t = time.monotonic() - began
            if t >= nxt:
                rss = server.read_memory()
                rows.append({"t_s": round(t, 1), "requests": progress["requests"],
                             "fields": progress["fields"], "rss_mb": round(rss * 1024 / MB, 1),
                             "caches": metrics_caches(server.base)})
                nxt += row_every
            stop.wait(0.1)

    rt = threading.Thread(target=rows_thread, daemon=True)
    rt.start()
    try:
        with httpx.Client(base_url=server.base, timeout=120.0, headers=headers) as c:
            for n in range(MEM_MAX_FIELDS):
                if time.monotonic() - began >= seconds:
                    break
                k = int(rng.integers(1, 3))
                obstacles = []
                for _ in range(k):
                    x0, y0 = rng.uniform(obstacles_zone[0], obstacles_zone[1] - 1.0, 2)
                    obstacles.append((x0, y0, x0 + rng.uniform(0.3, 1.0),
                                      y0 + rng.uniform(0.3, 1.0)))
                body = make_field(rng, MEM_GRID, BASE_BOUNDS, obstacles, f"memory {seed}-{n}")
                t = time.perf_counter()
                r = c.post("/v1/fields", content=body,
                           headers={"content-type": "application/json"})
                upload_s.append(time.perf_counter() - t)
                statuses[f"upload {r.status_code}"] += 1
                progress["requests"] += 1
                if r.status_code not in (200, 201):
                    continue
                progress["fields"] += 1
                fid = r.json()["id"]
                start = np.round(rng.uniform(0.3, 2.5, 2), 4).tolist()
                goal = np.round(rng.uniform(7.5, 9.7, 2), 4).tolist()
                t = time.perf_counter()
                r = c.post(f"/v1/fields/{fid}/plan", json={
                    "start": start, "goal": goal, "roadmap": {"samples": MEM_SAMPLES}})
                plan_s.append(time.perf_counter() - t)
                statuses[f"plan {r.status_code}"] += 1
                progress["requests"] += 1
                if r.status_code == 200:
                    progress["plans"] += 1
                if r.status_code == 503:
                    time.sleep(1.0)
    finally:
        stop.set()
        rt.join(5.0)
    elapsed = time.monotonic() - began
    last = server.read_memory()
    rows.append({"t_s": round(elapsed, 1), "requests": progress["requests"],
                 "fields": progress["fields"], "rss_mb": round(last * 1024 / MB, 1),
                 "caches": metrics_caches(server.base)})
    samples = [(t - began, kb * 1024 / MB) for t, kb in server.rss_samples
               if began <= t <= began + elapsed + 1]

    def slope(lo: float, hi: float) -> float | None:
        pts = [(t, v) for t, v in samples if lo <= t <= hi]
        if len(pts) < 3:
            return None
        t, v = np.array(pts).T
        return round(float(np.polyfit(t / 60.0, v, 1)[0]), 2)

    half = elapsed / 2
    second = [v for t, v in samples if t >= half]
    result = {
        "seconds": round(elapsed, 1), "cache_bytes": MEM_CACHE_BYTES,
        "field_cache_bytes": MEM_FIELD_CACHE_BYTES, "grid": MEM_GRID, "samples": MEM_SAMPLES,
        "progress": progress, "statuses": dict(statuses),
        "upload_p50_ms": ms(pct(upload_s, 50)), "plan_p50_ms": ms(pct(plan_s, 50)),
        "plan_p99_ms": ms(pct(plan_s, 99)),
        "fields_per_s": round(progress["fields"] / elapsed, 2),
        "slope_second_half_mb_per_min": slope(half, elapsed + 1),
        "slope_first_half_mb_per_min": slope(0, half),
        "rss_second_half_min_mb": round(min(second), 1) if second else None,
        "rss_second_half_max_mb": round(max(second), 1) if second else None,
        "rss_final_mb": round(last * 1024 / MB, 1),
        "rows": rows, "memory": server.memory(),
        "rss_samples": [[round(t, 2), round(v, 1)] for t, v in samples]}
    result["server_log"] = server.log_problems()
    server.stop()
    print(memory_table(result), flush=True)
    return result


# -- reports ----------------------------------------------------------------------------------

def fmt(v: Any, digits: int = 1) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def mixed_table(s: dict[str, Any]) -> str:
    mem = s["memory"]
    how = (f", connections opened {s['connect_stagger_s']:g} s apart"
           if s.get("connect_stagger_s") else
           (", connections opened together" if s["workers"] > 1 else ""))
    lines = [f"### Mixed load, {s['workers']} worker(s), {s['clients']} clients{how}, "
             f"{s['seconds']:.1f} s",
             "",
             "| kind | requests | req/s | p50 ms | p99 ms | max ms | 503 (back-pressure) "
             "| errors | statuses |",
             "|---|---|---|---|---|---|---|---|---|"]
    for kind, k in s["kinds"].items():
        st = ", ".join(f"{a}: {b}" for a, b in k["statuses"].items())
        lines.append(f"| {kind} | {k['requests']} | {fmt(k['rps'])} | {fmt(k['p50_ms'])} | "
                     f"{fmt(k['p99_ms'])} | {fmt(k['max_ms'])} | {k['status_503']} | "
                     f"{k['errors']} | {st} |")
    h = s["healthz"]
    procs = ", ".join(f"{p['role']} {p['vm_hwm_mib']:.0f}" for p in mem["processes"])
    lines += ["",
              f"- /healthz during the load (separate process, every {h['interval_s']:g} s): "
              f"p50 {fmt(h['p50_ms'], 2)} ms, p99 {fmt(h['p99_ms'], 2)} ms, max "
              f"{fmt(h['max_ms'], 2)} ms, {h['samples']} samples, statuses {h['statuses']}",
              f"- peak RSS: VmHWM summed over serving process(es) "
              f"{mem['workers_vm_hwm_sum_mib']:.0f} MiB (all processes: {procs} MiB); peak "
              f"of sampled summed worker RSS {mem['peak_sampled_workers_rss_mib']:.0f} MiB",
              f"- CPU s during the load: workers {s['worker_cpu_s']}, load client "
              f"{s['client_cpu_s']} (of {s['seconds'] * (os.cpu_count() or 1):.0f} available); "
              f"whole machine {s['machine_cpu_s']}",
              f"- server log: {s['server_log']['tracebacks']} traceback(s), "
              f"{s['server_log']['workers_died']} worker death(s); warm-up problems "
              f"{s['warmup_problems'] or 'none'}"]
    available = s["seconds"] * (os.cpu_count() or 1)
    other = s["machine_cpu_s"].get("other", 0.0)
    if other > 0.1 * available:
        lines.append(f"- **caution:** other processes on the machine used {other:.0f} CPU s "
                     f"({100 * other / available:.0f} % of the machine) during this load; "
                     "throughput and latencies are lower / higher than on a quiet machine")
    cpu = [v for v in s["worker_cpu_s"] if math.isfinite(v)]
    if len(cpu) > 1 and max(cpu) > 0 and min(cpu) < 0.2 * max(cpu):
        lines.append(f"- **imbalance:** worker CPU seconds {s['worker_cpu_s']}: the "
                     "connections were accepted by (nearly) one worker, which served them "
                     "all; the other idled")
    return "\n".join(lines) + "\n"


def memory_table(m: dict[str, Any]) -> str:
    lines = [f"### Memory over {m['seconds']:.0f} s of distinct fields (cache "
             f"{m['cache_bytes'] / MB:g} MB, field cache {m['field_cache_bytes'] / MB:g} MB)",
             "",
             "| time s | requests done | fields | RSS MB | accounted cache MB (roadmaps / arcs "
             "/ trees / fields) | RSS - RSS at 0 s - accounted, MB | entries (roadmaps / arcs "
             "/ trees / fields) |",
             "|---|---|---|---|---|---|---|"]
    rss0 = m["rows"][0]["rss_mb"] if m["rows"] else 0.0
    for r in m["rows"]:
        c = r["caches"]
        names = ("roadmaps", "arcs", "trees", "fields")
        acc = " / ".join(fmt(c.get(n, {}).get("bytes", math.nan) / MB) for n in names) \
            if c else "-"
        ent = " / ".join(fmt(int(c.get(n, {}).get("entries", 0))) for n in names) if c else "-"
        total = sum(c.get(n, {}).get("bytes", 0.0) for n in names) / MB if c else math.nan
        lines.append(f"| {r['t_s']:.1f} | {r['requests']} | {r['fields']} | "
                     f"{r['rss_mb']:.1f} | {acc} | {r['rss_mb'] - rss0 - total:.0f} | {ent} |")
    lines += ["",
              f"- {m['progress']['fields']} fields uploaded, {m['progress']['plans']} plans "
              f"({m['fields_per_s']} fields/s); statuses {m['statuses']}; upload p50 "
              f"{fmt(m['upload_p50_ms'])} ms, plan p50 {fmt(m['plan_p50_ms'])} ms, p99 "
              f"{fmt(m['plan_p99_ms'])} ms",
              f"- RSS slope over the second half: {fmt(m['slope_second_half_mb_per_min'], 2)} "
              f"MB/min (first half {fmt(m['slope_first_half_mb_per_min'], 2)} MB/min); "
              f"second-half RSS {fmt(m['rss_second_half_min_mb'])} to "
              f"{fmt(m['rss_second_half_max_mb'])} MB; peak VmHWM "
              f"{m['memory']['workers_vm_hwm_sum_mib']:.0f} MiB",
              f"- server log: {m['server_log']['tracebacks']} traceback(s)"]
    return "\n".join(lines) + "\n"


def verdict(m: dict[str, Any]) -> str:
    s = m["slope_second_half_mb_per_min"]
    budget = (m["cache_bytes"] + m["field_cache_bytes"]) / MB
    hi = m["rss_second_half_max_mb"] or math.nan
    flat = s is not None and abs(s) < 10.0
    text = (f"RSS {'stays flat' if flat else 'does NOT stay flat'} over the second half "
            f"({fmt(s, 2)} MB/min; |slope| < 10 MB/min counted as flat). Second-half RSS peaks "
            f"at {hi:.0f} MB against configured cache budgets of {budget:.0f} MB "
            f"({hi / budget:.1f}x).")
    rows = [r for r in m["rows"] if r["caches"]]
    if rows:
        last, rss0 = rows[-1], m["rows"][0]["rss_mb"]
        accounted = sum(c.get("bytes", 0.0) for c in last["caches"].values()) / MB
        text += (f" At the end the caches account for {accounted:.0f} MB, while RSS is "
                 f"{last['rss_mb'] - rss0:.0f} MB above its value at the start: "
                 f"{last['rss_mb'] - rss0 - accounted:.0f} MB are held outside the caches' "
                 "accounting.")
    return text


def write_reports(results: dict[str, Any], stem: Path) -> None:
    stem.parent.mkdir(parents=True, exist_ok=True)
    Path(f"{stem}.json").write_text(json.dumps(results, indent=2) + "\n")
    meta = results["meta"]
    parts = [f"# crowdpath load benchmark ({meta['mode']})", "",
             f"`{meta['command']}`, {meta['date']}, {meta['total_s']:.0f} s in all. "
             f"Machine: {meta['cpus']} CPUs, {meta['platform']}; client and server share them. "
             f"Commit {meta['commit'][:10]}{' (core/service modified)' if meta['dirty'] else ''}."
             , "",
             "Mix weights: " + ", ".join(f"{k} {v:g}" for k, v in meta["weights"].items())
             + f". Uploads: new distinct {UPLOAD_GRID} x {UPLOAD_GRID} fields; cold plans: new "
             f"random start and goal on a {MIX_SAMPLES}-sample roadmap of a preloaded "
             f"{BASE_GRID} x {BASE_GRID} field; warm plans: random start, one of "
             f"{WARM_GOALS} goals planned before; matrix: {MATRIX_SIDE} x {MATRIX_SIDE} new "
             "random points. Two tenants, half the clients each. Latencies are client-side, "
             "of 2xx answers. 503 = intended back-pressure; errors = any other non-2xx or "
             "transport error. Server settings otherwise default (heavy pool 2 threads + "
             "16 queued per worker).", ""]
    for s in results["mixed"].values():
        parts.append(mixed_table(s))
    if "memory" in results:
        parts.append(memory_table(results["memory"]))
        parts.append("**Verdict:** " + verdict(results["memory"]) + "\n")
    Path(f"{stem}.md").write_text("\n".join(parts))


def git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                              timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="short phases (about 90 s)")
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--no-2w", dest="two_workers", action="store_false",
                        help="skip the 2-worker mixed load")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--mix", default=None, metavar="KIND=W,...",
                        help="diagnostic: other mix weights, e.g. upload=1 or warm_plan=1")
    parser.add_argument("--no-memory", dest="memory", action="store_false",
                        help="diagnostic: skip the memory part")
    parser.add_argument("--out", default=str(RESULTS / "load"), metavar="PATH_STEM",
                        help="diagnostic runs: write PATH_STEM.json and .md elsewhere "
                        "(default bench/results/load)")
    args = parser.parse_args(argv)
    if args.mix:
        try:
            given = {k: float(v) for k, v in (i.split("=") for i in args.mix.split(","))}
        except ValueError:
            parser.error("--mix takes KIND=WEIGHT pairs separated by commas")
        if not set(given) <= set(KINDS) or sum(given.values()) <= 0:
            parser.error(f"--mix kinds are {', '.join(KINDS)}, with a positive total")
        WEIGHTS.clear()
        WEIGHTS.update({k: given.get(k, 0.0) for k in KINDS})
    if not 1 <= args.clients <= 64:
        parser.error("--clients must be in 1..64")

    def on_term(signum, frame):
        raise SystemExit(128 + signum)
    signal.signal(signal.SIGTERM, on_term)

    quick = args.quick
    mix_s = 15.0 if quick else 60.0
    mix2_s = 10.0 if quick else 30.0
    mem_s = 40.0 if quick else 180.0
    row_every = 4.0 if quick else 15.0
    began = time.perf_counter()
    results: dict[str, Any] = {"meta": {
        "mode": "quick" if quick else "full",
        "command": "bench/load_bench.py" + (" --quick" if quick else ""),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"), "cpus": os.cpu_count(),
        "platform": platform.platform(), "commit": git("rev-parse", "HEAD"),
        "dirty": bool(git("status", "--porcelain", "--", "core", "service")),
        "clients": args.clients}, "mixed": {}}
    servers: list[Server] = []
    keys, keys_env = api_keys()
    try:
        with tempfile.TemporaryDirectory(prefix="crowdpath-load-") as tmp:
            scratch = Path(tmp)
            try:
                results["mixed"]["1w"] = mixed_phase("1w", 1, mix_s, args.clients, keys,
                                                     keys_env, scratch, args.seed, {}, servers)
                if args.two_workers and not quick:  # connections opened at once
                    results["mixed"]["2w"] = mixed_phase("2w", 2, mix2_s, args.clients, keys,
                                                         keys_env, scratch, args.seed + 1, {},
                                                         servers)
                if args.two_workers:  # connections opened 0.25 s apart
                    results["mixed"]["2w-staggered"] = mixed_phase(
                        "2w-staggered", 2, mix2_s, args.clients, keys, keys_env, scratch,
                        args.seed + 2, {}, servers, stagger=0.25)
                if args.memory:
                    results["memory"] = memory_phase(mem_s, row_every, keys, keys_env,
                                                     scratch, args.seed, servers)
            finally:
                for s in servers:
                    s.stop()
    finally:
        for s in servers:
            s.stop()
    results["meta"]["total_s"] = round(time.perf_counter() - began, 1)
    results["meta"]["weights"] = dict(WEIGHTS)
    stem = Path(args.out)
    write_reports(results, stem)
    if "memory" in results:
        print("**Verdict:** " + verdict(results["memory"]))
    print(f"wrote {stem}.json and {stem}.md "
          f"({results['meta']['total_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
