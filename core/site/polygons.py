"""Obstacle polygons of a blocked-pixel grid: exactly the blocked pixels, merged.

Rows are run-length encoded with numpy, runs of equal columns in consecutive rows are
stacked into rectangles, and the rectangles (which tile the blocked pixels without overlap)
are merged by a coverage union: no Python loop visits a pixel, and the merge is done in
pixel units, where every coordinate is an exact integer, before the one affine step to
metres.
"""

from __future__ import annotations

import numpy as np
import shapely


def blocked_rectangles(blocked: np.ndarray) -> np.ndarray:
    """Rectangles tiling the True pixels of ``blocked`` (height, width), without overlap:
    (n, 4) int64 rows (col0, row0, col1, row1), pixel units, ends exclusive. Row runs of the
    same columns in consecutive rows become one rectangle, so a wall is one or a few."""
    grid = np.asarray(blocked, dtype=bool)
    height, width = grid.shape
    padded = np.zeros((height, width + 2), dtype=np.int8)
    padded[:, 1:-1] = grid
    steps = np.diff(padded, axis=1)  # +1 where a run starts, -1 one past where it ends
    start_rows, start_cols = np.nonzero(steps == 1)
    _, end_cols = np.nonzero(steps == -1)  # same row-major order: the i-th end ends run i
    if start_rows.size == 0:
        return np.zeros((0, 4), dtype=np.int64)
    # Sort runs by (start, end, row): a rectangle is a stretch of consecutive rows there.
    order = np.lexsort((start_rows, end_cols, start_cols))
    c0, c1, row = start_cols[order], end_cols[order], start_rows[order]
    new = np.ones(row.size, dtype=bool)
    new[1:] = (c0[1:] != c0[:-1]) | (c1[1:] != c1[:-1]) | (row[1:] != row[:-1] + 1)
    first = np.flatnonzero(new)
    last = np.append(first[1:], row.size) - 1
    return np.column_stack([c0[first], row[first], c1[first], row[last] + 1]).astype(np.int64)


def blocked_polygons(blocked: np.ndarray, resolution: float, origin: tuple[float, float],
                     simplify: float | None = None) -> list[shapely.Polygon]:
    """Polygons covering exactly the True pixels of ``blocked`` (height, width; row 0 at
    the bottom), pixel (i, j) being the square [x0 + j res, x0 + (j + 1) res] x [y0 + i res,
    y0 + (i + 1) res] m for ``origin`` (x0, y0) and ``resolution`` res (m/pixel): each
    connected region one polygon, holes kept (regions touching at a corner only may come out
    as one polygon or two). ``simplify`` (m) smooths the staircase edges by up to that
    distance, then adds the pixels back, so an obstacle grows by at most ``simplify`` and
    never loses any of its pixels."""
    rectangles = blocked_rectangles(blocked)
    if rectangles.shape[0] == 0:
        return []
    boxes = shapely.box(*rectangles.T.astype(np.float64))
    merged = shapely.union_all(boxes)
    pieces = shapely.get_parts(merged)
    x0, y0 = float(origin[0]), float(origin[1])
    pieces = shapely.transform(pieces, lambda xy: xy * float(resolution) + (x0, y0))
    if simplify is not None and simplify > 0:
        smoothed = shapely.simplify(pieces, simplify, preserve_topology=True)
        pieces = shapely.make_valid(shapely.union(smoothed, pieces))
        pieces = shapely.get_parts(pieces)
        pieces = pieces[shapely.get_type_id(pieces) == 3]  # polygons (no stray lines)
    return [p for p in pieces if not p.is_empty]
