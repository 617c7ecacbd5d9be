"""Reading a starts x goals matrix off cached trees and links, without a loop per cell in Python.

A matrix cell is the best of the paths through one of the free point's links into a tree
(the point's link arc plus the tree's weight at that vertex, compared by search weight, as
:func:`core.plan.planner.Planner.plan` compares them) and the direct segment between the two
points. :func:`read_cells` pads the links of all points into one (points, links) table and
reads each tree with one call of a compiled loop, however many points there are.
:class:`DirectSegments` holds the direct segments from one start to the goals it has met,
so a repeated or overlapping matrix does no geometry or integration for pairs it has seen.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Sequence

import numpy as np
from numba import njit

from core.compute.threads import in_parallel
from core.cost.model import CostModel, integrate_segments
from core.cost.objective import Weighting
from core.errors import PlanningError
from core.field.crowd import CrowdField
from core.roadmap.free_space import FreeSpace
from core.search.trees import PointLink, ShortestPathTree


@dataclass(frozen=True)
class PointProblem:
    """Why a matrix's start or goal has no cells: ``side`` "starts" or "goals", its
    ``index`` in that list, and the error a plan from or to it raises."""

    side: str
    index: int
    error: PlanningError


#: Rows of a cell array: search weight, objective, invasiveness, duration (s), length (m).
CELL_ROWS = 5


#: Cells below which a matrix is read on one thread: handing work to another thread costs
#: more than the reads of a small table. A 100 x 100 matrix is read on both: 12.5-14.5 ms
#: in-process against 14.6-17.0 on one thread, one after the other on an idle machine.
PARALLEL_CELLS = 5_000

def read_cells(trees: Sequence[ShortestPathTree | None], links: Sequence[PointLink | None],
               weighting: Weighting, leaving: bool, workers: int = 1) -> np.ndarray:
    """(5, trees, links) figures of the best path between each tree's root and each point.

    ``leaving``: the points are starts and the trees cost-to-go (to_root) trees, the link
    arcs then run point -> vertex; otherwise the points are goals and the trees grow from
    the starts (vertex -> point). Rows: search weight, objective, invasiveness, duration
    (s), length (m); NaN where a tree or a link is None or no link reaches the tree. The
    figures are the per-pair sums (link arc + tree) taken at the first link of least search
    weight, bit for bit what the same sums are for one pair at a time. The links of all
    points are padded into one (points, links) table; each tree is then read by one call of
    a compiled loop (no temporaries the size of the table), the trees spread over
    ``workers`` threads.
    """
    out = np.full((CELL_ROWS, len(trees), len(links)), np.nan)
    present = [o for o, link in enumerate(links) if link is not None]
    if not present or all(t is None for t in trees):
        return out
    chosen = [links[o] for o in present]
    sizes = np.array([len(link.vertices) for link in chosen], dtype=np.int64)
    width = int(sizes.max())
    rows = np.repeat(np.arange(len(chosen)), sizes)
    cols = np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes)

    def table(values: Sequence[np.ndarray], fill, dtype=np.float64) -> np.ndarray:
        padded = np.full((len(chosen), width), fill, dtype=dtype)
        padded[rows, cols] = np.concatenate(values)
        return padded

    costs = [link.costs for link in chosen]
    vertex = table([link.vertices for link in chosen], 0, np.int64)
    # Padding weighs inf: it is never the first minimum of a row that has a finite one.
    link_weight = table([link.weights(weighting, leaving) for link in chosen], np.inf)
    link_values = np.stack([
        table([c.objective_forward if leaving else c.objective_backward for c in costs],
              np.nan),
        table([c.invasiveness_forward if leaving else c.invasiveness_backward for c in costs],
              np.nan),
        table([c.duration for c in costs], np.nan),
        table([c.length for c in costs], np.nan)])
    grown = [r for r, tree in enumerate(trees) if tree is not None]
    cells = np.empty((len(grown), CELL_ROWS, len(chosen)))

    def read(first: int, end: int) -> None:
        for i in range(first, end):
            tree = trees[grown[i]]
            _read_tree(tree.weight, tree.criteria, vertex, link_weight, link_values, cells[i])

    # One task per thread, each a run of trees (a task per tree cost more in hand-offs than
    # the compiled reads save).
    tasks = min(workers, len(grown)) if len(grown) * len(chosen) >= PARALLEL_CELLS else 1
    bounds = np.linspace(0, len(grown), tasks + 1).astype(int)
    in_parallel(*[partial(read, first, end) for first, end in zip(bounds[:-1], bounds[1:])])
    out[:, np.asarray(grown)[:, None], np.asarray(present)[None, :]] = cells.transpose(1, 0, 2)
    return out


@njit(nogil=True, cache=True)
def _read_tree(weight, criteria, vertex, link_weight, link_values, out):  # pragma: no cover
    """One tree's cells (5, points): for each point, the first link of least weight (tree
    weight at its vertex + link weight), then the sums of its four criteria; NaN where no
    link reaches the tree."""
    points, width = link_weight.shape
    for o in range(points):
        best = np.inf
        at = -1
        for j in range(width):
            w = weight[vertex[o, j]] + link_weight[o, j]
            if w < best:
                best = w
                at = j
        if at < 0:
            for r in range(5):
                out[r, o] = np.nan
            continue
        v = vertex[o, at]
        out[0, o] = best
        for r in range(4):
            out[1 + r, o] = link_values[r, o, at] + criteria[v, r]


def point_keys(points: np.ndarray) -> np.ndarray:
    """Points (N, 2) as complex numbers x + iy: exact, and sorted lexicographically."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return points[:, 0] + 1j * points[:, 1]


@dataclass(frozen=True, eq=False)
class DirectSegments:
    """Straight segments from one start to goals it has been paired with.

    ``goals`` (P,) complex x + iy, sorted; ``values`` (4, P): objective, invasiveness,
    duration (s) and length (m) of the segment start -> goal, NaN where it is blocked.
    """

    goals: np.ndarray
    values: np.ndarray

    @property
    def nbytes(self) -> int:
        return int(self.goals.nbytes + self.values.nbytes)

    def find(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For goal keys (G,): which are known (bool (G,)) and their values (4, G)."""
        if len(self.goals) == 0:
            return np.zeros(len(keys), dtype=bool), np.full((4, len(keys)), np.nan)
        at = np.minimum(np.searchsorted(self.goals, keys), len(self.goals) - 1)
        return self.goals[at] == keys, self.values[:, at]

    def merged(self, keys: np.ndarray, values: np.ndarray) -> "DirectSegments":
        """These segments and the new ones (goal keys not yet known), sorted again."""
        goals = np.concatenate([self.goals, keys])
        order = np.argsort(goals, kind="stable")
        merged = DirectSegments(goals[order], np.concatenate([self.values, values], 1)[:, order])
        merged.goals.setflags(write=False)
        merged.values.setflags(write=False)
        return merged


EMPTY_DIRECT = DirectSegments(np.zeros(0, complex), np.zeros((4, 0)))


def integrate_direct(field: CrowdField, free: FreeSpace, model: CostModel, a: np.ndarray,
                     b: np.ndarray) -> np.ndarray:
    """(4, E) objective, invasiveness, duration (s) and length (m) of the segments a -> b
    (E, 2) m, NaN where a segment is blocked or has no length."""
    out = np.full((4, len(a)), np.nan)
    ok = np.any(a != b, axis=1)
    ok[ok] = free.segments_free(a[ok], b[ok])
    if ok.any():
        seg = integrate_segments(field, a[ok], b[ok], model)
        out[:, ok] = np.stack([seg.objective_forward, seg.invasiveness_forward, seg.duration,
                               seg.length])
    return out
