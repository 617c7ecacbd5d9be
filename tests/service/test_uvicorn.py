"""End to end through a real server: uvicorn in a subprocess on 127.0.0.1, a restart on the
same store, and a Python client generated from the committed OpenAPI document."""

from __future__ import annotations

import importlib
import json
import re
import signal
import socket
from pathlib import Path

import httpx
import pytest

from tests.service.conftest import BLOCK, field_body, metric, plan_body
from tests.service.servers import CrashServer, wait_for

SAMPLES = 600


#: Settings of the servers these tests start (small, so that they come up and plan fast).
SERVER_ENV = {"CROWDPATH_DEFAULT_SAMPLES": str(SAMPLES), "CROWDPATH_MAX_SAMPLES": "5000",
              "CROWDPATH_INTEGRATION_THREADS": "1", "CROWDPATH_CACHE_BYTES": str(256 << 20)}


def Server(data_dir: Path, log_path: Path) -> CrashServer:  # noqa: N802 (a constructor)
    """A real uvicorn server over ``data_dir`` with this module's settings."""
    return CrashServer(data_dir, log_path, SERVER_ENV)


@pytest.fixture
def make_server(tmp_path):
    """Servers for this test, stopped (killed if need be) at teardown."""
    started: list[Server] = []

    def make(data_dir: Path | None = None, name: str = "server") -> Server:
        server = Server(data_dir or tmp_path / "store", tmp_path / f"{name}.log")
        started.append(server)
        return server.start()

    yield make
    for server in started:
        server.stop()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """One server shared by the tests of this module that do not restart it."""
    base = tmp_path_factory.mktemp("uvicorn")
    s = Server(base / "store", base / "server.log")
    try:
        yield s.start()
    finally:
        s.stop()


# -- a real server ----------------------------------------------------------------------------
def test_upload_and_plan_through_uvicorn(server):
    with httpx.Client(base_url=server.url, timeout=60.0) as http:
        r = http.post("/v1/fields", json=field_body("vortex", obstacles=[BLOCK]))
        assert r.status_code in (200, 201), r.text
        fid = r.json()["id"]
        assert r.headers["location"] == f"/v1/fields/{fid}"
        r = http.post(f"/v1/fields/{fid}/plan", json=plan_body(samples=SAMPLES))
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["path"][0] == [1.0, 1.0] and out["path"][-1] == [9.0, 9.0]
        assert out["invasiveness"] <= out["naive"]["invasiveness"] * (1 + 1e-9)
        assert http.get("/readyz").json() == {"status": "ready"}
        bad = http.post(f"/v1/fields/{fid}/plan", json=plan_body(goal=[20, 9]))
        assert bad.status_code == 422
        assert bad.headers["content-type"].startswith("application/problem+json")
        assert bad.json()["pointer"] == "/goal"


def test_service_records_reach_the_log_with_time_and_level(server):
    """uvicorn configures only its own loggers: the service's records (here the open-mode
    warning at startup) must still reach the log, timestamped and levelled."""
    stamped = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} WARNING crowdpath: .*OPEN",
                         re.MULTILINE)
    assert stamped.search(server.log()), server.log()[-2000:]


def send_half_a_body(server, path: str, body: bytes) -> None:
    """POST ``body``'s length as Content-Length, send half of it, and close the socket."""
    head = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
            f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n")
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
        sock.sendall(head.encode() + body[:len(body) // 2])
    # (closed: the server sees the connection end with the body half read)


def test_a_client_that_leaves_mid_body_is_one_info_line_and_a_499(server):
    """A client abort is no server error: one INFO line in the log (no ERROR, no
    traceback) and its own status label in /metrics, 499 as nginx counts it, never 500.
    Through a direct route (plan) and a FastAPI route (upload)."""
    with httpx.Client(base_url=server.url, timeout=60.0) as http:
        upload = http.post("/v1/fields", json=field_body("blob", name="abort"))
        assert upload.status_code in (200, 201), upload.text
        fid = upload.json()["id"]
        cases = [(f"/v1/fields/{fid}/plan", "/v1/fields/{field_id}/plan", plan_body()),
                 ("/v1/fields", "/v1/fields", field_body("vortex", name="left"))]
        for path, route, body in cases:
            before = len(server.log())
            send_half_a_body(server, path, json.dumps(body).encode())

            def counted() -> float | None:
                text = http.get("/metrics").text
                return metric(text, "crowdpath_request_seconds_count", method="POST",
                              route=route, status="499") or None

            assert wait_for(counted, 30, what=f"a 499 for {path}") == 1
            text = http.get("/metrics").text
            assert metric(text, "crowdpath_request_seconds_count", route=route,
                          status="500") == 0
            # The log line is written before the request is counted.
            log = server.log()[before:]
            assert "ERROR" not in log and "Traceback" not in log, log
            lines = [line for line in log.splitlines() if path in line]
            assert len(lines) == 1 and " INFO " in lines[0], log


def test_restart_restores_fields_and_roadmaps(make_server, tmp_path):
    store = tmp_path / "store"
    first = make_server(store, "first")
    body = plan_body(start=[1.0, 5.0], goal=[9.0, 5.0], samples=SAMPLES)
    with httpx.Client(base_url=first.url, timeout=60.0) as http:
        fid = http.post("/v1/fields", json=field_body("blob", obstacles=[BLOCK])).json()["id"]
        before = http.post(f"/v1/fields/{fid}/plan", json=body)
        assert before.status_code == 200, before.text
        roadmap_id = before.json()["roadmap"]["id"]
        assert metric(http.get("/metrics").text, "crowdpath_roadmap_build_seconds_count") == 1
    # uvicorn shuts down gracefully on SIGTERM, then re-raises the signal (exit -15); -9 would
    # mean it had to be killed.
    status = first.stop()
    assert status in (0, -signal.SIGTERM), f"uvicorn did not stop on SIGTERM ({status}):\n" \
        f"{first.log()}"

    second = make_server(store, "second")
    with httpx.Client(base_url=second.url, timeout=60.0) as http:
        listed = http.get("/v1/fields").json()["items"]
        assert [item["id"] for item in listed] == [fid]
        roadmaps = http.get(f"/v1/fields/{fid}/roadmaps").json()
        assert [(rm["id"], rm["status"]) for rm in roadmaps] == [(roadmap_id, "ready")]
        assert http.get(f"/v1/fields/{fid}").json()["roadmaps"][0]["id"] == roadmap_id

        after = http.post(f"/v1/fields/{fid}/plan", json=body)
        assert after.status_code == 200, after.text
        assert after.json()["path"] == before.json()["path"]
        assert after.json()["invasiveness"] == before.json()["invasiveness"]
        assert after.json()["roadmap"] == before.json()["roadmap"]
        text = http.get("/metrics").text
        assert metric(text, "crowdpath_roadmap_build_seconds_count") == 0, "rebuilt, not restored"
        assert metric(text, "crowdpath_cache_misses", cache="roadmaps") == 1


# -- a generated client (the `generated` fixture: tests/service/conftest.py) ----------------
def test_generated_client_has_every_operation(generated):
    for module in ("api.fields.list_fields", "api.fields.get_field", "api.fields.delete_field",
                   "api.planning.plan", "api.planning.plan_batch", "api.planning.matrix",
                   "api.planning.tree", "api.planning.point_query", "api.planning.build",
                   "api.planning.roadmap_status", "api.operations.healthz"):
        importlib.import_module(f"{generated.__name__}.{module}")


def test_generated_client_upload_module_imports(generated):
    importlib.import_module(f"{generated.__name__}.api.fields.upload_field")


def test_generated_client_plans(generated, server):
    """Upload with plain httpx, then plan with the generated client: a typed PlanOut."""
    plan = importlib.import_module(f"{generated.__name__}.api.planning.plan")
    models = importlib.import_module(f"{generated.__name__}.models")
    fid = httpx.post(server.url + "/v1/fields", json=field_body("blob", obstacles=[BLOCK]),
                     timeout=60.0).json()["id"]
    start, goal = [1.0, 2.0], [9.0, 8.0]
    with generated.Client(base_url=server.url, timeout=httpx.Timeout(60.0)) as client:
        request = models.PlanRequest.from_dict(plan_body(start=start, goal=goal,
                                                         samples=SAMPLES))
        result = plan.sync(fid, client=client, body=request)
        assert isinstance(result, models.PlanOut), result
        assert result.path[0] == start and result.path[-1] == goal
        assert result.invasiveness <= result.naive.invasiveness * (1 + 1e-9)
        assert len(result.profile.s) == len(result.profile.invasiveness)

        plan_geojson = importlib.import_module(f"{generated.__name__}.api.planning.plan_geojson")
        feature = plan_geojson.sync(fid, client=client, body=request)
        assert isinstance(feature, models.PlanFeatureOut), feature
        assert feature.geometry.coordinates == result.path

        outside = models.PlanRequest.from_dict(plan_body(start=start, goal=[20.0, 8.0]))
        problem = plan.sync(fid, client=client, body=outside)
        assert isinstance(problem, models.ProblemOut), problem
        assert problem.status == 422 and problem.code == "out_of_bounds"
        assert problem.pointer == "/goal"


def test_generated_client_uploads_and_plans(generated, server):
    upload_field = importlib.import_module(f"{generated.__name__}.api.fields.upload_field")
    plan = importlib.import_module(f"{generated.__name__}.api.planning.plan")
    models = importlib.import_module(f"{generated.__name__}.models")

    start, goal = [1.0, 2.0], [9.0, 8.0]
    with generated.Client(base_url=server.url, timeout=httpx.Timeout(60.0)) as client:
        upload = models.FieldUpload.from_dict(field_body("blob", obstacles=[BLOCK], name="gen"))
        answer = upload_field.sync_detailed(client=client, body=upload)
        assert answer.status_code in (200, 201), answer.content
        summary = answer.parsed
        assert isinstance(summary, models.FieldSummaryOut)
        assert summary.shape == [11, 11] and summary.obstacle_count == 1

        request = models.PlanRequest.from_dict(plan_body(start=start, goal=goal,
                                                         samples=SAMPLES))
        result = plan.sync(summary.id, client=client, body=request)
        assert isinstance(result, models.PlanOut), result
        assert result.path[0] == start and result.path[-1] == goal
        assert result.invasiveness <= result.naive.invasiveness * (1 + 1e-9)
        assert len(result.profile.s) == len(result.profile.invasiveness)

        outside = models.PlanRequest.from_dict(plan_body(start=start, goal=[20.0, 8.0]))
        problem = plan.sync(summary.id, client=client, body=outside)
        assert isinstance(problem, models.ProblemOut), problem
        assert problem.status == 422 and problem.code == "out_of_bounds"
        assert problem.pointer == "/goal"
