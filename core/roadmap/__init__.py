"""PRM* roadmaps: the free space a robot's centre may use (:mod:`core.roadmap.free_space`),
samples drawn in it (:mod:`core.roadmap.sampling`), and the roadmap built over them with its
directed arc costs (:mod:`core.roadmap.prm`)."""

from core.roadmap.free_space import FreeSpace
from core.roadmap.prm import (
    ArcCosts,
    Connection,
    Progress,
    Roadmap,
    RoadmapParams,
    build_roadmap,
    check_edge_budget,
    expected_edges,
    integrate_arcs,
    prm_neighbours,
    prm_radius,
    restore_roadmap,
    roadmap_key,
)
from core.roadmap.sampling import Sampler

__all__ = ["ArcCosts", "Connection", "FreeSpace", "Progress", "Roadmap", "RoadmapParams",
           "Sampler", "build_roadmap", "check_edge_budget", "expected_edges", "integrate_arcs",
           "prm_neighbours", "prm_radius", "restore_roadmap", "roadmap_key"]
