"""The TypeScript client recipe of docs/typescript-client.md, as a user follows it:
``npm ci`` in ``clients/typescript``, ``npm run generate`` (openapi-typescript 7 types from the
committed spec), ``npm run check`` (``tsc --noEmit`` on the example) and ``npm run example``
against a live ``crowdpath serve`` that asks for an API key.

``npm ci`` runs once and is kept (``clients/typescript/node_modules``, ignored by git):
``clients/typescript/install`` runs it again only when ``package-lock.json`` changes.
Skipped only where node or npm is not installed (CI has both: ``.ci/system-packages``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from service.auth import key_digest
from tests.service.servers import ServeProcess

ROOT = Path(__file__).resolve().parents[2]
PROJECT = ROOT / "clients" / "typescript"
SPEC = ROOT / "openapi" / "openapi.json"
KEY = "ts-example-key"

#: A server that plans fast (small roadmaps), as the Python client test's; it asks for a key.
SERVER_ENV = {"CROWDPATH_DEFAULT_SAMPLES": "600", "CROWDPATH_MAX_SAMPLES": "5000",
              "CROWDPATH_INTEGRATION_THREADS": "1", "CROWDPATH_CACHE_BYTES": str(256 << 20),
              "CROWDPATH_API_KEYS": json.dumps(
                  {key_digest(KEY): {"tenant": "ts", "role": "read-write"}}),
              # `crowdpath serve` is a console script: without this it would import the
              # package where the venv's editable install points, not this checkout.
              "PYTHONPATH": str(ROOT)}

PNG_SIGNATURE = [137, 80, 78, 71, 13, 10, 26, 10]


def run(args: list[str], *, env: dict[str, str] | None = None, timeout: float = 120,
        cwd: Path = PROJECT) -> subprocess.CompletedProcess[str]:
    return subprocess.run(args, cwd=cwd, env={**os.environ, **(env or {})}, text=True,
                          capture_output=True, timeout=timeout, check=False)


def must(done: subprocess.CompletedProcess[str]) -> str:
    assert done.returncode == 0, (f"{done.args} exited {done.returncode}:\n"
                                  f"{done.stdout}\n{done.stderr}")
    return done.stdout


@pytest.fixture(scope="module")
def npm() -> str:
    """``npm ci`` done (or still valid from an earlier run); the path of npm."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are not installed (apt-get install nodejs npm)")
    must(run([str(PROJECT / "install")], timeout=600))
    return npm


@pytest.fixture(scope="module")
def generated(npm) -> str:
    """``npm run generate``: schema.d.ts from the committed spec (as the docs say)."""
    (PROJECT / "schema.d.ts").unlink(missing_ok=True)
    must(run([npm, "run", "--silent", "generate"]))
    schema = (PROJECT / "schema.d.ts").read_text()
    assert '"/v1/fields/{field_id}/plan"' in schema
    return npm


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    base = tmp_path_factory.mktemp("typescript-client")
    s = ServeProcess(base / "store", base / "server.log", SERVER_ENV)
    try:
        yield s.start()
    finally:
        s.stop()


def test_the_example_type_checks(generated):
    """``tsc --noEmit`` (strict) on example.ts and the generated types: minimal request
    bodies such as ``{start, goal}`` are accepted."""
    must(run([generated, "run", "--silent", "check"]))


def test_without_the_flag_minimal_bodies_do_not_type_check(generated):
    """Why ``--default-non-nullable false`` is in ``npm run generate``: openapi-typescript 7's
    default makes every request field with a default required. If this test fails, the
    pinned openapi-typescript has stopped doing that, and the flag (and this test, and its
    paragraph in docs/typescript-client.md) can go."""
    check = Path(tempfile.mkdtemp(prefix=".check-", dir=PROJECT))  # finds ../node_modules
    try:
        shutil.copy(PROJECT / "example.ts", check / "example.ts")
        (check / "tsconfig.json").write_text(json.dumps(
            {"extends": "../tsconfig.json", "include": ["example.ts", "schema.d.ts"]}))
        must(run([str(PROJECT / "node_modules" / ".bin" / "openapi-typescript"), str(SPEC),
                  "--output", str(check / "schema.d.ts")]))
        done = run([str(PROJECT / "node_modules" / ".bin" / "tsc"), "--noEmit", "-p",
                    str(check)])
        assert done.returncode != 0, "the default generation type-checks now: drop the flag"
        # The plan body { start, goal } is refused for lacking fields that have defaults.
        assert "error TS2322: Type '{ start: Point; goal: Point; }'" in done.stdout, done.stdout
        assert "depart_at, max_detour, planner, refine" in done.stdout, done.stdout
    finally:
        shutil.rmtree(check)


def test_the_example_runs_against_a_live_server(generated, server):
    done = run([generated, "run", "--silent", "example"],
               env={"CROWDPATH_URL": server.url, "CROWDPATH_API_KEY": KEY})
    steps = {line["step"]: line for line in map(json.loads, must(done).splitlines())}
    assert list(steps) == ["upload", "plan", "problem", "matrix", "build", "roadmap_plan",
                           "geojson", "render"], done.stdout

    assert len(steps["upload"]["id"]) == 32 and steps["upload"]["obstacles"] == 1
    plan = steps["plan"]
    assert plan["first"] == [1, 2] and plan["last"] == [9, 8] and plan["points"] >= 2
    assert 0 < plan["invasiveness"] <= plan["naive"] * (1 + 1e-9)
    assert steps["problem"] == {"step": "problem", "status": 422, "code": "out_of_bounds",
                                "pointer": "/goal", "bounds": [0, 0, 10, 10]}
    matrix = steps["matrix"]["invasiveness"]
    assert len(matrix) == 2 and all(len(row) == 2 and all(v > 0 for v in row) for row in matrix)
    build = steps["build"]
    assert build["status"] == "ready" and build["vertices"] == 600
    assert steps["roadmap_plan"]["roadmap"] == build["id"]
    geojson = steps["geojson"]
    assert geojson["type"] == "Feature" and geojson["geometry"] == "LineString"
    assert geojson["invasiveness"] == steps["roadmap_plan"]["invasiveness"]
    assert steps["render"]["png"] is True and steps["render"]["bytes"] > 1000


def test_without_the_key_the_example_stops_on_a_typed_401(generated, server):
    done = run([generated, "run", "--silent", "example"], env={"CROWDPATH_URL": server.url,
                                                               "CROWDPATH_API_KEY": ""})
    assert done.returncode == 1, done.stdout + done.stderr
    assert done.stdout == ""
    assert done.stderr.startswith("problem: 401 unauthorized: "), done.stderr
