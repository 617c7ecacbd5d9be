"""Plans, matrices and trees of a :class:`Planner` over a :class:`TimeDependentField`.

The planner hands a time-dependent field's queries here; a static field never comes here,
so static plans pay nothing for time. Everything is cached in the planner's caches, keyed
like the static entries plus a ``"time"`` marker and, for trees, the departure bucket:
a departure ``depart_at`` is searched at ``floor(depart_at / bucket) * bucket`` (the
planner's ``depart_bucket``, 1 s by default; 0 searches every departure exactly), so a
warm query of the same start in the same bucket needs no search. Reported plan totals are
always evaluated at the exact ``depart_at`` (:func:`core.search.timed.evaluate_path_at`).

All trees grow forward from the start (a goal-rooted tree would need the arrival time,
which is what is searched for): a plan costs a forward search per objective and start, a
matrix one per distinct start.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from core.cost.model import CostModel
from core.cost.objective import Objective, Weighting, weighting
from core.cost.trajectory import Totals
from core.errors import (
    BlockedPointError,
    InvalidParameterError,
    NoConnectionError,
    OutOfBoundsError,
    PlanningError,
)
from core.field.timed import TimeDependentField
from core.plan.baseline import Route, best, settle
from core.plan.refine import quick_refine_scored
from core.plan.results import CostMatrix, PlanResult
from core.roadmap.prm import RoadmapParams, integrate_arcs
from core.search.matrix import PointProblem, integrate_direct
from core.search.timed import (
    SliceArcCosts,
    TimeLink,
    TimeTree,
    evaluate_path_at,
    grow_passage_tree,
    grow_time_tree,
    no_path,
    passage_segments,
    read_passage_route,
    read_time_route,
    slice_arc_costs,
    time_link,
)
from core.search.trees import TreeDirection

if TYPE_CHECKING:  # pragma: no cover - the planner owns and calls this module
    from core.plan.planner import Planner

#: Default width (s) of the departure buckets trees are cached by.
DEFAULT_DEPART_BUCKET = 1.0

#: How the search costs an arc entered at time t: ``passage`` integrates it with the field
#: at the robot's own time along it (the rule of the reported totals; the default, chosen by
#: measurement: bench/time_arc_rule.py), ``interpolated`` interpolates the slices' arc
#: integrals at t (cheaper per search, biased where slices differ strongly, since the cost
#: is convex in the field).
ARC_RULES = ("passage", "interpolated")
DEFAULT_ARC_RULE = "passage"


class _Scale:
    """A roadmap's objective per metre under a cost model (the tie scale)."""

    nbytes = 64

    def __init__(self, per_metre: float) -> None:
        self.per_metre = per_metre


def check_depart(field: TimeDependentField, depart_at: float | None) -> float:
    """The departure (s, field clock): ``depart_at``, or times[0] if None."""
    if depart_at is None:
        return float(field.times[0])
    value = float(depart_at)
    if not math.isfinite(value) or abs(value) > 1e12:
        raise InvalidParameterError(
            f"depart_at must be a finite time in seconds on the field's clock, got {value}",
            parameter="depart_at")
    return value


class TimePlanning:
    """The time-dependent queries of one planner (see the module docstring)."""

    def __init__(self, planner: Planner, bucket: float = DEFAULT_DEPART_BUCKET,
                 rule: str = DEFAULT_ARC_RULE) -> None:
        self.planner = planner
        self.field: TimeDependentField = planner.field  # type: ignore[assignment]
        if not (math.isfinite(bucket) and bucket >= 0):
            raise InvalidParameterError(f"depart_bucket must be >= 0 s, got {bucket}",
                                        parameter="depart_bucket")
        self.bucket = float(bucket)
        self.grown = 0  # trees this planner's time-dependent searches grew
        if rule not in ARC_RULES:
            raise InvalidParameterError(f"arc rule must be one of {ARC_RULES}, got {rule!r}",
                                        parameter="rule")
        self.rule = rule

    # -- cached building blocks ---------------------------------------------------------
    def search_time(self, depart: float) -> float:
        if self.bucket <= 0:
            return depart
        return math.floor(depart / self.bucket) * self.bucket

    def arc_costs(self, params: RoadmapParams, model: CostModel, roadmap=None) -> SliceArcCosts:
        p = self.planner
        rm = roadmap or p.roadmap(params)
        key = (*p._scope, rm.key, model.token(), "time")
        arcs = p.cache.arcs.get_or_compute(
            key, lambda: slice_arc_costs(rm, self.field, model, p.workers, p.cancellation))
        p._forget_if_orphaned(p.cache.arcs, key, params)
        return arcs

    def link(self, point: np.ndarray, params: RoadmapParams, model: CostModel, parameter: str,
             roadmap) -> TimeLink:
        p = self.planner
        point = np.asarray(point, dtype=np.float64)
        if point.shape != (2,) or not np.all(np.isfinite(point)):
            return time_link(roadmap, self.field, model, point, parameter)  # raises
        key = (*p._scope, params.token(), model.token(), "time", float(point[0]),
               float(point[1]))
        return p.cached_link(key, lambda: time_link(roadmap, self.field, model, point,
                                                    parameter), point, parameter, params)

    def weighting(self, params: RoadmapParams, model: CostModel, roadmap,
                  objective: Objective) -> Weighting:
        """How ``objective`` weighs arcs: its tie scale is the objective per metre of the
        roadmap's arcs, on slice 0 under the passage rule (one integration, cached: a tie
        needs a scale, not a time), over the slices under the interpolated one."""
        if self.rule == "interpolated":
            return self.arc_costs(params, model, roadmap).weighting(objective)
        p = self.planner
        key = (*p._scope, roadmap.key, model.token(), "time-scale")
        scale = p.cache.arcs.get_or_compute(key, lambda: _Scale(integrate_arcs(
            roadmap, self.field.slices[0], model, p.workers, p.cancellation)
            .objective_per_metre))
        p._forget_if_orphaned(p.cache.arcs, key, params)
        return weighting(objective, scale.per_metre)

    def tree_from(self, start: np.ndarray, params: RoadmapParams, model: CostModel,
                  objective: Objective, depart: float,
                  parameter: str = "start") -> TimeTree:
        """The forward tree from ``start`` departing in ``depart``'s bucket, cached."""
        p = self.planner
        rm = p.roadmap(params)
        weigh = self.weighting(params, model, rm, objective)
        when = self.search_time(depart)
        key = (*p._scope, params.token(), model.token(), objective.value, "time", self.rule,
               when, float(start[0]), float(start[1]))
        cached = p.cache.trees.get(key)
        if cached is not None:
            return cached
        link = self.link(start, params, model, parameter, rm)
        p.cancellation.check()
        def grow() -> TimeTree:
            self.grown += 1
            if self.rule == "passage":
                return grow_passage_tree(rm, self.field, model, link.link, weigh, when)
            return grow_time_tree(self.arc_costs(params, model, rm), self.field, link, weigh,
                                  when)

        tree = p.cache.trees.get_or_compute(key, grow)
        p._forget_if_orphaned(p.cache.trees, key, params)
        return tree

    def read_route(self, tree: TimeTree, model: CostModel, goal: TimeLink,
                   weighting: Weighting):
        """(path, arc-rule totals, search weight) of the best route through ``tree`` to
        ``goal`` by the tree's rule."""
        if tree.time_root is None:  # a passage tree
            return read_passage_route(tree, self.field, model, goal.link, weighting)
        return read_time_route(tree, self.field, goal, weighting)

    def direct(self, roadmap, model: CostModel, a: np.ndarray, b: np.ndarray,
               when: float) -> np.ndarray:
        """(4,) objective, invasiveness, duration, length of the straight segment a -> b
        entered at ``when`` by the search's rule (NaN if it is blocked)."""
        if self.rule == "interpolated":
            return integrate_direct(self.field.at(when), roadmap.free, model, a[None],
                                    b[None])[:, 0]
        if np.array_equal(a, b) or not roadmap.free.segments_free(a[None], b[None])[0]:
            return np.full(4, np.nan)
        return passage_segments(self.field, a[None], b[None], model, when)[:, 0]

    def snapshot_planner(self, depart: float) -> Planner:
        """A static planner over the snapshot at the current departure bucket's time, on
        this field's roadmaps (from this planner's source, cached once for every
        snapshot) and caches (what it derives keyed by the snapshot and this field)."""
        p = self.planner
        return type(p)(self.field.at(self.search_time(depart)), p.cache, p.workers,
                       source=p.source, namespace=p._scope[1], cancellation=p.cancellation,
                       roadmap_field=self.field)

    # -- queries --------------------------------------------------------------------------
    def plan(self, start, goal, params: RoadmapParams, model: CostModel, objective: Objective,
             refine: bool, depart_at: float | None, max_detour: float | None) -> PlanResult:
        if max_detour is not None:
            raise InvalidParameterError(
                "max_detour is not supported on a time-dependent field yet; leave it out "
                "(null)", parameter="max_detour")
        depart = check_depart(self.field, depart_at)
        p = self.planner
        rm = p.roadmap(params)
        start_p = rm.free.check_point(start, "start")
        goal_p = rm.free.check_point(goal, "goal")
        social = self.weighting(params, model, rm, Objective.SOCIAL)
        field = self.field

        def score(path: np.ndarray) -> Totals:
            return evaluate_path_at(field, path, model, depart)[1]

        if np.array_equal(start_p, goal_p):
            path = np.vstack([start_p, goal_p])
            zero = Totals(0.0, 0.0, 0.0, 0.0)
            return PlanResult(objective, path, zero, path, zero, rm, refine, 0.0, field, model,
                              None, depart)
        goal_link = self.link(goal_p, params, model, "goal", rm)
        direct = self.direct(rm, model, start_p, goal_p, self.search_time(depart))
        max_segment = 0.5 * rm.radius

        def route(weighting: Weighting) -> tuple[np.ndarray, float]:
            tree = self.tree_from(start_p, params, model, weighting.objective, depart)
            path, totals, weight = self.read_route(tree, model, goal_link, weighting)
            direct_weight = float(weighting.combine(direct[0], direct[3]))
            if not math.isnan(direct_weight) and direct_weight <= weight:
                return np.vstack([start_p, goal_p]), float(direct[0])
            if not math.isfinite(weight):
                raise no_path(start_p, goal_p)
            return path, totals.objective

        def refined(path: np.ndarray, weighting: Weighting,
                    totals: Totals) -> np.ndarray | None:
            # Refined on the snapshot at the path's mid time (its bucket's, so a warm query
            # finds the snapshot and its refinement table made); kept by the caller only if
            # the time-dependent re-score is lower. None for the snapshot's own plan when
            # that snapshot is the one it was refined on: refining a refined path again
            # would only repeat the work (or, with coarse pieces, move it a little), and a
            # field constant in time must plan exactly as the static field.
            middle = self.snapshot_planner(depart + 0.5 * totals.duration)
            if path is snap.path and middle.field.digest == snap.field.digest:
                return None
            return quick_refine_scored(middle.field, rm.free, path, model, weighting,
                                       max_segment, table=middle.refinement_table(model))[0]

        # The plan on the snapshot at departure (same roadmap, a static planner sharing the
        # caches): a single-label search is not exact when costs change in time, so the
        # snapshot plan, re-scored, competes. Its baseline (the shortest of its refined paths)
        # is where this plan's baseline starts: length does not change in time.
        snap = self.snapshot_planner(depart).plan(
            start_p, goal_p, roadmap=params, model=model, objective=Objective.SOCIAL,
            refine=refine)
        baseline_totals = score(snap.baseline_path)
        baseline = Route(snap.baseline_path, baseline_totals, baseline_totals.objective)
        options = []
        moving, moving_objective = route(social)
        options.append(Route(moving, score(moving), moving_objective))
        options.append(Route(snap.path, score(snap.path), snap.roadmap_objective))
        if refine:  # first: a tie keeps the refined path, as a static plan does
            chosen = best(options, social)
            candidate = refined(chosen.path, social, chosen.totals)
            if candidate is not None:
                options.insert(0, Route(candidate, score(candidate), chosen.roadmap_objective))
        options.append(baseline)  # taken only if strictly lower
        answer, baseline = settle(objective, best(options, social), baseline)
        return PlanResult(objective, answer.path, answer.totals, baseline.path,
                          baseline.totals, rm, refine, answer.roadmap_objective, field, model,
                          None, depart)

    def matrix(self, starts, goals, params: RoadmapParams, model: CostModel,
               objective: Objective, depart_at: float | None) -> CostMatrix:
        """Arc-rule figures of the best roadmap path for every start x goal departing at
        ``depart_at`` (NaN where none), one forward search per distinct start."""
        depart = check_depart(self.field, depart_at)
        rm = self.planner.roadmap(params)
        weighting = self.weighting(params, model, rm, objective)
        problems: dict[tuple[str, int], PlanningError] = {}

        def usable(points, side: str) -> list:
            out = []
            for i, point in enumerate(points):
                try:
                    checked = rm.free.check_point(point, f"{side}[{i}]")
                    out.append((checked, self.link(checked, params, model, f"{side}[{i}]", rm)))
                except (OutOfBoundsError, BlockedPointError, NoConnectionError) as exc:
                    problems[(side, i)] = exc
                    out.append(None)
            return out

        start_links, goal_links = usable(starts, "starts"), usable(goals, "goals")
        for side, items in (("starts", start_links), ("goals", goal_links)):
            if items and all(item is None for item in items):
                raise problems[(side, 0)]
        shape = (len(start_links), len(goal_links))
        out = np.full((4,) + shape, np.nan)
        trees: dict[tuple[float, float], TimeTree] = {}
        when = self.search_time(depart)
        grown = 0
        for i, s in enumerate(start_links):
            if s is None:
                continue
            key = (float(s[0][0]), float(s[0][1]))
            if key not in trees:
                before = self.grown
                trees[key] = self.tree_from(s[0], params, model, objective, depart,
                                            parameter=f"starts[{i}]")
                grown += self.grown - before
            tree = trees[key]
            for j, g in enumerate(goal_links):
                if g is None:
                    continue
                if np.array_equal(s[0], g[0]):
                    out[:, i, j] = 0.0
                    continue
                _, totals, weight = self.read_route(tree, model, g[1], weighting)
                d = self.direct(rm, model, s[0], g[0], when)
                direct_weight = float(weighting.combine(d[0], d[3]))
                if not math.isnan(direct_weight) and direct_weight <= weight:
                    out[:, i, j] = d
                elif math.isfinite(weight):
                    out[:, i, j] = (totals.objective, totals.invasiveness, totals.duration,
                                    totals.length)
        ordered = tuple(PointProblem(side, index, problems[(side, index)])
                        for side in ("starts", "goals")
                        for index in sorted(i for s_, i in problems if s_ == side))
        out = np.ascontiguousarray(out)
        return CostMatrix(out[0], out[1], out[2], out[3], grown, ordered)

    def tree(self, root, direction: TreeDirection, params: RoadmapParams, model: CostModel,
             objective: Objective, parameter: str, depart_at: float | None) -> TimeTree:
        if TreeDirection(direction) is not TreeDirection.FROM_ROOT:
            raise InvalidParameterError(
                "a time-dependent field grows trees from their root only (direction "
                "from_root): the cost to a goal depends on the arrival time, which is what "
                "a search finds", parameter="direction")
        depart = check_depart(self.field, depart_at)
        rm = self.planner.roadmap(params)
        point = rm.free.check_point(root, parameter)
        return self.tree_from(point, params, model, Objective(objective), depart,
                              parameter=parameter)

