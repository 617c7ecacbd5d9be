"""PRM* roadmaps: connection rule, collision-free edges, arc layout, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from core import (
    Connection,
    CostModel,
    InvalidFieldError,
    InvalidParameterError,
    RoadmapParams,
    build_roadmap,
    integrate_arcs,
    integrate_segments,
    prm_neighbours,
    prm_radius,
    uniform_field,
)
from core.roadmap.free_space import check_area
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
    # Exactly: each edge integrated once, i -> j, both of its arcs written from that pass.
    i, j = roadmap.edges[:, 0], roadmap.edges[:, 1]
    model = CostModel(max_speed=1.3, time_weight=0.5)
    timed = integrate_arcs(roadmap, field, model, workers=3)
    seg = integrate_segments(field, roadmap.vertices[i], roadmap.vertices[j], model)
    own = np.where(roadmap.arc_reversed, seg.objective_backward[roadmap.arc_edge],
                   seg.objective_forward[roadmap.arc_edge])
    assert np.array_equal(timed.objective, own)
    assert np.array_equal(timed.objective_transposed, own[roadmap.arc_reverse])
    assert np.array_equal(timed.duration, seg.duration[roadmap.arc_edge])
    assert np.array_equal(timed.invasiveness, np.where(
        roadmap.arc_reversed, seg.invasiveness_backward[roadmap.arc_edge],
        seg.invasiveness_forward[roadmap.arc_edge]))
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


# -- roadmaps that cannot be built: a domain error saying what to change -------------------
#: A corridor a million metres long and one metre wide: 500 samples lie about 2 km apart
#: along it, while r_n (which grows with the square root of the free area) is 169 m.
STRIP = uniform_field((0.0, 0.0, 1e6, 1.0), 1.0, (0.5, 0.0), 0.25)
#: Walls along x = 5 and y = 5 that leave four closed rooms, one per corner.
CROSS = [shapely.box(4.9, -1, 5.1, 11), shapely.box(-1, 4.9, 11, 5.1)]


def test_a_roadmap_without_edges_is_refused_naming_samples_and_what_to_change():
    with pytest.raises(InvalidParameterError) as caught:
        build_roadmap(STRIP, RoadmapParams(samples=500))
    error = caught.value
    assert error.parameter == "samples"
    assert "no edges" in error.message
    for remedy in ("samples", "radius_factor", "k_nearest"):
        assert remedy in error.message, error.message


def test_the_remedy_the_refusal_names_gives_edges():
    rm = build_roadmap(STRIP, RoadmapParams(samples=500, connection=Connection.K_NEAREST))
    assert rm.edge_count > 0


def test_vertices_whose_every_candidate_edge_is_blocked_are_refused():
    """Four vertices (a lattice's corners), one in each closed room: every pair k-nearest
    proposes crosses a wall, so there are vertices and no edges."""
    rooms = uniform_field((0.0, 0.0, 10.0, 10.0), 1.0, obstacles=CROSS)
    params = RoadmapParams(samples=2, sampler="lattice", connection=Connection.K_NEAREST)
    with pytest.raises(InvalidParameterError) as caught:
        build_roadmap(rooms, params)
    assert caught.value.parameter == "samples"
    assert "no edges" in caught.value.message and "obstacle" in caught.value.message


def test_a_lattice_with_no_free_node_is_refused_not_crashed():
    """A 2-sample lattice puts its nodes on the corners: with every corner blocked there is
    no vertex at all (the neighbour search used to fail on the empty array)."""
    corners = [shapely.box(x - 1, y - 1, x + 1, y + 1) for x in (0, 10) for y in (0, 10)]
    blocked = uniform_field((0.0, 0.0, 10.0, 10.0), 1.0, obstacles=corners)
    with pytest.raises(InvalidParameterError) as caught:
        build_roadmap(blocked, RoadmapParams(samples=2, sampler="lattice"))
    assert caught.value.parameter == "samples" and "samples" in caught.value.message


@pytest.mark.parametrize("bounds", [(0.0, 0.0, 1e-300, 1e-300), (0.0, 0.0, 1.0, 1e-300),
                                    (0.0, 0.0, 5e-324, 1.0)])
def test_bounds_of_no_area_are_refused_naming_the_bounds(bounds):
    """An area that underflows (1e-300 m x 1e-300 m is 0.0 m^2) used to pass, and every
    build then blamed the clearance (no free space)."""
    field_ = uniform_field(bounds, 1.0)
    with pytest.raises(InvalidFieldError) as caught:
        build_roadmap(field_, RoadmapParams(samples=200))
    assert caught.value.parameter == "bounds" and "area" in caught.value.message
    with pytest.raises(InvalidFieldError):
        check_area(field_.bounds)


@pytest.mark.parametrize("bounds", [(0.0, 0.0, 1e-9, 1e-9), (0.0, 0.0, 1e9, 1e9),
                                    (0.0, 0.0, 1e9, 1e-9), (1e9 - 10, -1e9, 1e9, -1e9 + 10)])
def test_bounds_of_any_real_area_pass_the_area_check(bounds):
    check_area(uniform_field(bounds, 1.0).bounds)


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


# -- edge budget ----------------------------------------------------------------------------
@pytest.mark.parametrize("samples, factor, connection", [
    (400, 1.1, Connection.RADIUS), (2000, 1.1, Connection.RADIUS),
    (2000, 3.0, Connection.RADIUS), (1500, 10.0, Connection.RADIUS),
    (1000, 1.1, Connection.K_NEAREST),
])
def test_expected_edges_bounds_the_built_count_from_above_within_a_factor_two(
        samples, factor, connection):
    """The estimate is an upper bound (it ignores disks clipped by the boundary and
    obstacles), yet close enough on an open field to budget memory by."""
    from core import expected_edges
    from tests.core.conftest import blob_field

    params = RoadmapParams(samples=samples, radius_factor=factor, connection=connection)
    expected = expected_edges(samples, connection, factor)
    open_field = build_roadmap(blob_field(), params).edge_count
    walled = build_roadmap(vortex_field(obstacles=WALLS), params).edge_count
    assert walled <= open_field <= expected <= 2 * open_field


def test_expected_edges_grows_as_n_log_n_times_the_factor_squared():
    from core import expected_edges

    assert expected_edges(10_000, "radius", 2.2) == pytest.approx(
        4 * expected_edges(10_000, "radius", 1.1), rel=1e-4)
    assert expected_edges(20_000, "radius", 1.1) / expected_edges(10_000, "radius", 1.1) \
        == pytest.approx(2 * math.log(20_000) / math.log(10_000), rel=1e-4)
    assert expected_edges(50, "radius", 50.0) == 50 * 49 // 2  # never above the complete graph


def test_the_edge_budget_refuses_before_sampling_naming_what_to_lower():
    from core import LimitExceededError, check_edge_budget, expected_edges

    wide = RoadmapParams(samples=5000, radius_factor=10.0)
    with pytest.raises(LimitExceededError) as caught:
        check_edge_budget(wide, 1_000_000)
    err = caught.value
    assert err.parameter == "radius_factor" and "radius_factor" in err.message
    assert err.context["maximum"] == 1_000_000
    assert err.context["actual"] == expected_edges(5000, "radius", 10.0) > 1_000_000
    with pytest.raises(LimitExceededError) as caught:
        check_edge_budget(RoadmapParams(samples=100_000), 1_000_000)
    assert caught.value.parameter == "samples"
    check_edge_budget(RoadmapParams(samples=100_000), expected_edges(100_000))  # at the limit


def test_vertices_are_the_samples_renumbered_along_a_z_order_curve(field):
    """Spatial numbering changes indices only: the vertex set is the sampler's, and
    neighbouring vertices have nearby indices (which is what the order is for)."""
    from core import FreeSpace
    from core.roadmap.sampling import sample_free

    params = RoadmapParams(samples=2000, seed=5)
    rm = build_roadmap(field, params)
    samples = sample_free(FreeSpace(field), 2000, params.sampler, np.random.default_rng(5))
    assert sorted(map(tuple, rm.vertices.tolist())) == sorted(map(tuple, samples.tolist()))
    gap = np.abs(np.diff(rm.edges, axis=1))
    assert np.median(gap) < 0.1 * rm.vertex_count


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), count=st.integers(2, 1500),
       scale=st.sampled_from([1e-3, 0.05, 0.3, 3.0, 50.0]), lattice=st.booleans())
def test_radius_pairs_are_the_kdtree_pairs_in_lexicographic_order(seed, count, scale, lattice):
    """The bucket scan finds exactly cKDTree.query_pairs' pairs, sorted, whatever the radius
    (tiny, a few neighbours, the whole box) and with repeated and lattice points."""
    from scipy.spatial import cKDTree

    from core.roadmap.prm import neighbour_grid, radius_pairs, spatial_order

    rng = np.random.default_rng(seed)
    if lattice:
        side = int(math.ceil(math.sqrt(count)))
        points = np.stack(np.meshgrid(np.linspace(0, 10, side), np.linspace(0, 10, side)),
                          axis=-1).reshape(-1, 2)[:count]
    else:
        points = rng.uniform(0, 10, size=(count, 2))
        points[rng.random(count) < 0.05] = points[0]  # some repeated points
    radius = scale * 10 / math.sqrt(count)
    grid = neighbour_grid(points, radius)
    points = points[spatial_order(points, grid)]
    pairs = radius_pairs(points, radius, grid)
    expected = cKDTree(points).query_pairs(radius, output_type="ndarray")
    expected = expected[np.lexsort((expected[:, 1], expected[:, 0]))]
    assert pairs.dtype == np.int32
    np.testing.assert_array_equal(pairs, expected.reshape(-1, 2))


def test_the_one_pass_layout_of_sorted_edges_equals_the_counting_sort(roadmap):
    """Sorted edges (as built) take the one-pass layout; the same edges in any other order
    take two counting sorts; both give the same CSR arrays."""
    from core.roadmap.prm import _layout_arcs

    edges = roadmap.edges
    assert np.all(edges[:, 0] < edges[:, 1])
    assert np.all(np.diff(edges[:, 0].astype(np.int64) * roadmap.vertex_count + edges[:, 1]) > 0)
    sorted_layout = _layout_arcs(edges, roadmap.vertices)
    order = np.random.default_rng(0).permutation(len(edges))
    shuffled = _layout_arcs(edges[order], roadmap.vertices)
    for mine, theirs, name in zip(sorted_layout, shuffled, ("indptr", "key", "target", "edge",
                                                              "reversed", "reverse", "length")):
        if name == "edge":
            theirs = order[theirs]  # edge ids refer to the shuffled array
        np.testing.assert_array_equal(mine, theirs, err_msg=name)


def test_warm_up_runs_every_kernel_on_a_toy_field():
    from core.roadmap.prm import warm_up_kernels

    warm_up_kernels()
    warm_up_kernels()  # idempotent
