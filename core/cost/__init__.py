"""The cost of moving through a crowd: the invasiveness model and its optimal speed
(:mod:`core.cost.model`), the objectives a search weighs paths by
(:mod:`core.cost.objective`), and a path's timed profile and totals
(:mod:`core.cost.trajectory`). Planners see only these; none special-cases an objective."""

from core.cost.model import (
    CostModel,
    SegmentCosts,
    integrate_segments,
    invasiveness_rate,
    optimal_speed,
    segment_figures,
)
from core.cost.objective import Objective, Weighting, weighting
from core.cost.trajectory import Profile, Totals, evaluate_path, path_totals

__all__ = ["CostModel", "Objective", "Profile", "SegmentCosts", "Totals", "Weighting",
           "evaluate_path", "integrate_segments", "invasiveness_rate", "optimal_speed",
           "path_totals", "segment_figures", "weighting"]
