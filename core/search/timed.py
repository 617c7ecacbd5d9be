"""Time-dependent search and path evaluation over a roadmap of a :class:`TimeDependentField`.

The roadmap depends only on geometry, so one roadmap serves every instant; what changes with
time is the cost of an arc. Two arc rules (:data:`core.plan.timed.ARC_RULES`):

- ``passage`` (the default): when the search leaves a vertex at time t, each arc out of it is
  integrated with the field at the robot's own time along it (half-cell pieces, the speed at
  a piece's start predicting the time of its midpoint), exactly the arithmetic of
  :func:`evaluate_path_at`, so a roadmap path's search figures are its reported totals.
- ``interpolated``: every arc integrated once per slice (K x arcs, the static vectorised
  integrals, cached) and an arc entered at t costs the slices' integrals interpolated at t.
  Cheaper per search, but biased where slices differ strongly (the cost is convex in the
  field): measured against a fine reference (bench/time_bench.py) 75 % off summed over arcs
  on the swapping lanes demo, 3 % on a slowly changing field, where the passage rule is
  within 0.002 %.

The search is Dijkstra on the search weight (objective + tie * length for social plans)
with one label per vertex carrying its arrival time, each arc costed for the time the robot
enters it. With costs that change in time one label per vertex is exact when the field is
constant in time and an approximation otherwise (waiting is not modelled: the robot always
moves at the optimal speed), so the planner also takes the plan on the snapshot at
departure, re-scored under the time-dependent field, when that is lower.

Reported totals are :func:`evaluate_path_at`'s: the integral along the path with the field at
the robot's own time at every sample, so a plan's totals are the integral along its profile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from core.cost.model import (
    CostModel,
    SegmentCosts,
    field_values,
    integrate_segments,
    model_arguments,
    per_metre_along,
    piece_counts,
    speed_and_base,
)
from core.cost.objective import Objective, Weighting
from core.cost.trajectory import Profile, Totals
from core.errors import NoPathError
from core.field.timed import TimeDependentField
from core.roadmap.prm import ArcCosts, Roadmap, integrate_arcs
from core.search.dijkstra import _decrease, _heapify, _pop, _queue
from core.search.trees import PointLink, ShortestPathTree, TreeDirection, link_point

__all__ = ["SliceArcCosts", "TimeLink", "TimeTree", "evaluate_path_at", "grow_time_tree",
           "slice_arc_costs", "time_link"]

#: Rows _sample_path_td fills: x, y, speed, rate at each sample, and the arc length, time
#: and invasiveness that accrue just before it.
_COLUMNS = 7


@dataclass(frozen=True, eq=False)
class SliceArcCosts:
    """Arc integrals of one cost model on one roadmap for every slice of a field: objective,
    invasiveness and duration (K, 2E), and the tie scale (mean objective per metre over the
    slices, :mod:`core.cost.objective`)."""

    roadmap: Roadmap
    model: CostModel
    objective: np.ndarray
    invasiveness: np.ndarray
    duration: np.ndarray
    objective_per_metre: float
    seconds: float

    @property
    def nbytes(self) -> int:
        arrays = {id(a): a for a in (self.objective, self.invasiveness, self.duration)}
        return int(sum(a.nbytes for a in arrays.values()))

    def weighting(self, objective: Objective) -> Weighting:
        from core.cost.objective import weighting
        return weighting(objective, self.objective_per_metre)


def slice_arc_costs(roadmap: Roadmap, field: TimeDependentField, model: CostModel,
                    workers: int = 2, cancellation=None) -> SliceArcCosts:
    """Integrate every arc once per slice (:func:`core.roadmap.prm.integrate_arcs`)."""
    per: list[ArcCosts] = [integrate_arcs(roadmap, s, model, workers, cancellation)
                           for s in field.slices]
    objective = np.stack([a.objective for a in per])
    invasiveness = objective if model.time_weight == 0 else np.stack(
        [a.invasiveness for a in per])
    duration = np.stack([a.duration for a in per])
    for array in (objective, invasiveness, duration):
        array.setflags(write=False)
    per_metre = float(np.mean([a.objective_per_metre for a in per]))
    return SliceArcCosts(roadmap, model, objective, invasiveness, duration, per_metre,
                         float(sum(a.seconds for a in per)))


@dataclass(frozen=True, eq=False)
class TimeLink:
    """A query point joined to roadmap vertices, with the link segments integrated on every
    slice: ``costs`` (K, 6, k) rows as :class:`SegmentCosts` (length, duration, invasiveness
    forward, backward, objective forward, backward); ``link`` the geometry (slice 0's
    costs)."""

    link: PointLink
    costs: np.ndarray

    @property
    def point(self) -> np.ndarray:
        return self.link.point

    @property
    def vertices(self) -> np.ndarray:
        return self.link.vertices

    @property
    def nbytes(self) -> int:
        return int(self.link.nbytes + self.costs.nbytes)

    def at(self, field: TimeDependentField, t: np.ndarray | float) -> SegmentCosts:
        """The link segments' figures entered at time(s) ``t`` (scalar, or (k,) one a
        vertex), by the arc rule."""
        k0, k1, w = bracket_many(field.times, field.period or 0.0,
                                 np.broadcast_to(np.asarray(t, dtype=np.float64),
                                                 (len(self.vertices),)))
        cols = np.arange(len(self.vertices))
        low = self.costs[k0, :, cols].T
        values = low + w * (self.costs[k1, :, cols].T - low)  # exact where slices agree
        return SegmentCosts(*values)


def time_link(roadmap: Roadmap, field: TimeDependentField, model: CostModel,
              point: np.ndarray, parameter: str) -> TimeLink:
    """Join a point to the roadmap (:func:`core.search.trees.link_point`, raising as it does) and
    integrate its link segments on every slice."""
    link = link_point(roadmap, field.slices[0], model, point, parameter)
    ends = np.take(roadmap.vertices, link.vertices, axis=0)
    starts = np.broadcast_to(link.point, ends.shape)
    stack = [np.stack(link.costs)]
    for piece in field.slices[1:]:
        stack.append(np.stack(integrate_segments(piece, starts, ends, model)))
    costs = np.stack(stack)
    costs.setflags(write=False)
    return TimeLink(link, costs)


@dataclass(frozen=True, eq=False)
class TimeTree(ShortestPathTree):
    """A forward tree of a time-dependent search departing its root at ``depart`` (s, field
    clock); ``arrival`` (n + 1,) the time each vertex is reached (inf where unreachable).
    Criteria are those of the arc rule at the robot's entry times."""

    depart: float = 0.0
    arrival: np.ndarray | None = None
    time_root: TimeLink | None = None

    @property
    def nbytes(self) -> int:
        return int(super().nbytes + self.arrival.nbytes)


def grow_time_tree(arcs: SliceArcCosts, field: TimeDependentField, root: TimeLink,
                   weighting: Weighting, depart: float) -> TimeTree:
    """Time-dependent Dijkstra from ``root`` departing at ``depart`` by the interpolated
    rule."""
    rm = arcs.roadmap
    links = root.at(field, depart)
    values = np.stack([links.objective_forward, links.invasiveness_forward, links.duration,
                       links.length])
    seeds = weighting.combine(links.objective_forward, links.length)
    best, table, parent, arc, arrival = _search_td(
        rm.vertex_count, rm.indptr, rm.arc_target, rm.arc_length, arcs.objective,
        arcs.invasiveness, arcs.duration, field.times, float(field.period or 0.0),
        weighting.objective is Objective.SOCIAL, float(weighting.tie), float(depart),
        np.ascontiguousarray(root.vertices, dtype=np.int64),
        np.ascontiguousarray(seeds, dtype=np.float64), np.ascontiguousarray(values))
    for array in (best, table, parent, arc, arrival):
        array.setflags(write=False)
    return TimeTree(rm, weighting, TreeDirection.FROM_ROOT, root.link, best, parent, arc, table,
                    float(depart), arrival, root)


def read_time_route(tree: TimeTree, field: TimeDependentField, goal: TimeLink,
                    weighting: Weighting) -> tuple[np.ndarray, Totals, float]:
    """Waypoints of the best path from the tree's root through the tree to ``goal``, its
    arc-rule totals and search weight (inf if none)."""
    arrival = tree.arrival[goal.vertices]
    finite = np.isfinite(arrival)
    c = goal.at(field, np.where(finite, arrival, tree.depart))
    weights = weighting.combine(c.objective_backward, c.length) + tree.weight[goal.vertices]
    best = int(np.argmin(weights))
    weight = float(weights[best])
    if not np.isfinite(weight):
        return np.empty((0, 2)), Totals(math.inf, math.inf, math.inf, math.inf), math.inf
    vertex = int(goal.vertices[best])
    totals = Totals(
        invasiveness=float(tree.invasiveness[vertex] + c.invasiveness_backward[best]),
        objective=float(tree.objective_value[vertex] + c.objective_backward[best]),
        length=float(tree.length[vertex] + c.length[best]),
        duration=float(tree.duration[vertex] + c.duration[best]))
    return tree.route_points(vertex, tree.root.point, goal.point), totals, weight


def no_path(start: np.ndarray, goal: np.ndarray) -> NoPathError:
    return NoPathError(
        f"no path from start ({start[0]:g}, {start[1]:g}) to goal ({goal[0]:g}, {goal[1]:g}): "
        "they lie in parts of free space the roadmap does not connect (walled off from each "
        "other, or joined only by a passage too narrow for the samples; try more samples or "
        "a smaller clearance)", parameter="goal", start=start.tolist(), goal=goal.tolist())


def bracket_many(times: np.ndarray, period: float, t: np.ndarray):
    """Vectorised :meth:`TimeDependentField.bracket`: (k0, k1, w) arrays for instants t."""
    t = np.asarray(t, dtype=np.float64)
    count = len(times)
    k0 = np.zeros(t.shape, dtype=np.int64)
    k1 = np.zeros(t.shape, dtype=np.int64)
    w = np.zeros(t.shape)
    if period > 0:
        t = times[0] + np.mod(t - times[0], period)
        wrap = t > times[-1]
        gap = times[0] + period - times[-1]
        k0[wrap], k1[wrap] = count - 1, 0
        w[wrap] = np.clip((t[wrap] - times[-1]) / gap, 0.0, 1.0)
    else:
        wrap = np.zeros(t.shape, dtype=bool)
    late = ~wrap & (t >= times[-1])
    k0[late] = k1[late] = count - 1
    inside = ~wrap & ~late & (t > times[0])
    right = np.searchsorted(times, t[inside], side="right")
    k0[inside], k1[inside] = right - 1, right
    w[inside] = (t[inside] - times[right - 1]) / (times[right] - times[right - 1])
    return k0, k1, w


@njit(nogil=True, cache=True, inline="always")
def _bracket(times, period, t):  # pragma: no cover - compiled
    count = times.shape[0]
    if period > 0:
        t = times[0] + (t - times[0]) % period
        if t > times[count - 1]:
            gap = times[0] + period - times[count - 1]
            w = (t - times[count - 1]) / gap
            return count - 1, 0, min(max(w, 0.0), 1.0)
    if t <= times[0]:
        return 0, 0, 0.0
    if t >= times[count - 1]:
        return count - 1, count - 1, 0.0
    lo = 0
    hi = count - 1
    while hi - lo > 1:  # times[lo] < t < times[hi]... kept: times[lo] <= t < times[hi]
        mid = (lo + hi) >> 1
        if times[mid] <= t:
            lo = mid
        else:
            hi = mid
    return lo, hi, (t - times[lo]) / (times[hi] - times[lo])


@njit(nogil=True, cache=True)
def _search_td(n, indptr, target, length, objective, invasiveness, duration, times, period,
               social, tie, depart, root_vertices, root_weights,
               root_values):  # pragma: no cover - compiled
    s = _start_search(n, depart, root_vertices, root_weights, root_values)
    best, arrival, settled = s[0], s[1], s[6]
    count = s[9]
    while count > 0:
        u, count = _settle_next(n, s, count)
        base = best[u]
        now = arrival[u]
        k0, k1, wt = _bracket(times, period, now)
        for e in range(indptr[u], indptr[u + 1]):
            v = target[e]
            if settled[v]:
                continue
            # a + w (b - a): exactly a where the slices agree (a field constant in time
            # plans exactly as the static one).
            obj = objective[k0, e] + wt * (objective[k1, e] - objective[k0, e])
            if social:
                candidate = base + obj + tie * length[e]
            else:
                candidate = base + length[e] + tie * obj
            if candidate < best[v]:
                dur = duration[k0, e] + wt * (duration[k1, e] - duration[k0, e])
                inv = invasiveness[k0, e] + wt * (invasiveness[k1, e] - invasiveness[k0, e])
                count = _relax(s, count, u, v, e, candidate, now, obj, inv, dur, length[e])
    return _finish(s)


@njit(nogil=True, cache=True)
def _start_search(n, depart, root_vertices, root_weights, root_values):  # pragma: no cover
    """A forward search's state seeded with the root's links (vertex n is the root): best
    weight, arrival time, figures table (4 columns), tentative parent-arc figures, parent,
    arc (-1 - j for the root's link j), settled, heap, heap positions, heap size."""
    size = n + 1
    best = np.full(size, np.inf)
    arrival = np.full(size, np.inf)
    table = np.zeros((size, 4))
    pending = np.zeros((size, 4))  # the tentative parent arc's figures
    parent = np.full(size, -1, dtype=np.int64)
    arc = np.full(size, -1, dtype=np.int64)
    settled = np.zeros(size, dtype=np.bool_)
    heap = np.empty(size, dtype=np.int64)
    where = np.full(size, -1, dtype=np.int64)
    count = 0
    best[n] = 0.0
    arrival[n] = depart
    settled[n] = True
    for j in range(len(root_vertices)):
        v = root_vertices[j]
        w = root_weights[j]
        if w < best[v]:
            best[v] = w
            parent[v] = n
            arc[v] = -1 - j
            arrival[v] = depart + root_values[2, j]
            for r in range(4):
                pending[v, r] = root_values[r, j]
            count = _queue(heap, where, v, count)
    _heapify(heap, where, best, count)
    return best, arrival, table, pending, parent, arc, settled, heap, where, count


@njit(nogil=True, cache=True, inline="always")
def _settle_next(n, s, count):  # pragma: no cover - compiled
    """Pop the least vertex off the heap, settle it and lay out its figures; (it, heap size)."""
    best, table, pending, parent, settled, heap, where = s[0], s[2], s[3], s[4], s[6], s[7], s[8]
    u, count = _pop(heap, where, best, count)
    settled[u] = True
    p = parent[u]
    for r in range(4):
        table[u, r] = pending[u, r] + (0.0 if p == n else table[p, r])
    return u, count


@njit(nogil=True, cache=True, inline="always")
def _relax(s, count, u, v, e, candidate, now, obj, inv, dur, length):  # pragma: no cover
    """Arc e (u -> v) improves v to ``candidate``: record it and queue v; the heap size."""
    best, arrival, pending, parent, arc, heap, where = s[0], s[1], s[3], s[4], s[5], s[7], s[8]
    best[v] = candidate
    parent[v] = u
    arc[v] = e
    arrival[v] = now + dur
    pending[v, 0] = obj
    pending[v, 1] = inv
    pending[v, 2] = dur
    pending[v, 3] = length
    return _decrease(heap, where, best, v, count)


@njit(nogil=True, cache=True)
def _finish(s):  # pragma: no cover - compiled
    """(best, table, parent, arc, arrival); vertices never reached inf throughout."""
    best, arrival, table, parent, arc, settled = s[0], s[1], s[2], s[4], s[5], s[6]
    for v in range(len(best)):
        if not settled[v]:
            arrival[v] = np.inf
            for r in range(4):
                table[v, r] = np.inf
    return best, table, parent, arc, arrival

# -- evaluation along a path with the field at the robot's own times ------------------------
def evaluate_path_at(field: TimeDependentField, path: np.ndarray, model: CostModel,
                     depart: float, step: float | None = None) -> tuple[Profile, Totals]:
    """Profile and totals of following ``path`` (K, 2) m departing at ``depart`` (s, field
    clock), at the optimal speed of the field at the robot's own time at every point.

    Pieces as :func:`core.cost.trajectory.evaluate_path` (half a grid cell, or ``step`` m); a
    sample is evaluated at the time the robot reaches it, a piece's midpoint at that time plus
    half the piece at the speed of its start (a predictor step). The profile's ``t`` is
    relative to the departure; the totals are its last cumulative values.
    """
    path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    a, b = path[:-1], path[1:]
    delta = b - a
    length = np.hypot(delta[:, 0], delta[:, 1])
    keep = length > 0
    a, delta, length = a[keep], delta[keep], length[keep]
    if len(a) == 0:
        zero = np.zeros(1)
        return (Profile(zero, zero, path[:1, 0].copy(), path[:1, 1].copy(), zero, zero, zero),
                Totals(0.0, 0.0, 0.0, 0.0))
    first = field.slices[0]
    pieces = piece_counts(first, delta, step)
    columns = np.empty((_COLUMNS, int(pieces.sum() + len(pieces))))
    ny, nx = first.shape
    dx, dy = first.spacing
    xmin, ymin, _, _ = first.bounds
    _sample_path_td(field.stacked_cells, field.times, float(field.period or 0.0), nx, ny,
                    float(xmin), float(ymin), float(dx), float(dy), np.ascontiguousarray(a),
                    np.ascontiguousarray(delta), length, pieces, *model_arguments(model),
                    float(depart), columns)
    x, y, speed, rate, step_s, step_time, step_inv = columns
    s = np.cumsum(step_s)
    t = np.cumsum(step_time)
    cumulative = np.cumsum(step_inv)
    duration = float(t[-1])
    invasiveness = float(cumulative[-1])
    return (Profile(s, t, x, y, speed, rate, cumulative),
            Totals(invasiveness, invasiveness + model.time_weight * duration,
                   float(length.sum()), duration))


@njit(nogil=True, cache=True, inline="always")
def _values_at(cells, times, period, nx, ny, gx, gy, t):  # pragma: no cover - compiled
    k0, k1, w = _bracket(times, period, t)
    r0, x0, y0, s0 = field_values(cells[k0], nx, ny, gx, gy)
    if w == 0.0:
        return r0, x0, y0, s0
    r1, x1, y1, s1 = field_values(cells[k1], nx, ny, gx, gy)
    return r0 + w * (r1 - r0), x0 + w * (x1 - x0), y0 + w * (y1 - y0), s0 + w * (s1 - s0)


@njit(nogil=True, cache=True, inline="always")
def _speed_and_rate(cells, times, period, nx, ny, xmin, ymin, dx, dy, x, y, t, ux, uy,
                    min_speed, speed_cap, time_weight):  # pragma: no cover - compiled
    """Optimal speed (m/s) and invasiveness rate (per second) moving along the unit vector
    (ux, uy) at point (x, y) m and time t s: the one arithmetic of the path samples and of
    the passage integral, so that the two agree to the last bit."""
    rho, mu_x, mu_y, s2 = _values_at(cells, times, period, nx, ny, (x - xmin) / dx,
                                     (y - ymin) / dy, t)
    rho = max(rho, 0.0)
    s2 = max(s2, 0.0)
    speed, base = speed_and_base(rho, mu_x, mu_y, s2, min_speed, speed_cap, time_weight)
    return speed, max(speed * per_metre_along(base, rho, mu_x, mu_y, ux, uy), 0.0)


@njit(nogil=True, cache=True)
def _sample_path_td(cells, times, period, nx, ny, xmin, ymin, dx, dy, a, delta, length, pieces,
                    min_speed, speed_cap, time_weight, depart, out):  # pragma: no cover
    i = 0
    clock = depart
    last_speed = 1.0
    for k in range(a.shape[0]):
        m = pieces[k]
        ux = delta[k, 0] / length[k]
        uy = delta[k, 1] / length[k]
        ds = length[k] / m
        for p in range(2 * m + 1):
            f = p / (2.0 * m)
            x = a[k, 0] + f * delta[k, 0]
            y = a[k, 1] + f * delta[k, 1]
            when = clock + 0.5 * ds / last_speed if p % 2 == 1 else clock
            speed, rate = _speed_and_rate(cells, times, period, nx, ny, xmin, ymin, dx, dy, x,
                                          y, when, ux, uy, min_speed, speed_cap, time_weight)
            if p % 2 == 1:
                out[4, i + 1] = ds
                out[5, i + 1] = ds / speed
                out[6, i + 1] = ds / speed * rate
                clock += ds / speed
                continue
            last_speed = speed
            if p > 0:
                i += 1
            out[0, i] = x
            out[1, i] = y
            out[2, i] = speed
            out[3, i] = rate
            if p == 0:
                out[4, i] = 0.0
                out[5, i] = 0.0
                out[6, i] = 0.0
        i += 1


# -- the passage rule: arcs integrated with the field at the robot's own time ---------------
@njit(nogil=True, cache=True)
def _passage_integral(cells, times, period, nx, ny, xmin, ymin, dx, dy, ax, ay, bx, by,
                      min_speed, speed_cap, time_weight, clock):  # pragma: no cover
    """(length, duration, invasiveness) of the segment a -> b entered at ``clock``, with the
    arithmetic of :func:`_sample_path_td` (same pieces, same predictor), so a path's arcs
    sum to what :func:`evaluate_path_at` reports for it."""
    delta_x = bx - ax
    delta_y = by - ay
    length = math.hypot(delta_x, delta_y)
    if length == 0.0:
        return 0.0, 0.0, 0.0
    m = max(int(math.ceil(math.hypot(delta_x / (0.5 * dx), delta_y / (0.5 * dy)))), 1)
    ux = delta_x / length
    uy = delta_y / length
    ds = length / m
    now = clock
    invasiveness = 0.0
    for p in range(m):
        f = (2 * p) / (2.0 * m)
        x = ax + f * delta_x
        y = ay + f * delta_y
        start_speed, _ = _speed_and_rate(cells, times, period, nx, ny, xmin, ymin, dx, dy, x,
                                         y, now, ux, uy, min_speed, speed_cap, time_weight)
        f = (2 * p + 1) / (2.0 * m)
        x = ax + f * delta_x
        y = ay + f * delta_y
        speed, rate = _speed_and_rate(cells, times, period, nx, ny, xmin, ymin, dx, dy, x, y,
                                      now + 0.5 * ds / start_speed, ux, uy, min_speed,
                                      speed_cap, time_weight)
        invasiveness += ds / speed * rate
        now += ds / speed
    return length, now - clock, invasiveness


@njit(nogil=True, cache=True)
def _passage_segments(cells, times, period, nx, ny, xmin, ymin, dx, dy, a, b, clock,
                      min_speed, speed_cap, time_weight, out):  # pragma: no cover
    for k in range(a.shape[0]):
        length, duration, inv = _passage_integral(
            cells, times, period, nx, ny, xmin, ymin, dx, dy, a[k, 0], a[k, 1], b[k, 0],
            b[k, 1], min_speed, speed_cap, time_weight, clock[k])
        out[0, k] = inv + time_weight * duration
        out[1, k] = inv
        out[2, k] = duration
        out[3, k] = length


def _grid(field: TimeDependentField) -> tuple:
    first = field.slices[0]
    ny, nx = first.shape
    dx, dy = first.spacing
    xmin, ymin, _, _ = first.bounds
    return (field.stacked_cells, field.times, float(field.period or 0.0), nx, ny, float(xmin),
            float(ymin), float(dx), float(dy))


def passage_segments(field: TimeDependentField, a: np.ndarray, b: np.ndarray,
                     model: CostModel, clock: np.ndarray | float) -> np.ndarray:
    """(4, E) objective, invasiveness, duration (s), length (m) of segments a -> b (E, 2)
    entered at ``clock`` (s, scalar or (E,)), by the passage rule."""
    a = np.ascontiguousarray(a, dtype=np.float64).reshape(-1, 2)
    b = np.ascontiguousarray(np.broadcast_to(b, a.shape), dtype=np.float64)
    clock = np.ascontiguousarray(np.broadcast_to(np.asarray(clock, dtype=np.float64),
                                                 (len(a),)))
    out = np.empty((4, len(a)))
    _passage_segments(*_grid(field), a, b, clock, *model_arguments(model), out)
    return out


def grow_passage_tree(roadmap: Roadmap, field: TimeDependentField, model: CostModel,
                      root: PointLink, weighting: Weighting, depart: float) -> TimeTree:
    """Time-dependent Dijkstra from ``root`` departing at ``depart`` in which every arc is
    integrated, when the search first leaves its source, with the field at the robot's own
    time along it (the rule of the reported totals)."""
    ends = np.take(roadmap.vertices, root.vertices, axis=0)
    values = passage_segments(field, np.broadcast_to(root.point, ends.shape), ends, model,
                              depart)
    seeds = weighting.combine(values[0], values[3])
    best, table, parent, arc, arrival = _search_passage(
        roadmap.vertex_count, roadmap.indptr, roadmap.arc_target, roadmap.vertices,
        *_grid(field), *model_arguments(model), weighting.objective is Objective.SOCIAL,
        float(weighting.tie), float(depart), np.ascontiguousarray(root.vertices, dtype=np.int64),
        np.ascontiguousarray(seeds, dtype=np.float64), np.ascontiguousarray(values))
    for array in (best, table, parent, arc, arrival):
        array.setflags(write=False)
    return TimeTree(roadmap, weighting, TreeDirection.FROM_ROOT, root, best, parent, arc, table,
                    float(depart), arrival, None)


def read_passage_route(tree: TimeTree, field: TimeDependentField, model: CostModel,
                       goal: PointLink, weighting: Weighting
                       ) -> tuple[np.ndarray, Totals, float]:
    """:func:`read_time_route` by the passage rule: each goal link integrated from the time
    the tree reaches its vertex."""
    arrival = tree.arrival[goal.vertices]
    finite = np.isfinite(arrival)
    weights = np.full(len(goal.vertices), np.inf)
    c = np.full((4, len(goal.vertices)), np.inf)
    if finite.any():
        ends = np.take(tree.roadmap.vertices, goal.vertices[finite], axis=0)
        c[:, finite] = passage_segments(field, ends, goal.point, model, arrival[finite])
        weights[finite] = (weighting.combine(c[0, finite], c[3, finite])
                           + tree.weight[goal.vertices[finite]])
    best = int(np.argmin(weights))
    weight = float(weights[best])
    if not np.isfinite(weight):
        return np.empty((0, 2)), Totals(math.inf, math.inf, math.inf, math.inf), math.inf
    vertex = int(goal.vertices[best])
    totals = Totals(invasiveness=float(tree.invasiveness[vertex] + c[1, best]),
                    objective=float(tree.objective_value[vertex] + c[0, best]),
                    length=float(tree.length[vertex] + c[3, best]),
                    duration=float(tree.duration[vertex] + c[2, best]))
    return tree.route_points(vertex, tree.root.point, goal.point), totals, weight


@njit(nogil=True, cache=True)
def _search_passage(n, indptr, target, vertices, cells, times, period, nx, ny, xmin, ymin, dx,
                    dy, min_speed, speed_cap, time_weight, social, tie, depart, root_vertices,
                    root_weights, root_values):  # pragma: no cover - compiled
    s = _start_search(n, depart, root_vertices, root_weights, root_values)
    best, arrival, settled = s[0], s[1], s[6]
    count = s[9]
    while count > 0:
        u, count = _settle_next(n, s, count)
        base = best[u]
        now = arrival[u]
        for e in range(indptr[u], indptr[u + 1]):
            v = target[e]
            if settled[v]:
                continue
            length, dur, inv = _passage_integral(
                cells, times, period, nx, ny, xmin, ymin, dx, dy, vertices[u, 0],
                vertices[u, 1], vertices[v, 0], vertices[v, 1], min_speed, speed_cap,
                time_weight, now)
            obj = inv + time_weight * dur
            if social:
                candidate = base + obj + tie * length
            else:
                candidate = base + length + tie * obj
            if candidate < best[v]:
                count = _relax(s, count, u, v, e, candidate, now, obj, inv, dur, length)
    return _finish(s)
