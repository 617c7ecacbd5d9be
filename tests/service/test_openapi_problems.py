"""The spec's error responses and security against what the service does: every problem code
the code can raise is a ProblemCode with the status the table gives it; operations that reach
the heavy pool answer its 503 and 504 and declare them (and the others never reach it); keys
are optional exactly on the operations that check them."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

from service.admission import HeavyPool, overloaded
from service.auth import key_digest
from service.openapi_problems import CODES, OPERATIONS
from service.problems import ServiceError
from service.schemas import ROUTE_GRAPH_EXAMPLE, ProblemCode
from tests.service.conftest import BLOCK, field_body, plan_body, upload

ROOT = Path(__file__).resolve().parents[2]

#: A JSON body padded past INLINE_BODY_BYTES (64 KiB), which is parsed in the heavy pool.
PADDING = " " * (70 << 10)


def map_files(column: int = 3) -> dict[str, tuple[str, bytes]]:
    """The multipart parts of a small occupancy map upload (a wall at ``column``)."""
    import io

    import numpy as np
    from PIL import Image

    pixels = np.full((8, 12), 255, dtype=np.uint8)
    pixels[:, column] = 0
    image = io.BytesIO()
    Image.fromarray(pixels).save(image, format="PNG")
    yaml_text = (b"image: m.png\nresolution: 0.5\norigin: [0, 0, 0]\nnegate: 0\n"
                 b"occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return {"yaml": ("m.yaml", yaml_text), "image": ("m.png", image.getvalue())}


def upload_map(client, column: int = 3) -> str:
    r = client.post("/v1/maps", files=map_files(column))
    assert r.status_code in (200, 201), r.text
    return r.json()["id"]


def requests_of(field_id: str, spare_id: str, map_id: str = "0" * 32,
                spare_map_id: str = "1" * 32) -> dict[str, tuple[str, str, dict]]:
    """A valid request of every operation: (method, path, httpx keyword arguments)."""
    base = f"/v1/fields/{field_id}"
    plan = {"json": plan_body(start=[1, 1], goal=[9, 9])}
    tracks = [{"id": k, "t": [0.0, 0.4, 0.8], "x": [1.0, 1.5, 2.0], "y": [2.0 + k] * 3}
              for k in range(3)]
    return {
        "list_fields": ("GET", "/v1/fields", {}),
        "upload_field": ("POST", "/v1/fields", {"json": field_body("vortex")}),
        "estimate": ("POST", "/v1/fields:estimate", {"json": {"tracks": tracks}}),
        "get_field": ("GET", f"{base}?include=grids", {}),
        "get_field_npz": ("GET", f"{base}/grids.npz", {}),
        "delete_field": ("DELETE", f"/v1/fields/{spare_id}", {}),
        "plan": ("POST", f"{base}/plan", plan),
        "plan_geojson": ("POST", f"{base}/plan.geojson", plan),
        "plan_nav_path": ("POST", f"{base}/plan.nav_path", plan),
        "plan_batch": ("POST", f"{base}/plans", {"json": {
            "pairs": [{"start": [1, 1], "goal": [9, 9]}], "roadmap": {"samples": 500}}}),
        "matrix": ("POST", f"{base}/matrix", {"json": {
            "starts": [[1, 1]], "goals": [[9, 9]], "roadmap": {"samples": 500}}}),
        "tree": ("POST", f"{base}/tree", {"json": {"root": [1, 1],
                                                   "roadmap": {"samples": 500}}}),
        "point_query": ("POST", f"{base}/invasiveness", {
            "content": json.dumps({"points": [[1, 1]]}) + PADDING,
            "headers": {"content-type": "application/json"}}),
        "build": ("POST", f"{base}/roadmaps", {
            "content": json.dumps({"samples": 400}) + PADDING,
            "headers": {"content-type": "application/json"}}),
        "list_roadmaps": ("GET", f"{base}/roadmaps", {}),
        "roadmap_status": ("GET", f"{base}/roadmaps/unknown", {}),
        "cancel_build": ("DELETE", f"{base}/roadmaps/unknown", {}),
        "render": ("GET", f"{base}/render.png?start=1,1&goal=9,9&width=200", {}),
        "score_route_graph": ("POST", f"{base}/route_graph", {
            "content": json.dumps(ROUTE_GRAPH_EXAMPLE),
            "headers": {"content-type": "application/geo+json"}}),
        "upload_map": ("POST", "/v1/maps", {"files": map_files(5)}),
        "list_maps": ("GET", "/v1/maps", {}),
        "get_map": ("GET", f"/v1/maps/{map_id}", {}),
        "get_map_obstacles": ("GET", f"/v1/maps/{map_id}/obstacles.geojson", {}),
        "render_map": ("GET", f"/v1/maps/{map_id}/render.png", {}),
        "delete_map": ("DELETE", f"/v1/maps/{spare_map_id}", {}),
        "get_speed_mask": ("GET", f"{base}/speed_mask.zip?max_speed=1.5", {}),
        "healthz": ("GET", "/healthz", {}),
        "readyz": ("GET", "/readyz", {}),
        "metrics": ("GET", "/metrics", {}),
    }


def spec_operations(client) -> dict[str, dict]:
    spec = client.get("/openapi.json").json()
    return {op["operationId"]: op for item in spec["paths"].values() for op in item.values()}


def test_the_requests_cover_every_operation(client):
    assert set(requests_of("f", "g")) == set(spec_operations(client)) == set(OPERATIONS)


# -- the heavy pool ---------------------------------------------------------------------------
def timed_out() -> ServiceError:
    return ServiceError(504, "timeout", "Request took too long", "took too long")


@pytest.mark.parametrize("refusal, code", [(overloaded, ProblemCode.overloaded),
                                           (timed_out, ProblemCode.timeout)])
def test_operations_reaching_the_heavy_pool_answer_and_declare_its_refusals(
        make_client, monkeypatch, allow_5xx, refusal, code):
    """With a pool that refuses everything, an operation whose table lists the refusal's
    code answers it (503 with Retry-After, or 504), and every other operation answers as if
    the pool were fine; every answer's status is one the spec declares for the operation."""
    client = make_client()
    field_id = upload(client, field_body("blob", obstacles=[BLOCK]))
    spare_id = upload(client, field_body("uniform"))
    map_id, spare_map_id = upload_map(client, 1), upload_map(client, 2)
    operations = spec_operations(client)

    async def refuse(self, *args, **kwargs):
        raise refusal()

    monkeypatch.setattr(HeavyPool, "run", refuse)
    wrong = []
    for name, (method, path, kwargs) in requests_of(field_id, spare_id, map_id,
                                                    spare_map_id).items():
        r = client.request(method, path, **kwargs)
        declared = operations[name]["responses"]
        if str(r.status_code) not in declared:
            wrong.append(f"{name}: {r.status_code} is not declared ({r.text[:120]})")
        refused = r.status_code >= 400 and r.json().get("code") == code.value
        if refused != (code in OPERATIONS[name]):
            wrong.append(f"{name}: answered {r.status_code} {r.text[:120]}, but the table "
                         f"{'lists' if code in OPERATIONS[name] else 'does not list'} {code}")
        if refused and r.status_code == 503:
            assert r.headers["retry-after"] == "1"
            assert "Retry-After" in declared["503"]["headers"], name
    assert not wrong, "\n".join(wrong)


# -- keys -------------------------------------------------------------------------------------
def test_keys_are_optional_exactly_where_they_are_checked(make_client):
    """The document says a key or none (inherited by every operation); the probes say none.
    With keys configured, an operation that inherits the security answers 401 to a request
    without a key (declared, with WWW-Authenticate), and a probe does not."""
    key = "secret"
    open_client = make_client()
    spec = open_client.get("/openapi.json").json()
    assert spec["security"] == [{"HTTPBearer": []}, {}]
    keyed = make_client(api_keys={key_digest(key): {"tenant": "t", "role": "read-write"}})
    operations = spec_operations(open_client)
    for name, (method, path, kwargs) in requests_of("unknown", "unknown").items():
        inherits = "security" not in operations[name]
        r = keyed.request(method, path, **kwargs)
        assert (r.status_code == 401) == inherits, (name, r.status_code, r.text[:120])
        if inherits:
            assert r.json()["code"] == "unauthorized" and "www-authenticate" in r.headers
            assert "WWW-Authenticate" in operations[name]["responses"]["401"]["headers"]
        else:
            assert operations[name]["security"] == []


# -- codes ------------------------------------------------------------------------------------
def raised_codes() -> dict[str, set[int | None]]:
    """Every problem code written in core/ and service/ with the status written next to it
    (None where the status is not a literal): ServiceError(status, "code", ...),
    problem_body(status, "code", ...), core error classes' ``code = "..."`` (their status is
    CORE_ERRORS'), and the framework errors' code table of the HTTP handler."""
    from service.problems import CORE_ERRORS
    found: dict[str, set[int | None]] = {}
    for path in [*(ROOT / "core").rglob("*.py"), *(ROOT / "service").rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call):
                name = getattr(node.func, "id", getattr(node.func, "attr", ""))
                if name in ("ServiceError", "problem_body") and len(node.args) >= 2:
                    status, code = node.args[0], node.args[1]
                    if isinstance(code, ast.Constant) and isinstance(code.value, str):
                        found.setdefault(code.value, set()).add(
                            status.value if isinstance(status, ast.Constant) else None)
            elif (isinstance(node, ast.ClassDef) and path.is_relative_to(ROOT / "core")):
                for item in node.body:
                    if (isinstance(item, ast.Assign) and len(item.targets) == 1
                            and getattr(item.targets[0], "id", None) == "code"
                            and isinstance(item.value, ast.Constant)):
                        found.setdefault(item.value.value, set()).add(
                            CORE_ERRORS[item.value.value][0])
            elif isinstance(node, ast.Dict) and path.name == "problems.py":
                keys = [k.value for k in node.keys if isinstance(k, ast.Constant)]
                if keys and all(isinstance(k, int) for k in keys):  # {404: "not_found", ...}
                    for k, v in zip(keys, node.values):
                        if isinstance(v, ast.Constant) and isinstance(v.value, str) \
                                and v.value.islower():
                            found.setdefault(v.value, set()).add(k)
    return found


def test_every_code_the_service_can_raise_is_a_problem_code_with_its_status():
    found = raised_codes()
    assert {"not_found", "overloaded", "store_unavailable", "no_path", "timeout",
            "too_many_requests", "method_not_allowed"} <= set(found), "the scan misses codes"
    missing = set(found) - {c.value for c in ProblemCode}
    assert not missing, f"codes raised but not in service.schemas.ProblemCode: {missing}"
    statuses = {code: {s for s in found[code.value] if s is not None}
                for code in CODES if code.value in found}
    wrong = {code.value: (CODES[code][0], got) for code, got in statuses.items()
             if got and got != {CODES[code][0]}}
    assert not wrong, f"codes raised with another status than the table's: {wrong}"
    undeclared = [c for c in ProblemCode if c not in CODES and c.value not in
                  ("method_not_allowed", "not_acceptable", "http_error")]
    assert not undeclared, f"codes with no entry in service.openapi_problems.CODES: {undeclared}"


def test_a_file_body_of_an_estimate_is_sent_as_text_plain_whichever_spec_is_used(client):
    """A generated client sends a file body as the last file type the operation lists; the
    served document and the committed (key-sorted) one both list text/plain last, so a
    client generated from either sends the same (CSV needs format=csv either way)."""
    from service.cli import SPEC_PATH
    for spec in (client.get("/openapi.json").json(), json.loads(SPEC_PATH.read_text())):
        content = spec["paths"]["/v1/fields:estimate"]["post"]["requestBody"]["content"]
        assert list(content)[-2:] == ["text/csv", "text/plain"]
        assert all(content[kind]["schema"] == {"type": "string", "format": "binary"}
                   for kind in ("text/csv", "text/plain"))


#: Keyword arguments of the error constructors that are not extension members.
NOT_MEMBERS = {"parameter", "headers", "pointer", "instance"}


def extension_members() -> dict[str, str]:
    """Every keyword written to a core error (its context), a ServiceError or problem_body
    in core/ and service/: the members problems may carry, with one place each is written."""
    found: dict[str, str] = {}
    for path in [*(ROOT / "core").rglob("*.py"), *(ROOT / "service").rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call):
                name = getattr(node.func, "id", getattr(node.func, "attr", ""))
                if name.endswith("Error") or name == "problem_body":
                    for keyword in node.keywords:
                        if keyword.arg and keyword.arg not in NOT_MEMBERS:
                            found.setdefault(keyword.arg, f"{path.relative_to(ROOT)}:"
                                                          f"{node.lineno}")
    return found


def test_every_extension_member_written_is_a_typed_member_of_problem_out():
    from service.schemas import ProblemOut
    found = extension_members()
    assert {"point", "bounds", "maximum", "actual", "row", "shape", "id"} <= set(found)
    untyped = {k: where for k, where in found.items() if k not in ProblemOut.model_fields}
    assert not untyped, f"problem members not declared in ProblemOut: {untyped}"
