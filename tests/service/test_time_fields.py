"""Time-dependent fields over HTTP: uploads (JSON, .npz), persistence, depart_at, 422s."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from service.cli import main as cli_main
from tests.service.conftest import (
    BOUNDS,
    assert_problem,
    field_body,
    npz_bytes,
    plan_body,
    rectangle,
    upload,
    upload_npz,
)

SHAPE = (11, 21)  # ny, nx: 2 slices x 231 nodes within the test limit of 1000 values
TIMES = [0.0, 100.0]
WALL = rectangle(2.0, 4.6, 8.0, 5.4)
START, GOAL = (1.0, 5.0), (9.0, 5.0)


def lanes_body(times=TIMES, period: float | None = 200.0, **extra) -> dict:
    """Two lanes split by a wall: at t = 0 the upper one walks east, the lower one west; at
    t = 100 they have swapped."""
    ny, nx = SHAPE
    y = np.linspace(0, 10, ny)[:, None] * np.ones((1, nx))
    east = np.where(y > 5, 1.0, -1.0)
    signs = [1.0, -1.0, 1.0, -1.0][:len(times)]
    body = {"bounds": list(BOUNDS), "times": list(times), "obstacles": [WALL],
            "density": [np.ones(SHAPE).tolist()] * len(times),
            "velocity_x": [(s * east).tolist() for s in signs],
            "velocity_y": [np.zeros(SHAPE).tolist()] * len(times),
            "variance": [(0.1 * np.ones(SHAPE)).tolist()] * len(times)}
    if period is not None:
        body["period"] = period
    body.update(extra)
    return body


def lanes_npz(body: dict) -> bytes:
    arrays = {"bounds": np.asarray(body["bounds"], dtype=float),
              "times": np.asarray(body["times"], dtype=float),
              "obstacles": np.array(__import__("json").dumps(body["obstacles"]))}
    for name in ("density", "velocity_x", "velocity_y", "variance"):
        arrays[name] = np.asarray(body[name], dtype=float)
    if body.get("period") is not None:
        arrays["period"] = np.array(body["period"])
    return npz_bytes(arrays)


def lane_of(plan: dict) -> str:
    inner = np.asarray(plan["path"])[1:-1]
    return "upper" if inner[:, 1].mean() > 5.0 else "lower"


def test_json_upload_round_trips_and_says_its_time_range(client):
    body = lanes_body()
    r = client.post("/v1/fields", json=body)
    assert r.status_code == 201, r.text
    summary = r.json()
    assert summary["time_range"] == [0.0, 100.0]
    assert summary["period"] == 200.0 and summary["slices"] == 2
    assert summary["shape"] == list(SHAPE)
    again = client.post("/v1/fields", json=body)
    assert again.status_code == 200 and again.json()["id"] == summary["id"]
    full = client.get(f"/v1/fields/{summary['id']}", params={"include": "grids"}).json()
    assert full["times"] == TIMES and full["period"] == 200.0
    np.testing.assert_array_equal(full["velocity_x"], body["velocity_x"])
    listed = client.get("/v1/fields").json()["items"]
    assert [i["time_range"] for i in listed if i["id"] == summary["id"]] == [[0.0, 100.0]]


def test_npz_upload_is_the_same_field_and_downloads_again(client):
    body = lanes_body()
    field_id = upload(client, body)
    r = upload_npz(client, lanes_npz(body))
    assert r.status_code == 200, r.text
    assert r.json()["id"] == field_id
    archive = client.get(f"/v1/fields/{field_id}/grids.npz")
    assert archive.status_code == 200
    with np.load(io.BytesIO(archive.content)) as data:
        assert data["density"].shape == (2, *SHAPE)
        np.testing.assert_array_equal(data["times"], TIMES)
    assert upload_npz(client, archive.content).json()["id"] == field_id


def test_static_field_unchanged_and_depart_at_ignored(client):
    field_id = upload(client, field_body())
    summary = client.get(f"/v1/fields/{field_id}").json()
    assert summary["time_range"] is None and summary["period"] is None
    plain = client.post(f"/v1/fields/{field_id}/plan", json=plan_body()).json()
    timed = client.post(f"/v1/fields/{field_id}/plan", json=plan_body(depart_at=500.0)).json()
    assert plain["path"] == timed["path"] and plain["invasiveness"] == timed["invasiveness"]
    assert timed["depart_at"] is None and timed["arrive_at"] is None


@pytest.mark.parametrize("depart, lane", [(0.0, "upper"), (100.0, "lower"), (200.0, "upper"),
                                          (300.0, "lower")])
def test_plans_ride_the_lane_flowing_their_way_and_period_wraps(client, depart, lane):
    field_id = upload(client, lanes_body())
    r = client.post(f"/v1/fields/{field_id}/plan",
                    json=plan_body(START, GOAL, samples=800, depart_at=depart))
    assert r.status_code == 200, r.text
    plan = r.json()
    assert lane_of(plan) == lane
    assert plan["depart_at"] == depart
    assert plan["arrive_at"] == pytest.approx(depart + plan["duration"])
    assert plan["profile"]["t"][0] == 0.0
    assert plan["profile"]["t"][-1] == pytest.approx(plan["duration"])
    assert plan["profile"]["invasiveness"][-1] == pytest.approx(plan["invasiveness"])


def test_default_departure_is_the_first_time(client):
    field_id = upload(client, lanes_body(times=[50.0, 150.0], period=None))
    plan = client.post(f"/v1/fields/{field_id}/plan",
                       json=plan_body(START, GOAL, samples=800)).json()
    assert plan["depart_at"] == 50.0 and lane_of(plan) == "upper"


def test_batch_matrix_and_tree_take_depart_at(client):
    field_id = upload(client, lanes_body())
    pairs = [{"start": list(START), "goal": list(GOAL)}]
    batch = client.post(f"/v1/fields/{field_id}/plans",
                        json={"pairs": pairs, "roadmap": {"samples": 800}, "depart_at": 100.0})
    assert batch.status_code == 200, batch.text
    item = batch.json()["results"][0]
    assert item["status"] == 200 and item["plan"]["depart_at"] == 100.0
    assert lane_of(item["plan"]) == "lower"
    matrix = client.post(f"/v1/fields/{field_id}/matrix", json={
        "starts": [list(START)], "goals": [list(GOAL)], "roadmap": {"samples": 800},
        "depart_at": 100.0})
    assert matrix.status_code == 200, matrix.text
    assert matrix.json()["invasiveness"][0][0] > 0
    tree = client.post(f"/v1/fields/{field_id}/tree", json={
        "root": list(START), "roadmap": {"samples": 800}, "depart_at": 100.0})
    assert tree.status_code == 200, tree.text
    assert tree.json()["reached"] > 0
    backward = client.post(f"/v1/fields/{field_id}/tree", json={
        "root": list(GOAL), "direction": "to_root", "roadmap": {"samples": 800}})
    assert_problem(backward, 422, "invalid_parameter", "/direction")


def test_time_dependent_field_survives_a_restart(make_client):
    first = make_client()
    field_id = upload(first, lanes_body())
    before = first.post(f"/v1/fields/{field_id}/plan",
                        json=plan_body(START, GOAL, samples=800, depart_at=100.0)).json()
    second = make_client()
    summary = second.get(f"/v1/fields/{field_id}").json()
    assert summary["time_range"] == [0.0, 100.0] and summary["period"] == 200.0
    after = second.post(f"/v1/fields/{field_id}/plan",
                        json=plan_body(START, GOAL, samples=800, depart_at=100.0)).json()
    assert after["path"] == before["path"] and after["invasiveness"] == before["invasiveness"]


@pytest.mark.parametrize("change, pointer", [
    ({"times": [0.0, 0.0]}, "/times"),
    ({"times": [100.0, 0.0]}, "/times"),
    ({"times": [0.0, 50.0, 100.0]}, "/density"),
    ({"period": 100.0}, "/period"),
    ({"period": 50.0}, "/period"),
])
def test_bad_time_axis_is_a_422_naming_the_input(client, change, pointer):
    body = lanes_body() | change
    r = client.post("/v1/fields", json=body)
    assert_problem(r, 422, None, pointer)
    if "times" in change and len(change["times"]) == 2:
        npz = upload_npz(client, lanes_npz(body))
        assert_problem(npz, 422, None, pointer)


def test_period_or_stacked_grids_without_times_are_422s(client):
    body = lanes_body()
    body.pop("times")
    assert_problem(client.post("/v1/fields", json=body), 422, None, "/period")
    body.pop("period")
    assert_problem(client.post("/v1/fields", json=body), 422, None, "/density")


def test_bad_depart_at_is_a_422(client):
    field_id = upload(client, lanes_body())
    r = client.post(f"/v1/fields/{field_id}/plan",
                    json=plan_body(START, GOAL, depart_at="soon"))
    assert_problem(r, 422, None, "/depart_at")
    r = client.post(f"/v1/fields/{field_id}/plan",
                    json=plan_body(START, GOAL, depart_at=1e13))
    assert_problem(r, 422, None, "/depart_at")


def test_components_with_times(client):
    body = lanes_body()
    component = {name: body.pop(name) for name in ("density", "velocity_x", "velocity_y",
                                                   "variance")}
    body["components"] = [component]
    r = client.post("/v1/fields", json=body)
    assert r.status_code == 201, r.text
    assert r.json()["id"] == upload(client, lanes_body())


def test_render_at_draws_the_slice_of_that_time(client):
    field_id = upload(client, lanes_body())
    pictures = {}
    for at in (0.0, 100.0):
        r = client.get(f"/v1/fields/{field_id}/render.png",
                       params={"at": at, "layer": "speed", "start": "1,5", "goal": "9,5",
                               "samples": 800})
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        pictures[at] = r.content
    assert pictures[0.0] != pictures[100.0]
    same = client.get(f"/v1/fields/{field_id}/render.png", params={"at": 200.0, "layer": "speed",
                                                                  "start": "1,5", "goal": "9,5",
                                                                  "samples": 800})
    assert same.content == pictures[0.0]  # the period wraps
    static = upload(client, field_body())
    plain = client.get(f"/v1/fields/{static}/render.png", params={"samples": 300})
    timed = client.get(f"/v1/fields/{static}/render.png", params={"samples": 300, "at": 5})
    assert timed.status_code == 200 and timed.content == plain.content  # ignored
    assert_problem(client.get(f"/v1/fields/{field_id}/render.png", params={"at": "noon"}),
                   422, None, "/at")


def test_demo_serves_the_swapping_lanes(make_client):
    client = make_client(demo=True)
    from core.paper.scenarios import swapping_lanes_scenario

    lanes = client.get(f"/v1/fields/{swapping_lanes_scenario().field.digest}").json()
    assert lanes["name"] == "swapping_lanes"
    assert lanes["time_range"] == [0.0, 360.0] and lanes["period"] == 480.0
    body = {"start": [1, 5], "goal": [19, 5], "roadmap": {"samples": 1500}}
    east_early = client.post(f"/v1/fields/{lanes['id']}/plan", json=body | {"depart_at": 0})
    east_late = client.post(f"/v1/fields/{lanes['id']}/plan", json=body | {"depart_at": 120})
    assert lane_of(east_early.json()) == "upper" and lane_of(east_late.json()) == "lower"


def test_roadmaps_of_time_dependent_fields_build_in_worker_processes(make_client):
    client = make_client(build_processes=1)
    field_id = upload(client, lanes_body())
    r = client.post(f"/v1/fields/{field_id}/plan",
                    json=plan_body(START, GOAL, samples=800, depart_at=100.0))
    assert r.status_code == 200, r.text
    assert lane_of(r.json()) == "lower"


def test_point_query_at_a_time(client):
    field_id = upload(client, lanes_body())
    values = {}
    for at in (None, 0.0, 50.0, 100.0, 300.0):
        body = {"points": [[5.0, 8.0]]} | ({} if at is None else {"at": at})
        r = client.post(f"/v1/fields/{field_id}/invasiveness", json=body)
        assert r.status_code == 200, r.text
        values[at] = r.json()["velocity"][0][0]
    assert values[None] == values[0.0] == pytest.approx(1.0)
    assert values[50.0] == pytest.approx(0.0, abs=1e-12)
    assert values[100.0] == pytest.approx(-1.0) and values[300.0] == pytest.approx(-1.0)


def test_max_detour_is_refused_on_a_time_dependent_field(client):
    field_id = upload(client, lanes_body())
    r = client.post(f"/v1/fields/{field_id}/plan",
                    json=plan_body(START, GOAL, samples=800, max_detour=1.2))
    assert_problem(r, 422, "invalid_parameter", "/max_detour")


def test_the_services_default_cap_leaves_time_dependent_plans_alone(make_client):
    """CROWDPATH_DEFAULT_MAX_DETOUR caps static plans; a time-dependent field, which takes
    no cap, still plans (and batches) without one, while an explicit cap is refused."""
    client = make_client(default_max_detour=1.2)
    fid = client.post("/v1/fields", json=lanes_body()).json()["id"]
    r = client.post(f"/v1/fields/{fid}/plan", json=plan_body(START, GOAL, samples=800))
    assert r.status_code == 200, r.text
    assert r.json()["detour"] is None
    r = client.post(f"/v1/fields/{fid}/plans",
                    json={"pairs": [{"start": START, "goal": GOAL}], "roadmap": {"samples": 800}})
    assert r.status_code == 200 and r.json()["results"][0]["status"] == 200, r.text
    r = client.post(f"/v1/fields/{fid}/plan",
                    json=plan_body(START, GOAL, samples=800, max_detour=1.2))
    assert_problem(r, 422, "invalid_parameter", "/max_detour")


def test_matrix_cells_are_the_passage_integral_of_their_paths(client):
    """A matrix cell and the unrefined plan of the same pair departing at the same time: the
    cell is at most the plan's re-scored figure (the plan may take the snapshot's path)."""
    field_id = upload(client, lanes_body())
    for depart in (0.0, 100.0):
        m = client.post(f"/v1/fields/{field_id}/matrix", json={
            "starts": [list(START)], "goals": [list(GOAL)], "roadmap": {"samples": 800},
            "depart_at": depart, "annotations": ["objective", "length"]}).json()
        plan = client.post(f"/v1/fields/{field_id}/plan", json=plan_body(
            START, GOAL, samples=800, depart_at=depart, refine=False, profile=False)).json()
        assert plan["objective"] <= m["objective"][0][0] * (1 + 1e-9)
        assert m["length"][0][0] == pytest.approx(plan["length"], rel=0.05)


@pytest.mark.parametrize("depart, lane", [(0.0, "upper"), (100.0, "lower")])
def test_the_command_line_plans_for_a_departure(tmp_path, capsys, depart, lane):
    """``crowdpath plan FIELD.json --depart-at S`` rides the lane of that departure."""
    path = tmp_path / "lanes.json"
    path.write_text(json.dumps(lanes_body()))
    code = cli_main(["plan", str(path), "--start", "1,5", "--goal", "9,5", "--samples", "800",
                     "--depart-at", str(depart)])
    assert code == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["depart_at"] == depart and lane_of(plan) == lane


def _with_signed_zeros(grid: list) -> list:
    """The grid with every zero written as -0.0 (JSON "-0.0")."""
    return [[(-0.0 if v == 0 else v) for v in row] for row in grid]


def test_signed_zeros_give_one_field_id(client):
    # -0.0 == 0.0: an upload writing its zeros either way is the same field, static or
    # time-dependent, JSON or .npz.
    static = field_body("vortex")
    flipped = {**static, **{n: _with_signed_zeros(static[n])
                            for n in ("velocity_x", "velocity_y")}}
    assert '-0.0' in json.dumps(flipped["velocity_x"])
    assert upload(client, flipped) == upload(client, static)
    body = lanes_body()
    timed_flipped = {**body, "times": [-0.0, 100.0],
                     "velocity_y": [_with_signed_zeros(g) for g in body["velocity_y"]]}
    timed_id = upload(client, body)
    assert upload(client, timed_flipped) == timed_id
    r = upload_npz(client, lanes_npz(timed_flipped))
    assert r.status_code in (200, 201), r.text
    assert r.json()["id"] == timed_id


def test_a_field_constant_in_time_plans_as_the_static_field(client):
    # The review's case (issue 43): vortex grids hold -0.0; the mid-time snapshot of the
    # same field twice over time made 0.0 of it and was taken for another field, so the
    # plan was refined a second time (objective 5.066 against the static 5.218).
    static = field_body("vortex")
    timed = {**static, "times": [0.0, 100.0],
             **{n: [static[n]] * 2 for n in ("density", "velocity_x", "velocity_y",
                                             "variance")}}
    body = plan_body(start=(6.7441, 6.4143), goal=(6.7714, 3.9559), samples=600,
                     roadmap={"seed": 1}, robot={"max_speed": 1.0}, time_weight=0.3,
                     profile=False)
    a = client.post(f"/v1/fields/{upload(client, static)}/plan", json=body)
    b = client.post(f"/v1/fields/{upload(client, timed)}/plan", json=body)
    assert a.status_code == b.status_code == 200, (a.text, b.text)
    a, b = a.json(), b.json()
    assert b["path"] == a["path"]
    assert b["objective"] == pytest.approx(a["objective"], rel=1e-9)
    assert b["naive"]["length"] == pytest.approx(a["naive"]["length"], rel=1e-9)
