"""A query's points: checked at once, linked to the roadmap once each and shared by every
objective a plan searches, and the straight segment between them.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Sequence

import numpy as np

from core.cost.model import CostModel, segment_figures
from core.cost.objective import Weighting
from core.errors import (
    BlockedPointError,
    NoConnectionError,
    OutOfBoundsError,
    PlanningError,
)
from core.roadmap.prm import (
    Roadmap,
    RoadmapParams,
)
from core.search.trees import (
    PointLink,
)

if TYPE_CHECKING:  # pragma: no cover - the planner owns and calls this module
    from core.plan.planner import Planner


def usable_points(rm: Roadmap, points: Sequence[Sequence[float]],
                   name: str) -> tuple[np.ndarray, dict[int, PlanningError]]:
    """Points (N, 2) checked at once, and the error of each one outside the bounds or
    inside an obstacle (what :meth:`FreeSpace.check_point` raises for it, named
    ``name[i]``) by index."""
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        pts = None
    if pts is None or pts.ndim != 2 or pts.shape[1:] != (2,):
        pts = np.array([rm.free.check_point(p, f"{name}[{i}]") for i, p in
                        enumerate(points)]).reshape(-1, 2)
    ok = np.isfinite(pts).all(axis=1)
    ok[ok] = rm.free.contains(pts[ok])
    bad: dict[int, PlanningError] = {}
    for i in np.flatnonzero(~ok):
        try:
            rm.free.check_point(pts[i], f"{name}[{i}]")  # raises for a bad point
        except (OutOfBoundsError, BlockedPointError) as exc:
            bad[int(i)] = exc
    return pts.reshape(-1, 2), bad


def raise_if_all_unusable(bad: dict[int, PlanningError], count: int) -> None:
    """Raise the first error if every one of ``count`` points is unusable."""
    if count and len(bad) == count:
        raise bad[min(bad)]


def first_index(inverse: np.ndarray, count: int) -> np.ndarray:
    """For each of ``count`` distinct values, the first position where ``inverse`` has it."""
    first = np.full(count, len(inverse), dtype=np.int64)
    np.minimum.at(first, inverse, np.arange(len(inverse)))
    return first


def unless_unconnected(make, *args):
    """``make(*args)``, or None when its point cannot see the roadmap (a null row or column
    of a matrix, not an error of the whole request)."""
    try:
        return make(*args)
    except NoConnectionError:
        return None


def same_point(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two (2,) points are equal (a plan asks it several times: np.array_equal costs
    microseconds each)."""
    return bool(a[0] == b[0] and a[1] == b[1])


class QueryLinks:
    """A query's start and goal links, made at most once each and shared by both objectives."""

    def __init__(self, planner: Planner, params: RoadmapParams, model: CostModel,
                 start: np.ndarray, goal: np.ndarray, roadmap: Roadmap) -> None:
        self.planner, self.params, self.model = planner, params, model
        self.roadmap = roadmap  # one roadmap object per query, even if evicted meanwhile
        self.start_point, self.goal_point = start, goal
        self._made: dict[str, PointLink] = {}
        self._direct: np.ndarray | None = None  # (4,) as integrate_direct, once looked at

    def start(self) -> PointLink:
        return self._get("start", self.start_point)

    def goal(self) -> PointLink:
        return self._get("goal", self.goal_point)

    def direct(self, weighting: Weighting) -> float | None:
        """Search weight of the straight segment start -> goal, or None if it is blocked."""
        objective, _, _, length = self.direct_figures()
        weight = float(weighting.combine(objective, length))
        return None if math.isnan(weight) else weight

    def direct_figures(self) -> np.ndarray:
        """(4,) objective, invasiveness, duration and length of the straight segment start ->
        goal (NaN if it is blocked), integrated once."""
        if self._direct is None:
            a, b = self.start_point, self.goal_point
            if same_point(a, b) or not self.roadmap.free.segment_free(a, b):
                self._direct = np.full(4, np.nan)
            else:
                self._direct = np.array(segment_figures(self.planner.field, a, b, self.model))
        return self._direct

    def _get(self, name: str, point: np.ndarray) -> PointLink:
        if name not in self._made:
            self._made[name] = self.planner.link(point, self.params, self.model, name,
                                                 self.roadmap)
        return self._made[name]
