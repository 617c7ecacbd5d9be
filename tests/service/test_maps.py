"""Occupancy maps through HTTP: upload (multipart), idempotent ids, the obstacle and bounds
laws, limits and named errors, both stores, and fields put on a map planning around its
walls."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import shapely
import shapely.geometry
from PIL import Image

from core.site import read_map
from service.auth import key_digest
from tests.service.conftest import assert_problem, plan_body

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "maps" / "nav2"

#: Limits of these tests: the depot's walls are ~5000 vertices, its image ~185 KB.
MAP_LIMITS = {"max_obstacle_vertices": 20_000, "max_body_bytes": 2_000_000,
              "max_grid_cells": 4000}

MAP_KEYS = {"id", "name", "frame_id", "resolution", "origin", "width", "height", "bounds",
            "free_area", "obstacles", "mode", "unknown", "created", "href"}


def depot_files() -> tuple[bytes, bytes]:
    if not DATA.is_dir():
        pytest.skip(f"no map data at {DATA}")
    return (DATA / "depot.yaml").read_bytes(), (DATA / "depot.pgm").read_bytes()


def post_map(client, yaml_bytes: bytes, image: bytes, **fields):
    files = {"yaml": ("map.yaml", yaml_bytes, "application/yaml"),
             "image": ("map.pgm", image, "image/x-portable-graymap")}
    return client.post("/v1/maps", files=files, data={k: str(v) for k, v in fields.items()})


def small_map(shape=(20, 30), walls=((slice(None), slice(14, 16)),)) -> tuple[bytes, bytes]:
    """A white PNG with black walls (image rows: row 0 at the top), 0.1 m pixels."""
    pixels = np.full(shape, 255, dtype=np.uint8)
    for wall in walls:
        pixels[wall] = 0
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="PNG")
    yaml_text = (b"image: small.png\nresolution: 0.1\norigin: [1.0, 2.0, 0]\nnegate: 0\n"
                 b"occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return yaml_text, buffer.getvalue()


@pytest.fixture
def map_client(make_client):
    return make_client(**MAP_LIMITS)


@pytest.fixture(params=["sqlite", "postgres"])
def map_store_client(request, make_client):
    if request.param == "sqlite":
        return make_client(**MAP_LIMITS)
    return make_client(**MAP_LIMITS, database_url=request.getfixturevalue("postgres_url"))


# -- upload, read, list, delete ----------------------------------------------------------------
def test_the_depot_uploads_once_then_is_known_by_its_id(map_store_client):
    client = map_store_client
    yaml_bytes, image = depot_files()
    first = post_map(client, yaml_bytes, image, name="depot")
    assert first.status_code == 201, first.text
    body = first.json()
    assert set(body) == MAP_KEYS
    assert first.headers["location"] == body["href"] == f"/v1/maps/{body['id']}"
    again = post_map(client, yaml_bytes, image, name="another name")
    assert again.status_code == 200 and again.json()["id"] == body["id"]
    assert again.json()["name"] == "depot"  # the first upload's
    assert client.get(body["href"]).json() == body
    listed = client.get("/v1/maps").json()
    assert [m["id"] for m in listed["items"]] == [body["id"]] and listed["next"] is None
    assert client.delete(body["href"]).status_code == 204
    assert_problem(client.get(body["href"]), 404, "not_found")
    assert_problem(client.delete(body["href"]), 404, "not_found")


def test_options_are_part_of_the_id(map_client):
    yaml_bytes, image = small_map()
    ids = {post_map(map_client, yaml_bytes, image).json()["id"],
           post_map(map_client, yaml_bytes, image, frame_id="site").json()["id"],
           post_map(map_client, yaml_bytes, image, unknown="free").json()["id"],
           post_map(map_client, yaml_bytes, image, simplify=0.05).json()["id"]}
    assert len(ids) == 4


def test_the_listing_pages_in_upload_order(map_client):
    ids = []
    for k in range(6):  # max_page is 4
        yaml_bytes, image = small_map(walls=((slice(None), slice(k, k + 2)),))
        ids.append(post_map(map_client, yaml_bytes, image).json()["id"])
    page = map_client.get("/v1/maps", params={"limit": 4}).json()
    rest = map_client.get("/v1/maps", params={"after": page["next"]}).json()
    assert [m["id"] for m in page["items"] + rest["items"]] == ids
    assert_problem(map_client.get("/v1/maps", params={"after": "junk"}), 422,
                   "validation_error", "/after")


def test_maps_are_the_tenants_own(make_client):
    client = make_client(**MAP_LIMITS, api_keys={
        key_digest("ka"): {"tenant": "a"}, key_digest("kb"): {"tenant": "b"},
        key_digest("kr"): {"tenant": "a", "role": "read"}})
    yaml_bytes, image = small_map()
    r = client.post("/v1/maps", headers={"authorization": "Bearer ka"},
                    files={"yaml": ("m.yaml", yaml_bytes), "image": ("m.png", image)})
    assert r.status_code == 201, r.text
    href = r.json()["href"]
    assert client.get(href, headers={"authorization": "Bearer kr"}).status_code == 200
    assert_problem(client.get(href, headers={"authorization": "Bearer kb"}), 404)
    refused = client.post("/v1/maps", headers={"authorization": "Bearer kr"},
                          files={"yaml": ("m.yaml", yaml_bytes), "image": ("m.png", image)})
    assert_problem(refused, 403, "forbidden")


# -- laws ----------------------------------------------------------------------------------
def test_obstacle_area_is_the_blocked_pixels_area(map_client):
    yaml_bytes, image = depot_files()
    body = post_map(map_client, yaml_bytes, image).json()
    r = map_client.get(f"{body['href']}/obstacles.geojson")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("application/geo+json")
    collection = r.json()
    assert collection["type"] == "FeatureCollection"
    polygons = [shapely.geometry.shape(f["geometry"]) for f in collection["features"]]
    assert {f["geometry"]["type"] for f in collection["features"]} == {"Polygon"}
    assert len(polygons) == body["obstacles"]
    occupancy = read_map(yaml_bytes, image)
    blocked_area = np.count_nonzero(occupancy.blocked) * occupancy.resolution ** 2
    assert sum(p.area for p in polygons) == pytest.approx(blocked_area, rel=1e-9)
    width, height = body["width"], body["height"]
    assert body["free_area"] == pytest.approx(
        width * height * body["resolution"] ** 2 - blocked_area)


def test_bounds_span_the_pixels_from_the_origin(map_client):
    yaml_bytes, image = small_map(shape=(20, 30))
    body = post_map(map_client, yaml_bytes, image).json()
    assert body["origin"] == [1.0, 2.0]
    assert (body["width"], body["height"]) == (30, 20)
    assert body["bounds"] == pytest.approx([1.0, 2.0, 1.0 + 30 * 0.1, 2.0 + 20 * 0.1])
    polygons = [shapely.geometry.shape(f["geometry"]) for f in map_client.get(
        f"{body['href']}/obstacles.geojson").json()["features"]]
    assert shapely.box(*body["bounds"]).contains(shapely.union_all(polygons))


def test_simplified_obstacles_cover_the_original_ones(map_client):
    yaml_bytes, image = depot_files()
    exact = post_map(map_client, yaml_bytes, image).json()
    smooth = post_map(map_client, yaml_bytes, image, simplify=0.1).json()
    shapes = {}
    for key, body in (("exact", exact), ("smooth", smooth)):
        features = map_client.get(f"{body['href']}/obstacles.geojson").json()["features"]
        shapes[key] = shapely.union_all([shapely.geometry.shape(f["geometry"])
                                         for f in features])
    assert shapes["exact"].difference(shapes["smooth"]).area < 1e-9


def test_the_picture_is_the_occupancy_top_row_up(map_client):
    yaml_bytes, image = small_map(walls=((slice(0, 3), slice(None)),))  # the top rows
    body = post_map(map_client, yaml_bytes, image).json()
    r = map_client.get(f"{body['href']}/render.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    picture = np.asarray(Image.open(io.BytesIO(r.content)))
    assert picture.shape == (20, 30)
    assert (picture[:3] == 0).all() and (picture[3:] == 255).all()
    assert_problem(map_client.get("/v1/maps/00ff/render.png"), 404, "not_found")


# -- limits and errors ---------------------------------------------------------------------
def test_an_image_over_the_pixel_limit_is_413(make_client):
    client = make_client(**MAP_LIMITS, max_map_pixels=500)
    yaml_bytes, image = small_map(shape=(20, 30))  # 600 pixels
    assert_problem(post_map(client, yaml_bytes, image), 413, "limit_exceeded", "/image")
    yaml_bytes, image = small_map(shape=(20, 25))  # 500
    assert post_map(client, yaml_bytes, image).status_code == 201


def test_a_body_over_the_map_budget_is_413(make_client):
    client = make_client(**MAP_LIMITS, max_map_pixels=10)  # budget: 1 MiB + 40 bytes
    yaml_bytes, _ = small_map()
    r = post_map(client, yaml_bytes, bytes(1 << 21))
    assert_problem(r, 413, "limit_exceeded")


@pytest.mark.parametrize("key, text", [
    ("resolution", b"resolution: -1\n"), ("origin", b"origin: [0, 0, 1.57]\n"),
    ("mode", b"mode: fuzzy\n"), ("free_thresh", b"free_thresh: 2\n")])
def test_a_bad_yaml_key_is_422_naming_it(map_client, key, text):
    yaml_bytes, image = small_map()
    lines = [line for line in yaml_bytes.splitlines(keepends=True)
             if not line.startswith(key.encode())]
    r = post_map(map_client, b"".join(lines) + text, image)
    body = assert_problem(r, 422, "invalid_map", f"/yaml/{key}")
    assert key in body["detail"]


def test_a_missing_yaml_key_is_named(map_client):
    yaml_bytes, image = small_map()
    lines = [line for line in yaml_bytes.splitlines(keepends=True)
             if not line.startswith(b"negate")]
    assert_problem(post_map(map_client, b"".join(lines), image), 422, "invalid_map",
                   "/yaml/negate")


def test_an_unreadable_image_is_422_naming_it(map_client):
    yaml_bytes, image = small_map()
    assert_problem(post_map(map_client, yaml_bytes, b"GIF? no: noise"), 422, "invalid_map",
                   "/image")
    assert_problem(post_map(map_client, yaml_bytes, image[:60]), 422, "invalid_map", "/image")


@pytest.mark.parametrize("part", ["yaml", "image"])
def test_a_missing_part_is_422_naming_it(map_client, part):
    yaml_bytes, image = small_map()
    files = {"yaml": ("m.yaml", yaml_bytes), "image": ("m.png", image)}
    del files[part]
    assert_problem(map_client.post("/v1/maps", files=files), 422, "validation_error",
                   f"/{part}")


@pytest.mark.parametrize("field, value", [("unknown", "maybe"), ("simplify", "-1"),
                                          ("simplify", "wide"), ("frame_id", "")])
def test_a_bad_option_is_422_naming_it(map_client, field, value):
    yaml_bytes, image = small_map()
    r = map_client.post("/v1/maps", files={"yaml": ("m.yaml", yaml_bytes),
                                           "image": ("m.png", image)}, data={field: value})
    assert_problem(r, 422, "validation_error", f"/{field}")


def test_a_map_must_be_multipart(map_client):
    assert_problem(map_client.post("/v1/maps", json={"yaml": "x"}), 415,
                   "unsupported_media_type")
    r = map_client.post("/v1/maps", content=b"--nope\r\n",
                        headers={"content-type": "multipart/form-data; boundary=nope"})
    assert r.status_code in (400, 422), r.text


# -- fields on a map -----------------------------------------------------------------------
def uniform_grids(ny: int = 11, nx: int = 21) -> dict[str, list]:
    return {"density": np.full((ny, nx), 0.2).tolist(),
            "velocity_x": np.zeros((ny, nx)).tolist(),
            "velocity_y": np.zeros((ny, nx)).tolist(),
            "variance": np.full((ny, nx), 0.25).tolist()}


def test_a_field_on_a_map_takes_its_bounds_and_walls_and_plans_around_them(
        map_store_client):
    client = map_store_client
    yaml_bytes, image = small_map(shape=(20, 30), walls=((slice(4, None), slice(14, 16)),))
    site = post_map(client, yaml_bytes, image, frame_id="site").json()
    r = client.post("/v1/fields", json={"map_id": site["id"], **uniform_grids()})
    assert r.status_code == 201, r.text
    field = r.json()
    assert field["bounds"] == site["bounds"]
    assert field["obstacle_count"] == site["obstacles"]
    assert (field["map_id"], field["frame_id"]) == (site["id"], "site")
    assert client.get(field["href"]).json()["map_id"] == site["id"]
    # A wall from the bottom to 0.4 m below the top splits the map: the plan goes over it.
    xmin, ymin, _, _ = site["bounds"]
    start, goal = (xmin + 0.5, ymin + 0.5), (xmin + 2.5, ymin + 0.5)
    plan = client.post(f"{field['href']}/plan", json=plan_body(start, goal, samples=800))
    assert plan.status_code == 200, plan.text
    path = np.asarray(plan.json()["path"])
    occupancy = read_map(yaml_bytes, image)
    cols = np.floor((path[:, 0] - xmin) / occupancy.resolution).astype(int)
    rows = np.floor((path[:, 1] - ymin) / occupancy.resolution).astype(int)
    assert not occupancy.blocked[rows, cols].any()
    wall = shapely.box(xmin + 1.4, ymin, xmin + 1.6, ymin + 1.6)
    assert not shapely.geometry.LineString(path).intersects(wall.buffer(-1e-9))
    assert path[:, 1].max() > ymin + 1.6  # around the wall's end


def test_a_field_on_the_depot_plans_in_its_free_space(make_client):
    client = make_client(**MAP_LIMITS)
    yaml_bytes, image = depot_files()
    site = post_map(client, yaml_bytes, image).json()
    field = client.post("/v1/fields", json={"map_id": site["id"], **uniform_grids(16, 31)})
    assert field.status_code == 201, field.text
    occupancy = read_map(yaml_bytes, image)
    free_rows, free_cols = np.nonzero(~occupancy.blocked)
    rng = np.random.default_rng(0)
    picks = rng.choice(free_rows.size, 40, replace=False)
    points = np.column_stack([free_cols[picks] + 0.5, free_rows[picks] + 0.5]) * 0.05
    planned = 0
    for start, goal in zip(points[::2], points[1::2]):
        r = client.post(f"{field.json()['href']}/plan",
                        json=plan_body(tuple(start), tuple(goal), samples=2000))
        if r.status_code != 200:  # a pixel in a nook the roadmap does not reach
            assert r.json()["code"] in ("no_path", "no_connection", "blocked_point"), r.text
            continue
        planned += 1
        path = np.asarray(r.json()["path"])
        cols = np.floor(path[:, 0] / 0.05).astype(int).clip(0, occupancy.width - 1)
        rows = np.floor(path[:, 1] / 0.05).astype(int).clip(0, occupancy.height - 1)
        assert not occupancy.blocked[rows, cols].any()
    assert planned >= 5


def test_given_obstacles_join_the_map_walls(map_client):
    yaml_bytes, image = small_map()
    site = post_map(map_client, yaml_bytes, image).json()
    xmin, ymin, _, _ = site["bounds"]
    extra = shapely.geometry.mapping(shapely.box(xmin + 0.2, ymin + 0.2, xmin + 0.6, ymin + 0.6))
    extra = {"type": "Polygon", "coordinates": [[list(p) for p in extra["coordinates"][0]]]}
    r = map_client.post("/v1/fields", json={"map_id": site["id"], "obstacles": [extra],
                                            **uniform_grids()})
    assert r.status_code == 201, r.text
    assert r.json()["obstacle_count"] == site["obstacles"] + 1


def test_map_id_and_bounds_together_is_422_naming_map_id(map_client):
    yaml_bytes, image = small_map()
    site = post_map(map_client, yaml_bytes, image).json()
    r = map_client.post("/v1/fields", json={"map_id": site["id"], "bounds": [0, 0, 1, 1],
                                            **uniform_grids()})
    assert_problem(r, 422, "validation_error", "/map_id")


def test_neither_map_id_nor_bounds_is_422_naming_bounds(map_client):
    assert_problem(map_client.post("/v1/fields", json=uniform_grids()), 422,
                   "validation_error", "/bounds")


def test_an_unknown_map_is_404(map_client):
    r = map_client.post("/v1/fields", json={"map_id": "ab" * 16, **uniform_grids()})
    assert_problem(r, 404, "not_found")


def test_fields_not_on_a_map_say_null(map_client):
    r = map_client.post("/v1/fields", json={"bounds": [0, 0, 10, 10], **uniform_grids()})
    assert r.status_code == 201, r.text
    assert r.json()["map_id"] is None and r.json()["frame_id"] is None


def tracks_across(xmin: float, ymin: float) -> list[dict]:
    t = np.arange(0, 8, 0.4)
    return [{"id": k, "t": t.tolist(), "x": (xmin + 0.2 + 0.3 * t).tolist(),
             "y": np.full(t.size, ymin + 0.2 + 0.05 * k).tolist()} for k in range(6)]


def test_an_estimate_on_a_map_spans_it_and_takes_its_walls(map_client):
    yaml_bytes, image = small_map()
    site = post_map(map_client, yaml_bytes, image).json()
    xmin, ymin, _, _ = site["bounds"]
    r = map_client.post("/v1/fields:estimate", json={
        "map_id": site["id"], "cell_size": 0.5, "tracks": tracks_across(xmin, ymin)})
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["bounds"] == pytest.approx(site["bounds"])
    assert body["obstacle_count"] == site["obstacles"]
    assert body["map_id"] == site["id"] and body["frame_id"] == "map"
    both = map_client.post("/v1/fields:estimate", json={
        "map_id": site["id"], "bounds": site["bounds"], "tracks": tracks_across(xmin, ymin)})
    assert_problem(both, 422, "validation_error", "/map_id")
    unknown = map_client.post("/v1/fields:estimate", json={
        "map_id": "cd" * 16, "tracks": tracks_across(xmin, ymin)})
    assert_problem(unknown, 404, "not_found")


def test_a_yaml_that_is_not_utf8_is_422_naming_it(map_client):
    yaml_bytes, image = small_map()
    utf16 = yaml_bytes.decode().encode("utf-16")  # PyYAML reads it; no store keeps it as text
    assert_problem(post_map(map_client, utf16, image), 422, "invalid_map", "/yaml")
