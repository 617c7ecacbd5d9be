"""Shortest-path trees over a roadmap, rooted at a query point, and path extraction.

A start or goal is joined to the roadmap through the reserved query vertex n: it links to
every roadmap vertex within the PRM* radius that it can see (or to the nearest visible ones).
A tree *from* a start is Dijkstra over the directed arc graph from that vertex (cost-to-come);
a tree *to* a goal is Dijkstra over the transposed graph (cost-to-go). With a cached tree, a
query from any other point costs one link and a vectorised minimum, not a new Dijkstra.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Sequence

import numpy as np
from scipy.sparse import csr_array
from scipy.sparse.csgraph import dijkstra

from core.cost import CostModel, SegmentCosts, integrate_segments
from core.errors import NoConnectionError, NoPathError
from core.field import CrowdField
from core.objective import Objective, Weighting
from core.roadmap import ArcCosts, Roadmap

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
    free = roadmap.free
    clear_p = free.distance_to_obstacles(p[None])
    candidates = np.asarray(roadmap.kdtree.query_ball_point(p, roadmap.radius), dtype=np.int64)
    visible = _visible(roadmap, p, clear_p, np.sort(candidates))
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


def _visible(roadmap: Roadmap, p: np.ndarray, clear_p: np.ndarray, candidates: np.ndarray):
    if len(candidates) == 0:
        return candidates
    ends = np.take(roadmap.vertices, candidates, axis=0)
    ok = roadmap.free.segments_free(np.broadcast_to(p, ends.shape), ends,
                                    np.broadcast_to(clear_p, len(ends)),
                                    np.take(roadmap.vertex_clearance, candidates))
    return candidates[ok]


@dataclass(frozen=True, eq=False)
class ShortestPathTree:
    """Dijkstra tree rooted at a query point over a roadmap's arcs.

    ``weight`` (n + 1,): the search weight (:mod:`core.objective`) from the root
    (``from_root``, cost-to-come) or to it (``to_root``, cost-to-go), inf where unreachable;
    index n is the root itself (0). ``parent`` (n + 1,): next vertex toward the root (n for
    vertices linked to the root directly, -1 for the root and unreachable ones). ``arc``
    (n + 1,): the CSR position of the arc between a vertex and its parent, or -1 - link index
    where the parent is the root. ``objective`` (invasiveness + lambda * duration),
    ``invasiveness``, ``duration`` (s) and ``length`` (m) are accumulated along the tree.
    """

    roadmap: Roadmap
    weighting: Weighting
    direction: TreeDirection
    root: PointLink
    weight: np.ndarray
    parent: np.ndarray
    arc: np.ndarray
    objective_value: np.ndarray
    invasiveness: np.ndarray
    duration: np.ndarray
    length: np.ndarray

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
        return int(sum(a.nbytes for a in (self.weight, self.parent, self.arc,
                                          self.objective_value, self.invasiveness,
                                          self.duration, self.length)))

    def chain(self, vertex: int) -> list[int]:
        """Roadmap vertices from ``vertex`` along the tree to (not including) the root."""
        root = self.roadmap.query_vertex
        out = []
        parent = self.parent
        while vertex != root:
            out.append(int(vertex))
            vertex = int(parent[vertex])
            if vertex < 0:
                raise NoPathError("vertex is not connected to the tree's root")
        return out


def grow_tree(
    roadmap: Roadmap,
    arcs: ArcCosts,
    root: PointLink,
    objective: Objective,
    direction: TreeDirection,
) -> ShortestPathTree:
    """One Dijkstra from a query point: cost-to-come (``from_root``) or cost-to-go (``to_root``).

    Arcs and the root's links are weighted by ``arcs.weighting(objective)``, so ties in the
    objective go to the shorter path (and, for ``naive``, ties in length to the less
    invasive one). Directed always: costs differ between the two directions of an edge in a
    moving crowd.
    """
    return grow_trees(roadmap, arcs, [root], objective, direction)[0]


def grow_trees(
    roadmap: Roadmap,
    arcs: ArcCosts,
    roots: Sequence[PointLink],
    objective: Objective,
    direction: TreeDirection,
) -> list[ShortestPathTree]:
    """The trees of :func:`grow_tree` for several roots, in one pass through scipy.

    Each root becomes a query vertex of its own (n, n + 1, ...; a query vertex has only
    outgoing arcs, so no root's search can pass through another's) in one CSR graph, and
    one multi-source ``dijkstra(indices=...)`` call runs every search: the graph is built
    and validated once instead of once per root. Each tree equals the one
    :func:`grow_tree` grows from its root alone (the same arcs, weights and search order).
    """
    n = roadmap.vertex_count
    count = len(roots)
    if count == 0:
        return []
    leaving = direction is TreeDirection.FROM_ROOT
    weighting = arcs.weighting(objective)
    # The transposed graph has the same structure, arc a carrying its reverse's weight.
    data = arcs.weights(objective, transposed=not leaving)
    # The query vertices n, n + 1, ... are the last rows: their arcs (each root's links) go
    # at the end.
    sizes = np.array([len(r.vertices) for r in roots], dtype=np.int64)
    # (The roadmap's own CSR has an empty row n for a single query vertex.)
    indptr = np.concatenate([roadmap.indptr[:n].astype(np.int64),
                             int(roadmap.indptr[n]) + np.concatenate([[0], np.cumsum(sizes)])])
    graph = csr_array(
        (np.concatenate([data, *(r.weights(weighting, leaving) for r in roots)]),
         np.concatenate([roadmap.arc_target.astype(np.int64),
                         *(r.vertices.astype(np.int64) for r in roots)]),
         indptr),
        shape=(n + count, n + count))
    weights, parents = dijkstra(graph, directed=True, indices=np.arange(n, n + count),
                                return_predecessors=True)
    weights, parents = np.atleast_2d(weights), np.atleast_2d(parents)
    trees = []
    for i, root in enumerate(roots):
        # Each tree over the roadmap's n vertices and its own root, as index n.
        columns = np.append(np.arange(n), n + i)
        weight = weights[i, columns]
        parent = parents[i, columns].astype(np.int64)
        parent[parent < 0] = -1
        parent[parent == n + i] = n
        trees.append(_tree(roadmap, arcs, root, weighting, direction, weight, parent))
    return trees


def _tree(roadmap: Roadmap, arcs: ArcCosts, root: PointLink, weighting: Weighting,
          direction: TreeDirection, weight: np.ndarray, parent: np.ndarray) -> ShortestPathTree:
    """A tree from one search's weights and parents (root n, -1 where none)."""
    n = roadmap.vertex_count
    leaving = direction is TreeDirection.FROM_ROOT
    arc = np.full(n + 1, -1, dtype=np.int64)
    inner = (parent >= 0) & (parent < n)
    child = np.flatnonzero(inner)
    if leaving:
        arc[child] = roadmap.arc_positions(parent[child], child)
    else:
        arc[child] = roadmap.arc_positions(child, parent[child])
    linked = np.flatnonzero(parent == n)
    arc[linked] = -1 - np.searchsorted(root.vertices, linked)
    totals = _accumulate(roadmap, arcs, root, leaving, parent, arc, np.isfinite(weight))
    for array in (weight, parent, arc, *totals):
        array.setflags(write=False)
    return ShortestPathTree(roadmap, weighting, direction, root, weight, parent, arc, *totals)


def _accumulate(
    roadmap: Roadmap,
    arcs: ArcCosts,
    root: PointLink,
    leaving: bool,
    parent: np.ndarray,
    arc: np.ndarray,
    reached: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """Objective, invasiveness, duration and length from each vertex along the tree to the
    root."""
    inner = arc >= 0
    linked = (arc < 0) & (parent >= 0)
    link_index = -1 - arc[linked]
    c = root.costs
    # ``arc`` holds each tree arc in the direction of travel (parent -> child from a start,
    # child -> parent to a goal), so the arcs' own values apply; links run point -> vertex
    # (forward) from a start and vertex -> point (backward) to a goal.
    link_objective = c.objective_forward if leaving else c.objective_backward
    link_inv = c.invasiveness_forward if leaving else c.invasiveness_backward
    values = np.zeros((4, len(parent)))
    for row, (arc_values, link_values) in enumerate((
        (arcs.objective, link_objective),
        (arcs.invasiveness, link_inv),
        (arcs.duration, c.duration),
        (roadmap.arc_length, c.length),
    )):
        values[row, inner] = np.take(arc_values, arc[inner])
        values[row, linked] = link_values[link_index]
    summed = _sum_to_root(parent, values)
    summed[:, ~reached] = np.inf
    return tuple(summed)


def _sum_to_root(parent: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Sum per-vertex values along parent pointers to the root, by pointer doubling.

    values is (m, n + 1) with each vertex's value being that of the arc to its parent; the
    root and unreached vertices point to themselves and carry 0. O(n log depth), no loop
    over vertices.
    """
    up = np.where(parent >= 0, parent, np.arange(len(parent)))
    total = values.copy()
    total[:, parent < 0] = 0.0
    while True:
        ancestor = up[up]
        if np.array_equal(ancestor, up):
            return total
        total += total[:, up]
        up = ancestor
