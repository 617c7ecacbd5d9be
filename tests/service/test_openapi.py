"""The OpenAPI document: committed == served, documented inputs, summaries, accurate media."""

from __future__ import annotations

import json

import pytest

from service.cli import SPEC_PATH, spec_text

HTTP_METHODS = {"get", "put", "post", "delete", "patch", "head", "options"}


@pytest.fixture(scope="module")
def spec() -> dict:
    return json.loads(spec_text())


def operations(spec: dict):
    for path, item in spec["paths"].items():
        for method, op in item.items():
            if method in HTTP_METHODS:
                yield path, method, op


def test_committed_spec_is_what_the_app_serves(client):
    committed = SPEC_PATH.read_text()
    assert spec_text() == committed, (
        f"{SPEC_PATH} is out of date with the app; run `crowdpath openapi` (or `make openapi`) "
        "and commit the result")
    served = client.get("/openapi.json")
    assert served.status_code == 200
    assert served.json() == json.loads(committed), (
        "the served /openapi.json differs from the committed spec; run `crowdpath openapi`")


def test_spec_text_is_stable(spec):
    assert spec_text() == spec_text()


def test_every_operation_has_a_summary_and_a_unique_id(spec):
    ids = []
    for path, method, op in operations(spec):
        assert op.get("summary", "").strip(), f"{method.upper()} {path} has no summary"
        ids.append(op.get("operationId"))
    assert None not in ids and len(ids) == len(set(ids))


def resolve(spec: dict, schema: dict) -> dict:
    ref = schema.get("$ref")
    if ref is None:
        return schema
    name = ref.rsplit("/", 1)[-1]
    return spec["components"]["schemas"][name]


def described(spec: dict, schema: dict) -> bool:
    """A property is documented by its own description, by the schema it refers to, or (for a
    list) by its items' description."""
    if schema.get("description", "").strip():
        return True
    for key in ("allOf", "anyOf", "oneOf"):
        members = [m for m in schema.get(key, []) if m.get("type") != "null"]
        if members and all(described(spec, m) for m in members):
            return True
    if "$ref" in schema:
        return bool(resolve(spec, schema).get("description", "").strip())
    if schema.get("type") == "array" and "items" in schema:
        return described(spec, schema["items"])
    return False


def referenced(spec: dict, schema, seen: set[str]) -> None:
    """Collect every component schema reachable from ``schema``."""
    if isinstance(schema, dict):
        ref = schema.get("$ref")
        if ref:
            name = ref.rsplit("/", 1)[-1]
            if name not in seen:
                seen.add(name)
                referenced(spec, spec["components"]["schemas"][name], seen)
        for value in schema.values():
            referenced(spec, value, seen)
    elif isinstance(schema, list):
        for value in schema:
            referenced(spec, value, seen)


def request_models(spec: dict) -> set[str]:
    names: set[str] = set()
    for _, _, op in operations(spec):
        for media in op.get("requestBody", {}).get("content", {}).values():
            referenced(spec, media.get("schema", {}), names)
    return names


def test_request_models_are_found(spec):
    models = request_models(spec)
    assert {"FieldUpload", "PlanRequest", "BatchRequest", "MatrixRequest", "TreeRequest",
            "PointQuery", "RoadmapSpec", "RobotSpec", "FlowComponentIn"} <= models


def test_every_request_model_has_a_description(spec):
    schemas = spec["components"]["schemas"]
    missing = [name for name in sorted(request_models(spec))
               if schemas[name].get("type") == "object"
               and not schemas[name].get("description", "").strip()]
    assert not missing, f"request models without a description (docstring): {missing}"


def test_every_request_field_has_a_description(spec):
    schemas = spec["components"]["schemas"]
    missing = []
    for name in sorted(request_models(spec)):
        for prop, schema in schemas[name].get("properties", {}).items():
            if not described(spec, schema):
                missing.append(f"{name}.{prop}")
    assert not missing, f"request fields without a description: {missing}"


def test_every_path_parameter_and_query_is_declared(spec):
    for path, method, op in operations(spec):
        declared = {p["name"] for p in op.get("parameters", []) if p["in"] == "path"}
        wanted = {part[1:-1] for part in path.split("/") if part.startswith("{")}
        assert declared == wanted, (method, path)


def test_error_responses_are_documented_as_problem_json(spec):
    wrong = []
    for path, method, op in operations(spec):
        for status, response in op.get("responses", {}).items():
            media = set(response.get("content", {}))
            if status[0] in "45" and media and media != {"application/problem+json"}:
                wrong.append(f"{method.upper()} {path} {status}: {sorted(response['content'])}")
    assert not wrong, wrong


def test_every_json_success_response_of_the_api_has_a_schema(spec):
    """Typed clients need a schema for every JSON answer (a schema-less media type next to a
    typed one makes generators drop the type)."""
    bare = []
    for path, method, op in operations(spec):
        if not path.startswith("/v1/"):
            continue
        for status, response in op.get("responses", {}).items():
            for media, content in response.get("content", {}).items():
                if status.startswith("2") and media.endswith("json") and not content.get("schema"):
                    bare.append(f"{method.upper()} {path} {status} {media}")
    assert not bare, bare


def test_plan_answer_is_typed(spec):
    content = spec["paths"]["/v1/fields/{field_id}/plan"]["post"]["responses"]["200"]["content"]
    assert content["application/json"]["schema"]["$ref"].endswith("/PlanOut")


def test_upload_documents_both_body_formats(spec):
    content = spec["paths"]["/v1/fields"]["post"]["requestBody"]["content"]
    assert content["application/json"]["schema"]["$ref"].endswith("/FieldUpload")
    assert content["application/octet-stream"]["schema"]["format"] == "binary"
    assert "FieldUpload" in spec["components"]["schemas"]


def test_schema_refs_all_resolve(spec):
    names: set[str] = set()
    referenced(spec, spec["paths"], names)
    assert names <= set(spec["components"]["schemas"])


#: Request lists and the bound the contract documents for them (and the setting below it).
LIST_BOUNDS = [("BatchRequest", "pairs", 10_000, "max_batch"),
               ("MatrixRequest", "starts", 100_000, "max_matrix_cells"),
               ("MatrixRequest", "goals", 100_000, "max_matrix_cells"),
               ("PointQuery", "points", 1_000_000, "max_points"),
               ("EstimateRequest", "tracks", 1_000_000, "max_tracks"),
               ("TrackIn", "t", 1_000_000, None),
               ("PolygonGeometry", "coordinates", 100_000, None),
               ("MultiPolygonGeometry", "coordinates", 100_000, None)]


@pytest.mark.parametrize("model, prop, bound, setting", LIST_BOUNDS)
def test_request_lists_have_documented_bounds_above_the_default_limits(spec, model, prop,
                                                                       bound, setting):
    from service.settings import Settings
    schema = spec["components"]["schemas"][model]["properties"][prop]
    assert schema["maxItems"] == bound
    if setting is not None:
        assert Settings.model_fields[setting].default <= bound


def test_grids_and_obstacle_lists_are_bounded(spec):
    density = spec["components"]["schemas"]["FieldUpload"]["properties"]["density"]
    grid = next(m for m in density["anyOf"] if m.get("type") == "array")
    assert grid["maxItems"] == 100_000 and grid["items"]["maxItems"] == 100_000
    obstacles = spec["components"]["schemas"]["FieldUpload"]["properties"]["obstacles"]
    listed = next(m for m in obstacles["anyOf"] if m.get("type") == "array")
    assert listed["maxItems"] == 100_000
    ring = spec["components"]["schemas"]["PolygonGeometry"]["properties"]["coordinates"]
    assert ring["items"]["maxItems"] == 1_000_000


@pytest.mark.parametrize("setting, value", [("max_batch", 10_001), ("max_points", 1_000_001),
                                            ("max_tracks", 1_000_001)])
def test_limits_cannot_be_set_above_the_documented_bounds(make_settings, setting, value):
    with pytest.raises(ValueError, match="less than or equal"):
        make_settings(**{setting: value})


def test_a_list_over_its_bound_is_422_naming_the_bound(make_client):
    """With a permissive max_matrix_cells, the per-list bound still holds (and is said)."""
    from tests.service.conftest import assert_problem, field_body, upload
    client = make_client(max_matrix_cells=10_000_000, max_body_bytes=4 << 20)
    field_id = upload(client, field_body())
    r = client.post(f"/v1/fields/{field_id}/matrix",
                    json={"starts": [[1, 1]] * 100_001, "goals": [[9, 9]]})
    p = assert_problem(r, 422, "validation_error", "/starts")
    assert "100000" in p["detail"]
