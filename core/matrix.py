"""Reading a starts x goals matrix off cached trees and links, with array operations only.

A matrix cell is the best of the paths through one of the free point's links into a tree
(the point's link arc plus the tree's weight at that vertex, compared by search weight, as
:func:`core.planner.Planner.plan` compares them) and the direct segment between the two
points. :func:`read_cells` reads every cell of every tree at once: the links of all points
are padded into one (points, links) table, so each tree costs a handful of numpy calls
however many points there are. :class:`DirectSegments` holds the direct segments from one
start to the goals it has met, so a repeated or overlapping matrix does no geometry or
integration for pairs it has seen.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from core.cost import CostModel, integrate_segments
from core.field import CrowdField
from core.objective import Weighting
from core.obstacles import FreeSpace
from core.search import PointLink, ShortestPathTree

#: Rows of a cell array: search weight, objective, invasiveness, duration (s), length (m).
CELL_ROWS = 5


def read_cells(trees: Sequence[ShortestPathTree | None], links: Sequence[PointLink | None],
               weighting: Weighting, leaving: bool) -> np.ndarray:
    """(5, trees, links) figures of the best path between each tree's root and each point.

    ``leaving``: the points are starts and the trees cost-to-go (to_root) trees, the link
    arcs then run point -> vertex; otherwise the points are goals and the trees grow from
    the starts (vertex -> point). Rows: search weight, objective, invasiveness, duration
    (s), length (m); NaN where a tree or a link is None or no link reaches the tree. The
    figures are the per-pair sums (link arc + tree) taken at the first link of least search
    weight, bit for bit what the same sums are for one pair at a time.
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
    vertex = table([link.vertices for link in chosen], 0, np.int64).reshape(-1)
    # Padding weighs inf: it is never the first minimum of a row that has a finite one.
    link_weight = table([link.weights(weighting, leaving) for link in chosen], np.inf)
    link_values = np.stack([
        table([c.objective_forward if leaving else c.objective_backward for c in costs],
              np.nan),
        table([c.invasiveness_forward if leaving else c.invasiveness_backward for c in costs],
              np.nan),
        table([c.duration for c in costs], np.nan),
        table([c.length for c in costs], np.nan)]).reshape(4, -1)
    grown = [r for r, tree in enumerate(trees) if tree is not None]
    # Every tree's weight at every link vertex, one gather per tree; the least per point
    # for all trees at once; then the criteria at the chosen vertices only.
    weights = np.stack([np.take(trees[r].weight, vertex) for r in grown])
    weights = weights.reshape(len(grown), len(chosen), width)
    weights += link_weight  # (the same sum, operand for operand, as one pair's)
    flat = np.arange(len(chosen)) * width + np.argmin(weights, axis=2)  # (trees, points)
    chosen_vertex = np.take(vertex, flat)
    along = np.stack([np.take(trees[r].criteria, chosen_vertex[i], axis=0)
                      for i, r in enumerate(grown)])  # (trees, points, 4)
    cells = np.empty((CELL_ROWS, len(grown), len(chosen)))
    cells[0] = np.take_along_axis(weights.reshape(len(grown), -1), flat, axis=1)
    np.add(np.take(link_values, flat, axis=1), along.transpose(2, 0, 1), out=cells[1:])
    cells[:, ~np.isfinite(cells[0])] = np.nan
    out[:, np.asarray(grown)[:, None], np.asarray(present)[None, :]] = cells
    return out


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
