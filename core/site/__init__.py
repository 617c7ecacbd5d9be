"""What a site's robot stack (Nav2, Open-RMF) reads: a plan's path as poses every few
centimetres with their times (:mod:`core.site.nav_path`)."""

from core.site.nav_path import NavPoses, pose_count, poses_along

__all__ = ["NavPoses", "pose_count", "poses_along"]
