"""Laws of poses along a path (core.site.nav_path): spacing, on the path, headings,
times from the profile, the goal exact and its time the plan's duration."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from core import CostModel, Planner, RoadmapParams
from core.errors import InvalidParameterError
from core.site import NavPoses, pose_count, poses_along
from tests.core.conftest import EAST_BOX, east_flow_field, vortex_field


def arc_lengths(path: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])


def assert_pose_laws(path: np.ndarray, poses: NavPoses, spacing: float) -> None:
    """Spacing along the path, poses on it at their arc length, headings along their
    segment, unit quaternions, start and goal exact, times non-decreasing."""
    cumulative = arc_lengths(path)
    length = cumulative[-1]
    gaps = np.diff(poses.s)
    assert len(poses) == pose_count(length, spacing)
    np.testing.assert_allclose(gaps[:-1], spacing, rtol=0, atol=1e-9)
    if len(gaps):
        assert 0 < gaps[-1] <= spacing + 1e-9
    assert (poses.x[0], poses.y[0]) == tuple(path[0])
    assert (poses.x[-1], poses.y[-1]) == tuple(path[-1])
    line = shapely.LineString(path)
    points = shapely.points(poses.x, poses.y)
    np.testing.assert_allclose(shapely.distance(line, points), 0, atol=1e-9)
    # Each pose is where its arc length puts it on the path.
    along = line.interpolate(poses.s)
    np.testing.assert_allclose(shapely.get_coordinates(along),
                               np.column_stack([poses.x, poses.y]), atol=1e-9)
    # The heading is that of the segment the pose starts (the last pose: ends).
    step = np.hypot(*np.diff(path, axis=0).T)
    p = path[np.concatenate([[True], step > 0])]
    c = arc_lengths(p)
    segment = np.clip(np.searchsorted(c, poses.s, side="right") - 1, 0, len(p) - 2)
    d = p[segment + 1] - p[segment]
    np.testing.assert_allclose(poses.yaw, np.arctan2(d[:, 1], d[:, 0]), atol=1e-12)
    q = poses.quaternions()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(q[:, :2], 0.0)
    np.testing.assert_allclose(2 * np.arctan2(q[:, 2], q[:, 3]), poses.yaw, atol=1e-12)
    assert np.all(np.diff(poses.t) >= 0)


paths = st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=2, max_size=8)


@settings(max_examples=200, deadline=None)
@given(paths, st.floats(0.01, 5.0))
def test_poses_on_any_polyline_keep_the_laws(points, spacing):
    path = np.asarray(points, dtype=float)
    # Shapely's distance to a line of subnormal length is inf: the laws are checked on
    # paths of at least a micrometre (shorter ones: test_a_path_of_no_length_...).
    assume(arc_lengths(path)[-1] > 1e-6)
    s = arc_lengths(path)
    t = 2.0 * s  # half a metre a second
    poses = poses_along(path, s, t, np.full_like(s, 0.5), spacing)
    assert_pose_laws(path, poses, spacing)
    np.testing.assert_allclose(poses.t, 2.0 * poses.s, rtol=1e-12, atol=1e-9)
    assert poses.t[-1] == t[-1]


def test_a_waypoint_on_a_pose_takes_the_outgoing_heading():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    s = arc_lengths(path)
    poses = poses_along(path, s, s, np.ones(3), 0.5)
    np.testing.assert_allclose(poses.s, [0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_allclose(poses.yaw, [0, 0, np.pi / 2, np.pi / 2, np.pi / 2])


def test_a_length_that_is_a_multiple_of_the_spacing_up_to_rounding_has_no_sliver():
    path = np.array([[0.0, 0.0], [0.3, 0.0], [0.3, 0.0], [0.3, 0.6]])  # repeated waypoint
    s = arc_lengths(path)
    poses = poses_along(path, s, s, np.ones(4), 0.1)
    assert len(poses) == 10 and np.diff(poses.s).min() > 0.1 - 1e-9
    assert poses.yaw[-1] == pytest.approx(np.pi / 2)


def test_a_path_of_no_length_is_one_pose():
    path = np.array([[2.0, 3.0], [2.0, 3.0]])
    poses = poses_along(path, np.zeros(2), np.zeros(2), np.ones(2), 0.05)
    assert len(poses) == 1 and (poses.x[0], poses.y[0], poses.t[0]) == (2.0, 3.0, 0.0)


@pytest.mark.parametrize("spacing", [0.0, -1.0, float("nan"), float("inf")])
def test_a_spacing_must_be_a_positive_length(spacing):
    path = np.array([[0.0, 0.0], [1.0, 0.0]])
    with pytest.raises(InvalidParameterError):
        poses_along(path, [0, 1], [0, 1], [1, 1], spacing)


@pytest.mark.parametrize("make, start, goal", [
    (vortex_field, (1.0, 2.0), (9.0, 8.0)),
    (east_flow_field, (9.0, 5.0), (1.0, 5.0)),
])
def test_poses_of_a_plan_follow_its_profile_and_arrive_at_its_duration(make, start, goal):
    result = Planner(make()).plan(start, goal, roadmap=RoadmapParams(samples=400),
                                  model=CostModel(min_speed=0.1, max_speed=1.5))
    p = result.profile
    poses = poses_along(result.path, p.s, p.t, p.speed, 0.05)
    assert_pose_laws(result.path, poses, 0.05)
    assert abs(poses.t[-1] - result.totals.duration) <= 1e-9
    # Speeds are the profile's, so within the robot's limits.
    assert np.all((poses.speed >= 0.1 - 1e-12) & (poses.speed <= 1.5 + 1e-12))
    if make is east_flow_field:  # the box stays clear of every pose
        assert shapely.distance(EAST_BOX, shapely.points(poses.x, poses.y)).min() >= -1e-9
