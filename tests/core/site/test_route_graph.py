"""Laws of route-graph scoring: an edge costs what the planner's straight segment costs,
closed forms on uniform flows (each direction its own), linear cost_scale, documents kept
as sent but for the scores, real Nav2 graphs, and a problem naming each malformed member."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from core import CostModel, Planner, RoadmapParams, uniform_field
from core.cost.model import segment_figures
from core.errors import InvalidGraphError, InvalidParameterError, LimitExceededError
from core.field.timed import TimeDependentField
from core.site import (
    BLOCKED_EDGE_COST,
    annotate_route_graph,
    edge_costs,
    parse_route_graph,
    score_route_graph,
    score_segments,
)
from tests.core.conftest import vortex_field

NAV2 = Path("/work/shared/data/maps/nav2")

RHO, MU, S2 = 0.8, (0.6, -0.3), 0.2


def node(ident, x, y, **extra):
    return {"type": "Feature", "properties": {"id": ident, **extra},
            "geometry": {"type": "Point", "coordinates": [x, y]}}


def edge(ident, start, end, kind="LineString", **extra):
    coordinates = [[0, 0], [1, 1]] if kind == "LineString" else [[[0, 0], [1, 1]]]
    return {"type": "Feature", "properties": {"id": ident, "startid": start, "endid": end,
                                              **extra},
            "geometry": {"type": kind, "coordinates": coordinates}}


def square_graph() -> dict:
    """Four nodes on a 6 m square in a 10 m field, and its sides both ways."""
    corners = [(2, 2), (8, 2), (8, 8), (2, 8)]
    features = [node(k, x, y) for k, (x, y) in enumerate(corners)]
    for k in range(4):
        features.append(edge(100 + 2 * k, k, (k + 1) % 4))
        features.append(edge(101 + 2 * k, (k + 1) % 4, k))
    return {"type": "FeatureCollection", "features": features}


def closed_form(a, b, forward=True) -> float:
    """length x 2 rho (sqrt(|mu|^2 + s2) -+ mu.u) on the uniform flow."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    length = float(np.hypot(*(b - a)))
    u = (b - a) / length
    flux = float(np.dot(MU, u))
    return length * 2 * RHO * (math.sqrt(MU[0] ** 2 + MU[1] ** 2 + S2) - flux)


def test_an_edge_costs_what_the_planners_direct_segment_costs():
    field = vortex_field()
    model = CostModel(min_speed=0.1, max_speed=1.2, time_weight=0.3)
    graph = parse_route_graph(square_graph())
    scores = score_route_graph(field, model, graph)
    for k in range(len(graph.edge_ids)):
        objective, invasiveness, duration, length = segment_figures(
            field, graph.starts[k], graph.ends[k], model)
        assert scores.objective[k] == pytest.approx(objective, rel=1e-9)
        assert scores.invasiveness[k] == pytest.approx(invasiveness, rel=1e-9)
        assert scores.duration[k] == pytest.approx(duration, rel=1e-9)
        assert scores.length[k] == pytest.approx(length, rel=1e-9)
    assert not scores.blocked.any()


def test_an_edge_costs_the_objective_of_the_plan_of_its_segment_on_a_uniform_flow():
    # There the straight segment is the plan (cost A L - B.(b - a) is least for the least L).
    field = uniform_field((0, 0, 10, 10), RHO, MU, S2)
    model = CostModel(min_speed=0.05, max_speed=3.0, time_weight=0.5)
    graph = parse_route_graph(square_graph())
    scores = score_route_graph(field, model, graph)
    planner = Planner(field)
    for k in (0, 1, 4):
        plan = planner.plan(graph.starts[k], graph.ends[k], roadmap=RoadmapParams(samples=200),
                            model=model, refine=False)
        assert len(plan.path) == 2
        assert scores.objective[k] == pytest.approx(plan.totals.objective, rel=1e-9)
        assert scores.duration[k] == pytest.approx(plan.totals.duration, rel=1e-9)


def test_on_a_uniform_flow_each_direction_has_its_closed_form():
    field = uniform_field((0, 0, 10, 10), RHO, MU, S2)
    graph = parse_route_graph(square_graph())
    scores = score_route_graph(field, CostModel(), graph)
    for k in range(len(graph.edge_ids)):
        a, b = graph.starts[k], graph.ends[k]
        assert scores.objective[k] == pytest.approx(closed_form(a, b), rel=1e-9)
        assert scores.invasiveness[k] == scores.objective[k]  # time_weight 0
        assert scores.length[k] == pytest.approx(6.0, rel=1e-12)
        assert scores.duration[k] == pytest.approx(
            6.0 / math.sqrt(MU[0] ** 2 + MU[1] ** 2 + S2), rel=1e-9)
    # Edge 100 + 2k runs k -> k+1 and 101 + 2k back: with the flow against, the reverse is
    # length x 2 rho (sqrt(|mu|^2 + s2) + mu.u) for u of the forward edge.
    forward, backward = scores.objective[0::2], scores.objective[1::2]
    for k in range(4):
        a, b = graph.starts[2 * k], graph.ends[2 * k]
        length = float(np.hypot(*(b - a)))
        u = (b - a) / length
        expected = length * 2 * RHO * (math.sqrt(MU[0] ** 2 + MU[1] ** 2 + S2)
                                       + float(np.dot(MU, u)))
        assert backward[k] == pytest.approx(expected, rel=1e-9)
    assert not np.allclose(forward, backward)


@given(scale=st.floats(1e-6, 1e6))
@settings(max_examples=30, deadline=None)
def test_cost_scale_scales_costs_linearly(scale):
    field = uniform_field((0, 0, 10, 10), RHO, MU, S2)
    scores = score_route_graph(field, CostModel(), parse_route_graph(square_graph()))
    assert np.allclose(edge_costs(scores, scale), scale * edge_costs(scores, 1.0),
                       rtol=1e-12, atol=0)


@pytest.mark.parametrize("scale", [0.0, -1.0, math.inf, math.nan])
def test_cost_scale_must_be_positive_and_finite(scale):
    field = uniform_field((0, 0, 10, 10), RHO, MU, S2)
    scores = score_route_graph(field, CostModel(), parse_route_graph(square_graph()))
    with pytest.raises(InvalidParameterError) as err:
        edge_costs(scores, scale)
    assert err.value.parameter == "cost_scale"


def test_blocked_edges_cross_obstacles_inflated_by_the_clearance_or_leave_the_bounds():
    wall = shapely.box(4.5, 0.0, 5.5, 3.0)  # across the bottom side only
    field = uniform_field((0, 0, 10, 10), RHO, MU, S2, obstacles=[wall])
    document = square_graph()
    document["features"].append(node(9, 12.0, 5.0))  # outside the bounds
    document["features"].append(edge(200, 1, 9))
    graph = parse_route_graph(document)
    scores = score_route_graph(field, CostModel(), graph)
    assert scores.blocked.tolist() == [True, True] + [False] * 6 + [True]
    assert np.isfinite(scores.objective).all()
    # Inflated by 1.5 m the wall reaches y = 4.5 and x in [3, 7]: the sides at x = 2 and
    # x = 8 stay clear of it, and the top (y = 8) too.
    wide = score_route_graph(field, CostModel(), graph, clearance=1.5)
    assert wide.blocked.tolist() == scores.blocked.tolist()
    # By 3.5 m: x in [1, 9] up to y = 6.5, across both sides but short of the top.
    wider = score_route_graph(field, CostModel(), graph, clearance=3.5)
    assert wider.blocked.tolist() == [True] * 4 + [False] * 2 + [True] * 3
    costs = edge_costs(scores, 2.0)
    assert costs[scores.blocked].tolist() == [BLOCKED_EDGE_COST] * 3
    assert np.allclose(costs[~scores.blocked], 2.0 * scores.objective[~scores.blocked])


def test_a_time_dependent_field_scores_every_edge_on_its_snapshot_at_depart_at():
    still = uniform_field((0, 0, 10, 10), RHO, (0.0, 0.0), S2)
    moving = uniform_field((0, 0, 10, 10), RHO, MU, S2)
    timed = TimeDependentField.from_slices([0.0, 10.0], [still, moving])
    graph = parse_route_graph(square_graph())
    model = CostModel()
    at = score_route_graph(timed, model, graph, depart_at=4.0)
    snapshot = score_route_graph(timed.at(4.0), model, graph)
    assert np.array_equal(at.objective, snapshot.objective)
    first = score_route_graph(timed, model, graph)
    assert np.array_equal(first.objective, score_route_graph(still, model, graph).objective)


def test_score_segments_is_one_pass_over_arrays():
    field = vortex_field()
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 10, (50, 2)), rng.uniform(0, 10, (50, 2))
    scores = score_segments(field, CostModel(), a, b)
    assert all(len(column) == 50 for column in scores)
    one = score_segments(field, CostModel(), a[7:8], b[7:8])
    assert one.objective[0] == scores.objective[7]


# -- documents ------------------------------------------------------------------------------
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**53, 2**53) | st.text(max_size=8)
    | st.floats(allow_nan=False, allow_infinity=False),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner,
                                                                max_size=3),
    max_leaves=8)
extra_members = st.dictionaries(st.text(max_size=8).filter(
    lambda k: k not in {"id", "startid", "endid", "cost", "metadata", "type", "properties",
                        "geometry", "features"}), json_values, max_size=4)


@given(top=extra_members, node_extra=extra_members, edge_extra=extra_members,
       metadata=extra_members, feature_extra=extra_members)
@settings(max_examples=60, deadline=None)
def test_everything_sent_is_kept_but_cost_and_the_added_metadata(top, node_extra, edge_extra,
                                                                 metadata, feature_extra):
    document = square_graph()
    document.update(top)
    document["features"][0]["properties"].update(node_extra)
    document["features"][4]["properties"].update(edge_extra)
    document["features"][4]["properties"]["metadata"] = dict(metadata)
    document["features"][5].update(feature_extra)
    document["features"].append({"type": "Feature", "properties": {"name": "a polygon"},
                                 "geometry": {"type": "Polygon", "coordinates": []}})
    sent = copy.deepcopy(document)
    graph = parse_route_graph(document)
    field = uniform_field((0, 0, 10, 10), RHO, MU, S2)
    out = annotate_route_graph(document, graph, score_route_graph(field, CostModel(), graph))
    added = {"invasiveness", "duration", "length", "mean_speed", "blocked"}
    assert list(out) == list(sent)
    for key in sent:
        if key != "features":
            assert out[key] == sent[key]
    assert len(out["features"]) == len(sent["features"])
    edges = set(graph.edge_features.tolist())
    for i, (got, was) in enumerate(zip(out["features"], sent["features"])):
        if i not in edges:
            assert got == was
            continue
        assert list(got) == list(was)
        assert {k: v for k, v in got.items() if k != "properties"} == {
            k: v for k, v in was.items() if k != "properties"}
        props, before = got["properties"], was["properties"]
        assert [k for k in props if k not in ("cost", "metadata")] == [
            k for k in before if k not in ("cost", "metadata")]
        for key in before:
            if key not in ("cost", "metadata"):
                assert props[key] == before[key]
        kept = before.get("metadata", {})
        assert {k: v for k, v in props["metadata"].items() if k not in added} == {
            k: v for k, v in kept.items() if k not in added}
        assert added <= set(props["metadata"])
        assert isinstance(props["cost"], float)
    assert json.loads(json.dumps(out)) == out  # plain JSON: no numpy scalars, no NaN


def test_the_added_figures_are_consistent():
    field = uniform_field((0, 0, 10, 10), RHO, MU, S2)
    document = square_graph()
    document["features"][4]["properties"]["metadata"] = {"speed_limit": 0.5}
    document["features"][4]["properties"]["cost"] = 10.0
    graph = parse_route_graph(document)
    scores = score_route_graph(field, CostModel(time_weight=0.0), graph)
    out = annotate_route_graph(document, graph, scores, cost_scale=3.0)
    props = out["features"][4]["properties"]
    assert list(props) == ["id", "startid", "endid", "metadata", "cost"]
    meta = props["metadata"]
    assert meta["speed_limit"] == 0.5
    assert props["cost"] == pytest.approx(3.0 * scores.objective[0], rel=1e-12)
    assert meta["mean_speed"] == pytest.approx(meta["length"] / meta["duration"], rel=1e-12)
    assert meta["blocked"] is False


def test_ids_may_be_integers_integral_floats_or_digit_strings():
    document = square_graph()
    document["features"][0]["properties"]["id"] = "0"
    document["features"][4]["properties"]["startid"] = 0.0
    document["features"][5]["properties"]["endid"] = "0"
    graph = parse_route_graph(document)
    assert graph.node_ids.tolist() == [0, 1, 2, 3]
    assert graph.start_nodes[0] == 0 and graph.end_nodes[1] == 0


def test_edge_geometry_is_never_read():
    # Nav2's own sample graphs hold MultiLineStrings, LineStrings nested like them, and
    # edges whose geometry is another edge's: only startid and endid place an edge.
    document = square_graph()
    document["features"][4]["geometry"]["coordinates"] = [[[9, 9], [0, 0]]]
    document["features"][5] = edge(101, 1, 0, kind="MultiLineString")
    document["features"][6]["geometry"]["coordinates"] = None
    graph = parse_route_graph(document)
    assert graph.starts[0].tolist() == [2, 2] and graph.ends[0].tolist() == [8, 2]


def test_duplicate_edge_ids_are_kept_as_nav2_keeps_them():
    document = square_graph()
    document["features"][5]["properties"]["id"] = 100
    assert parse_route_graph(document).edge_ids[:2].tolist() == [100, 100]


def bad(mutate):
    document = square_graph()
    mutate(document)
    with pytest.raises(InvalidGraphError) as err:
        parse_route_graph(document)
    return err.value


@pytest.mark.parametrize("mutate, parameter", [
    (lambda d: d.update(type="Feature"), "type"),
    (lambda d: d.update(features={}), "features"),
    (lambda d: d["features"].__setitem__(2, [1, 2]), "features[2]"),
    (lambda d: d["features"][5]["properties"].pop("startid"), "features[5].properties.startid"),
    (lambda d: d["features"][5]["properties"].pop("endid"), "features[5].properties.endid"),
    (lambda d: d["features"][6]["properties"].update(endid=77), "features[6].properties.endid"),
    (lambda d: d["features"][6]["properties"].update(startid=-1),
     "features[6].properties.startid"),
    (lambda d: d["features"][6]["properties"].update(id="x1"), "features[6].properties.id"),
    (lambda d: d["features"][6]["properties"].update(id=True), "features[6].properties.id"),
    (lambda d: d["features"][6]["properties"].update(id=2**32), "features[6].properties.id"),
    (lambda d: d["features"][3]["properties"].update(id=1), "features[3].properties.id"),
    (lambda d: d["features"][3]["properties"].pop("id"), "features[3].properties.id"),
    (lambda d: d["features"][3].update(properties=None), "features[3].properties"),
    (lambda d: d["features"][3]["geometry"].update(coordinates=[1]),
     "features[3].geometry.coordinates"),
    (lambda d: d["features"][3]["geometry"].update(coordinates=["1", 2]),
     "features[3].geometry.coordinates"),
    (lambda d: d["features"][7]["properties"].update(metadata=[1]),
     "features[7].properties.metadata"),
    (lambda d: d.update(features=d["features"][:4]), "features"),
])
def test_a_malformed_graph_names_the_member_at_fault(mutate, parameter):
    error = bad(mutate)
    assert error.parameter == parameter
    assert error.code == "invalid_graph"


def test_a_duplicate_node_names_both_features():
    error = bad(lambda d: d["features"][3]["properties"].update(id=1))
    assert "features[1]" in error.message and error.context["feature"] == 3


def test_too_many_features_is_a_limit():
    with pytest.raises(LimitExceededError) as err:
        parse_route_graph(square_graph(), max_features=5)
    assert err.value.parameter == "features" and err.value.context["actual"] == 12


# -- Nav2's own graphs -----------------------------------------------------------------------
def nav2_graph(name: str) -> dict:
    path = NAV2 / f"{name}_graph.geojson"
    if not path.exists():
        pytest.skip(f"{path} is not here")
    return json.loads(path.read_text())


def covering_field(graph, bounds=None, margin=1.0):
    if bounds is None:
        lo, hi = graph.positions.min(0) - margin, graph.positions.max(0) + margin
        bounds = (lo[0], lo[1], hi[0], hi[1])
    return uniform_field(bounds, RHO, MU, S2, shape=(21, 21))


@pytest.mark.parametrize("name, bounds", [
    ("depot", (0.0, 0.0, 30.0, 15.0)),
    ("warehouse", (-15.1, -25.0, 14.9, 25.0)),
    ("turtlebot3", None),
    ("sample", None),
])
def test_nav2_graphs_load_and_score(name, bounds):
    document = nav2_graph(name)
    sent = copy.deepcopy(document)
    graph = parse_route_graph(document)
    field = covering_field(graph, bounds)
    scores = score_route_graph(field, CostModel(), graph)
    assert not scores.blocked.any()
    assert np.isfinite(scores.objective).all() and (scores.objective >= 0).all()
    nonzero = scores.length > 0
    assert np.allclose(scores.objective[nonzero], [
        closed_form(a, b) for a, b in zip(graph.starts[nonzero], graph.ends[nonzero])],
        rtol=1e-9)
    out = annotate_route_graph(document, graph, scores)
    assert len(out["features"]) == len(sent["features"])
    assert [f["properties"]["id"] for f in out["features"]] == [
        f["properties"]["id"] for f in sent["features"]]
    expected_edges = sum(f["geometry"]["type"] != "Point" for f in sent["features"])
    assert len(graph.edge_ids) == expected_edges
