"""A cold start through the real command: ``crowdpath serve --demo`` with nothing compiled.

On a fresh clone, after ``pip install .`` or on a replica without a warm cache, the compiled
kernels take about a minute to compile (on two cores). The service must say so (/readyz
503 ``not_ready``, reason ``warming_up``, so that a load balancer sends it nothing yet), and a request that comes
anyway must wait for them without the wait counting against its timeout, or be told to
retry (503 with Retry-After): never a 504. The README's first plan is the request.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.service.servers import ROOT, free_port

#: The README's first plan ("Worked example (curl)"): across the vortex.
README_FIELD = "velocity"
README_PLAN = {"start": [2.5, 7.5], "goal": [12.5, 7.5]}

#: Longest wait for a cold start to come up and compile (about a minute on two idle cores;
#: several on a loaded machine).
COLD_SECONDS = 600.0


def _serve_command(port: int) -> list[str]:
    script = Path(sys.executable).with_name("crowdpath")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "service.cli"]
    return [*command, "serve", "--demo", "--host", "127.0.0.1", "--port", str(port)]


@pytest.mark.slow
def test_a_cold_start_is_not_ready_until_its_kernels_load_and_the_readme_plan_never_504s(
        tmp_path):
    cache = tmp_path / "numba"  # empty: every kernel must be compiled
    cache.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("CROWDPATH_", "NUMBA_"))}
    env.update(NUMBA_CACHE_DIR=str(cache), CROWDPATH_DATA_DIR=str(tmp_path / "data"),
               PYTHONUNBUFFERED="1")
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    log_path = tmp_path / "serve.log"
    with log_path.open("wb") as log:
        # A session of its own: the server and its build worker are killed together.
        proc = subprocess.Popen(_serve_command(port), cwd=ROOT, env=env, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
    began = time.monotonic()
    readiness: list[tuple[float, int, str]] = []  # (seconds since start, status, reason)

    def ready_probe(http: httpx.Client) -> httpx.Response | None:
        try:
            r = http.get("/readyz", timeout=10.0)
        except httpx.HTTPError:
            return None
        code = r.json().get("reason", "") if r.status_code != 200 else ""
        readiness.append((time.monotonic() - began, r.status_code, code))
        return r

    try:
        with httpx.Client(base_url=url) as http:
            first = None
            while first is None:
                assert proc.poll() is None, log_path.read_text()[-3000:]
                assert time.monotonic() - began < COLD_SECONDS, log_path.read_text()[-3000:]
                first = ready_probe(http)
                if first is None:
                    time.sleep(0.1)
            # The README's first plan, sent at once (during the warm-up, if there is one).
            fields = http.get("/v1/fields", timeout=60.0)
            assert fields.status_code == 200, fields.text
            fid = next(f["id"] for f in fields.json()["items"] if f["name"] == README_FIELD)
            asked = time.monotonic()
            plans = []
            while True:
                r = http.post(f"/v1/fields/{fid}/plan", json=README_PLAN, timeout=COLD_SECONDS)
                plans.append((round(time.monotonic() - asked, 1), r.status_code,
                              r.headers.get("retry-after")))
                if r.status_code != 503 or "retry-after" not in r.headers or \
                        time.monotonic() - asked > COLD_SECONDS:
                    break
                time.sleep(float(r.headers["retry-after"]))
            answered = time.monotonic()
            while (last := ready_probe(http)) is None or last.status_code != 200:
                assert time.monotonic() - began < COLD_SECONDS, readiness[-5:]
                time.sleep(0.5)
            ready_problem = first
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=20)
    log_text = log_path.read_text(errors="replace")
    warmed = re.search(r"compiled kernels ready in ([\d.]+) s", log_text)
    print(f"\ncold start: first /readyz {readiness[0]} at {asked - began:.1f} s; plan answers "
          f"{plans} ({answered - began:.1f} s after start); warm-up "
          f"{warmed.group(1) if warmed else '?'} s; readiness changes "
          f"{[r for i, r in enumerate(readiness) if i == 0 or r[1:] != readiness[i - 1][1:]]}")

    # Never a 504: the plan waited (200) or was told when to retry (503 + Retry-After).
    assert all(status != 504 for _, status, _ in plans), (plans, log_text[-3000:])
    assert plans[-1][1] == 200, (plans, log_text[-3000:])
    # Not ready while the kernels compiled, as a problem detail; ready only after.
    assert ready_problem.status_code == 503, (readiness, log_text[-3000:])
    assert ready_problem.headers["content-type"].startswith("application/problem+json")
    assert ready_problem.json()["code"] == "not_ready"
    assert ready_problem.json()["reason"] == "warming_up"
    assert "retry-after" in ready_problem.headers
    statuses = [status for _, status, _ in readiness]
    assert statuses == sorted(statuses, reverse=True), readiness  # 503s, then only 200s
    assert warmed is not None, log_text[-3000:]
    # The log says which kernel cache the process uses.
    assert f"kernels cached: NUMBA_CACHE_DIR ({cache}" in log_text, log_text[-3000:]
