"""Local continuous refinement of a roadmap path under the exact cost, obstacles kept out.

A roadmap path zig-zags between sampled vertices. Refinement subdivides it and then moves
its interior waypoints in two stages:

1. Quasi-Newton rounds (L-BFGS-B): all waypoints move at once, with a gradient from central
   differences of the segment costs computed in one batched integration. Each waypoint is
   boxed so that it moves less than the clearance of its two segments: whatever the
   optimiser does, every segment stays collision-free. Boxes are re-centred each round.
2. A vectorised pattern search polishes what the boxes held back (waypoints pressed against
   an obstacle): every other waypoint tries eight moves at once with its neighbours fixed,
   keeps the best collision-free move that lowers the cost, and halves its step otherwise.

The cost never increases and the endpoints never move.

:func:`quick_refine` is the fast variant meant to run on every plan (under a millisecond):
a compiled kernel integrates the model's per-metre cost interpolated from the grid nodes
(:func:`cost_table`, the exact rule's integrand up to its interpolation), with its analytic
gradient; a few projected L-BFGS iterations inside clearance boxes re-centred every
iteration; and a pattern search, with exact segment tests, only for the waypoints near
obstacles, where the boxes hold the path back. The refined path is judged by the exact
rule (:func:`core.cost.trajectory.path_totals`) and kept only if that is lower.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numba
import numpy as np

from core.cost.model import CostModel, default_step, integrate_segments, model_arguments, speed_at
from core.cost.objective import Objective, Weighting
from core.cost.trajectory import Totals, path_totals
from core.field.crowd import CrowdField
from core.roadmap.free_space import CLEARANCE_MARGIN, FreeSpace, segment_clearance

SegmentCost = Callable[[np.ndarray, np.ndarray], np.ndarray]

_ANGLES = np.arange(8) * (np.pi / 4)
DIRECTIONS = np.column_stack([np.cos(_ANGLES), np.sin(_ANGLES)])

#: Sweeps (both parities) after which the pattern search stops even if steps are large.
MAX_SWEEPS = 12

#: Quasi-Newton rounds (each re-centres the clearance boxes; a second one gained about
#: 1e-5 relative in trials) and iterations per round.
ROUNDS = 1
ITERATIONS = 150


def social_cost(field: CrowdField, model: CostModel, tie: float = 0.0) -> SegmentCost:
    """Segment cost a -> b: the objective integral of the cost model, plus ``tie`` times the
    length (m), the planner's tie-break (:mod:`core.cost.objective`)."""
    def cost(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        c = integrate_segments(field, a, b, model)
        return c.objective_forward + tie * c.length
    return cost


def length_cost(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Segment cost a -> b: Euclidean length (m)."""
    return np.hypot(*(b - a).T)


def subdivide(path: np.ndarray, max_segment: float) -> np.ndarray:
    """Insert evenly spaced waypoints so that no segment is longer than ``max_segment`` m."""
    path = np.ascontiguousarray(path, dtype=np.float64).reshape(-1, 2)
    return path.copy() if len(path) < 2 else _subdivide(path, float(max_segment))


@numba.njit(nogil=True, cache=True)
def _subdivide(path, max_segment):
    """Each segment of ``path`` (K, 2) cut into ceil(length / max_segment) (>= 1) equal
    pieces; the waypoints a + (j / pieces) (b - a) and the last point."""
    k = path.shape[0]
    pieces = np.empty(max(k - 1, 0), dtype=np.int64)
    for i in range(k - 1):
        length = np.hypot(path[i + 1, 0] - path[i, 0], path[i + 1, 1] - path[i, 1])
        pieces[i] = max(int(np.ceil(length / max_segment)), 1)
    out = np.empty((pieces.sum() + 1, 2))
    row = 0
    for i in range(k - 1):
        dx = path[i + 1, 0] - path[i, 0]
        dy = path[i + 1, 1] - path[i, 1]
        for j in range(pieces[i]):
            fraction = j / pieces[i]
            out[row, 0] = path[i, 0] + fraction * dx
            out[row, 1] = path[i, 1] + fraction * dy
            row += 1
    out[row] = path[k - 1]
    return out


def refine_path(
    field: CrowdField,
    free: FreeSpace,
    path: np.ndarray,
    cost: SegmentCost,
    max_segment: float,
    min_step: float | None = None,
) -> np.ndarray:
    """Return a path from the same start to the same goal whose cost is <= ``path``'s.

    ``cost`` maps segment endpoint arrays (E, 2), (E, 2) to (E,) costs; ``max_segment`` (m)
    sets the subdivision; the pattern search ends when every waypoint's step is below
    ``min_step`` (default: a sixteenth of a grid cell). ``path`` must be collision-free.
    """
    points = subdivide(path, max_segment)
    if len(points) <= 2:
        return points
    min_step = default_step(field) / 8 if min_step is None else min_step
    total = float(cost(points[:-1], points[1:]).sum())
    for _ in range(ROUNDS):
        moved, moved_total = _quasi_newton_round(free, points, cost, max_segment, min_step)
        if not moved_total < total - 1e-9 * abs(total):
            break
        points, total = moved, moved_total
    return _pattern_search(free, points, cost, 0.25 * max_segment, min_step)


def _quasi_newton_round(
    free: FreeSpace, points: np.ndarray, cost: SegmentCost, max_segment: float, h: float
) -> tuple[np.ndarray, float]:
    """One L-BFGS-B run over the interior waypoints inside their collision-safe boxes."""
    inner = points[1:-1]
    count = len(inner)
    limit = np.full(count, 0.5 * max_segment)
    if free.has_obstacles:
        clearance = free.distance_to_segments(points[:-1], points[1:])
        # Moving each end by less than the segment's clearance keeps the segment free.
        limit = np.minimum(limit, 0.99 * np.minimum(clearance[:-1], clearance[1:]) / np.sqrt(2))
    b = free.bounds
    low = np.maximum(inner - limit[:, None], [b.xmin, b.ymin])
    high = np.minimum(inner + limit[:, None], [b.xmax, b.ymax])
    first, last = points[0], points[-1]
    offsets = np.array([[h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h]])

    def value_and_gradient(x: np.ndarray) -> tuple[float, np.ndarray]:
        p = x.reshape(-1, 2)
        full = np.vstack([first, p, last])
        # Each waypoint's four nudges change only its two segments: one batched integration
        # of the path and all nudged segments gives the value and a central-difference
        # gradient.
        nudged = (p[:, None, :] + offsets).reshape(-1, 2)
        before = np.repeat(full[:-2], 4, axis=0)
        after = np.repeat(full[2:], 4, axis=0)
        a = np.concatenate([full[:-1], before, nudged])
        z = np.concatenate([full[1:], nudged, after])
        costs = cost(a, z)
        segments = costs[: len(full) - 1]
        local = (costs[len(full) - 1: len(full) - 1 + 4 * count]
                 + costs[len(full) - 1 + 4 * count:]).reshape(count, 4)
        grad = np.column_stack([local[:, 0] - local[:, 1], local[:, 2] - local[:, 3]]) / (2 * h)
        return float(segments.sum()), grad.ravel()

    x, value = _projected_lbfgs(value_and_gradient, inner.ravel(), low.ravel(), high.ravel())
    return np.vstack([first, x.reshape(-1, 2), last]), value


def _projected_lbfgs(
    fun: Callable[[np.ndarray], tuple[float, np.ndarray]],
    x: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    memory: int = 8,
) -> tuple[np.ndarray, float]:
    """Minimise ``fun`` in the box [low, high] by L-BFGS directions, projection and
    backtracking; every accepted step lowers the value. Returns (x, value).

    Written out because the path has a few hundred variables and cheap evaluations, where
    the per-iteration overhead of scipy's L-BFGS-B dominated the run time.
    """
    value, grad = fun(x)
    stalled = 0
    steps: list[np.ndarray] = []
    changes: list[np.ndarray] = []
    for _ in range(ITERATIONS):
        # Components pinned at a bound and pushed outward are held still.
        free = ~(((x <= low) & (grad > 0)) | ((x >= high) & (grad < 0)))
        q = np.where(free, grad, 0.0)
        alphas = []
        for s, y in zip(reversed(steps), reversed(changes)):
            a = (s @ q) / (y @ s)
            alphas.append(a)
            q = q - a * y
        if steps:
            q *= (steps[-1] @ changes[-1]) / (changes[-1] @ changes[-1])
        for (s, y), a in zip(zip(steps, changes), reversed(alphas)):
            q = q + (a - (y @ q) / (y @ s)) * s
        direction = -np.where(free, q, 0.0)
        if direction @ grad >= 0:  # not a descent direction: restart from steepest descent
            direction = -np.where(free, grad, 0.0)
            steps.clear()
            changes.clear()
        t = 1.0
        for _ in range(20):
            candidate = np.clip(x + t * direction, low, high)
            new_value, new_grad = fun(candidate)
            if new_value < value:
                break
            t *= 0.5
        else:
            return x, value
        s, y = candidate - x, new_grad - grad
        if s @ y > 1e-16:
            steps.append(s)
            changes.append(y)
            if len(steps) > memory:
                steps.pop(0)
                changes.pop(0)
        stalled = stalled + 1 if value - new_value < 1e-9 * abs(value) else 0
        x, value, grad = candidate, new_value, new_grad
        if stalled >= 3:
            break
    return x, value


def _pattern_search(
    free: FreeSpace, points: np.ndarray, cost: SegmentCost, first_step: float, min_step: float
) -> np.ndarray:
    """Move alternate waypoints to their best collision-free nudge until steps are tiny."""
    points = points.copy()
    count = len(points)
    step = np.full(count, first_step)
    step[[0, -1]] = 0.0  # endpoints stay
    segment_cost = cost(points[:-1], points[1:])
    moves = len(DIRECTIONS)
    for _ in range(MAX_SWEEPS):
        for parity in (1, 2):
            index = np.arange(parity, count - 1, 2)
            index = index[step[index] >= min_step]
            if len(index) == 0:
                continue
            k = len(index)
            candidates = points[index, None, :] + step[index, None, None] * DIRECTIONS
            flat = candidates.reshape(-1, 2)
            before = np.repeat(points[index - 1], moves, axis=0)
            after = np.repeat(points[index + 1], moves, axis=0)
            cost_in = cost(before, flat).reshape(k, moves)
            cost_out = cost(flat, after).reshape(k, moves)
            total = cost_in + cost_out
            total[~_feasible(free, before, flat, after).reshape(k, moves)] = np.inf
            best = np.argmin(total, axis=1)
            rows = np.arange(k)
            current = segment_cost[index - 1] + segment_cost[index]
            better = total[rows, best] < current * (1.0 - 1e-12)
            moved = index[better]
            points[moved] = candidates[rows[better], best[better]]
            segment_cost[moved - 1] = cost_in[rows[better], best[better]]
            segment_cost[moved] = cost_out[rows[better], best[better]]
            step[index[~better]] *= 0.5
        if np.all(step[1:-1] < min_step):
            break
    return points


def _feasible(free: FreeSpace, before: np.ndarray, middle: np.ndarray, after: np.ndarray):
    ok = free.contains(middle)
    if not free.has_obstacles:
        return ok
    clear_mid = free.distance_to_obstacles(middle)
    ok &= free.segments_free(before, middle, clear_b=clear_mid)
    ok &= free.segments_free(middle, after, clear_a=clear_mid)
    return ok


# -- quick refinement: compiled cost, analytic gradient, projected L-BFGS, local polish ---

#: Least quasi-Newton iterations of the first descent of :func:`quick_refine`, and of each
#: descent after a polish. The progress rule below decides how long a descent really runs:
#: on the benchmark scenes 5 and 15 gave the same plans within 0.02 %, 5 in 30 % less time.
QUICK_ITERATIONS = 5
QUICK_POLISH_ITERATIONS = 5

#: A descent goes on past its iterations, up to QUICK_MAX_ITERATIONS, while its last
#: QUICK_WINDOW iterations lowered the cost by more than QUICK_PROGRESS (relative): a
#: roadmap path starts within about 1 % of its optimum and stops on time, a poor path
#: (a wide zig-zag) is still straightened.
QUICK_MAX_ITERATIONS = 200
QUICK_WINDOW = 5
QUICK_PROGRESS = 1e-3

#: Step halvings before a line search gives up (the step is then 1/16 of the first): in
#: trials, longer searches found almost nothing and cost most of the time when they ran.
QUICK_HALVINGS = 4

#: Rounds of (polish of the waypoints near obstacles, then a descent) after the first
#: descent; a round whose polish moves nothing ends the refinement.
QUICK_ROUNDS = 1

#: Pieces of the integration while the waypoints move, in units of the exact rule's
#: (half a cell): coarser pieces make each cost and gradient cheaper, and the result is
#: still judged by the exact rule (it is kept only if its exact cost is lower). 3 (pieces
#: of 1.5 cells) took 11-13 % less time than 2 on 128 plans of the hot bench's field, the
#: refined plans 0.0002 % costlier on average (at most 0.1 %); 6 took 9-12 % less again,
#: the refined plans 0.0003 % cheaper on average (at most 0.04 % costlier). A refined path
#: refined once more can then come out a little cheaper, so no caller refines a path twice
#: on one field (the time-dependent planner's snapshot plan, :mod:`core.plan.timed`).
QUICK_PIECE_SCALE = 6.0

#: Quantities of a :func:`cost_table` cell: the per-metre cost before the flux term, and
#: the flux rho mu (x, y); and the bytes of a cell (four terms of each, float64).
TABLE_QUANTITIES = 3
TABLE_CELL_BYTES = 4 * TABLE_QUANTITIES * 8

#: Pattern-search sweeps of one polish.
QUICK_SWEEPS = 8


@dataclass(frozen=True, eq=False)
class CostTable:
    """The refinement's integrand over a window of a field's grid (:func:`cost_table`):
    ``cells`` (rows * width, 4, 3), read-only, the window's cells from the grid's cell
    (``col0``, ``row0``), ``width`` cells a row."""

    cells: np.ndarray
    col0: int
    row0: int
    width: int

    @property
    def rows(self) -> int:
        return self.cells.shape[0] // self.width

    @property
    def nbytes(self) -> int:
        return int(self.cells.nbytes)


def cost_table(field: CrowdField, model: CostModel,
               window: tuple[int, int, int, int] | None = None) -> CostTable:
    """The refinement's integrand on ``field`` under ``model``: bilinear cells laid out as
    :attr:`CrowdField.cells` ([cell, term, quantity]; terms: the value at the cell's
    lower-left node, the x and y slopes and the cross term, per grid unit) for three
    quantities made at the grid nodes:

    - ``c = (rho (||mu||^2 + s2) + lambda) / v* + rho v*``, the objective per metre at the
      optimal speed v* before the flux term (its time weight's share included);
    - the flux ``rho mu`` (x, y), in the same units (people / (m s)).

    Moving along unit direction u costs ``c - 2 rho mu . u`` per metre, as in
    :mod:`core.cost.model`. The exact rule interpolates rho, mu and s2 and costs the result; this
    interpolates the node costs, so the two agree exactly where the cost is bilinear in
    position (e.g. any density over a uniform flow) and within the interpolation's error
    elsewhere (3e-4 relative at most, 2e-4 on average, over the paths of the hot bench's
    field). A kernel reads 12 numbers a sample instead of 16 and takes no square root.

    ``window`` (first column, first row, last column, last row of grid nodes) limits the
    table to the cells between them; the whole grid by default (96 bytes a cell; one
    compiled pass over the nodes: 0.2 ms for a 200 x 200 grid).
    """
    ny, nx = field.shape
    col0, row0, col1, row1 = (0, 0, nx - 1, ny - 1) if window is None else window
    if not (0 <= col0 < col1 <= nx - 1 and 0 <= row0 < row1 <= ny - 1):
        raise ValueError(f"window {window} is not a range of the grid's {nx} x {ny} nodes")
    rows, cols = slice(row0, row1 + 1), slice(col0, col1 + 1)
    cells = _cost_table(field.density[rows, cols], field.velocity_x[rows, cols],
                        field.velocity_y[rows, cols], field.variance[rows, cols],
                        *model_arguments(model))
    cells.flags.writeable = False
    return CostTable(cells, col0, row0, col1 - col0)


def window_around(field: CrowdField, path: np.ndarray,
                  margin: float) -> tuple[int, int, int, int]:
    """The grid nodes (first column, first row, last column, last row) of the cells within
    ``margin`` m of the box around ``path`` (K, 2), clipped to the grid."""
    xmin, ymin, _, _ = field.bounds
    dx, dy = field.spacing
    ny, nx = field.shape
    lo = path.min(axis=0) - margin
    hi = path.max(axis=0) + margin
    col0 = int(min(max(np.floor((lo[0] - xmin) / dx), 0), nx - 2))
    row0 = int(min(max(np.floor((lo[1] - ymin) / dy), 0), ny - 2))
    col1 = int(max(min(np.ceil((hi[0] - xmin) / dx), nx - 1), col0 + 1))
    row1 = int(max(min(np.ceil((hi[1] - ymin) / dy), ny - 1), row0 + 1))
    return col0, row0, col1, row1


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _cost_table(density, velocity_x, velocity_y, variance, min_speed, speed_cap,
                time_weight):
    """:func:`cost_table`'s cells from the (ny, nx) grids; speeds as :func:`speed_at`."""
    ny, nx = density.shape
    nodes = np.empty((TABLE_QUANTITIES, ny, nx))
    for row in range(ny):
        for col in range(nx):
            rho = density[row, col]
            mux = velocity_x[row, col]
            muy = velocity_y[row, col]
            mean_square = mux * mux + muy * muy + variance[row, col]
            speed = speed_at(rho, mean_square, min_speed, speed_cap, time_weight)
            nodes[0, row, col] = (rho * mean_square + time_weight) / speed + rho * speed
            nodes[1, row, col] = rho * mux
            nodes[2, row, col] = rho * muy
    cells = np.empty(((ny - 1) * (nx - 1), 4, TABLE_QUANTITIES))
    for row in range(ny - 1):
        for col in range(nx - 1):
            c = row * (nx - 1) + col
            for q in range(TABLE_QUANTITIES):
                g00 = nodes[q, row, col]
                g01 = nodes[q, row, col + 1]
                g10 = nodes[q, row + 1, col]
                cells[c, 0, q] = g00
                cells[c, 1, q] = g01 - g00
                cells[c, 2, q] = g10 - g00
                cells[c, 3, q] = nodes[q, row + 1, col + 1] - g01 - g10 + g00
    return cells


def quick_refine(
    field: CrowdField,
    free: FreeSpace,
    path: np.ndarray,
    model: CostModel,
    weighting: Weighting,
    max_segment: float,
) -> np.ndarray:
    """Return a path from the same start to the same goal whose search weight is <= ``path``'s.

    The weight is ``weighting``'s (social: objective integral + tie * length; naive: length,
    its 1e-9 tie term dropped since it cannot move a continuous optimum). ``path`` (K, 2) m
    must be collision-free. It is subdivided into segments of at most ``max_segment`` m, and
    the interior waypoints move by projected L-BFGS on the midpoint rule of the model's
    per-metre cost (:func:`cost_table`) and its analytic gradient, inside boxes smaller than
    each segment's clearance; then waypoints near obstacles are polished by a pattern search
    with exact segment checks, and the descent repeats. All of it runs compiled (numba, no
    GIL). The result is judged by the exact rule: if it does not improve, ``path`` itself is
    returned.
    """
    return quick_refine_scored(field, free, path, model, weighting, max_segment)[0]


def quick_refine_scored(
    field: CrowdField,
    free: FreeSpace,
    path: np.ndarray,
    model: CostModel,
    weighting: Weighting,
    max_segment: float,
    totals: Totals | None = None,
    table: CostTable | None = None,
) -> tuple[np.ndarray, Totals]:
    """:func:`quick_refine`'s path and its totals (:func:`core.cost.trajectory.path_totals`),
    which the comparison with ``path`` needed anyway: a caller that reports the refined
    path's figures integrates nothing more. ``totals`` are ``path``'s if known (a roadmap
    path's sums of arc integrals), else they are integrated. ``table`` is
    ``cost_table(field, model)`` if the caller keeps one (a planner caches it); else a table
    of the cells around the path is made (:data:`WINDOW_MARGIN`; social plans only: naive
    ones do not read the field), and the waypoints stay inside it."""
    path = np.ascontiguousarray(path, dtype=np.float64).reshape(-1, 2)
    start = path_totals(field, path, model) if totals is None else totals
    if len(path) <= 2:
        return path.copy(), start
    fb = free.bounds
    box = np.array([fb.xmin, fb.ymin, fb.xmax, fb.ymax])
    social = weighting.objective is Objective.SOCIAL
    if social:
        w_objective, w_length = 1.0, weighting.tie
        if table is None:
            extent = float(np.max(path.max(axis=0) - path.min(axis=0)))
            table = cost_table(field, model, window_around(
                field, path, WINDOW_MARGIN * extent + 4.0 * max_segment))
            _keep_inside(box, field, table)
    else:
        w_objective, w_length = 0.0, 1.0
        table = _NO_TABLE
    par = kernel_parameters(field, table, w_objective, w_length, QUICK_PIECE_SCALE)
    ny, nx = field.shape
    grids = (table.cells, nx, ny)
    edges, rings, ring_boxes = free.boundary
    if social:
        points = subdivide(path, max_segment)
    else:
        # The shortest path is straight between obstacle corners: cut every corner the
        # obstacles allow, then let the remaining waypoints slide towards the corners.
        points = _shortcut(path, edges, rings, ring_boxes)
    trust = 0.5 * max_segment
    _refine_kernel(points, *grids, par, edges, rings, ring_boxes, box, trust,
                   QUICK_ITERATIONS, QUICK_POLISH_ITERATIONS, QUICK_ROUNDS, QUICK_SWEEPS,
                   default_step(field) / 8, QUICK_HALVINGS)
    end = path_totals(field, points, model)

    def weight(t: Totals) -> float:
        return w_objective * t.objective + w_length * t.length

    return (points, end) if weight(end) < weight(start) else (path.copy(), start)


#: A table made for one refinement covers the path's box widened by this fraction of its
#: larger side (plus four segments): waypoints move a few segments' length at most.
WINDOW_MARGIN = 0.25

#: The table a naive refinement passes: its kernels never read the field.
_NO_TABLE = CostTable(np.zeros((1, 4, TABLE_QUANTITIES)), 0, 0, 1)


def _keep_inside(box: np.ndarray, field: CrowdField, table: CostTable) -> None:
    """Shrink ``box`` (xmin, ymin, xmax, ymax) m in place to the nodes ``table`` covers."""
    xmin, ymin, _, _ = field.bounds
    dx, dy = field.spacing
    box[0] = max(box[0], xmin + table.col0 * dx)
    box[1] = max(box[1], ymin + table.row0 * dy)
    box[2] = min(box[2], xmin + (table.col0 + table.width) * dx)
    box[3] = min(box[3], ymin + (table.row0 + table.rows) * dy)


def kernel_parameters(field: CrowdField, table: CostTable, w_objective: float,
                      w_length: float, piece_scale: float) -> np.ndarray:
    """The ``par`` array of :func:`_segment_cost`: the grid's origin (m), the reciprocals of
    its spacing (1/m), the objective and length weights, the reciprocals of the largest
    piece along each axis (1/m; pieces of ``piece_scale`` times the exact rule's half cell),
    and the table's first column, first row, width and height (cells). Reciprocals,
    because the kernels multiply by them in every segment (a division costs several
    multiplications' time)."""
    xmin, ymin, _, _ = field.bounds
    dx, dy = field.spacing
    half = 0.5 * piece_scale
    return np.array([xmin, ymin, 1.0 / dx, 1.0 / dy, w_objective, w_length,
                     1.0 / (half * dx), 1.0 / (half * dy), table.col0, table.row0,
                     table.width, table.rows])


# The kernels below skip numba's zero-divisor checks (error_model="numpy", as core.cost.model's):
# every divisor is a cell size, a piece count, a speed >= min_speed > 0 or guarded.
@numba.njit(nogil=True, cache=True, inline="always", error_model="numpy")
def _bilinear(cells, c, q, tx, ty):
    """Value and grid-unit derivatives of quantity ``q`` in cell ``c``'s bilinear patch of a
    :func:`cost_table` (the order of operations of :meth:`CrowdField.interpolate_grid`)."""
    c1 = cells[c, 1, q]
    c2 = cells[c, 2, q]
    c3 = cells[c, 3, q]
    return cells[c, 0, q] + c1 * tx + (c2 + c3 * tx) * ty, c1 + c3 * ty, c2 + c3 * tx


# 1 / m for the piece counts a segment has: a division was on every segment's critical
# path. With it, and the count of square pieces read from the length rather than from a
# second square root, an evaluation took 0.89 of the time and a social refinement 0.96-0.97
# (paired in process, 300 plans of the hot bench's field, the same paths bit for bit).
_RECIPROCALS = 1.0 / np.maximum(np.arange(64, dtype=np.float64), 1.0)


# Inlined: a call per segment cost the descent's evaluations and the polish's trials about
# 6 % of the refinement (the same arithmetic, plans identical bit for bit).
@numba.njit(nogil=True, cache=True, inline="always", error_model="numpy")
def _segment_cost(cells, nx, ny, par, ax, ay, bx, by, gradient):
    """Weighted cost of segment a -> b and, if ``gradient`` has 4 entries, its derivatives
    (d/dax, d/day, d/dbx, d/dby) written there, piece counts held fixed.

    ``cells`` are a :class:`CostTable`'s; ``par`` is :func:`kernel_parameters`' array (the
    samples must fall inside the table's window). The
    objective is the midpoint rule over pieces no longer than its piece size along each
    axis: with the table's per-metre cost c and flux f at the piece midpoints,
    (length c_k - 2 f_k . (b - a)) / pieces summed over the pieces. Its gradient is exact
    for that sum: with G_k = length grad c - 2 (grad f)^T (b - a) at sample k (at t_k along
    the segment), d/da = (-u sum c + 2 sum f + sum (1 - t_k) G_k) / pieces and
    d/db = (u sum c - 2 sum f + sum t_k G_k) / pieces. No division but one, and a square
    root instead of hypot (which guards against overflow these lengths cannot reach): the
    two were a third of an evaluation's time.
    """
    xmin, ymin, inv_dx, inv_dy = par[0], par[1], par[2], par[3]
    w_obj, w_len = par[4], par[5]
    ddx = bx - ax
    ddy = by - ay
    length = np.sqrt(ddx * ddx + ddy * ddy)
    inv_length = 1.0 / length if length > 0 else 0.0
    ux = ddx * inv_length
    uy = ddy * inv_length
    want = gradient.shape[0] == 4
    if want:
        gradient[0] = -w_len * ux
        gradient[1] = -w_len * uy
        gradient[2] = w_len * ux
        gradient[3] = w_len * uy
    cost = w_len * length
    if w_obj == 0.0:
        return cost
    if par[6] == par[7]:  # square pieces (square cells): the count is the length's
        m = max(int(np.ceil(length * par[6])), 1)
    else:
        px = ddx * par[6]
        py = ddy * par[7]
        m = max(int(np.ceil(np.sqrt(px * px + py * py))), 1)
    col0 = int(par[8])  # the table's window of the grid: its first and last cells
    row0 = int(par[9])
    width = int(par[10])
    col1 = col0 + width - 1
    row1 = row0 + int(par[11]) - 1
    ox = (ax - xmin) * inv_dx
    oy = (ay - ymin) * inv_dy
    sx = ddx * inv_dx
    sy = ddy * inv_dy
    s_c = 0.0
    s_fx = 0.0
    s_fy = 0.0
    all_x = 0.0  # sums over the samples of G and of t * G, in grid units
    all_y = 0.0
    late_x = 0.0
    late_y = 0.0
    inverse_m = _RECIPROCALS[m] if m < _RECIPROCALS.shape[0] else 1.0 / m
    for k in range(m):
        t = (k + 0.5) * inverse_m
        gx = ox + sx * t
        gy = oy + sy * t
        inside_x = 0.0 <= gx <= nx - 1.0
        inside_y = 0.0 <= gy <= ny - 1.0
        gx = min(max(gx, 0.0), nx - 1.0)
        gy = min(max(gy, 0.0), ny - 1.0)
        # The window's cells (the grid's last, as the field's own, for a whole table): a
        # sample on a window's edge, or a rounding outside it, reads the cell inside.
        col = min(max(int(gx), col0), col1)
        row = min(max(int(gy), row0), row1)
        tx = gx - col
        ty = gy - row
        c = (row - row0) * width + (col - col0)
        per_metre, per_metre_x, per_metre_y = _bilinear(cells, c, 0, tx, ty)
        fx, fx_x, fx_y = _bilinear(cells, c, 1, tx, ty)
        fy, fy_x, fy_y = _bilinear(cells, c, 2, tx, ty)
        s_c += per_metre
        s_fx += fx
        s_fy += fy
        if want:
            gxw = length * per_metre_x - 2.0 * (fx_x * ddx + fy_x * ddy)
            gyw = length * per_metre_y - 2.0 * (fx_y * ddx + fy_y * ddy)
            if not inside_x:  # clamped to the grid's edge: flat outside
                gxw = 0.0
            if not inside_y:
                gyw = 0.0
            all_x += gxw
            all_y += gyw
            late_x += t * gxw
            late_y += t * gyw
    piece = length * inverse_m
    along = (s_fx * ddx + s_fy * ddy) * piece * inv_length
    # Never below 0 at a node (c >= 2 |f| there, so also between), but rounding may be.
    cost += w_obj * max(s_c * piece - 2.0 * along, 0.0)
    if want:
        all_x *= inv_dx  # the sums were in grid units: once per segment, not per sample
        late_x *= inv_dx
        all_y *= inv_dy
        late_y *= inv_dy
        w = w_obj * inverse_m
        gradient[0] += w * (-s_c * ux + 2.0 * s_fx + all_x - late_x)
        gradient[1] += w * (-s_c * uy + 2.0 * s_fy + all_y - late_y)
        gradient[2] += w * (s_c * ux - 2.0 * s_fx + late_x)
        gradient[3] += w * (s_c * uy - 2.0 * s_fy + late_y)
    return cost


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _path_value(points, cells, nx, ny, par, gradient):
    """Weighted cost of the polyline ``points`` (K, 2); its gradient in ``gradient`` (K, 2)
    (endpoints included) unless that is empty."""
    want = gradient.shape[0] > 0
    if want:
        gradient[:] = 0.0
    one = np.zeros(4 if want else 0)
    total = 0.0
    for i in range(points.shape[0] - 1):
        total += _segment_cost(cells, nx, ny, par, points[i, 0], points[i, 1],
                               points[i + 1, 0], points[i + 1, 1], one)
        if want:
            gradient[i, 0] += one[0]
            gradient[i, 1] += one[1]
            gradient[i + 1, 0] += one[2]
            gradient[i + 1, 1] += one[3]
    return total


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _descend(points, cells, nx, ny, par, edges, rings, ring_boxes, box, trust,
             iterations, halvings):
    """Move the interior waypoints of ``points`` (K, 2) in place by projected L-BFGS; every
    accepted step lowers the cost. Before each step every waypoint gets a box of half-width
    below its segments' clearance / sqrt(2) (and at most ``trust`` m): moving both ends of a
    segment by less than d keeps it within d of where it was, so it stays free. Runs
    ``iterations`` steps, more (up to :data:`QUICK_MAX_ITERATIONS`) while the last
    :data:`QUICK_WINDOW` still gained more than :data:`QUICK_PROGRESS`. Returns the final
    cost."""
    memory = 8
    k = points.shape[0]
    n = 2 * (k - 2)
    cap = trust * np.sqrt(2.0) / 0.99
    full_grad = np.empty_like(points)
    value = _path_value(points, cells, nx, ny, par, full_grad)
    x = points[1:-1].copy().ravel()
    grad = full_grad[1:-1].copy().ravel()
    steps = np.zeros((memory, n))
    changes = np.zeros((memory, n))
    rhos = np.zeros(memory)
    alphas = np.zeros(memory)
    stored = 0
    newest = -1
    trial = points.copy()
    q = np.empty(n)
    lo = np.empty(n)
    hi = np.empty(n)
    clear = np.empty(k - 1)
    # A lower bound of each segment's clearance: measured out to ``reach``, then lowered by
    # how far its ends have moved since (a segment moves no farther than its farther end).
    # Far from obstacles it stays above cap for several steps, and the segment's clearance
    # is then cap without a look at the obstacles: the same boxes, fewer tests.
    reach = cap + 4.0 * trust
    lower = np.full(k - 1, -np.inf)
    candidate = np.empty(n)
    new_grad = np.empty(n)
    step_now = np.empty(n)
    change_now = np.empty(n)
    stalled = 0
    slots = QUICK_WINDOW + 1
    history = np.full(slots, np.inf)  # costs before the last QUICK_WINDOW steps, cyclic
    for it in range(QUICK_MAX_ITERATIONS):
        history[it % slots] = value
        if it >= iterations and (history[(it + 1) % slots] - value
                                 < QUICK_PROGRESS * abs(value)):
            break
        for j in range(k - 1):
            if lower[j] >= cap:  # segment_clearance would answer cap: skip it
                clear[j] = cap
                continue
            found = segment_clearance(trial[j, 0], trial[j, 1], trial[j + 1, 0],
                                      trial[j + 1, 1], edges, rings, ring_boxes, reach)
            lower[j] = found
            clear[j] = min(found, cap)
        for i in range(k - 2):
            limit = 0.99 / np.sqrt(2.0) * (min(clear[i], clear[i + 1]) - CLEARANCE_MARGIN)
            limit = max(limit, 0.0)
            for c in range(2):
                j = 2 * i + c
                lo[j] = max(x[j] - limit, box[c])
                hi[j] = min(x[j] + limit, box[c + 2])
        for j in range(n):  # bound-pinned components pushed outward are held still
            pinned = (x[j] <= lo[j] and grad[j] > 0) or (x[j] >= hi[j] and grad[j] < 0)
            q[j] = 0.0 if pinned else grad[j]
        for back in range(stored):
            slot = (newest - back) % memory
            alpha = rhos[slot] * np.dot(steps[slot], q)
            alphas[slot] = alpha
            for j in range(n):
                q[j] -= alpha * changes[slot, j]
        if stored:
            q *= np.dot(steps[newest], changes[newest]) / np.dot(changes[newest], changes[newest])
        for fwd in range(stored):
            slot = (newest - stored + 1 + fwd) % memory
            beta = rhos[slot] * np.dot(changes[slot], q)
            weight = alphas[slot] - beta
            for j in range(n):
                q[j] += weight * steps[slot, j]
        slope = 0.0
        for j in range(n):
            pinned = (x[j] <= lo[j] and grad[j] > 0) or (x[j] >= hi[j] and grad[j] < 0)
            q[j] = 0.0 if pinned else -q[j]
            slope += q[j] * grad[j]
        if slope >= 0 or stored == 0:  # (re)start with a steepest step of about trust / 4
            biggest = 0.0
            for j in range(n):
                pinned = (x[j] <= lo[j] and grad[j] > 0) or (x[j] >= hi[j] and grad[j] < 0)
                q[j] = 0.0 if pinned else -grad[j]
                biggest = max(biggest, abs(q[j]))
            if biggest == 0.0:
                break
            q *= 0.25 * trust / biggest
            stored = 0
        t = 1.0
        accepted = False
        new_value = value
        for _ in range(halvings):
            for j in range(n):
                candidate[j] = min(max(x[j] + t * q[j], lo[j]), hi[j])
            trial[1:-1] = candidate.reshape(-1, 2)
            new_value = _path_value(trial, cells, nx, ny, par, full_grad)
            if new_value < value:
                accepted = True
                break
            t *= 0.5
        if not accepted:
            trial[1:-1] = x.reshape(-1, 2)
            break
        for i in range(k - 2):
            new_grad[2 * i] = full_grad[i + 1, 0]
            new_grad[2 * i + 1] = full_grad[i + 1, 1]
        for j in range(n):
            step_now[j] = candidate[j] - x[j]
            change_now[j] = new_grad[j] - grad[j]
        sy = np.dot(step_now, change_now)
        if sy > 1e-16:
            newest = (newest + 1) % memory
            steps[newest] = step_now
            changes[newest] = change_now
            rhos[newest] = 1.0 / sy
            stored = min(stored + 1, memory)
        stalled = stalled + 1 if value - new_value < 1e-9 * abs(value) else 0
        before = 0.0  # how far waypoint i moved (|dx| + |dy| >= the distance)
        for i in range(k - 2):
            moved = abs(step_now[2 * i]) + abs(step_now[2 * i + 1])
            lower[i] -= max(before, moved)
            before = moved
        lower[k - 2] -= before
        x[:] = candidate
        grad, new_grad = new_grad, grad
        value = new_value
        if stalled >= 3:
            break
    points[1:-1] = x.reshape(-1, 2)
    return value


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _polish(points, cells, nx, ny, par, edges, rings, ring_boxes, box, near,
            first_step, min_step, sweeps):
    """Pattern search, Gauss-Seidel order, over the waypoints within ``near`` m of an
    obstacle: each tries eight moves of its step with its neighbours fixed and takes the
    cheapest whose two segments are free (exact test), else halves its step. Returns
    whether anything moved."""
    k = points.shape[0]
    none = np.zeros(0)
    clear = np.empty(k - 1)
    for j in range(k - 1):
        clear[j] = segment_clearance(points[j, 0], points[j, 1], points[j + 1, 0],
                                     points[j + 1, 1], edges, rings, ring_boxes, near)
    step = np.zeros(k)
    for i in range(1, k - 1):
        if min(clear[i - 1], clear[i]) < near:
            step[i] = first_step
    # Only the segments of the waypoints that move are costed (and only theirs are read).
    cost = np.zeros(k - 1)
    for j in range(k - 1):
        if step[j] > 0.0 or step[j + 1] > 0.0:
            cost[j] = _segment_cost(cells, nx, ny, par, points[j, 0], points[j, 1],
                                    points[j + 1, 0], points[j + 1, 1], none)
    diagonal = np.sqrt(0.5)
    moved = False
    for _ in range(sweeps):
        active = False
        for i in range(1, k - 1):
            if step[i] < min_step:
                continue
            active = True
            best = (cost[i - 1] + cost[i]) * (1.0 - 1e-12)
            best_x = 0.0
            best_y = 0.0
            best_in = 0.0
            best_out = 0.0
            found = False
            for d in range(8):
                angle_x = (1.0, diagonal, 0.0, -diagonal, -1.0, -diagonal, 0.0, diagonal)[d]
                angle_y = (0.0, diagonal, 1.0, diagonal, 0.0, -diagonal, -1.0, -diagonal)[d]
                cx = points[i, 0] + step[i] * angle_x
                cy = points[i, 1] + step[i] * angle_y
                if not (box[0] <= cx <= box[2] and box[1] <= cy <= box[3]):
                    continue
                c_in = _segment_cost(cells, nx, ny, par, points[i - 1, 0],
                                     points[i - 1, 1], cx, cy, none)
                c_out = _segment_cost(cells, nx, ny, par, cx, cy,
                                      points[i + 1, 0], points[i + 1, 1], none)
                if c_in + c_out >= best:
                    continue
                # Only a cheaper move pays for the exact segment tests.
                if segment_clearance(points[i - 1, 0], points[i - 1, 1], cx, cy, edges, rings,
                                     ring_boxes, 2.0 * CLEARANCE_MARGIN) <= CLEARANCE_MARGIN:
                    continue
                if segment_clearance(cx, cy, points[i + 1, 0], points[i + 1, 1], edges, rings,
                                     ring_boxes, 2.0 * CLEARANCE_MARGIN) <= CLEARANCE_MARGIN:
                    continue
                best = c_in + c_out
                best_x, best_y, best_in, best_out = cx, cy, c_in, c_out
                found = True
            if found:
                points[i, 0] = best_x
                points[i, 1] = best_y
                cost[i - 1] = best_in
                cost[i] = best_out
                moved = True
            else:
                step[i] *= 0.5
        if not active:
            break
    return moved


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _refine_kernel(points, cells, nx, ny, par, edges, rings, ring_boxes, box,
                   trust, iterations, polish_iterations, rounds, sweeps, min_step, halvings):
    """Descend, then up to ``rounds`` times polish near obstacles and descend again, in
    place on ``points``; returns the final cost."""
    value = _descend(points, cells, nx, ny, par, edges, rings, ring_boxes, box,
                     trust, iterations, halvings)
    if edges.shape[0] == 0:
        return value
    for _ in range(rounds):
        # Polished: the waypoints whose boxes an obstacle may have shrunk (a box is below
        # ``trust`` only where a segment's clearance is below trust * sqrt(2) / 0.99), with
        # a margin; the others were free to move as far as the descent wanted.
        if not _polish(points, cells, nx, ny, par, edges, rings, ring_boxes, box,
                       2.0 * trust, 0.5 * trust, min_step, sweeps):
            break
        value = _descend(points, cells, nx, ny, par, edges, rings, ring_boxes,
                         box, trust, polish_iterations, halvings)
    return value


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _shortcut(points, edges, rings, ring_boxes):
    """The waypoints kept by greedy string pulling: from each kept waypoint, jump to the
    farthest later one whose straight segment is free. Never longer than ``points``."""
    k = points.shape[0]
    keep = np.zeros(k, dtype=np.bool_)
    keep[0] = True
    i = 0
    while i < k - 1:
        j = k - 1
        while j > i + 1 and segment_clearance(points[i, 0], points[i, 1], points[j, 0],
                                              points[j, 1], edges, rings, ring_boxes,
                                              2.0 * CLEARANCE_MARGIN) <= CLEARANCE_MARGIN:
            j -= 1
        keep[j] = True
        i = j
    return points[keep].copy()
