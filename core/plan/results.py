"""What planners answer: a plan with its baseline (:class:`PlanResult`) and a starts x goals
matrix of figures (:class:`CostMatrix`).
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as dataclass_field
from functools import cached_property

import numpy as np

from core.cost.model import CostModel
from core.cost.objective import Objective
from core.cost.trajectory import Profile, Totals, evaluate_path, sampled_path_profile
from core.field.crowd import CrowdField
from core.field.timed import TimeDependentField
from core.plan.detour import DetourOutcome
from core.roadmap.prm import (
    Roadmap,
)
from core.search.matrix import (
    PointProblem,
)
from core.search.timed import evaluate_path_at


@dataclass(frozen=True, eq=False)
class PlanResult:
    """A plan and the naive baseline on the same roadmap, both scored under the same model.

    ``path`` (K, 2) m from start to goal and ``totals`` of following it;
    ``baseline_path`` / ``baseline`` the shortest path the plan met (:mod:`core.plan.baseline`);
    ``roadmap_objective`` the objective of the roadmap path before refinement; ``detour``
    how a plan with a ``max_detour`` met it (None without one). ``profile``, the dense
    profile of the path, is evaluated on first use: the totals of a roadmap path are sums
    of its arcs' integrals, known from the trees, so an answer without a profile
    integrates nothing.
    """

    objective: Objective
    path: np.ndarray
    totals: Totals
    baseline_path: np.ndarray
    baseline: Totals
    roadmap: Roadmap
    refined: bool
    roadmap_objective: float
    field: CrowdField = dataclass_field(repr=False)
    model: CostModel = dataclass_field(repr=False)
    detour: DetourOutcome | None = None
    #: Departure (s, the field's clock) of a plan on a time-dependent field, else None.
    depart_at: float | None = None

    @property
    def arrive_at(self) -> float | None:
        """Arrival (s, the field's clock) of a plan on a time-dependent field, else None."""
        return None if self.depart_at is None else self.depart_at + self.totals.duration

    @cached_property
    def profile(self) -> Profile:
        """Where the robot is, how fast and how invasive, at every integration piece end
        (:func:`core.cost.trajectory.evaluate_path`); its last cumulative values are the totals.
        On a time-dependent field the field is taken at the robot's own time (``t`` is
        relative to the departure, :func:`core.search.timed.evaluate_path_at`)."""
        if isinstance(self.field, TimeDependentField):
            return evaluate_path_at(self.field, self.path, self.model, self.depart_at)[0]
        return evaluate_path(self.field, self.path, self.model)[0]

    def sampled_profile(self, max_points: int | None = None,
                        spacing: float | None = None) -> Profile:
        """``profile.sampled(max_points, spacing)`` (:meth:`core.cost.trajectory.Profile.sampled`):
        on a static field whose dense profile nobody asked for, integrated straight to the
        kept samples (:func:`core.cost.trajectory.sampled_path_profile`, the same samples)."""
        if "profile" in self.__dict__ or isinstance(self.field, TimeDependentField):
            return self.profile.sampled(max_points, spacing)
        return sampled_path_profile(self.field, self.path, self.model, max_points, spacing)


@dataclass(frozen=True, eq=False)
class CostMatrix:
    """Starts x goals figures of the best roadmap paths, (S, G) arrays, NaN where no path:
    objective, invasiveness, duration (s) and length (m)."""

    objective: np.ndarray
    invasiveness: np.ndarray
    duration: np.ndarray
    length: np.ndarray
    trees_grown: int
    #: The starts and goals whose rows or columns are NaN because they cannot be used,
    #: starts first, each side by index.
    problems: tuple[PointProblem, ...] = ()
