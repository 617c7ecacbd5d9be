"""Does a large JSON body stall the server? /healthz and warm plans while large bodies parse.

Run from the repository root::

    .venv/bin/python bench/body_stall.py            # about 2 minutes
    .venv/bin/python bench/body_stall.py --seconds 10

Two ``crowdpath serve`` processes in turn, the same but for ``CROWDPATH_PARSE_PROCESSES``:
0 parses large bodies on the heavy threads (as before the parse processes), 1 in a parse
process. Against each, two clients post a 42 MiB estimate body over and over (tracks that
fail validation at the very end, so each is parsed and validated whole and answered 422),
while a prober sends GET /healthz and a warm plan in turn, one every 50 ms, and records
their latencies. HAProxy's shipped check (``inter 1s fall 2``) marks a replica down after
two health checks over a second; the target is a maximum of 200 ms for both.

Writes ``bench/results/body_stall.json`` and ``body_stall.md`` (the table, also printed).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import orjson

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
BIN = Path(sys.executable).parent

#: The issue's body: 42 MiB of tracks.
TRACKS, SAMPLES_PER_TRACK = 1000, 2000


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def estimate_body() -> bytes:
    """About 42 MiB of tracks whose last one lacks ``y``: a 422, after all of it is read."""
    rng = np.random.default_rng(7)
    t = np.round(np.arange(SAMPLES_PER_TRACK) * 0.4, 1).tolist()
    tracks = []
    for k in range(TRACKS):
        x = np.round(rng.uniform(0, 100, SAMPLES_PER_TRACK), 6).tolist()
        y = np.round(rng.uniform(0, 100, SAMPLES_PER_TRACK), 6).tolist()
        tracks.append({"id": str(k), "t": t, "x": x, "y": y})
    del tracks[-1]["y"]
    return orjson.dumps({"tracks": tracks, "cell_size": 1.0})


def field_body() -> dict:
    x, y = np.meshgrid(np.linspace(0, 10, 11), np.linspace(0, 10, 11))
    density = 0.5 + np.exp(-((x - 5) ** 2 + (y - 5) ** 2) / 2)
    return {"bounds": [0, 0, 10, 10], "density": density.tolist(),
            "velocity_x": np.zeros_like(x).tolist(), "velocity_y": np.zeros_like(x).tolist(),
            "variance": np.ones_like(x).tolist(), "name": "stall bench"}


class Server:
    def __init__(self, parse_processes: int, data_dir: Path) -> None:
        self.port = free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith("CROWDPATH_")}
        env.update(CROWDPATH_DATA_DIR=str(data_dir),
                   CROWDPATH_PARSE_PROCESSES=str(parse_processes))
        self.proc = subprocess.Popen(
            [str(BIN / "crowdpath"), "serve", "--host", "127.0.0.1", "--port",
             str(self.port), "--log-level", "warning"], cwd=ROOT, env=env,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.url = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise SystemExit("the server did not get ready")

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(30)


def measure(parse_processes: int, body: bytes, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        server = Server(parse_processes, Path(tmp))
        try:
            client = httpx.Client(base_url=server.url, timeout=120)
            field_id = client.post("/v1/fields", json=field_body()).json()["id"]
            plan = {"start": [1, 1], "goal": [9, 9], "roadmap": {"samples": 500}}
            plan_url = f"/v1/fields/{field_id}/plan"
            assert client.post(plan_url, json=plan).status_code == 200  # warm
            stop = threading.Event()
            statuses: list[int] = []

            def attack() -> None:
                with httpx.Client(base_url=server.url, timeout=300) as c:
                    while not stop.is_set():
                        statuses.append(c.post("/v1/fields:estimate", content=body, headers={
                            "content-type": "application/json"}).status_code)

            attackers = [threading.Thread(target=attack) for _ in range(2)]
            for a in attackers:
                a.start()
            time.sleep(1.0)  # the first bodies are on their way
            health, plans = [], []
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                for url, into in (("/healthz", health), (plan_url, plans)):
                    began = time.perf_counter()
                    r = (client.get(url) if url == "/healthz"
                         else client.post(url, json=plan))
                    into.append(time.perf_counter() - began)
                    assert r.status_code == 200, r.text
                    time.sleep(0.05)
            stop.set()
            for a in attackers:
                a.join()
        finally:
            server.stop()

    def summary(values: list[float]) -> dict:
        ms = np.asarray(values) * 1000
        return {"n": len(ms), "p50_ms": float(np.median(ms)),
                "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max())}

    return {"parse_processes": parse_processes, "healthz": summary(health),
            "warm_plan": summary(plans), "bodies_answered": len(statuses),
            "body_statuses": sorted(set(statuses))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    args = parser.parse_args()
    body = estimate_body()
    print(f"estimate body: {len(body) / 2**20:.1f} MiB", flush=True)
    runs = [measure(p, body, args.seconds) for p in (0, 1)]
    lines = ["| parse processes | /healthz p50 / p99 / max (ms) | warm plan p50 / p99 / max "
             "(ms) | large bodies answered |", "|---|---|---|---|"]
    for run in runs:
        h, w = run["healthz"], run["warm_plan"]
        lines.append(f"| {run['parse_processes']} | {h['p50_ms']:.1f} / {h['p99_ms']:.0f} / "
                     f"{h['max_ms']:.0f} | {w['p50_ms']:.1f} / {w['p99_ms']:.0f} / "
                     f"{w['max_ms']:.0f} | {run['bodies_answered']} "
                     f"({', '.join(map(str, run['body_statuses']))}) |")
    table = "\n".join(lines)
    print(table)
    RESULTS.mkdir(parents=True, exist_ok=True)
    record = {"body_mib": len(body) / 2**20, "seconds": args.seconds, "runs": runs,
              "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (RESULTS / "body_stall.json").write_text(json.dumps(record, indent=2) + "\n")
    (RESULTS / "body_stall.md").write_text(
        f"Large JSON bodies ({record['body_mib']:.1f} MiB estimates, two at a time) against "
        f"/healthz and warm plans, {args.seconds:g} s each ({record['when']}).\n\n"
        + table + "\n")


if __name__ == "__main__":
    main()
