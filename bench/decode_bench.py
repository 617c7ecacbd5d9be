"""Cheap GETs on big fields (issue 42, item 3), at a smaller scale: peak memory of a server
while clients with a read key list roadmaps and query points of large fields uploaded as
small ``.npz`` archives.

Run from the repository root::

    .venv/bin/python bench/decode_bench.py                 # this checkout, about 2 minutes
    .venv/bin/python bench/decode_bench.py --source DIR --label before   # another tree

``--source DIR`` serves the code of DIR (e.g. ``git archive <commit> | tar -x -C DIR``) so that
two revisions can be compared on the same machine. For each scenario a fresh server
(``python -m service.cli serve``, one worker, its own temporary store and process group,
API keys configured: a read-write key uploads, a read key reads) is started, then:

* ``over-cache``: ``--fields`` fields of ``--cells`` nodes each, constant grids (a few kB as
  .npz), each decoding to more than ``CROWDPATH_FIELD_CACHE_BYTES`` (``--cache-mib``);
* ``in-cache``: ``--fields`` fields that each fit the field cache but not together (about
  0.6 of it each), so that a rotation among them misses the cache.

The uploads' statuses are recorded (the fix refuses ``over-cache`` fields with 413). Then
``--concurrency`` client threads, each ``--rounds`` times over every accepted field, send
``GET .../roadmaps`` and ``POST .../invasiveness`` (one point) with the read key. Recorded:
the server's VmRSS before the GETs and its VmHWM (peak resident memory, /proc/PID/status)
after, the peak reset just before the GETs (``clear_refs``) so that the uploads' is left out, the answers' statuses, the wall time of the GET phase, and from /metrics the field
cache's misses and (where the server has it) the decode counter and the decode pool's peak
charge. Only 127.0.0.1 is contacted; servers are killed (their process groups) at the end.

Writes ``bench/results/decode-<label>.json`` and ``.md`` (also printed).
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from procfs import HOST, free_port, proc_status

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
MIB = 1 << 20
WRITE_KEY, READ_KEY, METRICS_KEY = "bench-write-key", "bench-read-key", "bench-metrics-key"
#: A decoded field's bytes per node (four grids and the cells' coefficients).
NODE_BYTES = 160


def metric_value(text: str, name: str, **labels: str) -> float | None:
    """The sum of a metric's samples with these labels in Prometheus text, None if absent."""
    total, seen = 0.0, False
    for line in text.splitlines():
        if line.startswith("#") or not line.startswith(name):
            continue
        head, _, value = line.rpartition(" ")
        metric_name = head.split("{")[0]
        if metric_name not in (name, name + "_total"):
            continue
        if all(f'{k}="{v}"' in head for k, v in labels.items()):
            total, seen = total + float(value), True
    return total if seen else None


def field_npz(side: int, level: float) -> bytes:
    """A constant side x side field (density ``level``) as a compressed .npz archive."""
    ones = np.ones((side, side))
    buffer = io.BytesIO()
    np.savez_compressed(buffer, bounds=np.array([0.0, 0.0, 100.0, 100.0]),
                        density=level * ones, velocity_x=0.5 * ones, velocity_y=0 * ones,
                        variance=0.25 * ones)
    return buffer.getvalue()


class Server:
    """``python -m service.cli serve`` of a source tree, in its own process group."""

    def __init__(self, source: Path, data_dir: Path, env: dict[str, str]) -> None:
        self.port = free_port()
        self.base = f"http://{HOST}:{self.port}"
        self.log = open(data_dir / "server.log", "wb")  # noqa: SIM115 - the server's life
        environment = dict(os.environ, PYTHONPATH=str(source), CROWDPATH_DATA_DIR=str(data_dir),
                           **env)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--host", HOST, "--port",
             str(self.port), "--workers", "1"], cwd=source, env=environment,
            stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited {self.proc.returncode}: "
                                   f"{(data_dir / 'server.log').read_text()[-3000:]}")
            try:
                if httpx.get(self.base + "/healthz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError("the server did not become healthy in 120 s")

    def memory_kb(self) -> dict[str, int]:
        return proc_status(self.proc.pid)

    def reset_peak(self) -> bool:
        """Reset the process's VmHWM to its current RSS (clear_refs 5, Linux >= 4.0), so that
        the peak read later is that of what follows; False where that is not allowed."""
        try:
            with open(f"/proc/{self.proc.pid}/clear_refs", "w") as f:
                f.write("5")
            return True
        except OSError:
            return False

    def stop(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            try:
                os.killpg(self.proc.pid, sig)
                self.proc.wait(10)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                continue
        self.log.close()


def scenario(name: str, source: Path, side: int, args) -> dict[str, Any]:
    """One fresh server: upload the fields, then the concurrent GETs; its numbers."""
    keys = {hashlib.sha256(WRITE_KEY.encode()).hexdigest(): {"tenant": "alpha",
                                                            "role": "read-write"},
            hashlib.sha256(READ_KEY.encode()).hexdigest(): {"tenant": "alpha", "role": "read"},
            hashlib.sha256(METRICS_KEY.encode()).hexdigest(): {"tenant": "ops",
                                                              "role": "metrics"}}
    env = {"CROWDPATH_API_KEYS": json.dumps(keys),
           "CROWDPATH_FIELD_CACHE_BYTES": str(args.cache_mib * MIB),
           "CROWDPATH_MAX_GRID_CELLS": str(max(side * side, 4)),
           "CROWDPATH_BUILD_PROCESSES": "0"}
    with tempfile.TemporaryDirectory(prefix="decode-bench-") as tmp:
        server = Server(source, Path(tmp), env)
        try:
            write = httpx.Client(base_url=server.base, timeout=300,
                                 headers={"Authorization": f"Bearer {WRITE_KEY}"})
            uploads, ids, sizes = Counter(), [], []
            for k in range(args.fields):
                body = field_npz(side, 1.0 + k / 100)
                sizes.append(len(body))
                r = write.post("/v1/fields", content=body,
                               headers={"content-type": "application/octet-stream"})
                uploads[r.status_code] += 1
                if r.status_code in (200, 201):
                    ids.append(r.json()["id"])
            write.close()
            time.sleep(1.0)  # let the upload's temporaries go
            reset = server.reset_peak()  # the uploads' peak is not the GETs'
            before = server.memory_kb()
            statuses: Counter[int] = Counter()
            lock = threading.Lock()

            def client(seed: int) -> None:
                with httpx.Client(base_url=server.base, timeout=600, headers={
                        "Authorization": f"Bearer {READ_KEY}"}) as c:
                    for round_ in range(args.rounds):
                        for j in range(len(ids)):
                            fid = ids[(j + seed + round_) % len(ids)]
                            got = [c.get(f"/v1/fields/{fid}/roadmaps").status_code,
                                   c.post(f"/v1/fields/{fid}/invasiveness",
                                          json={"points": [[50.0, 50.0]]}).status_code]
                            with lock:
                                statuses.update(got)

            began = time.perf_counter()
            if ids:
                with ThreadPoolExecutor(args.concurrency) as pool:
                    list(pool.map(client, range(args.concurrency)))
            seconds = time.perf_counter() - began
            after = server.memory_kb()
            text = httpx.get(server.base + "/metrics", timeout=30, headers={
                "Authorization": f"Bearer {METRICS_KEY}"}).text
        finally:
            server.stop()
    peak = metric_value(text, "crowdpath_field_decode_bytes_peak")
    return {"scenario": name, "side": side, "nodes": side * side,
            "decoded_mib_each": NODE_BYTES * side * side / MIB,
            "npz_kib_each": sum(sizes) / len(sizes) / 1024, "uploads": dict(uploads),
            "fields_served": len(ids), "requests": dict(statuses),
            "get_phase_s": seconds, "rss_before_mib": before.get("VmRSS", 0) / 1024,
            "hwm_after_mib": after.get("VmHWM", 0) / 1024, "hwm_reset_before_gets": reset,
            "field_cache_misses": metric_value(text, "crowdpath_cache_misses", cache="fields"),
            "decodes": metric_value(text, "crowdpath_field_decodes"),
            "decode_peak_charge_mib": None if peak is None else peak / MIB}


def table(rows: list[dict[str, Any]], label: str, args) -> str:
    out = [(f"decode bench ({label}): field cache {args.cache_mib} MiB, {args.concurrency} "
            f"client threads x {args.rounds} rounds over each field (GET .../roadmaps + POST "
            ".../invasiveness, read key)"), "",
           ("| scenario | nodes | decoded MiB each | .npz KiB | uploads | answers | GET phase s "
            "| RSS before MiB | VmHWM after MiB | cache misses | decodes | peak decode charge "
            "MiB |"),
           "|---|---:|---:|---:|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        def num(v, fmt="{:.0f}"):
            return "-" if v is None else fmt.format(v)
        out.append(f"| {r['scenario']} | {r['nodes']} | {r['decoded_mib_each']:.0f} | "
                   f"{r['npz_kib_each']:.1f} | {r['uploads']} | {r['requests']} | "
                   f"{r['get_phase_s']:.1f} | {r['rss_before_mib']:.0f} | "
                   f"{r['hwm_after_mib']:.0f} | {num(r['field_cache_misses'])} | "
                   f"{num(r['decodes'])} | {num(r['decode_peak_charge_mib'])} |")
    return "\n".join(out) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", type=Path, default=ROOT, help="source tree to serve")
    parser.add_argument("--label", default="now", help="names the results file")
    parser.add_argument("--cache-mib", type=int, default=64)
    parser.add_argument("--fields", type=int, default=7)
    parser.add_argument("--concurrency", type=int, default=7)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    over = int(np.ceil(np.sqrt(1.5 * args.cache_mib * MIB / NODE_BYTES)))  # 1.5x the cache
    fits = int(np.sqrt(0.6 * args.cache_mib * MIB / NODE_BYTES))  # 0.6x the cache
    rows = [scenario("over-cache", args.source.resolve(), over, args),
            scenario("in-cache", args.source.resolve(), fits, args)]
    RESULTS.mkdir(parents=True, exist_ok=True)
    text = table(rows, args.label, args)
    (RESULTS / f"decode-{args.label}.json").write_text(json.dumps(
        {"label": args.label, "source": str(args.source), "args": {
            k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
         "rows": rows}, indent=2))
    (RESULTS / f"decode-{args.label}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
