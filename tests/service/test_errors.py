"""Every error is an RFC 9457 problem (application/problem+json) with type, title, status,
detail and code, and a JSON pointer to the offending input when one is to blame. The detail
says what is wrong and what to fix. A 5xx anywhere is a bug."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from tests.service.conftest import (
    BOUNDS,
    BOWTIE,
    assert_problem,
    field_body,
    field_npz,
    grids,
    listed_ids,
    npz_bytes,
    plan_body,
    rectangle,
    upload_npz,
)

SQUARE = rectangle(1.0, 1.0, 2.0, 2.0)


def post_raw(client, path: str, text: str | bytes, content_type: str = "application/json"):
    data = text.encode() if isinstance(text, str) else text
    return client.post(path, content=data, headers={"content-type": content_type})


def json_with_literal(body: dict, grid: str, row: int, col: int, literal: str) -> str:
    """The JSON text of ``body`` with grid[row][col] replaced by a literal token."""
    marker = 123456.789
    body = json.loads(json.dumps(body))
    body[grid][row][col] = marker
    text = json.dumps(body)
    assert text.count(repr(marker)) == 1
    return text.replace(repr(marker), literal)


# -- field validation -----------------------------------------------------------------------
@pytest.mark.parametrize("grid", ["velocity_x", "velocity_y", "variance"])
def test_grid_shape_mismatch_names_the_grid(client, grid):
    body = field_body("blob")
    body[grid] = np.zeros((7, 11)).tolist()
    p = assert_problem(client.post("/v1/fields", json=body), 422, "invalid_field", f"/{grid}")
    assert "shape" in p["detail"] and "7 x 11" in p["detail"]


def test_ragged_grid_is_invalid_not_a_crash(client):
    body = field_body("blob")
    body["density"][3] = body["density"][3][:-2]
    p = assert_problem(client.post("/v1/fields", json=body), 422, pointer=...)
    assert p["pointer"].startswith("/density")


def test_literal_nan_is_rejected_saying_where(client):
    """NaN is not JSON: a 400 must say where the bad token is; a 422 must point at it."""
    text = json_with_literal(field_body("blob"), "density", 2, 3, "NaN")
    r = post_raw(client, "/v1/fields", text)
    assert r.status_code in (400, 422), r.text
    p = assert_problem(r, r.status_code)
    if r.status_code == 400:
        assert p["code"] == "malformed_json"
        assert re.search(r"(line|column|char|position) \d+", p["detail"]), p["detail"]
    else:
        assert p["pointer"].startswith("/density"), p
    assert listed_ids(client) == []


def test_huge_number_is_a_non_finite_grid_value(client):
    text = json_with_literal(field_body("blob"), "density", 2, 3, "1e400")
    p = assert_problem(post_raw(client, "/v1/fields", text), 422, pointer=...)
    assert p["pointer"].startswith("/density"), p


@pytest.mark.parametrize("literal", ["NaN", "1e400", "-1e400", "Infinity"])
def test_non_finite_point_names_the_coordinate(client, blob_id, literal):
    text = json.dumps(plan_body()).replace("[1.0, 1.0]", f"[{literal}, 1.0]", 1)
    p = assert_problem(post_raw(client, f"/v1/fields/{blob_id}/plan", text), 422,
                       pointer="/start/0")
    assert "finite" in p["detail"]


@pytest.mark.parametrize("grid", ["density", "variance"])
def test_negative_value_names_grid_and_node(client, grid):
    body = field_body("blob")
    values = np.array(body[grid])
    values[2, 3] = -0.5
    body[grid] = values.tolist()
    p = assert_problem(client.post("/v1/fields", json=body), 422, "invalid_field", f"/{grid}")
    assert ">= 0" in p["detail"] and "row 2" in p["detail"] and "column 3" in p["detail"]


def test_negative_component_variance_names_the_component(client):
    comp = {k: v.tolist() for k, v in grids("blob").items()}
    bad = dict(comp, variance=(-np.ones((11, 11))).tolist())
    body = {"bounds": list(BOUNDS), "components": [comp, bad]}
    assert_problem(client.post("/v1/fields", json=body), 422, "invalid_field",
                   "/components/1/variance")


@pytest.mark.parametrize("bounds", [[10, 0, 0, 10], [0, 10, 10, 0], [0, 0, 0, 10]])
def test_inverted_or_empty_bounds(client, bounds):
    body = field_body("blob")
    body["bounds"] = bounds
    p = assert_problem(client.post("/v1/fields", json=body), 422, "invalid_field", "/bounds")
    assert "xmin < xmax" in p["detail"]


def test_bounds_of_the_wrong_length(client):
    body = field_body("blob")
    body["bounds"] = [0, 0, 10]
    assert_problem(client.post("/v1/fields", json=body), 422, "validation_error", "/bounds")


def test_bowtie_in_a_list_names_the_polygon(client):
    body = field_body("blob", obstacles=[SQUARE, BOWTIE])
    p = assert_problem(client.post("/v1/fields", json=body), 422, "invalid_obstacle",
                       "/obstacles/1")
    assert "self-intersect" in p["detail"].lower()


def test_single_bowtie_points_at_obstacles(client):
    body = field_body("blob", obstacles=BOWTIE)
    assert_problem(client.post("/v1/fields", json=body), 422, "invalid_obstacle", "/obstacles")




@pytest.mark.parametrize("obstacles,pointer", [
    pytest.param({"type": "Point", "coordinates": [1, 1]}, "/obstacles", id="point"),
    pytest.param({"type": "LineString", "coordinates": [[1, 1], [2, 2]]}, "/obstacles",
                 id="linestring"),
    pytest.param([SQUARE, {"type": "Point", "coordinates": [1, 1]}], "/obstacles/1",
                 id="point-in-list"),
])
def test_non_polygon_geometry_names_the_obstacle(client, obstacles, pointer):
    body = field_body("blob", obstacles=obstacles)
    p = assert_problem(client.post("/v1/fields", json=body), 422, pointer=pointer)
    assert "Polygon" in p["detail"]


def test_non_polygon_geometry_is_a_422_problem(client):
    """Whatever the pointer, a non-polygon obstacle is refused with a 422 problem."""
    for obstacles in ({"type": "Point", "coordinates": [1, 1]},
                      [SQUARE, {"type": "LineString", "coordinates": [[1, 1], [2, 2]]}]):
        p = assert_problem(client.post("/v1/fields", json=field_body(obstacles=obstacles)),
                           422, pointer=...)
        assert p["pointer"].startswith("/obstacles")
    assert listed_ids(client) == []


def test_too_many_obstacle_vertices_is_413(client):
    body = field_body("blob", obstacles=[SQUARE] * 41)  # 205 > 200 coordinates
    p = assert_problem(client.post("/v1/fields", json=body), 413, "limit_exceeded", "/obstacles")
    assert p["maximum"] == 200 and p["actual"] == 205


def test_grids_and_components_together(client):
    body = field_body("blob")
    body["components"] = [{k: v.tolist() for k, v in grids("blob").items()}]
    assert_problem(client.post("/v1/fields", json=body), 422, "validation_error", "/components")


def test_missing_grids_are_named(client):
    body = {"bounds": list(BOUNDS), "density": np.ones((3, 3)).tolist()}
    p = assert_problem(client.post("/v1/fields", json=body), 422, "validation_error",
                       "/velocity_x")
    for name in ("velocity_x", "velocity_y", "variance"):
        assert name in p["detail"]


def test_unknown_member_is_named(client):
    body = field_body("blob")
    body["colour"] = "blue"
    assert_problem(client.post("/v1/fields", json=body), 422, "validation_error", "/colour")


# -- size limits ----------------------------------------------------------------------------
def test_grid_over_max_grid_cells_is_413(client):
    p = assert_problem(client.post("/v1/fields", json=field_body("blob", (40, 26))), 413,
                       "limit_exceeded", "/density")
    assert p["maximum"] == 1000 and p["actual"] == 1040
    assert "1000" in p["detail"] and "1040" in p["detail"]


def test_npz_grid_over_max_grid_cells_is_413(client):
    assert_problem(upload_npz(client, field_npz("blob", (40, 26))), 413, "limit_exceeded",
                   "/density")


def test_components_over_max_grid_cells_points_at_the_component(client):
    comp = {k: v.tolist() for k, v in grids("blob", (40, 26)).items()}
    body = {"bounds": list(BOUNDS), "components": [comp]}
    assert_problem(client.post("/v1/fields", json=body), 413, "limit_exceeded",
                   "/components/0/density")


def test_body_over_max_body_bytes_with_content_length_is_413(client):
    r = post_raw(client, "/v1/fields", b"[" + b"0," * 250_000 + b"0]")
    p = assert_problem(r, 413, "limit_exceeded")
    assert p["maximum"] == 400_000
    assert listed_ids(client) == []


def test_streamed_body_over_max_body_bytes_is_413(client):
    def chunks():
        for _ in range(60):
            yield b" " * 10_000

    r = client.post("/v1/fields", content=chunks(), headers={"content-type": "application/json"})
    assert "content-length" not in {k.lower() for k in r.request.headers}
    assert_problem(r, 413, "limit_exceeded")


#: Every route that takes a body, with the content type it reads.
BODY_ROUTES = [("/v1/fields", "application/json"), ("/v1/fields", "application/x-npz"),
               ("/v1/fields:estimate", "application/json"), ("/v1/fields:estimate", "text/csv"),
               ("/v1/fields/{id}/plan", "application/json"),
               ("/v1/fields/{id}/plans", "application/json"),
               ("/v1/fields/{id}/matrix", "application/json"),
               ("/v1/fields/{id}/tree", "application/json"),
               ("/v1/fields/{id}/invasiveness", "application/json"),
               ("/v1/fields/{id}/roadmaps", "application/json")]


@pytest.mark.parametrize("path, kind", BODY_ROUTES)
def test_streamed_body_over_the_limit_is_413_on_every_route(client, blob_id, path, kind):
    """Chunked (no Content-Length): the route's own budget applies as the bytes arrive,
    whoever reads the body: the same limit a declared body of the same bytes meets, and
    never above max_body_bytes."""
    def chunks():
        yield b'{"pairs": ['
        for _ in range(50):
            yield b"[1, 1], " * 1250  # 10 kB a chunk, 500 kB in all (the limit is 400 kB)
        yield b"[1, 1]]}"

    url = path.replace("{id}", blob_id)
    r = client.post(url, content=chunks(), headers={"content-type": kind})
    assert "content-length" not in {k.lower() for k in r.request.headers}
    streamed = assert_problem(r, 413, "limit_exceeded")
    assert r.headers["connection"] == "close"
    declared = assert_problem(client.post(url, content=b"".join(chunks()),
                                          headers={"content-type": kind}), 413,
                              "limit_exceeded")
    assert streamed["limit"] == declared["limit"] == "request body bytes"
    assert streamed["maximum"] == declared["maximum"] <= 400_000
    assert streamed["actual"] > streamed["maximum"]
    assert str(streamed["maximum"]) in streamed["detail"]


def test_streamed_body_under_the_limit_is_accepted(client):
    data = json.dumps(field_body("blob")).encode()

    def chunks():
        for lo in range(0, len(data), 4096):
            yield data[lo:lo + 4096]

    r = client.post("/v1/fields", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 201, r.text


def test_roadmap_samples_over_max_samples_is_413(client, blob_id):
    p = assert_problem(client.post(f"/v1/fields/{blob_id}/plan", json=plan_body(samples=5000)),
                       413, "limit_exceeded", "/roadmap/samples")
    assert p["maximum"] == 3000 and p["actual"] == 5000


def test_roadmap_build_samples_over_max_samples_points_at_samples(client, blob_id):
    assert_problem(client.post(f"/v1/fields/{blob_id}/roadmaps", json={"samples": 5000}), 413,
                   "limit_exceeded", "/samples")


def test_batch_over_max_batch_is_413(client, blob_id):
    pairs = [{"start": [1, 1], "goal": [9, 9]}] * 7
    body = {"pairs": pairs, "roadmap": {"samples": 500}}
    p = assert_problem(client.post(f"/v1/fields/{blob_id}/plans", json=body), 413,
                       "limit_exceeded", "/pairs")
    assert p["maximum"] == 6 and p["actual"] == 7


def test_matrix_over_max_matrix_cells_is_413(client, blob_id):
    body = {"starts": [[1, 1]] * 6, "goals": [[9, 9]] * 6, "roadmap": {"samples": 500}}
    p = assert_problem(client.post(f"/v1/fields/{blob_id}/matrix", json=body), 413,
                       "limit_exceeded", pointer=...)
    assert p["pointer"] in ("/starts", "/goals")
    assert p["maximum"] == 30 and p["actual"] == 36


def test_point_query_over_max_points_is_413(client, blob_id):
    body = {"points": [[1, 1]] * 51}
    assert_problem(client.post(f"/v1/fields/{blob_id}/invasiveness", json=body), 413,
                   "limit_exceeded", "/points")


# -- query points ---------------------------------------------------------------------------
@pytest.mark.parametrize("which,point", [("start", [-0.5, 5]), ("goal", [5, 10.5]),
                                          ("start", [11, 11])])
def test_point_out_of_bounds_names_it(client, blob_id, which, point):
    body = plan_body(**{which: point})
    p = assert_problem(client.post(f"/v1/fields/{blob_id}/plan", json=body), 422,
                       "out_of_bounds", f"/{which}")
    assert "outside" in p["detail"] and "move it inside" in p["detail"]


@pytest.mark.parametrize("which", ["start", "goal"])
def test_point_inside_an_obstacle_names_it(client, block_id, which):
    body = plan_body(**{which: [5.0, 5.0]})
    p = assert_problem(client.post(f"/v1/fields/{block_id}/plan", json=body), 422,
                       "blocked_point", f"/{which}")
    assert "obstacle" in p["detail"]


def test_point_inside_an_inflated_obstacle_names_it(client, block_id):
    body = plan_body(start=[3.8, 5.0], roadmap={"clearance": 0.5})
    p = assert_problem(client.post(f"/v1/fields/{block_id}/plan", json=body), 422,
                       "blocked_point", "/start")
    assert "clearance" in p["detail"]


def test_start_and_goal_across_a_wall_is_no_path(client, walled_id):
    body = plan_body(start=[1, 1], goal=[9, 9])
    p = assert_problem(client.post(f"/v1/fields/{walled_id}/plan", json=body), 422, "no_path",
                       pointer=...)
    assert p["pointer"] in ("/start", "/goal")
    assert "no path" in p["detail"]


def test_matrix_point_out_of_bounds_names_its_index(client, blob_id):
    # One bad start is a null row (tests/service/test_matrix_problems.py); every start bad
    # is the 422 of the first.
    body = {"starts": [[-8, 1], [-8, 2]], "goals": [[9, 9]], "roadmap": {"samples": 500}}
    assert_problem(client.post(f"/v1/fields/{blob_id}/matrix", json=body), 422,
                   "out_of_bounds", "/starts/0")


def test_tree_root_out_of_bounds(client, blob_id):
    body = {"root": [11, 1], "roadmap": {"samples": 500}}
    assert_problem(client.post(f"/v1/fields/{blob_id}/tree", json=body), 422, "out_of_bounds",
                   "/root")


def test_point_query_outside_the_field_is_refused(client, blob_id):
    body = {"points": [[1, 1], [50, 5]]}
    assert_problem(client.post(f"/v1/fields/{blob_id}/invasiveness", json=body), 422,
                   "out_of_bounds", "/points/1")


def test_point_query_needs_one_velocity_per_point(client, blob_id):
    body = {"points": [[1, 1], [2, 2]], "velocities": [[1, 0]]}
    p = assert_problem(client.post(f"/v1/fields/{blob_id}/invasiveness", json=body), 422,
                       pointer="/velocities")
    assert "2 points" in p["detail"] and "1 velocities" in p["detail"]


# -- planning parameters --------------------------------------------------------------------
@pytest.mark.parametrize("min_speed", [0, -1.0])
def test_min_speed_must_be_positive(client, blob_id, min_speed):
    body = plan_body(robot={"min_speed": min_speed})
    p = assert_problem(client.post(f"/v1/fields/{blob_id}/plan", json=body), 422,
                       pointer="/robot/min_speed")
    assert "greater than or equal to 0.001" in p["detail"]


def test_max_speed_below_min_speed(client, blob_id):
    body = plan_body(robot={"min_speed": 1.0, "max_speed": 0.5})
    p = assert_problem(client.post(f"/v1/fields/{blob_id}/plan", json=body), 422,
                       "invalid_parameter", "/robot/max_speed")
    assert "min_speed" in p["detail"]


@pytest.mark.parametrize("path,extra", [
    ("plan", plan_body()),
    ("invasiveness", {"points": [[1, 1]]}),
    ("matrix", {"starts": [[1, 1]], "goals": [[9, 9]], "roadmap": {"samples": 500}}),
    ("tree", {"root": [1, 1], "roadmap": {"samples": 500}}),
])
def test_time_weight_needs_max_speed(client, blob_id, path, extra):
    body = dict(extra, time_weight=2.0)
    p = assert_problem(client.post(f"/v1/fields/{blob_id}/{path}", json=body), 422,
                       pointer=...)
    assert p["pointer"] in ("/robot/max_speed", "/time_weight")
    assert "max_speed" in p["detail"]


@pytest.mark.parametrize("roadmap,pointer", [
    ({"samples": 1}, "/roadmap/samples"),
    ({"radius_factor": 1.0}, "/roadmap/radius_factor"),
    ({"clearance": -1}, "/roadmap/clearance"),
    ({"sampler": "sobol"}, "/roadmap/sampler"),
    ({"seed": -1}, "/roadmap/seed"),
])
def test_bad_roadmap_parameters_are_named(client, blob_id, roadmap, pointer):
    body = plan_body(roadmap=roadmap)
    assert_problem(client.post(f"/v1/fields/{blob_id}/plan", json=body), 422, "validation_error",
                   pointer)


def test_roadmap_without_free_space_names_the_clearance(client, block_id):
    body = plan_body(roadmap={"clearance": 100})
    p = assert_problem(client.post(f"/v1/fields/{block_id}/plan", json=body), 422,
                       "invalid_parameter", "/roadmap/clearance")
    assert "clearance" in p["detail"]


def test_bad_format_query_is_named(client, blob_id):
    r = client.post(f"/v1/fields/{blob_id}/plan", params={"format": "kml"}, json=plan_body())
    assert_problem(r, 422, "validation_error", "/format")


def test_bad_page_size_is_named(client):
    assert_problem(client.get("/v1/fields", params={"limit": 0}), 422, "validation_error",
                   "/limit")


def test_empty_batch_is_refused(client, blob_id):
    assert_problem(client.post(f"/v1/fields/{blob_id}/plans", json={"pairs": []}), 422,
                   "validation_error", "/pairs")


# -- resources ------------------------------------------------------------------------------
UNKNOWN = "0123456789abcdef0123456789abcdef"


@pytest.mark.parametrize("method,path,body", [
    ("GET", f"/v1/fields/{UNKNOWN}", None),
    ("DELETE", f"/v1/fields/{UNKNOWN}", None),
    ("POST", f"/v1/fields/{UNKNOWN}/plan", plan_body()),
    ("POST", f"/v1/fields/{UNKNOWN}/plans", {"pairs": [{"start": [1, 1], "goal": [2, 2]}]}),
    ("POST", f"/v1/fields/{UNKNOWN}/matrix", {"starts": [[1, 1]], "goals": [[2, 2]]}),
    ("POST", f"/v1/fields/{UNKNOWN}/tree", {"root": [1, 1]}),
    ("POST", f"/v1/fields/{UNKNOWN}/invasiveness", {"points": [[1, 1]]}),
    ("POST", f"/v1/fields/{UNKNOWN}/roadmaps", {"samples": 500}),
    ("GET", f"/v1/fields/{UNKNOWN}/roadmaps", None),
    ("GET", f"/v1/fields/{UNKNOWN}/roadmaps/abc", None),
])
def test_unknown_field_is_404(client, method, path, body):
    p = assert_problem(client.request(method, path, json=body), 404, "not_found")
    assert UNKNOWN in p["detail"]


def test_unknown_roadmap_is_404(client, blob_id):
    p = assert_problem(client.get(f"/v1/fields/{blob_id}/roadmaps/abc"), 404, "not_found")
    assert "abc" in p["detail"]


@pytest.mark.parametrize("path", ["/nope", "/v1/field", "/v1/fields/a/b/c", "/v2/fields"])
def test_unknown_route_is_a_404_problem(client, path):
    assert_problem(client.get(path), 404, "not_found")


def test_wrong_method_is_a_405_problem(client):
    assert_problem(client.put("/v1/fields"), 405)


# -- bodies ---------------------------------------------------------------------------------
@pytest.mark.parametrize("text", ['{"bounds": [0, 0, 10, 10], "density": [[1, 1],',
                                  "{not json", "", "[1, 2"])
def test_malformed_json_upload_is_400(client, text):
    p = assert_problem(post_raw(client, "/v1/fields", text), 400, "malformed_json")
    assert re.search(r"(line|column|char|position) \d+", p["detail"]), p["detail"]


def test_malformed_json_plan_is_400(client, blob_id):
    assert_problem(post_raw(client, f"/v1/fields/{blob_id}/plan", '{"start": [1, 1],'), 400,
                   "malformed_json")


def test_malformed_json_plan_says_where(client, blob_id):
    p = assert_problem(post_raw(client, f"/v1/fields/{blob_id}/plan", '{"start": [1, 1],'), 400,
                       "malformed_json")
    assert re.search(r"(line|column|char|position) \d+", p["detail"]), p["detail"]


def test_json_that_is_not_an_object_is_422(client):
    assert_problem(post_raw(client, "/v1/fields", "[1, 2]"), 422, "validation_error", "/")


@pytest.mark.parametrize("content_type", ["text/plain", "application/xml",
                                          "multipart/form-data; boundary=x"])
def test_wrong_upload_content_type_is_415(client, content_type):
    data = json.dumps(field_body("blob"))
    p = assert_problem(post_raw(client, "/v1/fields", data, content_type), 415,
                       "unsupported_media_type")
    assert "application/json" in p["detail"]
    assert listed_ids(client) == []


def test_wrong_plan_content_type_is_415(client, blob_id):
    r = post_raw(client, f"/v1/fields/{blob_id}/plan", json.dumps(plan_body()), "text/plain")
    p = assert_problem(r, 415)
    assert "application/json" in p["detail"]


def test_json_content_type_with_parameters_is_accepted(client):
    data = json.dumps(field_body("blob"))
    r = post_raw(client, "/v1/fields", data, "application/json; charset=utf-8")
    assert r.status_code == 201, r.text


# -- .npz -----------------------------------------------------------------------------------
@pytest.mark.parametrize("data", [b"", b"not a zip at all", b"PK\x03\x04" + b"\x00" * 40])
def test_unreadable_npz_is_400(client, data):
    assert_problem(upload_npz(client, data), 400, "malformed_npz")


def test_npz_with_pickled_objects_is_400(client):
    import io
    buffer = io.BytesIO()
    np.savez(buffer, bounds=np.asarray(BOUNDS), density=np.array([object()], dtype=object))
    assert_problem(upload_npz(client, buffer.getvalue()), 400, "malformed_npz")


def test_npz_missing_arrays_is_422_naming_them(client):
    arrays = {"bounds": np.asarray(BOUNDS), "density": grids()["density"]}
    p = assert_problem(upload_npz(client, npz_bytes(arrays)), 422, "invalid_field", pointer=...)
    assert p["pointer"] in ("/velocity_x", "/velocity_y", "/variance")
    for name in ("velocity_x", "velocity_y", "variance"):
        assert name in p["detail"]


def test_npz_non_numeric_array_is_422(client):
    arrays = {"bounds": np.asarray(BOUNDS)} | grids()
    arrays["variance"] = arrays["variance"].astype(str)
    assert_problem(upload_npz(client, npz_bytes(arrays)), 422, "invalid_field", "/variance")


def test_npz_negative_density_is_422(client):
    arrays = {"bounds": np.asarray(BOUNDS)} | grids()
    arrays["density"] = -arrays["density"]
    assert_problem(upload_npz(client, npz_bytes(arrays)), 422, "invalid_field", "/density")


def test_npz_bowtie_obstacle_is_422(client):
    assert_problem(upload_npz(client, field_npz(obstacles=[BOWTIE])), 422, "invalid_obstacle",
                   "/obstacles/0")


def test_npz_obstacles_that_are_not_json_is_422(client):
    arrays = {"bounds": np.asarray(BOUNDS)} | grids()
    arrays["obstacles"] = np.array("{not json")
    assert_problem(upload_npz(client, npz_bytes(arrays)), 422, "invalid_obstacle", "/obstacles")




@pytest.fixture
def obstacle_builds(monkeypatch) -> list[int]:
    """Counts calls of convert.geometries_to_polygons (validation and shapely building)."""
    from service import convert
    calls: list[int] = []
    real = convert.geometries_to_polygons

    def counting(obstacles):
        calls.append(1)
        return real(obstacles)

    monkeypatch.setattr(convert, "geometries_to_polygons", counting)
    return calls


def npz_with_obstacle_text(text: str) -> bytes:
    return npz_bytes({"bounds": np.asarray(BOUNDS)} | grids() | {"obstacles": np.array(text)})


def test_npz_obstacle_text_over_its_size_bound_is_413_unparsed(client, obstacle_builds):
    """The text's length (from the .npy header) is checked before it is read or parsed:
    48 characters a vertex at most (max_obstacle_vertices = 200 here), plus 4096."""
    ring = [[i % 7, 0] for i in range(5000)] + [[0, 0]]
    text = json.dumps({"type": "Polygon", "coordinates": [ring]})
    assert len(text) > 48 * 200 + 4096
    p = assert_problem(upload_npz(client, npz_with_obstacle_text(text)), 413,
                       "limit_exceeded", "/obstacles")
    assert p["limit"] == "obstacle text characters" and p["maximum"] == 48 * 200 + 4096
    assert p["actual"] == len(text)
    assert obstacle_builds == []


def test_npz_obstacle_vertices_are_counted_before_geometries_are_built(client,
                                                                        obstacle_builds):
    ring = [[i % 7, 0] for i in range(1000)] + [[0, 0]]
    text = json.dumps({"type": "Polygon", "coordinates": [ring]}, separators=(",", ":"))
    assert len(text) < 48 * 200 + 4096  # within the text bound: the count refuses it
    p = assert_problem(upload_npz(client, npz_with_obstacle_text(text)), 413,
                       "limit_exceeded", "/obstacles")
    assert p["limit"] == "obstacle vertices" and p["actual"] == 1001
    assert obstacle_builds == []


def test_deeply_nested_npz_obstacle_text_is_422_not_a_crash(client):
    text = "[" * 5000 + "]" * 5000
    p = assert_problem(upload_npz(client, npz_with_obstacle_text(text)), 422,
                       "invalid_obstacle", "/obstacles")
    assert "GeoJSON" in p["detail"] and "depth" in p["detail"]


def test_npz_obstacles_that_are_not_text_is_422(client):
    arrays = {"bounds": np.asarray(BOUNDS)} | grids() | {"obstacles": np.zeros(3)}
    p = assert_problem(upload_npz(client, npz_bytes(arrays)), 422, "invalid_obstacle",
                       "/obstacles")
    assert "string" in p["detail"]


@pytest.mark.parametrize("text", [
    '{"foo": 1}',
    '{"type": "Polygon", "coordinates": "abc"}',
    '{"type": "Polygon", "coordinates": [[[0, 0], [1, 1]]]}',
    pytest.param('{"type": "Polygon"}'),
    pytest.param("[5]"),
    pytest.param('"a polygon"'),
])
def test_npz_obstacles_that_are_not_geometries_is_422(client, text):
    arrays = {"bounds": np.asarray(BOUNDS)} | grids()
    arrays["obstacles"] = np.array(text)
    p = assert_problem(upload_npz(client, npz_bytes(arrays)), 422, "invalid_obstacle",
                       pointer=...)
    assert p["pointer"].startswith("/obstacles")


# -- no 5xx ---------------------------------------------------------------------------------
def test_odd_but_valid_requests_never_answer_5xx(client, blob_id):
    """A sweep of odd but well-formed requests: none may crash the service."""
    odd = [
        ("POST", f"/v1/fields/{blob_id}/plan", plan_body(start=[1, 1], goal=[1, 1])),
        ("POST", f"/v1/fields/{blob_id}/plan", plan_body(samples=2)),
        ("POST", f"/v1/fields/{blob_id}/plan", plan_body(start=[0, 0], goal=[10, 10])),
        ("POST", f"/v1/fields/{blob_id}/matrix", {"starts": [[1, 1]], "goals": [[1, 1]]}),
        ("POST", f"/v1/fields/{blob_id}/tree", {"root": [0, 10], "direction": "to_root"}),
        ("POST", f"/v1/fields/{blob_id}/invasiveness", {"points": [[10, 10]],
                                                         "velocities": [[0, 0]]}),
        ("POST", f"/v1/fields/{blob_id}/roadmaps", {"samples": 2}),
        ("GET", "/v1/fields?after=" + "x" * 64, None),
        ("GET", "/v1/fields?after=" + "x" * 65, None),
        ("GET", f"/v1/fields/{blob_id}?include=everything", None),
    ]
    for method, path, body in odd:
        r = client.request(method, path, json=body)
        assert r.status_code < 500, (method, path, r.text)
    metrics = client.get("/metrics").text
    assert not re.search(r'crowdpath_request_seconds_count\{[^}]*status="5\d\d"', metrics)


def test_absurd_magnitudes_are_refused_at_upload(client):
    """Values that would overflow the cost arithmetic never get stored."""
    body = field_body("blob")
    body["density"][0][0] = 1e308
    p = assert_problem(client.post("/v1/fields", json=body), 422, "invalid_field", "/density")
    assert "within" in p["detail"]
    body = field_body("blob")
    body["bounds"] = [-1e308, 0, 1e308, 10]
    assert_problem(client.post("/v1/fields", json=body), 422, "invalid_field", "/bounds")
