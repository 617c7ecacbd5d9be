"""The client openapi-python-client generates from the committed spec (with the committed
config), against live uvicorn servers: every operation, typed answers and typed problems.

Each test calls the operations through :func:`operation`, which records them; the last test
checks that every operation of the spec was called (a new operation needs a test here).
"""

from __future__ import annotations

import importlib
import importlib.util
import io
import json
import os
import re
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path
from types import ModuleType
from typing import Any

import httpx
import pytest

from tests.service.conftest import BLOCK, SPEC, field_body
from tests.service.servers import CrashServer, wait_for

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "openapi" / "client_example.py"
SAMPLES = 600
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ZIP_MAGIC = b"PK\x03\x04"

#: A server that plans fast (small roadmaps).
SERVER_ENV = {"CROWDPATH_DEFAULT_SAMPLES": str(SAMPLES), "CROWDPATH_MAX_SAMPLES": "5000",
              "CROWDPATH_INTEGRATION_THREADS": "1", "CROWDPATH_CACHE_BYTES": str(256 << 20)}

#: A server with one heavy thread, no queue and a short timeout: a large roadmap's plan
#: is answered 504, and anything heavy meanwhile 503.
TIGHT_ENV = {**SERVER_ENV, "CROWDPATH_HEAVY_THREADS": "1", "CROWDPATH_HEAVY_QUEUE": "0",
             "CROWDPATH_REQUEST_TIMEOUT": "0.5", "CROWDPATH_MAX_SAMPLES": "60000"}

#: Samples of a roadmap that takes well over TIGHT_ENV's timeout to build (~2 s).
SLOW_SAMPLES = 50_000

CALLED: set[str] = set()


def operation(generated: ModuleType, name: str) -> ModuleType:
    """The module of operation ``name`` (e.g. ``planning.plan``), recorded as called."""
    CALLED.add(name.rsplit(".", 1)[-1])
    return importlib.import_module(f"{generated.__name__}.api.{name}")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    base = tmp_path_factory.mktemp("generated-client")
    s = CrashServer(base / "store", base / "server.log", SERVER_ENV)
    try:
        yield s.start()
    finally:
        s.stop()


@pytest.fixture(scope="module")
def tight(tmp_path_factory):
    base = tmp_path_factory.mktemp("generated-client-tight")
    s = CrashServer(base / "store", base / "server.log", TIGHT_ENV)
    try:
        yield s.start()
    finally:
        s.stop()


@pytest.fixture
def models(generated):
    return importlib.import_module(f"{generated.__name__}.models")


@pytest.fixture
def client(generated, server):
    """A plain (unauthenticated) Client: the service runs open."""
    with generated.Client(base_url=server.url, timeout=httpx.Timeout(60.0)) as c:
        yield c


@pytest.fixture
def field_id(generated, models, client) -> str:
    upload = operation(generated, "fields.upload_field")
    answer = upload.sync_detailed(client=client, body=models.FieldUpload.from_dict(
        field_body("blob", obstacles=[BLOCK], name="generated")))
    assert answer.status_code in (200, 201), answer.content
    assert isinstance(answer.parsed, models.FieldSummaryOut)
    return answer.parsed.id


def types_module(generated: ModuleType) -> ModuleType:
    return importlib.import_module(f"{generated.__name__}.types")


def eth_text() -> str:
    """Tracks in the ETH/UCY layout (frame ped_id x y): six people along two lanes."""
    rows = []
    for person in range(6):
        y = 2.0 + person
        for step in range(15):
            x = 1.0 + 0.5 * step if person % 2 else 8.0 - 0.5 * step
            rows.append(f"{10 * step} {person + 1} {x:.2f} {y:.2f}")
    return "\n".join(rows) + "\n"


def csv_text() -> str:
    lines = ["id,t,x,y"]
    for person in range(4):
        for step in range(12):
            lines.append(f"p{person},{0.4 * step:.1f},{1 + 0.5 * step:.2f},{2.0 + person:.1f}")
    return "\n".join(lines) + "\n"


# -- fields -----------------------------------------------------------------------------------
def test_fields_upload_read_list_npz_and_delete(generated, models, client, field_id):
    File = types_module(generated).File
    got = operation(generated, "fields.get_field").sync(field_id, client=client,
                                                        include="grids")
    assert isinstance(got, models.FieldOut), got
    assert got.id == field_id and len(got.density) == 11 and got.obstacle_count == 1

    page = operation(generated, "fields.list_fields").sync(client=client, limit=1000)
    assert isinstance(page, models.FieldPage)
    assert field_id in [item.id for item in page.items]

    npz = operation(generated, "fields.get_field_npz").sync(field_id, client=client)
    assert isinstance(npz, File), npz
    data = npz.payload.read()
    assert data[:4] == ZIP_MAGIC
    assert {"density.npy", "bounds.npy"} <= set(zipfile.ZipFile(io.BytesIO(data)).namelist())

    # The archive uploads again (a File body, application/octet-stream) to the same field.
    again = operation(generated, "fields.upload_field").sync_detailed(
        client=client, body=File(payload=io.BytesIO(data), mime_type="application/x-npz"))
    assert again.status_code == 200 and again.parsed.id == field_id

    # Another field, deleted: 204, then a typed 404 naming the id.
    other = operation(generated, "fields.upload_field").sync(
        client=client, body=models.FieldUpload.from_dict(field_body("uniform")))
    delete = operation(generated, "fields.delete_field")
    assert delete.sync_detailed(other.id, client=client).status_code == 204
    gone = delete.sync(other.id, client=client)
    assert isinstance(gone, models.ProblemOut), gone
    assert gone.code is models.ProblemCode.NOT_FOUND and gone.id == other.id


def test_estimates_from_an_eth_text_file_a_csv_file_and_json(generated, models, client):
    File = types_module(generated).File
    estimate = operation(generated, "fields.estimate")
    eth = estimate.sync_detailed(client=client, body=File(payload=io.BytesIO(
        eth_text().encode())), frame_interval=0.4, cell_size=1.0, name="eth text")
    assert eth.status_code in (200, 201), eth.content
    assert isinstance(eth.parsed, models.EstimatedFieldOut)
    assert eth.parsed.estimate.tracks == 6 and eth.parsed.name == "eth text"

    # A file body is sent as text/plain by the generated client: `format` says it is CSV.
    csv = estimate.sync_detailed(client=client, body=File(payload=io.BytesIO(
        csv_text().encode())), format_=models.TrackFileFormat.CSV, cell_size=1.0)
    assert csv.status_code in (200, 201), csv.content
    assert csv.parsed.estimate.tracks == 4

    tracks = [{"id": k, "t": [0.0, 0.4, 0.8], "x": [1.0, 1.5, 2.0], "y": [2.0 + k] * 3}
              for k in range(3)]
    js = estimate.sync(client=client, body=models.EstimateRequest.from_dict(
        {"tracks": tracks, "cell_size": 1.0}))
    assert isinstance(js, models.EstimatedFieldOut) and js.estimate.tracks == 3

    bad = estimate.sync(client=client, body=File(payload=io.BytesIO(b"0 1 1.0\n")),
                        frame_interval=0.4)
    assert isinstance(bad, models.ProblemOut), bad
    assert bad.code is models.ProblemCode.INVALID_TRACKS and bad.line == 1


# -- planning ---------------------------------------------------------------------------------
def test_plans_batches_matrices_trees_and_point_queries(generated, models, client, field_id):
    roadmap = {"samples": SAMPLES}
    plan = operation(generated, "planning.plan").sync(
        field_id, client=client, body=models.PlanRequest.from_dict(
            {"start": [1, 2], "goal": [9, 8], "roadmap": roadmap}))
    assert isinstance(plan, models.PlanOut), plan
    assert plan.path[0] == [1, 2] and plan.path[-1] == [9, 8]

    feature = operation(generated, "planning.plan_geojson").sync(
        field_id, client=client, body=models.PlanRequest.from_dict(
            {"start": [1, 2], "goal": [9, 8], "roadmap": roadmap}))
    assert isinstance(feature, models.PlanFeatureOut), feature
    assert feature.geometry.coordinates == plan.path
    assert isinstance(feature.properties, models.PlanPropertiesOut)
    assert feature.properties.invasiveness == plan.invasiveness
    assert feature.properties.roadmap.id == plan.roadmap.id

    batch = operation(generated, "planning.plan_batch").sync(
        field_id, client=client, body=models.BatchRequest.from_dict(
            {"pairs": [{"start": [1, 2], "goal": [9, 8]}, {"start": [5, 5], "goal": [9, 8]}],
             "roadmap": roadmap}))
    assert isinstance(batch, models.BatchOut)
    assert batch.results[0].status == 200 and batch.results[0].plan.path == plan.path
    inside = batch.results[1].problem  # (5, 5) is inside BLOCK
    assert inside.code is models.ProblemCode.BLOCKED_POINT and inside.pointer == "/pairs/1/start"
    assert inside.point == [5, 5]

    matrix = operation(generated, "planning.matrix").sync(
        field_id, client=client, body=models.MatrixRequest.from_dict(
            {"starts": [[1, 2], [1, 8]], "goals": [[9, 8]], "roadmap": roadmap}))
    assert isinstance(matrix, models.MatrixOut), matrix
    assert len(matrix.invasiveness) == 2 and len(matrix.invasiveness[0]) == 1

    tree = operation(generated, "planning.tree").sync(
        field_id, client=client, body=models.TreeRequest.from_dict(
            {"root": [1, 2], "roadmap": roadmap}))
    assert isinstance(tree, models.TreeOut), tree
    assert len(tree.points) == len(tree.parent) == len(tree.cost)

    values = operation(generated, "planning.point_query").sync(
        field_id, client=client, body=models.PointQuery.from_dict({"points": [[1, 2], [9, 8]]}))
    assert isinstance(values, models.PointQueryOut) and len(values.density) == 2

    outside = operation(generated, "planning.plan").sync(
        field_id, client=client, body=models.PlanRequest.from_dict(
            {"start": [1, 2], "goal": [20, 8], "roadmap": roadmap}))
    assert isinstance(outside, models.ProblemOut), outside
    assert outside.code is models.ProblemCode.OUT_OF_BOUNDS and outside.pointer == "/goal"
    assert outside.point == [20, 8] and outside.bounds == [0, 0, 10, 10]


def test_a_route_graph_comes_back_scored(generated, models, client, field_id):
    from service.schemas import ROUTE_GRAPH_EXAMPLE
    scored = operation(generated, "planning.score_route_graph").sync(
        field_id, client=client, body=models.RouteGraphIn.from_dict(ROUTE_GRAPH_EXAMPLE),
        cost_scale=2.0, clearance=0.1)
    assert isinstance(scored, models.RouteGraphOut), scored
    edges = [f for f in scored.to_dict()["features"] if f["geometry"]["type"] != "Point"]
    assert len(edges) == 3
    assert all(set(e["properties"]["metadata"]) >= {"invasiveness", "duration", "length",
                                                    "mean_speed", "blocked"} for e in edges)
    bad = dict(ROUTE_GRAPH_EXAMPLE, features=ROUTE_GRAPH_EXAMPLE["features"][:3] + [
        {"type": "Feature", "properties": {"id": 9, "startid": 0},
         "geometry": {"type": "LineString", "coordinates": []}}])
    problem = operation(generated, "planning.score_route_graph").sync(
        field_id, client=client, body=models.RouteGraphIn.from_dict(bad))
    assert isinstance(problem, models.ProblemOut), problem
    assert problem.code is models.ProblemCode.INVALID_GRAPH
    assert problem.pointer == "/features/3/properties/endid" and problem.feature == 3


def test_nav_paths_and_speed_masks_for_nav2(generated, models, client, field_id):
    File = types_module(generated).File
    nav = operation(generated, "planning.plan_nav_path").sync(
        field_id, client=client, body=models.NavPathRequest.from_dict(
            {"start": [1, 2], "goal": [9, 8], "roadmap": {"samples": SAMPLES},
             "path_density": 0.25, "frame_id": "map"}))
    assert isinstance(nav, models.NavPathOut), nav
    assert nav.header.frame_id == "map" and (nav.header.stamp.sec, nav.header.stamp.nanosec) == (0, 0)
    first, last = nav.poses[0].pose.position, nav.poses[-1].pose.position
    assert [first.x, first.y] == [1, 2] and [last.x, last.y] == [9, 8]
    assert len(nav.timing) == len(nav.poses) and nav.timing[-1].t == nav.totals.duration

    mask = operation(generated, "nav2.get_speed_mask").sync(field_id, client=client,
                                                            max_speed=1.5, resolution=0.5)
    assert isinstance(mask, File), mask
    data = mask.payload.read()
    assert data[:4] == ZIP_MAGIC
    assert sorted(zipfile.ZipFile(io.BytesIO(data)).namelist()) == [
        "filter_info.yaml", "speed_mask.pgm", "speed_mask.yaml"]
    bad = operation(generated, "nav2.get_speed_mask").sync(field_id, client=client,
                                                           max_speed=1.0, min_speed=2.0)
    assert isinstance(bad, models.ProblemOut), bad
    assert bad.code is models.ProblemCode.INVALID_PARAMETER and bad.pointer == "/max_speed"


def test_roadmap_builds_and_their_status(generated, models, client, field_id):
    spec = models.RoadmapSpec.from_dict({"samples": 700, "seed": 3})
    started = operation(generated, "planning.build").sync_detailed(field_id, client=client,
                                                                   body=spec)
    assert started.status_code in (200, 202), started.content
    assert isinstance(started.parsed, models.RoadmapStatusOut)
    status = operation(generated, "planning.roadmap_status")

    def ready():
        s = status.sync(field_id, started.parsed.id, client=client)
        return s if isinstance(s, models.RoadmapStatusOut) and s.status == "ready" else None

    done = wait_for(ready, 60.0, 0.1, "the roadmap build")
    assert done.vertices > 0
    listed = operation(generated, "planning.list_roadmaps").sync(field_id, client=client)
    assert started.parsed.id in [r.id for r in listed]
    unknown = status.sync(field_id, "nope", client=client)
    assert isinstance(unknown, models.ProblemOut) and unknown.code is models.ProblemCode.NOT_FOUND

    over = operation(generated, "planning.build").sync(
        field_id, client=client, body=models.RoadmapSpec.from_dict({"samples": 6000}))
    assert isinstance(over, models.ProblemOut), over
    assert over.status == 413 and over.code is models.ProblemCode.LIMIT_EXCEEDED
    assert over.maximum == 5000 and over.actual == 6000 and over.pointer == "/samples"

    # A ready roadmap has no build to cancel: a typed 409; an unknown one a typed 404.
    cancel = operation(generated, "planning.cancel_build")
    ready_one = cancel.sync_detailed(field_id, started.parsed.id, client=client)
    assert ready_one.status_code == 409, ready_one.content
    assert ready_one.parsed.code is models.ProblemCode.ROADMAP_READY
    missing = cancel.sync(field_id, "nope", client=client)
    assert isinstance(missing, models.ProblemOut)
    assert missing.code is models.ProblemCode.NOT_FOUND


def test_render_answers_png_bytes(generated, models, client, field_id):
    File = types_module(generated).File
    render = operation(generated, "render.render")
    picture = render.sync(field_id, client=client, start="1,2", goal="9,8", samples=SAMPLES,
                          width=300)
    assert isinstance(picture, File), picture
    assert picture.payload.read()[:8] == PNG_MAGIC

    half = render.sync(field_id, client=client, start="1,2")
    assert isinstance(half, models.ProblemOut), half
    assert half.code is models.ProblemCode.VALIDATION_ERROR and half.pointer == "/goal"


# -- maps -------------------------------------------------------------------------------------
def test_maps_upload_read_list_obstacles_render_and_delete(generated, models, client):
    """A map as a multipart body (MapUpload of two Files), then every map operation."""
    from tests.service.test_openapi_problems import map_files

    File = types_module(generated).File
    parts = map_files(4)
    body = models.MapUpload(
        yaml=File(payload=io.BytesIO(parts["yaml"][1]), file_name="m.yaml"),
        image=File(payload=io.BytesIO(parts["image"][1]), file_name="m.png"),
        frame_id="site", name="generated")
    upload = operation(generated, "maps.upload_map").sync_detailed(client=client, body=body)
    assert upload.status_code in (200, 201), upload.content
    site = upload.parsed
    assert isinstance(site, models.MapOut) and site.frame_id == "site"
    assert site.bounds == [0.0, 0.0, 6.0, 4.0] and site.obstacles == 1

    got = operation(generated, "maps.get_map").sync(site.id, client=client)
    assert isinstance(got, models.MapOut) and got.id == site.id
    page = operation(generated, "maps.list_maps").sync(client=client, limit=100)
    assert isinstance(page, models.MapPage) and site.id in [m.id for m in page.items]
    geojson = operation(generated, "maps.get_map_obstacles").sync_detailed(site.id,
                                                                          client=client)
    assert geojson.status_code == 200
    assert json.loads(geojson.content)["type"] == "FeatureCollection"
    picture = operation(generated, "maps.render_map").sync(site.id, client=client)
    assert isinstance(picture, File) and picture.payload.read()[:8] == PNG_MAGIC

    bad = operation(generated, "maps.upload_map").sync(client=client, body=models.MapUpload(
        yaml=File(payload=io.BytesIO(b"image: m.png\n"), file_name="m.yaml"),
        image=File(payload=io.BytesIO(parts["image"][1]), file_name="m.png")))
    assert isinstance(bad, models.ProblemOut), bad
    assert bad.code is models.ProblemCode.INVALID_MAP and bad.pointer == "/yaml/resolution"

    delete = operation(generated, "maps.delete_map")
    assert delete.sync_detailed(site.id, client=client).status_code == 204
    gone = delete.sync(site.id, client=client)
    assert isinstance(gone, models.ProblemOut) and gone.code is models.ProblemCode.NOT_FOUND


# -- operations -------------------------------------------------------------------------------
def test_probes_and_metrics(generated, client):
    assert operation(generated, "operations.healthz").sync_detailed(
        client=client).status_code == 200
    ready = operation(generated, "operations.readyz").sync(client=client)
    assert ready.status == "ready"
    metrics = operation(generated, "operations.metrics").sync_detailed(client=client)
    assert metrics.status_code == 200 and b"crowdpath_" in metrics.content


# -- overload and timeout ---------------------------------------------------------------------
def test_a_504_and_a_503_reach_the_caller_as_typed_problems(generated, models, tight):
    """One heavy thread, no queue, a 0.5 s timeout: a plan that builds a large roadmap is
    answered 504 (timeout); while it holds the thread, a grids.npz read is answered 503
    (overloaded) with Retry-After, both typed ProblemOut, the header in sync_detailed."""
    with generated.Client(base_url=tight.url, timeout=httpx.Timeout(60.0)) as c:
        fid = operation(generated, "fields.upload_field").sync(
            client=c, body=models.FieldUpload.from_dict(field_body("blob"))).id
        plan = operation(generated, "planning.plan")
        npz = operation(generated, "fields.get_field_npz")
        answers: list[Any] = []
        refused = None
        # The window is the slow plan's hold on the thread (its 0.5 s). A read sent before
        # the plan takes the thread would take it instead (and the plan be the one refused),
        # so the reads start once the metrics show the plan running; on a busy machine the
        # window may still close first, so try a few seeds.
        for seed in range(8):
            # The previous seed's cancelled work may still hold the thread: start from a quiet
            # pool, so the 503 seen below is this seed's plan holding it.
            wait_for(lambda: heavy_load(c) == (0.0, 0.0) or None, 120, 0.05,
                     "the heavy pool to go quiet")
            answers.clear()
            slow = threading.Thread(target=lambda seed=seed: answers.append(plan.sync_detailed(
                fid, client=c, body=models.PlanRequest.from_dict(
                    {"start": [1, 1], "goal": [9, 9],
                     "roadmap": {"samples": SLOW_SAMPLES, "seed": 100 + seed}}))))
            slow.start()
            while slow.is_alive() and heavy_load(c)[0] == 0:
                time.sleep(0.01)
            while slow.is_alive() and refused is None:
                r = npz.sync_detailed(fid, client=c)
                refused = r if r.status_code == 503 else None
            slow.join(60)
            if refused is not None:
                break
        assert refused is not None, "no 503 while the only heavy thread was busy"
        assert isinstance(refused.parsed, models.ProblemOut), refused.content
        assert refused.parsed.code is models.ProblemCode.OVERLOADED
        assert refused.headers["Retry-After"] == "1"

        timed_out = answers[-1]
        assert timed_out.status_code == 504, timed_out.content
        assert isinstance(timed_out.parsed, models.ProblemOut)
        assert timed_out.parsed.code is models.ProblemCode.TIMEOUT


def heavy_load(client) -> tuple[float, float]:
    """The service's heavy requests (running, queued), from its metrics."""
    text = client.get_httpx_client().get("/metrics").text
    return tuple(float(re.search(rf"^crowdpath_heavy_{name} (\S+)$", text, re.M).group(1))
                 for name in ("running", "queued"))


def load_example(generated) -> ModuleType:
    spec = importlib.util.spec_from_file_location("client_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_example_helper_raises_one_exception_with_the_problem(generated, models, tight):
    """ok() answers the typed value or raises ProblemError, whose retry_after a caller can
    wait for (the previous test's cancelled build may still hold the only heavy thread)."""
    example = load_example(generated)
    with generated.Client(base_url=tight.url, timeout=httpx.Timeout(60.0)) as c:
        upload = operation(generated, "fields.upload_field")
        body = models.FieldUpload.from_dict(field_body("vortex"))
        # Waits as long as a cancelled build may take to reach its next check on a busy
        # machine (a deadline, not a count of tries).
        deadline = time.monotonic() + 120
        while True:
            try:
                fid = example.ok(upload.sync_detailed(client=c, body=body)).id
                break
            except example.ProblemError as error:
                assert error.status == 503 and error.problem.code is models.ProblemCode.OVERLOADED
                if time.monotonic() > deadline:
                    pytest.fail("the heavy pool stayed busy for 120 s")
                time.sleep(min(error.retry_after, 0.2))  # (the service asks for 1 s)
        with pytest.raises(example.ProblemError) as caught:
            example.ok(operation(generated, "planning.plan").sync_detailed(
                fid, client=c, body=models.PlanRequest.from_dict(
                    {"start": [1, 1], "goal": [9, 9],
                     "roadmap": {"samples": SLOW_SAMPLES, "seed": 7}})))
        assert caught.value.status == 504
        assert caught.value.problem.code is models.ProblemCode.TIMEOUT
        assert caught.value.retry_after is None
        assert "504 timeout: " in str(caught.value)


# -- the docs' client example (docs/clients.md) -----------------------------------------------
def test_the_readme_example_runs_against_a_live_server(generated, server):
    base = Path(generated.__file__).parents[1]
    env = dict(os.environ, PYTHONPATH=str(base))
    done = subprocess.run([sys.executable, str(EXAMPLE), server.url], env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    first, second = done.stdout.strip().splitlines()
    social, naive, end = first.split(" ", 2)
    assert float(social) <= float(naive) * (1 + 1e-9) and json.loads(end) == [9, 5]
    assert second == "422 out_of_bounds /goal"
    CALLED.update({"upload_field", "plan"})


def test_the_readme_example_type_checks_with_a_plain_client(generated, tmp_path):
    """mypy --strict on the example (the generated package's own code is not checked)."""
    base = Path(generated.__file__).parents[1]
    done = subprocess.run(
        [sys.executable, "-m", "mypy", "--strict", "--follow-imports=silent",
         "--cache-dir", str(tmp_path / "mypy-cache"), str(EXAMPLE)],
        env=dict(os.environ, MYPYPATH=str(base)), capture_output=True, text=True,
        timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr


def test_a_keyed_service_answers_a_plain_client_401_as_a_typed_problem(generated, models,
                                                                       tmp_path):
    """With keys, the plain client gets a typed 401 with WWW-Authenticate; an
    AuthenticatedClient with a valid key gets through."""
    from service.auth import key_digest
    keys = json.dumps({key_digest("k1"): {"tenant": "t1", "role": "read-write"}})
    s = CrashServer(tmp_path / "store", tmp_path / "keyed.log",
                    {**SERVER_ENV, "CROWDPATH_API_KEYS": keys})
    s.start()
    try:
        list_fields = operation(generated, "fields.list_fields")
        with generated.Client(base_url=s.url) as plain:
            r = list_fields.sync_detailed(client=plain)
        assert r.status_code == 401 and isinstance(r.parsed, models.ProblemOut)
        assert r.parsed.code is models.ProblemCode.UNAUTHORIZED
        assert r.headers["WWW-Authenticate"].startswith("Bearer")
        with generated.AuthenticatedClient(base_url=s.url, token="k1") as keyed:
            page = list_fields.sync(client=keyed)
        assert isinstance(page, models.FieldPage) and page.items == []
    finally:
        s.stop()


# -- coverage ---------------------------------------------------------------------------------
def test_every_operation_of_the_spec_was_called():
    """(Runs last in this file.) Every operationId of the committed spec went through the
    generated client in the tests above."""
    spec = json.loads(SPEC.read_text())
    ids = {op["operationId"] for item in spec["paths"].values() for op in item.values()}
    assert ids - CALLED == set(), f"operations no test here calls: {sorted(ids - CALLED)}"
