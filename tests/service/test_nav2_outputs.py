"""Nav2's outputs through HTTP: ``POST .../plan.nav_path`` (a plan as nav_msgs/Path with its
timing) and ``GET .../speed_mask.zip`` (the speed filter's mask, read back here by
map_server's own rule)."""

from __future__ import annotations

import io
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest
import shapely
import yaml

from core import CostModel, optimal_speed
from core.field.crowd import CrowdField
from tests.core.site.map_server import read_map
from tests.service.conftest import (
    BLOCK,
    assert_problem,
    field_body,
    grids,
    plan_body,
    rectangle,
    upload,
)
from tests.service.test_time_fields import lanes_body

NAV2_MAPS = Path("/work/shared/data/maps/nav2")
#: Two obstacles the plan from (1, 1) to (9, 9) must go round.
OBSTACLES = [BLOCK, rectangle(1.5, 6.5, 3.5, 8.5)]


def nav_path(client, field_id: str, **body):
    r = client.post(f"/v1/fields/{field_id}/plan.nav_path", json=plan_body(**body))
    assert r.status_code == 200, r.text
    return r.json()


def pose_arrays(answer: dict) -> dict[str, np.ndarray]:
    poses = answer["poses"]
    return {
        "xy": np.array([[p["pose"]["position"]["x"], p["pose"]["position"]["y"]]
                        for p in poses]),
        "z": np.array([p["pose"]["position"]["z"] for p in poses]),
        "q": np.array([[p["pose"]["orientation"][k] for k in "xyzw"] for p in poses]),
        "stamp": np.array([p["header"]["stamp"]["sec"] + 1e-9 * p["header"]["stamp"]["nanosec"]
                           for p in poses]),
        "nanosec": np.array([p["header"]["stamp"]["nanosec"] for p in poses]),
        "t": np.array([e["t"] for e in answer["timing"]]),
        "speed": np.array([e["speed"] for e in answer["timing"]]),
    }


# -- nav_path ---------------------------------------------------------------------------------
@pytest.mark.parametrize("density", [0.05, 0.37, 0.004])  # 0.004: ~3000 poses, built off the loop
def test_a_nav_path_is_the_plans_path_every_path_density_metres(client, density):
    field_id = upload(client, field_body("vortex", obstacles=OBSTACLES))
    plan = client.post(f"/v1/fields/{field_id}/plan", json=plan_body()).json()
    answer = nav_path(client, field_id, path_density=density, frame_id="odom")
    assert set(answer) == {"header", "poses", "timing", "totals", "roadmap"}
    assert answer["header"] == {"frame_id": "odom", "stamp": {"sec": 0, "nanosec": 0}}
    assert answer["totals"] == {k: plan[k] for k in ("invasiveness", "objective", "length",
                                                     "duration")}
    assert answer["roadmap"] == plan["roadmap"]
    a = pose_arrays(answer)
    assert len(a["t"]) == len(a["xy"]) == len(answer["poses"])
    assert {p["header"]["frame_id"] for p in answer["poses"]} == {"odom"}
    path = np.asarray(plan["path"])
    line = shapely.LineString(path)
    # On the path, path_density apart along it (the last gap no longer), start and goal exact.
    s = line.project(shapely.points(a["xy"]))
    np.testing.assert_allclose(shapely.distance(line, shapely.points(a["xy"])), 0, atol=1e-9)
    gaps = np.diff(s)
    np.testing.assert_allclose(gaps[:-1], density, atol=1e-9)
    assert 0 < gaps[-1] <= density + 1e-9
    assert a["xy"][0].tolist() == path[0].tolist() and a["xy"][-1].tolist() == path[-1].tolist()
    assert (a["z"] == 0).all()
    # Unit quaternions about z, along the heading of the segment each pose starts (the goal:
    # the one it ends).
    np.testing.assert_allclose(np.linalg.norm(a["q"], axis=1), 1, atol=1e-12)
    assert (a["q"][:, :2] == 0).all()
    cumulative = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    segment = np.clip(np.searchsorted(cumulative, s, side="right") - 1, 0, len(path) - 2)
    segment[-1] = len(path) - 2
    d = path[segment + 1] - path[segment]
    yaw = np.arctan2(d[:, 1], d[:, 0])
    np.testing.assert_allclose(a["q"][:, 2], np.sin(yaw / 2), atol=1e-9)
    np.testing.assert_allclose(a["q"][:, 3], np.cos(yaw / 2), atol=1e-9)
    # Times: non-decreasing, the goal's the plan's duration, stamps departure (0) + t.
    assert (np.diff(a["t"]) >= 0).all() and a["t"][0] == 0
    assert abs(a["t"][-1] - plan["duration"]) <= 1e-9
    np.testing.assert_allclose(a["stamp"], a["t"], atol=1e-9)
    assert ((0 <= a["nanosec"]) & (a["nanosec"] < 10**9)).all()
    # Speeds and times follow the plan's profile.
    profile = plan["profile"]
    np.testing.assert_allclose(a["t"], np.interp(s, profile["s"], profile["t"]), atol=1e-6)
    assert ((a["speed"] >= 0.05 - 1e-12)).all()


def test_every_pose_of_a_nav_path_lies_in_free_space_at_least_clearance_away(client):
    field_id = upload(client, field_body("vortex", obstacles=OBSTACLES))
    clearance = 0.3
    answer = nav_path(client, field_id, samples=1500,
                      roadmap={"clearance": clearance})
    xy = pose_arrays(answer)["xy"]
    obstacles = shapely.union_all([shapely.geometry.shape(o) for o in OBSTACLES])
    assert shapely.distance(obstacles, shapely.points(xy)).min() >= clearance - 1e-9
    assert answer["roadmap"]["clearance"] == clearance


def test_a_nav_path_on_a_time_dependent_field_is_stamped_from_its_departure(client):
    field_id = upload(client, lanes_body(times=[50.0, 150.0], period=None))
    for depart_at, departure in ((None, 50.0), (100.25, 100.25)):
        body = plan_body((1.0, 5.0), (9.0, 5.0), samples=800)
        if depart_at is not None:
            body["depart_at"] = depart_at
        r = client.post(f"/v1/fields/{field_id}/plan.nav_path", json=body)
        assert r.status_code == 200, r.text
        answer = r.json()
        stamp = answer["header"]["stamp"]
        assert stamp["sec"] + 1e-9 * stamp["nanosec"] == pytest.approx(departure, abs=1e-9)
        a = pose_arrays(answer)
        np.testing.assert_allclose(a["stamp"], departure + a["t"], atol=1e-6)
        assert abs(a["t"][-1] - answer["totals"]["duration"]) <= 1e-9


def test_too_many_poses_is_a_413_naming_path_density(make_client):
    client = make_client(max_nav_poses=50)
    field_id = upload(client, field_body("blob"))
    p = assert_problem(client.post(f"/v1/fields/{field_id}/plan.nav_path",
                                   json=plan_body(path_density=0.05)),
                       413, "limit_exceeded", "/path_density")
    assert p["maximum"] == 50 and p["actual"] > 50
    nav_path(client, field_id, path_density=1.0)  # ~12 m in 1 m steps: within the limit


@pytest.mark.parametrize("change, pointer", [
    ({"path_density": 0}, "/path_density"),
    ({"path_density": -1}, "/path_density"),
    ({"frame_id": ""}, "/frame_id"),
    ({"frame_id": "map frame"}, "/frame_id"),
])
def test_a_bad_path_density_or_frame_id_is_a_422(client, blob_id, change, pointer):
    assert_problem(client.post(f"/v1/fields/{blob_id}/plan.nav_path",
                               json=plan_body(**change)), 422, "validation_error", pointer)


# -- speed masks ------------------------------------------------------------------------------
def mask_files(response) -> dict[str, bytes]:
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/zip"
    with zipfile.ZipFile(io.BytesIO(response.content)) as archive:
        return {name: archive.read(name) for name in archive.namelist()}


def field_of(body: dict) -> CrowdField:
    return CrowdField.from_grids(body["bounds"], *(np.asarray(body[k]) for k in
                                 ("density", "velocity_x", "velocity_y", "variance")),
                                 [shapely.geometry.shape(o) for o in body.get("obstacles", [])])


@pytest.mark.parametrize("query", [{"max_speed": 1.5}, {"max_speed": 1.2, "min_speed": 0.4,
                                                        "resolution": 0.25}])
def test_a_speed_mask_reads_back_as_the_optimal_speed_in_percent(client, query):
    body = field_body("vortex", obstacles=OBSTACLES)
    field_id = upload(client, body)
    files = mask_files(client.get(f"/v1/fields/{field_id}/speed_mask.zip", params=query))
    assert set(files) == {"speed_mask.pgm", "speed_mask.yaml", "filter_info.yaml"}
    meta, values = read_map(files["speed_mask.yaml"].decode(), files["speed_mask.pgm"])
    assert meta["image"] == "speed_mask.pgm" and meta["mode"] == "scale"
    assert (meta["negate"], meta["occupied_thresh"], meta["free_thresh"]) == (0, 1.0, 0.0)
    resolution = query.get("resolution", 1.0)  # default: the 11 x 11 grid's spacing
    assert meta["resolution"] == resolution
    ny, nx = values.shape
    x0, y0, yaw = meta["origin"]
    assert (x0, y0, yaw) == (0.0, 0.0, 0.0)
    assert x0 + nx * resolution == pytest.approx(10) and y0 + ny * resolution == pytest.approx(10)
    # Cell (row, col), row 0 the top, is centred at origin + (col + 1/2, ny - row - 1/2) * res.
    gx, gy = np.meshgrid(x0 + (np.arange(nx) + 0.5) * resolution,
                         y0 + (ny - np.arange(ny) - 0.5) * resolution)
    field = field_of(body)
    s = field.sample(np.column_stack([gx.ravel(), gy.ravel()]))
    model = CostModel(min_speed=query.get("min_speed", 0.05), max_speed=query["max_speed"])
    want = (100 * optimal_speed(s.density, (s.velocity**2).sum(axis=1) + s.variance, model)
            / query["max_speed"]).reshape(ny, nx)
    blocked = shapely.intersects_xy(shapely.union_all(field.obstacles), gx, gy)
    assert blocked.any() and (values[blocked] == 0).all()
    assert np.abs(values[~blocked] - want[~blocked]).max() <= 1
    assert values[~blocked].min() >= 1 and values.max() <= 100
    info = yaml.safe_load(files["filter_info.yaml"])["costmap_filter_info_server"]
    params = info["ros__parameters"]
    assert (params["type"], params["base"], params["multiplier"]) == (1, 0.0, 1.0)


def test_a_time_dependent_fields_mask_is_its_snapshot_at_depart_at(client):
    field_id = upload(client, lanes_body(times=[0.0, 100.0], period=None))
    url = f"/v1/fields/{field_id}/speed_mask.zip"

    def values(**query):
        files = mask_files(client.get(url, params={"max_speed": 2.0, **query}))
        return read_map(files["speed_mask.yaml"].decode(), files["speed_mask.pgm"])[1]

    first = values()
    np.testing.assert_array_equal(values(depart_at=0), first)
    # Halfway the lanes' velocities cancel: v* = sqrt(0 + 0.1) instead of sqrt(1 + 0.1).
    middle = values(depart_at=50)
    free = first > 0
    assert round(100 * math.sqrt(1.1) / 2) in first[free]
    assert set(np.unique(middle[free])) == {round(100 * math.sqrt(0.1) / 2)}


def test_a_mask_over_max_mask_pixels_is_a_413_naming_resolution(make_client):
    client = make_client(max_mask_pixels=400)
    field_id = upload(client, field_body("blob"))
    url = f"/v1/fields/{field_id}/speed_mask.zip"
    p = assert_problem(client.get(url, params={"max_speed": 1, "resolution": 0.1}), 413,
                       "limit_exceeded", "/resolution")
    assert p["maximum"] == 400 and p["actual"] == 10_000
    mask_files(client.get(url, params={"max_speed": 1, "resolution": 0.5}))  # 400 cells
    # A resolution so fine the sides overflow (found by the fuzzer: once a 500).
    p = assert_problem(client.get(url, params={"max_speed": 1, "resolution": 5e-324}), 413,
                       "limit_exceeded", "/resolution")
    assert p["actual"] == 2**63 - 1


@pytest.mark.parametrize("query, pointer", [
    ({}, "/max_speed"),
    ({"max_speed": 0}, "/max_speed"),
    ({"max_speed": 1, "resolution": 0}, "/resolution"),
    ({"max_speed": 1, "min_speed": 2}, "/max_speed"),
])
def test_bad_mask_parameters_are_422s(client, blob_id, query, pointer):
    r = client.get(f"/v1/fields/{blob_id}/speed_mask.zip", params=query)
    assert_problem(r, 422, None, pointer)


def test_a_mask_of_an_unknown_field_is_a_404(client):
    assert_problem(client.get("/v1/fields/nope/speed_mask.zip", params={"max_speed": 1}), 404,
                   "not_found")


def test_the_reader_agrees_with_nav2s_own_speed_mask():
    """Nav2's example speed mask (depot_speed.yaml, mode scale): the reader of map_server's
    rule used above gives its documented levels, percentages 0..100 (0: no limit)."""
    yaml_path = NAV2_MAPS / "depot_speed.yaml"
    if not yaml_path.exists():
        pytest.skip(f"{yaml_path} is not here")
    text = yaml_path.read_text()
    meta, values = read_map(text, (NAV2_MAPS / yaml.safe_load(text)["image"]).read_bytes())
    assert meta["mode"] == "scale" and (meta["free_thresh"], meta["occupied_thresh"]) == (0, 1)
    levels = set(np.unique(values).tolist())
    assert levels <= set(range(101)) and 0 in levels and len(levels) > 2
    # Its pixels are on the same scale as ours: each of its levels is the percentage our
    # encoding writes with a pixel within one grey level of its own.
    from core.site import speed_pixels
    from tests.core.site.map_server import read_pgm
    pixels = read_pgm((NAV2_MAPS / meta["image"]).read_bytes())
    for level in levels:
        theirs = np.unique(pixels[values == level])
        assert np.abs(theirs.astype(int) - int(speed_pixels(np.array(level)))).max() <= 1
