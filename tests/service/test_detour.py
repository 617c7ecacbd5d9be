"""max_detour through HTTP: the cap in plans and batches, its 422s, the service default."""

from __future__ import annotations

import pytest

from tests.service.conftest import assert_problem, field_body, plan_body, upload

START, GOAL = [1.0, 5.0], [9.0, 5.0]


@pytest.fixture
def blob(client):
    return upload(client, field_body("blob", shape=(21, 21)))


def post_plan(client, field_id, **kw):
    return client.post(f"/v1/fields/{field_id}/plan",
                       json=plan_body(START, GOAL, profile=False, **kw))


@pytest.mark.parametrize("cap", [1.0, 1.05, 1.2, 3.0])
def test_plans_stay_within_the_cap_and_say_how(client, blob, cap):
    r = post_plan(client, blob, max_detour=cap)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["length"] <= cap * body["naive"]["length"] * (1 + 1e-12)
    d = body["detour"]
    assert d["max_detour"] == cap
    assert d["detour"] == pytest.approx(body["length"] / body["naive"]["length"])
    assert set(d) == {"max_detour", "detour", "multiplier", "binding", "naive_only",
                      "searches"}


def test_a_cap_of_one_answers_the_naive_path_and_says_so(client, blob):
    body = post_plan(client, blob, max_detour=1.0).json()
    assert body["length"] == pytest.approx(body["naive"]["length"], rel=1e-12)
    assert body["detour"]["naive_only"] is True


def test_without_a_cap_there_is_no_detour_member(client, blob):
    body = post_plan(client, blob).json()
    assert body["detour"] is None


@pytest.mark.parametrize("bad", [0.5, 0.999, -2, "x"])
def test_a_cap_below_one_is_a_422_naming_max_detour(client, blob, bad):
    r = post_plan(client, blob, max_detour=bad)
    assert_problem(r, 422)
    assert r.json()["pointer"] == "/max_detour"


def test_batches_cap_every_pair(client, blob):
    pairs = [{"start": START, "goal": GOAL}, {"start": [1.0, 2.0], "goal": [9.0, 8.0]}]
    r = client.post(f"/v1/fields/{blob}/plans",
                    json={"pairs": pairs, "roadmap": {"samples": 500}, "max_detour": 1.1})
    assert r.status_code == 200, r.text
    for item in r.json()["results"]:
        plan = item["plan"]
        assert plan["length"] <= 1.1 * plan["naive"]["length"] * (1 + 1e-12)
        assert plan["detour"]["max_detour"] == 1.1


def test_matrices_and_trees_refuse_max_detour(client, blob):
    r = client.post(f"/v1/fields/{blob}/matrix", json={
        "starts": [START], "goals": [GOAL], "roadmap": {"samples": 500}, "max_detour": 1.2})
    assert_problem(r, 422, "validation_error")
    assert r.json()["pointer"] == "/max_detour"
    r = client.post(f"/v1/fields/{blob}/tree", json={
        "root": GOAL, "roadmap": {"samples": 500}, "max_detour": 1.2})
    assert_problem(r, 422, "validation_error")


def test_the_service_default_caps_every_plan_unless_opted_out(make_client):
    client = make_client(default_max_detour=1.05)
    field_id = upload(client, field_body("blob", shape=(21, 21)))
    body = post_plan(client, field_id).json()
    assert body["detour"]["max_detour"] == 1.05
    assert body["length"] <= 1.05 * body["naive"]["length"] * (1 + 1e-12)
    opted_out = post_plan(client, field_id, max_detour=None).json()
    assert opted_out["detour"] is None
    matrix = client.post(f"/v1/fields/{field_id}/matrix", json={
        "starts": [START], "goals": [GOAL], "roadmap": {"samples": 500}})
    assert matrix.status_code == 200  # the default does not apply to matrices
