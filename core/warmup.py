"""Loading the compiled kernels before the first request pays for it.

The roadmap build, the arc integration, the search and the refinement run as numba kernels.
Their machine code is cached on disk next to the sources (``cache=True``), but the first call
of each in a process still costs about a second to load (and tens of seconds to compile when
nothing is cached yet, e.g. on a fresh clone or after an upgrade). :func:`warm_up` calls
every kernel once, with the argument types real plans use, on a toy field.

:data:`kernels` tells whether this process is loading them: a service answers "not ready"
meanwhile and holds the work that needs them (:meth:`KernelWarmUp.call_when_loaded`) rather
than letting the compilation eat that work's time limit.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

import shapely

from core.cost.model import CostModel
from core.cost.objective import Objective
from core.field.crowd import uniform_field
from core.field.timed import TimeDependentField
from core.plan.planner import Planner
from core.roadmap.prm import RoadmapParams, warm_up_kernels
from core.search.trees import TreeDirection

__all__ = ["KernelWarmUp", "kernels", "warm_up"]

log = logging.getLogger(__name__)


class KernelWarmUp:
    """Whether a process is loading its compiled kernels, and who waits for them.

    :meth:`loading` is true while a warm-up runs and none has finished before: work that
    starts then would load (or compile) the kernels itself, on its own time. Once a warm-up
    has finished the kernels stay loaded; a failed one ends the wait too (the work then
    loads what it needs itself)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._running = 0
        self._loaded = False
        self._waiters: list[Callable[[], object]] = []

    @property
    def loaded(self) -> bool:
        """Whether a warm-up has finished in this process."""
        return self._loaded

    def loading(self) -> bool:
        """Whether a warm-up runs and none has finished yet."""
        return self._running > 0 and not self._loaded

    def call_when_loaded(self, callback: Callable[[], object]) -> bool:
        """If :meth:`loading`, call ``callback`` (on the warm-up's thread) when the warm-up
        ends, and return True; else return False at once, calling nothing."""
        with self._lock:
            if not self.loading():
                return False
            self._waiters.append(callback)
            return True

    def run(self, warm: Callable[[], object]) -> object:
        """Call ``warm`` as this process's warm-up: :meth:`loading` meanwhile."""
        self._begin()
        ok = False
        try:
            result = warm()
            ok = True
            return result
        finally:
            self._end(ok)

    def start(self, warm: Callable[[], object], name: str = "warm-up") -> threading.Thread:
        """Call ``warm`` as this process's warm-up on a new daemon thread, and return it.
        :meth:`loading` is true from before this returns: a request that arrives while the
        thread is still starting waits for the kernels like any other."""
        self._begin()

        def body() -> None:
            ok = False
            try:
                warm()
                ok = True
            finally:
                self._end(ok)

        thread = threading.Thread(target=body, name=name, daemon=True)
        try:
            thread.start()
        except BaseException:
            self._end(False)
            raise
        return thread

    def _begin(self) -> None:
        with self._lock:
            self._running += 1

    def _end(self, ok: bool) -> None:
        with self._lock:
            self._running -= 1
            self._loaded = self._loaded or ok
            waiters = self._waiters if not self.loading() else []
            if waiters:
                self._waiters = []
        for callback in waiters:
            try:
                callback()
            except Exception:  # one waiter's failure must not keep the others waiting
                log.exception("a callback waiting for the compiled kernels raised")


#: This process's kernels (:func:`warm_up` loads them).
kernels = KernelWarmUp()


def warm_up() -> float:
    """Load (or compile) every compiled kernel of building, integrating, searching and
    refining; the seconds it took. Cheap once loaded (tens of milliseconds). While the first
    one runs, :data:`kernels` says they are loading."""
    return kernels.run(_warm_up)  # type: ignore[return-value]


def _warm_up() -> float:
    began = time.perf_counter()
    warm_up_kernels()
    toy = uniform_field((0.0, 0.0, 10.0, 10.0), 1.0, (0.5, 0.0), 0.25,
                        obstacles=[shapely.box(4.0, 4.0, 6.0, 6.0)])
    planner = Planner(toy, workers=1)
    params = RoadmapParams(samples=200)
    for objective in Objective:
        for prefer in TreeDirection:
            result = planner.plan((1.0, 5.0), (9.0, 5.5), roadmap=params,
                                  objective=objective, prefer=prefer,
                                  model=CostModel(max_speed=1.5))
    result.sampled_profile()  # what a plan answer carries
    planner.matrix([(1.0, 1.0), (2.0, 9.0)], [(9.0, 9.0)], roadmap=params)
    # A field with a time axis plans (depart_at) and grows trees with kernels of its own.
    timed = Planner(TimeDependentField.from_slices([0.0, 50.0, 100.0], [toy] * 3), workers=1)
    timed.plan((1.0, 5.0), (9.0, 5.5), roadmap=params, depart_at=0.0,
               model=CostModel(max_speed=1.5)).sampled_profile()
    timed.tree((1.0, 5.0), TreeDirection.FROM_ROOT, params, depart_at=10.0)
    return time.perf_counter() - began
