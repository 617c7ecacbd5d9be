"""POST /v1/fields/{id}/route_graph: a Nav2 route graph comes back as sent, each edge scored
as the planner scores its straight segment, and malformed graphs are problems naming the
member at fault."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import orjson
import pytest

from service.schemas import ROUTE_GRAPH_EXAMPLE
from tests.service.conftest import assert_problem, field_body, plan_body, rectangle, upload
from tests.service.test_time_fields import lanes_body

NAV2 = Path("/work/shared/data/maps/nav2")
GEOJSON = {"content-type": "application/geo+json"}

#: The "uniform" test field: density 1 moving at (1, 0) m/s, variance 0.25.
RHO, MU, S2 = 1.0, (1.0, 0.0), 0.25


def score(client, field_id, graph, **query):
    return client.post(f"/v1/fields/{field_id}/route_graph", params=query,
                       content=orjson.dumps(graph), headers=GEOJSON)


def edges_of(document):
    return [f for f in document["features"] if f["geometry"]["type"] != "Point"]


def test_the_answer_is_the_graph_as_sent_with_costs_and_figures(client):
    field_id = upload(client, field_body("uniform"))
    r = score(client, field_id, ROUTE_GRAPH_EXAMPLE)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/geo+json"
    out = r.json()
    assert list(out) == list(ROUTE_GRAPH_EXAMPLE)
    assert out["features"][:3] == ROUTE_GRAPH_EXAMPLE["features"][:3]  # nodes untouched
    sqrt = math.sqrt(MU[0] ** 2 + S2)
    east, west, north = edges_of(out)
    # 8 m with the flow, against it, and across it: length x 2 rho (sqrt(|mu|^2+s2) - mu.u).
    assert east["properties"]["cost"] == pytest.approx(8 * 2 * RHO * (sqrt - 1), rel=1e-9)
    assert west["properties"]["cost"] == pytest.approx(8 * 2 * RHO * (sqrt + 1), rel=1e-9)
    assert north["properties"]["cost"] == pytest.approx(8 * 2 * RHO * sqrt, rel=1e-9)
    assert north["properties"]["metadata"]["speed_limit"] == 0.8  # kept
    meta = east["properties"]["metadata"]
    assert set(meta) == {"invasiveness", "duration", "length", "mean_speed", "blocked"}
    assert meta["length"] == pytest.approx(8.0)
    assert meta["mean_speed"] == pytest.approx(sqrt)
    assert meta["duration"] == pytest.approx(8.0 / sqrt)
    assert meta["blocked"] is False
    assert east["geometry"] == ROUTE_GRAPH_EXAMPLE["features"][3]["geometry"]


def test_plain_json_is_taken_alike(client):
    field_id = upload(client, field_body("uniform"))
    a = score(client, field_id, ROUTE_GRAPH_EXAMPLE)
    b = client.post(f"/v1/fields/{field_id}/route_graph", json=ROUTE_GRAPH_EXAMPLE)
    assert b.status_code == 200 and b.content == a.content


def test_an_edge_costs_the_objective_of_the_plan_of_its_segment(client):
    field_id = upload(client, field_body("uniform"))
    query = {"max_speed": 1.5, "min_speed": 0.1, "time_weight": 0.4}
    out = score(client, field_id, ROUTE_GRAPH_EXAMPLE, **query).json()
    nodes = {f["properties"]["id"]: f["geometry"]["coordinates"]
             for f in out["features"] if f["geometry"]["type"] == "Point"}
    for feature in edges_of(out):
        p = feature["properties"]
        plan = client.post(f"/v1/fields/{field_id}/plan", json=plan_body(
            nodes[p["startid"]], nodes[p["endid"]], refine=False, time_weight=0.4,
            robot={"min_speed": 0.1, "max_speed": 1.5})).json()
        assert len(plan["path"]) == 2  # the straight segment is the plan on a uniform flow
        assert p["cost"] == pytest.approx(plan["objective"], rel=1e-9)
        assert p["metadata"]["invasiveness"] == pytest.approx(plan["invasiveness"], rel=1e-9)
        assert p["metadata"]["duration"] == pytest.approx(plan["duration"], rel=1e-9)


@pytest.mark.parametrize("scale", [0.001, 2.5, 1000.0])
def test_cost_scale_scales_every_cost(client, scale):
    field_id = upload(client, field_body("blob"))
    one = edges_of(score(client, field_id, ROUTE_GRAPH_EXAMPLE).json())
    scaled = edges_of(score(client, field_id, ROUTE_GRAPH_EXAMPLE, cost_scale=scale).json())
    for a, b in zip(one, scaled):
        assert b["properties"]["cost"] == pytest.approx(scale * a["properties"]["cost"],
                                                        rel=1e-12)
        assert b["properties"]["metadata"] == a["properties"]["metadata"]


def test_edges_through_obstacles_or_out_of_bounds_are_blocked_at_a_large_finite_cost(client):
    field_id = upload(client, field_body("blob", obstacles=[rectangle(4.0, 0.5, 5.0, 1.5)]))
    graph = copy.deepcopy(ROUTE_GRAPH_EXAMPLE)
    graph["features"].append({"type": "Feature", "properties": {"id": 7},
                              "geometry": {"type": "Point", "coordinates": [12.0, 9.0]}})
    graph["features"].append({"type": "Feature", "properties": {"id": 13, "startid": 2,
                                                                "endid": 7},
                              "geometry": {"type": "LineString", "coordinates": []}})
    out = edges_of(score(client, field_id, graph).json())
    blocked = [e["properties"]["metadata"]["blocked"] for e in out]
    assert blocked == [True, True, False, True]
    assert [e["properties"]["cost"] for e in out if e["properties"]["metadata"]["blocked"]] \
        == [1e30] * 3
    # A robot of radius 0.6 m blocks the same edges (the north edge, at x = 9, is 4 m from
    # the obstacle); one of 4.5 m reaches it too.
    wide = edges_of(score(client, field_id, graph, clearance=0.6).json())
    assert [e["properties"]["metadata"]["blocked"] for e in wide] == blocked
    wider = edges_of(score(client, field_id, graph, clearance=4.5).json())
    assert wider[2]["properties"]["metadata"]["blocked"] is True


def test_a_time_dependent_field_is_scored_at_depart_at(client):
    field_id = upload(client, lanes_body())
    graph = copy.deepcopy(ROUTE_GRAPH_EXAMPLE)
    for f in graph["features"][:3]:  # move the nodes into the upper lane (y = 8)
        f["geometry"]["coordinates"][1] = 8.0
    graph["features"][2]["geometry"]["coordinates"] = [9.0, 9.0]
    at0 = edges_of(score(client, field_id, graph).json())
    at100 = edges_of(score(client, field_id, graph, depart_at=100).json())
    # At 0 the upper lane walks east, at 100 west: the east edge's cost and the west's swap.
    assert at0[0]["properties"]["cost"] == pytest.approx(at100[1]["properties"]["cost"],
                                                         rel=1e-9)
    assert at0[0]["properties"]["cost"] < at0[1]["properties"]["cost"]


@pytest.mark.parametrize("mutate, pointer, prop", [
    (lambda d: d["features"][4]["properties"].pop("startid"),
     "/features/4/properties/startid", "startid"),
    (lambda d: d["features"][4]["properties"].pop("endid"),
     "/features/4/properties/endid", "endid"),
    (lambda d: d["features"][5]["properties"].update(endid=99),
     "/features/5/properties/endid", "endid"),
    (lambda d: d["features"][1]["properties"].update(id=0), "/features/1/properties/id", "id"),
    (lambda d: d["features"][1]["properties"].update(id="one"), "/features/1/properties/id",
     "id"),
    (lambda d: d["features"][5]["properties"].update(metadata="fast"),
     "/features/5/properties/metadata", "metadata"),
])
def test_a_malformed_graph_is_a_422_naming_the_feature_and_property(client, mutate, pointer,
                                                                      prop):
    field_id = upload(client, field_body("blob"))
    graph = copy.deepcopy(ROUTE_GRAPH_EXAMPLE)
    mutate(graph)
    problem = assert_problem(score(client, field_id, graph), 422, "invalid_graph", pointer)
    assert problem["property"] == prop
    assert problem["feature"] == int(pointer.split("/")[2])


@pytest.mark.parametrize("body, pointer", [
    ({"type": "Feature", "properties": {}, "geometry": None}, "/type"),
    ([1, 2], "/type"),
    ({"type": "FeatureCollection", "features": 3}, "/features"),
    ({"type": "FeatureCollection", "features": []}, "/features"),
])
def test_not_a_feature_collection_is_a_422(client, body, pointer):
    field_id = upload(client, field_body("blob"))
    assert_problem(score(client, field_id, body), 422, "invalid_graph", pointer)


def test_malformed_json_unknown_fields_and_other_media_types(client):
    field_id = upload(client, field_body("blob"))
    r = client.post(f"/v1/fields/{field_id}/route_graph", content=b"{nope", headers=GEOJSON)
    assert_problem(r, 400, "malformed_json")
    assert_problem(score(client, "nosuchfield", ROUTE_GRAPH_EXAMPLE), 404, "not_found")
    r = client.post(f"/v1/fields/{field_id}/route_graph", content=b"x",
                    headers={"content-type": "text/plain"})
    assert_problem(r, 415, "unsupported_media_type")


@pytest.mark.parametrize("query, pointer", [
    ({"time_weight": 1.0}, "/max_speed"),  # a time weight needs a top speed
    ({"min_speed": 2.0, "max_speed": 1.0}, "/max_speed"),
    ({"cost_scale": 0}, "/cost_scale"),
    ({"clearance": -1}, "/clearance"),
    ({"depart_at": "soon"}, "/depart_at"),
])
def test_bad_options_are_422_naming_the_query_parameter(client, query, pointer):
    field_id = upload(client, field_body("blob"))
    problem = assert_problem(score(client, field_id, ROUTE_GRAPH_EXAMPLE, **query), 422)
    assert problem["pointer"] == pointer


def test_bodies_and_feature_counts_over_their_limits_are_413(make_client):
    client = make_client(max_route_graph_bytes=4096, max_route_graph_features=8)
    field_id = upload(client, field_body("blob"))
    big = copy.deepcopy(ROUTE_GRAPH_EXAMPLE)
    big["padding"] = "x" * 5000
    problem = assert_problem(score(client, field_id, big), 413, "limit_exceeded")
    assert problem["maximum"] == 4096
    many = copy.deepcopy(ROUTE_GRAPH_EXAMPLE)
    many["features"] += [{"type": "Feature", "properties": {}, "geometry": None}] * 3
    problem = assert_problem(score(client, field_id, many), 413, "limit_exceeded", "/features")
    assert problem["maximum"] == 8 and problem["actual"] == 9


def nav2(name: str) -> dict:
    path = NAV2 / f"{name}_graph.geojson"
    if not path.exists():
        pytest.skip(f"{path} is not here")
    return json.loads(path.read_text())


@pytest.mark.parametrize("name, bounds", [
    ("depot", (0.0, 0.0, 30.0, 15.0)),
    ("warehouse", (-15.1, -25.0, 14.9, 25.0)),
])
def test_nav2_graphs_come_back_scored_and_otherwise_unchanged(client, name, bounds):
    path = NAV2 / f"{name}_graph.geojson"
    sent = nav2(name)
    field_id = upload(client, field_body("uniform", bounds=bounds))
    r = client.post(f"/v1/fields/{field_id}/route_graph", content=path.read_bytes(),
                    headers=GEOJSON)
    assert r.status_code == 200, r.text
    out = r.json()
    assert {k: v for k, v in out.items() if k != "features"} == {
        k: v for k, v in sent.items() if k != "features"}
    for got, was in zip(out["features"], sent["features"], strict=True):
        if was["geometry"]["type"] == "Point":
            assert got == was
            continue
        props = dict(got["properties"])
        cost, metadata = props.pop("cost"), props.pop("metadata")
        assert props == was["properties"] and got["geometry"] == was["geometry"]
        assert metadata["blocked"] is False and np.isfinite(cost) and cost >= 0
