"""A plan's path as the poses a Nav2 controller follows: evenly spaced along the path, each
headed along it, with the time and speed of the plan's profile there."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import InvalidParameterError


@dataclass(frozen=True, eq=False)
class NavPoses:
    """Poses along a path, each an (N,) float64 array: position ``x``, ``y`` (m), heading
    ``yaw`` (rad, counter-clockwise from +x), arc length ``s`` (m), time since departure
    ``t`` (s) and ``speed`` (m/s) of the profile there."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    s: np.ndarray
    t: np.ndarray
    speed: np.ndarray

    def __len__(self) -> int:
        return len(self.x)

    def quaternions(self) -> np.ndarray:
        """(N, 4) unit quaternions (x, y, z, w) of the headings: rotations about z by yaw,
        (0, 0, sin(yaw / 2), cos(yaw / 2)), as geometry_msgs/Quaternion holds them."""
        q = np.zeros((len(self.yaw), 4))
        q[:, 2] = np.sin(self.yaw / 2)
        q[:, 3] = np.cos(self.yaw / 2)
        return q


def pose_count(length: float, spacing: float) -> int:
    """How many poses :func:`poses_along` puts on a path of ``length`` m at ``spacing`` m:
    one every ``spacing`` from the start, and the goal (without a near-duplicate of it when
    the length is a multiple of the spacing up to rounding)."""
    if length <= 0:
        return 1
    # 1e-9 of a gap: a length that is a multiple of the spacing but for rounding would
    # otherwise get a last gap of a femtometre. A path of any length keeps its start.
    return max(2, int(np.ceil(length / spacing - 1e-9)) + 1)


def poses_along(path: np.ndarray, profile_s: np.ndarray, profile_t: np.ndarray,
                profile_speed: np.ndarray, spacing: float) -> NavPoses:
    """Poses every ``spacing`` metres of arc length along ``path`` (K, 2) m, the first at
    its start and the last exactly at its goal (the last gap is at most ``spacing``), each
    headed along the segment it lies on: at a waypoint the outgoing segment, at the goal the
    incoming one (zero-length segments are skipped). Times (s since departure) and speeds
    (m/s) are the profile's (``profile_s`` m non-decreasing, ``profile_t`` s,
    ``profile_speed`` m/s, as :class:`core.cost.trajectory.Profile` holds them) interpolated
    linearly in arc length; the goal's are the profile's last, so its time is the plan's
    duration. Raises :class:`InvalidParameterError` for a spacing that is not a positive
    finite number of metres."""
    if not (np.isfinite(spacing) and spacing > 0):
        raise InvalidParameterError(f"spacing must be a positive finite distance (m), got "
                                    f"{spacing}", parameter="spacing")
    path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    step = np.hypot(*np.diff(path, axis=0).T)
    # Repeated waypoints have no heading: dropped, so every segment left has a direction.
    path = path[np.concatenate([[True], step > 0])]
    step = step[step > 0]
    profile_s = np.asarray(profile_s, dtype=np.float64)
    profile_t = np.asarray(profile_t, dtype=np.float64)
    profile_speed = np.asarray(profile_speed, dtype=np.float64)
    if len(path) < 2:  # start == goal: one pose, standing
        zero = np.zeros(1)
        return NavPoses(path[:1, 0].copy(), path[:1, 1].copy(), zero, zero.copy(),
                        profile_t[-1:].copy(), profile_speed[-1:].copy())
    cumulative = np.concatenate([[0.0], np.cumsum(step)])
    length = float(cumulative[-1])
    count = pose_count(length, spacing)
    s = np.arange(count, dtype=np.float64) * spacing
    s[-1] = length
    # side="right": a pose exactly at a waypoint takes the segment leaving it; the goal's
    # index (K - 1) is clipped to the last segment, the one arriving.
    segment = np.clip(np.searchsorted(cumulative, s, side="right") - 1, 0, len(step) - 1)
    delta = path[segment + 1] - path[segment]
    fraction = ((s - cumulative[segment]) / step[segment])[:, None]
    xy = path[segment] + fraction * delta
    xy[0], xy[-1] = path[0], path[-1]  # exactly the start and the goal, not up to rounding
    yaw = np.arctan2(delta[:, 1], delta[:, 0])
    # The profile integrates the same path, its last s is this length up to rounding: the
    # profile's s is rescaled onto it, so that the goal meets the profile's last sample.
    scale = length / profile_s[-1] if profile_s[-1] > 0 else 1.0
    t = np.interp(s, profile_s * scale, profile_t)
    speed = np.interp(s, profile_s * scale, profile_speed)
    t[-1], speed[-1] = profile_t[-1], profile_speed[-1]
    return NavPoses(xy[:, 0].copy(), xy[:, 1].copy(), yaw, s, t, speed)
