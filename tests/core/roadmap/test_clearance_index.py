"""The obstacle index (issue 42): indexed distances, containment and the clustered union
give what one GEOS call against one union of all obstacles gives, and a roadmap built
through them is the one built by the plain scan."""

from __future__ import annotations

import threading
from contextlib import contextmanager

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

import core.roadmap.free_space
from core import FreeSpace
from core.field.crowd import uniform_field
from core.roadmap.free_space import inflated_union
from core.roadmap.prm import Connection, RoadmapParams, build_roadmap

BOUNDS = (0.0, 0.0, 10.0, 10.0)


def plain_union(obstacles, clearance):
    """The union as it was formed before the index: one GEOS union of every inflated
    obstacle, clipped to the bounds."""
    grown = [p.buffer(clearance) if clearance > 0 else p for p in obstacles]
    return shapely.union_all(grown).intersection(shapely.box(*BOUNDS))


def plain_distance(blocked, points):
    """The scan: GEOS's exact distance from each point to the whole union (inf, as a free
    space says, when the obstacles all lie past the bounds)."""
    if blocked.is_empty:
        return np.full(len(points), np.inf)
    return shapely.distance(blocked, shapely.points(points))


def random_obstacles(seed, count):
    """Pentagons and boxes of 0.1-2 m scattered over and past the bounds (so some overlap
    and some are clipped), and now and then a frame with a hole and an island inside it."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-0.5, 10.5, (count, 2))
    radii = rng.uniform(0.05, 1.0, count)
    turn = rng.uniform(0, 2 * np.pi, count)
    angles = turn[:, None] + np.linspace(0, 2 * np.pi, 6)[None, :-1]
    pentagons = shapely.polygons(centres[:, None, :] + radii[:, None, None] * np.stack(
        [np.cos(angles), np.sin(angles)], axis=-1))
    boxes = shapely.box(*(centres - radii[:, None]).T, *(centres + radii[:, None]).T)
    obstacles = list(np.where(rng.random(count) < 0.5, pentagons, boxes))
    if rng.random() < 0.5:
        obstacles += [shapely.box(2, 2, 8, 8).difference(shapely.box(3, 3, 7, 7)),
                      shapely.box(4.5, 4.5, 5.5, 5.5)]
    return obstacles


def probe_points(blocked, rng):
    """Points everywhere a distance could go wrong: random ones in and past the bounds, far
    away, the boundary's vertices, points on its edges and a hair either side of them."""
    coords = shapely.get_coordinates(shapely.get_rings(shapely.get_parts(blocked)))
    # (No coordinates when every obstacle lies outside the bounds: random points only.)
    along = rng.uniform(0, 1, (max(len(coords) - 1, 0), 1))
    on_edges = coords[:-1] + along * (coords[1:] - coords[:-1])
    hair = rng.choice([-1e-9, 1e-12, 1e-6], (len(on_edges), 1))
    return np.vstack([rng.uniform(-2, 12, (400, 2)), rng.uniform(-1e4, 1e4, (20, 2)),
                      coords, on_edges, on_edges + hair, on_edges - hair])


def probe_segments(blocked, rng):
    """Segments where a crossing test could go wrong: random ones, ones from vertex to
    vertex (through corners), along edges and past their ends, from a point on an edge,
    from inside an obstacle, of zero length."""
    coords = shapely.get_coordinates(shapely.get_rings(shapely.get_parts(blocked)))
    pick = rng.integers(0, len(coords), (300, 2))
    corner, other = coords[pick[:, 0]], coords[pick[:, 1]]
    edge = rng.integers(0, len(coords) - 1, 200)
    c, d = coords[edge], coords[edge + 1]
    t = rng.uniform(0, 1, (200, 1))
    a = rng.uniform(0, 10, (400, 2))
    starts = np.vstack([a, corner, corner - 0.5 * (other - corner), c, c + t * (d - c),
                        c - t * (d - c), c + t * (d - c), a[:50]])
    ends = np.vstack([np.clip(a + rng.normal(scale=2.0, size=a.shape), -1, 11), other,
                      corner + 1.5 * (other - corner), d, d, d + t * (d - c),
                      rng.uniform(0, 10, (200, 2)), a[:50]])
    return starts, ends


@contextmanager
def always_indexed():
    """Every free space made inside takes the indexed path and the clustered union, however
    few its obstacles, so small random scenes test them."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(core.roadmap.free_space, "INDEX_COORDINATES", 0)
        patch.setattr(core.roadmap.free_space, "CLUSTER_UNION_OBSTACLES", 0)
        yield


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), count=st.integers(1, 60),
       clearance=st.sampled_from([0.0, 0.05, 0.4]))
def test_clustered_union_is_the_plain_union(seed, count, clearance):
    """Uniting each cluster of touching obstacles on its own covers the same point set as
    uniting all of them at once (the same area, nothing in one and not the other beyond the
    rounding of edge crossings)."""
    obstacles = random_obstacles(seed, count)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(core.roadmap.free_space, "CLUSTER_UNION_OBSTACLES", 0)
        clustered = inflated_union(obstacles, clearance, shapely.box(*BOUNDS))
    plain = plain_union(obstacles, clearance)
    assert clustered.is_valid
    assert clustered.area == pytest.approx(plain.area, rel=1e-12, abs=1e-12)
    assert shapely.symmetric_difference(clustered, plain).area <= 1e-9 * max(plain.area, 1.0)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), count=st.integers(1, 60),
       clearance=st.sampled_from([0.0, 0.05, 0.4]), limit=st.sampled_from([0.01, 0.3, 2.0]),
       piece=st.sampled_from([3, 16, 96]))
def test_indexed_distances_are_the_scans(seed, count, clearance, limit, piece):
    """On the same union the index answers exactly what the scan answers: distances
    (0 inside and on the boundary), capped distances, and containment, for points inside,
    on and a hair off the boundary, between obstacles and far away."""
    obstacles = random_obstacles(seed, count)
    field = uniform_field(BOUNDS, 1.0, obstacles=obstacles)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(core.roadmap.free_space, "INDEX_COORDINATES", 0)
        patch.setattr(core.roadmap.free_space, "PIECE_EDGES", piece)  # obstacles whole and cut up
        free = FreeSpace(field, clearance)
        assert free.indexed or not free.has_obstacles
        points = probe_points(free.blocked, np.random.default_rng(seed))
        got = free.distance_to_obstacles(points)
        capped = free.distance_up_to(points, limit)
        inside = free.contains(points)
    expected = plain_distance(free.blocked, points)
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(capped, np.minimum(expected, limit))
    if free.has_obstacles:  # a cap of 0 caps everything (STRtree refuses a 0 search radius)
        np.testing.assert_array_equal(free.index.distance(points, 0.0), np.zeros(len(points)))
    in_bounds = ((points >= BOUNDS[:2]) & (points <= BOUNDS[2:])).all(axis=1)
    np.testing.assert_array_equal(
        inside, in_bounds & ~shapely.intersects_xy(free.blocked, *points.T))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), count=st.integers(1, 60),
       clearance=st.sampled_from([0.0, 0.05, 0.4]), piece=st.sampled_from([3, 16, 96]))
def test_indexed_segment_checks_are_geos_intersects(seed, count, clearance, piece):
    """On the same union the indexed crossing test blocks exactly the segments GEOS's
    intersects says touch an obstacle, through corners, along edges and from inside too,
    and segment distances are GEOS's; the public checks (batch, pairs, star, single)
    answer what they answer unindexed."""
    obstacles = random_obstacles(seed, count)
    field = uniform_field(BOUNDS, 1.0, obstacles=obstacles)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(core.roadmap.free_space, "CLUSTER_UNION_OBSTACLES", 0)
        patch.setattr(core.roadmap.free_space, "INDEX_COORDINATES", 0)
        patch.setattr(core.roadmap.free_space, "PIECE_EDGES", piece)  # obstacles whole and cut up
        free = FreeSpace(field, clearance)
        if free.has_obstacles:
            assert free.index.piece_tree is not None  # built now, with these pieces
        patch.setattr(core.roadmap.free_space, "INDEX_COORDINATES", 10**12)
        plain = FreeSpace(field, clearance)  # the same union, no index
    if not free.has_obstacles:
        return
    assert free.indexed and not plain.indexed
    rng = np.random.default_rng(seed)
    a, b = probe_segments(free.blocked, rng)
    lines = shapely.linestrings(np.stack([a, b], axis=1))
    for start_clear in (np.zeros(len(a)), plain.distance_to_obstacles(a)):
        np.testing.assert_array_equal(free._segments_blocked(a, b, start_clear),
                                      shapely.intersects(free.blocked, lines))
    np.testing.assert_array_equal(free.distance_to_segments(a, b),
                                  shapely.distance(free.blocked, lines))
    np.testing.assert_array_equal(plain.distance_to_segments(a, b),
                                  shapely.distance(free.blocked, lines))
    np.testing.assert_array_equal(free.segments_free(a, b), plain.segments_free(a, b))
    points = np.vstack([a, b])
    pairs = np.column_stack([np.arange(len(a)), len(a) + np.arange(len(a))]).astype(np.int32)
    np.testing.assert_array_equal(free.pairs_free(points, pairs), plain.pairs_free(points, pairs))
    star = (a[0], float(plain.distance_to_obstacles(a[:1])[0]), b, np.arange(len(b)),
            plain.distance_to_obstacles(b))
    np.testing.assert_array_equal(free.star_free(*star), plain.star_free(*star))
    ends_free = free.contains(a) & free.contains(b)
    np.testing.assert_array_equal(ends_free, plain.contains(a) & plain.contains(b))
    assert [free.segment_free(a[k], b[k]) for k in np.flatnonzero(ends_free)[:50]] == [
        plain.segment_free(a[k], b[k]) for k in np.flatnonzero(ends_free)[:50]]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), count=st.integers(1, 60),
       clearance=st.sampled_from([0.0, 0.4]))
def test_indexed_free_space_matches_the_plain_one(seed, count, clearance):
    """End to end (clustered union and index) against the plain union and the scan: the
    same distances up to the rounding of edge crossings, the same point and segment
    answers away from the boundary."""
    obstacles = random_obstacles(seed, count)
    with always_indexed():
        free = FreeSpace(uniform_field(BOUNDS, 1.0, obstacles=obstacles), clearance)
    plain = plain_union(obstacles, clearance)
    rng = np.random.default_rng(seed)
    points = np.vstack([rng.uniform(-2, 12, (500, 2)), rng.uniform(-1e3, 1e3, (10, 2))])
    np.testing.assert_allclose(free.distance_to_obstacles(points),
                               plain_distance(plain, points), rtol=0, atol=1e-9)
    assert free.area == pytest.approx(100.0 - plain.area, rel=1e-12)
    a = rng.uniform(0, 10, (300, 2))
    b = np.clip(a + rng.normal(scale=1.5, size=a.shape), 0, 10)
    lines = shapely.linestrings(np.stack([a, b], axis=1))
    clear = plain_distance(plain, a) > 1e-6
    np.testing.assert_array_equal(free.segments_free(a, b)[clear],
                                  ~shapely.intersects(plain, lines)[clear])


def scattered_pentagons(count, size, seed=5):
    """``count`` pentagons of 0.15-0.4 m at random over a ``size`` m square: the kind of
    field whose vertices outnumber a roadmap's samples."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(0.5, size - 0.5, (count, 2))
    radii = rng.uniform(0.15, 0.4, count)
    angles = np.linspace(0, 2 * np.pi, 6)[:-1]
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    return list(shapely.polygons(centres[:, None, :] + radii[:, None, None] * ring))


@pytest.mark.parametrize("connection, clearance", [(Connection.RADIUS, 0.0),
                                                   (Connection.RADIUS, 0.1),
                                                   (Connection.K_NEAREST, 0.05)])
def test_roadmap_on_many_obstacles_is_the_plain_scans(connection, clearance, monkeypatch):
    """A roadmap on 900 obstacles (5,400 coordinates: above both thresholds) has the same
    vertices, edges and vertex clearances whether built through the index or by the scan."""
    field = uniform_field((0, 0, 40, 40), 1.0, obstacles=scattered_pentagons(900, 40.0))
    params = RoadmapParams(samples=1500, seed=3, connection=connection, clearance=clearance)
    assert FreeSpace(field, clearance).indexed
    indexed = build_roadmap(field, params)
    monkeypatch.setattr(core.roadmap.free_space, "INDEX_COORDINATES", 10**12)
    monkeypatch.setattr(core.roadmap.free_space, "CLUSTER_UNION_OBSTACLES", 10**12)
    assert not FreeSpace(field, clearance).indexed
    plain = build_roadmap(field, params)
    np.testing.assert_array_equal(indexed.vertices, plain.vertices)
    np.testing.assert_array_equal(indexed.edges, plain.edges)
    np.testing.assert_allclose(indexed.vertex_clearance, plain.vertex_clearance,
                               rtol=0, atol=1e-12)


def test_each_thread_has_its_own_index():
    """The index holds prepared geometries, which GEOS fills in lazily: two threads must
    never share one."""
    with always_indexed():
        free = FreeSpace(uniform_field(BOUNDS, 1.0, obstacles=random_obstacles(1, 20)))
    mine = free.index
    theirs = []
    worker = threading.Thread(target=lambda: theirs.append(free.index))
    worker.start()
    worker.join()
    assert mine is free.index and theirs[0] is not mine
