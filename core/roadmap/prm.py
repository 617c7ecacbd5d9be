"""PRM* roadmaps over free space, and their directed arc costs as sparse graphs.

A :class:`Roadmap` is the geometry (vertices, collision-free edges) for one field and one
set of :class:`RoadmapParams`; it does not depend on the robot's cost model. Its arcs (both
directions of every edge) are laid out once in CSR order, so that the arc costs of any cost
model (:class:`ArcCosts`) are plain arrays aligned with one shared sparsity structure.

Connection rule (Karaman & Frazzoli, "Sampling-based algorithms for optimal motion
planning", IJRR 2011, d = 2): r_n = gamma (log n / n)^(1/2) with gamma > gamma* =
2 (1 + 1/d)^(1/d) (area_free / pi)^(1/2), or k_n = ceil(e (1 + 1/d) log n) nearest neighbours.
"""

from __future__ import annotations

import hashlib
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from enum import Enum
from functools import cached_property, partial
from typing import Callable, NamedTuple

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from core.compute.cancel import Cancellation
from core.compute.threads import in_parallel
from core.cost.model import CostModel, integrate_arcs_into, integrate_segments
from core.cost.objective import Objective, Weighting, weighting
from core.errors import InvalidParameterError, LimitExceededError
from core.field.cells import PointCells, point_cells
from core.field.crowd import CrowdField
from core.roadmap.free_space import FreeSpace
from core.roadmap.sampling import Sampler, sample_free

DIMENSION = 2

#: Default gamma / gamma*: PRM* is asymptotically optimal for any ratio above 1.
DEFAULT_RADIUS_FACTOR = 1.1

#: Arcs per unit of parallel cost integration (rows of about this many arcs).
WORK_CHUNK = 1 << 17

Progress = Callable[[str, float], None]


class Connection(str, Enum):
    """PRM* neighbour rule: all vertices within ``radius`` r_n, or the ``k_nearest`` k_n."""

    RADIUS = "radius"
    K_NEAREST = "k_nearest"


@dataclass(frozen=True)
class RoadmapParams:
    """What determines a roadmap: sample count, seed, sampler, connection rule, gamma/gamma*,
    and the robot's clearance radius (m) by which obstacles are inflated."""

    samples: int = 5000
    seed: int = 0
    sampler: Sampler = Sampler.HALTON
    connection: Connection = Connection.RADIUS
    radius_factor: float = DEFAULT_RADIUS_FACTOR
    clearance: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.samples, bool) or not isinstance(self.samples, int) or self.samples < 2:
            raise InvalidParameterError(
                f"samples must be an integer >= 2, got {self.samples!r}", parameter="samples")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise InvalidParameterError(
                f"seed must be an integer >= 0, got {self.seed!r}", parameter="seed")
        if not (math.isfinite(self.radius_factor) and self.radius_factor > 1.0):
            raise InvalidParameterError(
                "radius_factor (gamma / gamma*) must be > 1 for PRM* to be asymptotically "
                f"optimal, got {self.radius_factor}", parameter="radius_factor")
        if not (math.isfinite(self.clearance) and self.clearance >= 0):
            raise InvalidParameterError(
                f"clearance must be a finite radius >= 0 m, got {self.clearance}",
                parameter="clearance")
        object.__setattr__(self, "sampler", Sampler(self.sampler))
        object.__setattr__(self, "connection", Connection(self.connection))

    def token(self) -> str:
        """Canonical text of the parameters, for cache keys and digests."""
        return self._token

    @cached_property
    def _token(self) -> str:  # built once: every cache lookup of a request asks for it
        return (f"n={self.samples};seed={self.seed};sampler={self.sampler.value};"
                f"conn={self.connection.value};gamma={self.radius_factor!r};"
                f"clearance={self.clearance!r}")


def prm_radius(count: int, free_area: float, factor: float = DEFAULT_RADIUS_FACTOR) -> float:
    """PRM* connection radius r_n (m) for ``count`` vertices in ``free_area`` m^2."""
    gamma_star = 2.0 * (1.0 + 1.0 / DIMENSION) ** (1.0 / DIMENSION) * math.sqrt(free_area / math.pi)
    return factor * gamma_star * math.sqrt(math.log(count) / count)


def prm_neighbours(count: int) -> int:
    """PRM* neighbour count k_n = ceil(e (1 + 1/d) log n)."""
    return int(math.ceil(math.e * (1.0 + 1.0 / DIMENSION) * math.log(count)))


def expected_edges(samples: int, connection: Connection | str = Connection.RADIUS,
                   radius_factor: float = DEFAULT_RADIUS_FACTOR) -> int:
    """Expected edge count of a PRM* roadmap of ``samples`` vertices, known before sampling.

    Radius rule: each vertex has about n pi r_n^2 / area_free neighbours; with r_n from
    :func:`prm_radius`, pi r_n^2 = factor^2 4 (1 + 1/d) area_free log n / n, so the free area
    cancels and E = (n / 2) n pi r_n^2 / area_free = 2 (1 + 1/d) factor^2 n log n (d = 2:
    3 factor^2 n log n). The count ignores the disks clipped by the boundary and obstacles, so it is an
    upper estimate (a few percent above the built count at 100,000 samples; about twice it
    when r_n spans much of the field). k-nearest rule: n k_n, the candidate pairs before
    removing the mutual ones. Both are capped by the complete graph's n (n - 1) / 2. The
    count sizes a build's memory and time (about 130 bytes of peak memory per edge for
    build_roadmap + integrate_arcs, measured at 200,000 samples).
    """
    count = max(int(samples), 2)
    complete = count * (count - 1) // 2
    if Connection(connection) is Connection.K_NEAREST:
        estimate = count * min(prm_neighbours(count), count - 1)
    else:
        estimate = math.ceil(2.0 * (1.0 + 1.0 / DIMENSION) * radius_factor**2 * count
                             * math.log(count))
    return int(min(estimate, complete))


def check_edge_budget(params: RoadmapParams, max_edges: int) -> None:
    """Refuse (``LimitExceededError``) a roadmap whose :func:`expected_edges` exceed
    ``max_edges``, before any sampling or neighbour search, naming the parameter to lower:
    ``radius_factor`` when it is above the default, else ``samples``."""
    edges = expected_edges(params.samples, params.connection, params.radius_factor)
    if edges <= max_edges:
        return
    blame_factor = (params.connection is Connection.RADIUS
                    and params.radius_factor > DEFAULT_RADIUS_FACTOR)
    rule = (f"radius_factor {params.radius_factor:g}" if params.connection is Connection.RADIUS
            else "k_nearest connection")
    advice = ("lower radius_factor (the default is "
              f"{DEFAULT_RADIUS_FACTOR:g}; any value above 1 keeps PRM* optimal) or samples"
              if blame_factor else "ask for fewer samples")
    raise LimitExceededError(
        f"a roadmap of {params.samples} samples with {rule} would have about {edges} edges, "
        f"more than the {max_edges} allowed (roadmap edges); {advice}, or ask the operator "
        "to raise the limit",
        parameter="radius_factor" if blame_factor else "samples",
        limit="roadmap edges (expected)", maximum=int(max_edges), actual=edges)


@dataclass(frozen=True, eq=False)
class Roadmap:
    """Vertices (n, 2) m and collision-free edges (E, 2) of a PRM* roadmap, plus its arcs.

    ``vertex_clearance`` (n,) is each vertex's distance (m) to the nearest inflated obstacle,
    capped at ``radius`` under the radius rule (all a check of segments up to r_n long
    needs; a lower bound of the distance for longer ones).

    Arc arrays (``arc_target``, ``arc_length``, ``arc_edge``, ``arc_reversed``,
    ``arc_reverse``, ``arc_key``) have 2E entries in CSR order (``indptr``) of a graph with
    n + 1 vertices; the extra vertex n is reserved for a query point (start or goal) joined
    to the roadmap per query. ``arc_reverse[a]`` is the position of the opposite arc, so the
    transposed graph has the same structure with data permuted by it.
    """

    key: str
    field_digest: str
    params: RoadmapParams
    free: FreeSpace
    vertices: np.ndarray
    vertex_clearance: np.ndarray
    edges: np.ndarray
    radius: float
    neighbours: int
    indptr: np.ndarray
    arc_target: np.ndarray
    arc_edge: np.ndarray
    arc_reversed: np.ndarray
    arc_reverse: np.ndarray
    arc_key: np.ndarray
    arc_length: np.ndarray
    build_seconds: float
    kdtree: cKDTree = field(repr=False)

    @property
    def vertex_count(self) -> int:
        return len(self.vertices)

    @property
    def edge_count(self) -> int:
        return len(self.edges)

    @property
    def query_vertex(self) -> int:
        """Index of the reserved vertex that stands for a start or goal point."""
        return len(self.vertices)

    @cached_property
    def arc_source(self) -> np.ndarray:
        """The vertex each arc leaves (2E,), in CSR order (made on first use: only searches
        kept to part of the roadmap need it)."""
        counts = np.diff(self.indptr)
        source = np.repeat(np.arange(len(counts), dtype=np.int32), counts)
        source.setflags(write=False)
        return source

    @cached_property
    def cells(self) -> PointCells:
        """The vertices bucketed by cells of r_n (made on first use): the vertices near one
        point (a start or goal to link) in one compiled call."""
        return point_cells(self.vertices, self.radius)

    @property
    def nbytes(self) -> int:
        arrays = (self.vertices, self.vertex_clearance, self.edges, self.indptr, self.arc_target,
                  self.arc_edge, self.arc_reversed, self.arc_reverse, self.arc_key,
                  self.arc_length)
        # cKDTree keeps a copy of the data plus an index and nodes: about 3x the points; the
        # cells (made on first use) at most 12 bytes a vertex.
        return int(sum(a.nbytes for a in arrays) + 3 * self.vertices.nbytes
                   + 12 * (self.vertex_count + 1) + self.free.nbytes)

    def arc_positions(self, source: np.ndarray, target: np.ndarray) -> np.ndarray:
        """CSR positions of the arcs source[k] -> target[k], which must exist."""
        size = self.vertex_count + 1
        wanted = np.asarray(source, dtype=np.int64) * size + np.asarray(target, dtype=np.int64)
        return np.searchsorted(self.arc_key, wanted)


def roadmap_key(field_digest: str, params: RoadmapParams) -> str:
    """The id of the roadmap of a field (by digest) and parameters, known before building."""
    return hashlib.sha256(f"{field_digest};{params.token()}".encode()).hexdigest()[:24]


def build_roadmap(
    field_: CrowdField, params: RoadmapParams = RoadmapParams(), progress: Progress | None = None
) -> Roadmap:
    """Sample free space, connect PRM* neighbours by collision-free edges, lay out the arcs.

    Deterministic: the same field and parameters give bit-identical arrays. ``progress`` is
    called with (stage, fraction done) for long builds. A roadmap with fewer than two
    vertices or no edge (parameters that do not suit the field, e.g. too few samples along
    a long corridor) is refused with an InvalidParameterError naming ``samples`` and saying
    what to change: it could plan nothing.
    """
    began = time.perf_counter()
    report = progress or (lambda stage, done: None)
    report("sampling", 0.0)
    free = FreeSpace(field_, params.clearance)
    rng = np.random.default_rng(params.seed)
    samples = sample_free(free, params.samples, params.sampler, rng)
    count = len(samples)
    if count < 2:  # only a lattice places fewer points than asked
        raise InvalidParameterError(
            f"the {params.sampler.value} sampler placed {count} of its {params.samples} "
            "samples in free space, and a roadmap needs at least 2 vertices: ask for more "
            "samples, or the halton sampler", parameter="samples")
    radius = prm_radius(max(count, 2), free.area, params.radius_factor)
    grid = neighbour_grid(samples, radius)
    vertices = np.ascontiguousarray(samples[spatial_order(samples, grid)])
    k = min(prm_neighbours(max(count, 2)), count - 1)
    report("neighbours", 0.1)
    tree = cKDTree(vertices, balanced_tree=False, compact_nodes=False)
    if params.connection is Connection.RADIUS:
        pairs = radius_pairs(vertices, radius, grid)
    else:
        _, nearest = tree.query(vertices, k=k + 1)
        rows = np.repeat(np.arange(count), k)
        cols = nearest[:, 1:].ravel()
        pairs = np.unique(np.sort(np.column_stack([rows, cols]), axis=1), axis=0)
        pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    pairs = pairs.astype(np.int32, copy=False)
    report("collision checks", 0.3)
    clearance = _vertex_clearance(free, vertices, params, radius)
    keep = free.pairs_free(vertices, pairs, clearance)
    report("graph", 0.5)
    edges = pairs if keep.all() else pairs[keep]
    if len(edges) == 0:
        raise _no_edges(field_, params, free, count, len(pairs), radius)
    del pairs
    roadmap = _assemble(field_, params, free, vertices, clearance, edges, tree, began)
    report("done", 1.0)
    return roadmap


def _no_edges(field_: CrowdField, params: RoadmapParams, free: FreeSpace, count: int,
              candidates: int, radius: float) -> InvalidParameterError:
    """The refusal of a roadmap that came out with vertices and no edges, a normal outcome
    of parameters that do not suit the field, saying why and what to change."""
    b = field_.bounds
    where = (f"(the free space is {free.area:.3g} m^2 in bounds {b.width:.3g} m x "
             f"{b.height:.3g} m)")
    if candidates:
        why = (f"every one of the {candidates} candidate edges between its {count} vertices "
               f"crosses an obstacle {where}")
        advice = "ask for more samples" + (", or a smaller clearance"
                                           if params.clearance > 0 else "")
    else:
        why = (f"no two of its {count} vertices are within the connection radius r_n = "
               f"{radius:.3g} m of each other {where}")
        advice = ("ask for more samples, a larger radius_factor (r_n grows with it), or "
                  "connection k_nearest (which links each vertex to its nearest ones however "
                  "far they are)")
    return InvalidParameterError(
        f"a roadmap of {params.samples} samples has no edges: {why}; {advice}",
        parameter="samples")


class NeighbourGrid(NamedTuple):
    """Square buckets of side ``cell`` >= the connection radius over the points' box, from
    (x0, y0), ``nx`` x ``ny`` of them: a point's disc lies in the 3 x 3 block around its
    bucket."""

    x0: float
    y0: float
    cell: float
    nx: int
    ny: int


def neighbour_grid(points: np.ndarray, radius: float) -> NeighbourGrid:
    """Buckets of at least ``radius`` m for points (n, 2), and no more than about four per
    point (or 65,536 along an axis), so that a tiny radius cannot blow the grid up."""
    low = points.min(axis=0)
    span = np.maximum(points.max(axis=0) - low, 1e-300)
    cell = max(float(radius), math.sqrt(float(span[0] * span[1]) / (4.0 * len(points))),
               float(max(span)) / 65535.0)
    return NeighbourGrid(float(low[0]), float(low[1]), cell, int(span[0] / cell) + 1,
                         int(span[1] / cell) + 1)


def spatial_order(points: np.ndarray, grid: NeighbourGrid) -> np.ndarray:
    """Indices that renumber points (n, 2) bucket by bucket along a Z-order (Morton) curve
    of the buckets (stable inside a bucket).

    Neighbours then have nearby indices, so the CSR layout, the integration and the searches
    read and write memory locally instead of at random (the layout of 20k samples: 0.37 s in
    sample order, 0.07 s in Z order), and each bucket's points are one index range, which
    :func:`radius_pairs` scans.
    """
    codes = np.zeros(len(points), dtype=np.uint64)
    for axis, (low, count) in enumerate(((grid.x0, grid.nx), (grid.y0, grid.ny))):
        bucket = np.minimum(((points[:, axis] - low) / grid.cell).astype(np.int64), count - 1)
        bits = bucket.astype(np.uint64)
        for shift, mask in ((8, 0x00FF00FF), (4, 0x0F0F0F0F), (2, 0x33333333),
                            (1, 0x55555555)):
            bits = (bits | (bits << np.uint64(shift))) & np.uint64(mask)
        codes |= bits << np.uint64(axis)
    return np.argsort(codes, kind="stable")


def radius_pairs(points: np.ndarray, radius: float, grid: NeighbourGrid) -> np.ndarray:
    """(E, 2) int32 pairs i < j of points (n, 2) m at most ``radius`` m apart, sorted.

    The pairs of ``cKDTree.query_pairs(radius)`` (which compares squared distances with
    radius^2, as this does) in lexicographic order, for points in :func:`spatial_order` of
    ``grid``: a compiled scan of each point's own bucket and of the neighbouring buckets
    later in the order finds every pair once, already sorted, with no (E, 2) int64
    temporaries; the order lets :func:`_layout_arcs` place every arc in one pass.
    """
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
    if len(points) < 2:
        return np.zeros((0, 2), dtype=np.int32)
    return _grid_pairs(points, grid.x0, grid.y0, grid.cell, grid.nx, grid.ny,
                       float(radius) * float(radius))


@njit(nogil=True, cache=True)
def _morton(x, y):  # pragma: no cover - compiled
    code = 0
    for bit in range(16):
        code |= ((x >> bit) & 1) << (2 * bit)
        code |= ((y >> bit) & 1) << (2 * bit + 1)
    return code


def _grid_pairs(points, x0, y0, cell, nx, ny, radius_squared) -> np.ndarray:
    """Pairs i < j with squared distance <= radius_squared, sorted; see radius_pairs.
    Points must be in spatial_order: each bucket's points are one index range, and a
    bucket later in Z order holds only larger indices. Two threads scan half the points
    each, once to count each point's later neighbours and once to write them (a 20k
    roadmap: 15-17 against 19-27 ms on one thread)."""
    n = points.shape[0]
    bucket, first, last = _bucket_ranges(points, x0, y0, cell, nx, ny)
    offsets = np.zeros(n + 1, dtype=np.int64)
    halves = ((0, n // 2), (n // 2, n))

    def scan(pairs: np.ndarray, fill: bool) -> None:
        in_parallel(*[partial(_scan_pairs, points, nx, ny, bucket, first, last, radius_squared,
                              lo, hi, offsets, pairs, fill) for lo, hi in halves])

    scan(np.empty((0, 2), dtype=np.int32), False)
    np.cumsum(offsets, out=offsets)
    pairs = np.empty((offsets[n], 2), dtype=np.int32)
    scan(pairs, True)
    return pairs


@njit(nogil=True, cache=True)
def _bucket_ranges(points, x0, y0, cell, nx, ny):  # pragma: no cover - compiled
    """Each point's bucket, and each bucket's first and end index (-1 if empty)."""
    n = points.shape[0]
    bucket = np.empty(n, dtype=np.int64)
    first = np.full(nx * ny, -1, dtype=np.int64)
    last = np.full(nx * ny, -1, dtype=np.int64)
    for i in range(n):
        # The same arithmetic as spatial_order's, so that both see the same buckets.
        cx = min(int((points[i, 0] - x0) / cell), nx - 1)
        cy = min(int((points[i, 1] - y0) / cell), ny - 1)
        b = cy * nx + cx
        bucket[i] = b
        if first[b] < 0:
            first[b] = i
        last[b] = i + 1
    return bucket, first, last


@njit(nogil=True, cache=True)
def _scan_pairs(points, nx, ny, bucket, first, last, radius_squared, lo, hi, offsets, pairs,
                fill):  # pragma: no cover - compiled
    """For points lo <= i < hi: count their later neighbours into offsets[i + 1], or (with
    ``fill``) write them from offsets[i] on."""
    later = np.empty(8, dtype=np.int64)
    for i in range(lo, hi):
        xi = points[i, 0]
        yi = points[i, 1]
        b = bucket[i]
        cx = b % nx
        cy = b // nx
        own = _morton(cx, cy)
        # Neighbouring buckets after this one in Z order, in that order (insertion sort
        # of at most 8 by code), so that their index ranges come out increasing.
        found = 0
        for gy in range(max(cy - 1, 0), min(cy + 2, ny)):
            for gx in range(max(cx - 1, 0), min(cx + 2, nx)):
                other = gy * nx + gx
                code = _morton(gx, gy)
                if code <= own or first[other] < 0:
                    continue
                w = found
                while w > 0 and _morton(later[w - 1] % nx, later[w - 1] // nx) > code:
                    later[w] = later[w - 1]
                    w -= 1
                later[w] = other
                found += 1
        at = offsets[i]
        count = 0
        for r in range(found + 1):
            start = i + 1 if r == 0 else first[later[r - 1]]
            end = last[b] if r == 0 else last[later[r - 1]]
            for j in range(start, end):
                dx = xi - points[j, 0]
                dy = yi - points[j, 1]
                if dx * dx + dy * dy <= radius_squared:
                    if fill:
                        pairs[at + count, 0] = i
                        pairs[at + count, 1] = j
                    count += 1
        if not fill:
            offsets[i + 1] = count


def restore_roadmap(
    field_: CrowdField, params: RoadmapParams, vertices: np.ndarray, edges: np.ndarray
) -> Roadmap:
    """Rebuild a roadmap from its stored vertices (n, 2) and edges (E, 2), skipping sampling,
    neighbour search and collision checks; equal to the built one, array for array."""
    began = time.perf_counter()
    free = FreeSpace(field_, params.clearance)
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    edges = np.ascontiguousarray(edges, dtype=np.int32)
    tree = cKDTree(vertices, balanced_tree=False, compact_nodes=False)
    radius = prm_radius(max(len(vertices), 2), free.area, params.radius_factor)
    clearance = _vertex_clearance(free, vertices, params, radius)
    return _assemble(field_, params, free, vertices, clearance, edges, tree, began)


#: The arrays of a built roadmap: with its radius, neighbour count and build time, all that
#: :func:`roadmap_from_parts` needs to put it together again without recomputing anything.
BUILT_ARRAYS = ("vertices", "vertex_clearance", "edges", "indptr", "arc_target", "arc_edge",
                "arc_reversed", "arc_reverse", "arc_key", "arc_length")


def roadmap_parts(rm: Roadmap) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """A built roadmap as plain arrays (:data:`BUILT_ARRAYS`) and scalars (radius m,
    neighbours, build_seconds s), e.g. to hand it from the process that built it to the one
    that serves it."""
    arrays = {name: getattr(rm, name) for name in BUILT_ARRAYS}
    scalars = {"radius": rm.radius, "neighbours": rm.neighbours,
               "build_seconds": rm.build_seconds}
    return arrays, scalars


def roadmap_from_parts(field_: CrowdField, params: RoadmapParams,
                       arrays: dict[str, np.ndarray], scalars: dict[str, float]) -> Roadmap:
    """The roadmap whose :func:`roadmap_parts` these are, for the same field and parameters:
    equal to the built one, array for array. Only the free space and the k-d tree over the
    vertices are made again (milliseconds: neither is plain arrays)."""
    free = FreeSpace(field_, params.clearance)
    for array in arrays.values():
        array.setflags(write=False)
    tree = cKDTree(arrays["vertices"], balanced_tree=False, compact_nodes=False)
    return Roadmap(key=roadmap_key(field_.digest, params), field_digest=field_.digest,
                   params=params, free=free, **arrays, radius=float(scalars["radius"]),
                   neighbours=int(scalars["neighbours"]),
                   build_seconds=float(scalars["build_seconds"]), kdtree=tree)


def _vertex_clearance(free: FreeSpace, vertices: np.ndarray, params: RoadmapParams,
                      radius: float) -> np.ndarray:
    """Each vertex's distance to the obstacles, capped at r_n under the radius rule (edges
    are no longer, so the disc filter needs no more; 20x cheaper at 200k samples), exact
    under the k-nearest rule (whose edges have no bound known before the search)."""
    if params.connection is Connection.RADIUS:
        return free.distance_up_to(vertices, radius)
    return free.distance_to_obstacles(vertices)


def _assemble(field_, params, free, vertices, clearance, edges, tree, began) -> Roadmap:
    count = len(vertices)
    radius = prm_radius(max(count, 2), free.area, params.radius_factor)
    k = min(prm_neighbours(max(count, 2)), count - 1)
    indptr, arc_key, target, edge_of_arc, reversed_, reverse, length = _layout_arcs(
        edges, vertices)
    if params.connection is Connection.K_NEAREST:
        radius = float(np.max(length, initial=0.0))
    for array in (vertices, clearance, edges, indptr, arc_key, target, edge_of_arc, reversed_,
                  reverse, length):
        array.setflags(write=False)
    return Roadmap(
        key=roadmap_key(field_.digest, params), field_digest=field_.digest, params=params,
        free=free, vertices=vertices, vertex_clearance=clearance, edges=edges,
        radius=float(radius), neighbours=int(k), indptr=indptr, arc_target=target,
        arc_edge=edge_of_arc, arc_reversed=reversed_, arc_reverse=reverse, arc_key=arc_key,
        arc_length=length, build_seconds=time.perf_counter() - began, kdtree=tree,
    )


def _layout_arcs(edges: np.ndarray, vertices: np.ndarray) -> tuple[np.ndarray, ...]:
    """CSR order of the 2E arcs (i -> j and j -> i per edge), columns sorted in each row, in
    a graph of n + 1 vertices (n = len(vertices); the last is the query vertex).

    Returns indptr, the sorted arc keys (source * (n + 1) + target), targets, each arc's
    edge, whether it runs j -> i, the position of each arc's reverse, and each arc's length
    (m, that of its edge |v_j - v_i|, both directions bit-identical). There are no duplicate
    pairs, so the order is unique: two stable counting sorts (by target, then by source)
    give it in O(E).
    """
    count = len(edges)
    size = len(vertices) + 1
    edges = np.ascontiguousarray(edges, dtype=np.int32).reshape(-1, 2)
    indptr = np.zeros(size + 1, dtype=np.int64)
    key = np.empty(2 * count, dtype=np.int64)
    targets = np.empty(2 * count, dtype=np.int32)
    edge_of_arc = np.empty(2 * count, dtype=np.int64)
    reversed_ = np.empty(2 * count, dtype=np.bool_)
    reverse = np.empty(2 * count, dtype=np.int64)
    length = np.empty(2 * count)
    layout = _sorted_layout if _lexicographic(edges) else _counting_layout
    layout(edges, np.ascontiguousarray(vertices, dtype=np.float64), size, indptr, key,
           targets, edge_of_arc, reversed_, reverse, length)
    return indptr, key, targets, edge_of_arc, reversed_, reverse, length


@njit(nogil=True, cache=True)
def _lexicographic(edges):  # pragma: no cover - compiled
    """Whether every edge has i < j and the edges are in increasing (i, j) order."""
    for e in range(edges.shape[0]):
        if edges[e, 0] >= edges[e, 1]:
            return False
        if e and (edges[e - 1, 0] > edges[e, 0]
                  or (edges[e - 1, 0] == edges[e, 0] and edges[e - 1, 1] >= edges[e, 1])):
            return False
    return True


def _sorted_layout(edges, vertices, size, indptr, key, targets, edge_of_arc, reversed_,
                   reverse, length) -> None:
    """:func:`_counting_layout` for lexicographic edges (i < j), in one pass and without
    temporaries: row v holds first the arcs v -> i of edges (i, v), i < v, met in increasing
    i, then the arcs v -> j of edges (v, j) in increasing j, so each arc's place is a
    running cursor of its row. The places of the arcs j -> i are scattered, so the pass is
    bound by memory: two threads make it, each walking all edges and writing three of the
    six arrays (a 20k roadmap: 42 against 51 ms on average, and noisy)."""
    incoming = _row_counts(edges, size, indptr)
    arrays = (edges, vertices, size, indptr, incoming, key, targets, length, edge_of_arc,
              reversed_, reverse)
    in_parallel(partial(_place_arcs, *arrays, False), partial(_place_arcs, *arrays, True))


@njit(nogil=True, cache=True)
def _row_counts(edges, size, indptr):  # pragma: no cover - compiled
    """Fill ``indptr`` (size + 1,) with the row starts of lexicographic ``edges``; return
    each row's count of arcs v -> i from edges (i, v)."""
    incoming = np.zeros(size, dtype=np.int64)
    for e in range(edges.shape[0]):
        indptr[edges[e, 0] + 1] += 1
        indptr[edges[e, 1] + 1] += 1
        incoming[edges[e, 1]] += 1
    for v in range(size):
        indptr[v + 1] += indptr[v]
    return incoming


@njit(nogil=True, cache=True)
def _place_arcs(edges, vertices, size, indptr, incoming, key, targets, length, edge_of_arc,
                reversed_, reverse, ends):  # pragma: no cover - compiled
    """One half of :func:`_sorted_layout`'s pass: the keys, targets and lengths of the arcs
    (``ends``), or their edges, directions and reverses. Row v's arcs v -> i (from edges
    (i, v)) come first, then its arcs v -> j, each in edge order."""
    backward = indptr[:-1].copy()
    forward = backward + incoming
    for e in range(edges.shape[0]):
        i = edges[e, 0]
        j = edges[e, 1]
        here = forward[i]
        forward[i] += 1
        there = backward[j]
        backward[j] += 1
        if ends:
            metres = math.hypot(vertices[j, 0] - vertices[i, 0],
                                vertices[j, 1] - vertices[i, 1])
            key[here] = i * np.int64(size) + j
            key[there] = j * np.int64(size) + i
            targets[here] = j
            targets[there] = i
            length[here] = metres
            length[there] = metres
        else:
            edge_of_arc[here] = e
            edge_of_arc[there] = e
            reversed_[here] = False
            reversed_[there] = True
            reverse[here] = there
            reverse[there] = here


@njit(nogil=True, cache=True)
def _counting_layout(edges, vertices, size, indptr, key, targets, edge_of_arc, reversed_,
                     reverse, length):  # pragma: no cover - compiled
    """Fill the CSR arrays of :func:`_layout_arcs`. Arc ids: e is edges[e, 0] -> edges[e, 1],
    E + e the other way; every vertex has as many arcs in as out, so one degree count gives
    the row starts of both sorts."""
    count = edges.shape[0]
    for e in range(count):
        indptr[edges[e, 0] + 1] += 1
        indptr[edges[e, 1] + 1] += 1
    for v in range(size):
        indptr[v + 1] += indptr[v]
    # Sort 1: arc ids by target (stable in id order).
    cursor = indptr[:-1].copy()
    by_target = np.empty(2 * count, dtype=np.int64)
    for arc in range(2 * count):
        e = arc if arc < count else arc - count
        t = edges[e, 1] if arc < count else edges[e, 0]
        by_target[cursor[t]] = arc
        cursor[t] += 1
    # Sort 2: by source, stable, so each row's targets come out ascending.
    cursor[:] = indptr[:-1]
    position = np.empty(2 * count, dtype=np.int64)
    for k in range(2 * count):
        arc = by_target[k]
        forward = arc < count
        e = arc if forward else arc - count
        s = edges[e, 0] if forward else edges[e, 1]
        t = edges[e, 1] if forward else edges[e, 0]
        at = cursor[s]
        cursor[s] += 1
        position[arc] = at
        key[at] = s * np.int64(size) + t
        targets[at] = t
        edge_of_arc[at] = e
        reversed_[at] = not forward
        i = edges[e, 0]
        j = edges[e, 1]
        length[at] = math.hypot(vertices[j, 0] - vertices[i, 0], vertices[j, 1] - vertices[i, 1])
    for arc in range(2 * count):
        other = arc + count if arc < count else arc - count
        reverse[position[arc]] = position[other]


@dataclass(frozen=True, eq=False)
class ArcCosts:
    """Per-arc integrals of one cost model on one roadmap, aligned with the roadmap's arcs.

    objective (invasiveness + lambda * duration), invasiveness and duration (s), each (2E,);
    ``objective_transposed`` is the objective laid on the transposed graph (arc a carries the
    cost of its reverse), ready for cost-to-go trees. ``objective_per_metre`` is the arcs'
    total objective over their total length, the scale of the tie-break between objective
    and length (:mod:`core.cost.objective`).
    """

    roadmap: Roadmap
    model: CostModel
    objective: np.ndarray
    objective_transposed: np.ndarray
    invasiveness: np.ndarray
    duration: np.ndarray
    seconds: float
    objective_per_metre: float

    @property
    def nbytes(self) -> int:
        arrays = {id(a): a for a in (self.objective, self.objective_transposed,
                                      self.invasiveness, self.duration)}
        return int(sum(a.nbytes for a in arrays.values()))

    def weighting(self, objective: Objective) -> Weighting:
        """How ``objective`` weighs arcs, links and paths on this roadmap (ties by length for
        social plans, by the objective for naive ones)."""
        return weighting(objective, self.objective_per_metre)

    def weights(self, objective: Objective, transposed: bool = False) -> np.ndarray:
        """Search weights (2E,) of the arcs, or laid on the transposed graph (each arc
        carrying its reverse's weight) for cost-to-go trees."""
        cost = self.objective_transposed if transposed else self.objective
        return self.weighting(objective).combine(cost, self.roadmap.arc_length)


def integrate_arcs(
    roadmap: Roadmap, field_: CrowdField, model: CostModel, workers: int = 2,
    cancellation: Cancellation | None = None,
) -> ArcCosts:
    """Integrate every edge once (both directions from one pass) and lay the costs on arcs.

    Ranges of rows of about :data:`WORK_CHUNK` arcs are integrated on ``workers`` threads
    (the compiled integration releases the GIL), each writing both arcs of its edges
    straight into the result arrays; each edge's integral is independent of its range, so
    the result does not depend on the number of workers. Without a time weight the
    objective is the invasiveness, and the two share one array. ``cancellation`` is
    checked before each range (one compiled call), so a cancelled request stops within a
    range per thread.
    """
    began = time.perf_counter()
    arc_count = len(roadmap.arc_target)
    invasiveness = np.empty(arc_count)
    objective = invasiveness if model.time_weight == 0 else np.empty(arc_count)
    transposed = np.empty(arc_count)
    duration = np.empty(arc_count)
    rows = len(roadmap.indptr) - 1
    cuts = np.unique(np.concatenate([
        [0], np.searchsorted(roadmap.indptr, np.arange(0, arc_count, WORK_CHUNK), "right") - 1,
        [rows]]))
    ranges = list(zip(cuts[:-1].tolist(), cuts[1:].tolist()))

    def integrate(span: tuple[int, int]) -> None:
        if cancellation is not None:
            cancellation.check()
        integrate_arcs_into(field_, roadmap.vertices, roadmap.indptr, roadmap.arc_target,
                            roadmap.arc_reversed, roadmap.arc_reverse, span, model,
                            invasiveness, objective, transposed, duration)

    if workers > 1 and len(ranges) > 1:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(integrate, ranges))
    else:
        for span in ranges:
            integrate(span)
    for array in (objective, transposed, invasiveness, duration):
        array.setflags(write=False)
    total_length = float(roadmap.arc_length.sum())
    per_metre = float(objective.sum()) / total_length if total_length > 0 else 0.0
    return ArcCosts(roadmap, model, objective, transposed, invasiveness, duration,
                    time.perf_counter() - began, per_metre)


def warm_up_kernels() -> None:
    """Load (or compile, the first time) the compiled kernels of building, restoring and
    integrating roadmaps, with the argument types real builds use, on a 10 m x 10 m toy field.

    The first call of any numba function in a process costs about 1 s on a slow machine even
    from the on-disk cache, so a service calls this once at start-up rather than charging it
    to the first cold plan. Takes a few milliseconds once loaded.
    """
    import shapely  # noqa: PLC0415 - only for the toy obstacle

    from core.field.crowd import uniform_field  # noqa: PLC0415

    toy = uniform_field((0.0, 0.0, 10.0, 10.0), 1.0, (0.5, 0.0), 0.25,
                        obstacles=[shapely.box(4.0, 4.0, 6.0, 6.0)])
    built = build_roadmap(toy, RoadmapParams(samples=60))
    restore_roadmap(toy, built.params, built.vertices, built.edges[::-1])  # unsorted layout
    for model in (CostModel(), CostModel(max_speed=1.5, time_weight=0.5)):
        integrate_arcs(built, toy, model, workers=1)
    # Segment integrals of fresh and of read-only (cached) point arrays: two specialisations.
    ends = np.take(built.vertices, built.edges[:4], axis=0)
    integrate_segments(toy, ends[:, 0], ends[:, 1], CostModel())
    integrate_segments(toy, built.vertices[:4], built.vertices[4:8], CostModel())
