"""Free space: the field's bounds minus its obstacles inflated by the robot's clearance.

Point membership and segment validity are vectorised. Segment checks first use a cheap exact
filter (the two discs of obstacle-free radius around the endpoints cover the segment when
their radii add up to more than its length) and fall back to shapely's predicates on a
prepared geometry only for the few segments near an obstacle.

Fields with many obstacle vertices (above :data:`INDEX_COORDINATES`) answer distances,
containment and segment crossings through an :class:`ObstacleIndex`, an STRtree of small
pieces of the obstacles, so a sample or an edge costs the obstacles near it whatever their
number; the answers are GEOS's own, the same as against the whole union.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from functools import cached_property, partial

import numpy as np
import shapely
from numba import njit
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from core.compute.threads import in_parallel
from core.errors import (
    BlockedPointError,
    InvalidFieldError,
    InvalidParameterError,
    OutOfBoundsError,
)
from core.field.crowd import Bounds, CrowdField

#: Memory of one GEOS copy of the obstacles, prepared (measured: 36 B per coordinate for a
#: 200,000-vertex obstacle set), and the number of per-thread copies a budget counts.
PREPARED_BYTES_PER_COORDINATE = 40
BUDGETED_COPIES = 4

#: Memory of one thread's :class:`ObstacleIndex`, a coordinate (measured from RSS over
#: repeated builds: 110-115 B for the 228,000 coordinates of 39,000 scattered pentagons,
#: 76-100 B for the 2.35M of the same grown by 0.1 m).
INDEX_BYTES_PER_COORDINATE = 120

#: How much further than a clearance limit :meth:`FreeSpace.distance_up_to` grows the
#: obstacles: a buffer's arcs are chords, 8 per quarter circle (shapely's default), inside
#: the true offset by r (1 - cos(pi / 32)) < 0.5 % of r, and GEOS may simplify the input by
#: up to 1 % of r; 5 % more covers both.
ZONE_MARGIN = 1.05


#: Most obstacle boundary edges for which :meth:`FreeSpace.segment_free` scans the edges
#: near a segment in compiled code rather than asking GEOS (whose prepared index wins on
#: large boundaries).
COMPILED_EDGES = 4096

#: A segment tested in compiled code must stay this far (m) from every inflated obstacle:
#: far above the rounding of the distance arithmetic (a segment through two obstacle
#: corners computes a distance of about 1e-17, not 0), far below anything a robot could
#: measure.
CLEARANCE_MARGIN = 1e-9


#: Obstacle coordinates above which point distances and containment go through a spatial
#: index of the obstacles' parts and boundary pieces (:class:`ObstacleIndex`) instead of one
#: GEOS call against the whole union, whose cost per point grows with every vertex.
INDEX_COORDINATES = 1024

#: Most boundary edges in one piece of the index: a point's exact distance costs the few
#: pieces near it, each at most this many edges, however many vertices an obstacle has;
#: an obstacle with no more is its own piece.
PIECE_EDGES = 96

#: Obstacles above which the union is formed per cluster of overlapping obstacles (found
#: with a tree) rather than by one union of all, whose overlay took 6.7 s for 39,000
#: pentagons (13.5 s buffered) where the clusters' unions take well under a second.
CLUSTER_UNION_OBSTACLES = 64


#: Least area (m^2) of a field's bounds. Far below any venue (bounds 1e-9 m a side enclose
#: 1e-18 m^2, and plan as well as any), far above where floating point loses an area: the
#: product of two sides 1e-160 m long is subnormal and 1e-300 m ones give 0.0, so the free
#: area, the share of the bounds that is free and r_n come out zero or wrong.
MIN_AREA = 1e-200


def check_area(bounds: Bounds) -> None:
    """Refuse (``InvalidFieldError`` naming ``bounds``) bounds whose area is below
    :data:`MIN_AREA`: nothing can be sampled or planned in them (every build used to blame
    the clearance for the missing free space)."""
    width, height = bounds.xmax - bounds.xmin, bounds.ymax - bounds.ymin
    area = width * height
    if not area >= MIN_AREA:
        raise InvalidFieldError(
            f"the bounds {list(bounds)} are {width:.3g} m x {height:.3g} m, an area of "
            f"{area:.3g} m^2, below the {MIN_AREA:g} m^2 a field needs (smaller areas are "
            "lost to floating point rounding); give bounds that enclose the venue, in metres",
            parameter="bounds", bounds=list(bounds))


def inflated_union(obstacles: Sequence[shapely.Geometry], clearance: float,
                   box: shapely.Polygon) -> shapely.Geometry:
    """The obstacles (polygons, m) grown by ``clearance`` (m) and united, clipped to ``box``.

    Up to :data:`CLUSTER_UNION_OBSTACLES` obstacles it is one GEOS union of all. Above, a
    tree finds which grown obstacles touch; each cluster of touching ones is united on its
    own (most obstacles of a scattered field touch none and are kept as they are) and only
    the parts that reach past ``box`` are clipped. Same point set either way; the vertices
    differ at most by where GEOS rounds the crossing of two edges.
    """
    if not len(obstacles):
        return shapely.Polygon()
    grown = np.asarray(obstacles, dtype=object)
    if clearance > 0:
        # 16 segments a quarter circle: what Polygon.buffer makes (shapely.buffer's own
        # default is 8), so the inflated obstacles are the ones they always were.
        grown = shapely.buffer(grown, clearance, quad_segs=16)
    if len(grown) <= CLUSTER_UNION_OBSTACLES:
        return shapely.union_all(grown).intersection(box)
    parts = _flat_parts(_cluster_unions(grown))
    lo, hi = shapely.bounds(parts)[:, :2], shapely.bounds(parts)[:, 2:]
    b = np.asarray(box.bounds)
    within = (lo >= b[:2]).all(axis=1) & (hi <= b[2:]).all(axis=1)
    clipped = _flat_parts(shapely.intersection(parts[~within], box))
    parts = np.concatenate([parts[within], clipped])
    parts = parts[~shapely.is_empty(parts)]
    if len(parts) == 0:
        return shapely.Polygon()
    if len(parts) == 1:
        return parts[0]
    if (shapely.get_type_id(parts) == 3).all():
        return shapely.multipolygons(parts)
    return shapely.geometrycollections(parts)


def _cluster_unions(grown: np.ndarray) -> np.ndarray:
    """One geometry per cluster of touching polygons ``grown`` (the transitive closure of
    GEOS's intersects): a cluster of one is its polygon, a larger one their union. Clusters
    are united in batches of similar size (one padded GEOS call a batch), not one by one."""
    first, second = shapely.STRtree(grown).query(grown, predicate="intersects")
    count = len(grown)
    touching = coo_matrix((np.ones(len(first), dtype=np.int8), (first, second)),
                          shape=(count, count))
    _, label = connected_components(touching, directed=False)
    order = np.argsort(label, kind="stable")
    sizes = np.bincount(label)
    starts = np.cumsum(sizes) - sizes
    out = np.empty(len(sizes), dtype=object)
    single = sizes == 1
    out[single] = grown[order[starts[single]]]
    # Batches by the power of two just above the cluster's size: padding stays under half.
    width = np.where(single, 0, 2 ** np.ceil(np.log2(np.maximum(sizes, 1)))).astype(np.int64)
    for w in np.unique(width[width > 0]):  # a few dozen batches at most, not per cluster
        clusters = np.flatnonzero(width == w)
        slot = np.arange(w)[None, :]
        member = starts[clusters][:, None] + slot
        present = slot < sizes[clusters][:, None]
        table = np.full((len(clusters), w), None, dtype=object)
        table[present] = grown[order[member[present]]]
        out[clusters] = shapely.union_all(table, axis=1)
    return out


def _flat_parts(geometries) -> np.ndarray:
    """The single polygons, lines and points of ``geometries``, multi-part ones split."""
    parts = shapely.get_parts(geometries)
    while len(parts) and (shapely.get_type_id(parts) >= 4).any():
        parts = shapely.get_parts(parts)
    return parts


class ObstacleIndex:
    """An STRtree over the inflated obstacles cut into pieces of at most :data:`PIECE_EDGES`
    boundary edges, so that a point's distance or containment, or a segment's crossing,
    costs the few pieces near it rather than every vertex. An obstacle that small is its
    own piece (the scattered many-obstacle case: one tree entry an obstacle, about 0.7 KB
    of memory); a larger one is cut into boundary runs and also kept whole, prepared, in a
    second tree for point-in-polygon tests. Built from one geometry; not shared between
    threads (GEOS prepares lazily)."""

    def __init__(self, blocked: shapely.Geometry) -> None:
        parts = _flat_parts(blocked)
        self.pieces, self.whole, self.edges, self.piece_edges, large = _boundary_pieces(parts)
        self.piece_tree = shapely.STRtree(self.pieces)
        self.large = parts[large]
        shapely.prepare(self.large)
        self.large_tree = shapely.STRtree(self.large) if len(self.large) else None
        #: Whether every piece is made of polygon edges (what the compiled segment test
        #: reads); a clip that left a line or a point sends segments to GEOS.
        self.polygonal = len(self.piece_edges) == len(self.pieces)

    def touching(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(N,) bool: whether each point (x, y) m touches an obstacle (inside or on its
        boundary): GEOS's intersects on the candidates whose box holds the point, the
        small obstacles themselves and the large ones prepared."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        out = np.zeros(len(x), dtype=bool)
        if len(x) == 0:
            return out
        points = shapely.points(x, y)
        which, piece = self.piece_tree.query(points)
        keep = self.whole[piece]
        which, piece = which[keep], piece[keep]
        out[which[shapely.intersects_xy(self.pieces[piece], x[which], y[which])]] = True
        out |= self._in_large(points, x, y)
        return out

    def _in_large(self, points, x, y) -> np.ndarray:
        out = np.zeros(len(x), dtype=bool)
        if self.large_tree is not None:
            which, part = self.large_tree.query(points)
            out[which[shapely.intersects_xy(self.large[part], x[which], y[which])]] = True
        return out

    def distance(self, points: np.ndarray, limit: float = math.inf) -> np.ndarray:
        """(N,) min(distance to the nearest obstacle, ``limit``) in metres of each point
        (N, 2) m: the least distance to the pieces near it (GEOS's own point-to-edge
        distances, 0 inside a small obstacle), and 0 inside a large one."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(points), float(limit))
        if len(points) == 0 or limit <= 0:  # distances are >= 0: all of them capped
            return out
        geometries = shapely.points(points)
        (which, _), found = self.piece_tree.query_nearest(
            geometries, max_distance=limit if np.isfinite(limit) else None,
            return_distance=True, all_matches=False)
        out[which] = np.minimum(found, limit)
        out[self._in_large(geometries, points[:, 0], points[:, 1])] = 0.0
        return out

    def segment_distance(self, lines: np.ndarray) -> np.ndarray:
        """(E,) distance in metres from each two-point linestring to the nearest obstacle:
        the least distance to the pieces near it (0 where it meets one), and 0 for a line
        inside a large obstacle, which its first point tells."""
        (which, _), found = self.piece_tree.query_nearest(lines, return_distance=True,
                                                          all_matches=False)
        out = np.full(len(lines), np.inf)
        out[which] = found
        if self.large_tree is not None:
            x, y = shapely.get_coordinates(shapely.get_point(lines, 0)).T
            out[self._in_large(shapely.points(x, y), x, y)] = 0.0
        return out

    def crossing(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """(E,) int8 for segments starts[k] -> ends[k] (E, 2) m: 1 where the segment
        touches an obstacle's boundary, 0 where it certainly does not, -1 where rounding
        could decide (an orientation too close to 0 to certify: a segment through a vertex
        or along an edge), left to GEOS. Only the pieces whose box meets the segment's are
        tested, in compiled code with exact-sign orientations; a segment inside an
        obstacle touches no boundary (the caller tests an end for that)."""
        out = np.zeros(len(starts), dtype=np.int8)
        if len(starts) == 0:
            return out
        lines = shapely.linestrings(np.stack([starts, ends], axis=1))
        which, piece = self.piece_tree.query(lines)
        _cross_pieces(np.ascontiguousarray(starts), np.ascontiguousarray(ends),
                      which, piece, self.piece_edges, self.edges, out)
        return out


def _boundary_pieces(
        parts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The index's pieces of the single parts (polygons, lines, points): a polygon of at
    most :data:`PIECE_EDGES` edges (holes' included) is one piece, itself; a larger one's
    rings are cut into linestrings of at most that many consecutive edges (each keeping
    its direction); a line or a point (what a clip to the bounds may leave) is itself.
    Returns the pieces, which of them are whole parts (bool), the polygon pieces' edges
    (E, 4) [x0, y0, x1, y1] m with each one's edge range (P, 2), and which parts are
    large (bool), in the order of ``parts``."""
    polygon = np.flatnonzero(shapely.get_type_id(parts) == 3)
    rings, ring_part = shapely.get_rings(parts[polygon], return_index=True)
    coords, ring = shapely.get_coordinates(rings, return_index=True)
    same = ring[1:] == ring[:-1]  # consecutive vertices of one ring make an edge
    edges = np.ascontiguousarray(np.column_stack([coords[:-1][same], coords[1:][same]]))
    edge_ring = ring[:-1][same]
    edge_part = ring_part[edge_ring]
    per_part = np.bincount(edge_part, minlength=len(polygon))
    large = per_part > PIECE_EDGES
    ring_edges = np.bincount(edge_ring, minlength=len(rings))
    rank = np.arange(len(edges)) - (np.cumsum(ring_edges) - ring_edges)[edge_ring]
    # A piece starts at a new part, and within a large part at each ring's every
    # PIECE_EDGES-th edge.
    starts = np.ones(len(edges), dtype=bool)
    starts[1:] = edge_part[1:] != edge_part[:-1]
    starts |= large[edge_part] & (rank % PIECE_EDGES == 0)
    first = np.flatnonzero(starts)
    stop = np.append(first[1:], len(edges))
    ranges = np.column_stack([first, stop]).astype(np.int64)
    piece_part = edge_part[first]
    pieces = np.empty(len(first), dtype=object)
    whole = ~large[piece_part]
    pieces[whole] = parts[polygon[piece_part[whole]]]
    runs = np.flatnonzero(~whole)
    if len(runs):
        # Each run's vertices: its edges' starts, then its last edge's end.
        count = stop[runs] - first[runs]
        at = np.repeat(first[runs], count) + np.arange(count.sum()) - np.repeat(
            np.cumsum(count) - count, count)
        xy = np.concatenate([edges[at, :2], edges[stop[runs] - 1, 2:]])
        which = np.concatenate([np.repeat(np.arange(len(runs)), count),
                                np.arange(len(runs))])
        order = np.argsort(which, kind="stable")  # the end after the starts, run by run
        pieces[runs] = shapely.linestrings(xy[order], indices=which[order])
    others = np.setdiff1d(np.arange(len(parts)), polygon)
    large_parts = np.zeros(len(parts), dtype=bool)
    large_parts[polygon[large]] = True
    return (np.concatenate([pieces, parts[others]]),
            np.concatenate([whole, np.ones(len(others), dtype=bool)]), edges, ranges,
            large_parts)


class FreeSpace:
    """Where the robot's centre may be: inside the bounds and off every inflated obstacle."""

    def __init__(self, field: CrowdField, clearance: float = 0.0) -> None:
        if not np.isfinite(clearance) or clearance < 0:
            raise InvalidParameterError(
                f"clearance must be a finite radius >= 0 m, got {clearance}", parameter="clearance"
            )
        check_area(field.bounds)
        self.bounds: Bounds = field.bounds
        self.clearance = float(clearance)
        box = shapely.box(*field.bounds)
        blocked = inflated_union(field.obstacles, self.clearance, box)
        self._shape = blocked
        self._wkb = shapely.to_wkb(blocked)
        self._local = threading.local()
        self.has_obstacles = not blocked.is_empty
        self.indexed = bool(shapely.get_num_coordinates(blocked) > INDEX_COORDINATES)
        self.area = float(box.area - blocked.area)

    @property
    def nbytes(self) -> int:
        """Estimated memory (bytes) of the obstacle geometry: its WKB, the shared copy and
        up to :data:`BUDGETED_COPIES` per-thread prepared copies, and as many indexes if
        the obstacles are indexed."""
        coordinates = int(shapely.get_num_coordinates(self._shape))
        index = INDEX_BYTES_PER_COORDINATE * BUDGETED_COPIES * coordinates if self.indexed else 0
        return len(self._wkb) + PREPARED_BYTES_PER_COORDINATE * coordinates * (
            1 + BUDGETED_COPIES) + index

    @property
    def blocked(self) -> shapely.Geometry:
        """The inflated obstacles (clipped to the bounds) as a prepared geometry.

        GEOS prepared geometries are not thread-safe and shapely releases the GIL in its
        predicates, so each thread gets its own exact copy: a roadmap shared by concurrent
        requests must never have two threads inside one prepared geometry.
        """
        geometry = getattr(self._local, "geometry", None)
        if geometry is None:
            geometry = shapely.from_wkb(self._wkb)
            if not geometry.is_empty:
                shapely.prepare(geometry)
            self._local.geometry = geometry
        return geometry

    @property
    def index(self) -> ObstacleIndex:
        """This thread's :class:`ObstacleIndex` of the inflated obstacles, built on first use
        from its own copy of them (what :attr:`blocked` says of prepared geometries holds
        for the index's prepared parts)."""
        index = getattr(self._local, "index", None)
        if index is None:
            index = self._local.index = ObstacleIndex(self.blocked)
        return index

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: whether each point (N, 2) in metres is free (bounds inclusive)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        x, y = points[:, 0], points[:, 1]
        b = self.bounds
        inside = (x >= b.xmin) & (x <= b.xmax) & (y >= b.ymin) & (y <= b.ymax)
        if self.has_obstacles and inside.any():
            # Indexed, a point costs the parts near it (2 us on 39,000 obstacles, against 14
            # for the whole prepared union, whose point locator grows with its edges).
            touching = self.index.touching if self.indexed else partial(
                shapely.intersects_xy, self.blocked)
            inside[inside] = ~touching(x[inside], y[inside])
        return inside

    def distance_to_obstacles(self, points: np.ndarray) -> np.ndarray:
        """(N,) distance in metres from each point to the nearest inflated obstacle (inf if none)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if not self.has_obstacles:
            return np.full(len(points), np.inf)
        if self.indexed:
            return self.index.distance(points)
        return shapely.distance(self.blocked, shapely.points(points))

    def distance_to_segments(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(E,) distance in metres from each segment a[k] -> b[k] (E, 2) m to the nearest
        inflated obstacle (0 if it meets one, inf if there are none): GEOS's distance to
        the union, through the index when the obstacles are indexed."""
        a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
        if not self.has_obstacles:
            return np.full(len(a), np.inf)
        lines = shapely.linestrings(np.stack([a, b], axis=1))
        if self.indexed:
            return self.index.segment_distance(lines)
        return shapely.distance(self.blocked, lines)

    def distance_up_to(self, points: np.ndarray, limit: float) -> np.ndarray:
        """(N,) min(distance to the nearest inflated obstacle, ``limit``) in metres, for
        free points (N, 2).

        What a disc filter of segments no longer than ``limit`` needs, much cheaper than
        :meth:`distance_to_obstacles` for all points: a point outside the obstacles grown by
        :data:`ZONE_MARGIN` x ``limit`` is at least ``limit`` away (the buffer's chords and
        simplification lose under 2 % of the radius), so only the few points inside that zone
        get an exact distance. Obstacles with more coordinates than there are points (whose
        buffer costs more than it saves) get exact distances throughout.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        limit = float(limit)
        out = np.full(len(points), limit)
        if not self.has_obstacles or len(points) == 0:
            return out
        if self.indexed:
            return self.index.distance(points, limit)
        if shapely.get_num_coordinates(self._shape) > len(points) or not np.isfinite(limit):
            return np.minimum(self.distance_to_obstacles(points), limit)
        zone = shapely.buffer(self.blocked, ZONE_MARGIN * limit)
        shapely.prepare(zone)  # this call's own copy: nothing shared between threads
        near = np.flatnonzero(shapely.intersects_xy(zone, points[:, 0], points[:, 1]))
        out[near] = np.minimum(self.distance_to_obstacles(points[near]), limit)
        return out

    def segments_free(
        self,
        a: np.ndarray,
        b: np.ndarray,
        clear_a: np.ndarray | None = None,
        clear_b: np.ndarray | None = None,
    ) -> np.ndarray:
        """(E,) bool: whether each segment a[k] -> b[k] (E, 2) avoids every inflated obstacle.

        Endpoints are assumed to lie in the (convex) bounds. ``clear_a`` / ``clear_b`` are the
        endpoints' distances to the obstacles if already known (saves recomputing them).
        """
        a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
        b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
        free = np.ones(len(a), dtype=bool)
        if not self.has_obstacles or len(a) == 0:
            return free
        if clear_a is None:
            clear_a = self.distance_to_obstacles(a)
        if clear_b is None:
            clear_b = self.distance_to_obstacles(b)
        length = np.hypot(*(b - a).T)
        unsure = clear_a + clear_b <= length
        if unsure.any():
            free[unsure] = ~self._segments_blocked(a[unsure], b[unsure], clear_a[unsure])
        return free

    def _segments_blocked(self, starts: np.ndarray, ends: np.ndarray,
                          start_clear: np.ndarray) -> np.ndarray:
        """(E,) bool: whether each segment starts[k] -> ends[k] (E, 2) m touches an inflated
        obstacle, GEOS's intersects with the union. Indexed, only the boundary pieces near a
        segment are tested (:meth:`ObstacleIndex.crossing`: about 1 us a segment on 39,000
        obstacles, where GEOS's prepared union took 14-22 us), GEOS deciding where rounding could; a segment touching no
        boundary is blocked only if it lies inside an obstacle, which its start tells
        unless its distance ``start_clear`` (m, a lower bound) is already positive."""
        starts = np.ascontiguousarray(starts, dtype=np.float64).reshape(-1, 2)
        ends = np.ascontiguousarray(ends, dtype=np.float64).reshape(-1, 2)
        if not (self.indexed and self.index.polygonal):
            return shapely.intersects(self.blocked,
                                      shapely.linestrings(np.stack([starts, ends], axis=1)))
        state = self.index.crossing(starts, ends)
        blocked = state == 1
        unsure = np.flatnonzero(state == -1)
        if len(unsure):
            blocked[unsure] = shapely.intersects(self.blocked, shapely.linestrings(
                np.stack([starts[unsure], ends[unsure]], axis=1)))
        maybe_inside = np.flatnonzero((state == 0) & ~(np.asarray(start_clear) > 0))
        if len(maybe_inside):
            blocked[maybe_inside] = self.index.touching(starts[maybe_inside, 0],
                                                        starts[maybe_inside, 1])
        return blocked

    @cached_property
    def boundary(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The inflated obstacles' boundary as compiled segment tests take it
        (:func:`segment_clearance`): edges (E, 4) [x0, y0, x1, y1] in metres, each ring's
        edge range (R, 2) and bounding box (R, 4); computed once."""
        if not self.has_obstacles:
            return np.zeros((0, 4)), np.zeros((0, 2), np.int64), np.zeros((0, 4))
        rings = shapely.get_rings(shapely.get_parts(self.blocked))
        coords, which = shapely.get_coordinates(rings, return_index=True)
        same = which[1:] == which[:-1]  # consecutive vertices of one ring make an edge
        edges = np.column_stack([coords[:-1][same], coords[1:][same]])
        counts = np.bincount(which[:-1][same], minlength=len(rings))
        stop = np.cumsum(counts)
        ranges = np.column_stack([stop - counts, stop]).astype(np.int64)
        return (np.ascontiguousarray(edges), ranges,
                np.ascontiguousarray(shapely.bounds(rings)))

    def segment_free(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether the one segment a -> b (2,) m between free points avoids every inflated
        obstacle: the answer of :meth:`segments_free` for a single query's straight
        segment, without the batch's array work. Up to :data:`COMPILED_EDGES` boundary
        edges it is one compiled pass over the edges near the segment (a segment between
        free points is blocked where it comes within :data:`CLEARANCE_MARGIN` of the
        boundary, so it errs only on the side of safety), else one prepared-geometry test."""
        if not self.has_obstacles:
            return True
        edges, rings, boxes = self.boundary
        if len(edges) <= COMPILED_EDGES:
            return segment_clearance(float(a[0]), float(a[1]), float(b[0]), float(b[1]), edges,
                                     rings, boxes, 2.0 * CLEARANCE_MARGIN) > CLEARANCE_MARGIN
        if self.indexed:
            return not self._segments_blocked(np.asarray(a)[None], np.asarray(b)[None],
                                              np.zeros(1))[0]
        return not shapely.intersects(self.blocked, shapely.linestrings(np.stack([a, b])))

    def pairs_free(
        self, points: np.ndarray, pairs: np.ndarray, clearance: np.ndarray | None = None
    ) -> np.ndarray:
        """(E,) bool: whether each segment points[pairs[k, 0]] -> points[pairs[k, 1]] avoids
        every inflated obstacle; the same answers as :meth:`segments_free` on the gathered
        endpoints.

        points (n, 2) m in the bounds, pairs (E, 2) indices, ``clearance`` (n,) the points'
        distances to the obstacles if known. The disc filter runs compiled over the index
        pairs, so only the few segments it cannot accept are gathered and tested by shapely.
        """
        points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
        free = np.ones(len(pairs), dtype=bool)
        if not self.has_obstacles or len(pairs) == 0:
            return free
        if clearance is None:
            clearance = self.distance_to_obstacles(points)
        clearance = np.ascontiguousarray(clearance, dtype=np.float64)
        unsure = np.flatnonzero(_discs_leave_uncovered(points, pairs, clearance))
        if len(unsure):
            ends = np.take(points, np.take(pairs, unsure, axis=0), axis=0)  # (U, 2, 2)
            free[unsure] = ~self._segments_blocked(
                ends[:, 0], ends[:, 1], np.take(clearance, np.take(pairs[:, 0], unsure)))
        return free

    def star_free(self, point: np.ndarray, clear_point: float, points: np.ndarray,
                  indices: np.ndarray, clearance: np.ndarray) -> np.ndarray:
        """(K,) bool: whether each segment point -> points[indices[k]] avoids every inflated
        obstacle; the answers of :meth:`segments_free` for one point's segments to many.

        ``point`` (2,) m and ``points`` (n, 2) m in the bounds, ``clear_point`` a lower bound
        of the point's distance to the obstacles (:meth:`point_clearance`) and ``clearance``
        (n,) the points' distances. The disc filter runs compiled over the indices, so only
        the few segments it cannot accept are gathered and tested by shapely."""
        indices = np.asarray(indices, dtype=np.int64)
        free = np.ones(len(indices), dtype=bool)
        if not self.has_obstacles or len(indices) == 0:
            return free
        px, py = float(point[0]), float(point[1])
        unsure = np.flatnonzero(_star_leaves_uncovered(px, py, float(clear_point), points,
                                                       indices, clearance))
        if len(unsure):
            ends = np.take(points, np.take(indices, unsure), axis=0)
            starts = np.broadcast_to(np.array([px, py]), ends.shape)
            free[unsure] = ~self._segments_blocked(starts, ends,
                                                   np.full(len(ends), float(clear_point)))
        return free

    def point_clearance(self, point: np.ndarray) -> float:
        """A lower bound (m) of the free ``point``'s (2,) distance to the nearest inflated
        obstacle, within :data:`CLEARANCE_MARGIN` of it (inf if there are none): up to
        :data:`COMPILED_EDGES` boundary edges, one compiled pass over the edges, less the
        margin for the rounding of its arithmetic; else GEOS's distance. What a disc filter
        (:meth:`star_free`) needs, without GEOS's call for one point."""
        if not self.has_obstacles:
            return math.inf
        edges, rings, boxes = self.boundary
        if self._polygonal and len(edges) <= COMPILED_EDGES:
            x, y = float(point[0]), float(point[1])
            found = segment_clearance(x, y, x, y, edges, rings, boxes, math.inf)
            return max(found - CLEARANCE_MARGIN, 0.0)
        return float(self.distance_to_obstacles(np.asarray(point)[None])[0])

    def check_point(self, point: np.ndarray, parameter: str) -> np.ndarray:
        """Return the point as a (2,) array, or raise OutOfBounds/BlockedPoint naming it."""
        p = np.asarray(point, dtype=np.float64).reshape(-1)
        # Python floats from here: numpy scalars compare slowly.
        x, y = (float(p[0]), float(p[1])) if p.shape == (2,) else (math.nan, math.nan)
        if not (math.isfinite(x) and math.isfinite(y)):
            raise InvalidParameterError(f"{parameter} must be a finite point [x, y] in metres",
                                        parameter=parameter)
        b = self.bounds
        if not (b.xmin <= x <= b.xmax and b.ymin <= y <= b.ymax):
            raise OutOfBoundsError(
                f"{parameter} ({x:g}, {y:g}) is outside the field's bounds "
                f"[{b.xmin:g}, {b.ymin:g}, {b.xmax:g}, {b.ymax:g}]; move it inside",
                parameter=parameter, point=p.tolist(), bounds=list(b),
            )
        # Inside the bounds already: only the obstacles can block it.
        if self.has_obstacles and self._point_blocked(x, y):
            raise BlockedPointError(
                f"{parameter} ({x:g}, {y:g}) lies inside an obstacle (inflated by the "
                f"clearance {self.clearance:g} m); move it into free space",
                parameter=parameter, point=p.tolist(), clearance=self.clearance,
            )
        return p

    @cached_property
    def _polygonal(self) -> bool:
        """Whether the inflated obstacles are polygons only (what the compiled point test's
        ring parity assumes), not a collection that kept a line or a point."""
        return shapely.get_type_id(self._shape) in (3, 6)  # Polygon, MultiPolygon

    def _point_blocked(self, x: float, y: float) -> bool:
        """Whether the point (x, y) m touches an inflated obstacle (inside it or on its
        boundary), as GEOS's intersects answers. Up to :data:`COMPILED_EDGES` boundary edges
        and away from the boundary it is decided by a compiled ring-parity scan (amid a warm
        plan's other work the whole point check took 15 against 27 us with the GEOS call);
        within :data:`CLEARANCE_MARGIN` of an edge, where rounding could decide, GEOS
        decides."""
        edges, rings, boxes = self.boundary
        if self._polygonal and len(edges) <= COMPILED_EDGES:
            side = point_side(x, y, edges, rings, boxes, CLEARANCE_MARGIN)
            if side >= 0:
                return side == 1
        if self.indexed:
            return bool(self.index.touching(np.array([x]), np.array([y]))[0])
        return bool(shapely.intersects_xy(self.blocked, x, y))


@njit(nogil=True, cache=True, error_model="numpy")
def point_side(px, py, edges, rings, ring_boxes, margin):  # pragma: no cover - compiled
    """1 if the point lies inside the rings (an odd number of them encloses it: inside a
    polygon and not in one of its holes), 0 if outside, -1 if it is within ``margin`` m of
    an edge. Rings whose box, grown by ``margin``, does not hold the point are skipped: they
    neither enclose it nor come near it."""
    inside = False
    for r in range(rings.shape[0]):
        if not (ring_boxes[r, 0] - margin <= px <= ring_boxes[r, 2] + margin
                and ring_boxes[r, 1] - margin <= py <= ring_boxes[r, 3] + margin):
            continue
        for e in range(rings[r, 0], rings[r, 1]):
            cx, cy, ex, ey = edges[e, 0], edges[e, 1], edges[e, 2], edges[e, 3]
            if _point_segment_distance(px, py, cx, cy, ex, ey) <= margin:
                return -1
            # A horizontal ray to the right crosses this edge (half-open in y, so a vertex
            # on the ray's line counts once).
            if (cy > py) != (ey > py) and px < cx + (py - cy) * (ex - cx) / (ey - cy):
                inside = not inside
    return 1 if inside else 0


#: Relative error bound of a 2-D orientation determinant computed in doubles (Shewchuk's
#: ccwerrboundA, (3 + 16 eps) eps, rounded up): beyond it the computed sign is the true one.
ORIENTATION_BOUND = 3.3306690738754716e-16 * (1 + 1e-6)


@njit(nogil=True, cache=True, inline="always")
def _orientation(ax, ay, bx, by, cx, cy):
    """+1 / -1 if c is certainly left / right of a -> b, 0 if rounding could decide."""
    left = (bx - ax) * (cy - ay)
    right = (by - ay) * (cx - ax)
    det = left - right
    # The absolute floor covers products that lose relative precision near underflow.
    bound = ORIENTATION_BOUND * (abs(left) + abs(right)) + 1e-300
    if det > bound:
        return 1
    if det < -bound:
        return -1
    return 0


@njit(nogil=True, cache=True)
def _cross_pieces(starts, ends, which, piece, piece_edges, edges,
                  out):  # pragma: no cover - compiled
    """:meth:`ObstacleIndex.crossing` for the candidate pairs (segment which[k], boundary
    piece piece[k]), into ``out`` (zeros on entry): closed segments meet iff their boxes
    overlap (an exact comparison) and, all four orientations being certain and non-zero,
    each segment's ends lie on opposite sides of the other."""
    for k in range(which.shape[0]):
        s = which[k]
        if out[s] == 1:
            continue
        ax, ay, bx, by = starts[s, 0], starts[s, 1], ends[s, 0], ends[s, 1]
        lox, hix, loy, hiy = min(ax, bx), max(ax, bx), min(ay, by), max(ay, by)
        for e in range(piece_edges[piece[k], 0], piece_edges[piece[k], 1]):
            cx, cy, dx, dy = edges[e, 0], edges[e, 1], edges[e, 2], edges[e, 3]
            if (max(cx, dx) < lox or min(cx, dx) > hix or max(cy, dy) < loy
                    or min(cy, dy) > hiy):
                continue
            o1 = _orientation(ax, ay, bx, by, cx, cy)
            o2 = _orientation(ax, ay, bx, by, dx, dy)
            o3 = _orientation(cx, cy, dx, dy, ax, ay)
            o4 = _orientation(cx, cy, dx, dy, bx, by)
            if o1 == 0 or o2 == 0 or o3 == 0 or o4 == 0:
                out[s] = -1
            elif o1 != o2 and o3 != o4:
                out[s] = 1
                break


def _discs_leave_uncovered(points: np.ndarray, pairs: np.ndarray,
                           clearance: np.ndarray) -> np.ndarray:
    """(E,) bool: segments that the endpoints' obstacle-free discs do not cover (their radii
    add up to no more than the length), the test of :meth:`FreeSpace.segments_free`; a
    roadmap's many pairs on two threads, half each."""
    out = np.empty(pairs.shape[0], dtype=np.bool_)
    half = len(pairs) // 2
    if half < PARALLEL_PAIRS:
        _cover_test(points, pairs, clearance, 0, len(pairs), out)
        return out
    in_parallel(partial(_cover_test, points, pairs, clearance, 0, half, out),
                partial(_cover_test, points, pairs, clearance, half, len(pairs), out))
    return out


#: Pairs per thread below which the disc test runs on one thread (starting one costs more).
PARALLEL_PAIRS = 50_000


@njit(nogil=True, cache=True)
def _cover_test(points, pairs, clearance, lo, hi, out):  # pragma: no cover - compiled
    """:func:`_discs_leave_uncovered` for pairs lo <= k < hi, into ``out``."""
    for k in range(lo, hi):
        i = pairs[k, 0]
        j = pairs[k, 1]
        length = math.hypot(points[j, 0] - points[i, 0], points[j, 1] - points[i, 1])
        out[k] = clearance[i] + clearance[j] <= length


@njit(nogil=True, cache=True)
def _star_leaves_uncovered(px, py, clear_point, points, indices,
                           clearance):  # pragma: no cover - compiled
    """(K,) bool: segments (px, py) -> points[indices[k]] that the two ends' obstacle-free
    discs do not cover (:func:`_cover_test`'s test, for one point's segments)."""
    out = np.empty(indices.shape[0], dtype=np.bool_)
    for k in range(indices.shape[0]):
        j = indices[k]
        length = math.hypot(points[j, 0] - px, points[j, 1] - py)
        out[k] = clear_point + clearance[j] <= length
    return out


@njit(nogil=True, cache=True, inline="always", error_model="numpy")
def _point_segment_distance(px, py, ax, ay, bx, by):
    dx = bx - ax
    dy = by - ay
    norm = dx * dx + dy * dy
    t = 0.0 if norm == 0.0 else min(max(((px - ax) * dx + (py - ay) * dy) / norm, 0.0), 1.0)
    return np.hypot(px - ax - t * dx, py - ay - t * dy)


@njit(nogil=True, cache=True, error_model="numpy")
def segment_clearance(ax, ay, bx, by, edges, rings, ring_boxes, cap):
    """Distance (m) from segment a -> b to the nearest obstacle edge, or ``cap`` if that is
    smaller; 0 if they cross. Rings whose box is ``cap`` away or more are skipped."""
    best = cap
    lox = min(ax, bx)
    hix = max(ax, bx)
    loy = min(ay, by)
    hiy = max(ay, by)
    for r in range(rings.shape[0]):
        gap_x = max(ring_boxes[r, 0] - hix, lox - ring_boxes[r, 2], 0.0)
        gap_y = max(ring_boxes[r, 1] - hiy, loy - ring_boxes[r, 3], 0.0)
        # The boxes' distance is at least either gap: most far rings are skipped without
        # the square root (hypot(g, 0) is g exactly, so the test is the same).
        if gap_x >= best or gap_y >= best:
            continue
        if gap_x > 0.0 and gap_y > 0.0 and np.hypot(gap_x, gap_y) >= best:
            continue
        for e in range(rings[r, 0], rings[r, 1]):
            cx, cy, ex, ey = edges[e, 0], edges[e, 1], edges[e, 2], edges[e, 3]
            gap_x = max(min(cx, ex) - hix, lox - max(cx, ex), 0.0)
            gap_y = max(min(cy, ey) - hiy, loy - max(cy, ey), 0.0)
            if gap_x >= best or gap_y >= best:  # the boxes are already too far apart
                continue
            # Proper crossing: each segment's ends on strictly opposite sides of the other.
            o1 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
            o2 = (bx - ax) * (ey - ay) - (by - ay) * (ex - ax)
            o3 = (ex - cx) * (ay - cy) - (ey - cy) * (ax - cx)
            o4 = (ex - cx) * (by - cy) - (ey - cy) * (bx - cx)
            if o1 * o2 < 0.0 and o3 * o4 < 0.0:
                return 0.0
            # Otherwise the nearest pair of points includes an end of one of them.
            d = min(_point_segment_distance(ax, ay, cx, cy, ex, ey),
                    _point_segment_distance(bx, by, cx, cy, ex, ey),
                    _point_segment_distance(cx, cy, ax, ay, bx, by),
                    _point_segment_distance(ex, ey, ax, ay, bx, by))
            best = min(best, d)
    return best
