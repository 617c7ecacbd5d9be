"""Shortest-path trees over a roadmap, rooted at a query point, and path extraction.

A start or goal is joined to the roadmap through the reserved query vertex n: it links to
every roadmap vertex within the PRM* radius that it can see (or to the nearest visible ones).
A tree *from* a start is Dijkstra over the directed arc graph from that vertex (cost-to-come);
a tree *to* a goal is Dijkstra over the transposed graph (cost-to-go). With a cached tree, a
query from any other point costs one link and a vectorised minimum, not a new Dijkstra.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple, Sequence

import numpy as np
from numba import njit

from core.compute.cancel import Cancellation
from core.cost.model import CostModel, SegmentCosts, integrate_segments
from core.cost.objective import Objective, Weighting
from core.errors import NoConnectionError, NoPathError
from core.field.crowd import CrowdField
from core.roadmap.prm import ArcCosts, Roadmap
from core.search.dijkstra import search_tree

__all__ = ["FALLBACK_NEIGHBOURS", "Objective", "PointLink", "ShortestPathTree",
           "TreeDirection", "grow_tree", "grow_trees", "link_point"]

#: Most vertices tried when no vertex within the radius is visible from a query point.
FALLBACK_NEIGHBOURS = 256


class TreeDirection(str, Enum):
    """``from_root``: cost-to-come from a start; ``to_root``: cost-to-go to a goal."""

    FROM_ROOT = "from_root"
    TO_ROOT = "to_root"


@dataclass(frozen=True, eq=False)
class PointLink:
    """A query point joined to roadmap vertices by collision-free segments.

    ``vertices`` is sorted; ``costs`` holds the integrals of point -> vertex segments
    (forward) and vertex -> point (backward), each (k,), for the link's cost model.
    """

    point: np.ndarray
    vertices: np.ndarray
    costs: SegmentCosts

    def weights(self, weighting: Weighting, leaving: bool) -> np.ndarray:
        """Search weights of the link's arcs: point -> vertices if ``leaving``, else
        vertices -> point."""
        c = self.costs
        return weighting.combine(c.objective_forward if leaving else c.objective_backward,
                                 c.length)

    @property
    def nbytes(self) -> int:
        """Bytes held by the link's arrays (what a cache of links counts)."""
        return int(self.point.nbytes + self.vertices.nbytes
                   + sum(a.nbytes for a in self.costs))


def link_point(
    roadmap: Roadmap, field: CrowdField, model: CostModel, point: np.ndarray, parameter: str
) -> PointLink:
    """Join a free point to the roadmap vertices it sees within r_n (else the nearest visible).

    Raises OutOfBoundsError / BlockedPointError naming ``parameter`` for a bad point, and
    NoConnectionError when no vertex is visible.
    """
    p = roadmap.free.check_point(point, parameter)
    clear_p = roadmap.free.point_clearance(p)
    candidates = roadmap.cells.within(p, roadmap.radius)
    visible = _visible(roadmap, p, clear_p, candidates)
    wanted = max(roadmap.neighbours, 8)
    while len(visible) == 0 and wanted <= min(FALLBACK_NEIGHBOURS, roadmap.vertex_count) * 2:
        k = min(wanted, roadmap.vertex_count)
        _, nearest = roadmap.kdtree.query(p, k=k)
        visible = _visible(roadmap, p, clear_p, np.sort(np.atleast_1d(nearest)))
        if k == roadmap.vertex_count:
            break
        wanted *= 4
    if len(visible) == 0:
        raise no_connection(p, parameter)
    ends = np.take(roadmap.vertices, visible, axis=0)
    costs = integrate_segments(field, np.broadcast_to(p, ends.shape), ends, model)
    return PointLink(p, visible, costs)


def no_connection(point: np.ndarray, parameter: str) -> NoConnectionError:
    """The error of a point (2,) m, named ``parameter``, that sees no roadmap vertex."""
    p = point
    return NoConnectionError(
        f"{parameter} ({p[0]:g}, {p[1]:g}) cannot see any roadmap vertex: it is walled in, "
        "or the roadmap is too sparse there; move it or use more samples",
        parameter=parameter, point=p.tolist())


def _visible(roadmap: Roadmap, p: np.ndarray, clear_p: float, candidates: np.ndarray):
    """The candidate vertices (sorted indices) whose segment from ``p`` is free."""
    if len(candidates) == 0:
        return candidates
    ok = roadmap.free.star_free(p, clear_p, roadmap.vertices, candidates,
                                roadmap.vertex_clearance)
    return candidates[ok]


@dataclass(frozen=True, eq=False)
class ShortestPathTree:
    """Dijkstra tree rooted at a query point over a roadmap's arcs.

    ``weight`` (n + 1,): the search weight (:mod:`core.cost.objective`) from the root
    (``from_root``, cost-to-come) or to it (``to_root``, cost-to-go), inf where unreachable;
    index n is the root itself (0). ``parent`` (n + 1,): next vertex toward the root (n for
    vertices linked to the root directly, -1 for the root and unreachable ones). ``arc``
    (n + 1,): the CSR position of the arc between a vertex and its parent, or -1 - link index
    where the parent is the root. ``criteria`` (n + 1, 4): the objective (invasiveness +
    lambda * duration), invasiveness, duration (s) and length (m) accumulated along the tree,
    one row per vertex so that a matrix reads all four at a vertex in one gather; the
    properties of the same names are its columns.
    """

    roadmap: Roadmap
    weighting: Weighting
    direction: TreeDirection
    root: PointLink
    weight: np.ndarray
    parent: np.ndarray
    arc: np.ndarray
    criteria: np.ndarray

    @property
    def objective_value(self) -> np.ndarray:
        return self.criteria[:, 0]

    @property
    def invasiveness(self) -> np.ndarray:
        return self.criteria[:, 1]

    @property
    def duration(self) -> np.ndarray:
        return self.criteria[:, 2]

    @property
    def length(self) -> np.ndarray:
        return self.criteria[:, 3]

    @property
    def objective(self) -> Objective:
        return self.weighting.objective

    @property
    def cost(self) -> np.ndarray:
        """The objective's own criterion to or from the root: the objective integral in a
        social tree, the length (m) in a naive one; inf where unreachable."""
        return self.weighting.primary(self.objective_value, self.length)

    @property
    def nbytes(self) -> int:
        return int(self.weight.nbytes + self.criteria.nbytes + self.parent.nbytes
                   + self.arc.nbytes)

    @property
    def reached(self) -> int:
        """Roadmap vertices the tree reaches (the root not counted)."""
        return int(np.isfinite(self.weight[:self.roadmap.vertex_count]).sum())

    def nearest(self, max_vertices: int | None = None,
                max_length: float | None = None) -> np.ndarray:
        """Sorted roadmap vertices of the part of the tree nearest its root: the reached
        vertices whose tree path is at most ``max_length`` metres long, of those the
        ``max_vertices`` of least search weight (ties by index), and every ancestor of a
        kept vertex, so that what is kept is a tree (search weights grow along every arc of
        positive length, so ancestors are normally kept already)."""
        n = self.roadmap.vertex_count
        keep = np.isfinite(self.weight[:n])
        if max_length is not None:
            keep &= self.length[:n] <= max_length
        kept = np.flatnonzero(keep)
        if max_vertices is not None and len(kept) > max_vertices:
            order = np.lexsort((kept, self.weight[kept]))
            kept = kept[order[:max_vertices]]
        mask = np.zeros(n, dtype=bool)
        mask[kept] = True
        frontier = kept
        while len(frontier):
            up = self.parent[frontier]
            up = np.unique(up[(up >= 0) & (up < n)])
            frontier = up[~mask[up]]
            mask[frontier] = True
        return np.flatnonzero(mask)

    def best_link(self, link: PointLink, weighting: Weighting) -> tuple[int, float]:
        """The index in ``link`` of the vertex through which the link's point reaches the
        root at least search weight, and that weight (inf if none is reached): the link's
        arcs (leaving the point in a tree to a goal, entering it in a tree from a start)
        plus the tree's weight beyond them, ties to the first; NaN wins, as in np.argmin.
        One compiled pass instead of five array operations."""
        c = link.costs
        forward = self.direction is TreeDirection.TO_ROOT
        primary, secondary = weighting.terms(
            c.objective_forward if forward else c.objective_backward, c.length)
        best, weight = _best_link(primary, secondary, weighting.tie, link.vertices,
                                  self.weight)
        return int(best), float(weight)

    def route_points(self, vertex: int, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Waypoints (K, 2) m start, the roadmap vertices of the tree path through
        ``vertex``, goal: the chain from ``vertex`` to the root, reversed in a tree from a
        start, in one compiled call. NoPathError if ``vertex`` is not connected to the
        root."""
        points = _route_points(self.parent, int(vertex), self.roadmap.query_vertex,
                               self.roadmap.vertices, start, goal,
                               self.direction is TreeDirection.FROM_ROOT)
        if points.shape[0] == 0:
            raise NoPathError("vertex is not connected to the tree's root")
        return points

    def chain(self, vertex: int) -> np.ndarray:
        """Roadmap vertices (int64) from ``vertex`` along the tree to (not including) the
        root; compiled, since a plan walks two chains of about fifty vertices."""
        out = _walk_to_root(self.parent, int(vertex), self.roadmap.query_vertex)
        if len(out) and out[-1] < 0:
            raise NoPathError("vertex is not connected to the tree's root")
        return out


@njit(nogil=True, cache=True)
def _best_link(primary, secondary, tie, vertices, tree_weight):  # pragma: no cover - compiled
    """argmin over k of primary[k] + tie * secondary[k] + tree_weight[vertices[k]] (the
    first minimum, or the first NaN), and its value; (-1, inf) for no vertex."""
    best = -1
    best_weight = np.inf
    for k in range(vertices.shape[0]):
        weight = (primary[k] + tie * secondary[k]) + tree_weight[vertices[k]]
        if math.isnan(weight):
            return k, weight
        if best < 0 or weight < best_weight:
            best = k
            best_weight = weight
    return best, best_weight


@njit(nogil=True, cache=True)
def _route_points(parent, vertex, root, vertices, start, goal,
                  reverse):  # pragma: no cover - compiled
    """(K, 2) start, the vertices of ``vertex``'s chain to ``root`` (reversed if
    ``reverse``), goal; (0, 2) if the walk falls off the tree."""
    chain = _walk_to_root(parent, vertex, root)
    count = chain.shape[0]
    if count and chain[count - 1] < 0:
        return np.empty((0, 2))
    out = np.empty((count + 2, 2))
    out[0] = start
    out[count + 1] = goal
    for k in range(count):
        row = count - k if reverse else k + 1
        out[row, 0] = vertices[chain[k], 0]
        out[row, 1] = vertices[chain[k], 1]
    return out


@njit(nogil=True, cache=True)
def _walk_to_root(parent, vertex, root):  # pragma: no cover - compiled
    """``vertex`` and its ancestors up to (not including) ``root``; ends with -1 if the
    walk fell off the tree first."""
    count = 0
    v = vertex
    while v != root and v >= 0:
        count += 1
        v = parent[v]
    out = np.empty(count + (1 if v < 0 else 0), dtype=np.int64)
    v = vertex
    for k in range(count):
        out[k] = v
        v = parent[v]
    if v < 0:
        out[count] = -1
    return out


def grow_tree(
    roadmap: Roadmap,
    arcs: ArcCosts,
    root: PointLink,
    objective: Objective,
    direction: TreeDirection,
    cancellation: Cancellation | None = None,
) -> ShortestPathTree:
    """One Dijkstra from a query point: cost-to-come (``from_root``) or cost-to-go (``to_root``).

    Arcs and the root's links are weighted by ``arcs.weighting(objective)``, so ties in the
    objective go to the shorter path (and, for ``naive``, ties in length to the less
    invasive one). Directed always: costs differ between the two directions of an edge in a
    moving crowd. ``cancellation`` is checked before the search.
    """
    return grow_trees(roadmap, arcs, [root], objective, direction,
                      cancellation=cancellation)[0]


class Within(NamedTuple):
    """Part of a roadmap a search may use: ``vertices`` (n,) bool, ``arcs`` the indices of
    the arcs whose both ends are among them, and ``weight`` a buffer of arc weights (2E,),
    infinite but at ``arcs``, which each search overwrites there (so searches that share
    one Within must run one at a time)."""

    vertices: np.ndarray
    arcs: np.ndarray
    weight: np.ndarray


def within_vertices(roadmap: Roadmap, keep: np.ndarray) -> Within:
    """The :class:`Within` of the vertices ``keep`` (n,) bool selects."""
    keep_all = np.append(keep, False)  # the query vertex n is never kept
    arcs = np.flatnonzero(keep_all[roadmap.arc_source] & keep_all[roadmap.arc_target])
    return Within(keep, arcs, np.full(len(roadmap.arc_length), np.inf))


def grow_trees(
    roadmap: Roadmap,
    arcs: ArcCosts,
    roots: Sequence[PointLink],
    objective: Objective,
    direction: TreeDirection,
    workers: int = 1,
    cancellation: Cancellation | None = None,
    weighting: Weighting | None = None,
    within: "Within | None" = None,
) -> list[ShortestPathTree]:
    """The trees of :func:`grow_tree` for several roots, on up to ``workers`` threads.

    The search (:func:`core.search.dijkstra.search_tree`) releases the GIL, so trees grown on two
    threads use two cores. The arcs' search weights are laid out once for all roots.
    ``cancellation`` is checked before each root's search (one compiled call that cannot
    check it), so a cancelled request stops within one search per thread. ``weighting``
    replaces ``arcs.weighting(objective)`` (a capped plan's Lagrangian searches weigh
    length by tie + multiplier, :mod:`core.plan.detour`). ``within``, if given, keeps the search
    to a set of vertices and the arcs between them (the others are never entered, seeded or
    settled: their weights stay infinite), e.g. the ellipse a length budget allows; only
    those arcs' weights are computed.
    """
    if len(roots) == 0:
        return []
    leaving = direction is TreeDirection.FROM_ROOT
    if weighting is None:
        weighting = arcs.weighting(objective)
    # A cost-to-go tree searches the transposed graph: the same structure, arc a carrying
    # its reverse's weight, and the robot travelling arc_reverse[a].
    objective_of_arc = arcs.objective if leaving else arcs.objective_transposed
    if within is None:
        weight = weighting.combine(objective_of_arc, roadmap.arc_length)
    else:
        weight = within.weight
        weight[within.arcs] = weighting.combine(objective_of_arc[within.arcs],
                                                roadmap.arc_length[within.arcs])
    travel = None if leaving else roadmap.arc_reverse
    values = (arcs.objective, arcs.invasiveness, arcs.duration, roadmap.arc_length)

    def grow(root: PointLink) -> ShortestPathTree:
        if cancellation is not None:
            cancellation.check()
        c = root.costs
        # Links run point -> vertex (forward) from a start and vertex -> point (backward)
        # to a goal.
        link_values = np.stack([
            c.objective_forward if leaving else c.objective_backward,
            c.invasiveness_forward if leaving else c.invasiveness_backward,
            c.duration, c.length])
        seeds = root.weights(weighting, leaving)
        if within is not None:
            seeds = np.where(within.vertices[root.vertices], seeds, np.inf)
        best, criteria, parent, arc = search_tree(
            roadmap.indptr, roadmap.arc_target, weight, travel, values, root.vertices,
            seeds, link_values)
        for array in (best, criteria, parent, arc):
            array.setflags(write=False)
        return ShortestPathTree(roadmap, weighting, direction, root, best, parent, arc,
                                criteria)

    if workers <= 1 or len(roots) == 1:
        return [grow(r) for r in roots]
    with ThreadPoolExecutor(max_workers=min(workers, len(roots))) as pool:
        return list(pool.map(grow, roots))
