"""Sites a robot is deployed in, as the robot's own navigation stack describes them: Nav2
route-server graphs scored by the crowd (:mod:`core.site.route_graph`)."""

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

__all__ = ["BLOCKED_EDGE_COST", "RouteGraph", "SegmentScores", "annotate_route_graph",
           "edge_costs", "parse_route_graph", "score_route_graph", "score_segments"]
