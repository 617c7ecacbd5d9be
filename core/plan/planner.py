"""The planning facade: roadmaps, trees, plans, batches and cost matrices over one field.

A :class:`Planner` wraps a :class:`CrowdField` and a shared :class:`PlannerCache`. Roadmaps
are keyed by (field digest, roadmap parameters), arc costs by (roadmap, cost model), trees
by (arc costs, objective, direction, root point). A plan from any start to a goal whose tree
is cached needs no Dijkstra; a starts x goals matrix needs one per distinct goal (or start,
whichever side is smaller).
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Optional, Sequence

import numpy as np

from core.compute.cache import ByteLRUCache
from core.compute.cancel import Cancellation
from core.cost.model import CostModel
from core.cost.objective import Objective, Weighting
from core.cost.trajectory import Totals
from core.errors import (
    CancelledError,
    NoConnectionError,
    NoPathError,
    PlanningError,
)
from core.field.crowd import CrowdField
from core.field.timed import TimeDependentField
from core.plan.baseline import Route, best, settle, shortest
from core.plan.cache import NotCached, PlannerCache, Unlinked
from core.plan.capped import CappedPlan
from core.plan.detour import check_max_detour
from core.plan.links import (
    QueryLinks,
    first_index,
    raise_if_all_unusable,
    same_point,
    unless_unconnected,
    usable_points,
)
from core.plan.refine import TABLE_CELL_BYTES, CostTable, cost_table, quick_refine_scored
from core.plan.results import CostMatrix, PlanResult
from core.plan.timed import DEFAULT_ARC_RULE, DEFAULT_DEPART_BUCKET, TimePlanning
from core.roadmap.prm import (
    ArcCosts,
    Progress,
    Roadmap,
    RoadmapParams,
    build_roadmap,
    integrate_arcs,
)
from core.search.matrix import (
    CELL_ROWS,
    EMPTY_DIRECT,
    PointProblem,
    integrate_direct,
    point_keys,
    read_cells,
)
from core.search.trees import (
    PointLink,
    ShortestPathTree,
    TreeDirection,
    grow_tree,
    grow_trees,
    link_point,
    no_connection,
)

#: Where a planner gets a roadmap it has not cached: ``build_roadmap`` by default; a
#: service passes one that loads persisted roadmaps first.
RoadmapSource = Callable[[CrowdField, RoadmapParams, Optional[Progress]], Roadmap]


class Planner:
    """Plans over one crowd field; cheap to create, shares its caches."""

    def __init__(self, field: CrowdField, cache: PlannerCache | None = None,
                 workers: int = 2, source: RoadmapSource | None = None,
                 namespace: str = "", cancellation: Cancellation | None = None,
                 depart_bucket: float = DEFAULT_DEPART_BUCKET,
                 arc_rule: str = DEFAULT_ARC_RULE,
                 roadmap_field: CrowdField | None = None) -> None:
        """``namespace`` separates the cache entries of planners that share a cache (e.g.
        one per tenant, so that no one can time whether another computed the same).
        ``cancellation``, once cancelled, stops the planner's long work at its next check
        with :class:`core.errors.CancelledError`: between the stages of a roadmap build
        (reported through the source's progress), between ranges of an arc integration,
        before each tree's search and before each pair of a batch. The compiled kernels
        cannot look at a flag, so each check sits between two of their calls.

        ``field`` may be a :class:`TimeDependentField`: its queries (which take
        ``depart_at``) go to :class:`core.plan.timed.TimePlanning`, whose trees are cached by
        departure buckets of ``depart_bucket`` seconds and whose arcs are costed by
        ``arc_rule`` (:data:`core.plan.timed.ARC_RULES`). A static field ignores
        ``depart_at``.

        ``roadmap_field``: the field whose roadmaps this planner plans on, if not its own
        (a snapshot of a time-dependent field plans on that field's roadmaps: geometry
        depends only on bounds, obstacles and parameters, and a roadmap's id on the field
        it belongs to). Its roadmaps are then got from ``source`` for, and cached under,
        that field, so every snapshot shares the one entry and a static field equal to a
        snapshot never gets it; what is derived from them (costs, trees, links) is keyed
        by this field and that one (``digest@owner``)."""
        self.field = field
        self.cancellation = cancellation or Cancellation()
        self.roadmap_field = roadmap_field or field
        self._roadmap_scope = (self.roadmap_field.digest, namespace)
        self._scope = (self._roadmap_scope if roadmap_field is None or
                       roadmap_field.digest == field.digest else
                       (f"{field.digest}@{roadmap_field.digest}", namespace))
        self.cache = cache if cache is not None else PlannerCache()
        self.workers = workers
        self.source = source or build_roadmap
        self._time = (TimePlanning(self, depart_bucket, arc_rule)
                      if isinstance(field, TimeDependentField) else None)

    @property
    def time_dependent(self) -> bool:
        """Whether the field has a time axis (its queries take ``depart_at``)."""
        return self._time is not None

    # -- building blocks ----------------------------------------------------------------
    def roadmap(self, params: RoadmapParams = RoadmapParams(),
                progress: Progress | None = None) -> Roadmap:
        """The PRM* roadmap for these parameters, built once and cached."""
        key = (*self._roadmap_scope, params.token())

        def checked(stage: str, done: float) -> None:
            if done < 1.0:  # a finished build is kept: it cost its time already
                self.cancellation.check()
            if progress is not None:
                progress(stage, done)

        return self.cache.roadmaps.get_or_compute(
            key, lambda: self.source(self.roadmap_field, params, checked))

    def cached_roadmap(self, params: RoadmapParams = RoadmapParams()) -> Roadmap | None:
        """The roadmap if it is cached, without building it."""
        return self.cache.roadmaps.get((*self._roadmap_scope, params.token()))

    def arc_costs(self, params: RoadmapParams, model: CostModel,
                  roadmap: Roadmap | None = None) -> ArcCosts:
        """Directed arc costs of the roadmap under ``model``, integrated once and cached
        (on a time-dependent field, once per slice: :class:`core.search.timed.SliceArcCosts`)."""
        if self._time is not None:
            return self._time.arc_costs(params, model, roadmap)  # type: ignore[return-value]
        roadmap = roadmap or self.roadmap(params)
        key = (*self._scope, roadmap.key, model.token())
        arcs = self.cache.arcs.get_or_compute(
            key, lambda: integrate_arcs(roadmap, self.field, model, self.workers,
                                        self.cancellation))
        self._forget_if_orphaned(self.cache.arcs, key, params)
        return arcs

    def refinement_table(self, model: CostModel,
                         cached_only: bool = False) -> CostTable | None:
        """The refinement's integrand of the field under ``model``
        (:func:`core.plan.refine.cost_table`), made once and cached; with ``cached_only``, raises
        :class:`NotCached` rather than make it. None if the grid's table would not fit in
        the tables' budget: each refinement then makes a table of the cells around its
        path (a large grid's paths cover a small part of it)."""
        ny, nx = self.field.shape
        if (ny - 1) * (nx - 1) * TABLE_CELL_BYTES > self.cache.tables.max_bytes:
            return None
        key = (*self._scope, model.token())
        if cached_only:
            table = self.cache.tables.get(key)
            if table is None:
                raise NotCached
            return table
        return self.cache.tables.get_or_compute(key, lambda: cost_table(self.field, model))

    def link(self, point: Sequence[float], params: RoadmapParams, model: CostModel,
             parameter: str = "point", roadmap: Roadmap | None = None) -> PointLink:
        """Join a point to the roadmap (validates it: bounds, obstacles, visibility), once
        per point, roadmap and cost model: later calls read the cached link, or the cached
        fact that the point sees no vertex (NoConnectionError, naming ``parameter``)."""
        rm = roadmap or self.roadmap(params)
        p = np.asarray(point, dtype=np.float64)
        if p.shape != (2,) or not (math.isfinite(p[0]) and math.isfinite(p[1])):
            return link_point(rm, self.field, model, p, parameter)  # raises, naming it
        key = (*self._scope, params.token(), model.token(), float(p[0]), float(p[1]))
        return self.cached_link(key, lambda: link_point(rm, self.field, model, p, parameter),
                                p, parameter, params)

    def cached_link(self, key: tuple, make: Callable[[], Any], point: np.ndarray,
                    parameter: str, params: RoadmapParams) -> Any:
        """The link under ``key`` in the links cache, made by ``make()`` the first time; a
        point that sees no vertex is remembered as such and raises NoConnectionError naming
        ``parameter`` every time. (Static and time-dependent links share the cache.)"""
        link = self.cache.links.get(key)
        if link is None:
            def compute() -> Any:
                try:
                    return make()
                except NoConnectionError:
                    return Unlinked()

            link = self.cache.links.get_or_compute(key, compute)
            self._forget_if_orphaned(self.cache.links, key, params)
        if isinstance(link, Unlinked):
            raise no_connection(point, parameter)
        return link

    def tree(self, root: Sequence[float], direction: TreeDirection,
             params: RoadmapParams = RoadmapParams(), model: CostModel = CostModel(),
             objective: Objective = Objective.SOCIAL, parameter: str = "root",
             link: PointLink | None = None, depart_at: float | None = None
             ) -> ShortestPathTree:
        """The shortest-path tree from (or to) a point, grown once and cached.

        ``link`` is the root's link to the roadmap if the caller already has it. On a
        time-dependent field only ``from_root`` trees exist, departing at ``depart_at``.
        """
        if self._time is not None:
            return self._time.tree(root, direction, params, model, Objective(objective),
                                   parameter, depart_at)
        point = np.asarray(root, dtype=np.float64)
        key = self._tree_key(params, model, objective, direction, point)
        cached = self.cache.trees.get(key)
        if cached is not None:
            return cached
        roadmap = self.roadmap(params)
        arcs = self.arc_costs(params, model, roadmap)
        if link is None:
            link = self.link(point, params, model, parameter, roadmap)
        tree = self.cache.trees.get_or_compute(
            key, lambda: grow_tree(arcs.roadmap, arcs, link, objective, direction,
                                   self.cancellation))
        self._forget_if_orphaned(self.cache.trees, key, params)
        return tree

    def _forget_if_orphaned(self, cache: ByteLRUCache, key: tuple,
                            params: RoadmapParams) -> None:
        """Drop an entry just stored if its roadmap was evicted while it was computed: the
        eviction's clean-up ran before the entry existed, and the entry would keep the
        roadmap alive outside the budget. (Checked after storing, so an eviction racing
        with the check still finds the entry and drops it.)"""
        if (*self._roadmap_scope, params.token()) not in self.cache.roadmaps:
            cache.discard(key)

    def _tree_key(self, params, model, objective, direction, point) -> tuple:
        p = np.asarray(point, dtype=np.float64).reshape(-1)
        return (*self._scope, params.token(), model.token(), objective.value,
                direction.value, float(p[0]), float(p[1]))

    # -- queries ---------------------------------------------------------------------------
    def plan(
        self,
        start: Sequence[float],
        goal: Sequence[float],
        *,
        roadmap: RoadmapParams = RoadmapParams(),
        model: CostModel = CostModel(),
        objective: Objective = Objective.SOCIAL,
        refine: bool = True,
        prefer: TreeDirection = TreeDirection.TO_ROOT,
        max_detour: float | None = None,
        depart_at: float | None = None,
    ) -> PlanResult:
        """Best path from start to goal on the roadmap, refined (unless ``refine=False``), with
        its baseline.

        Refinement (:func:`core.plan.refine.quick_refine`, about a millisecond) moves the roadmap
        path's waypoints off the sampled vertices under the exact cost, never raising it;
        unrefined plans are the roadmap paths, whose figures the matrix reports. The
        baseline is the shortest of the paths the plan met (:mod:`core.plan.baseline`): the naive
        (shortest-length) roadmap path and the social one, each refined the same way, and
        the capped plan, all scored under the same cost model, so the answer can say how
        much less invasive the plan is. A ``naive`` request answers that baseline, so it is
        never longer than the ``social`` answer of the same request and both report the
        same baseline. The social plan is never worse than the baseline under its own
        objective: if the baseline path scores better, it is taken. Ties in the objective
        (an empty crowd costs nothing) go to the shorter path, in the search and in every
        comparison. ``prefer`` chooses which tree to grow when none is cached.

        ``max_detour`` (a ratio >= 1, or None for the paper's objective alone) caps the
        plan's length at ``max_detour`` times the naive path's length (metres over metres;
        the naive path is the baseline the result reports: refined when the plan is): the
        plan is then the least invasive roadmap path within the cap, found by Lagrangian
        relaxation on length (:mod:`core.plan.detour`, a few more Dijkstras, each cached as a
        tree so a repeat is warm), refined under the relaxed cost and kept refined only if
        the refined path still meets the cap. If the uncapped plan meets it, it is the
        answer; if no roadmap path but the naive one does, the naive path is.
        ``result.detour`` says which (:class:`core.plan.detour.DetourOutcome`). A value below 1
        raises InvalidParameterError naming ``max_detour``.

        ``depart_at`` (s, the field's clock; default its first time) is the departure on a
        time-dependent field (:mod:`core.plan.timed`); a static field ignores it.
        """
        if self._time is not None:
            return self._time.plan(start, goal, roadmap, model, Objective(objective), refine,
                                   depart_at, check_max_detour(max_detour))
        return self._plan(start, goal, roadmap, model, Objective(objective), refine, prefer,
                          cached_only=False, max_detour=check_max_detour(max_detour))

    def warm_plan(
        self,
        start: Sequence[float],
        goal: Sequence[float],
        *,
        roadmap: RoadmapParams = RoadmapParams(),
        model: CostModel = CostModel(),
        objective: Objective = Objective.SOCIAL,
        refine: bool = True,
        prefer: TreeDirection = TreeDirection.TO_ROOT,
        max_detour: float | None = None,
        depart_at: float | None = None,
    ) -> PlanResult | None:
        """:meth:`plan`, if it can be answered from cached roadmap, arc costs and trees alone
        (a millisecond or two, refinement included); None if it would need a build, an arc
        integration or a search. It holds what it found, so an eviction meanwhile cannot make
        it compute: safe to call where blocking is not (an event loop). A time-dependent
        field's plans always answer None here (they run off the loop)."""
        if self._time is not None:
            return None
        try:
            return self._plan(start, goal, roadmap, model, Objective(objective), refine,
                              prefer, cached_only=True, max_detour=check_max_detour(max_detour))
        except NotCached:
            return None

    def _plan(self, start, goal, params: RoadmapParams, model: CostModel,
              objective: Objective, refine: bool, prefer: TreeDirection,
              cached_only: bool, max_detour: float | None = None) -> PlanResult:
        if cached_only:
            rm = self.cached_roadmap(params)
            arcs = None if rm is None else self.cache.arcs.get(
                (*self._scope, rm.key, model.token()))
            if arcs is None:
                raise NotCached
        else:
            rm = self.roadmap(params)
            arcs = self.arc_costs(params, model, rm)
        # Looked up first: a warm plan missing it stops before doing any work. (A naive
        # request refines the social path too: its answer is the social request's baseline.)
        table = self.refinement_table(model, cached_only) if refine else None
        start_p = rm.free.check_point(start, "start")
        goal_p = rm.free.check_point(goal, "goal")
        links = QueryLinks(self, params, model, start_p, goal_p, rm)
        social = arcs.weighting(Objective.SOCIAL)
        naive = arcs.weighting(Objective.NAIVE)
        if not cached_only:
            self._grow_missing(links, (Objective.SOCIAL, Objective.NAIVE), prefer)
        social_path, social_totals = self._route(links, social, prefer, cached_only)
        naive_path, naive_totals = self._route(links, naive, prefer, cached_only)
        social_route = Route(social_path, social_totals, social_totals.objective)
        naive_route = Route(naive_path, naive_totals, naive_totals.objective)
        naive_plan, social_plan = naive_route, social_route
        max_segment = 0.5 * rm.radius
        if refine:
            naive_plan = Route(*quick_refine_scored(
                self.field, rm.free, naive_route.path, model, naive, max_segment,
                naive_route.totals), naive_route.roadmap_objective)
            social_plan = Route(*quick_refine_scored(
                self.field, rm.free, social_route.path, model, social, max_segment,
                social_route.totals, table), social_route.roadmap_objective)
        baseline = shortest([naive_plan, social_plan])
        answer = best([social_plan, baseline], social)
        detour = None
        if max_detour is not None:
            capped = CappedPlan(self, links, arcs, prefer, cached_only, refine, max_segment)
            answer, detour = capped.plan(max_detour, answer, social_route, naive_route,
                                         baseline)
        answer, baseline = settle(objective, answer, baseline)
        if detour is not None:
            detour = detour.measured(answer.totals.length, baseline.totals.length,
                                     objective is Objective.NAIVE)
        return PlanResult(objective, answer.path, answer.totals, baseline.path,
                          baseline.totals, rm, refine, answer.roadmap_objective, self.field,
                          model, detour)

    def plan_many(
        self,
        pairs: Sequence[tuple[Sequence[float], Sequence[float]]],
        **options,
    ) -> list[PlanResult | PlanningError]:
        """Plan each (start, goal) pair; a pair that fails yields its error, not an exception.

        Trees are rooted on whichever side has fewer distinct points, so a batch costs one
        Dijkstra per distinct goal (or start) and objective.
        """
        starts = {tuple(map(float, s)) for s, _ in pairs}
        goals = {tuple(map(float, g)) for _, g in pairs}
        prefer = TreeDirection.TO_ROOT if len(goals) <= len(starts) else TreeDirection.FROM_ROOT
        results: list[PlanResult | PlanningError] = []
        for start, goal in pairs:
            self.cancellation.check()  # a cold pair grows trees: stop between pairs
            try:
                results.append(self.plan(start, goal, prefer=prefer, **options))
            except CancelledError:
                raise  # the whole batch stops, not one pair
            except PlanningError as exc:
                results.append(exc)
        return results

    def _grow_missing(self, links: "QueryLinks", objectives: Sequence[Objective],
                      prefer: TreeDirection) -> None:
        """Grow the trees a query needs and the cache lacks (neither the goal's nor the
        start's tree of an objective), side by side on the worker threads: the search
        releases the GIL, so a cold plan's social and naive trees take the time of one."""
        start, goal, params, model = links.start_point, links.goal_point, links.params, links.model
        if same_point(start, goal):
            return
        missing = [o for o in objectives
                   if self._tree_key(params, model, o, TreeDirection.TO_ROOT, goal)
                   not in self.cache.trees
                   and self._tree_key(params, model, o, TreeDirection.FROM_ROOT, start)
                   not in self.cache.trees]
        if len(missing) < 2 or self.workers < 2:
            return  # grown (if at all) by _route, one at a time
        root, name, link = ((goal, "goal", links.goal()) if prefer is TreeDirection.TO_ROOT
                            else (start, "start", links.start()))

        def grow(objective: Objective) -> None:
            self.tree(root, prefer, params, model, objective, name, link)

        with ThreadPoolExecutor(max_workers=min(self.workers, len(missing))) as pool:
            list(pool.map(grow, missing))

    def _route(self, links: "QueryLinks", weighting: Weighting, prefer: TreeDirection,
               cached_only: bool = False) -> tuple[np.ndarray, Totals]:
        """Waypoints (K, 2) of the best roadmap path (or the direct segment) start -> goal,
        and its totals: the sums of its links' and arcs' integrals, as the tree holds them."""
        start, goal, params, model = links.start_point, links.goal_point, links.params, links.model
        if same_point(start, goal):
            return np.vstack([start, goal]), Totals(0.0, 0.0, 0.0, 0.0)
        objective = weighting.objective
        to_goal = self._tree_key(params, model, objective, TreeDirection.TO_ROOT, goal)
        from_start = self._tree_key(params, model, objective, TreeDirection.FROM_ROOT, start)
        tree = self.cache.trees.get(to_goal) or self.cache.trees.get(from_start)
        if tree is None:
            if cached_only:
                raise NotCached
            if prefer is TreeDirection.TO_ROOT:
                tree = self.tree(goal, prefer, params, model, objective, "goal", links.goal())
            else:
                tree = self.tree(start, prefer, params, model, objective, "start", links.start())
        return self._read_route(links, tree, weighting)

    def _read_route(self, links: "QueryLinks", tree: ShortestPathTree,
                    weighting: Weighting) -> tuple[np.ndarray, Totals]:
        """The best path start -> goal through ``tree`` (or the direct segment, if it weighs
        no more under ``weighting``) and its totals."""
        start, goal = links.start_point, links.goal_point
        leaving = tree.direction is TreeDirection.TO_ROOT  # the other point's links leave it
        other = links.start() if leaving else links.goal()
        best, best_weight = tree.best_link(other, weighting)
        direct = links.direct(weighting)
        if direct is not None and direct <= best_weight:
            objective_, invasiveness, duration, length = map(float, links.direct_figures())
            return np.vstack([start, goal]), Totals(invasiveness, objective_, length, duration)
        if not math.isfinite(best_weight):
            raise NoPathError(
                f"no path from start ({start[0]:g}, {start[1]:g}) to goal ({goal[0]:g}, "
                f"{goal[1]:g}): they lie in parts of free space the roadmap does not connect "
                "(walled off from each other, or joined only by a passage too narrow for the "
                "samples; try more samples or a smaller clearance)",
                parameter="goal", start=start.tolist(), goal=goal.tolist())
        vertex = int(other.vertices[best])
        c = other.costs
        link_objective, link_invasiveness = ((c.objective_forward, c.invasiveness_forward)
                                             if leaving else
                                             (c.objective_backward, c.invasiveness_backward))
        # One row of the tree's criteria, as Python floats: the same sums as array reads.
        objective_, invasiveness, duration, length = tree.criteria[vertex].tolist()
        route_totals = Totals(
            invasiveness=invasiveness + float(link_invasiveness[best]),
            objective=objective_ + float(link_objective[best]),
            length=length + float(c.length[best]),
            duration=duration + float(c.duration[best]))
        return tree.route_points(vertex, start, goal), route_totals

    def matrix(
        self,
        starts: Sequence[Sequence[float]],
        goals: Sequence[Sequence[float]],
        *,
        roadmap: RoadmapParams = RoadmapParams(),
        model: CostModel = CostModel(),
        objective: Objective = Objective.SOCIAL,
        depart_at: float | None = None,
    ) -> CostMatrix:
        """Figures of the best roadmap path for every start x goal, NaN where none exists.

        Grows one tree per distinct goal (or per distinct start, if there are fewer; the
        missing ones on the worker threads) and reads
        every cell off the trees with array operations (:func:`core.search.matrix.read_cells`).
        Links and direct segments are cached, so a repeated request does no geometry or
        integration.
        Each cell equals what :meth:`plan` reports for its pair.

        A point that cannot be planned from or to (outside the bounds, inside an obstacle,
        or seeing no roadmap vertex) leaves its row (or column) NaN, every cell of it, and
        its error in ``problems``, as a routing table's null entries; the other cells are
        computed as if it were not there. Only when every start or every goal is unusable
        does the matrix raise, the error of the first of them.

        On a time-dependent field every start departs at ``depart_at`` and the matrix
        grows one forward tree per distinct start (:meth:`TimePlanning.matrix`); a static
        field ignores ``depart_at``.
        """
        objective = Objective(objective)
        if self._time is not None:
            return self._time.matrix(starts, goals, roadmap, model, objective, depart_at)
        rm = self.roadmap(roadmap)
        start_pts, start_bad = usable_points(rm, starts, "starts")
        goal_pts, goal_bad = usable_points(rm, goals, "goals")
        raise_if_all_unusable(start_bad, len(start_pts))
        raise_if_all_unusable(goal_bad, len(goal_pts))
        start_ok = np.setdiff1d(np.arange(len(start_pts)), list(start_bad))
        goal_ok = np.setdiff1d(np.arange(len(goal_pts)), list(goal_bad))
        out, grown, unlinked = self._usable_cells(start_pts[start_ok], goal_pts[goal_ok],
                                                  start_ok, goal_ok, roadmap, model,
                                                  objective, rm)
        for side, index in unlinked:
            bad, points = (start_bad, start_pts) if side == "starts" else (goal_bad, goal_pts)
            bad[index] = no_connection(points[index], f"{side}[{index}]")
        raise_if_all_unusable(start_bad, len(start_pts))
        raise_if_all_unusable(goal_bad, len(goal_pts))
        if start_bad or goal_bad:
            full = np.full((CELL_ROWS - 1, len(start_pts), len(goal_pts)), np.nan)
            full[:, start_ok[:, None], goal_ok[None, :]] = out[1:]
            full[:, sorted(start_bad)] = np.nan  # an unlinkable point has no cell at all
            full[:, :, sorted(goal_bad)] = np.nan
        else:  # every point usable: the cells as read (no copy into a larger table)
            full = out[1:]
        problems = tuple([PointProblem("starts", i, start_bad[i]) for i in sorted(start_bad)]
                         + [PointProblem("goals", j, goal_bad[j]) for j in sorted(goal_bad)])
        full = np.ascontiguousarray(full)  # orjson reads it as is
        return CostMatrix(full[0], full[1], full[2], full[3], grown, problems)

    def _usable_cells(self, start_pts: np.ndarray, goal_pts: np.ndarray,
                      start_index: np.ndarray, goal_index: np.ndarray, roadmap: RoadmapParams,
                      model: CostModel, objective: Objective, rm: Roadmap
                      ) -> tuple[np.ndarray, int, list[tuple[str, int]]]:
        """(5, S, G) cells of free points (rows as :func:`read_cells`), trees grown, and the
        (side, request index) of every point that sees no roadmap vertex. ``start_index``
        and ``goal_index`` are the points' indices in the request (for names)."""
        unique_starts, start_of = np.unique(start_pts, axis=0, return_inverse=True)
        unique_goals, goal_of = np.unique(goal_pts, axis=0, return_inverse=True)
        start_of, goal_of = start_of.reshape(-1), goal_of.reshape(-1)
        by_goal = len(unique_goals) <= len(unique_starts)
        roots, others = (unique_goals, unique_starts) if by_goal else (unique_starts,
                                                                       unique_goals)
        root_of, other_of = (goal_of, start_of) if by_goal else (start_of, goal_of)
        root_request, other_request = ((goal_index, start_index) if by_goal else
                                       (start_index, goal_index))
        # Names of the points for errors: the first index in the request of each distinct one.
        root_index = root_request[first_index(root_of, len(roots))]
        other_index = other_request[first_index(other_of, len(others))]
        root_name, other_name = ("goals", "starts") if by_goal else ("starts", "goals")
        direction = TreeDirection.TO_ROOT if by_goal else TreeDirection.FROM_ROOT
        arcs = self.arc_costs(roadmap, model, rm)
        weighting = arcs.weighting(objective)
        links = [unless_unconnected(self.link, p, roadmap, model,
                                     f"{other_name}[{other_index[i]}]", rm)
                 for i, p in enumerate(others)]
        trees, grown = self._trees(roots, root_index, root_name, direction, roadmap, model,
                                   objective, arcs)
        # Rows: search weight, objective, invasiveness, duration, length; (roots, others).
        out = read_cells(trees, links, weighting, leaving=by_goal, workers=self.workers)
        if by_goal:
            out = out.transpose(0, 2, 1)  # (starts, goals) from here on
        # The direct segment between a pair competes with the roadmap path.
        direct = self._direct(unique_starts, unique_goals, roadmap, model, rm)
        direct_weight = weighting.combine(direct[0], direct[3])
        better = np.isfinite(direct_weight) & ~(out[0] < direct_weight)  # it wins ties
        out[0][better] = direct_weight[better]
        out[1:, better] = direct[:, better]
        same = (unique_starts[:, None, :] == unique_goals[None, :, :]).all(axis=2)
        out[:, same] = 0.0
        unlinked = ([(other_name, int(other_request[k])) for k in np.flatnonzero(np.isin(
                        other_of, [i for i, link in enumerate(links) if link is None]))]
                    + [(root_name, int(root_request[k])) for k in np.flatnonzero(np.isin(
                        root_of, [i for i, t in enumerate(trees) if t is None]))])
        return out[:, start_of][:, :, goal_of], grown, unlinked

    def _trees(self, roots: np.ndarray, root_index: np.ndarray, root_name: str,
               direction: TreeDirection, params: RoadmapParams, model: CostModel,
               objective: Objective, arcs: ArcCosts) -> tuple[list, int]:
        """The trees of distinct roots (None where a root cannot see the roadmap) and how
        many had to be grown: the missing ones on the worker threads (the search releases
        the GIL, so they use as many cores)."""
        keys = [self._tree_key(params, model, objective, direction, r) for r in roots]
        trees: list[ShortestPathTree | None] = [self.cache.trees.get(k) for k in keys]
        missing = [i for i, t in enumerate(trees) if t is None]
        root_links = {i: unless_unconnected(self.link, roots[i], params, model,
                                             f"{root_name}[{root_index[i]}]", arcs.roadmap)
                      for i in missing}
        todo = [i for i in missing if root_links[i] is not None]
        grown = grow_trees(arcs.roadmap, arcs, [root_links[i] for i in todo], objective,
                           direction, self.workers, self.cancellation)
        for i, tree in zip(todo, grown):
            trees[i] = tree
            self.cache.trees.put(keys[i], tree)
            self._forget_if_orphaned(self.cache.trees, keys[i], params)
        return trees, len(todo)

    def _direct(self, starts: np.ndarray, goals: np.ndarray, params: RoadmapParams,
                model: CostModel, rm: Roadmap) -> np.ndarray:
        """(4, S, G) objective, invasiveness, duration, length of the straight segment of
        every distinct start x goal, NaN where blocked; segments seen before come from the
        cache (per start), the rest are integrated in one batch."""
        goal_keys = point_keys(goals)  # sorted, as np.unique sorts the goals
        out = np.full((4, len(starts), len(goals)), np.nan)
        prefix = (*self._scope, params.token(), model.token())
        keys = [(*prefix, float(p[0]), float(p[1])) for p in starts]
        tables = [self.cache.directs.get(key) or EMPTY_DIRECT for key in keys]
        # Every cached segment of every start, looked up among this request's goals at once.
        known = np.zeros((len(starts), len(goals)), dtype=bool)
        sizes = np.array([len(t.goals) for t in tables])
        if sizes.sum():
            seen = np.concatenate([t.goals for t in tables])
            owner = np.repeat(np.arange(len(starts)), sizes)
            at = np.minimum(np.searchsorted(goal_keys, seen), len(goals) - 1)
            hit = goal_keys[at] == seen
            known[owner[hit], at[hit]] = True
            out[:, owner[hit], at[hit]] = np.concatenate([t.values for t in tables], 1)[:, hit]
        si, gi = np.nonzero(~known)  # row-major: each start's unknown goals in one block
        if len(si) == 0:
            return out
        counts = np.bincount(si, minlength=len(starts))
        values = integrate_direct(self.field, rm.free, model, starts[si], goals[gi])
        out[:, si, gi] = values
        ends = np.cumsum(counts)
        for s in np.flatnonzero(counts):
            key, table = keys[s], tables[s]
            block = slice(ends[s] - counts[s], ends[s])
            self.cache.directs.put(key, table.merged(goal_keys[gi[block]], values[:, block]))
            self._forget_if_orphaned(self.cache.directs, key, params)
        return out
