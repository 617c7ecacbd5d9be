"""Replicas on one PostgreSQL store behind HAProxy: throughput, store loads, failover.

Run from the repository root (about 2-3 minutes; not part of ``make test``)::

    .venv/bin/python bench/replicas_bench.py [--seconds 10] [--connections 16]

It starts a throwaway PostgreSQL server (``tests/postgres_cluster.py``), three uvicorn
replicas on it and HAProxy running ``deploy/haproxy.cfg`` rewritten for loopback (the
harness of ``tests/service/replicas.py``; here the rewritten copy also names the answering
server in an ``X-Served-By`` header) and measures:

* warm plans/s through HAProxy with 1, 2 and 3 replicas in the backend (one HAProxy per
  row over the same replicas): 12 fields (200 x 200 grids, 5000-sample roadmaps), two fixed
  goals each, 64 plan bodies with different starts per field, every body planned once
  through HAProxy before the load so that the replica each field hashes to is warm. The
  load generator is ``wrk`` (one thread, a Lua script rotating over path + body pairs) if
  installed, else a bounded asyncio httpx loop (``bench/http_bench.run_httpx`` per field);
  which one ran is recorded. CPU seconds of each replica and of HAProxy are read from /proc.
* store load vs rebuild at 20,000 samples: a cold plan on replica A (builds), then the
  first plan on replica B for the same roadmap (loads it from PostgreSQL; B's build counter
  is checked), against a cold plan on B on a fresh field (builds). Each is the first
  request of its kind on that replica (arc costs and trees are never stored, so all three
  also integrate costs and grow trees).
* failover after SIGKILL: a field whose hash points at the victim replica (found through
  X-Served-By), warm there; two pollers through HAProxy (GET the field, and POST a plan of
  it) every 20 ms; the victim is SIGKILLed; reported: time from the kill to the first 2xx
  GET, to the first 200 plan (served by another replica, which loads the roadmap from the
  store), and until HAProxy's health check marks the victim DOWN; failed answers meanwhile.

Only 127.0.0.1 is contacted; every loop is bounded in count and time; every process is
killed at the end, also on errors and Ctrl-C. Writes ``bench/results/replicas.json`` and
``bench/results/replicas.md`` (also printed).
"""

from __future__ import annotations

import argparse
import statistics
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from http_bench import (
    WRK_LUA,
    field_body,
    finish_wrk,
    free_points,
    run_httpx,
    source_revision,
)
from procfs import cpu_seconds

from tests.postgres_cluster import PostgresCluster
from tests.service.conftest import metric
from tests.service.replicas import Cluster, HAProxy, build_count

RESULTS = ROOT / "bench" / "results"
REPLICAS = 3
LOAD_FIELDS = 12
LOAD_SAMPLES = 5000
BODIES_PER_FIELD = 64
STORE_SAMPLES = 20_000
POLL_INTERVAL = 0.02
FAILOVER_LIMIT = 30.0  # seconds: a poller gives up after this
REPLICA_ENV = {"CROWDPATH_LOG_LEVEL": "warning", "CROWDPATH_REQUEST_TIMEOUT": "120"}

LUA_PATHS = r"""
-- POST precomputed bodies (lines "path<TAB>json" of args[1]) in rotation; JSON summary.
local requests = {}
local index = 0

function init(args)
  local f = assert(io.open(args[1], "r"))
  for line in f:lines() do
    local tab = line:find("\t", 1, true)
    if tab then
      requests[#requests + 1] = wrk.format("POST", line:sub(1, tab - 1),
        {["Content-Type"] = "application/json"}, line:sub(tab + 1))
    end
  end
  f:close()
  index = math.random(#requests)
end

function request()
  index = index % #requests + 1
  return requests[index]
end
""" + WRK_LUA[WRK_LUA.index("function done"):]


def distinct_field(k: int) -> dict[str, Any]:
    """http_bench's field with its density scaled a little: a distinct id per ``k``."""
    body = field_body()
    body["density"] = np.round(np.asarray(body["density"]) * (1.0 + k / 100.0), 5).tolist()
    body["name"] = f"replicas bench {k}"
    return body


def check(r: httpx.Response, *ok: int) -> httpx.Response:
    if r.status_code not in (ok or (200,)):
        raise RuntimeError(f"{r.request.method} {r.request.url} -> {r.status_code}: "
                           f"{r.text[:300]}")
    return r


def requests_count(base: str) -> float:
    return metric(httpx.get(base + "/metrics", timeout=10).text, "crowdpath_request_seconds_count")


# -- throughput -------------------------------------------------------------------------------
def throughput(cluster: Cluster, fields: list[str], names: list[str], seconds: float,
               connections: int, workdir: Path) -> dict[str, Any]:
    """Warm plans/s through a new HAProxy whose backend has the replicas ``names``."""
    lbdir = workdir / f"lb-{len(names)}"
    lbdir.mkdir(exist_ok=True)
    proxy = HAProxy(lbdir, [(n, cluster.replicas[n].port) for n in names],
                    served_by_header=True).start()
    try:
        proxy.wait_up(names)
        rng = np.random.default_rng(7)
        pairs: list[tuple[str, dict]] = []
        for fid in fields:
            goals = free_points(rng, 2)
            starts = free_points(rng, BODIES_PER_FIELD)
            pairs += [(f"/v1/fields/{fid}/plan", {"start": s, "goal": goals[i % 2],
                                                  "roadmap": {"samples": LOAD_SAMPLES}})
                      for i, s in enumerate(starts)]
        rng.shuffle(pairs)
        served: dict[str, int] = {}
        with httpx.Client(base_url=proxy.url, timeout=120) as c:  # warm every body once
            for path, body in pairs:
                r = check(c.post(path, json=body))
                served[r.headers.get("x-served-by", "?")] = served.get(
                    r.headers.get("x-served-by", "?"), 0) + 1
        before = {n: requests_count(cluster.replicas[n].url) for n in names}
        cpu0 = {n: cpu_seconds(cluster.replicas[n].pid) for n in names}
        cpu0["haproxy"] = cpu_seconds(proxy.proc.pid)
        if shutil.which("wrk"):
            client = "wrk"
            lines = workdir / f"bodies-{len(names)}.tsv"
            lines.write_text("".join(f"{p}\t{json.dumps(b, separators=(',', ':'))}\n"
                                     for p, b in pairs))
            script = workdir / "paths.lua"
            script.write_text(LUA_PATHS)
            proc = subprocess.Popen(
                ["wrk", "-t1", "-c", str(connections), "-d", f"{int(round(seconds))}s",
                 "--timeout", "10s", "-s", str(script), proxy.url + "/", "--", str(lines)],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            load = finish_wrk(proc, connections, seconds + 60)
        else:  # one bounded httpx loop per field, the connections shared out
            client = "httpx"
            by_field: dict[str, list[dict]] = {}
            for p, b in pairs:
                by_field.setdefault(p, []).append(b)
            per = max(1, connections // len(by_field))
            runs = []
            threads = [threading.Thread(target=lambda p=p, b=b: runs.append(
                run_httpx(proxy.url, p, b, per, seconds))) for p, b in by_field.items()]
            for t in threads:
                t.start()
            for t in threads:
                t.join(seconds + 60)
            load = {"connections": per * len(by_field),
                    "ok_rps": sum(r["ok_rps"] for r in runs),
                    "p50_ms": float(np.median([r["p50_ms"] for r in runs])),
                    "p99_ms": max(r["p99_ms"] for r in runs),
                    "errors": sum(r["errors"] for r in runs)}
        cpu = {n: cpu_seconds(cluster.replicas[n].pid) - cpu0[n] for n in names}
        cpu["haproxy"] = cpu_seconds(proxy.proc.pid) - cpu0["haproxy"]
        share = {n: requests_count(cluster.replicas[n].url) - before[n] for n in names}
        return {"replicas": len(names), "client": client, **load,
                "requests_by_replica": share, "warm_up_served_by": served,
                "cpu_seconds": {k: round(v, 2) for k, v in cpu.items()}}
    finally:
        proxy.stop()


# -- store load vs rebuild ------------------------------------------------------------------
def store_load(cluster: Cluster, trials: int = 3) -> dict[str, Any]:
    """First plan on B of a roadmap A built (B loads it) against a cold plan on B of a fresh
    field (B builds it): both include arc costs and trees. Each trial uses new fields, after
    one warm-up build on each replica (a process's first large build pays for page faults
    and thread start-up), and the order alternates between trials; medians are reported."""
    a, b = cluster.replicas["r0"].url, cluster.replicas["r1"].url
    plan = {"start": [0.5, 0.5], "goal": [9.5, 9.5], "roadmap": {"samples": STORE_SAMPLES}}
    out: dict[str, Any] = {"samples": STORE_SAMPLES, "trials": []}
    with httpx.Client(timeout=300) as c:
        def field(k: int) -> str:
            fid = check(c.post(a + "/v1/fields", json=distinct_field(k)), 200, 201).json()["id"]
            for base in (a, b):  # decoded on both: only roadmaps differ
                check(c.get(f"{base}/v1/fields/{fid}"))
            return fid

        def timed(url: str) -> float:
            t = time.perf_counter()
            check(c.post(url, json=plan))
            return time.perf_counter() - t

        for base in (a, b):  # warm-up
            timed(f"{base}/v1/fields/{field(90 + (base == b))}/plan")
        for trial in range(trials):
            shared, fresh = field(100 + 2 * trial), field(101 + 2 * trial)
            builds_b = build_count(b)
            row = {"cold_on_a_s": timed(f"{a}/v1/fields/{shared}/plan")}
            first, second = (("load", shared), ("build", fresh)) if trial % 2 == 0 else (
                ("build", fresh), ("load", shared))
            for what, fid in (first, second):
                row[f"{what}_on_b_s"] = timed(f"{b}/v1/fields/{fid}/plan")
            row["b_builds"] = build_count(b) - builds_b  # 1: the fresh field's only
            out["trials"].append(row)
        r = check(c.get(f"{a}/v1/fields/{shared}/roadmaps")).json()
        out["roadmap"] = {"vertices": r[0]["vertices"], "edges": r[0]["edges"],
                          "build_seconds": r[0]["build_seconds"]}
    for name in ("cold_on_a_s", "load_on_b_s", "build_on_b_s"):
        out[name] = statistics.median(t[name] for t in out["trials"])
    out["b_built_shared_too"] = any(t["b_builds"] != 1 for t in out["trials"])
    out["speedup"] = out["build_on_b_s"] / out["load_on_b_s"]
    return out


# -- failover ---------------------------------------------------------------------------------
def failover(cluster: Cluster, victim: str, trial: int) -> dict[str, Any]:
    lb = cluster.url
    plan = {"start": [0.5, 0.5], "goal": [9.5, 9.5], "roadmap": {"samples": STORE_SAMPLES}}
    with httpx.Client(base_url=lb, timeout=300) as c:
        for k in range(200, 260):  # a field whose hash points at the victim
            fid = check(c.post("/v1/fields", json=distinct_field(k)), 200, 201).json()["id"]
            r = check(c.get(f"/v1/fields/{fid}"))
            if r.headers.get("x-served-by") == victim:
                break
        else:
            raise RuntimeError(f"no field hashed to {victim}")
        check(c.post(f"/v1/fields/{fid}/plan", json=plan))  # built (and warm) on the victim
        r = check(c.post(f"/v1/fields/{fid}/plan", json=plan))
        assert r.headers.get("x-served-by") == victim, r.headers

    kill_at: list[float] = []
    results: dict[str, Any] = {}

    def poll(kind: str) -> None:
        failures: dict[str, int] = {}
        with httpx.Client(base_url=lb, timeout=60) as c:
            deadline = time.monotonic() + FAILOVER_LIMIT + 10
            while time.monotonic() < deadline:
                try:
                    r = (c.get(f"/v1/fields/{fid}") if kind == "get"
                         else c.post(f"/v1/fields/{fid}/plan", json=plan))
                    status, by = r.status_code, r.headers.get("x-served-by")
                except httpx.HTTPError as exc:
                    status, by = type(exc).__name__, None
                done = time.monotonic()
                if kill_at:
                    if status == 200 and by != victim:
                        results[kind] = {"seconds": done - kill_at[0], "served_by": by,
                                         "failures": failures}
                        return
                    if status != 200:
                        failures[str(status)] = failures.get(str(status), 0) + 1
                time.sleep(POLL_INTERVAL)
        results[kind] = {"seconds": math.nan, "failures": failures}

    def down_watch() -> None:
        deadline = time.monotonic() + FAILOVER_LIMIT
        while time.monotonic() < deadline:
            if kill_at and not cluster.haproxy.server_states().get(victim, "").startswith("UP"):
                results["haproxy_marks_down_s"] = time.monotonic() - kill_at[0]
                return
            time.sleep(0.05)

    threads = [threading.Thread(target=poll, args=(k,)) for k in ("get", "plan")]
    threads.append(threading.Thread(target=down_watch))
    for t in threads:
        t.start()
    time.sleep(1.0)  # pollers running against the healthy victim
    kill_at.append(time.monotonic())
    cluster.kill(victim)
    for t in threads:
        t.join(FAILOVER_LIMIT + 30)
    cluster.restart(victim)
    cluster.haproxy.wait_up([victim])
    return {"trial": trial, "victim": victim, "field": fid, **results}


# -- report -----------------------------------------------------------------------------------
def render(res: dict[str, Any]) -> str:
    lines = ["# Replicas behind HAProxy on one PostgreSQL store", "",
             f"{res['machine']['cpus']} CPUs, {res['machine']['python']}; commit "
             f"{res['source']['commit'][:10]} ({res['source']['subject']})"
             + (", service/core modified" if res["source"]["dirty"] else ""), "",
             "## Warm plans through HAProxy", "",
             "| replicas | client | connections | plans/s | p50 ms | p99 ms | errors | "
             "requests by replica | CPU s (replicas, haproxy) |",
             "|---:|---|---:|---:|---:|---:|---:|---|---|"]
    for t in res["throughput"]:
        lines.append(f"| {t['replicas']} | {t['client']} | {t['connections']} | "
                     f"{t['ok_rps']:.0f} | {t['p50_ms']:.1f} | {t['p99_ms']:.1f} | "
                     f"{t['errors']} | {t['requests_by_replica']} | {t['cpu_seconds']} |")
    s = res["store_load"]
    lines += ["", f"## Serving a roadmap another replica built ({s['samples']} samples, "
              f"{s['roadmap']['vertices']} vertices, {s['roadmap']['edges']} edges)", "",
              f"First plans including arc costs and trees; median of {len(s['trials'])} "
              "trials, new fields each, after a warm-up build on each replica.", "",
              "| first plan | seconds (median) | trials |", "|---|---:|---|",
              f"| on A, cold (A builds) | {s['cold_on_a_s']:.2f} | "
              f"{[round(t['cold_on_a_s'], 2) for t in s['trials']]} |",
              f"| on B after A built it (B loads it from the store) | {s['load_on_b_s']:.2f} | "
              f"{[round(t['load_on_b_s'], 2) for t in s['trials']]} |",
              f"| on B, fresh field (B builds) | {s['build_on_b_s']:.2f} | "
              f"{[round(t['build_on_b_s'], 2) for t in s['trials']]} |",
              "", f"Load instead of rebuild: {s['speedup']:.2f}x as fast (B also built a "
              f"roadmap it could have loaded: {s['b_built_shared_too']}).",
              "", "## Failover after SIGKILL (through HAProxy, a field hashed to the victim)",
              "", "| trial | first 2xx GET s | first 200 plan s (served by) | HAProxy marks "
              "down s | failures seen (GET; plan) |", "|---:|---:|---:|---:|---|"]
    for f in res["failover"]:
        g, p = f.get("get", {}), f.get("plan", {})
        lines.append(f"| {f['trial']} | {g.get('seconds', math.nan):.3f} | "
                     f"{p.get('seconds', math.nan):.3f} ({p.get('served_by')}) | "
                     f"{f.get('haproxy_marks_down_s', math.nan):.2f} | "
                     f"{g.get('failures')}; {p.get('failures')} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="each throughput load")
    ap.add_argument("--connections", type=int, default=16)
    ap.add_argument("--trials", type=int, default=2, help="failover trials")
    args = ap.parse_args()

    workdir = Path(tempfile.mkdtemp(prefix="crowdpath-replicas-bench-"))
    pg = PostgresCluster()
    cluster = None
    try:
        pg.start()
        pg.wait_ready()
        import psycopg
        name = f"bench_{uuid.uuid4().hex[:8]}"
        with psycopg.connect(pg.url, autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        cluster = Cluster(pg.url.rsplit("/", 1)[0] + f"/{name}", REPLICAS, workdir / "cluster",
                          env=REPLICA_ENV, served_by_header=True).start()
        names = list(cluster.replicas)
        with httpx.Client(base_url=cluster.url, timeout=300) as c:
            fields = [check(c.post("/v1/fields", json=distinct_field(k)), 200, 201).json()["id"]
                      for k in range(LOAD_FIELDS)]
            for fid in fields:  # roadmaps built once (wherever the field hashes)
                check(c.post(f"/v1/fields/{fid}/plan", json={
                    "start": [0.5, 0.5], "goal": [9.5, 9.5],
                    "roadmap": {"samples": LOAD_SAMPLES}}))
        res: dict[str, Any] = {
            "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
            "source": source_revision(),
            "settings": {"load_fields": LOAD_FIELDS, "load_samples": LOAD_SAMPLES,
                         "bodies_per_field": BODIES_PER_FIELD, "seconds": args.seconds,
                         "connections": args.connections},
            "throughput": [], "failover": []}
        for n in (1, 2, 3):
            row = throughput(cluster, fields, names[:n], args.seconds, args.connections, workdir)
            print(f"{n} replica(s): {row['ok_rps']:.0f} plans/s ({row['client']})", flush=True)
            res["throughput"].append(row)
        res["store_load"] = store_load(cluster)
        print("store load:", res["store_load"], flush=True)
        for trial in range(args.trials):
            res["failover"].append(failover(cluster, names[trial % REPLICAS], trial + 1))
            print("failover:", res["failover"][-1], flush=True)
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "replicas.json").write_text(json.dumps(res, indent=2, default=str) + "\n")
        text = render(res)
        (RESULTS / "replicas.md").write_text(text)
        print(text)
        return 0
    finally:
        if cluster is not None:
            cluster.close()
        pg.destroy()
        shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
