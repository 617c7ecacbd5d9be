"""crowdpath core: minimally invasive robot navigation through crowd flow fields.

A plain library (numpy, scipy, shapely): build a :class:`CrowdField`, make a
:class:`Planner` over it, and ask for plans, batches, cost matrices and trees.

>>> from core import Planner, RoadmapParams, uniform_field
>>> field = uniform_field((0, 0, 10, 10), density=1.0, velocity=(1.0, 0.0), variance=0.25)
>>> result = Planner(field).plan((1, 1), (9, 9), roadmap=RoadmapParams(samples=500))
>>> round(result.totals.length, 1) >= 11.3
True
"""

# First: where numba caches the kernels the next imports define (a read-only install with no
# writable cache anywhere would otherwise fail to define them).
from core.compute import ByteLRUCache, CacheStats, Cancellation, KernelCache, kernel_cache
from core.cost import (
    CostModel,
    Objective,
    Profile,
    SegmentCosts,
    Totals,
    Weighting,
    evaluate_path,
    integrate_segments,
    invasiveness_rate,
    optimal_speed,
)
from core.errors import (
    BlockedPointError,
    CancelledError,
    InvalidFieldError,
    InvalidMapError,
    InvalidObstacleError,
    InvalidParameterError,
    LimitExceededError,
    NoConnectionError,
    NoPathError,
    OutOfBoundsError,
    PlanningError,
)
from core.field import Bounds, CrowdField, FlowComponent, FlowSample, uniform_field
from core.plan import CostMatrix, Planner, PlannerCache, PlanResult, RoadmapSource
from core.roadmap import (
    ArcCosts,
    Connection,
    FreeSpace,
    Progress,
    Roadmap,
    RoadmapParams,
    Sampler,
    build_roadmap,
    check_edge_budget,
    expected_edges,
    integrate_arcs,
    prm_neighbours,
    prm_radius,
    restore_roadmap,
    roadmap_key,
)
from core.search import PointLink, ShortestPathTree, TreeDirection
from core.warmup import KernelWarmUp, kernels, warm_up

__all__ = [
    "ArcCosts", "BlockedPointError", "Bounds", "ByteLRUCache", "CacheStats", "Cancellation",
    "CancelledError", "Connection",
    "CostMatrix", "CostModel", "CrowdField", "FlowComponent", "FlowSample", "FreeSpace",
    "InvalidFieldError", "InvalidMapError", "InvalidObstacleError", "InvalidParameterError",
    "KernelCache", "KernelWarmUp",
    "LimitExceededError", "NoConnectionError", "NoPathError", "Objective", "OutOfBoundsError",
    "PlanResult", "Planner", "PlannerCache", "Progress", "RoadmapSource", "PlanningError", "PointLink", "Profile",
    "Roadmap", "RoadmapParams", "Sampler", "SegmentCosts", "ShortestPathTree", "Totals",
    "TreeDirection", "Weighting", "build_roadmap", "check_edge_budget", "evaluate_path",
    "expected_edges", "integrate_arcs", "integrate_segments", "kernel_cache", "kernels",
    "invasiveness_rate", "optimal_speed", "prm_neighbours", "prm_radius", "restore_roadmap",
    "roadmap_key", "uniform_field", "warm_up",
]
