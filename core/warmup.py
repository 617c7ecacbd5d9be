"""Loading the compiled kernels before the first request pays for it.

The roadmap build, the arc integration, the search and the refinement run as numba kernels.
Their machine code is cached on disk next to the sources (``cache=True``), but the first call
of each in a process still costs about a second to load (and tens of seconds to compile when
nothing is cached yet, e.g. on a fresh clone or after an upgrade). :func:`warm_up` calls
every kernel once, with the argument types real plans use, on a toy field.
"""

from __future__ import annotations

import time

import shapely

from core.cost import CostModel
from core.field import uniform_field
from core.objective import Objective
from core.planner import Planner
from core.roadmap import RoadmapParams, warm_up_kernels
from core.search import TreeDirection

__all__ = ["warm_up"]


def warm_up() -> float:
    """Load (or compile) every compiled kernel of building, integrating, searching and
    refining; the seconds it took. Cheap once loaded (tens of milliseconds)."""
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
    return time.perf_counter() - began
