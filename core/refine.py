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
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import shapely


from core.cost import CostModel, default_step, integrate_segments
from core.field import CrowdField
from core.obstacles import FreeSpace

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
    length (m), the planner's tie-break (:mod:`core.objective`)."""
    def cost(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        c = integrate_segments(field, a, b, model)
        return c.objective_forward + tie * c.length
    return cost


def length_cost(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Segment cost a -> b: Euclidean length (m)."""
    return np.hypot(*(b - a).T)


def subdivide(path: np.ndarray, max_segment: float) -> np.ndarray:
    """Insert evenly spaced waypoints so that no segment is longer than ``max_segment`` m."""
    path = np.asarray(path, dtype=np.float64)
    delta = np.diff(path, axis=0)
    pieces = np.maximum(np.ceil(np.hypot(*delta.T) / max_segment), 1).astype(np.int64)
    segment = np.repeat(np.arange(len(delta)), pieces)
    first = np.cumsum(pieces) - pieces
    fraction = (np.arange(int(pieces.sum())) - first[segment]) / pieces[segment]
    points = path[:-1][segment] + fraction[:, None] * delta[segment]
    return np.vstack([points, path[-1:]])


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
        lines = shapely.linestrings(np.stack([points[:-1], points[1:]], axis=1))
        clearance = shapely.distance(free.blocked, lines)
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
