"""Roadmap builds in worker processes: the same roadmap as in-process, errors carried back,
and a worker killed mid-build fails only that build (in the library and in a real server)."""

from __future__ import annotations

import os
import signal
import threading

import httpx
import numpy as np
import pytest
from shapely.geometry import box

from core import (
    CancelledError,
    CrowdField,
    InvalidParameterError,
    RoadmapParams,
    build_roadmap,
)
from core.roadmap.prm import BUILT_ARRAYS
from service.build_workers import BuildProcessDied, BuildWorkers
from tests.service.conftest import field_body
from tests.service.servers import CrashServer, wait_for


def blob_field() -> CrowdField:
    y, x = np.mgrid[0:41, 0:41] / 4.0
    density = np.exp(-((x - 5) ** 2 + (y - 5) ** 2) / 4.0)
    zero = np.zeros_like(density)
    return CrowdField.from_grids((0.0, 0.0, 10.0, 10.0), density, 0.3 * density, zero,
                                 0.1 + zero, [box(3.0, 6.5, 4.0, 9.0)])


@pytest.fixture(scope="module")
def workers():
    pool = BuildWorkers(1)
    yield pool
    pool.close()


def test_a_worker_builds_the_same_roadmap_and_reports_its_stages(workers):
    field = blob_field()
    for params in (RoadmapParams(samples=3000, seed=4),
                   RoadmapParams(samples=800, connection="k_nearest", clearance=0.2)):
        stages: list[tuple[str, float]] = []
        built = workers.build(field, params, lambda stage, done: stages.append((stage, done)))
        here = build_roadmap(field, params)
        for name in BUILT_ARRAYS:
            np.testing.assert_array_equal(getattr(built, name), getattr(here, name),
                                          err_msg=name)
            assert getattr(built, name).dtype == getattr(here, name).dtype, name
        assert (built.key, built.radius, built.neighbours) == (here.key, here.radius,
                                                               here.neighbours)
        np.testing.assert_array_equal(built.kdtree.query(field.bounds[:2])[1],
                                      here.kdtree.query(field.bounds[:2])[1])
        assert [s for s, _ in stages][0] == "sampling" and stages[-1] == ("done", 1.0)
        assert [d for _, d in stages] == sorted(d for _, d in stages)


def test_a_field_built_again_is_still_held_after_two_others_arrive():
    """The server and its worker keep the same two most recent fields: building A, B, A
    and then C must drop B on both sides, so that A builds again without being sent (the
    worker once dropped A instead and failed the build with a KeyError)."""
    pool = BuildWorkers(1)
    try:
        a = blob_field()
        b, c = (CrowdField.from_grids(a.bounds, k * a.density, a.velocity_x, a.velocity_y,
                                      a.variance, a.obstacles) for k in (2.0, 3.0))
        params = RoadmapParams(samples=300, seed=1)
        for f in (a, b, a, c, a):
            assert pool.build(f, params).vertex_count > 0
    finally:
        pool.close()


def test_a_build_error_arrives_as_its_own_class_with_its_parameter(workers):
    params = RoadmapParams(samples=500, clearance=20.0)  # wider than the 10 m field
    with pytest.raises(InvalidParameterError) as here:
        build_roadmap(blob_field(), params)
    with pytest.raises(InvalidParameterError) as there:
        workers.build(blob_field(), params)
    assert str(there.value) == str(here.value)
    assert there.value.parameter == here.value.parameter == "clearance"
    # The worker that raised it is still usable.
    assert workers.build(blob_field(), RoadmapParams(samples=300)).vertex_count > 0


def test_a_killed_worker_fails_only_its_build():
    pool = BuildWorkers(1)
    try:
        field = blob_field()
        caught: list[BaseException] = []
        started = threading.Event()

        def progress(stage: str, done: float) -> None:
            started.set()

        def big() -> None:
            try:
                pool.build(field, RoadmapParams(samples=150_000), progress)
            except BaseException as exc:  # noqa: BLE001 - the test looks at it
                caught.append(exc)

        thread = threading.Thread(target=big)
        thread.start()
        assert started.wait(60.0), "the build did not start"
        (pid,) = pool.worker_pids()
        os.kill(pid, signal.SIGKILL)  # as the kernel's out-of-memory killer would
        thread.join(60.0)
        assert len(caught) == 1 and isinstance(caught[0], BuildProcessDied), caught
        assert caught[0].exit_code == -signal.SIGKILL
        assert "killed by signal 9" in str(caught[0])
        after = pool.build(field, RoadmapParams(samples=400))  # a new worker
        assert after.vertex_count > 0 and pool.worker_pids() != [pid]
    finally:
        pool.close()


def test_a_cancelled_build_stops_its_worker_at_once():
    pool = BuildWorkers(1)
    try:
        pool.start()
        (pid,) = pool.worker_pids()

        reports: list[str] = []
        gave_up = threading.Event()

        def cancel(stage: str, done: float) -> None:
            if not reports:  # the build has begun: give up half a second into it
                threading.Timer(0.5, gave_up.set).start()
            reports.append(stage)
            if gave_up.is_set():
                raise CancelledError("the request gave up")

        with pytest.raises(CancelledError):
            pool.build(blob_field(), RoadmapParams(samples=200_000), cancel)
        # Noticed within a heartbeat, not at the next stage: the repeats of the last report.
        assert reports.count("sampling") > 1, reports
        assert pid not in pool.worker_pids()  # killed, not left building for nobody
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
        assert pool.build(blob_field(), RoadmapParams(samples=300)).vertex_count > 0
    finally:
        pool.close()


def build_worker_pids(server_pid: int) -> list[int]:
    """The server's build worker processes (children running service.build_workers)."""
    found = []
    for task in os.listdir(f"/proc/{server_pid}/task"):
        with open(f"/proc/{server_pid}/task/{task}/children") as f:
            for child in f.read().split():
                try:
                    with open(f"/proc/{child}/cmdline", "rb") as cmd:
                        if b"service.build_workers" in cmd.read():
                            found.append(int(child))
                except OSError:
                    pass
    return found


def test_a_server_whose_build_worker_is_killed_reports_the_build_failed_and_serves_on(
        tmp_path):
    server = CrashServer(tmp_path / "store", tmp_path / "server.log",
                         {"CROWDPATH_REQUEST_TIMEOUT": "120"}).start()
    try:
        with httpx.Client(base_url=server.url, timeout=120.0) as http:
            fid = http.post("/v1/fields", json=field_body("blob", (100, 100))).json()["id"]
            r = http.post(f"/v1/fields/{fid}/roadmaps", json={"samples": 120_000})
            assert r.status_code == 202, r.text
            href = r.json()["href"]
            wait_for(lambda: True if http.get(href).json()["stage"] not in ("queued",)
                     else None, 60.0, 0.05, "the build to start")
            (worker,) = wait_for(lambda: build_worker_pids(server.pid) or None, 30.0, 0.05,
                                 "the build worker")
            os.kill(worker, signal.SIGKILL)
            status = wait_for(lambda: (s := http.get(href).json())["status"] == "failed"
                              and s or None, 60.0, 0.05, "the build to be reported failed")
            assert status["error"]["code"] == "build_died", status
            assert "killed by signal 9" in status["error"]["detail"]
            assert http.get("/healthz").status_code == 200
            # The server goes on: a plan builds its (small) roadmap on a new worker.
            plan = http.post(f"/v1/fields/{fid}/plan", json={
                "start": [1, 1], "goal": [9, 9], "roadmap": {"samples": 500}})
            assert plan.status_code == 200, plan.text
            assert server.proc.poll() is None
    finally:
        server.stop()


def test_a_worker_whose_server_dies_mid_build_stops_quietly():
    pool = BuildWorkers(1)
    pool.start()
    (pid,) = pool.worker_pids()
    (worker,) = pool._idle
    worker.fields[blob_field().digest] = None
    worker.conn.send(("field", blob_field().digest, blob_field()))
    worker.conn.send(("build", blob_field().digest, RoadmapParams(samples=150_000)))
    assert worker.conn.recv()[0] == "progress"  # building
    worker.conn.close()  # the server's end goes away, as when it is killed
    worker.sock.close()
    code = worker.process.wait(60.0)
    assert code == 0, code  # it noticed at its next report and ended (an error: exit 1)
