"""One planning request bound to its field: what a planning route asks, in one call.

A route parses its body, asks :class:`PlanningQuery` (from :meth:`Runtime.planning`) for the
plan, batch, matrix or tree, and formats what it is handed. The query resolves everything
between: the request's options as core arguments (a ``roadmap_id`` looked up, the service's
default cap dropped on a time-dependent field), the planner over the decoded field, where the
work runs (a plan answered from the caches on the event loop, anything that may search or
build on a heavy thread, which a 504 cancels) and the field's decode before a thread is taken.
The route's ``format`` runs where the work ran, so the event loop never formats a large
answer.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, TypeVar

from core import (
    Cancellation,
    CostMatrix,
    Planner,
    PlanningError,
    PlanResult,
    Roadmap,
    RoadmapParams,
    ShortestPathTree,
    TreeDirection,
)
from service.convert import for_field, plan_arguments
from service.schemas import PlanOptions

if TYPE_CHECKING:  # pragma: no cover - the runtime makes queries and hands them out
    from service.runtime import Runtime

T = TypeVar("T")


class PlanningQuery:
    """A planning request's options over one field of the runtime's tenant. Each method
    answers one request and returns what its ``format`` makes of the core result."""

    def __init__(self, rt: Runtime, field_id: str, options: PlanOptions) -> None:
        self.rt, self.field_id, self.options = rt, field_id, options
        # Checked now (a bad option is a 422 before any work); a roadmap_id is looked up in
        # the store on the heavy thread (a plan's warm path first asks what this replica
        # knows to be ready).
        if options.roadmap_id is None:
            self._args: dict[str, Any] | None = self._arguments(None)
        else:
            plan_arguments(options, rt.settings, RoadmapParams())  # only to check the options
            self._args = None

    # -- the requests -------------------------------------------------------------------------
    async def plan(self, start: Sequence[float], goal: Sequence[float],
                   format: Callable[[PlanResult], T]) -> T:
        """The best path from start to goal (:meth:`core.Planner.plan`). A plan whose trees
        are cached (about a millisecond) is answered on the event loop: warm_plan holds what
        it finds and answers None rather than compute."""
        args = self._args
        if args is None:  # a roadmap_id: warm only if this replica knows it ready
            known = self.rt.ready_params(self.field_id, self.options.roadmap_id)
            args = None if known is None else self._arguments(known)
        warm = self.rt.cached_planner(self.field_id) if args is not None else None
        if warm is not None:
            result = warm.warm_plan(start, goal, **for_field(args, warm.field, self.options))
            if result is not None:
                return format(result)
        return await self._heavy(lambda planner, args: format(
            planner.plan(start, goal, **args)), args)

    async def plan_many(self, pairs: Sequence[tuple[Sequence[float], Sequence[float]]],
                        format: Callable[[list[PlanResult | PlanningError]], T]) -> T:
        """Each pair's plan or the error of why not (:meth:`core.Planner.plan_many`); a bad
        roadmap fails the whole request, once."""
        def work(planner: Planner, args: dict[str, Any]) -> T:
            planner.roadmap(args["roadmap"])
            return format(planner.plan_many(pairs, **args))

        return await self._heavy(work)

    async def matrix(self, starts: Sequence[Sequence[float]], goals: Sequence[Sequence[float]],
                     format: Callable[[CostMatrix, Roadmap], T]) -> T:
        """Figures of the best path for every start x goal (:meth:`core.Planner.matrix`),
        formatted with the roadmap they were read on."""
        def work(planner: Planner, args: dict[str, Any]) -> T:
            m = planner.matrix(starts, goals, roadmap=args["roadmap"], model=args["model"],
                               objective=args["objective"], depart_at=args["depart_at"])
            return format(m, planner.roadmap(args["roadmap"]))

        return await self._heavy(work)

    async def tree(self, root: Sequence[float], direction: TreeDirection,
                   format: Callable[[ShortestPathTree], T]) -> T:
        """The shortest-path tree from or to ``root`` (:meth:`core.Planner.tree`)."""
        return await self._heavy(lambda planner, args: format(planner.tree(
            root, direction, args["roadmap"], args["model"], args["objective"], "root",
            depart_at=args["depart_at"])))

    # -- where the work runs --------------------------------------------------------------------
    async def _heavy(self, work: Callable[[Planner, dict[str, Any]], T],
                     args: dict[str, Any] | None = None) -> T:
        """``work(planner, args)`` on a heavy thread, once the field is decoded (a decode
        waiting for memory waits here, holding no thread; an unknown or too large field is
        answered before one is taken). The field is not held meanwhile: a queued request
        must not keep alive one that the cache evicts. A ``roadmap_id`` not resolved yet is
        looked up first (its 404 or 409 before the planner decodes anything)."""
        cancellation = Cancellation()  # cancelled by the pool if it answers 504
        args = args or self._args

        def run() -> T:
            resolved = args or self._arguments(
                self.rt.roadmap_params_of(self.field_id, self.options.roadmap_id))
            planner = self.rt.planner(self.field_id, cancellation)
            return work(planner, for_field(resolved, planner.field, self.options))

        await self.rt.field_async(self.field_id)
        return await self.rt.heavy.run(run, cancellation=cancellation)

    def _arguments(self, roadmap: RoadmapParams | None) -> dict[str, Any]:
        return plan_arguments(self.options, self.rt.settings, roadmap)
