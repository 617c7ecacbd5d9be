"""What a site's robot stack (Nav2, Open-RMF) reads: a plan's path as poses every few
centimetres with their times (:mod:`core.site.nav_path`), and a field's optimal speed as a
speed-limit mask for Nav2's speed filter (:mod:`core.site.speed_mask`)."""

from core.site.nav_path import NavPoses, pose_count, poses_along
from core.site.speed_mask import (
    SpeedMask,
    filter_info_yaml,
    map_yaml,
    pgm_bytes,
    speed_mask,
    speed_pixels,
)

__all__ = ["NavPoses", "SpeedMask", "filter_info_yaml", "map_yaml", "pgm_bytes",
           "pose_count", "poses_along", "speed_mask", "speed_pixels"]
