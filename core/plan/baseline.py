"""The baseline rule: which path an answer reports as its naive plan.

Every planner (static, capped, time-dependent) meets several candidate paths for one
request: the refined naive path, the refined social path and, with a cap or a time axis, the
plan it finally answers. Refinement is local, so any of them may come out shortest. The
baseline is the shortest of them (:func:`shortest`), and a ``naive`` request answers the
baseline of the ``social`` request with the same options, so that

- a naive answer is never longer than the social answer of the same request, and the two
  answers' ``naive`` members are the same path with the same totals;
- a capped plan's ``detour`` (length over the baseline's length) is never below 1.

Kept in one place so that no planner can drift from it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from core.cost.objective import Objective, Weighting
from core.cost.trajectory import Totals

__all__ = ["Route", "best", "settle", "shortest"]


class Route(NamedTuple):
    """A candidate answer: waypoints ``path`` (K, 2) m, its ``totals`` and the objective of
    the roadmap path it came from before refinement (what a plan reports as its
    ``roadmap_objective``)."""

    path: np.ndarray
    totals: Totals
    roadmap_objective: float


def shortest(routes: Sequence[Route]) -> Route:
    """The baseline among candidate routes: the least length (m); among equally long ones the
    least objective; among equal ones the first given (callers give the naive path first).

    Compared by (length, objective) rather than by the naive search weight (length + a tie
    factor times the objective) so that "never longer" holds exactly, not only up to the tie
    term; the two orders differ only where lengths agree to about 1e-9.
    """
    return min(routes, key=lambda r: (r.totals.length, r.totals.objective))


def best(routes: Sequence[Route], weighting: Weighting) -> Route:
    """The route of least search weight under ``weighting`` (objective integral + tie x
    length for a social one), the first given among equal ones: callers list the baseline
    last, so it is taken only where it is strictly better."""
    return min(routes, key=lambda r: float(weighting.combine(r.totals.objective,
                                                             r.totals.length)))


def settle(objective: Objective, answer: Route, baseline: Route) -> tuple[Route, Route]:
    """(answer, baseline) of a request for ``objective``, given the social ``answer`` a
    planner chose and the ``baseline`` it had so far: the baseline becomes the answer where
    that is shorter, and a naive request answers the baseline."""
    baseline = shortest([baseline, answer])
    return (baseline if Objective(objective) is Objective.NAIVE else answer), baseline
