"""Nav2's forms of the service's answers: a plan as nav_msgs/Path JSON with its timing, and a
field's speed mask as the zip of map_server's image and YAML and the speed filter's
parameters. The geometry is core's (:mod:`core.site`); this module lays it out."""

from __future__ import annotations

import io
import zipfile
from typing import Any

import numpy as np

from core import PlanResult
from core.site import (
    SpeedMask,
    filter_info_yaml,
    map_yaml,
    pgm_bytes,
    pose_count,
    poses_along,
)
from service.convert import roadmap_info, totals_json
from service.problems import limit_exceeded

#: The names of the speed mask archive's members.
MASK_IMAGE, MASK_YAML, FILTER_INFO = "speed_mask.pgm", "speed_mask.yaml", "filter_info.yaml"


def ros_stamps(seconds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """builtin_interfaces/Time of instants ``seconds`` (s): whole seconds (floored, so a
    negative instant keeps 0 <= nanosec) and nanoseconds, rounded, carried into the seconds
    when they round to 10^9."""
    seconds = np.asarray(seconds, dtype=np.float64)
    sec = np.floor(seconds)
    nanosec = np.rint((seconds - sec) * 1e9)
    carry = nanosec >= 1e9
    sec, nanosec = sec + carry, np.where(carry, 0.0, nanosec)
    return sec.astype(np.int64), nanosec.astype(np.int64)


def nav_path_json(result: PlanResult, spacing: float, frame_id: str,
                  max_poses: int) -> dict[str, Any]:
    """A plan as nav_msgs/Path JSON (``header``, ``poses``) with one ``timing`` entry per
    pose, the plan's ``totals`` and its ``roadmap``. Poses every ``spacing`` m along the
    path (:func:`core.site.poses_along`), stamped departure + their time; the header's stamp
    is the departure (0 on a static field). More than ``max_poses`` poses: a 413 naming
    /path_density, checked before any is made."""
    count = pose_count(result.totals.length, spacing)
    if count > max_poses:
        raise limit_exceeded("poses of a nav_path (length / path_density + 1)", max_poses,
                             count, "/path_density")
    p = result.profile
    poses = poses_along(result.path, p.s, p.t, p.speed, spacing)
    depart = 0.0 if result.depart_at is None else float(result.depart_at)
    sec, nanosec = ros_stamps(depart + poses.t)
    q = poses.quaternions()
    header_sec, header_nanosec = ros_stamps(np.array([depart]))
    # One dict per pose is the answer's shape; everything else was computed on arrays, and
    # tolist() hands Python floats and ints at C speed.
    entries = [{"header": {"frame_id": frame_id, "stamp": {"sec": s, "nanosec": n}},
                "pose": {"position": {"x": x, "y": y, "z": 0.0},
                         "orientation": {"x": 0.0, "y": 0.0, "z": qz, "w": qw}}}
               for s, n, x, y, qz, qw in zip(sec.tolist(), nanosec.tolist(), poses.x.tolist(),
                                             poses.y.tolist(), q[:, 2].tolist(),
                                             q[:, 3].tolist())]
    timing = [{"t": t, "speed": v} for t, v in zip(poses.t.tolist(), poses.speed.tolist())]
    return {"header": {"frame_id": frame_id, "stamp": {"sec": int(header_sec[0]),
                                                       "nanosec": int(header_nanosec[0])}},
            "poses": entries, "timing": timing, "totals": totals_json(result.totals),
            "roadmap": roadmap_info(result.roadmap)}


def speed_mask_zip(mask: SpeedMask, filter_info_topic: str = "/costmap_filter_info",
                   mask_topic: str = "/speed_filter_mask") -> bytes:
    """The zip answer of a speed mask: ``speed_mask.pgm`` (the image), ``speed_mask.yaml``
    (map_server's description of it) and ``filter_info.yaml`` (the CostmapFilterInfo
    server's parameters), deflated (a mask is mostly runs of a few values)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(MASK_IMAGE, pgm_bytes(mask.percent))
        archive.writestr(MASK_YAML, map_yaml(MASK_IMAGE, mask.resolution, mask.origin))
        archive.writestr(FILTER_INFO, filter_info_yaml(filter_info_topic, mask_topic))
    return buffer.getvalue()
