"""Matrices with unusable points: null rows and columns, a problem per point, the rest computed.

A start or goal outside the bounds, inside an obstacle or seeing no roadmap vertex leaves its
row (or column) null and is listed in ``problems`` with the problem detail a plan from or to
it answers; every other cell is what it would be without that point, and equals its single
plan. Only when every start or every goal is unusable is the matrix a 422.
"""

from __future__ import annotations

import pytest

from tests.service.conftest import BLOCK, SAMPLES, assert_problem, field_body, upload

FIGURES = ("invasiveness", "objective", "duration", "length")
INSIDE_BLOCK, OUTSIDE = [5.0, 5.0], [-3.0, 4.0]


def matrix(client, field_id, starts, goals, status=200, **kw):
    body = {"starts": starts, "goals": goals, "roadmap": {"samples": SAMPLES}} | kw
    r = client.post(f"/v1/fields/{field_id}/matrix", json=body)
    assert r.status_code == status, r.text
    return r


@pytest.fixture
def field_id(client) -> str:
    return upload(client, field_body("vortex", obstacles=BLOCK))


def test_unusable_points_are_null_rows_and_columns_with_their_problems(client, field_id):
    starts = [[1, 1], INSIDE_BLOCK, [2, 8], OUTSIDE, [8, 2]]
    goals = [[9, 9], OUTSIDE, [1, 9], [9, 1]]
    m = matrix(client, field_id, starts, goals).json()
    assert [(p["side"], p["index"], p["problem"]["code"], p["problem"]["pointer"])
            for p in m["problems"]] == [
        ("starts", 1, "blocked_point", "/starts/1"),
        ("starts", 3, "out_of_bounds", "/starts/3"),
        ("goals", 1, "out_of_bounds", "/goals/1")]
    for p in m["problems"]:
        problem = p["problem"]
        assert problem["status"] == 422 and problem["type"].endswith(problem["code"])
        assert problem["detail"] and problem["title"]
    bad_rows, bad_cols = {1, 3}, {1}
    for key in FIGURES:
        for i in range(len(starts)):
            for j in range(len(goals)):
                unusable = i in bad_rows or j in bad_cols
                assert (m[key][i][j] is None) == unusable, (key, i, j, m[key][i][j])

    # The other cells are exactly those of the matrix without the unusable points...
    good_rows = [i for i in range(len(starts)) if i not in bad_rows]
    good_cols = [j for j in range(len(goals)) if j not in bad_cols]
    clean = matrix(client, field_id, [starts[i] for i in good_rows],
                   [goals[j] for j in good_cols]).json()
    assert clean["problems"] == []
    for key in FIGURES:
        assert [[m[key][i][j] for j in good_cols] for i in good_rows] == clean[key]
    # ... and those of single (unrefined) plans, whose problems are the ones listed.
    for i in good_rows:
        for j in good_cols:
            r = client.post(f"/v1/fields/{field_id}/plan", json={
                "start": starts[i], "goal": goals[j], "refine": False,
                "roadmap": {"samples": SAMPLES}})
            assert r.status_code == 200, r.text
            for key in FIGURES:
                assert m[key][i][j] == pytest.approx(r.json()[key], rel=1e-9, abs=1e-12)
    single = client.post(f"/v1/fields/{field_id}/plan", json={
        "start": INSIDE_BLOCK, "goal": [9, 9], "roadmap": {"samples": SAMPLES}})
    assert_problem(single, 422, "blocked_point", "/start")


def test_a_point_that_sees_no_roadmap_vertex_is_listed_as_no_connection(client):
    # A walled courtyard of 10 cm x 10 cm: free, but no roadmap vertex lands in it.
    outer = [[1, 1], [3, 1], [3, 3], [1, 3], [1, 1]]
    hole = [[1.95, 1.95], [1.95, 2.05], [2.05, 2.05], [2.05, 1.95], [1.95, 1.95]]
    fid = upload(client, field_body("vortex", obstacles={"type": "Polygon",
                                                         "coordinates": [outer, hole]}))
    m = matrix(client, fid, [[5, 8], [8, 5]], [[9, 9], [2.0, 2.0]]).json()
    assert [(p["side"], p["index"], p["problem"]["code"]) for p in m["problems"]] == [
        ("goals", 1, "no_connection")]
    assert [row[1] for row in m["objective"]] == [None, None]
    assert all(row[0] is not None for row in m["objective"])


def test_a_repeated_unusable_point_is_listed_at_each_index(client, field_id):
    m = matrix(client, field_id, [INSIDE_BLOCK, [1, 1], INSIDE_BLOCK], [[9, 9]]).json()
    assert [(p["index"], p["problem"]["pointer"]) for p in m["problems"]] == [
        (0, "/starts/0"), (2, "/starts/2")]
    assert [row[0] is None for row in m["duration"]] == [True, False, True]


@pytest.mark.parametrize("starts, goals, code, pointer", [
    ([INSIDE_BLOCK, OUTSIDE], [[9, 9], [1, 9]], "blocked_point", "/starts/0"),
    ([[1, 1], [2, 8]], [OUTSIDE, INSIDE_BLOCK, OUTSIDE], "out_of_bounds", "/goals/0"),
])
def test_every_start_or_every_goal_unusable_is_a_422_naming_the_first(client, field_id, starts,
                                                                      goals, code, pointer):
    assert_problem(matrix(client, field_id, starts, goals, status=422), 422, code, pointer)


def test_a_matrix_with_every_point_usable_lists_no_problems(client, field_id):
    m = matrix(client, field_id, [[1, 1]], [[9, 9]], annotations=["duration"]).json()
    assert m["problems"] == [] and m["duration"][0][0] > 0
