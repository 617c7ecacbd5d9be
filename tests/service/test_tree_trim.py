"""Asking a tree for less: max_vertices, radius and include (costs only)."""

from __future__ import annotations

import math

import pytest

from tests.service.conftest import SAMPLES, assert_problem


def tree(client, field_id, **options):
    body = {"root": [1, 5], "roadmap": {"samples": SAMPLES}} | options
    r = client.post(f"/v1/fields/{field_id}/tree", json=body)
    assert r.status_code == 200, r.text
    return r.json()


def check_tree(t):
    """parent indexes this answer's points; following parents always reaches the root."""
    root = len(t["points"]) - 1
    assert t["parent"][root] == -1 and t["points"][root] == t["root"]
    for i, p in enumerate(t["parent"][:-1]):
        if t["cost"][i] is None:
            assert p == -1
            continue
        steps = 0
        while i != root:
            i = t["parent"][i]
            steps += 1
            assert 0 <= i <= root and steps <= root


def test_the_full_tree_lists_every_vertex_and_how_many_it_reaches(client, walled_id):
    full = tree(client, walled_id)
    assert len(full["points"]) == full["roadmap"]["vertices"] + 1
    assert full["reached"] == sum(c is not None for c in full["cost"][:-1])
    assert 0 < full["reached"] < full["roadmap"]["vertices"]  # the wall's far side
    check_tree(full)


def test_max_vertices_keeps_the_cheapest_reached_vertices_as_a_tree(client, vortex_id):
    full = tree(client, vortex_id)
    part = tree(client, vortex_id, max_vertices=40)
    assert len(part["points"]) == 41 and part["reached"] == full["reached"]
    check_tree(part)
    costs = sorted(c for c in full["cost"][:-1] if c is not None)
    assert max(part["cost"][:-1]) <= costs[40] + 1e-12
    # The kept vertices carry the full tree's costs.
    index = {tuple(p): c for p, c in zip(full["points"], full["cost"])}
    assert all(index[tuple(p)] == c for p, c in zip(part["points"], part["cost"]))


def test_radius_keeps_vertices_whose_tree_path_is_at_most_that_long(client, vortex_id):
    part = tree(client, vortex_id, radius=2.0)
    assert 1 < len(part["points"]) < tree(client, vortex_id)["reached"]
    check_tree(part)
    assert all(math.dist(p, part["root"]) <= 2.0 + 1e-9 for p in part["points"])


def test_include_leaves_out_parent_and_cost_per_metre(client, vortex_id):
    costs = tree(client, vortex_id, include=[], max_vertices=10)
    assert "parent" not in costs and "cost_per_metre" not in costs
    assert len(costs["cost"]) == len(costs["points"]) == 11
    only_parent = tree(client, vortex_id, include=["parent"], max_vertices=10)
    assert "parent" in only_parent and "cost_per_metre" not in only_parent
    both = tree(client, vortex_id, max_vertices=10)
    assert both["parent"] == only_parent["parent"] and len(both["cost_per_metre"]) == 11


@pytest.mark.parametrize("options, pointer", [
    ({"max_vertices": 0}, "/max_vertices"), ({"radius": -1}, "/radius"),
    ({"include": ["points"]}, "/include/0"),
])
def test_bad_trim_options_are_422(client, vortex_id, options, pointer):
    r = client.post(f"/v1/fields/{vortex_id}/tree", json={"root": [1, 5]} | options)
    assert_problem(r, 422, "validation_error", pointer)
