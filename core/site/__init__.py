"""A robot site's own files, as its navigation stack keeps them, and what that stack reads
back: Nav2 maps in (:mod:`core.site.occupancy` reads a map_server YAML and its image by
map_server's rules; :mod:`core.site.polygons` turns the blocked pixels into the obstacle
polygons a crowd field takes); Nav2 route-server graphs scored by the crowd
(:mod:`core.site.route_graph`); a plan's path as timed poses for nav_msgs/Path and Open-RMF
(:mod:`core.site.nav_path`); a field's optimal speed as a mask for Nav2's speed filter
(:mod:`core.site.speed_mask`)."""

from core.site.nav_path import NavPoses, pose_count, poses_along
from core.site.occupancy import OccupancyMap, image_size, read_map
from core.site.polygons import blocked_polygons, blocked_rectangles
from core.site.route_graph import (
    BLOCKED_EDGE_COST,
    RouteGraph,
    SegmentScores,
    annotate_route_graph,
    edge_costs,
    parse_route_graph,
    score_route_graph,
    score_segments,
)
from core.site.speed_mask import (
    SpeedMask,
    filter_info_yaml,
    map_yaml,
    pgm_bytes,
    speed_mask,
    speed_pixels,
)

__all__ = ["BLOCKED_EDGE_COST", "NavPoses", "OccupancyMap", "RouteGraph", "SegmentScores",
           "SpeedMask", "annotate_route_graph", "blocked_polygons", "blocked_rectangles",
           "edge_costs", "filter_info_yaml", "image_size", "map_yaml", "parse_route_graph",
           "pgm_bytes", "pose_count", "poses_along", "read_map", "score_route_graph",
           "score_segments", "speed_mask", "speed_pixels"]
