"""A robot site's own files, as its navigation stack keeps them: Nav2 maps in
(:mod:`core.site.occupancy` reads a map_server YAML and its image into an occupancy grid by
map_server's rules; :mod:`core.site.polygons` turns the grid's blocked pixels into the
obstacle polygons a crowd field takes), and Nav2 route-server graphs scored by the crowd
(:mod:`core.site.route_graph`)."""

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

__all__ = ["BLOCKED_EDGE_COST", "OccupancyMap", "RouteGraph", "SegmentScores",
           "annotate_route_graph", "blocked_polygons", "blocked_rectangles", "edge_costs",
           "image_size", "parse_route_graph", "read_map", "score_route_graph", "score_segments"]
