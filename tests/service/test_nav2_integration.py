"""docs/nav2-integration.md run as pasted against a live server with Nav2's own files: the
depot map uploaded, a crowd on it, a nav_msgs/Path plan, the depot's route graph scored and a
speed mask fetched (issue 36, item 6).

Every ```sh block of the page is run in order with bash, in a scratch directory, with
``MAPS`` and ``GRAPHS`` set to the folder of Nav2's example files and the page's address
(``localhost:8000``) replaced by the test server's. A curl command's answer is checked
against the ```json block after it as the README's example is (status, member names, ids,
values to the digits shown: tests/service/test_readme.py); the files the commands write are
then checked by the laws of their format.
"""

from __future__ import annotations

import io
import json
import math
import shutil
import subprocess
import zipfile

import httpx
import pytest
import shapely
import shapely.geometry
import yaml

from tests.service.servers import ROOT, ServeProcess, wait_for
from tests.service.test_readme import (
    README_ADDRESS,
    READY_SECONDS,
    disagreements,
    ids,
    names,
    ready,
    shown_answer,
    shown_ids,
    shown_names,
    worked_example,
)

PAGE = ROOT / "docs" / "nav2-integration.md"
NAV2 = ROOT.parent / "shared" / "data" / "maps" / "nav2"
COMMAND_SECONDS = 300.0

pytestmark = [
    pytest.mark.skipif(not (NAV2 / "depot.yaml").is_file(),
                       reason=f"Nav2's example files not found at {NAV2}"),
    pytest.mark.skipif(shutil.which("curl") is None, reason="the page's commands use curl"),
]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    base = tmp_path_factory.mktemp("nav2-site")
    served = ServeProcess(base / "store", base / "server.log", env={"PYTHONPATH": str(ROOT)})
    served.start()
    try:
        wait_for(lambda: ready(served.url), READY_SECONDS, interval=0.5, what="/readyz")
        yield served
    finally:
        served.stop()


def test_the_page_has_its_five_steps():
    pairs = worked_example(PAGE.read_text(), None)
    assert len(pairs) >= 6, pairs
    assert sum(expected is not None for _, expected in pairs) >= 3


def test_the_worked_integration_runs_as_the_page_says(server, tmp_path):
    address = server.url.removeprefix("http://")
    env = {"PATH": "/usr/bin:/bin:/usr/local/bin", "MAPS": str(NAV2), "GRAPHS": str(NAV2),
           "HOME": str(tmp_path)}
    answers: list = []
    for command, expected in worked_example(PAGE.read_text(), None):
        is_curl = command.lstrip().startswith("curl ")
        if is_curl:
            assert README_ADDRESS in command, command
            command = command.replace(README_ADDRESS, address).replace(
                "curl -s", "curl -s -w '\\n%{http_code}'", 1)
        done = subprocess.run(["bash", "-c", command], capture_output=True, text=True,
                              env=env, cwd=tmp_path, timeout=COMMAND_SECONDS, check=False)
        assert done.returncode == 0, (command, done.stderr)
        if not is_curl:
            continue
        body, _, status = done.stdout.rpartition("\n")
        assert 200 <= int(status) < 300, (command, status, body[:500])
        answers.append(json.loads(body) if body.startswith("{") else None)
        if expected is None:
            continue
        answer = json.loads(body)
        missing = shown_names(expected) - names(answer)
        assert not missing, (command, f"the page shows {sorted(missing)}", answer)
        unknown = shown_ids(expected) - ids(answer) - {answer.get("map_id")}
        assert not unknown, (command, f"the page shows ids {sorted(unknown)}", answer)
        wrong = disagreements(shown_answer(expected), answer)
        assert not wrong, (command, "the page shows other values", wrong)

    # Every pose of the plan keeps the clearance it asked for from the map's walls.
    site_map, nav_path = answers[0], next(a for a in answers if a and "poses" in a)
    walls = shapely.union_all([shapely.geometry.shape(f["geometry"]) for f in httpx.get(
        server.url + site_map["href"] + "/obstacles.geojson", timeout=60).json()["features"]])
    poses = shapely.points([[p["pose"]["position"]["x"], p["pose"]["position"]["y"]]
                            for p in nav_path["poses"]])
    assert shapely.distance(walls, poses).min() >= 0.3 - 1e-9
    assert all(abs(math.hypot(p["pose"]["orientation"]["z"], p["pose"]["orientation"]["w"])
                   - 1.0) < 1e-12 for p in nav_path["poses"])

    # The files the commands wrote, by their formats' laws.
    graph = json.loads((tmp_path / "depot_graph_scored.geojson").read_text())
    sent = json.loads((NAV2 / "depot_graph.geojson").read_text())
    assert len(graph["features"]) == len(sent["features"])
    edges = [f for f in graph["features"] if "startid" in f["properties"]]
    assert edges and all(math.isfinite(e["properties"]["cost"]) and
                         e["properties"]["cost"] >= 0 for e in edges)
    mask = tmp_path / "speed_mask"
    with zipfile.ZipFile(tmp_path / "speed_mask.zip") as archive:
        assert sorted(archive.namelist()) == sorted(p.name for p in mask.iterdir())
    placed = yaml.safe_load((mask / "speed_mask.yaml").read_text())
    assert placed["mode"] == "scale" and placed["image"] == "speed_mask.pgm"
    assert placed["origin"][:2] == [0.0, 0.0] and placed["resolution"] == 0.1
    header = io.BytesIO((mask / "speed_mask.pgm").read_bytes()).read(2)
    assert header == b"P5"
