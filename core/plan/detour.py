"""Detour budget: the least invasive roadmap path whose length stays within a cap.

The paper's objective alone can send a robot on long detours (2.6 times the shortest path
on a real shopping-centre hour). With ``max_detour`` = k a plan minimises the social search
weight (objective integral + tie * length, :mod:`core.cost.objective`) among roadmap paths of
length at most k times the naive path's length: a resource-constrained shortest path.

How: Lagrangian relaxation on length. Per arc the objective and the length are both known,
so the relaxed weight objective + (tie + mu) * length is one more Dijkstra with no new
integration (a social :class:`~core.cost.objective.Weighting` whose tie is tie + mu). The
multiplier is searched by the hull method (Handler and Zang, 1980): start from the social
path (mu = 0, too long) and the naive path (mu -> inf, within the cap); the next mu is the
one at which the best too-long and the best short-enough path met so far weigh the same;
a search at that mu either finds a path below the line between them (which replaces one of
the two) or proves the line an edge of the lower convex hull of (length, weight) over all
paths, and the search stops. It takes a handful of Dijkstras (each cached as a tree).

The duality gap is closed by keeping the best path within the cap met during the whole
search, not only the last one; every search also gives a lower bound (weight + mu * (length -
budget) of the path it found, at most the best capped weight met) on the best capped weight,
reported so a caller can see how far from optimal the
answer can be (zero when the optimum is a hull vertex, usually small otherwise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable, Generic, TypeVar

from core.errors import InvalidParameterError

__all__ = ["DetourOutcome", "MAX_DETOUR_SEARCHES", "Candidate", "search_multiplier",
           "check_max_detour"]

#: Most Lagrangian searches (Dijkstras) of one capped plan. On the benchmark scenes the hull
#: search ended after 2 to 6; the cap only bounds pathological cases.
MAX_DETOUR_SEARCHES = 12

#: Relative tolerance under which two search weights count as equal (the trees sum
#: thousands of arcs; their rounding is near 1e-13).
WEIGHT_TOLERANCE = 1e-9

P = TypeVar("P")


@dataclass(frozen=True)
class Candidate(Generic[P]):
    """A roadmap path met by the search: ``weight`` is its social search weight (objective
    + tie * length), ``length`` in metres, ``path`` whatever the caller keeps with it."""

    weight: float
    length: float
    path: P


@dataclass(frozen=True)
class DetourOutcome:
    """How a capped plan met its cap.

    ``max_detour``: the cap (a ratio, >= 1). ``detour``: the achieved ratio, the plan's
    length over the naive path's length (both in metres, the naive path the one the answer
    reports as its baseline). ``multiplier``: the Lagrange multiplier on length of the last
    search, in objective units per metre (0 when the uncapped plan already met the cap, None
    when the naive path is the answer because no other roadmap path fits). ``binding``: the
    uncapped plan was longer than the cap allows. ``naive_only``: the answer is the naive
    path. ``searches``: Dijkstras of the multiplier search. ``lower_bound``: a lower bound on
    the social search weight of any roadmap path within the cap (-inf if no search ran).
    """

    max_detour: float
    detour: float
    multiplier: float | None
    binding: bool
    naive_only: bool
    searches: int
    lower_bound: float

    def measured(self, length: float, baseline_length: float,
                 naive: bool = False) -> DetourOutcome:
        """This outcome with ``detour`` = ``length`` / ``baseline_length`` (m / m; 1 for a
        zero-length baseline), the plan's and the final baseline's
        (:mod:`core.plan.baseline`). ``naive``: the outcome of a naive request, which answers the
        baseline itself (ratio 1, no multiplier, no bound; the searches are the ones its
        baseline needed)."""
        if naive:
            return replace(self, detour=1.0, multiplier=None, binding=False, naive_only=True,
                           lower_bound=-math.inf)
        ratio = length / baseline_length if baseline_length > 0 else 1.0
        return replace(self, detour=ratio)


def check_max_detour(max_detour: float | None) -> float | None:
    """``max_detour`` as a float, or the InvalidParameterError saying why it cannot be."""
    if max_detour is None:
        return None
    value = float(max_detour)
    if not math.isfinite(value) or value < 1.0:
        raise InvalidParameterError(
            f"max_detour must be a finite number >= 1 (the most a plan may be as long as the "
            f"naive path, as a ratio), got {max_detour!r}", parameter="max_detour")
    return value


def search_multiplier(
    solve: Callable[[float], Candidate[P]],
    social: Candidate[P],
    naive: Candidate[P],
    budget: float,
    max_searches: int = MAX_DETOUR_SEARCHES,
) -> tuple[Candidate[P] | None, float | None, int, float]:
    """The best path within ``budget`` (m) the hull search meets.

    ``solve(mu)`` returns the path minimising weight + mu * length; ``social`` is that path
    at mu = 0 and ``naive`` the shortest path. Returns (best candidate within the budget or
    None if not even the naive path fits, the last multiplier (0 if the social path fits,
    None if nothing fits), searches run, lower bound on the best weight within the budget).
    """
    if social.length <= budget:
        return social, 0.0, 0, social.weight
    if naive.length > budget:
        return None, None, 0, math.inf
    feasible, infeasible, best = naive, social, naive
    lower = -math.inf
    mu = math.inf
    searches = 0
    while searches < max_searches:
        gap = infeasible.length - feasible.length
        if not gap > 0:
            break
        mu = max((feasible.weight - infeasible.weight) / gap, 0.0)
        line = feasible.weight + mu * feasible.length
        found = solve(mu)
        searches += 1
        relaxed = found.weight + mu * found.length
        # The dual bound w + mu (l - budget), not relaxed - mu budget: mu can be ~1e16 when
        # two paths' lengths differ by an ulp, and the difference of two such products
        # loses whole units. A fitting path bounds the optimum from above.
        lower = min(max(lower, found.weight + mu * (found.length - budget)), best.weight)
        if relaxed >= line - WEIGHT_TOLERANCE * abs(line):
            break  # no path lies below the line: it is an edge of the hull
        if found.length <= budget:
            feasible = found
            if found.weight < best.weight:
                best = found
        else:
            infeasible = found
        if best.weight - lower <= WEIGHT_TOLERANCE * abs(best.weight):
            break
    return best, mu, searches, lower
