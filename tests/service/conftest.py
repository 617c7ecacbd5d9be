"""Shared fixtures of the service tests: an app on a temporary store, a client, tiny fields.

Every test gets its own app (own SQLite store under ``tmp_path``, own caches and metrics), with
small limits so that limit checks are cheap to reach and roadmaps small (a few hundred
samples) so that the suite stays fast. Helpers are plain functions (import them from
``tests.service.conftest``) or fixtures wrapping them.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import io
import json
import os
import shutil
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from service.app import create_app
from service.settings import Settings

BOUNDS = (0.0, 0.0, 10.0, 10.0)
GRID_NAMES = ("density", "velocity_x", "velocity_y", "variance")

#: Roadmap samples used by most planning tests: small, but dense enough to connect 10 m x 10 m.
SAMPLES = 500

#: Limits of the test app (small so that the limit tests need small bodies).
LIMITS = {
    "default_samples": SAMPLES,
    "max_samples": 3000,
    "max_grid_cells": 1000,
    "max_obstacle_vertices": 200,
    "max_body_bytes": 400_000,
    "max_batch": 6,
    "max_matrix_cells": 30,
    "max_points": 50,
    "max_page": 4,
    "build_threads": 2,
    # In-app tests build in-process: a worker process takes seconds to start, once per app.
    # The real-server tests (tests/service/servers.py) and test_build_workers.py use them.
    "build_processes": 0,
    "integration_threads": 1,
    "cache_bytes": 256 << 20,
    "field_cache_bytes": 64 << 20,
}

PROBLEM_MEDIA_TYPE = "application/problem+json"


# -- fields ---------------------------------------------------------------------------------
def node_coordinates(shape: tuple[int, int] = (11, 11), bounds=BOUNDS):
    """Node coordinates (X, Y) of a (ny, nx) grid spanning ``bounds`` inclusively."""
    xmin, ymin, xmax, ymax = bounds
    ny, nx = shape
    return np.meshgrid(np.linspace(xmin, xmax, nx), np.linspace(ymin, ymax, ny))


def grids(kind: str = "blob", shape: tuple[int, int] = (11, 11), bounds=BOUNDS,
          scale: float = 1.0) -> dict[str, np.ndarray]:
    """The four (ny, nx) grids of a tiny field.

    ``blob``: a standing crowd denser around the centre (rho = 0.5 + e^{-r^2/2}, variance 1);
    ``vortex``: unit density circling the centre at up to 1 m/s, variance 0.25;
    ``uniform``: density 1 moving at (1, 0) m/s, variance 0.25.
    ``scale`` multiplies the density (a cheap way to make distinct fields).
    """
    x, y = node_coordinates(shape, bounds)
    cx, cy = (bounds[0] + bounds[2]) / 2, (bounds[1] + bounds[3]) / 2
    dx, dy = x - cx, y - cy
    r = np.hypot(dx, dy)
    ones, zeros = np.ones(shape), np.zeros(shape)
    if kind == "blob":
        out = {"density": 0.5 + np.exp(-r**2 / 2.0), "velocity_x": zeros, "velocity_y": zeros,
                   "variance": ones}
    elif kind == "vortex":
        speed = np.tanh(r)
        with np.errstate(invalid="ignore", divide="ignore"):
            ux = np.where(r > 0, -dy / np.where(r > 0, r, 1.0), 0.0)
            uy = np.where(r > 0, dx / np.where(r > 0, r, 1.0), 0.0)
        out = {"density": ones, "velocity_x": speed * ux, "velocity_y": speed * uy,
                   "variance": 0.25 * ones}
    elif kind == "uniform":
        out = {"density": ones, "velocity_x": ones, "velocity_y": zeros, "variance": 0.25 * ones}
    else:
        raise ValueError(kind)
    out["density"] = out["density"] * scale
    return {k: np.array(v, dtype=np.float64) for k, v in out.items()}


def field_body(kind: str = "blob", shape: tuple[int, int] = (11, 11), *, obstacles: Any = None,
               name: str | None = None, bounds=BOUNDS, scale: float = 1.0) -> dict[str, Any]:
    """A JSON upload body (FieldUpload) of a tiny field, optionally with GeoJSON obstacles."""
    body: dict[str, Any] = {"bounds": list(bounds)}
    body.update({k: v.tolist() for k, v in grids(kind, shape, bounds, scale).items()})
    if obstacles is not None:
        body["obstacles"] = obstacles
    if name is not None:
        body["name"] = name
    return body


def rectangle(xmin: float, ymin: float, xmax: float, ymax: float) -> dict[str, Any]:
    """A GeoJSON Polygon (closed ring)."""
    return {"type": "Polygon", "coordinates": [[[xmin, ymin], [xmax, ymin], [xmax, ymax],
                                                [xmin, ymax], [xmin, ymin]]]}


#: A wall across the whole 10 m x 10 m field at x = 5 (it overhangs the bounds).
WALL = rectangle(4.8, -1.0, 5.2, 11.0)
#: A 2 m x 2 m block in the middle of the field.
BLOCK = rectangle(4.0, 4.0, 6.0, 6.0)
#: A self-intersecting "bowtie" ring.
BOWTIE = {"type": "Polygon", "coordinates": [[[1, 1], [3, 3], [3, 1], [1, 3], [1, 1]]]}


def npz_bytes(arrays: dict[str, Any] | None = None, **extra: Any) -> bytes:
    """An np.savez_compressed archive of a field upload (bounds + four grids + extras)."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **(arrays or {}), **extra)
    return buffer.getvalue()


def field_npz(kind: str = "blob", shape: tuple[int, int] = (11, 11), *, obstacles: Any = None,
              name: str | None = None, bounds=BOUNDS, scale: float = 1.0) -> bytes:
    """The .npz equivalent of :func:`field_body` with the same arguments."""
    arrays: dict[str, Any] = {"bounds": np.asarray(bounds, dtype=np.float64)}
    arrays.update(grids(kind, shape, bounds, scale))
    if obstacles is not None:
        arrays["obstacles"] = np.array(json.dumps(obstacles))
    if name is not None:
        arrays["name"] = np.array(name)
    return npz_bytes(arrays)


# -- HTTP helpers -----------------------------------------------------------------------------
def upload(client, body: dict[str, Any]) -> str:
    """Upload a JSON field (must succeed) and return its id."""
    r = client.post("/v1/fields", json=body)
    assert r.status_code in (200, 201), r.text
    return r.json()["id"]


def upload_npz(client, data: bytes, content_type: str = "application/octet-stream"):
    return client.post("/v1/fields", content=data, headers={"content-type": content_type})


def plan_body(start=(1.0, 1.0), goal=(9.0, 9.0), samples: int = SAMPLES, **options) -> dict:
    body = {"start": list(start), "goal": list(goal), "roadmap": {"samples": samples}}
    roadmap = options.pop("roadmap", None)
    if roadmap:
        body["roadmap"].update(roadmap)
    body.update(options)
    return body


def listed_ids(client) -> list[str]:
    """Every field id in the listing (following ``next``), in listing order."""
    ids: list[str] = []
    after = None
    for _ in range(1000):
        params = {"limit": 100} | ({"after": after} if after else {})
        r = client.get("/v1/fields", params=params)
        assert r.status_code == 200, r.text
        page = r.json()
        ids += [item["id"] for item in page["items"]]
        after = page["next"]
        if after is None:
            return ids
    raise AssertionError("the listing never ended")


def on_event_loop() -> bool:
    """Whether the caller runs on an event loop's thread (not in the thread pool)."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return False
    return True


def assert_problem(response, status: int, code: str | None = None,
                   pointer: str | None | type(...) = ...) -> dict[str, Any]:
    """Check an RFC 9457 problem answer; ``pointer=...`` means "don't care"."""
    assert response.status_code == status, (response.status_code, response.text)
    media = response.headers.get("content-type", "").split(";")[0].strip()
    assert media == PROBLEM_MEDIA_TYPE, media
    body = response.json()
    for key in ("type", "title", "status", "detail", "code"):
        assert key in body, f"problem lacks {key!r}: {body}"
    assert body["status"] == status
    assert isinstance(body["type"], str) and body["type"], body
    assert isinstance(body["title"], str) and body["title"], body
    assert isinstance(body["detail"], str) and len(body["detail"]) > 10, body
    assert isinstance(body["code"], str) and body["code"], body
    if code is not None:
        assert body["code"] == code, body
    if pointer is not ...:
        assert body.get("pointer") == pointer, body
    if "pointer" in body and body["pointer"] is not None:
        assert body["pointer"].startswith("/"), body
    return body


def metric_samples(text: str) -> dict[tuple[str, tuple], float]:
    """Prometheus text -> {(sample name, sorted label items): value}."""
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def metric(text: str, name: str, **labels: str) -> float:
    """Sum of the samples called ``name`` (or ``name_total``, as counters are exposed) whose
    labels include ``labels`` (0 if none)."""
    total = 0.0
    for (sample, items), value in metric_samples(text).items():
        if sample in (name, name + "_total") and set(labels.items()) <= set(items):
            total += value
    return total


# -- fixtures ---------------------------------------------------------------------------------
@pytest.fixture
def make_settings(tmp_path) -> Callable[..., Settings]:
    """Settings on this test's temporary store with the small test limits (overridable)."""
    def make(**overrides: Any) -> Settings:
        values = dict(LIMITS, data_dir=tmp_path / "store")
        values.update(overrides)
        return Settings(**values)
    return make


@pytest.fixture
def make_client(make_settings, request) -> Iterator[Callable[..., TestClient]]:
    """Start apps (``make_client(**setting_overrides)``), each ``with TestClient(app)``, so
    that lifespan runs; all are shut down after the test.

    Server exceptions are not re-raised: a bug must show up as the 5xx a client would get.
    A 5xx answer fails the test at teardown (a 5xx anywhere is a bug), unless the test is an
    expected failure or asked for ``allow_5xx``; a 503 from /readyz is a legitimate answer.
    """
    answered: list[tuple[str, str, int]] = []

    def record(response) -> None:
        answered.append((response.request.method, response.request.url.path,
                         response.status_code))

    with contextlib.ExitStack() as stack:
        def make(**overrides: Any) -> TestClient:
            app = create_app(make_settings(**overrides))
            client = stack.enter_context(TestClient(app, raise_server_exceptions=False))
            client.event_hooks["response"].append(record)
            return client

        yield make
    errors = [a for a in answered if a[2] >= 500 and not (a[1] == "/readyz" and a[2] == 503)]
    expected = (request.node.get_closest_marker("xfail") is not None
                or getattr(request.node, "allow_5xx", False))
    if errors and not expected:
        pytest.fail(f"the service answered 5xx (a bug): {errors}", pytrace=False)


@pytest.fixture(params=["sqlite", "postgres"])
def any_store(request, make_client):
    """A client on the SQLite store, then on a fresh PostgreSQL database."""
    if request.param == "sqlite":
        return make_client()
    return make_client(database_url=request.getfixturevalue("postgres_url"))


@pytest.fixture(params=["sqlite", "postgres"])
def store_apps(request, make_client) -> Callable[..., TestClient]:
    """``make(**setting_overrides)``: apps that all use one store (this test's SQLite file,
    then one fresh PostgreSQL database), as replicas or a restarted server do: a field one
    uploaded is in the store but in no other's caches."""
    shared = ({} if request.param == "sqlite"
              else {"database_url": request.getfixturevalue("postgres_url")})
    return lambda **overrides: make_client(**(shared | overrides))


@pytest.fixture
def allow_5xx(request) -> None:
    """For tests that provoke a server error on purpose (e.g. by breaking the store)."""
    request.node.allow_5xx = True


@pytest.fixture
def client(make_client) -> TestClient:
    return make_client()


@pytest.fixture
def app(client):
    return client.app


@pytest.fixture
def blob_id(client) -> str:
    return upload(client, field_body("blob"))


@pytest.fixture
def vortex_id(client) -> str:
    return upload(client, field_body("vortex"))


@pytest.fixture
def walled_id(client) -> str:
    """The blob with a wall across the whole field at x = 5: left and right are disconnected."""
    return upload(client, field_body("blob", obstacles=[WALL]))


@pytest.fixture
def block_id(client) -> str:
    """The blob with a 2 m block in the middle."""
    return upload(client, field_body("blob", obstacles=BLOCK))


class HeldBuild:
    """Holds the first in-process build that reports ``stage`` until :meth:`release`
    (tests build in-process: ``build_processes`` 0), telling when it got there."""

    def __init__(self, monkeypatch, stage: str) -> None:
        import service.roadmaps as roadmaps_module
        from core import RoadmapParams
        from core.roadmap import prm as core_roadmap

        self.stage, self.entered, self.gate = stage, threading.Event(), threading.Event()
        self.held = False
        real = core_roadmap.build_roadmap

        def build(field, params=None, progress=None):
            def report(stage_: str, done: float) -> None:
                if stage_ == self.stage and not self.held:
                    self.held = True
                    self.entered.set()
                    assert self.gate.wait(60)
                if progress is not None:
                    progress(stage_, done)
            return real(field, params or RoadmapParams(), report)

        monkeypatch.setattr(roadmaps_module, "build_roadmap", build)

    def wait_entered(self) -> None:
        assert self.entered.wait(60), "the build never reached its held stage"

    def release(self) -> None:
        self.gate.set()


def assert_cancelled_build_left_nothing(client, field_id: str, samples: int) -> None:
    """After a request answered 504 while it built a roadmap of ``samples``: the heavy
    threads become free, no build of it is listed (failed or otherwise) and no roadmap is
    cached, since the cancelled build never finished."""
    from tests.service.servers import wait_for

    rt = client.app.state.runtime
    wait_for(lambda: True if rt.heavy_pool.load() == (0, 0) else None, 120, 0.02,
             "the cancelled build to stop")
    listing = client.get(f"/v1/fields/{field_id}/roadmaps").json()
    assert [job for job in listing if job["params"]["samples"] == samples] == [], listing
    assert rt.cache.roadmaps.stats().entries == 0


# -- a generated client ---------------------------------------------------------------------
ROOT = Path(__file__).resolve().parents[2]
SPEC = ROOT / "openapi" / "openapi.json"
VENV_BIN = Path(sys.executable).parent


@pytest.fixture(scope="session")
def generated(tmp_path_factory):
    """The package openapi-python-client generates from the committed spec with the committed
    config (as docs/clients.md says), imported as ``crowdpath_client``; its folder is on
    ``sys.path`` (``Path(generated.__file__).parents[1]``)."""
    tool = shutil.which("openapi-python-client", path=f"{VENV_BIN}{os.pathsep}"
                        f"{os.environ.get('PATH', '')}")
    if tool is None:
        pytest.skip("openapi-python-client is not installed (pip install -e '.[test]')")
    base = tmp_path_factory.mktemp("client")
    package = "crowdpath_client"
    env = dict(os.environ, PATH=f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    done = subprocess.run(
        [tool, "generate", "--path", str(SPEC), "--meta", "none", "--fail-on-warning",
         "--config", str(SPEC.parent / "client-config.yaml"), "--output-path",
         str(base / package)],
        check=False, cwd=base, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"generation failed:\n{done.stdout}\n{done.stderr}"
    sys.path.insert(0, str(base))
    try:
        yield importlib.import_module(package)
    finally:
        sys.path.remove(str(base))
        for name in [n for n in sys.modules if n == package or n.startswith(package + ".")]:
            del sys.modules[name]
