"""What a plan minimises, as the weights the search adds up.

Each objective has a primary criterion and breaks ties by a secondary one. ``social`` plans
minimise the objective integral (invasiveness + lambda * duration) and, among paths that are
equal in it, length; ``naive`` plans minimise length and, among equally long paths, the
objective. Ties are common: wherever the crowd is empty a social path costs 0 however long it
is, and without the secondary criterion Dijkstra would take any of them (empty borders became
ring roads).

The search weight of an arc, a link or a path is ``primary + tie * secondary``. ``tie`` is
:data:`TIE_BREAK` times the ratio of the two criteria's scales on the roadmap (its arcs'
total objective over their total length), so the secondary term is about 1e-9 of the primary
one: far below any difference the integration resolves (its error is near 1e-3), far above
the rounding of a sum of thousands of arcs (near 1e-13). Every comparison between candidate
paths (tree, link, direct segment, refined path, baseline) uses these weights, so the tie
rule holds everywhere, not only in a final comparison.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

#: Relative size of the secondary criterion in a search weight.
TIE_BREAK = 1e-9

#: Least tie factor kept: the smallest normal double, so that tie * length keeps its digits.
SMALLEST_TIE = float(np.finfo(np.float64).tiny)


class Objective(str, Enum):
    """What a plan minimises: ``social`` (invasiveness + time weight) or ``naive`` (length)."""

    SOCIAL = "social"
    NAIVE = "naive"


@dataclass(frozen=True)
class Weighting:
    """The search weight of one objective: primary + ``tie`` * secondary.

    For ``social`` the primary criterion is the objective integral and ``tie`` is in
    objective units per metre; for ``naive`` the primary criterion is length (m) and ``tie``
    is in metres per objective unit.
    """

    objective: Objective
    tie: float

    def combine(self, objective: np.ndarray | float, length: np.ndarray | float):
        """Search weights from objective integrals and lengths (m) of the same shape."""
        primary, secondary = self.terms(objective, length)
        return primary + self.tie * secondary

    def terms(self, objective: np.ndarray | float, length: np.ndarray | float):
        """(primary, secondary): the criterion the weight counts in full and the one it
        counts ``tie`` times, of the objective integrals and lengths (m) given."""
        if self.objective is Objective.SOCIAL:
            return objective, length
        return length, objective

    def primary(self, objective: np.ndarray | float, length: np.ndarray | float):
        """The objective's own criterion: the objective integral, or the length (m)."""
        return self.terms(objective, length)[0]


def weighting(objective: Objective, objective_per_metre: float) -> Weighting:
    """The weighting of ``objective`` on a roadmap whose arcs cost ``objective_per_metre`` on
    average (objective units per metre; 0 in an empty crowd without a time weight)."""
    objective = Objective(objective)
    scale = float(objective_per_metre)
    # A scale so small that the tie underflows (or its inverse overflows) is a crowd too
    # sparse to weigh: treated as the empty crowd, not as a tie of 0 or inf (whose products
    # with zero objectives made every weight NaN).
    usable = (math.isfinite(scale) and scale > 0.0 and TIE_BREAK * scale >= SMALLEST_TIE
              and math.isfinite(TIE_BREAK / scale))
    if objective is Objective.SOCIAL:
        # In an empty crowd every social weight is the tie term alone: any positive factor
        # then makes the search exactly a shortest-length one.
        return Weighting(objective, TIE_BREAK * (scale if usable else 1.0))
    return Weighting(objective, TIE_BREAK / scale if usable else 0.0)
