"""Crash safety and liveness through a real server: uvicorn in a subprocess on 127.0.0.1,
killed with SIGKILL (no shutdown, nothing flushed) in the middle of work, then restarted on
the same SQLite store.

* kill -9 during a stream of uploads: every acknowledged (201) upload survives intact, at
  most the one in flight lands as well, and nothing malformed is listed;
* kill -9 during a large roadmap build (inside the transaction that writes it, and after its
  commit while arc costs are computed): after a restart the roadmap is either absent or
  complete, never half-written; rebuilding it and planning on it work, and the database
  passes ``PRAGMA integrity_check``;
* ``GET /healthz`` stays fast while a 100 000-sample roadmap builds.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from service.codec import unpack_arrays
from tests.service.conftest import GRID_NAMES, field_body, listed_ids, metric
from tests.service.servers import CrashServer, wait_for

#: Settings of the crash servers: small caches, one integration thread (a 2-core machine),
#: and a request timeout above BUILD_SECONDS: the plan on the rebuilt 100k roadmap builds it
#: inside the request, which on a busy shared machine took longer than the default 30 s.
ENV = {"CROWDPATH_INTEGRATION_THREADS": "1", "CROWDPATH_CACHE_BYTES": str(256 << 20),
       "CROWDPATH_REQUEST_TIMEOUT": "120"}

#: Uploads: stop after this many or this long, whichever comes first (the kill comes sooner).
MAX_UPLOADS = 20_000
UPLOAD_SECONDS = 30.0
#: Kill once the stream has run this long and at least this many uploads were acknowledged.
KILL_AFTER_SECONDS = 1.5
KILL_AFTER_ACKS = 20
#: Roadmap of the planning checks on every listed field (small: there are hundreds of them).
CHECK_SAMPLES = 200

#: The large roadmap: 100 000 samples take several seconds to build on a 10 m x 10 m field.
BIG_SAMPLES = 100_000
BUILD_SECONDS = 90.0

START, GOAL = [1.0, 1.0], [9.0, 9.0]


@pytest.fixture
def make_server(tmp_path):
    """Servers for this test (``make_server(data_dir, name, **env)``); every one still
    running at teardown is stopped, and killed if it will not stop."""
    started: list[CrashServer] = []

    def make(data_dir: Path, name: str, **env: str) -> CrashServer:
        server = CrashServer(data_dir, tmp_path / f"{name}.log", {**ENV, **env})
        started.append(server)
        return server.start()

    yield make
    for server in started:
        server.stop()


def upload_body(index: int) -> dict[str, Any]:
    """The ``index``-th distinct small field: the 11 x 11 blob with its own density scale."""
    return field_body("blob", scale=1.0 + index / 1000.0, name=f"crash-{index}")


def assert_grids(stored: dict[str, Any], sent: dict[str, Any], what: str) -> None:
    for name in GRID_NAMES:
        got, want = np.array(stored[name]), np.array(sent[name])
        assert got.shape == want.shape, (what, name, got.shape)
        np.testing.assert_array_equal(got, want, err_msg=f"{what}: {name} differs")
    assert stored["bounds"] == sent["bounds"], what
    assert stored["name"] == sent["name"], what


def assert_plan(http: httpx.Client, fid: str, samples: int) -> dict[str, Any]:
    r = http.post(f"/v1/fields/{fid}/plan",
                  json={"start": START, "goal": GOAL, "roadmap": {"samples": samples}})
    assert r.status_code == 200, (fid, r.status_code, r.text)
    plan = r.json()
    assert plan["path"][0] == START and plan["path"][-1] == GOAL, plan["path"]
    assert len(plan["path"]) >= 2
    assert np.isfinite(plan["invasiveness"]) and plan["invasiveness"] >= 0
    assert plan["roadmap"]["samples"] == samples
    return plan


def check_database(path: Path) -> dict[str, int]:
    """PRAGMA integrity_check on the store (read-only, server stopped), and every stored
    roadmap decodes to the counts its row claims: nothing half-written."""
    assert path.exists(), path
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        assert db.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        assert db.execute("PRAGMA foreign_key_check").fetchall() == []
        for key, nv, ne, blob in db.execute(
                "SELECT key, vertex_count, edge_count, arrays FROM roadmaps"):
            arrays = unpack_arrays(blob)  # refuses a blob that is cut short
            assert arrays["vertices"].shape == (nv, 2), key
            assert arrays["edges"].shape == (ne, 2), key
        (fields,) = db.execute("SELECT count(*) FROM fields").fetchone()
        (roadmaps,) = db.execute("SELECT count(*) FROM roadmaps").fetchone()
        return {"fields": fields, "roadmaps": roadmaps}
    finally:
        db.close()


# -- kill -9 during uploads ------------------------------------------------------------------
def test_sigkill_during_uploads_keeps_every_acknowledged_field(make_server, tmp_path):
    store = tmp_path / "store"
    first = make_server(store, "first")
    acked: dict[int, str] = {}  # upload index -> id, for every 201 received
    state: dict[str, Any] = {"in_flight": None, "error": None, "unexpected": None}
    done = threading.Event()

    def stream() -> None:
        began = time.monotonic()
        try:
            with httpx.Client(base_url=first.url, timeout=10.0) as http:
                for index in range(MAX_UPLOADS):
                    if time.monotonic() - began > UPLOAD_SECONDS:
                        return
                    body = upload_body(index)
                    state["in_flight"] = index
                    try:
                        r = http.post("/v1/fields", json=body)
                    except httpx.HTTPError as exc:  # the kill: no answer to this one
                        state["error"] = repr(exc)
                        return
                    if r.status_code != 201:
                        state["unexpected"] = (index, r.status_code, r.text)
                        return
                    acked[index] = r.json()["id"]
                    state["in_flight"] = None
        finally:
            done.set()

    thread = threading.Thread(target=stream, name="uploads", daemon=True)
    began = time.monotonic()
    thread.start()
    try:
        wait_for(lambda: True if (len(acked) >= KILL_AFTER_ACKS
                                  and time.monotonic() - began >= KILL_AFTER_SECONDS)
                 or done.is_set() else None, 30.0, 0.01, "uploads to get going")
        assert not done.is_set(), f"the upload stream ended before the kill: {state}"
        status = first.kill()
    finally:
        done.wait(15.0)
    thread.join(5.0)
    assert not thread.is_alive()
    assert status == -9, status
    assert state["unexpected"] is None, state["unexpected"]
    assert state["error"] is not None, "the stream did not see the server go away"
    in_flight = state["in_flight"]
    print(f"\nuploads: {len(acked)} acknowledged in {time.monotonic() - began:.2f} s before "
          f"SIGKILL; in flight: {in_flight}")
    assert len(acked) >= KILL_AFTER_ACKS
    assert len(set(acked.values())) == len(acked), "distinct uploads got the same id"

    second = make_server(store, "second")
    with httpx.Client(base_url=second.url, timeout=60.0) as http:
        listed = listed_ids(http)
        assert len(listed) == len(set(listed)), "a field is listed twice"
        missing = set(acked.values()) - set(listed)
        assert not missing, f"{len(missing)} acknowledged field(s) lost: {sorted(missing)[:5]}"
        extra = set(listed) - set(acked.values())
        assert len(acked) <= len(listed) <= len(acked) + 1, (len(acked), len(listed))
        print(f"listed after restart: {len(listed)} (in-flight upload landed: {bool(extra)})")

        checked = time.monotonic()
        for index, fid in acked.items():
            r = http.get(f"/v1/fields/{fid}", params={"include": "grids"})
            assert r.status_code == 200, (fid, r.status_code, r.text)
            assert_grids(r.json(), upload_body(index), f"upload {index}")
        for fid in extra:  # only the upload whose answer the kill cut off may have landed
            assert in_flight is not None, f"{fid} is listed but was never uploaded"
            r = http.get(f"/v1/fields/{fid}", params={"include": "grids"})
            assert r.status_code == 200, (fid, r.status_code, r.text)
            assert_grids(r.json(), upload_body(in_flight), f"in-flight upload {in_flight}")

        read = time.monotonic()
        for fid in listed:  # nothing malformed: every listed field reads and plans
            r = http.get(f"/v1/fields/{fid}")
            assert r.status_code == 200, (fid, r.status_code, r.text)
            assert_plan(http, fid, CHECK_SAMPLES)
        print(f"checks: grids {read - checked:.1f} s, plans {time.monotonic() - read:.1f} s")
        assert http.get("/readyz").status_code == 200
    assert second.stop() in (0, -15)
    assert check_database(store / "crowdpath.sqlite3")["fields"] == len(listed)


# -- kill -9 during a roadmap build ----------------------------------------------------------
#: Where the roadmap build is killed (its status says "building" at both):
#: writing - the built roadmap's transaction is being written: killed as soon as the store's
#:           write-ahead log grows (a few hundred kB into a ~12 MB write), before its commit,
#:           so the kill lands inside the transaction (and the roadmap must not be served);
#: stored  - the roadmap has been committed and its arc costs are being computed (so it must
#:           survive: synchronous=FULL).
#: (Killing earlier, while sampling, stores nothing: "writing" covers that outcome too.)
MOMENTS = ("writing", "stored")


def wal_size(store: Path) -> int:
    try:
        return (store / "crowdpath.sqlite3-wal").stat().st_size
    except FileNotFoundError:
        return 0


def kill_during_build(server: CrashServer, http: httpx.Client, href: str, store: Path,
                      moment: str) -> dict[str, Any]:
    """Follow the build's status and SIGKILL the server at ``moment``; the last status."""
    seen: list[tuple[str, str | None]] = []
    wanted = {"writing": ("storing",), "stored": ("arc_costs",)}[moment]

    def reached():
        status = http.get(href).json()
        if not seen or seen[-1] != (status["status"], status["stage"]):
            seen.append((status["status"], status["stage"]))
        assert status["status"] in ("queued", "building"), \
            f"the build ended before the kill point ({moment}): {seen}"
        return status if status["status"] == "building" and status["stage"] in wanted else None

    status = wait_for(reached, BUILD_SECONDS, 0.02, f"the build to reach {moment}")
    if moment == "writing":  # packing the arrays takes seconds; then the write begins
        before = wal_size(store)
        polls = [0]

        def writing():
            polls[0] += 1
            if wal_size(store) > before:
                return True
            if polls[0] % 100 == 0 and http.get(href).json()["stage"] != "storing":
                return False  # the write was over before it could be seen: kill anyway
            return None

        caught = wait_for(writing, BUILD_SECONDS, 0.0005, "the roadmap's write to begin")
        wal = wal_size(store)
    assert server.kill() == -9
    print(f"\nroadmap build killed at {moment} ({status['status']}/{status['stage']}, "
          f"progress {status['progress']}); stages seen: {seen}")
    if moment == "writing":
        print(f"write-ahead log {before} -> {wal} bytes at the kill (write seen: {caught})")
    return status


@pytest.mark.parametrize("moment", MOMENTS)
def test_sigkill_during_roadmap_build_leaves_nothing_half_written(make_server, tmp_path,
                                                                  moment):
    store = tmp_path / "store"
    first = make_server(store, "first")
    with httpx.Client(base_url=first.url, timeout=30.0) as http:
        r = http.post("/v1/fields", json=field_body("blob"))
        assert r.status_code == 201, r.text
        fid = r.json()["id"]
        r = http.post(f"/v1/fields/{fid}/roadmaps", json={"samples": BIG_SAMPLES})
        assert r.status_code == 202, r.text
        href, key = r.json()["href"], r.json()["id"]
        kill_during_build(first, http, href, store, moment)

    second = make_server(store, "second")
    with httpx.Client(base_url=second.url, timeout=120.0) as http:
        r = http.get(f"/v1/fields/{fid}", params={"include": "grids"})
        assert r.status_code == 200, r.text
        assert_grids(r.json(), field_body("blob") | {"name": None}, "the field")
        r = http.get(href)
        assert r.status_code in (200, 404), r.text
        after = r.json() if r.status_code == 200 else None
        print(f"after restart: {r.status_code} {after['status'] if after else 'not found'}")
        if after is not None:  # stored complete before the kill, or recorded as failed
            assert after["status"] in ("ready", "failed"), after
        if moment == "stored":  # committed with synchronous=FULL: it must survive the kill
            assert after is not None and after["status"] == "ready", after
        rebuilt = after is None or after["status"] != "ready"
        if rebuilt:
            r = http.post(f"/v1/fields/{fid}/roadmaps", json={"samples": BIG_SAMPLES})
            assert r.status_code == 202, r.text
            assert r.json()["id"] == key

            def ready():
                status = http.get(href).json()
                assert status["status"] != "failed", status
                return status if status["status"] == "ready" else None

            after = wait_for(ready, BUILD_SECONDS, 0.1, "the rebuild")
        assert after["id"] == key and after["vertices"] > 0 and after["edges"] > 0, after

        plan = assert_plan(http, fid, BIG_SAMPLES)
        assert plan["roadmap"]["id"] == key
        assert (plan["roadmap"]["vertices"], plan["roadmap"]["edges"]) == \
            (after["vertices"], after["edges"])
        builds = metric(http.get("/metrics").text, "crowdpath_roadmap_build_seconds_count")
        assert builds == (1 if rebuilt else 0), "a stored roadmap was rebuilt, or not built"
    assert second.stop() in (0, -15)
    assert check_database(store / "crowdpath.sqlite3") == {"fields": 1, "roadmaps": 1}


# -- liveness during a build -----------------------------------------------------------------
#: Seconds between health checks: a 100k build takes 2 s on a quiet machine now (90 checks
#: at 0.02 s were fewer than HEALTH_MIN_SAMPLES in a clean-clone CI run).
HEALTH_INTERVAL = 0.01
#: The p99 of /healthz during the build may be this much above that of the idle server,
#: measured just before in the same run (the machine is shared: absolute times say little),
#: and always up to HEALTH_P99_SECONDS.
HEALTH_P99_RATIO = 5.0
HEALTH_P99_SECONDS = 0.100
HEALTH_MIN_SAMPLES = 100


def test_health_stays_responsive_while_a_big_roadmap_builds(make_server, tmp_path):
    # The service's own defaults (two build threads, two integration threads).
    server = make_server(tmp_path / "store", "health")
    stop = threading.Event()
    latencies: list[float] = []
    failures: list[str] = []

    def probe(count: int = int(2 * BUILD_SECONDS / HEALTH_INTERVAL),
              into: list[float] = latencies) -> None:
        with httpx.Client(base_url=server.url, timeout=5.0) as http:
            for _ in range(count):
                if stop.is_set():
                    return
                began = time.perf_counter()
                try:
                    code = http.get("/healthz").status_code
                    if code != 200:
                        failures.append(f"status {code}")
                except httpx.HTTPError as exc:
                    failures.append(repr(exc))
                into.append(time.perf_counter() - began)
                stop.wait(HEALTH_INTERVAL)

    idle: list[float] = []
    probe(HEALTH_MIN_SAMPLES, idle)

    with httpx.Client(base_url=server.url, timeout=60.0) as http:
        r = http.post("/v1/fields", json=field_body("blob", (200, 200)))
        assert r.status_code == 201, r.text
        fid = r.json()["id"]
        thread = threading.Thread(target=probe, name="healthz", daemon=True)
        try:
            r = http.post(f"/v1/fields/{fid}/roadmaps", json={"samples": BIG_SAMPLES})
            assert r.status_code == 202, r.text
            href = r.json()["href"]
            began = time.perf_counter()
            thread.start()

            def ready():
                status = http.get(href).json()
                assert status["status"] != "failed", status
                return status if status["status"] == "ready" else None

            status = wait_for(ready, 60.0, 0.2, "the 100k-sample build")
            build = time.perf_counter() - began
        finally:
            stop.set()
            if thread.ident is not None:
                thread.join(10.0)
    assert not thread.is_alive()
    ms = np.array(latencies) * 1000.0
    p50, p99 = np.percentile(ms, [50, 99]) if len(ms) else (np.nan, np.nan)
    idle_p99 = float(np.percentile(np.array(idle) * 1000.0, 99))
    print(f"\nhealthz during a {status['vertices']}-vertex build of {build:.1f} s: "
          f"{len(ms)} samples, p50 {p50:.1f} ms, p99 {p99:.1f} ms, max {ms.max():.1f} ms; "
          f"idle p99 {idle_p99:.1f} ms")
    assert not failures, failures[:3]
    assert len(ms) >= HEALTH_MIN_SAMPLES, f"only {len(ms)} health checks during the build"
    bound = max(HEALTH_P99_SECONDS * 1000.0, HEALTH_P99_RATIO * idle_p99)
    assert p99 < bound, f"healthz p99 {p99:.1f} ms during the build, idle {idle_p99:.1f} ms"
