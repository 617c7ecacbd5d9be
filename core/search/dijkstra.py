"""Compiled Dijkstra for shortest-path trees from one query point, releasing the GIL.

scipy's ``dijkstra`` returns distances and predecessors only, and holds the GIL for the whole
search: laying out a tree's four criteria took another pass of numpy per tree, and a matrix's
trees could not use both cores. This search settles vertices from an indexed binary heap
(decrease-key, so the heap never holds more than the n + 1 vertices) and, as it settles each
vertex, adds the criteria of the arc it was reached by to its parent's totals: the parent was
settled first, so one pass gives every vertex its objective, invasiveness, duration and
length to or from the root. Compiled with ``nogil=True``, so trees grown on several threads
run on several cores.

Measured on a 20,000-vertex roadmap (689k arcs), per tree: scipy plus the numpy layout 61-81
ms on this project's (slow) machine, this search 51 ms on one thread and 26 ms a tree on two
(later, with the settled test out of the relaxation: 19-20 ms on one thread, against 22-26).
Weights must be >= 0 (they are: invasiveness, durations and lengths).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["CRITERIA", "search_tree"]

#: Rows of the criteria a tree accumulates, in this order.
CRITERIA = ("objective", "invasiveness", "duration", "length")


def search_tree(
    indptr: np.ndarray,
    target: np.ndarray,
    weight: np.ndarray,
    travel_arc: np.ndarray | None,
    arc_values: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    root_vertices: np.ndarray,
    root_weights: np.ndarray,
    root_values: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One Dijkstra from a query vertex n over a CSR graph of n + 1 vertices.

    ``weight`` (2E,) are the search weights of the graph searched (for a cost-to-go tree,
    the transposed graph: arc a carries its reverse's weight); ``travel_arc`` maps a
    position of that graph to the arc the robot travels (``arc_reverse`` for the transposed
    graph, None for the graph itself). ``arc_values`` are the four :data:`CRITERIA` per arc
    of travel; the root joins ``root_vertices`` (k,) by links of ``root_weights`` (k,) and
    criteria ``root_values`` (4, k).

    Returns ``weight`` (n + 1,): the search weight from or to the root (inf where
    unreachable, 0 at the root n); ``criteria`` (n + 1, 4): the four criteria summed along
    the tree (inf where unreachable); ``parent`` (n + 1,) toward the root (n for linked
    vertices, -1 for the root and the unreached); ``arc`` (n + 1,) the CSR position of the
    arc of travel to the parent, or -1 - link index.
    """
    n = len(indptr) - 2
    transposed = travel_arc is not None
    travel = travel_arc if transposed else np.empty(0, dtype=np.int64)
    objective, invasiveness, duration, length = arc_values
    return _search(n, indptr, target, weight, transposed, travel, objective, invasiveness,
                   duration, length, np.ascontiguousarray(root_vertices, dtype=np.int64),
                   np.ascontiguousarray(root_weights, dtype=np.float64),
                   np.ascontiguousarray(root_values, dtype=np.float64))


@njit(nogil=True, cache=True)
def _search(n, indptr, target, weight, transposed, travel, objective, invasiveness, duration,
            length, root_vertices, root_weights, root_values):  # pragma: no cover (compiled)
    size = n + 1
    best = np.full(size, np.inf)
    # Per vertex, the four criteria side by side: a matrix gathers them at a vertex as one
    # 32-byte row.
    table = np.zeros((size, 4))
    parent = np.full(size, -1, dtype=np.int64)
    arc = np.full(size, -1, dtype=np.int64)
    settled = np.zeros(size, dtype=np.bool_)
    heap = np.empty(size, dtype=np.int64)
    where = np.full(size, -1, dtype=np.int64)  # heap position of a queued vertex, else -1
    count = 0
    best[n] = 0.0
    settled[n] = True
    for j in range(len(root_vertices)):
        v = root_vertices[j]
        w = root_weights[j]
        if w < best[v]:
            best[v] = w
            parent[v] = n
            arc[v] = -1 - j
            count = _queue(heap, where, v, count)
    # The linked vertices, queued in any order above, made a heap at once.
    _heapify(heap, where, best, count)
    while count > 0:
        u, count = _pop(heap, where, best, count)
        settled[u] = True
        p = parent[u]
        a = arc[u]
        if p == n:
            link = -1 - a
            for r in range(4):
                table[u, r] = root_values[r, link]
        else:
            t = travel[a] if transposed else a
            arc[u] = t  # from here on, the arc the robot travels
            table[u, 0] = table[p, 0] + objective[t]
            table[u, 1] = table[p, 1] + invasiveness[t]
            table[u, 2] = table[p, 2] + duration[t]
            table[u, 3] = table[p, 3] + length[t]
        base = best[u]
        # No test of settled[v]: weights are >= 0, so a settled v has best[v] <= base <=
        # base + weight[e] and fails the strict test below anyway. Dropping the test (an
        # unpredictable branch and a random load per arc) made a 20k tree 15-20 % faster.
        for e in range(indptr[u], indptr[u + 1]):
            v = target[e]
            candidate = base + weight[e]
            if candidate < best[v]:
                best[v] = candidate
                parent[v] = u
                arc[v] = e
                count = _decrease(heap, where, best, v, count)
    for v in range(size):
        if not settled[v]:  # never queued: weight inf, parent and arc -1 already
            for r in range(4):
                table[v, r] = np.inf
    return best, table, parent, arc


# The indexed binary heap of vertices by key, shared with core.search.timed: ``heap`` holds
# the queued vertices, ``where`` each vertex's place in it (-1 if not queued).

@njit(nogil=True, cache=True, inline="always")
def _queue(heap, where, v, count):  # pragma: no cover (compiled)
    """Put ``v`` at the heap's end unless it is queued, without restoring the order (for
    seeding before :func:`_heapify`); the heap size."""
    if where[v] < 0:
        where[v] = count
        heap[count] = v
        count += 1
    return count


@njit(nogil=True, cache=True, inline="always")
def _heapify(heap, where, key, count):  # pragma: no cover (compiled)
    """Order the first ``count`` queued vertices into a heap at once."""
    for i in range(count // 2 - 1, -1, -1):
        _sift_down(heap, where, key, i, count)


@njit(nogil=True, cache=True, inline="always")
def _decrease(heap, where, key, v, count):  # pragma: no cover (compiled)
    """``v``'s key fell: queue it if it is not and move it up; the heap size."""
    count = _queue(heap, where, v, count)
    _sift_up(heap, where, key, where[v])
    return count


@njit(nogil=True, cache=True, inline="always")
def _pop(heap, where, key, count):  # pragma: no cover (compiled)
    """Take the vertex of least key off the heap; (it, the heap size)."""
    u = heap[0]
    count -= 1
    where[u] = -1
    if count > 0:
        last = heap[count]
        heap[0] = last
        where[last] = 0
        _sift_down(heap, where, key, 0, count)
    return u, count


@njit(nogil=True, cache=True, inline="always")
def _sift_up(heap, where, key, i):  # pragma: no cover (compiled)
    v = heap[i]
    k = key[v]
    while i > 0:
        up = (i - 1) >> 1
        u = heap[up]
        if key[u] <= k:
            break
        heap[i] = u
        where[u] = i
        i = up
    heap[i] = v
    where[v] = i


@njit(nogil=True, cache=True, inline="always")
def _sift_down(heap, where, key, i, count):  # pragma: no cover (compiled)
    v = heap[i]
    k = key[v]
    while True:
        child = 2 * i + 1
        if child >= count:
            break
        if child + 1 < count and key[heap[child + 1]] < key[heap[child]]:
            child += 1
        c = heap[child]
        if key[c] >= k:
            break
        heap[i] = c
        where[c] = i
        i = child
    heap[i] = v
    where[v] = i
