"""Every numeric input of every operation, at its edges, through HTTP.

A table of (operation, where in the request, value) cases: for every number a request can
carry (points, bounds, grid values, obstacle coordinates, speeds, time_weight, roadmap
samples / seed / radius_factor / clearance, profile spacing / max_points, matrix precision,
tree max_vertices / radius, estimate bandwidth / cell_size / max_gap / block_below /
frame_interval, render width / samples / seed) the edges 0, -0.0, the smallest denormal,
1e308 and its negative, 1e200 (whose square overflows), and the shapes that break arithmetic
(2 x 2 grids, bounds 1e-9 m and 1e9 m wide, points on the boundary, start == goal, obstacles
touching or covering the bounds, clearance wider than the field, bandwidths far below the
cell size). Each must be a sensible 2xx (a body the spec's model accepts, every float
finite) or a 4xx problem detail whose pointer names the input and whose detail says what to
change; never a 5xx, never slow (limits are small, each answer within SECONDS).

Then the spec's declared bounds are checked against the server: for every ``minimum`` /
``maximum`` / ``exclusiveMinimum`` / ``exclusiveMaximum`` of a numeric request input, the
value just outside is refused 422 naming it, and an inclusive bound itself is accepted.
"""

from __future__ import annotations

import copy
import math
import re
import time
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.schemas import (
    BatchOut,
    EstimatedFieldOut,
    FieldSummaryOut,
    MatrixOut,
    PlanOut,
    PointQueryOut,
    RoadmapStatusOut,
    TreeOut,
)
from service.settings import Settings
from tests.service.conftest import LIMITS, field_body, rectangle

#: Most seconds one answer may take (limits are small: a hang is a bug).
SECONDS = 10.0

#: The edge values tried on every numeric input.
EDGES = {"zero": 0.0, "minus-zero": -0.0, "denormal": 5e-324, "huge": 1e308,
         "minus-huge": -1e308, "square-overflows": 1e200}

TRACKS = [{"id": 1, "t": [0, 0.4, 0.8, 1.2], "x": [1, 1.5, 2, 2.5], "y": [2, 2, 2, 2]},
          {"id": 2, "t": [0, 0.4, 0.8, 1.2], "x": [3, 3.5, 4, 4.5], "y": [2, 2.5, 3, 3.5]}]

#: Settings of the app under test: the shared test limits, plus a short request timeout.
EDGE_LIMITS = LIMITS | {"max_samples": 2000, "request_timeout": 8.0, "max_tracks": 50}

PLAN = {"start": [1, 1], "goal": [9, 9], "roadmap": {"samples": 300}}
MODELS = {"plan": PlanOut, "plans": BatchOut, "matrix": MatrixOut, "tree": TreeOut,
          "invasiveness": PointQueryOut, "roadmaps": RoadmapStatusOut,
          "upload": FieldSummaryOut, "estimate": EstimatedFieldOut}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("edges"), **EDGE_LIMITS))
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.post("/v1/fields", json=field_body("blob"))
        assert r.status_code in (200, 201), r.text
        c.field_id = r.json()["id"]
        yield c


# -- the table -------------------------------------------------------------------------------
def base(op: str) -> dict[str, Any]:
    """A valid request body of ``op`` (on the blob field: 10 m x 10 m, 11 x 11 nodes)."""
    return copy.deepcopy({
        "plan": PLAN,
        "plans": {"pairs": [{"start": [1, 1], "goal": [9, 9]}], "roadmap": {"samples": 300}},
        "matrix": {"starts": [[1, 1]], "goals": [[9, 9]], "roadmap": {"samples": 300}},
        "tree": {"root": [1, 1], "roadmap": {"samples": 300}},
        "invasiveness": {"points": [[5, 5]], "velocities": [[0.5, 0]]},
        "roadmaps": {"samples": 300},
        "upload": field_body("blob", obstacles=rectangle(4, 4, 6, 6)),
        "estimate": {"tracks": TRACKS, "cell_size": 0.5},
    }[op])


def put(body: Any, path: str, value: Any) -> Any:
    """``body`` with ``value`` at the JSON pointer ``path`` (``*`` = every list item)."""
    body = copy.deepcopy(body)
    keys = path.strip("/").split("/")

    def walk(node: Any, rest: list[str]) -> None:
        key, more = rest[0], rest[1:]
        if key == "*":
            for i in range(len(node)):
                if more:
                    walk(node[i], more)
                else:
                    node[i] = value
            return
        index: Any = int(key) if isinstance(node, list) else key
        if not more:
            node[index] = value
            return
        if isinstance(node, dict) and key not in node:
            node[key] = {}
        walk(node[index], more)

    walk(body, keys)
    return body


#: Every numeric body input: (operation, JSON pointer of the number). The pointer the
#: answer must name is the same pointer, or a prefix of it (the point, the grid).
BODY_INPUTS = [
    *[(op, p) for op in ("plan",) for p in (
        "/start/0", "/start/1", "/goal/0", "/goal/1", "/robot/min_speed", "/robot/max_speed",
        "/time_weight", "/roadmap/samples", "/roadmap/seed", "/roadmap/radius_factor",
        "/roadmap/clearance", "/profile/spacing", "/profile/max_points")],
    ("plans", "/pairs/0/start/0"), ("plans", "/pairs/0/goal/1"),
    ("plans", "/robot/min_speed"), ("plans", "/time_weight"),
    ("matrix", "/starts/0/0"), ("matrix", "/goals/0/1"), ("matrix", "/precision"),
    ("tree", "/root/0"), ("tree", "/max_vertices"), ("tree", "/radius"),
    ("tree", "/robot/max_speed"),
    ("invasiveness", "/points/0/0"), ("invasiveness", "/points/0/1"),
    ("invasiveness", "/velocities/0/0"), ("invasiveness", "/velocities/0/1"),
    ("invasiveness", "/time_weight"), ("invasiveness", "/robot/min_speed"),
    ("roadmaps", "/samples"), ("roadmaps", "/seed"), ("roadmaps", "/radius_factor"),
    ("roadmaps", "/clearance"),
    ("upload", "/bounds/0"), ("upload", "/bounds/2"), ("upload", "/bounds/3"),
    ("upload", "/density/0/0"), ("upload", "/velocity_x/5/5"), ("upload", "/velocity_y/0/3"),
    ("upload", "/variance/2/2"), ("upload", "/obstacles/coordinates/0/1/0"),
    ("estimate", "/cell_size"), ("estimate", "/bandwidth"), ("estimate", "/max_gap"),
    ("estimate", "/block_below"), ("estimate", "/tracks/0/x/1"), ("estimate", "/tracks/0/t/3"),
    ("estimate", "/bounds"),
]

ROUTES = {"plan": "plan", "plans": "plans", "matrix": "matrix", "tree": "tree",
          "invasiveness": "invasiveness", "roadmaps": "roadmaps"}


def url(client, op: str) -> str:
    if op == "upload":
        return "/v1/fields"
    if op == "estimate":
        return "/v1/fields:estimate"
    return f"/v1/fields/{client.field_id}/{ROUTES[op]}"


#: Inputs whose edge may be refused naming another input, the one to change: a time_weight
#: > 0 needs a robot.max_speed; too many grid cells are fixed by a larger cell_size.
ALSO = {"/time_weight": "/robot/max_speed", "/bounds": "/cell_size"}


def edge_cases() -> list:
    cases = []
    for op, pointer in BODY_INPUTS:
        for name, value in EDGES.items():
            body = base(op)
            if pointer == "/bounds" and op == "estimate":
                body["bounds"] = [0, 0, value, 10]
            else:
                body = put(body, pointer, value)
            named = f"{pointer}|{ALSO[pointer]}" if pointer in ALSO else pointer
            cases.append(pytest.param(op, body, named, id=f"{op}{pointer}={name}"))
    return cases


#: Shapes that break arithmetic, each (operation, body, pointer the 4xx must name).
def shape_cases() -> list:
    tiny = field_body("blob", shape=(2, 2))
    narrow = field_body("uniform", shape=(3, 3), bounds=(0, 0, 1e-9, 1e-9))
    wide = field_body("uniform", shape=(3, 3), bounds=(0, 0, 1e9, 1e9))
    overflowing = field_body("uniform", shape=(3, 3)) | {"bounds": [-1e308, -1e308, 1e308,
                                                                     1e308]}
    fast = field_body("uniform", shape=(3, 3))
    fast["velocity_x"] = [[1e200] * 3] * 3
    cases = [
        ("upload", tiny, "/density", "2x2-grid"),
        ("upload", narrow, "/bounds", "bounds-1e-9-wide"),
        ("upload", wide, "/bounds", "bounds-1e9-wide"),
        ("upload", overflowing, "/bounds", "bounds-extent-overflows"),
        ("upload", field_body("uniform", shape=(3, 3), bounds=(0, 0, 1e-300, 1e-300)),
         "!/bounds", "bounds-of-no-area"),
        ("upload", field_body("uniform", shape=(3, 3), bounds=(0, 0, 1, 1e-300)),
         "!/bounds", "bounds-area-1e-300"),
        ("upload", fast, "/velocity_x", "velocities-1e200"),
        ("upload", field_body("blob", obstacles=rectangle(0, 0, 10, 1)), "/obstacles",
         "obstacle-touching-bounds"),
        ("upload", field_body("blob", obstacles=rectangle(-1, -1, 11, 11)), "/obstacles",
         "obstacle-covering-bounds"),
        ("upload", field_body("blob", obstacles=rectangle(-5, 4, 20, 6)), "/obstacles",
         "obstacle-crossing-bounds"),
        ("upload", field_body("blob", obstacles=rectangle(4, 4, 1e308, 6)), "!/obstacles",
         "obstacle-vertex-1e308"),
        ("upload", field_body("blob", obstacles=rectangle(-1e200, 4, 6, 6)), "!/obstacles",
         "obstacle-vertex-1e200"),
        ("plan", PLAN | {"start": [0, 0], "goal": [10, 10]}, "/start", "points-on-corners"),
        ("plan", PLAN | {"start": [0, 5], "goal": [10, 5]}, "/start", "points-on-edges"),
        ("plan", PLAN | {"start": [5, 5], "goal": [5, 5]}, "/start", "start-equals-goal"),
        ("plan", PLAN | {"start": [10, 10], "goal": [10, 10]}, "/start",
         "start-equals-goal-on-corner"),
        ("plan", PLAN | {"start": [10 + 1e-12, 5], "goal": [5, 5]}, "/start",
         "start-just-outside"),
        ("plan", PLAN | {"roadmap": {"samples": 300, "clearance": 20}}, "/roadmap/clearance",
         "clearance-wider-than-field"),
        ("plan", PLAN | {"roadmap": {"samples": 2}}, "/roadmap/samples", "two-samples"),
        ("plan", PLAN | {"profile": {"spacing": 5e-324}}, "/profile/spacing",
         "profile-spacing-denormal"),
        ("plan", PLAN | {"profile": {"spacing": 1e-9, "max_points": 2}}, "/profile",
         "profile-spacing-tiny-two-points"),
        ("plan", PLAN | {"robot": {"min_speed": 100, "max_speed": 100}, "time_weight": 1e6},
         "/robot", "fastest-robot-heaviest-time"),
        ("plan", PLAN | {"robot": {"min_speed": 2, "max_speed": 1}}, "/robot",
         "min-speed-over-max-speed"),
        ("matrix", {"starts": [[5, 5]], "goals": [[5, 5]], "precision": 0,
                    "roadmap": {"samples": 300}}, "/starts", "matrix-start-equals-goal"),
        ("tree", {"root": [0, 0], "radius": 0, "max_vertices": 1, "roadmap": {"samples": 300}},
         "/root", "tree-root-corner-radius-zero"),
        ("invasiveness", {"points": [[0, 0], [10, 10], [0, 10]],
                          "velocities": [[100, 100], [-100, -100], [0, 0]]}, "/points",
         "points-on-corners-fastest"),
        ("estimate", {"tracks": TRACKS, "cell_size": 0.5, "bandwidth": 1e-10}, "/bandwidth",
         "bandwidth-far-below-cell"),
        ("estimate", {"tracks": TRACKS, "cell_size": 0.5, "bandwidth": 0.1}, "/bandwidth",
         "bandwidth-below-cell"),
        ("estimate", {"tracks": TRACKS, "cell_size": 1e-9}, "/cell_size", "cell-size-tiny"),
        ("estimate", {"tracks": TRACKS, "cell_size": 100}, "/cell_size", "cell-size-largest"),
        ("estimate", {"tracks": TRACKS, "bounds": [0, 0, 1e-9, 1e-9]}, "/bounds",
         "estimate-bounds-1e-9"),
        ("estimate", {"tracks": TRACKS, "bounds": [0, 0, 1e9, 1e9], "cell_size": 100},
         "/bounds|/cell_size", "estimate-bounds-1e9"),
        ("estimate", {"tracks": [{"id": 1, "t": [0, 5e-324], "x": [1, 1e200],
                                  "y": [1, 1]}]}, "/tracks", "estimate-track-speed-overflows"),
        ("estimate", {"tracks": TRACKS, "cell_size": 0.5, "window": [1e308, -1e308]},
         "/window", "estimate-window-reversed-huge"),
    ]
    return [pytest.param(op, body, pointer, id=name) for op, body, pointer, name in cases]


#: Query inputs: (operation path suffix, parameter, value).
def query_cases() -> list:
    cases = []
    for name, value in (EDGES | {"two-hundred": 199, "giant-int": 10**30}).items():
        for param in ("width", "samples", "seed"):
            cases.append(pytest.param("render.png", {param: value}, f"/{param}",
                                      id=f"render-{param}={name}"))
        cases.append(pytest.param("render.png", {"start": f"{value},{value}", "goal": "9,9"},
                                  "/start", id=f"render-start={name}"))
        for param in ("frame_interval", "cell_size", "bandwidth", "max_gap", "block_below"):
            cases.append(pytest.param(":estimate", {param: value}, f"/{param}",
                                      id=f"estimate-file-{param}={name}"))
    return cases


# -- the checks -----------------------------------------------------------------------------
def finite_numbers(value: Any, where: str = "") -> list[str]:
    """Pointers of the non-finite or missing numbers in an answer (null in a float list is
    how JSON shows an overflow)."""
    if isinstance(value, float):
        return [] if math.isfinite(value) else [where]
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in finite_numbers(v, f"{where}/{k}")]
    if isinstance(value, list):
        return [p for i, v in enumerate(value) for p in finite_numbers(v, f"{where}/{i}")]
    return []


def check_answer(response, op: str, pointer: str, took: float) -> None:
    assert took < SECONDS, f"took {took:.1f} s"
    status = response.status_code
    assert status < 500, f"{status}: {response.text[:600]}"
    if pointer.startswith("!"):  # only a refusal is sensible
        pointer = pointer[1:]
        assert status >= 400, f"accepted ({status}): {response.text[:300]}"
    if status < 300:
        if op in MODELS:
            MODELS[op].model_validate(response.json())
        if response.headers.get("content-type", "").startswith("application/json"):
            body = response.json()
            # Matrix and tree answers use null for "no path", and problems of points.
            if op not in ("matrix", "tree"):
                assert not finite_numbers(body), f"non-finite numbers at {finite_numbers(body)}"
        return
    assert response.headers["content-type"].startswith("application/problem+json"), \
        response.text[:300]
    problem = response.json()
    named = problem.get("pointer") or ""
    pointers = [named] + [e["pointer"] for e in problem.get("errors") or []]
    wanted = pointer.split("|")  # the input, or another one the fix is to change
    assert any(p and (p.startswith(w) or w.startswith(p)) for p in pointers for w in wanted), \
        f"{status} names {pointers}, not {pointer}: {problem.get('detail')}"
    detail = problem["detail"]
    assert len(detail) > 15 and "Traceback" not in detail, detail


def send_json(client, op: str, body: Any):
    started = time.monotonic()
    response = client.post(url(client, op), json=body)
    return response, time.monotonic() - started


@pytest.mark.parametrize(("op", "body", "pointer"), edge_cases())
def test_every_numeric_input_at_its_edges(client, op, body, pointer):
    response, took = send_json(client, op, body)
    check_answer(response, op, pointer, took)


@pytest.mark.parametrize(("op", "body", "pointer"), shape_cases())
def test_shapes_that_break_arithmetic(client, op, body, pointer):
    response, took = send_json(client, op, body)
    check_answer(response, op, pointer, took)


FRAMES = "0 1 1.0 2.0\n10 1 1.5 2.0\n20 1 2.0 2.0\n0 2 3.0 2.0\n10 2 3.5 2.5\n20 2 4.0 3.0\n"


@pytest.mark.parametrize(("route", "query", "pointer"), query_cases())
def test_every_numeric_query_parameter_at_its_edges(client, route, query, pointer):
    started = time.monotonic()
    if route == ":estimate":
        query = {"frame_interval": 0.4} | query
        response = client.post("/v1/fields:estimate", params=query, content=FRAMES,
                               headers={"content-type": "text/plain"})
        op = "estimate"
    else:
        response = client.get(f"/v1/fields/{client.field_id}/{route}", params=query)
        op = "render"
    check_answer(response, op, pointer, time.monotonic() - started)


#: Fields at the edges of what an upload accepts, each (name, body, start, goal): planning on
#: them, their trees, point queries at their corners, explicit builds and pictures must all
#: answer sensibly too.
EXTREME_FIELDS = [
    ("2x2-grid", field_body("blob", shape=(2, 2)), [1, 1], [9, 9]),
    ("1e-9-wide", field_body("uniform", shape=(3, 3), bounds=(0, 0, 1e-9, 1e-9)),
     [1e-10, 1e-10], [9e-10, 9e-10]),
    ("1e9-wide", field_body("uniform", shape=(3, 3), bounds=(0, 0, 1e9, 1e9)),
     [1e8, 1e8], [9e8, 9e8]),
    ("far-from-origin", field_body("uniform", shape=(3, 3), bounds=(1e9 - 10, -1e9, 1e9, -1e9 + 10)),
     [1e9 - 9, -1e9 + 1], [1e9 - 1, -1e9 + 9]),
    ("covered-but-a-corner", field_body("blob", obstacles=rectangle(0.5, -1, 11, 11)),
     [0.1, 0.1], [0.2, 9.9]),
]


@pytest.mark.parametrize(("body", "start", "goal"),
                         [pytest.param(b, s, g, id=n) for n, b, s, g in EXTREME_FIELDS])
def test_planning_on_extreme_fields(client, body, start, goal):
    r = client.post("/v1/fields", json=body)
    assert r.status_code in (200, 201), r.text[:400]
    field_id = r.json()["id"]
    xmin, ymin, xmax, ymax = body["bounds"]
    corners = [[xmin, ymin], [xmax, ymax], [xmin, ymax], [xmax, ymin]]
    requests = [
        ("plan", {"start": start, "goal": goal, "roadmap": {"samples": 200}}, "/start|/goal"),
        ("plan", {"start": corners[0], "goal": corners[1], "roadmap": {"samples": 200}},
         "/start|/goal"),
        ("plan", {"start": start, "goal": start, "roadmap": {"samples": 200}}, "/start|/goal"),
        ("tree", {"root": start, "radius": 0, "roadmap": {"samples": 200}}, "/root"),
        ("matrix", {"starts": corners, "goals": [start, goal], "roadmap": {"samples": 200}},
         "/starts|/goals"),
        ("invasiveness", {"points": corners, "velocities": [[100, -100]] * 4}, "/points"),
        ("roadmaps", {"samples": 200, "clearance": 1000}, "/clearance"),
    ]
    for op, request, pointer in requests:
        started = time.monotonic()
        response = client.post(f"/v1/fields/{field_id}/{ROUTES[op]}", json=request)
        check_answer(response, op, pointer, time.monotonic() - started)
    started = time.monotonic()
    picture = client.get(f"/v1/fields/{field_id}/render.png",
                         params={"width": 200, "samples": 200,
                                 "start": ",".join(map(str, start)),
                                 "goal": ",".join(map(str, goal))})
    check_answer(picture, "render", "/start|/goal|/samples", time.monotonic() - started)


def test_clearance_wider_than_the_field_blocks_the_start(client):
    """Obstacles inflated by a clearance wider than the field leave no point to start from:
    a 4xx naming the start or the clearance, never a plan through the inflated block."""
    r = client.post("/v1/fields", json=field_body("blob", obstacles=rectangle(4, 4, 6, 6)))
    field_id = r.json()["id"]
    response = client.post(f"/v1/fields/{field_id}/plan", json=PLAN | {
        "roadmap": {"samples": 300, "clearance": 20}})
    check_answer(response, "plan", "!/start|/roadmap/clearance|/roadmap", 0.0)


# -- the spec's declared bounds are the server's ---------------------------------------------
def numeric_bounds(document: dict[str, Any]) -> list[tuple[str, str, str, float, str, bool]]:
    """(operation label, pointer, keyword, bound, type) of every numeric bound the spec
    declares on a request body member (followed through $refs) or query parameter."""
    schemas = document["components"]["schemas"]
    found: list[tuple[str, str, str, float, str, bool]] = []

    def visit(schema: dict[str, Any], pointer: str, label: str, query: bool = False,
              depth: int = 0) -> None:
        if depth > 8:
            return
        if "$ref" in schema:
            visit(schemas[schema["$ref"].rsplit("/", 1)[-1]], pointer, label, query, depth + 1)
            return
        for key in ("anyOf", "oneOf", "allOf"):
            for sub in schema.get(key, []):
                visit(sub, pointer, label, query, depth + 1)
        if schema.get("type") in ("number", "integer"):
            for keyword in ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"):
                if keyword in schema:
                    found.append((label, pointer, keyword, schema[keyword], schema["type"],
                                  query))
        for name, sub in schema.get("properties", {}).items():
            visit(sub, f"{pointer}/{name}", label, query, depth + 1)
        if isinstance(schema.get("items"), dict):
            visit(schema["items"], f"{pointer}/0", label, query, depth + 1)

    for path, item in document["paths"].items():
        for method, op in item.items():
            label = f"{method.upper()} {path}"
            for param in op.get("parameters", []):
                if param.get("in") == "query":
                    visit(param["schema"], f"/{param['name']}", label, query=True)
            content = op.get("requestBody", {}).get("content", {})
            if "application/json" in content:
                visit(content["application/json"]["schema"], "", label)
    return found


#: Valid requests to put each bounded input into, by operation label.
def valid_request(client, label: str) -> tuple[str, str, dict[str, Any] | None, Any]:
    """(method, url, query, JSON body) of a valid request of ``label``."""
    method, path = label.split(" ", 1)
    path = path.replace("{field_id}", client.field_id)
    op = {"/plan": "plan", "/plan.geojson": "plan", "/plan.nav_path": "plan", "/plans": "plans",
          "/matrix": "matrix",
          "/tree": "tree", "/invasiveness": "invasiveness", "/roadmaps": "roadmaps"}
    for suffix, name in op.items():
        if path.endswith(suffix) and method == "POST":
            return method, path, None, base(name)
    if path == "/v1/fields:estimate":
        return method, path, None, base("estimate")
    if path == "/v1/fields" and method == "POST":
        return method, path, None, base("upload")
    return method, path, {}, None


def bound_cases(document) -> list:
    return [pytest.param(*case, id=f"{case[0]}{case[1]}.{case[2]}")
            for case in numeric_bounds(document)]


def spec_document() -> dict[str, Any]:
    import json
    from pathlib import Path
    return json.loads((Path(__file__).resolve().parents[2] / "openapi" / "openapi.json")
                      .read_text())


def _with_time_axis(body: dict[str, Any]) -> dict[str, Any]:
    """An upload body with two equal slices at times 0 and 1 s."""
    grids = ("density", "velocity_x", "velocity_y", "variance")
    body = copy.deepcopy(body)
    for holder in [body, *body.get("components", [])]:
        for name in grids:
            if name in holder:
                holder[name] = [holder[name], copy.deepcopy(holder[name])]
    body["times"] = [0.0, 1.0]
    return body


def just_outside(keyword: str, bound: float, kind: str) -> float:
    if kind == "integer":
        return bound - 1 if keyword in ("minimum", "exclusiveMinimum") else bound + 1
    if keyword in ("minimum", "exclusiveMinimum"):
        return float(np.nextafter(bound, -np.inf)) if keyword == "minimum" else float(bound)
    return float(np.nextafter(bound, np.inf)) if keyword == "maximum" else float(bound)


@pytest.mark.parametrize(("label", "pointer", "keyword", "bound", "kind", "in_query"),
                         bound_cases(spec_document()))
def test_declared_bounds_are_enforced(client, label, pointer, keyword, bound, kind, in_query):
    """Just outside a declared bound: 422 naming the input; an inclusive bound itself: not
    a validation error (the request may still fail for another documented reason, such as a
    limit of the service, but never for this input's schema)."""
    method, path, _, body = valid_request(client, label)
    if pointer.startswith("/components"):  # a superposition instead of the four grids
        body = {"bounds": body["bounds"], "components": [
            {name: body[name] for name in ("density", "velocity_x", "velocity_y", "variance")}]}
    if re.search(r"(density|velocity_x|velocity_y|variance)/\d+/\d+/\d+$", pointer):
        body = _with_time_axis(body)  # a grid of a time-dependent field: (K, ny, nx)

    def send(value):
        if in_query and path == "/v1/fields:estimate":  # file options: send a file
            params = {"frame_interval": 0.4} | {pointer.lstrip("/"): value}
            return client.post(path, params=params, content=FRAMES,
                               headers={"content-type": "text/plain"})
        if in_query:
            return client.request(method, path, params={pointer.lstrip("/"): value})
        return client.request(method, path, json=put(body, pointer, value))

    outside = send(just_outside(keyword, bound, kind))
    assert outside.status_code == 422, outside.text[:400]
    problem = outside.json()
    pointers = [problem.get("pointer")] + [e["pointer"] for e in problem.get("errors") or []]
    # The input itself, or what holds it (core names the grid, the bounds, the track).
    assert any(p and pointer.startswith(p) for p in pointers), (pointers, problem["detail"])
    if keyword in ("minimum", "maximum"):
        at = send(int(bound) if kind == "integer" else bound)
        assert at.status_code < 500, at.text[:400]
        if at.status_code == 422:
            problem = at.json()
            pointers = [problem.get("pointer")] + [e["pointer"] for e in
                                                   problem.get("errors") or []]
            assert problem["code"] != "validation_error" or pointer not in pointers, \
                f"the bound {bound} itself is refused: {problem['detail']}"
