"""FreeSpace: membership, clearance inflation, vectorised segment checks."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

import core.roadmap.free_space
from core import BlockedPointError, FreeSpace, InvalidParameterError, OutOfBoundsError
from core.field.crowd import uniform_field
from core.roadmap.free_space import segment_clearance
from tests.core.conftest import blob_field

OBSTACLES = [shapely.box(2, 2, 4, 3), shapely.Point(7, 7).buffer(1.0),
             shapely.Polygon([(6, 1), (9, 1), (9, 4), (8.5, 4), (8.5, 1.5), (6, 1.5)])]


def make_free(clearance=0.0):
    return FreeSpace(uniform_field((0, 0, 10, 10), 1.0, obstacles=OBSTACLES), clearance)


def test_contains_matches_shapely_and_bounds():
    free = make_free()
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 11, size=(3000, 2))
    blocked = shapely.union_all(OBSTACLES)
    expected = ((p >= 0) & (p <= 10)).all(axis=1) & ~shapely.intersects_xy(blocked, *p.T)
    np.testing.assert_array_equal(free.contains(p), expected)


def test_clearance_inflates_obstacles_and_shrinks_area():
    bare, padded = make_free(), make_free(0.3)
    assert padded.area < bare.area
    assert bare.contains(np.array([[3.0, 3.2]]))[0]
    assert not padded.contains(np.array([[3.0, 3.2]]))[0]
    assert padded.distance_to_obstacles(np.array([[3.0, 3.5]]))[0] == pytest.approx(0.2)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), clearance=st.sampled_from([0.0, 0.25]))
def test_segment_checks_agree_with_a_plain_shapely_check(seed, clearance):
    free = make_free(clearance)
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 10, size=(400, 2))
    b = np.clip(a + rng.normal(scale=1.5, size=a.shape), 0, 10)
    lines = shapely.linestrings(np.stack([a, b], axis=1))
    expected = ~shapely.intersects(free.blocked, lines)
    np.testing.assert_array_equal(free.segments_free(a, b), expected)
    # The one-segment test a single query uses answers the same for segments between free
    # points, segment by segment.
    ends_free = free.contains(a) & free.contains(b)
    assert ends_free.any()
    assert [free.segment_free(a[k], b[k]) for k in np.flatnonzero(ends_free)[:100]] == list(
        expected[ends_free][:100])


def test_a_segment_through_two_obstacle_corners_is_blocked():
    # The diagonal of box(3.2, 4.5, 5.0, 5.7), extended: its corners lie on the segment, but
    # the computed distances to them are rounding, not 0.
    free = FreeSpace(uniform_field((0, 0, 10, 10), 0.5,
                                   obstacles=[shapely.box(3.2, 4.5, 5.0, 5.7)]))
    corner, diagonal = np.array([3.2, 4.5]), np.array([5.0 - 3.2, 5.7 - 4.5])
    a, b = corner - 0.5 * diagonal, corner + 1.5 * diagonal
    edges, rings, boxes = free.boundary
    assert 0 < segment_clearance(*a, *b, edges, rings, boxes, 1.0) < 1e-12
    assert not free.segment_free(a, b)
    assert not free.segments_free(a[None], b[None])[0]
    # Passing 7 cm outside a corner (5.0, 4.5) is free.
    assert free.segment_free(np.array([2.0, 1.4]), np.array([8.0, 7.4]))


def test_no_obstacles_everything_is_free():
    free = FreeSpace(uniform_field((0, 0, 1, 1), 1.0))
    assert free.segments_free(np.zeros((3, 2)), np.ones((3, 2))).all()
    assert np.isinf(free.distance_to_obstacles(np.zeros((2, 2)))).all()
    assert free.area == pytest.approx(1.0)


def test_check_point_errors_name_the_parameter():
    free = make_free()
    with pytest.raises(OutOfBoundsError) as out:
        free.check_point([11, 5], "start")
    assert out.value.parameter == "start" and "outside" in out.value.message
    with pytest.raises(BlockedPointError) as blocked:
        free.check_point([3, 2.5], "goal")
    assert blocked.value.parameter == "goal"
    with pytest.raises(InvalidParameterError):
        free.check_point([np.nan, 1], "goal")
    with pytest.raises(InvalidParameterError):
        FreeSpace(uniform_field((0, 0, 1, 1), 1.0), clearance=-1)


#: A square with a square hole and an island in the hole: ring parity must say inside for
#: the frame and the island, outside in the hole's water.
FRAME_AND_ISLAND = [shapely.box(1, 1, 9, 9).difference(shapely.box(3, 3, 7, 7)),
                    shapely.box(4, 4, 6, 6), shapely.Point(8.5, 1.5).buffer(0.4)]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), clearance=st.sampled_from([0.0, 0.2]))
def test_point_check_agrees_with_shapely_intersects(seed, clearance):
    """The compiled point test blocks exactly the points GEOS says touch an obstacle: random
    points, the boundary's own vertices, points on its edges, and points a hair inside and
    outside them (where the test hands over to GEOS)."""
    free = FreeSpace(uniform_field((0, 0, 10, 10), 1.0, obstacles=FRAME_AND_ISLAND), clearance)
    rng = np.random.default_rng(seed)
    edges, _, _ = free.boundary
    along = rng.uniform(0, 1, (len(edges), 1))
    on_edges = edges[:, :2] + along * (edges[:, 2:] - edges[:, :2])
    normal = np.column_stack([edges[:, 1] - edges[:, 3], edges[:, 2] - edges[:, 0]])
    normal /= np.hypot(*normal.T)[:, None]
    hair = rng.choice([1e-12, 1e-9, 1e-6], (len(edges), 1))
    points = np.vstack([rng.uniform(0, 10, (300, 2)), edges[:, :2], on_edges,
                        on_edges + hair * normal, on_edges - hair * normal])
    expected = shapely.intersects_xy(free.blocked, *points.T)
    got = np.array([free._point_blocked(float(x), float(y)) for x, y in points])
    np.testing.assert_array_equal(got, expected)
    assert expected.any() and not expected.all()
    for point, blocked in zip(points[:300], expected[:300]):
        if blocked:
            with pytest.raises(BlockedPointError):
                free.check_point(point, "start")
        else:
            assert free.check_point(point, "start").tolist() == point.tolist()


def test_concurrent_segment_checks_from_many_threads_agree():
    """One FreeSpace shared by threads (as a cached roadmap is): no crash, same answers."""
    from concurrent.futures import ThreadPoolExecutor

    free = make_free(0.1)
    rng = np.random.default_rng(9)
    a = rng.uniform(0, 10, size=(20000, 2))
    b = np.clip(a + rng.normal(scale=1.0, size=a.shape), 0, 10)
    expected = free.segments_free(a, b)
    with ThreadPoolExecutor(max_workers=8) as pool:
        results = list(pool.map(lambda _: free.segments_free(a, b), range(32)))
    assert all(np.array_equal(r, expected) for r in results)
    assert free.blocked is free.blocked  # per thread, one copy reused


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), clearance=st.sampled_from([0.0, 0.25]),
       scale=st.sampled_from([0.3, 1.5, 4.0]))
def test_index_pair_checks_agree_with_a_plain_shapely_check(seed, clearance, scale):
    """pairs_free (compiled disc filter over index pairs, shapely for the rest) gives exactly
    the edges of a full shapely test, on random free points and pairs of all lengths."""
    free = make_free(clearance)
    rng = np.random.default_rng(seed)
    points = rng.uniform(0, 10, size=(3000, 2))
    points = points[free.contains(points)][:400]
    near = np.clip(points + rng.normal(scale=scale, size=points.shape), 0, 10)
    points = np.concatenate([points, near[free.contains(near)]])
    pairs = rng.integers(0, len(points), size=(2000, 2)).astype(np.int32)
    lines = shapely.linestrings(np.stack([points[pairs[:, 0]], points[pairs[:, 1]]], axis=1))
    expected = ~shapely.intersects(free.blocked, lines)
    np.testing.assert_array_equal(free.pairs_free(points, pairs), expected)
    clearance_known = free.distance_to_obstacles(points)
    np.testing.assert_array_equal(free.pairs_free(points, pairs, clearance_known), expected)
    # A roadmap's many pairs take the disc test on two threads, half each: the same answers.
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(core.roadmap.free_space, "PARALLEL_PAIRS", 1)
        np.testing.assert_array_equal(free.pairs_free(points, pairs, clearance_known),
                                      expected)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), clearance=st.sampled_from([0.0, 0.25]),
       scale=st.sampled_from([0.3, 1.5, 4.0]))
def test_one_points_segments_agree_with_a_plain_shapely_check(seed, clearance, scale):
    """star_free (compiled disc filter from one point, shapely for the rest) gives exactly
    the answers of a full shapely test, with the point's clearance from point_clearance."""
    free = make_free(clearance)
    rng = np.random.default_rng(seed)
    points = rng.uniform(0, 10, size=(3000, 2))
    points = points[free.contains(points)][:600]
    for point in points[:5]:
        near = np.clip(point + rng.normal(scale=scale, size=(300, 2)), 0, 10)
        others = np.concatenate([points, near[free.contains(near)]])
        indices = rng.permutation(len(others))[:250]
        lines = shapely.linestrings(np.stack(
            [np.broadcast_to(point, (len(indices), 2)), others[indices]], axis=1))
        expected = ~shapely.intersects(free.blocked, lines)
        known = free.distance_to_obstacles(others)
        got = free.star_free(point, free.point_clearance(point), others, indices, known)
        np.testing.assert_array_equal(got, expected)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), clearance=st.sampled_from([0.0, 0.25]))
def test_point_clearance_is_the_distance_less_at_most_the_margin(seed, clearance):
    """The compiled point clearance is a lower bound of GEOS's distance, and within
    CLEARANCE_MARGIN (plus rounding) of it: what a disc filter may rely on."""
    free = make_free(clearance)
    rng = np.random.default_rng(seed)
    points = rng.uniform(0, 10, size=(500, 2))
    points = points[free.contains(points)]
    exact = free.distance_to_obstacles(points)
    got = np.array([free.point_clearance(p) for p in points])
    assert np.all(got <= exact)
    assert np.all(exact - got <= core.roadmap.free_space.CLEARANCE_MARGIN + 1e-12)
    bare = FreeSpace(uniform_field((0, 0, 1, 1), 1.0))
    assert bare.point_clearance(np.array([0.5, 0.5])) == np.inf


def test_one_points_segments_without_obstacles_or_segments():
    bare = FreeSpace(uniform_field((0, 0, 1, 1), 1.0))
    points = np.array([[0.1, 0.1], [0.9, 0.9]])
    assert bare.star_free(np.array([0.5, 0.5]), np.inf, points, np.array([0, 1]),
                          np.full(2, np.inf)).all()
    free = make_free()
    assert free.star_free(np.array([5.0, 5.0]), 1.0, points, np.zeros(0, np.int64),
                          np.ones(2)).shape == (0,)


def test_index_pair_checks_without_obstacles_or_pairs():
    free = FreeSpace(uniform_field((0, 0, 1, 1), 1.0))
    assert free.pairs_free(np.zeros((3, 2)), np.array([[0, 1], [1, 2]])).all()
    assert make_free().pairs_free(np.zeros((3, 2)), np.zeros((0, 2), np.int32)).shape == (0,)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), clearance=st.sampled_from([0.0, 0.25]),
       limit=st.sampled_from([0.01, 0.1, 0.35, 2.0, 20.0]))
def test_capped_distances_are_the_exact_distances_capped(seed, clearance, limit):
    """distance_up_to skips exact distances far from the obstacles; the result is still
    exactly min(distance, limit), also just outside the limit around a disc's curve."""
    free = make_free(clearance)
    rng = np.random.default_rng(seed)
    points = rng.uniform(0, 10, size=(4000, 2))
    # Points just beyond the limit from the disc of radius 1 (+ clearance) at (7, 7).
    angle = rng.uniform(0, 2 * np.pi, 500)
    ring = 1.0 + clearance + limit * rng.uniform(0.98, 1.02, 500)
    points = np.concatenate([points, 7 + ring[:, None] * np.column_stack(
        [np.cos(angle), np.sin(angle)])])
    points = points[free.contains(points)]
    expected = np.minimum(free.distance_to_obstacles(points), limit)
    np.testing.assert_array_equal(free.distance_up_to(points, limit), expected)
    bare = FreeSpace(uniform_field((0, 0, 10, 10), 1.0))
    assert np.all(bare.distance_up_to(points, limit) == limit)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_compiled_clearance_equals_shapely_distance(seed):
    rng = np.random.default_rng(seed)
    obstacles = [shapely.box(2.0, 1.0, 3.0, 4.0), shapely.Point(7.0, 3.0).buffer(1.0)]
    free = FreeSpace(blob_field(obstacles=obstacles), clearance=float(rng.uniform(0, 0.3)))
    edges, rings, ring_boxes = free.boundary
    a = rng.uniform(0, 10, (30, 2))
    b = np.clip(a + rng.normal(0, 1.5, (30, 2)), 0, 10)
    lines = shapely.linestrings(np.stack([a, b], axis=1))
    expected = np.minimum(shapely.distance(free.blocked, lines), 0.8)
    # A segment inside an obstacle is 0 away from it by shapely and crosses no edge here.
    inside = shapely.within(lines, free.blocked)
    got = np.array([segment_clearance(*p, *q, edges, rings, ring_boxes, 0.8) for p, q in zip(a, b)])
    assert got[~inside] == pytest.approx(expected[~inside], abs=1e-12)
