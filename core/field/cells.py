"""Points bucketed by square cells: the points within a radius of one query point in one
compiled call.

Linking a start or goal to a roadmap asks for the vertices within r_n of one point. A k-d
tree answers that well, but its Python-level call (argument checks, a list of Python ints
turned back into an array) cost about 36 us of a warm plan's millisecond here, against
about 14 us for this index (the same vertices for 2,000 random points). Made on first use
from the vertices alone, so nothing of it is stored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["PointCells", "point_cells"]


@dataclass(frozen=True, eq=False)
class PointCells:
    """``points`` (n, 2) m bucketed by square cells of ``size`` m from ``origin`` (x, y) m,
    ``shape`` (ny, nx) cells: ``order`` (n,) the point indices cell by cell (row-major),
    ``starts`` (nx * ny + 1,) where each cell's run begins in ``order``."""

    points: np.ndarray
    origin: tuple[float, float]
    size: float
    shape: tuple[int, int]
    order: np.ndarray
    starts: np.ndarray

    @property
    def nbytes(self) -> int:
        return int(self.order.nbytes + self.starts.nbytes)

    def within(self, point: np.ndarray, radius: float) -> np.ndarray:
        """Sorted indices (int64) of the points at most ``radius`` m from ``point`` (2,) m,
        as ``cKDTree.query_ball_point(point, radius, return_sorted=True)`` gives them."""
        ny, nx = self.shape
        if not math.isfinite(radius):  # every point (and a cell span without bound)
            return np.arange(len(self.points), dtype=np.int64)
        return _within(float(point[0]), float(point[1]), float(radius), self.points,
                       self.order, self.starts, self.origin[0], self.origin[1], self.size,
                       nx, ny)


def point_cells(points: np.ndarray, size: float) -> PointCells:
    """The cell index of ``points`` (n, 2) m with cells of about ``size`` m (larger where
    that would make more cells than points, so that the index stays O(n) in memory)."""
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    if len(points) == 0:
        lo = np.zeros(2)
        extent = np.zeros(2)
    else:
        lo = points.min(axis=0)
        extent = points.max(axis=0) - lo
    size = float(size) if math.isfinite(size) and size > 0 else 1.0
    most = max(len(points), 1)
    cells_x, cells_y = (int(extent[0] // size) + 1, int(extent[1] // size) + 1)
    if cells_x * cells_y > most:
        size *= math.sqrt(cells_x * cells_y / most)
    while (int(extent[0] // size) + 1) * (int(extent[1] // size) + 1) > most:
        size *= 1.05  # the cells' rounding up per axis: a few steps at most
    cells_x, cells_y = (int(extent[0] // size) + 1, int(extent[1] // size) + 1)
    column = np.minimum((points[:, 0] - lo[0]) // size, cells_x - 1).astype(np.int64)
    row = np.minimum((points[:, 1] - lo[1]) // size, cells_y - 1).astype(np.int64)
    cell = row * cells_x + column
    order = np.argsort(cell, kind="stable").astype(np.int32)
    starts = np.searchsorted(cell[order], np.arange(cells_x * cells_y + 1)).astype(np.int64)
    for array in (order, starts):
        array.setflags(write=False)
    return PointCells(points, (float(lo[0]), float(lo[1])), size, (cells_y, cells_x), order,
                      starts)


@njit(nogil=True, cache=True)
def _within(px, py, radius, points, order, starts, x0, y0, size, nx,
            ny):  # pragma: no cover - compiled
    """:meth:`PointCells.within`: the points of the cells a disc of ``radius`` around
    (px, py) touches, counted, then gathered, then sorted."""
    span = math.ceil(radius / size) if radius > 0.0 else 0
    column = math.floor((px - x0) / size)
    row = math.floor((py - y0) / size)
    box = (max(column - span, 0), min(column + span + 1, nx),
           max(row - span, 0), min(row + span + 1, ny))
    none = np.empty(0, dtype=np.int64)
    out = np.empty(_gather(px, py, radius, points, order, starts, nx, box, none),
                   dtype=np.int64)
    _gather(px, py, radius, points, order, starts, nx, box, out)
    out.sort()
    return out


@njit(nogil=True, cache=True, inline="always")
def _gather(px, py, radius, points, order, starts, nx, box,
            out):  # pragma: no cover - compiled
    """How many points of the cells in ``box`` (x from, x to, y from, y to) lie within
    ``radius`` of (px, py); their indices written to ``out`` unless it is empty."""
    reach = radius * radius
    keep = out.shape[0] > 0
    found = 0
    for j in range(box[2], box[3]):
        for i in range(box[0], box[1]):
            c = j * nx + i
            for k in range(starts[c], starts[c + 1]):
                v = order[k]
                dx = points[v, 0] - px
                dy = points[v, 1] - py
                if dx * dx + dy * dy <= reach:
                    if keep:
                        out[found] = v
                    found += 1
    return found
