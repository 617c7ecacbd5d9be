"""Planning resources: plans, batches, matrices, trees, point queries, roadmaps, operations.

Assertions are laws of the answers (endpoints exact, totals consistent with profiles, the
social plan never more invasive than the naive one, matrices agreeing with plans, trees being
trees), not recorded numbers.
"""

from __future__ import annotations

import itertools
import math
import threading
import time

import numpy as np
import pytest

from tests.service.conftest import (
    LIMITS,
    SAMPLES,
    assert_problem,
    field_body,
    grids,
    metric,
    on_event_loop,
    plan_body,
    upload,
)

PROFILE_KEYS = ("s", "t", "x", "y", "speed", "invasiveness_rate", "invasiveness")
LEFT_A, LEFT_B = [1.0, 1.0], [2.0, 9.0]      # left of the wall at x = 5
RIGHT_A, RIGHT_B = [8.0, 1.0], [9.0, 9.0]    # right of it


def plan(client, field_id, **kw):
    r = client.post(f"/v1/fields/{field_id}/plan", json=plan_body(**kw))
    assert r.status_code == 200, r.text
    return r.json()


def path_length(path) -> float:
    p = np.asarray(path, dtype=float)
    return float(np.sum(np.hypot(*np.diff(p, axis=0).T)))


def close(a: float, b: float, rel: float = 5e-3) -> bool:
    return abs(a - b) <= rel * max(abs(a), abs(b)) + 1e-9


# -- plan -----------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["blob", "vortex"])
def test_plan_answers_a_consistent_plan(client, kind):
    fid = upload(client, field_body(kind))
    start, goal = [1.0, 2.0], [9.0, 8.5]
    out = plan(client, fid, start=start, goal=goal)
    for key in ("planner", "path", "profile", "invasiveness", "objective", "length", "duration",
                "naive", "improvement", "refined", "roadmap"):
        assert key in out, key
    assert out["planner"] == "social" and out["refined"] is True  # refined by default

    path = out["path"]
    assert path[0] == start and path[-1] == goal  # exactly, not approximately
    assert all(len(p) == 2 for p in path)

    profile = out["profile"]
    lengths = {len(profile[k]) for k in PROFILE_KEYS}
    assert len(lengths) == 1 and lengths.pop() >= 2
    assert [profile["x"][0], profile["y"][0]] == pytest.approx(start)
    assert [profile["x"][-1], profile["y"][-1]] == pytest.approx(goal)
    assert np.all(np.diff(profile["s"]) >= 0) and np.all(np.diff(profile["t"]) >= 0)
    assert np.all(np.diff(profile["invasiveness"]) >= -1e-12)  # cumulative
    assert np.all(np.asarray(profile["invasiveness_rate"]) >= 0)

    assert out["invasiveness"] == pytest.approx(profile["invasiveness"][-1], rel=1e-9)
    assert out["length"] == pytest.approx(profile["s"][-1], rel=1e-9)
    assert out["duration"] == pytest.approx(profile["t"][-1], rel=1e-9)
    assert out["length"] == pytest.approx(path_length(path), rel=1e-9)
    assert out["length"] >= math.dist(start, goal) - 1e-9
    assert out["objective"] == pytest.approx(out["invasiveness"])  # time_weight 0

    naive = out["naive"]
    assert out["invasiveness"] <= naive["invasiveness"] * (1 + 1e-9)
    assert naive["length"] <= out["length"] * (1 + 1e-9)  # naive = shortest on the roadmap
    assert out["improvement"] == pytest.approx(1 - out["invasiveness"] / naive["invasiveness"])

    rm = out["roadmap"]
    assert rm["samples"] == SAMPLES and rm["vertices"] == SAMPLES and rm["edges"] > 0
    assert rm["radius"] > 0


def test_the_social_plan_avoids_the_crowd(client, blob_id):
    """Across a dense blob the social plan detours (longer) and is strictly less invasive."""
    out = plan(client, blob_id, start=[1.0, 5.0], goal=[9.0, 5.0])
    assert out["invasiveness"] < out["naive"]["invasiveness"]
    assert out["length"] > out["naive"]["length"]
    assert out["improvement"] > 0


def test_plans_are_deterministic(client, vortex_id):
    first = plan(client, vortex_id)
    second = plan(client, vortex_id)
    assert first["path"] == second["path"]
    assert first["invasiveness"] == second["invasiveness"]


def test_plan_in_a_uniform_crowd_is_straight(client):
    fid = upload(client, field_body("uniform"))
    out = plan(client, fid, start=[1, 3], goal=[9, 7])
    assert out["path"] == [[1, 3], [9, 7]]
    assert out["length"] == pytest.approx(math.dist([1, 3], [9, 7]))


def test_start_equal_to_goal_is_a_standstill(client, blob_id):
    out = plan(client, blob_id, start=[3, 3], goal=[3, 3])
    assert out["path"][0] == out["path"][-1] == [3, 3]
    assert out["length"] == 0 and out["invasiveness"] == 0 and out["duration"] == 0


def test_plan_around_an_obstacle_stays_in_free_space(client, block_id):
    import shapely.geometry
    out = plan(client, block_id, start=[1, 5], goal=[9, 5])
    line = shapely.geometry.LineString(out["path"])
    block = shapely.geometry.box(4, 4, 6, 6)
    assert not line.crosses(block) and not line.within(block)
    assert line.intersection(block.buffer(-1e-9)).is_empty


def test_plan_geojson_is_a_feature_with_a_linestring(client, vortex_id):
    body = plan_body()
    r = client.post(f"/v1/fields/{vortex_id}/plan.geojson", json=body)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].split(";")[0] == "application/geo+json"
    feature = r.json()
    assert feature["type"] == "Feature"
    assert feature["geometry"]["type"] == "LineString"
    plain = plan(client, vortex_id)
    assert feature["geometry"]["coordinates"] == plain["path"]
    props = feature["properties"]
    assert "path" not in props
    for key in ("invasiveness", "length", "duration", "naive", "roadmap", "profile"):
        assert props[key] == plain[key]


def test_plan_geojson_refuses_what_plan_refuses(client, vortex_id):
    r = client.post(f"/v1/fields/{vortex_id}/plan.geojson", json=plan_body(goal=[50, 5]))
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].split(";")[0] == "application/problem+json"
    assert r.json()["code"] == "out_of_bounds"


def test_the_old_geojson_format_redirects_with_method_and_body(client, vortex_id):
    body = plan_body()
    url = f"/v1/fields/{vortex_id}/plan"
    r = client.post(url, params={"format": "geojson", "x": "1"}, json=body,
                    follow_redirects=False)
    assert r.status_code == 307
    assert r.headers["location"] == "plan.geojson?x=1"
    followed = client.post(url, params={"format": "geojson"}, json=body)
    assert followed.status_code == 200, followed.text
    assert followed.json() == client.post(f"{url}.geojson", json=body).json()


def test_naive_planner_gives_the_shortest_path(client, blob_id):
    out = plan(client, blob_id, start=[1, 5], goal=[9, 5], planner="naive")
    assert out["planner"] == "naive"
    assert out["path"][0] == [1, 5] and out["path"][-1] == [9, 5]
    assert out["length"] == pytest.approx(out["naive"]["length"])
    assert out["invasiveness"] == pytest.approx(out["naive"]["invasiveness"])
    social = plan(client, blob_id, start=[1, 5], goal=[9, 5])
    assert social["invasiveness"] <= out["invasiveness"] * (1 + 1e-9)
    assert out["length"] <= social["length"] * (1 + 1e-9)
    assert social["roadmap"]["id"] == out["roadmap"]["id"]


@pytest.mark.parametrize("kind,start,goal", [("blob", [1, 5], [9, 5]),
                                             ("vortex", [1, 2], [9, 8])])
def test_refining_never_makes_a_plan_more_invasive(client, kind, start, goal):
    fid = upload(client, field_body(kind))
    raw = plan(client, fid, start=start, goal=goal)
    refined = plan(client, fid, start=start, goal=goal, refine=True)
    assert refined["refined"] is True
    assert refined["roadmap"]["id"] == raw["roadmap"]["id"]
    assert refined["path"][0] == start and refined["path"][-1] == goal
    assert refined["invasiveness"] <= raw["invasiveness"] * (1 + 1e-9)
    assert refined["invasiveness"] <= refined["naive"]["invasiveness"] * (1 + 1e-9)
    assert refined["invasiveness"] == pytest.approx(refined["profile"]["invasiveness"][-1])


def test_time_weight_trades_invasiveness_for_time(client, blob_id):
    robot = {"min_speed": 0.1, "max_speed": 1.5}
    lam = 2.0
    slow = plan(client, blob_id, start=[1, 5], goal=[9, 5], robot=robot)
    fast = plan(client, blob_id, start=[1, 5], goal=[9, 5], robot=robot, time_weight=lam)
    assert fast["objective"] == pytest.approx(fast["invasiveness"] + lam * fast["duration"])
    assert fast["duration"] <= slow["duration"] * (1 + 1e-9)
    speed = np.asarray(fast["profile"]["speed"])
    assert np.all(speed <= robot["max_speed"] + 1e-9)
    assert np.all(speed >= robot["min_speed"] - 1e-9)


def test_plan_respects_speed_limits(client, vortex_id):
    robot = {"min_speed": 0.3, "max_speed": 0.6}
    out = plan(client, vortex_id, robot=robot)
    speed = np.asarray(out["profile"]["speed"])
    assert np.all((speed >= 0.3 - 1e-9) & (speed <= 0.6 + 1e-9))


# -- batch ----------------------------------------------------------------------------------
@pytest.mark.parametrize("profile", [{"max_points": 7}, {"spacing": 0.5},
                                     {"spacing": 1e-4, "max_points": 50}, True, False])
def test_a_profile_at_any_resolution_keeps_the_same_totals(client, vortex_id, profile):
    start, goal = [1.0, 2.0], [9.0, 8.5]
    dense = plan(client, vortex_id, start=start, goal=goal, profile={"max_points": 10000})
    out = plan(client, vortex_id, start=start, goal=goal, profile=profile)
    for key in ("invasiveness", "objective", "length", "duration", "naive", "path"):
        assert out[key] == dense[key], key
    if profile is False:
        assert out.get("profile") is None
        return
    p, full = out["profile"], dense["profile"]
    count = len(p["s"])
    limit = 200 if profile is True else profile.get("max_points", 10000)
    assert 2 <= count <= limit
    # Samples of the dense profile: exact partial integrals, the totals at the end.
    dense_rows = set(zip(*(full[k] for k in PROFILE_KEYS)))
    assert all(row in dense_rows for row in zip(*(p[k] for k in PROFILE_KEYS)))
    assert p["invasiveness"][-1] == full["invasiveness"][-1] and p["t"][-1] == full["t"][-1]
    assert [p["x"][0], p["y"][0]] == start and [p["x"][-1], p["y"][-1]] == goal
    if profile == {"spacing": 0.5}:
        assert count == pytest.approx(out["length"] / 0.5 + 1, abs=2)


def test_the_default_profile_is_small_and_a_bad_one_names_its_field(client, vortex_id):
    out = plan(client, vortex_id, start=[1.0, 2.0], goal=[9.0, 8.5])
    assert 2 <= len(out["profile"]["s"]) <= 200
    r = client.post(f"/v1/fields/{vortex_id}/plan",
                    json=plan_body(start=[1, 2], goal=[9, 8.5], profile={"max_points": 1}))
    assert_problem(r, 422, pointer="/profile/max_points")
    r = client.post(f"/v1/fields/{vortex_id}/plan",
                    json=plan_body(start=[1, 2], goal=[9, 8.5], profile={"spacing": 0}))
    assert_problem(r, 422, pointer="/profile/spacing")


def test_batch_items_carry_profiles_when_asked(client, vortex_id):
    pairs = [{"start": [1, 2], "goal": [9, 8.5]}, {"start": [2, 2], "goal": [8, 8]}]
    r = client.post(f"/v1/fields/{vortex_id}/plans", json={
        "pairs": pairs, "roadmap": {"samples": SAMPLES}, "profile": {"max_points": 9}})
    assert r.status_code == 200, r.text
    for item in r.json()["results"]:
        assert 2 <= len(item["plan"]["profile"]["s"]) <= 9


def test_batch_gives_each_pair_its_own_status(client, walled_id):
    pairs = [{"start": LEFT_A, "goal": LEFT_B},      # fine
             {"start": LEFT_A, "goal": RIGHT_B},     # across the wall
             {"start": [-1, 1], "goal": LEFT_B},     # out of bounds
             {"start": RIGHT_A, "goal": RIGHT_B},    # fine
             {"start": LEFT_B, "goal": [5.0, 5.0]}]  # inside the wall
    r = client.post(f"/v1/fields/{walled_id}/plans",
                    json={"pairs": pairs, "roadmap": {"samples": SAMPLES}})
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    assert [item["status"] for item in results] == [200, 422, 422, 200, 422]
    for item, pair in zip(results, pairs):
        if item["status"] == 200:
            assert item["plan"]["path"][0] == pair["start"]
            assert item["plan"]["path"][-1] == pair["goal"]
            assert "profile" not in item["plan"]  # include_profile defaults to false
            assert item.get("problem") is None
        else:
            problem = item["problem"]
            assert problem["status"] == item["status"]
            for key in ("type", "title", "detail", "code"):
                assert problem[key]
    assert results[1]["problem"]["code"] == "no_path"
    assert results[1]["problem"]["pointer"] in ("/pairs/1/start", "/pairs/1/goal")
    assert results[2]["problem"]["code"] == "out_of_bounds"
    assert results[2]["problem"]["pointer"] == "/pairs/2/start"
    assert results[4]["problem"]["code"] == "blocked_point"
    assert results[4]["problem"]["pointer"] == "/pairs/4/goal"


def test_batch_plans_equal_single_plans(client, vortex_id):
    pairs = [([1, 1], [9, 9]), ([2, 8], [9, 9]), ([8, 2], [1, 5])]
    r = client.post(f"/v1/fields/{vortex_id}/plans", json={
        "pairs": [{"start": s, "goal": g} for s, g in pairs], "include_profile": True,
        "roadmap": {"samples": SAMPLES}})
    assert r.status_code == 200, r.text
    for item, (s, g) in zip(r.json()["results"], pairs):
        assert item["status"] == 200
        single = plan(client, vortex_id, start=s, goal=g)
        got = item["plan"]
        assert set(got["profile"]) == set(PROFILE_KEYS)
        assert got["roadmap"]["id"] == single["roadmap"]["id"]
        for key in ("invasiveness", "length", "duration"):
            assert close(got[key], single[key]), (key, got[key], single[key])


def test_a_bad_batch_roadmap_fails_the_whole_request(client, block_id):
    body = {"pairs": [{"start": [1, 1], "goal": [9, 9]}], "roadmap": {"samples": SAMPLES,
                                                                      "clearance": 100}}
    assert_problem(client.post(f"/v1/fields/{block_id}/plans", json=body), 422,
                   "invalid_parameter", "/roadmap/clearance")


# -- matrix ---------------------------------------------------------------------------------
def matrix(client, field_id, starts, goals, **kw):
    body = {"starts": starts, "goals": goals, "roadmap": {"samples": SAMPLES}} | kw
    r = client.post(f"/v1/fields/{field_id}/matrix", json=body)
    assert r.status_code == 200, r.text
    return r.json()


def test_matrix_is_starts_by_goals_with_null_across_a_wall(client, walled_id):
    starts = [LEFT_A, RIGHT_A, [3.0, 5.0]]
    goals = [LEFT_B, RIGHT_B]
    m = matrix(client, walled_id, starts, goals)
    for key in ("invasiveness", "objective", "duration", "length"):
        assert len(m[key]) == len(starts)
        assert all(len(row) == len(goals) for row in m[key])
    left = {0, 2}
    for i in range(len(starts)):
        for j in range(len(goals)):
            reachable = (i in left) == (j == 0)
            for key in ("invasiveness", "objective", "duration", "length"):
                value = m[key][i][j]
                assert (value is not None) == reachable, (key, i, j, value)
            if reachable:
                assert m["length"][i][j] >= math.dist(starts[i], goals[j]) - 1e-9
                assert m["invasiveness"][i][j] > 0


def assert_matrix_equals_plans(client, field_id, starts, goals, **options):
    m = matrix(client, field_id, starts, goals, **options)
    for i, s in enumerate(starts):
        for j, g in enumerate(goals):
            # Cells are the roadmap paths' figures: those of unrefined plans; a (default)
            # refined plan is never above its cell.
            single = plan(client, field_id, start=s, goal=g, refine=False, **options)
            for key in ("invasiveness", "objective", "duration", "length"):
                assert close(m[key][i][j], single[key]), (key, i, j, m[key][i][j], single[key])
            refined = plan(client, field_id, start=s, goal=g, **options)
            assert refined["refined"] is True
            assert refined["objective"] <= m["objective"][i][j] * (1 + 1e-9)


@pytest.fixture
def fine_blob_id(client) -> str:
    """The blob on a 21 x 21 grid (0.5 m spacing)."""
    return upload(client, field_body("blob", (21, 21)))


def test_matrix_equals_per_pair_plans(client, fine_blob_id):
    assert_matrix_equals_plans(client, fine_blob_id, [[1, 1], [2, 8], [8, 2]],
                               [[9, 9], [5, 1]])


def test_matrix_equals_per_pair_plans_with_a_time_weight(client, fine_blob_id):
    assert_matrix_equals_plans(client, fine_blob_id, [[1, 1], [8, 2]], [[9, 9], [2, 8]],
                               robot={"max_speed": 1.2}, time_weight=0.5)


def test_matrix_equals_per_pair_plans_in_a_flowing_crowd(client, vortex_id):
    assert_matrix_equals_plans(client, vortex_id, [[1, 1], [2, 8], [8, 2]], [[9, 9], [5, 1]])


def test_matrix_grows_one_tree_per_distinct_goal(client, vortex_id):
    starts = [[1, 1], [2, 8], [8, 2], [3, 3]]
    goals = [[9, 9], [5, 1], [9, 9]]  # two distinct goals, fewer than the starts
    first = matrix(client, vortex_id, starts, goals)
    assert first["trees_grown"] == 2
    assert first["invasiveness"][0][0] == first["invasiveness"][0][2]  # same goal twice
    again = matrix(client, vortex_id, starts, goals)
    assert again["trees_grown"] == 0  # every tree is cached now
    assert again["invasiveness"] == first["invasiveness"]


def test_matrix_returns_only_the_requested_annotations(client, walled_id):
    starts, goals = [LEFT_A, RIGHT_A], [LEFT_B, RIGHT_B]
    full = matrix(client, walled_id, starts, goals)
    assert {"invasiveness", "objective", "duration", "length"} <= set(full)
    part = matrix(client, walled_id, starts, goals, annotations=["duration", "length"])
    assert {"duration", "length", "trees_grown", "problems", "roadmap"} == set(part)
    assert part["duration"] == full["duration"] and part["length"] == full["length"]
    assert part["duration"][0][1] is None  # null across the wall, as in the full answer
    one = matrix(client, walled_id, starts, goals, annotations=["objective", "objective"])
    assert one["objective"] == full["objective"] and "invasiveness" not in one


@pytest.mark.parametrize("precision", [0, 2, 5])
def test_matrix_precision_rounds_every_figure(client, vortex_id, precision):
    starts, goals = [[1, 1], [2, 8], [8, 2]], [[9, 9], [5, 1]]
    full = matrix(client, vortex_id, starts, goals)
    r = client.post(f"/v1/fields/{vortex_id}/matrix", json={
        "starts": starts, "goals": goals, "roadmap": {"samples": SAMPLES},
        "precision": precision})
    assert r.status_code == 200, r.text
    rounded = r.json()
    for key in ("invasiveness", "objective", "duration", "length"):
        for got_row, full_row in zip(rounded[key], full[key]):
            for got, value in zip(got_row, full_row):
                assert got == round(got, precision)  # at most that many decimals
                assert abs(got - value) <= 0.5 * 10.0 ** -precision * (1 + 1e-9)
    assert len(r.content) < len(client.post(f"/v1/fields/{vortex_id}/matrix", json={
        "starts": starts, "goals": goals, "roadmap": {"samples": SAMPLES}}).content)


@pytest.mark.parametrize("body", [{"annotations": []}, {"annotations": ["speed"]},
                                  {"precision": -1}, {"precision": 16},
                                  {"precision": 1.5}])
def test_matrix_options_out_of_range_are_422(client, vortex_id, body):
    r = client.post(f"/v1/fields/{vortex_id}/matrix", json={
        "starts": [[1, 1]], "goals": [[9, 9]], "roadmap": {"samples": SAMPLES}} | body)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")


def test_matrix_grows_one_tree_per_distinct_start_when_fewer(client, vortex_id):
    m = matrix(client, vortex_id, [[1, 1]], [[9, 9], [5, 1], [2, 8]])
    assert m["trees_grown"] == 1


def test_matrix_diagonal_of_identical_points_is_zero(client, blob_id):
    pts = [[1, 1], [8, 3]]
    m = matrix(client, blob_id, pts, pts)
    for i in range(2):
        assert m["invasiveness"][i][i] == 0 and m["length"][i][i] == 0
    assert m["invasiveness"][0][1] > 0


# -- tree -----------------------------------------------------------------------------------
def tree(client, field_id, root, direction="from_root", **kw):
    body = {"root": root, "direction": direction, "roadmap": {"samples": SAMPLES}} | kw
    r = client.post(f"/v1/fields/{field_id}/tree", json=body)
    assert r.status_code == 200, r.text
    return r.json()


def chain_to_root(parent: list[int], vertex: int) -> list[int]:
    """Vertices from ``vertex`` to the root by parents; fails on a cycle."""
    chain = [vertex]
    while parent[chain[-1]] != -1:
        chain.append(parent[chain[-1]])
        assert len(chain) <= len(parent), "parents form a cycle"
    return chain


@pytest.mark.parametrize("direction", ["from_root", "to_root"])
def test_tree_is_a_tree_rooted_at_the_last_point(client, vortex_id, direction):
    root = [2.0, 3.0]
    t = tree(client, vortex_id, root, direction)
    n = t["roadmap"]["vertices"] + 1
    assert t["direction"] == direction and t["root"] == root
    for key in ("points", "parent", "cost", "cost_per_metre"):
        assert len(t[key]) == n, key
    assert t["points"][-1] == root
    assert t["parent"][-1] == -1 and t["cost"][-1] == 0 and t["cost_per_metre"][-1] is None
    parent, cost = t["parent"], t["cost"]
    for v in range(n - 1):
        assert cost[v] is not None, "an open field is connected"
        chain = chain_to_root(parent, v)
        assert chain[-1] == n - 1  # every vertex reaches the root
        costs = [cost[u] for u in chain]
        assert all(a >= b - 1e-12 for a, b in itertools.pairwise(costs))  # costs fall to 0
        p = parent[v]
        arc = math.dist(t["points"][v], t["points"][p])
        if arc > 0:
            assert t["cost_per_metre"][v] == pytest.approx((cost[v] - cost[p]) / arc)


def test_tree_across_a_wall_leaves_the_far_side_unreached(client, walled_id):
    t = tree(client, walled_id, LEFT_A)
    root = len(t["points"]) - 1
    reached = unreached = 0
    for v, (x, _) in enumerate(t["points"][:-1]):
        if x > 5.2:
            assert t["cost"][v] is None and t["parent"][v] == -1
            unreached += 1
        elif t["cost"][v] is not None:
            assert chain_to_root(t["parent"], v)[-1] == root
            reached += 1
    assert reached > 0 and unreached > 0


def test_to_root_tree_costs_are_costs_to_go(client, fine_blob_id):
    goal = [9.0, 9.0]
    t = tree(client, fine_blob_id, goal, "to_root")
    for v in (0, 17, 123):
        start = t["points"][v]
        single = plan(client, fine_blob_id, start=start, goal=goal)
        # The plan may also take the direct segment, so it is never worse than the tree.
        assert single["objective"] <= t["cost"][v] * (1 + 5e-3) + 1e-9


# -- point query ----------------------------------------------------------------------------
def test_point_query_at_nodes_returns_the_uploaded_values(client, vortex_id):
    g = grids("vortex")
    nodes = [(3, 4), (7, 2), (5, 5), (0, 0), (10, 10), (2, 9)]  # (row i, column j)
    points = [[float(j), float(i)] for i, j in nodes]  # node (i, j) at x = j, y = i
    r = client.post(f"/v1/fields/{vortex_id}/invasiveness", json={"points": points})
    assert r.status_code == 200, r.text
    out = r.json()
    for k, (i, j) in enumerate(nodes):
        assert out["density"][k] == pytest.approx(g["density"][i, j], rel=1e-12, abs=1e-15)
        assert out["velocity"][k] == pytest.approx([g["velocity_x"][i, j], g["velocity_y"][i, j]],
                                                   rel=1e-12, abs=1e-15)
        assert out["variance"][k] == pytest.approx(g["variance"][i, j], rel=1e-12, abs=1e-15)


def test_point_query_interpolates_bilinearly(client, blob_id):
    g = grids("blob")["density"]
    out = client.post(f"/v1/fields/{blob_id}/invasiveness",
                      json={"points": [[3.5, 4.0], [3.0, 4.5], [3.5, 4.5]]}).json()
    assert out["density"][0] == pytest.approx((g[4, 3] + g[4, 4]) / 2)
    assert out["density"][1] == pytest.approx((g[4, 3] + g[5, 3]) / 2)
    assert out["density"][2] == pytest.approx((g[4, 3] + g[4, 4] + g[5, 3] + g[5, 4]) / 4)


def test_invasiveness_rate_is_rho_times_relative_speed_squared_plus_variance(client, vortex_id):
    points = [[1.0, 1.0], [2.5, 7.25], [6.1, 4.9], [9.0, 3.0]]
    velocities = [[0.5, 0.0], [0.0, -1.0], [0.3, 0.4], [0.0, 0.0]]
    out = client.post(f"/v1/fields/{vortex_id}/invasiveness",
                      json={"points": points, "velocities": velocities}).json()
    for k, v in enumerate(velocities):
        rho, mu, s2 = out["density"][k], np.array(out["velocity"][k]), out["variance"][k]
        expected = rho * (np.sum((mu - np.array(v)) ** 2) + s2)
        assert out["invasiveness_rate"][k] == pytest.approx(expected, rel=1e-12)
    still = client.post(f"/v1/fields/{vortex_id}/invasiveness", json={"points": points}).json()
    for k in range(len(points)):
        rho, mu, s2 = still["density"][k], np.array(still["velocity"][k]), still["variance"][k]
        assert still["invasiveness_rate"][k] == pytest.approx(rho * (mu @ mu + s2), rel=1e-12)


@pytest.mark.parametrize("robot,lam", [({}, 0.0), ({"min_speed": 0.6}, 0.0),
                                       ({"max_speed": 0.55}, 0.0),
                                       ({"max_speed": 3.0}, 1.5)])
def test_optimal_speed_law(client, vortex_id, robot, lam):
    points = [[1.0, 1.0], [5.0, 5.0], [6.1, 4.9], [9.0, 3.0]]
    out = client.post(f"/v1/fields/{vortex_id}/invasiveness",
                      json={"points": points, "robot": robot, "time_weight": lam}).json()
    vmin = robot.get("min_speed", 0.05)
    vmax = robot.get("max_speed", math.inf)
    for k in range(len(points)):
        rho, mu, s2 = out["density"][k], np.array(out["velocity"][k]), out["variance"][k]
        free = math.sqrt(mu @ mu + s2 + lam / rho)
        assert out["optimal_speed"][k] == pytest.approx(min(max(free, vmin), vmax), rel=1e-12)


# -- roadmaps -------------------------------------------------------------------------------
def poll(client, href: str, until=("ready", "failed"), timeout: float = 60.0) -> list[dict]:
    """Statuses seen while polling ``href`` until one is in ``until`` (bounded)."""
    seen = []
    deadline = time.monotonic() + timeout
    while True:
        r = client.get(href)
        assert r.status_code == 200, r.text
        seen.append(r.json())
        if seen[-1]["status"] in until:
            return seen
        assert time.monotonic() < deadline, f"roadmap not done after {timeout} s: {seen[-1]}"
        time.sleep(0.02)


def test_explicit_roadmap_build(client, blob_id):
    spec = {"samples": 1500, "seed": 7}
    r = client.post(f"/v1/fields/{blob_id}/roadmaps", json=spec)
    assert r.status_code == 202, r.text
    job = r.json()
    href = job["href"]
    assert r.headers["location"] == href == f"/v1/fields/{blob_id}/roadmaps/{job['id']}"
    assert job["field_id"] == blob_id
    assert job["status"] in ("queued", "building", "ready")
    assert job["params"]["samples"] == 1500 and job["params"]["seed"] == 7

    seen = poll(client, href)
    assert {s["status"] for s in seen} <= {"queued", "building", "ready"}
    progress = [job["progress"]] + [s["progress"] for s in seen]
    assert all(0 <= p <= 1 for p in progress)
    assert progress == sorted(progress), "progress went backwards"
    ready = seen[-1]
    assert ready["status"] == "ready" and ready["progress"] == 1
    assert ready["id"] == job["id"] and ready["error"] is None
    assert ready["vertices"] == 1500 and ready["edges"] > 0 and ready["build_seconds"] >= 0

    again = client.post(f"/v1/fields/{blob_id}/roadmaps", json=spec)
    assert again.status_code == 200, again.text
    assert again.json()["status"] == "ready" and again.json()["id"] == job["id"]
    assert again.headers["location"] == href

    meta = client.get(f"/v1/fields/{blob_id}").json()
    assert job["id"] in [rm["id"] for rm in meta["roadmaps"]]
    listed = client.get(f"/v1/fields/{blob_id}/roadmaps").json()
    assert next(rm for rm in listed if rm["id"] == job["id"])["status"] == "ready"

    # Plans with the same parameters run on it without building again.
    builds = metric(client.get("/metrics").text, "crowdpath_roadmap_build_seconds_count")
    out = plan(client, blob_id, samples=1500, roadmap={"seed": 7})
    assert out["roadmap"]["id"] == job["id"]
    after = metric(client.get("/metrics").text, "crowdpath_roadmap_build_seconds_count")
    assert after == builds == 1


def test_roadmap_ids_depend_on_the_parameters_only(client, blob_id, vortex_id):
    a = client.post(f"/v1/fields/{blob_id}/roadmaps", json={"samples": 600}).json()["id"]
    b = client.post(f"/v1/fields/{blob_id}/roadmaps", json={"samples": 600}).json()["id"]
    c = client.post(f"/v1/fields/{blob_id}/roadmaps", json={"samples": 600, "seed": 1}).json()
    d = client.post(f"/v1/fields/{vortex_id}/roadmaps", json={"samples": 600}).json()
    assert a == b
    assert len({a, c["id"], d["id"]}) == 3
    for href in (f"/v1/fields/{blob_id}/roadmaps/{a}", c["href"], d["href"]):
        assert poll(client, href)[-1]["status"] == "ready"


def test_roadmap_of_another_field_is_not_found_there(client, blob_id, vortex_id):
    job = client.post(f"/v1/fields/{blob_id}/roadmaps", json={"samples": 600}).json()
    poll(client, job["href"])
    assert_problem(client.get(f"/v1/fields/{vortex_id}/roadmaps/{job['id']}"), 404, "not_found")


def test_a_failed_build_reports_its_problem(client, block_id):
    r = client.post(f"/v1/fields/{block_id}/roadmaps", json={"samples": 600, "clearance": 100})
    assert r.status_code == 202, r.text
    final = poll(client, r.json()["href"])[-1]
    assert final["status"] == "failed"
    error = final["error"]
    assert error["code"] == "invalid_parameter" and error["status"] == 422
    assert "clearance" in error["detail"]


def test_a_failed_build_points_at_the_parameter(client, block_id):
    r = client.post(f"/v1/fields/{block_id}/roadmaps", json={"samples": 600, "clearance": 100})
    final = poll(client, r.json()["href"])[-1]
    assert final["error"]["pointer"] == "/clearance"


def test_concurrent_plans_share_one_roadmap_build(client, vortex_id):
    cache = client.app.state.runtime.cache.roadmaps
    misses = cache.stats().misses
    threads = 4
    barrier = threading.Barrier(threads)
    results: list = [None] * threads

    def work(k: int) -> None:
        barrier.wait()
        results[k] = client.post(f"/v1/fields/{vortex_id}/plan",
                                 json=plan_body(samples=1500, start=[1, 1 + k], goal=[9, 9]))

    workers = [threading.Thread(target=work, args=(k,)) for k in range(threads)]
    for w in workers:
        w.start()
    for w in workers:
        w.join(120)
    assert all(r is not None and r.status_code == 200 for r in results), results
    assert len({r.json()["roadmap"]["id"] for r in results}) == 1
    assert cache.stats().misses == misses + 1
    text = client.get("/metrics").text
    assert metric(text, "crowdpath_roadmap_build_seconds_count") == 1
    assert metric(text, "crowdpath_cache_misses", cache="roadmaps") == misses + 1


def test_deleting_a_field_forgets_its_roadmaps(client, blob_id):
    plan(client, blob_id)
    runtime = client.app.state.runtime
    assert runtime.cache.roadmaps.stats().entries == 1
    assert client.delete(f"/v1/fields/{blob_id}").status_code == 204
    assert runtime.cache.roadmaps.stats().entries == 0


# -- operations -----------------------------------------------------------------------------
def test_healthz_and_readyz(client):
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json() == {"status": "ready"}


def test_readyz_is_503_when_the_store_is_down(client):
    client.app.state.runtime.store.close()
    assert_problem(client.get("/readyz"), 503, "not_ready")
    assert client.get("/healthz").status_code == 200  # alive, just not ready


def test_metrics_count_requests_by_route_template(client, blob_id):
    plan(client, blob_id)
    plan(client, blob_id)
    client.get("/v1/fields/nope")
    r = client.get("/metrics")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/plain")
    text = r.text
    assert "crowdpath_request_seconds" in text and "crowdpath_cache_hits" in text
    route = "/v1/fields/{field_id}/plan"
    assert metric(text, "crowdpath_request_seconds_count", route=route, status="200",
                  method="POST") == 2
    assert metric(text, "crowdpath_request_seconds_count", route="/v1/fields/{field_id}",
                  status="404") == 1
    assert blob_id not in text  # ids never become label values
    assert metric(text, "crowdpath_cache_misses", cache="roadmaps") == 1
    assert metric(text, "crowdpath_cache_hits", cache="roadmaps") >= 1
    assert metric(text, "crowdpath_roadmap_vertices_count") == 1
    assert metric(text, "crowdpath_roadmap_vertices_sum") == SAMPLES


def test_each_app_has_its_own_metrics(make_client):
    one, two = make_client(), make_client()
    fid = upload(one, field_body("blob"))
    plan(one, fid)
    text = two.get("/metrics").text
    assert metric(text, "crowdpath_request_seconds_count", route="/v1/fields/{field_id}/plan") == 0


def test_an_unexpected_error_is_a_500_problem_that_reveals_nothing(client, blob_id, allow_5xx,
                                                                  monkeypatch):
    def broken(tenant, field_id):
        raise RuntimeError("secret internals: /var/lib/crowdpath/db password=hunter2")

    monkeypatch.setattr(client.app.state.runtime.raw_store, "get_summary", broken)
    p = assert_problem(client.get(f"/v1/fields/{blob_id}"), 500, "internal_error")
    assert "secret" not in p["detail"] and "hunter2" not in str(p)


def test_5xx_answers_are_counted_in_the_request_metrics(client, blob_id, monkeypatch,
                                                        allow_5xx):
    def broken(tenant, field_id):
        raise RuntimeError("store failure")

    monkeypatch.setattr(client.app.state.runtime.raw_store, "get_summary", broken)
    assert client.get(f"/v1/fields/{blob_id}").status_code == 500
    monkeypatch.undo()
    text = client.get("/metrics").text
    assert metric(text, "crowdpath_request_seconds_count", route="/v1/fields/{field_id}",
                  status="500") == 1


# -- roadmap edge budget --------------------------------------------------------------------
WIDE = {"samples": 3000, "radius_factor": 10.0}  # ~4.5 M expected edges (the complete graph)


def test_a_roadmap_over_the_edge_budget_is_refused_before_any_work(make_client, monkeypatch):
    """Any key may ask for a plan: a huge radius_factor must not start a build that runs
    the machine out of memory. The 413 names the limit and the parameter to lower."""
    import service.roadmaps

    client = make_client(max_roadmap_edges=1_000_000)
    field_id = upload(client, field_body("blob"))
    builds = []
    real_build = service.roadmaps.build_roadmap
    monkeypatch.setattr(service.roadmaps, "build_roadmap",
                        lambda *args, **kw: builds.append(args) or real_build(*args, **kw))
    for path, body in ((f"/v1/fields/{field_id}/plan", plan_body(roadmap=WIDE)),
                       (f"/v1/fields/{field_id}/plans",
                        {"pairs": [{"start": [1, 1], "goal": [9, 9]}], "roadmap": WIDE}),
                       (f"/v1/fields/{field_id}/tree", {"root": [1, 1], "roadmap": WIDE})):
        problem = assert_problem(client.post(path, json=body), 413, "limit_exceeded",
                                 "/roadmap/radius_factor")
        assert problem["limit"] == "roadmap edges (expected)"
        assert problem["maximum"] == 1_000_000 and problem["actual"] > 1_000_000
        assert "radius_factor" in problem["detail"]
    problem = assert_problem(client.post(f"/v1/fields/{field_id}/roadmaps", json=WIDE), 413,
                             "limit_exceeded", "/radius_factor")
    assert problem["limit"] == "roadmap edges (expected)"
    assert builds == []
    assert client.get(f"/v1/fields/{field_id}/roadmaps").json() == []  # no job, nothing stored
    assert plan(client, field_id)["roadmap"]["edges"] > 0  # a roadmap within budget builds
    assert len(builds) == 1  # through the function watched, so the empty list above means it


def test_the_default_edge_budget_fits_the_default_and_benchmark_roadmaps():
    from core import expected_edges
    from service.settings import Settings

    budget = Settings().max_roadmap_edges
    assert expected_edges(Settings().default_samples) < budget / 10
    assert expected_edges(100_000) < 0.75 * budget  # the benchmarks' largest, default factor
    assert expected_edges(100_000, "k_nearest") < 0.8 * budget
    assert expected_edges(5000, "radius", 10.0) > budget  # the review's 7 M-edge request


# -- request bodies: limits before validation, large bodies parsed off the event loop ---------
def test_a_batch_over_max_batch_is_413_before_its_pairs_are_validated(client, blob_id):
    """Seven pairs, each invalid: the count is refused first, no list of errors is built."""
    r = client.post(f"/v1/fields/{blob_id}/plans", json={"pairs": ["not a pair"] * 7})
    p = assert_problem(r, 413, "limit_exceeded", "/pairs")
    assert p["maximum"] == 6 and p["actual"] == 7


def test_points_over_max_points_are_413_before_they_are_validated(client, blob_id):
    r = client.post(f"/v1/fields/{blob_id}/invasiveness", json={"points": [None] * 51})
    assert_problem(r, 413, "limit_exceeded", "/points")


def test_a_matrix_over_max_matrix_cells_is_413_before_validation(client, blob_id):
    r = client.post(f"/v1/fields/{blob_id}/matrix", json={"starts": [0] * 6, "goals": [0] * 6})
    p = assert_problem(r, 413, "limit_exceeded", "/starts")
    assert p["actual"] == 36


BODY_ROUTES = [("plan", plan_body()), ("plans", {"pairs": [{"start": [1, 1], "goal": [9, 9]}],
                                                 "roadmap": {"samples": SAMPLES}}),
               ("matrix", {"starts": [[1, 1]], "goals": [[9, 9]],
                           "roadmap": {"samples": SAMPLES}}),
               ("tree", {"root": [1, 1], "roadmap": {"samples": SAMPLES}}),
               ("invasiveness", {"points": [[1, 1]]}), ("roadmaps", {"samples": SAMPLES})]


@pytest.mark.parametrize("route, body", BODY_ROUTES)
def test_the_loop_answers_while_a_large_body_is_parsed(client, blob_id, monkeypatch, route,
                                                       body):
    """A body over INLINE_BODY_BYTES is parsed in a worker thread: /healthz (answered on the
    event loop) is answered while the parse is held, which could not happen if the parse ran
    on the loop. Ordering only, no timing. (This proves where the parse runs, not that the
    loop stays fast meanwhile: orjson holds the GIL for the whole of one document.)"""
    from service.routes import common
    events: list[str] = []
    release = threading.Event()
    real_parse = common.parse_body

    def held_parse(*args):
        events.append("parse started")
        release.wait(30)
        events.append("parse finished")
        return real_parse(*args)

    monkeypatch.setattr(common, "parse_body", held_parse)
    import json
    padded = b" " * (common.INLINE_BODY_BYTES + 1) + json.dumps(body).encode()
    answers = []
    poster = threading.Thread(target=lambda: answers.append(client.post(
        f"/v1/fields/{blob_id}/{route}", content=padded,
        headers={"content-type": "application/json"})))
    poster.start()
    for _ in range(3000):
        if events:
            break
        time.sleep(0.01)
    assert events == ["parse started"]
    assert client.get("/healthz").status_code == 200
    events.append("healthz answered")
    release.set()
    poster.join(60)
    assert events == ["parse started", "healthz answered", "parse finished"]
    assert answers and answers[0].status_code in (200, 202), answers[0].text


def test_small_bodies_are_parsed_inline(client, blob_id, monkeypatch):
    """Below INLINE_BODY_BYTES the parse stays on the loop (a warm plan never leaves it)."""
    import asyncio

    from service.routes import common
    on_loop = []
    real_parse = common.parse_body

    def recording_parse(*args):
        try:
            asyncio.get_running_loop()
            on_loop.append(True)
        except RuntimeError:
            on_loop.append(False)
        return real_parse(*args)

    monkeypatch.setattr(common, "parse_body", recording_parse)
    plan(client, blob_id)
    assert on_loop == [True]


# -- CPU work of the routes runs off the event loop -------------------------------------------
@pytest.fixture
def rendered_on_loop(monkeypatch) -> list[str]:
    """The paths whose JSON answers were serialised on the event loop."""
    from service.routes import common
    seen: list[str] = []
    real_render = common.JSONResponse.render

    def recording_render(self, content):
        if on_event_loop():
            seen.append("on the loop")
        return real_render(self, content)

    monkeypatch.setattr(common.JSONResponse, "render", recording_render)
    return seen


@pytest.mark.parametrize("route, body", [
    ("plans", {"pairs": [{"start": [1, 1], "goal": [9, 9]}] * 3, "include_profile": True,
               "roadmap": {"samples": SAMPLES}}),
    ("matrix", {"starts": [[1, 1], [2, 2]], "goals": [[9, 9]], "roadmap": {"samples": SAMPLES}}),
    ("tree", {"root": [1, 1], "roadmap": {"samples": SAMPLES}}),
    ("plan", plan_body(refine=True)),
])
def test_answers_of_heavy_routes_are_serialised_off_the_loop(client, blob_id, rendered_on_loop,
                                                             route, body):
    r = client.post(f"/v1/fields/{blob_id}/{route}", json=body)
    assert r.status_code == 200, r.text
    assert rendered_on_loop == []


def test_an_uploaded_field_is_recorded_off_the_loop(client, monkeypatch):
    """Turning obstacles into GeoJSON for the store takes ~0.5 s at 200 000 vertices."""
    from service.routes import fields
    on_loop: list[bool] = []
    real_record = fields.field_record

    def recording_record(*args):
        on_loop.append(on_event_loop())
        return real_record(*args)

    monkeypatch.setattr(fields, "field_record", recording_record)
    assert client.post("/v1/fields", json=field_body("vortex")).status_code == 201
    assert on_loop == [False]


@pytest.mark.parametrize("route, lists", [("plans", 2 * LIMITS["max_batch"]),
                                          ("matrix", LIMITS["max_matrix_cells"] + 1),
                                          ("invasiveness", 2 * LIMITS["max_points"]),
                                          ("plan", 0), ("tree", 0)])
def test_a_body_over_its_routes_list_budget_is_413_before_any_parsing(client, blob_id,
                                                                       monkeypatch, route,
                                                                       lists):
    """orjson holds the GIL for a whole document, so a huge body with a valid key would stall
    the loop while it parses: each route refuses a body larger than its lists can need
    before parsing any of it."""
    from service.routes import common

    parsed, real_parse = [], common.parse_body

    def counted(*args):
        parsed.append(args)
        return real_parse(*args)

    monkeypatch.setattr(common, "parse_body", counted)
    budget = common.body_budget(lists)
    body = b"{" + b" " * budget + b"}"
    problem = assert_problem(client.post(f"/v1/fields/{blob_id}/{route}", content=body,
                                         headers={"content-type": "application/json"}),
                             413, "limit_exceeded")
    assert problem["maximum"] == budget and parsed == []
    fits = client.post(f"/v1/fields/{blob_id}/{route}", content=b"{" + b" " * (budget - 2)
                       + b"}", headers={"content-type": "application/json"})
    assert fits.status_code != 413 and len(parsed) == 1


def test_a_roadmap_the_store_cannot_write_still_answers_its_plan(make_client, caplog):
    """A built roadmap is stored after the plan's answer; a write that fails (a full disk)
    is logged and counted, never the plan's failure, and the roadmap serves from memory."""
    client = make_client()
    fid = upload(client, field_body("blob"))
    runtime = client.app.state.runtime

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    runtime.raw_store.put_roadmap = full_disk
    first = client.post(f"/v1/fields/{fid}/plan", json=plan_body())
    assert first.status_code == 200, first.text
    assert runtime.flush(60)
    assert "could not store roadmap" in caplog.text and "No space left" in caplog.text
    assert metric(client.get("/metrics").text, "crowdpath_roadmap_store_failures_total") == 1
    again = client.post(f"/v1/fields/{fid}/plan", json=plan_body(start=(2.0, 1.0)))
    assert again.status_code == 200, again.text
    assert metric(client.get("/metrics").text, "crowdpath_roadmap_build_seconds_count") == 1


@pytest.mark.parametrize("cap", [None, 1.01])
def test_a_naive_answer_is_the_social_answers_baseline_and_never_longer(client, cap):
    # The review's case (issue 43): a crowd walking east round a box; the naive answer was
    # 7.155 m against the social 6.957 m, and the two answers' naive members disagreed.
    from tests.service.conftest import rectangle

    field_id = upload(client, field_body("uniform", obstacles=rectangle(4, 2, 6, 8)))
    options = {"start": (8.013, 4.68), "goal": (2.823, 2.95), "samples": 800,
               "roadmap": {"seed": 3}, "robot": {"max_speed": 1.2}, "time_weight": 0.5}
    if cap is not None:
        options["max_detour"] = cap
    social = plan(client, field_id, planner="social", **options)
    naive = plan(client, field_id, planner="naive", **options)
    assert naive["length"] <= social["length"]
    assert naive["naive"] == social["naive"]
    assert naive["length"] == social["naive"]["length"]
    assert social["naive"]["length"] <= social["length"]
    if cap is not None:
        assert 1.0 <= social["detour"]["detour"] <= cap
