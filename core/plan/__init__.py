"""Plans: the :class:`Planner` (roadmaps, trees and caches behind one object), the baseline
every plan is compared with (:mod:`core.plan.baseline`), refinement off the roadmap
(:mod:`core.plan.refine`), the detour budget (:mod:`core.plan.detour`) and planning on
time-dependent fields (:mod:`core.plan.timed`)."""

from core.plan.cache import PlannerCache
from core.plan.detour import DetourOutcome
from core.plan.planner import Planner, RoadmapSource
from core.plan.results import CostMatrix, PlanResult

__all__ = ["CostMatrix", "DetourOutcome", "PlanResult", "Planner", "PlannerCache",
           "RoadmapSource"]
