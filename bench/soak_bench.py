"""Soak with faults: a mixed load on 2 replicas behind HAProxy on one PostgreSQL store while
replicas are SIGKILLed and restarted (and PostgreSQL restarted once).

Run from the repository root (not part of ``make test``)::

    .venv/bin/python bench/soak_bench.py                 # 10 minutes, a kill every 60 s
    .venv/bin/python bench/soak_bench.py --quick         # 1 minute, one kill
    .venv/bin/python bench/soak_bench.py --minutes 30 --restart-every 90 --clients 6

The harness is the replica tests' (``tests/service/replicas.py``: uvicorn replicas, each in
its own process, and HAProxy running ``deploy/haproxy.cfg`` rewritten for loopback, here
with an ``X-Served-By`` header) on a throwaway PostgreSQL server
(``tests/postgres_cluster.py``). The replicas have API keys for two tenants (``alpha``,
``beta``) and a metrics key, and small caches (``--cache-mb``, 256 MiB for roadmaps, arc
costs and trees, a quarter of it for fields) so that they fill within a replica's lifetime
between kills.

Load: ``--clients`` threads (tenants alternate), each a closed loop through HAProxy over
its own kept-alive connection, choosing among: uploads of new fields, cold plans (new start
and goal, sometimes a new roadmap size), warm plans (a plan answered before, repeated),
batches (POST .../plans, 4 pairs), small matrices (3 x 3), explicit roadmap builds (POST
.../roadmaps, polled to ``ready``; a status that vanished with a killed replica is asked
for again by POSTing the build again, as a client would) and estimates from tracks (POST
/v1/fields:estimate). Requests that fail are not retried by the client (except the build
re-POST above): what is counted is what HAProxy let through.

Faults: every ``--restart-every`` s one replica (``r0``, ``r1`` alternately) is SIGKILLed
and, ``--down`` s later, started again (HAProxy is told its new port). Every other kill is
made mid-build: a large roadmap build is started on a field that hashes to the victim, and
the kill comes while it is ``building``; its poller then reports how the build ended. Once,
half-way, PostgreSQL is restarted (``pg_ctl stop -m fast`` + start; skipped with
``--no-pg-restart`` and in ``--quick``).

Reported: requests and errors by kind (status + problem ``code``, or the transport error)
per operation; errors within ``--window`` s of a fault (from its start to ``--window`` s
after the replica or database is back) vs. outside; latency p50/p90/p99/max per operation
(2xx only; builds: POST to ``ready``); resident memory (VmRSS) of each replica and of its
build workers every 5 s and its slope in MB/min over the second half of the run, fitted
within each process's lifetime (restarts reset memory); build workers that outlived their
killed replica; and whether every acknowledged upload (201/200, uploads and estimates) is
still readable at the end (GET each through HAProxy: must be 100 %). The load average of
the machine (shared with others) is recorded. Writes ``bench/results/soak.json`` and
``bench/results/soak.md`` (also printed); ``--out DIR`` writes elsewhere.

Only 127.0.0.1 is contacted; every loop is bounded in time; every process started is killed
at the end (replicas by pid, HAProxy by process group, orphaned build workers by pid), also
on errors and Ctrl-C.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import math
import os
import platform
import random
import shutil
import signal
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from http_bench import pct, source_revision
from procfs import children_of, cmdline, proc_status

from tests.postgres_cluster import PostgresCluster
from tests.service.conftest import field_body
from tests.service.replicas import Cluster

RESULTS = ROOT / "bench" / "results"
REPLICAS = 2
TENANTS = ("alpha", "beta")
KEYS = {t: f"soak-{t}-key" for t in TENANTS}
METRICS_KEY = "soak-metrics-key"
#: Roadmap sizes of plans, batches and matrices (a new size on a field builds a roadmap).
PLAN_SAMPLES = (400, 600)
#: Roadmap sizes of the load's explicit builds (a second or so each here).
BUILD_SAMPLES = (1500, 2500)
#: The mid-build fault's roadmap: large enough to be still building when the kill comes.
FAULT_BUILD_SAMPLES = 30_000
FIELD_SHAPE = (21, 21)
#: Operation mix (weights).
MIX = {"upload": 8, "cold_plan": 20, "warm_plan": 35, "batch": 10, "matrix": 10,
       "build": 5, "estimate": 4, "read": 8}
TIMEOUT = httpx.Timeout(60.0, connect=5.0)
#: Idle connections are dropped before HAProxy's keep-alive timeout (5 s) closes them.
LIMITS = httpx.Limits(keepalive_expiry=3.0)
BUILD_POLL = 0.2
BUILD_DEADLINE = 120.0
#: Seconds after the run's end a client still follows its build.
DRAIN = 3.0
MEMORY_EVERY = 5.0
MB = 1024.0


def replica_env(cache_mb: int) -> dict[str, str]:
    grants = {hashlib.sha256(k.encode()).hexdigest(): {"tenant": t, "role": "read-write"}
              for t, k in KEYS.items()}
    grants[hashlib.sha256(METRICS_KEY.encode()).hexdigest()] = {"tenant": "ops",
                                                                "role": "metrics"}
    return {"CROWDPATH_API_KEYS": json.dumps(grants), "CROWDPATH_LOG_LEVEL": "warning",
            "CROWDPATH_DATABASE_WAIT_SECONDS": "3", "CROWDPATH_REQUEST_TIMEOUT": "60",
            "CROWDPATH_DEFAULT_SAMPLES": str(PLAN_SAMPLES[0]),
            "CROWDPATH_CACHE_BYTES": str(cache_mb << 20),
            "CROWDPATH_FIELD_CACHE_BYTES": str(max(16, cache_mb // 4) << 20)}


# -- what happened ----------------------------------------------------------------------------
@dataclass
class Outcome:
    op: str
    tenant: str
    began: float
    ended: float
    status: int | None  # None: transport error
    kind: str  # "ok", "404 not_found", "502 -", "conn: ReadError", ...
    served_by: str | None = None
    detail: str = ""  # the start of an error answer's body (a problem's detail)


@dataclass
class Fault:
    what: str  # "kill r0", "kill r1 mid-build", "postgres restart"
    began: float
    ended: float | None = None  # back up (HAProxy sees the replica UP / database accepts)
    detail: dict[str, Any] = field(default_factory=dict)


class State:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.outcomes: list[Outcome] = []
        self.acked: dict[str, tuple[str, str]] = {}  # field id -> (tenant, op)
        self.fields: dict[str, list[str]] = {t: [] for t in TENANTS}
        self.plans: dict[str, list[tuple[str, dict]]] = {t: [] for t in TENANTS}
        self.builds: list[dict[str, Any]] = []
        self.faults: list[Fault] = []
        self.memory: list[dict[str, Any]] = []
        self.worker_pids: set[int] = set()  # build workers seen (to clean up orphans)
        self.errors: list[str] = []
        self.stop = threading.Event()

    def add(self, o: Outcome) -> None:
        with self.lock:
            self.outcomes.append(o)


def kind_of(r: httpx.Response) -> str:
    if r.status_code < 400:
        return "ok"
    code = "-"
    if "json" in r.headers.get("content-type", ""):
        try:
            code = r.json().get("code") or "-"
        except ValueError:
            code = "unparsable"
    return f"{r.status_code} {code}"


def send(state: State, client: httpx.Client, op: str, tenant: str, method: str, url: str,
         **kwargs) -> httpx.Response | None:
    began = time.monotonic()
    try:
        r = client.request(method, url, **kwargs)
    except httpx.HTTPError as exc:
        state.add(Outcome(op, tenant, began, time.monotonic(), None,
                          f"conn: {type(exc).__name__}"))
        return None
    state.add(Outcome(op, tenant, began, time.monotonic(), r.status_code, kind_of(r),
                      r.headers.get("x-served-by"),
                      r.text[:200] if r.status_code >= 400 else ""))
    return r


# -- the load ---------------------------------------------------------------------------------
def point(rng: random.Random) -> list[float]:
    return [round(rng.uniform(0.5, 9.5), 3), round(rng.uniform(0.5, 9.5), 3)]


def tracks(rng: random.Random, n: int = 6) -> list[dict]:
    out = []
    for i in range(n):
        x0, y0 = rng.uniform(1, 9), rng.uniform(1, 9)
        vx, vy = rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8)
        t = [round(0.4 * k, 2) for k in range(15)]
        out.append({"id": i, "t": t,
                    "x": [round(min(9.9, max(0.1, x0 + vx * s)), 3) for s in t],
                    "y": [round(min(9.9, max(0.1, y0 + vy * s)), 3) for s in t]})
    return out


class Client:
    def __init__(self, index: int, base: str, state: State, serial: itertools.count,
                 think: float) -> None:
        self.tenant = TENANTS[index % len(TENANTS)]
        self.rng = random.Random(1000 + index)
        self.state, self.serial, self.think = state, serial, think
        self.http = httpx.Client(base_url=base, timeout=TIMEOUT, limits=LIMITS,
                                 headers={"authorization": f"Bearer {KEYS[self.tenant]}"})

    def send(self, op: str, method: str, url: str, **kwargs) -> httpx.Response | None:
        return send(self.state, self.http, op, self.tenant, method, url, **kwargs)

    def ack(self, fid: str, op: str) -> None:
        with self.state.lock:
            self.state.acked[fid] = (self.tenant, op)
            self.state.fields[self.tenant].append(fid)

    def run(self, deadline: float) -> None:
        self.deadline = deadline
        try:
            with self.http:
                self.upload()
                while time.monotonic() < deadline and not self.state.stop.is_set():
                    with self.state.lock:
                        fields = list(self.state.fields[self.tenant])
                        plans = list(self.state.plans[self.tenant])
                    op = self.rng.choices(list(MIX), list(MIX.values()))[0]
                    if not fields:
                        op = "upload"
                    elif op == "warm_plan" and not plans:
                        op = "cold_plan"
                    getattr(self, op)(fields, plans) if op != "upload" else self.upload()
                    if self.think:
                        time.sleep(self.think)
        except BaseException as exc:  # reported, not lost in the thread
            self.state.errors.append(f"client {self.tenant}: {type(exc).__name__}: {exc}")

    def upload(self, *_: Any) -> None:
        n = next(self.serial)
        body = field_body(("blob", "vortex", "uniform")[n % 3], FIELD_SHAPE,
                          scale=1.0 + n / 997.0, name=f"soak {self.tenant} {n}")
        r = self.send("upload", "POST", "/v1/fields", json=body)
        if r is not None and r.status_code in (200, 201):
            self.ack(r.json()["id"], "upload")

    def estimate(self, *_: Any) -> None:
        body = {"tracks": tracks(self.rng), "cell_size": 0.5, "bandwidth": 0.8,
                "bounds": [0.0, 0.0, 10.0, 10.0], "name": f"soak estimate {next(self.serial)}"}
        r = self.send("estimate", "POST", "/v1/fields:estimate", json=body)
        if r is not None and r.status_code in (200, 201):
            self.ack(r.json()["id"], "estimate")

    def read(self, fields: list[str], _plans: Any) -> None:
        self.send("read", "GET", f"/v1/fields/{self.rng.choice(fields)}")

    def cold_plan(self, fields: list[str], _plans: Any) -> None:
        fid = self.rng.choice(fields)
        body = {"start": point(self.rng), "goal": point(self.rng),
                "roadmap": {"samples": self.rng.choice(PLAN_SAMPLES)}}
        r = self.send("cold_plan", "POST", f"/v1/fields/{fid}/plan", json=body)
        if r is not None and r.status_code == 200:
            with self.state.lock:
                self.state.plans[self.tenant].append((fid, body))

    def warm_plan(self, _fields: Any, plans: list[tuple[str, dict]]) -> None:
        fid, body = self.rng.choice(plans)
        self.send("warm_plan", "POST", f"/v1/fields/{fid}/plan", json=body)

    def batch(self, fields: list[str], _plans: Any) -> None:
        fid = self.rng.choice(fields)
        goal = point(self.rng)
        body = {"pairs": [{"start": point(self.rng), "goal": goal} for _ in range(4)],
                "roadmap": {"samples": self.rng.choice(PLAN_SAMPLES)}}
        self.send("batch", "POST", f"/v1/fields/{fid}/plans", json=body)

    def matrix(self, fields: list[str], _plans: Any) -> None:
        fid = self.rng.choice(fields)
        body = {"starts": [point(self.rng) for _ in range(3)],
                "goals": [point(self.rng) for _ in range(3)],
                "roadmap": {"samples": self.rng.choice(PLAN_SAMPLES)}}
        self.send("matrix", "POST", f"/v1/fields/{fid}/matrix", json=body)

    def build(self, fields: list[str], _plans: Any) -> None:
        fid = self.rng.choice(fields)
        spec = {"samples": self.rng.choice(BUILD_SAMPLES), "seed": self.rng.randrange(1 << 20)}
        record = follow_build(self.state, self.http, self.tenant, fid, spec, "build",
                              run_ends=self.deadline)
        with self.state.lock:
            self.state.builds.append(record)


def follow_build(state: State, http: httpx.Client, tenant: str, fid: str, spec: dict,
                 op: str, started: threading.Event | None = None,
                 run_ends: float = math.inf) -> dict[str, Any]:
    """POST a build and poll its status until ready or failed (bounded). A status that is
    gone (404: its replica was killed before the build was shared), failed with
    ``build_lost`` (its replica was killed and the claim lapsed) or unreachable makes the
    build be POSTed again, as a client would. Returns what happened."""
    began = time.monotonic()
    record: dict[str, Any] = {"op": op, "tenant": tenant, "field": fid, "spec": spec,
                              "posts": 0, "statuses": Counter(), "result": None}
    href = None
    while time.monotonic() - began < BUILD_DEADLINE and not state.stop.is_set():
        if time.monotonic() > run_ends + DRAIN:
            record["result"] = "run ended"
            break
        if href is None:
            record["posts"] += 1
            r = send(state, http, f"{op}_post", tenant, "POST", f"/v1/fields/{fid}/roadmaps",
                     json=spec)
            if r is None or r.status_code != 202:
                record["statuses"][f"post {r.status_code if r is not None else 'conn'}"] += 1
                if r is not None and r.status_code < 500 and r.status_code not in (404, 429):
                    record["result"] = f"refused {kind_of(r)}"
                    break
                time.sleep(1.0)
                continue
            job = r.json()
            href = job["href"]
            record.setdefault("served_by", []).append(r.headers.get("x-served-by"))
        else:
            time.sleep(BUILD_POLL)
            r = send(state, http, f"{op}_status", tenant, "GET", href)
            if r is None or r.status_code != 200:
                record["statuses"][f"get {r.status_code if r is not None else 'conn'}"] += 1
                if r is None or r.status_code == 404:
                    href = None  # POST again: the same parameters are the same build
                else:
                    time.sleep(0.5)
                continue
            job = r.json()
        record["statuses"][job["status"]] += 1
        if started is not None and job["status"] == "building":
            started.set()
        if job["status"] == "ready":
            record["result"] = "ready"
            break
        if job["status"] == "failed":
            code = (job.get("error") or {}).get("code")
            if code == "build_lost":  # its replica was killed: ask again, as it says
                record["statuses"]["failed build_lost"] += 1
                href = None
                continue
            record["result"] = f"failed {code}"
            break
    record["seconds"] = time.monotonic() - began
    record["result"] = record["result"] or "gave up"
    record["statuses"] = dict(record["statuses"])
    if record["result"] == "run ended":
        pass
    elif record["result"] == "ready":
        state.add(Outcome(op, tenant, began, time.monotonic(), 200, "ok"))
    else:
        state.add(Outcome(op, tenant, began, time.monotonic(), None, record["result"]))
    return record


# -- faults -----------------------------------------------------------------------------------
def field_on(cluster: Cluster, http: httpx.Client, victim: str, serial: itertools.count
             ) -> str | None:
    """A new field (tenant alpha) whose requests HAProxy sends to ``victim``."""
    for _ in range(30):
        n = next(serial)
        body = field_body("blob", FIELD_SHAPE, scale=1.0 + n / 997.0, name=f"soak fault {n}")
        r = http.post("/v1/fields", json=body)
        if r.status_code not in (200, 201):
            continue
        fid = r.json()["id"]
        if http.get(f"/v1/fields/{fid}").headers.get("x-served-by") == victim:
            return fid
    return None


def faults(cluster: Cluster, pg: PostgresCluster, state: State, args, t0: float,
           deadline: float, serial: itertools.count) -> None:
    try:
        http = httpx.Client(base_url=cluster.url, timeout=TIMEOUT,
                            headers={"authorization": f"Bearer {KEYS['alpha']}"})
        names = list(cluster.replicas)
        pg_at = t0 + (args.minutes * 60) / 2 + args.restart_every / 2 if args.pg_restart else None
        count = 0
        next_kill = t0 + args.restart_every if args.restart_every > 0 else math.inf
        while not state.stop.is_set():
            now = time.monotonic()
            if pg_at is not None and now >= pg_at:
                pg_at = None
                postgres_restart(pg, state)
                continue
            if now >= next_kill:
                if now + args.down + 15 > deadline:  # no fault the run cannot see recover
                    next_kill = math.inf
                    continue
                victim = names[count % len(names)]
                kill_restart(cluster, state, victim, http, serial, mid_build=count % 2 == 1,
                             down=args.down, deadline=deadline)
                count += 1
                if args.faults and count >= args.faults:
                    next_kill = math.inf
                else:
                    next_kill = max(next_kill + args.restart_every, time.monotonic() + 5)
                continue
            if now > deadline:
                return
            time.sleep(0.1)
    except BaseException as exc:
        state.errors.append(f"faults: {type(exc).__name__}: {exc}")


def kill_restart(cluster: Cluster, state: State, victim: str, http: httpx.Client,
                 serial: itertools.count, mid_build: bool, down: float,
                 deadline: float) -> None:
    fault = Fault(f"kill {victim}" + (" mid-build" if mid_build else ""), 0.0)
    builder: threading.Thread | None = None
    if mid_build:
        fid = field_on(cluster, http, victim, serial)
        building = threading.Event()
        if fid is not None:
            spec = {"samples": FAULT_BUILD_SAMPLES, "seed": next(serial)}

            def follow() -> None:
                record = follow_build(state, http, "alpha", fid, spec, "fault_build", building,
                                      run_ends=deadline)
                with state.lock:
                    state.builds.append(record)
                fault.detail["build"] = {k: record[k] for k in (
                    "result", "seconds", "posts", "statuses", "served_by")}

            builder = threading.Thread(target=follow, daemon=True)
            builder.start()
            fault.detail["building_at_kill"] = building.wait(30)
            time.sleep(0.5)
        else:
            fault.detail["building_at_kill"] = False
            fault.detail["note"] = "no field hashed to the victim"
    server = cluster.replicas[victim]
    workers = children_of(server.pid) if server.pid else []
    fault.detail["workers_at_kill"] = len(workers)
    with state.lock:
        state.worker_pids.update(workers)
    fault.began = time.monotonic()
    with state.lock:
        state.faults.append(fault)
    cluster.kill(victim)
    time.sleep(down)
    cluster.restart(victim)
    cluster.haproxy.wait_up([victim], seconds=60)
    fault.ended = time.monotonic()
    fault.detail["orphan_workers_after"] = [p for p in workers if Path(f"/proc/{p}").exists()
                                            and "python" in cmdline(p)]


def postgres_restart(pg: PostgresCluster, state: State) -> None:
    fault = Fault("postgres restart", time.monotonic())
    with state.lock:
        state.faults.append(fault)
    pg.stop("fast")
    fault.detail["stopped_s"] = time.monotonic() - fault.began
    pg.start()
    pg.wait_ready()
    fault.ended = time.monotonic()


# -- memory -----------------------------------------------------------------------------------
def sample_memory(cluster: Cluster, state: State, t0: float) -> None:
    while not state.stop.wait(MEMORY_EVERY):
        now = time.monotonic()
        row: dict[str, Any] = {"t": round(now - t0, 1), "load1": os.getloadavg()[0]}
        for name, server in list(cluster.replicas.items()):
            pid = server.pid
            if pid is None:
                continue
            rss = proc_status(pid).get("VmRSS")
            if rss is None:
                continue
            kids = children_of(pid)
            with state.lock:
                state.worker_pids.update(kids)
            row[name] = {"pid": pid, "rss_mb": rss / MB,
                         "workers_mb": sum(proc_status(k).get("VmRSS", 0) for k in kids) / MB,
                         "workers": len(kids)}
        with state.lock:
            state.memory.append(row)


def slope_within_processes(points: list[tuple[int, float, float]]) -> float | None:
    """MB/min of a pooled fit with one intercept per process: (pid, t s, MB) points."""
    by_pid: dict[int, list[tuple[float, float]]] = defaultdict(list)
    for pid, t, mb in points:
        by_pid[pid].append((t, mb))
    num = den = 0.0
    for pts in by_pid.values():
        if len(pts) < 3:
            continue
        t = np.array([p[0] for p in pts])
        y = np.array([p[1] for p in pts])
        num += float(((t - t.mean()) * (y - y.mean())).sum())
        den += float(((t - t.mean()) ** 2).sum())
    return 60.0 * num / den if den > 0 else None


def memory_summary(state: State, run_seconds: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    half = run_seconds / 2
    names = sorted({k for row in state.memory for k in row if k.startswith("r")})
    for name in names:
        rows = [(row["t"], row[name]) for row in state.memory if name in row]
        late = [(v["pid"], t, v["rss_mb"]) for t, v in rows if t >= half]
        late_w = [(v["pid"], t, v["workers_mb"]) for t, v in rows if t >= half]
        out[name] = {
            "processes": len({v["pid"] for _, v in rows}),
            "rss_mb_first": rows[0][1]["rss_mb"] if rows else None,
            "rss_mb_last": rows[-1][1]["rss_mb"] if rows else None,
            "rss_mb_max": max((v["rss_mb"] for _, v in rows), default=None),
            "workers_mb_max": max((v["workers_mb"] for _, v in rows), default=None),
            "slope_mb_per_min_second_half": slope_within_processes(late),
            "workers_slope_mb_per_min_second_half": slope_within_processes(late_w),
        }
    return out


# -- the end ----------------------------------------------------------------------------------
def verify_uploads(base: str, state: State) -> dict[str, Any]:
    """GET every acknowledged field through HAProxy (with its tenant's key, 4 at a time),
    each retried on 502/503/504/transport errors for up to 20 s."""
    from concurrent.futures import ThreadPoolExecutor

    clients = {t: httpx.Client(base_url=base, timeout=TIMEOUT,
                               headers={"authorization": f"Bearer {k}"})
               for t, k in KEYS.items()}

    def read(item: tuple[str, tuple[str, str]]) -> dict[str, Any] | None:
        fid, (tenant, op) = item
        status: Any = None
        until = time.monotonic() + 20
        while time.monotonic() < until:
            try:
                status = clients[tenant].get(f"/v1/fields/{fid}").status_code
            except httpx.HTTPError as exc:
                status = type(exc).__name__
            if status not in (502, 503, 504) and not isinstance(status, str):
                break
            time.sleep(0.5)
        return None if status == 200 else {"id": fid, "tenant": tenant, "op": op,
                                            "status": status}

    try:
        with ThreadPoolExecutor(4) as pool:
            missing = [m for m in pool.map(read, sorted(state.acked.items())) if m]
    finally:
        for c in clients.values():
            c.close()
    total = len(state.acked)
    return {"acknowledged": total, "readable": total - len(missing), "missing": missing,
            "percent": 100.0 * (total - len(missing)) / total if total else math.nan}


def near_fault(o: Outcome, faults: list[Fault], window: float) -> bool:
    for f in faults:
        end = (f.ended if f.ended is not None else math.inf) + window
        if o.ended >= f.began and o.began <= end:
            return True
    return False


def summarize(state: State, window: float) -> dict[str, Any]:
    ops: dict[str, Any] = {}
    by_op: dict[str, list[Outcome]] = defaultdict(list)
    for o in state.outcomes:
        by_op[o.op].append(o)
    for op, items in sorted(by_op.items()):
        ok = [1e3 * (o.ended - o.began) for o in items if o.kind == "ok"]
        errors = Counter(o.kind for o in items if o.kind != "ok")
        near = Counter(o.kind for o in items if o.kind != "ok" and near_fault(o, state.faults,
                                                                                 window))
        ops[op] = {"requests": len(items), "ok": len(ok),
                   "errors": dict(errors), "errors_near_fault": dict(near),
                   "errors_outside": dict(errors - near),
                   "p50_ms": pct(ok, 50), "p90_ms": pct(ok, 90), "p99_ms": pct(ok, 99),
                   "max_ms": max(ok, default=math.nan)}
    return ops


def render(res: dict[str, Any]) -> str:
    s = res["settings"]
    lines = [f"# Soak with faults: {s['minutes']:g} min, {REPLICAS} replicas behind HAProxy, "
             "one PostgreSQL store", "",
             f"{res['machine']['cpus']} CPUs (shared with other work: load average "
             f"{res['load_average']['start']:.1f} at the start, {res['load_average']['mean']:.1f}"
             f" mean, {res['load_average']['max']:.1f} max), {res['machine']['python']}; "
             f"commit {res['source']['commit'][:10]}"
             + (", service/core modified" if res["source"]["dirty"] else "") + ".",
             f"{s['clients']} clients (tenants {', '.join(TENANTS)}), think time "
             f"{s['think']:g} s; caches {s['cache_mb']} MiB per replica; a replica SIGKILLed every {s['restart_every']:g} s and "
             f"restarted {s['down']:g} s later; errors 'near a fault' end within "
             f"{s['window']:g} s after the replica/database is back.", "",
             "## Requests", "",
             "| operation | requests | ok | p50 ms | p90 ms | p99 ms | max ms | "
             "errors near a fault | errors outside |",
             "|---|---:|---:|---:|---:|---:|---:|---|---|"]
    for op, v in res["operations"].items():
        lines.append(f"| {op} | {v['requests']} | {v['ok']} | {v['p50_ms']:.1f} | "
                     f"{v['p90_ms']:.1f} | {v['p99_ms']:.1f} | {v['max_ms']:.1f} | "
                     f"{fmt(v['errors_near_fault'])} | {fmt(v['errors_outside'])} |")
    t = res["totals"]
    lines += ["", f"Total: {t['requests']} requests, {t['errors']} errors "
              f"({t['errors_near_fault']} near a fault, {t['errors_outside']} outside); "
              f"500s: {t['status_500']}.", "", "## Faults", "",
              "| at s | fault | back after s | detail |", "|---:|---|---:|---|"]
    for f in res["faults"]:
        back = f"{f['ended'] - f['began']:.1f}" if f["ended"] is not None else "never"
        lines.append(f"| {f['at']:.0f} | {f['what']} | {back} | {fmt(f['detail'])} |")
    lines += ["", "## Resident memory (VmRSS)", "",
              "Slope: MB/min fitted over the second half of the run within each process "
              "(one intercept per process, since every restart starts afresh).", "",
              "| replica | processes | first MB | last MB | max MB | slope MB/min | "
              "build workers max MB | workers slope MB/min |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, m in res["memory"].items():
        lines.append(f"| {name} | {m['processes']} | {num(m['rss_mb_first'])} | "
                     f"{num(m['rss_mb_last'])} | {num(m['rss_mb_max'])} | "
                     f"{num(m['slope_mb_per_min_second_half'], 2)} | "
                     f"{num(m['workers_mb_max'])} | "
                     f"{num(m['workers_slope_mb_per_min_second_half'], 2)} |")
    u = res["uploads"]
    lines += ["", "## Acknowledged uploads", "",
              f"{u['readable']} of {u['acknowledged']} acknowledged uploads and estimates "
              f"readable at the end ({u['percent']:.1f} %)."
              + (f" Missing: {u['missing'][:10]}" if u["missing"] else ""), ""]
    b = res["builds"]
    lines += ["## Explicit builds", "", f"Results: {fmt(b['results'])}; POSTed again after a "
              f"lost status: {b['reposted']}; orphaned build workers after kills: "
              f"{res['orphan_workers']}.", ""]
    p = res["phases"]
    lines += [f"Wall time: setup {p['setup_s']:.0f} s (PostgreSQL {p['postgres_s']:.0f} s), "
              f"load {res['run_seconds']:.0f} s "
              f"(drain {p['drain_s']:.0f} s), upload check {p['verify_s']:.0f} s.", ""]
    if res["harness_errors"]:
        lines += ["## Harness errors", "", *[f"- {e}" for e in res["harness_errors"]], ""]
    if res.get("replica_errors"):
        lines += ["## Errors in the replicas' logs", ""]
        lines += [f"```\n{e}\n```\n" for e in res["replica_errors"]]
    return "\n".join(lines)


def fmt(d: dict) -> str:
    return ", ".join(f"{k}: {v}" for k, v in d.items()) if d else "-"


def num(v: float | None, digits: int = 0) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


# -- main -------------------------------------------------------------------------------------
#: Characters of replica log kept around each error the soak reports.
ERROR_EXCERPT = 3000


def replica_errors(cluster: Cluster) -> list[str]:
    """Every traceback and ERROR line in the replicas' logs, with the lines after it (the
    logs are deleted with the soak's directory: a failure must carry its own evidence)."""
    found: list[str] = []
    for name, server in cluster.replicas.items():
        lines = server.log().splitlines()
        i = 0
        while i < len(lines):
            line = lines[i]
            if "Traceback (most recent call last)" in line or " ERROR " in line:
                # A traceback's message is the line before it.
                excerpt = "\n".join(lines[max(i - 1, 0):i + 60])[:ERROR_EXCERPT]
                found.append(f"{name}: {excerpt}")
                i += 60
            else:
                i += 1
    return found[:20]


def run(args, database: tuple[PostgresCluster, str] | None = None) -> dict[str, Any]:
    """The soak; ``database`` (a running server and the URL of an empty database on it)
    instead of a throwaway server of its own."""
    workdir = Path(tempfile.mkdtemp(prefix="crowdpath-soak-"))
    own_pg = database is None
    pg = PostgresCluster() if own_pg else database[0]
    cluster: Cluster | None = None
    state = State()
    phases: dict[str, float] = {}
    began = time.monotonic()
    try:
        if own_pg:
            pg.start()
            pg.wait_ready()
            import psycopg
            name = f"soak_{uuid.uuid4().hex[:8]}"
            with psycopg.connect(pg.url, autocommit=True) as conn:
                conn.execute(f'CREATE DATABASE "{name}"')
            url = pg.url.rsplit("/", 1)[0] + f"/{name}"
        else:
            url = database[1]
        phases["postgres_s"] = time.monotonic() - began
        cluster = Cluster(url, REPLICAS, workdir / "cluster", env=replica_env(args.cache_mb),
                          served_by_header=True).start()
        load_start = os.getloadavg()[0]
        phases["setup_s"] = time.monotonic() - began
        serial = itertools.count()
        t0 = time.monotonic()
        deadline = t0 + 60.0 * args.minutes
        clients = [Client(i, cluster.url, state, serial, args.think) for i in range(args.clients)]
        threads = [threading.Thread(target=c.run, args=(deadline,), daemon=True) for c in clients]
        threads.append(threading.Thread(target=faults, args=(
            cluster, pg, state, args, t0, deadline, serial), daemon=True))
        threads.append(threading.Thread(target=sample_memory, args=(cluster, state, t0),
                                        daemon=True))
        for t in threads:
            t.start()
        progress_at = t0
        while time.monotonic() < deadline:
            time.sleep(1.0)
            if time.monotonic() - progress_at >= 30:
                progress_at = time.monotonic()
                with state.lock:
                    n = len(state.outcomes)
                    bad = sum(o.kind != "ok" for o in state.outcomes)
                print(f"  {progress_at - t0:5.0f} s: {n} requests, {bad} errors, "
                      f"{len(state.faults)} faults, load {os.getloadavg()[0]:.1f}", flush=True)
        drain = time.monotonic()
        for t in threads[:-2]:
            t.join(BUILD_DEADLINE + 30)
        threads[-2].join(120)  # a fault under way finishes (the replica comes back)
        state.stop.set()
        threads[-1].join(10)
        run_seconds = time.monotonic() - t0
        phases["drain_s"] = time.monotonic() - drain
        verify = time.monotonic()
        uploads = verify_uploads(cluster.url, state)
        phases["verify_s"] = time.monotonic() - verify
        loads = [row["load1"] for row in state.memory] or [load_start]
        ops = summarize(state, args.window)
        errors = sum(sum(v["errors"].values()) for v in ops.values())
        near = sum(sum(v["errors_near_fault"].values()) for v in ops.values())
        res = {
            "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
            "source": source_revision(),
            "settings": {"minutes": args.minutes, "clients": args.clients, "think": args.think,
                         "restart_every": args.restart_every, "down": args.down,
                         "window": args.window, "pg_restart": args.pg_restart,
                         "faults": args.faults, "cache_mb": args.cache_mb, "mix": MIX, "plan_samples": PLAN_SAMPLES,
                         "build_samples": BUILD_SAMPLES,
                         "fault_build_samples": FAULT_BUILD_SAMPLES,
                         "field_shape": FIELD_SHAPE},
            "run_seconds": run_seconds, "phases": phases,
            "load_average": {"start": load_start, "mean": float(np.mean(loads)),
                             "max": float(max(loads)), "end": os.getloadavg()[0]},
            "operations": ops,
            "totals": {"requests": len(state.outcomes), "errors": errors,
                       "errors_near_fault": near, "errors_outside": errors - near,
                       "status_500": sum(o.status == 500 for o in state.outcomes),
                       "5xx_outside_fault": sum(
                           o.status is not None and o.status >= 500
                           and not near_fault(o, state.faults, args.window)
                           for o in state.outcomes)},
            "faults": [{"what": f.what, "at": f.began - t0, "began": f.began - t0,
                        "ended": None if f.ended is None else f.ended - t0,
                        "detail": f.detail} for f in state.faults],
            "memory": memory_summary(state, run_seconds),
            "memory_samples": state.memory,
            "uploads": uploads,
            "builds": {"results": dict(Counter(b["result"] for b in state.builds)),
                       "reposted": sum(b["posts"] > 1 for b in state.builds),
                       "fault_builds": [b for b in state.builds if b["op"] == "fault_build"]},
            "orphan_workers": sum(len(f.detail.get("orphan_workers_after", []))
                                  for f in state.faults),
            "harness_errors": state.errors,
            "replica_errors": replica_errors(cluster),
            "outcomes_5xx": [asdict(o) | {"began": o.began - t0, "ended": o.ended - t0}
                             for o in state.outcomes
                             if o.status is None or o.status >= 500][:200],
            "outcomes_4xx": [asdict(o) | {"began": o.began - t0, "ended": o.ended - t0}
                             for o in state.outcomes
                             if o.status is not None and 400 <= o.status < 500][:200],
        }
        return res
    finally:
        state.stop.set()
        if cluster is not None:
            cluster.close()
        for pid in sorted(state.worker_pids):  # build workers a SIGKILL left behind
            if Path(f"/proc/{pid}").exists() and "python" in cmdline(pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
        if own_pg:
            pg.destroy()
        shutil.rmtree(workdir, ignore_errors=True)


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--quick", action="store_true",
                    help="1 minute, one kill (30 s in), no PostgreSQL restart")
    ap.add_argument("--restart-every", type=float, default=60.0,
                    help="seconds between replica kills (0: none)")
    ap.add_argument("--down", type=float, default=3.0, help="seconds a killed replica stays down")
    ap.add_argument("--window", type=float, default=5.0,
                    help="errors ending within this many seconds after a fault ended count "
                         "as near it")
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--think", type=float, default=0.02, help="seconds between a client's "
                    "requests")
    ap.add_argument("--faults", type=int, default=0, help="stop after this many kills (0: "
                    "no limit)")
    ap.add_argument("--cache-mb", type=int, default=256, help="each replica's cache for "
                    "roadmaps, arc costs and trees (CROWDPATH_CACHE_BYTES; decoded fields get "
                    "a quarter): small, so that caches fill within a replica's lifetime "
                    "between kills and the memory slope shows growth beyond them")
    ap.add_argument("--no-pg-restart", dest="pg_restart", action="store_false")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    if args.quick:
        args.minutes, args.faults, args.pg_restart = 1.0, 1, False
        args.restart_every = min(args.restart_every, 25.0)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    res = run(args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "soak.json").write_text(json.dumps(res, indent=2, default=str) + "\n")
    text = render(res)
    (args.out / "soak.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
