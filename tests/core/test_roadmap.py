"""PRM* roadmaps: connection rule, collision-free edges, arc layout, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from core import (
    Connection,
    CostModel,
    InvalidParameterError,
    RoadmapParams,
    build_roadmap,
    integrate_arcs,
    integrate_segments,
    prm_neighbours,
    prm_radius,
)

from tests.core.conftest import vortex_field

WALLS = [shapely.box(3, 0, 3.3, 7), shapely.box(6, 3, 6.3, 10)]


@pytest.fixture(scope="module")
def field():
    return vortex_field(obstacles=WALLS)


@pytest.fixture(scope="module")
def roadmap(field):
    return build_roadmap(field, RoadmapParams(samples=1500, seed=3))


def test_radius_follows_karaman_frazzoli():
    n, area = 1000, 100.0
    gamma_star = 2 * math.sqrt(1.5) * math.sqrt(area / math.pi)
    assert prm_radius(n, area, 1.2) == pytest.approx(1.2 * gamma_star * math.sqrt(math.log(n) / n))
    assert prm_neighbours(n) == math.ceil(math.e * 1.5 * math.log(n))


def test_edges_are_exactly_the_free_pairs_within_the_radius(field, roadmap):
    v = roadmap.vertices
    assert roadmap.free.contains(v).all()
    d = np.hypot(*(v[:, None, :] - v[None, :, :]).transpose(2, 0, 1))
    i, j = np.nonzero(np.triu(d <= roadmap.radius, k=1))
    lines = shapely.linestrings(np.stack([v[i], v[j]], axis=1))
    free = ~shapely.intersects(shapely.union_all(list(field.obstacles)), lines)
    expected = {(a, b) for a, b, ok in zip(i, j, free) if ok}
    assert {tuple(e) for e in roadmap.edges.tolist()} == expected


def test_arcs_are_both_directions_of_every_edge_in_csr_order(roadmap):
    n1 = roadmap.vertex_count + 1
    source = roadmap.arc_key // n1
    target = roadmap.arc_key % n1
    assert np.array_equal(target, roadmap.arc_target)
    assert np.all(np.diff(roadmap.arc_key) > 0)  # sorted rows, sorted columns, no duplicates
    e = roadmap.edges[roadmap.arc_edge]
    expected_source = np.where(roadmap.arc_reversed, e[:, 1], e[:, 0])
    assert np.array_equal(source, expected_source)
    assert np.array_equal(roadmap.arc_reverse[roadmap.arc_reverse], np.arange(len(source)))
    assert np.array_equal(source[roadmap.arc_reverse], target)
    assert np.array_equal(np.diff(roadmap.indptr), np.bincount(source, minlength=n1))
    pos = roadmap.arc_positions(source[::7], target[::7])
    assert np.array_equal(pos, np.arange(len(source))[::7])


def test_arc_costs_are_the_segment_integrals_in_each_direction(field, roadmap):
    arcs = integrate_arcs(roadmap, field, CostModel())
    n1 = roadmap.vertex_count + 1
    source, target = roadmap.arc_key // n1, roadmap.arc_key % n1
    sel = np.arange(0, len(source), 97)
    direct = integrate_segments(field, roadmap.vertices[source[sel]],
                                roadmap.vertices[target[sel]], CostModel())
    np.testing.assert_allclose(arcs.objective[sel], direct.objective_forward, rtol=1e-12)
    np.testing.assert_allclose(arcs.objective_transposed, arcs.objective[roadmap.arc_reverse])
    # In a moving crowd the two directions of an edge differ.
    assert np.mean(np.abs(arcs.objective - arcs.objective_transposed)
                   > 1e-3 * arcs.objective) > 0.5


def test_same_seed_same_roadmap_bit_for_bit(field):
    a = build_roadmap(field, RoadmapParams(samples=800, seed=11))
    b = build_roadmap(field, RoadmapParams(samples=800, seed=11))
    c = build_roadmap(field, RoadmapParams(samples=800, seed=12))
    for name in ("vertices", "edges", "arc_key", "arc_length"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert a.key == b.key != c.key
    model = CostModel()
    workers = integrate_arcs(a, field, model, workers=2).objective
    serial = integrate_arcs(b, field, model, workers=1).objective
    assert np.array_equal(workers, serial)


def test_k_nearest_connection(field):
    rm = build_roadmap(field, RoadmapParams(samples=600, connection=Connection.K_NEAREST))
    degree = np.bincount(rm.edges.ravel(), minlength=rm.vertex_count)
    assert rm.neighbours == prm_neighbours(600)
    # Each vertex keeps its free k-nearest edges (symmetrised: degree may exceed k).
    assert np.median(degree) >= 0.5 * rm.neighbours


@pytest.mark.parametrize("kwargs", [{"samples": 1}, {"seed": -1}, {"radius_factor": 1.0},
                                    {"clearance": -0.1}, {"samples": True}])
def test_invalid_roadmap_parameters(kwargs):
    with pytest.raises(InvalidParameterError):
        RoadmapParams(**kwargs)


def test_clearance_keeps_edges_away_from_walls(field):
    rm = build_roadmap(field, RoadmapParams(samples=1000, clearance=0.3))
    lines = shapely.linestrings(np.stack([rm.vertices[rm.edges[:, 0]],
                                          rm.vertices[rm.edges[:, 1]]], axis=1))
    walls = shapely.union_all(list(field.obstacles))
    assert np.all(shapely.distance(walls, lines) >= 0.3 - 1e-9)


def test_restored_roadmap_equals_the_built_one(field):
    from core import restore_roadmap, roadmap_key
    params = RoadmapParams(samples=700, seed=4, clearance=0.1)
    built = build_roadmap(field, params)
    again = restore_roadmap(field, params, built.vertices.copy(), built.edges.copy())
    assert again.key == built.key == roadmap_key(field.digest, params)
    for name in ("vertices", "edges", "indptr", "arc_key", "arc_target", "arc_reverse",
                 "arc_length", "vertex_clearance"):
        assert np.array_equal(getattr(again, name), getattr(built, name)), name
    assert again.radius == built.radius


def test_roadmap_size_counts_its_obstacle_geometry():
    # 2,000 vertices of obstacle outline: the prepared copies outweigh a small roadmap.
    ring = shapely.Point(5, 5).buffer(2.0, quad_segs=500)
    params = RoadmapParams(samples=200)
    bare = build_roadmap(vortex_field(), params)
    walled = build_roadmap(vortex_field(obstacles=[ring]), params)
    coordinates = shapely.get_num_coordinates(walled.free.blocked)
    assert coordinates > 1900
    assert walled.free.nbytes >= 40 * coordinates and bare.free.nbytes < 100
    # Same sample count: the difference is the geometry, not the arrays.
    assert walled.nbytes - bare.nbytes > 0.5 * walled.free.nbytes
