"""The capped part of a plan (``max_detour``): the Lagrangian multiplier search over trees
(:mod:`core.plan.detour`) and the refinement that must keep the cap.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from core.cost.objective import Objective, Weighting
from core.cost.trajectory import Totals
from core.plan.baseline import Route, best
from core.plan.cache import NotCached
from core.plan.detour import Candidate, DetourOutcome, search_multiplier
from core.plan.links import (
    QueryLinks,
)
from core.plan.refine import quick_refine_scored
from core.roadmap.prm import (
    ArcCosts,
)
from core.search.trees import (
    ShortestPathTree,
    TreeDirection,
    Within,
    grow_trees,
    within_vertices,
)

if TYPE_CHECKING:  # pragma: no cover - the planner owns and calls this module
    from core.plan.planner import Planner


class CappedPlan:
    """The capped part of one plan (``max_detour``): the multiplier search over Lagrangian
    trees (cached like the plan's own trees, keyed by their multiplier) and the refinement,
    which must keep the cap."""

    def __init__(self, planner: Planner, links: QueryLinks, arcs: ArcCosts,
                 prefer: TreeDirection, cached_only: bool, refine: bool,
                 max_segment: float) -> None:
        self.planner, self.links, self.arcs = planner, links, arcs
        self.prefer, self.cached_only = prefer, cached_only
        self.refine, self.max_segment = refine, max_segment
        self.social = arcs.weighting(Objective.SOCIAL)
        self.met: list[ShortestPathTree] = []
        self.budget = math.inf  # set by plan; the searches keep to its ellipse
        self._within: Within | None = None

    def plan(self, max_detour: float, uncapped: Route, social_route: Route,
             naive_route: Route, baseline: Route) -> tuple[Route, DetourOutcome]:
        """The capped social plan and how it met the cap, given the uncapped social plan,
        the social and naive roadmap routes and the baseline so far (whose length the cap
        multiplies). The outcome's ``detour`` is against that baseline: the caller measures
        it again against the final one (:meth:`DetourOutcome.measured`)."""
        reference = baseline.totals.length
        budget = max_detour * reference
        self.budget = budget

        def ratio(t: Totals) -> float:
            return t.length / reference if reference > 0 else 1.0

        totals = uncapped.totals
        if totals.length <= budget:
            social_weight = float(self.social.combine(social_route.totals.objective,
                                                      social_route.totals.length))
            return uncapped, DetourOutcome(max_detour, ratio(totals), 0.0, False,
                                           uncapped is baseline, 0, social_weight)
        if max_detour == 1.0:  # nothing is shorter than the naive path: no search needed
            return baseline, DetourOutcome(max_detour, 1.0, None, True, True, 0, -math.inf)

        def candidate(route: Route) -> Candidate:
            t = route.totals
            return Candidate(float(self.social.combine(t.objective, t.length)), t.length, route)

        def solve(mu: float) -> Candidate:
            relaxed = Weighting(Objective.SOCIAL, self.social.tie + mu)
            path, totals = self.planner._read_route(self.links, self._tree(mu, relaxed),
                                                    relaxed)
            return candidate(Route(path, totals, totals.objective))

        naive_candidate = candidate(naive_route)
        found, mu, searches, lower = search_multiplier(solve, candidate(social_route),
                                                       naive_candidate, budget)
        if found is not None and mu is not None and searches:
            via = self._via(mu, budget)
            if via is not None and via.weight < found.weight:
                found = via
                searches += 1
        if found is None or found is naive_candidate:
            return baseline, DetourOutcome(max_detour, ratio(baseline.totals), mu, True, True,
                                           searches, lower)
        raw: Route = found.path
        options = [raw]
        if self.refine:
            planner, rm = self.planner, self.links.roadmap
            table = planner.refinement_table(self.links.model, self.cached_only)
            # Refined under the relaxed cost (which the capped path minimises, so it stays
            # about as long) and under the social cost alone; kept only within the cap.
            for w in (Weighting(Objective.SOCIAL, self.social.tie + mu), self.social):
                refined, refined_totals = quick_refine_scored(
                    planner.field, rm.free, raw.path, self.links.model, w, self.max_segment,
                    raw.totals, table)
                if refined_totals.length <= budget:
                    options.append(Route(refined, refined_totals, raw.roadmap_objective))
        options.append(baseline)
        chosen = best(options, self.social)
        return chosen, DetourOutcome(max_detour, ratio(chosen.totals), mu, True,
                                     chosen is baseline, searches, lower)

    def _via(self, mu: float, budget: float) -> Candidate | None:
        """Closing the duality gap: the best path within ``budget`` that runs along a tree
        from the start to some vertex v and along a tree from v to the goal, over every v
        and every pair of a tree of the search (one direction) and the tree of the last
        multiplier in the other direction (one more Dijkstra); None if none fits.

        The hull search only meets paths on the lower convex hull of (length, weight);
        these via-vertex paths fill the lengths between hull vertices (which is where the
        optimum lies when the gap is not zero), at the cost of a vectorised minimum per
        tree."""
        relaxed = Weighting(Objective.SOCIAL, self.social.tie + mu)
        other = (TreeDirection.FROM_ROOT if self.prefer is TreeDirection.TO_ROOT
                 else TreeDirection.TO_ROOT)
        opposite = self._tree(mu, relaxed, other)
        n = self.arcs.roadmap.vertex_count
        tie = self.social.tie
        best: tuple[float, ShortestPathTree, int] | None = None
        for tree in self.met:
            crit = tree.criteria[:n] + opposite.criteria[:n]  # objective, ..., length
            weight = crit[:, 0] + tie * crit[:, 3]
            weight[~(crit[:, 3] <= budget)] = np.inf
            v = int(np.argmin(weight))
            if np.isfinite(weight[v]) and (best is None or weight[v] < best[0]):
                best = (float(weight[v]), tree, v)
        if best is None:
            return None
        _, tree, v = best
        from_start, to_goal = ((opposite, tree) if self.prefer is TreeDirection.TO_ROOT
                               else (tree, opposite))
        rm = self.arcs.roadmap
        chain = np.concatenate([from_start.chain(v)[::-1], to_goal.chain(v)[1:]])
        path = np.vstack([self.links.start_point, rm.vertices[chain], self.links.goal_point])
        c = from_start.criteria[v] + to_goal.criteria[v]
        totals = Totals(invasiveness=float(c[1]), objective=float(c[0]), length=float(c[3]),
                        duration=float(c[2]))
        return Candidate(float(self.social.combine(totals.objective, totals.length)),
                         totals.length, Route(path, totals, totals.objective))

    def _tree(self, mu: float, weighting: Weighting,
              direction: TreeDirection | None = None) -> ShortestPathTree:
        """The tree of the relaxed weighting at multiplier ``mu`` in ``direction`` (default:
        from the cache rooted at the goal or at the start, else grown toward ``prefer``'s
        root), cached. Trees of the search (not the one ``direction`` asks for) are kept in
        ``met``."""
        planner, links = self.planner, self.links
        # Keyed by the ellipse too: the tree only spans the vertices the budget allows.
        prefix = (*planner._scope, links.params.token(), links.model.token(),
                  f"social+{mu!r}", f"within {self.budget!r}",
                  *map(float, links.start_point), *map(float, links.goal_point))
        to_goal = (*prefix, TreeDirection.TO_ROOT.value, *map(float, links.goal_point))
        from_start = (*prefix, TreeDirection.FROM_ROOT.value, *map(float, links.start_point))
        wanted = direction or self.prefer
        if direction is None:
            tree = planner.cache.trees.get(to_goal) or planner.cache.trees.get(from_start)
        else:
            tree = planner.cache.trees.get(to_goal if wanted is TreeDirection.TO_ROOT
                                           else from_start)
        if tree is None:
            if self.cached_only:
                raise NotCached
            key, link = ((to_goal, links.goal) if wanted is TreeDirection.TO_ROOT
                         else (from_start, links.start))
            tree = planner.cache.trees.get_or_compute(key, lambda: grow_trees(
                self.arcs.roadmap, self.arcs, [link()], Objective.SOCIAL, wanted,
                cancellation=planner.cancellation, weighting=weighting,
                within=self._ellipse())[0])
            planner._forget_if_orphaned(planner.cache.trees, key, links.params)
        if direction is None:
            self.met.append(tree)
        return tree


    def _ellipse(self) -> Within:
        """The roadmap vertices v with |start - v| + |v - goal| <= budget and the arcs between
        them: no path within the budget passes any other vertex (triangle inequality), so
        the Lagrangian searches skip them; for a cap of 1.15 that is about a third of an open
        field's vertices, and each search computes only their arcs' weights."""
        if self._within is None:
            vertices = self.arcs.roadmap.vertices
            through = (np.hypot(*(vertices - self.links.start_point).T)
                       + np.hypot(*(vertices - self.links.goal_point).T))
            self._within = within_vertices(self.arcs.roadmap,
                                           through <= self.budget * (1.0 + 1e-9) + 1e-9)
        return self._within
