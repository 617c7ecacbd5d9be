"""One tenant's explicit builds against another tenant's cold plans (issue 42, item 2), small.

Tenant alpha asks for ``--builds`` explicit roadmap builds of ``--samples`` samples each
(POST .../roadmaps, each a few seconds in the one build worker process); meanwhile tenant
beta sends ``--plans`` cold plans one after the other (300 samples, a new seed each, so each
needs a build of its own, a few milliseconds of work). Printed: beta's latencies and
statuses, and how long alpha's builds took in all. Before the fair build queue, beta's
plans waited for every build alpha had waiting for the worker ahead of them (at most
build_threads, here 2); with it, each waits for at most the build already running, and
with ``--processes 2 --running-per-tenant 1`` for none (alpha holds one worker at most).

Run from the repository root (an in-process app on a temporary store, real build worker)::

    .venv/bin/python bench/build_abuse_bench.py            # about a minute
    .venv/bin/python bench/build_abuse_bench.py --label before   # e.g. in a checkout of
                                                                 # the code before

Writes ``bench/results/build_abuse[-LABEL].json`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fastapi.testclient import TestClient  # noqa: E402

from service.app import create_app  # noqa: E402
from service.auth import key_digest  # noqa: E402
from service.settings import Settings  # noqa: E402
from tests.service.conftest import field_body  # noqa: E402

KEYS = {"alpha-rw": ("alpha", "read-write"), "beta-rw": ("beta", "read-write")}


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--builds", type=int, default=4, help="alpha's explicit builds")
    parser.add_argument("--samples", type=int, default=120_000, help="samples per build")
    parser.add_argument("--plans", type=int, default=6, help="beta's cold plans")
    parser.add_argument("--timeout", type=float, default=10.0, help="request_timeout (s)")
    parser.add_argument("--processes", type=int, default=1, help="build_processes")
    parser.add_argument("--running-per-tenant", type=int, default=None,
                        help="max_running_builds_per_tenant (unset: not passed, so that the "
                        "bench also runs on code without the setting)")
    parser.add_argument("--label", default="", help="suffix of the result files")
    args = parser.parse_args()

    grants = {key_digest(k): {"tenant": t, "role": r} for k, (t, r) in KEYS.items()}
    with tempfile.TemporaryDirectory() as tmp:
        extra = ({} if args.running_per_tenant is None else
                 {"max_running_builds_per_tenant": args.running_per_tenant})
        settings = Settings(data_dir=Path(tmp) / "store", api_keys=grants,
                            build_processes=args.processes, max_samples=args.samples,
                            request_timeout=args.timeout,
                            max_builds_per_tenant=max(args.builds, 1), **extra)
        with TestClient(create_app(settings)) as client:
            alpha = client.post("/v1/fields", json=field_body("blob", (40, 40)),
                                headers=auth("alpha-rw")).json()["id"]
            beta = client.post("/v1/fields", json=field_body("blob", (41, 41)),
                               headers=auth("beta-rw")).json()["id"]
            # One warm-up plan, so that the worker has started and loaded its kernels.
            client.post(f"/v1/fields/{beta}/plan", headers=auth("beta-rw"), json={
                "start": [1, 1], "goal": [9, 9], "roadmap": {"samples": 300, "seed": 999}})
            began = time.perf_counter()
            hrefs = [client.post(f"/v1/fields/{alpha}/roadmaps", headers=auth("alpha-rw"),
                                 json={"samples": args.samples, "seed": seed}).json()["href"]
                     for seed in range(args.builds)]
            latencies, statuses = [], []
            for seed in range(args.plans):
                t0 = time.perf_counter()
                r = client.post(f"/v1/fields/{beta}/plan", headers=auth("beta-rw"), json={
                    "start": [1, 1], "goal": [9, 9], "roadmap": {"samples": 300,
                                                                 "seed": seed}})
                latencies.append(time.perf_counter() - t0)
                statuses.append(r.status_code)
            done = threading.Event()
            while not done.is_set():
                states = [client.get(h, headers=auth("alpha-rw")).json()["status"]
                          for h in hrefs]
                if all(s in ("ready", "failed") for s in states):
                    done.set()
                else:
                    time.sleep(0.2)
            alpha_seconds = time.perf_counter() - began

    result = {"build_processes": args.processes,
              "max_running_builds_per_tenant": args.running_per_tenant, "builds": args.builds, "samples": args.samples, "plans": args.plans,
              "request_timeout": args.timeout, "beta_latencies_s": latencies,
              "beta_statuses": statuses, "alpha_builds_s": alpha_seconds,
              "machine": platform.platform(), "when": time.strftime("%Y-%m-%d %H:%M:%S")}
    out = ROOT / "bench" / "results" / f"build_abuse{'-' + args.label if args.label else ''}.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    lat = np.array(latencies)
    print(f"alpha: {args.builds} builds x {args.samples} samples, all done in "
          f"{alpha_seconds:.1f} s (build_processes {args.processes}, "
          f"max_running_builds_per_tenant {args.running_per_tenant})")
    print("| beta cold plan | status | seconds |")
    print("|---|---|---|")
    for i, (s, t) in enumerate(zip(statuses, latencies)):
        print(f"| {i} | {s} | {t:.2f} |")
    print(f"median {np.median(lat):.2f} s, max {lat.max():.2f} s; "
          f"{statuses.count(200)}/{len(statuses)} answered 200 -> {out}")


if __name__ == "__main__":
    main()
