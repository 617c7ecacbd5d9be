"""Nav2 route graphs scored by the crowd: each directed edge's objective, invasiveness,
duration and length through a crowd flow field.

A route graph is the GeoJSON FeatureCollection the Nav2 route server loads
(``nav2_route``'s GeoJSON graph file loader): Point features are nodes (``properties.id``),
LineString or MultiLineString features are directed edges (``properties.id``, ``startid``,
``endid``); any other feature is not part of the graph. Nav2 reads an edge's end points from
its nodes and never its geometry, so an edge here is the straight segment from its start
node's position to its end node's, scored as the planner scores a direct segment (the
integrals of :func:`core.cost.model.integrate_segments`, at the optimal speed). The two
directions of a corridor are two edges and cost differently in a flow.

:func:`parse_route_graph` reads a parsed document into arrays (node positions, each edge's
start and end node), :func:`score_segments` scores straight segments on a field, and
:func:`annotate_route_graph` writes the scores into the document as Nav2 reads them
(``properties.cost``, ``properties.metadata``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from core.cost.model import CostModel, integrate_segments
from core.errors import InvalidGraphError, InvalidParameterError, LimitExceededError
from core.field.crowd import CrowdField
from core.field.timed import TimeDependentField, is_time_dependent
from core.roadmap.free_space import FreeSpace

#: ``properties.cost`` of a blocked edge: Nav2 keeps an edge's cost as a 32-bit float and
#: sums costs along a route, so this is large enough that any route through fewer blocked
#: edges is cheaper, finite (JSON has no infinity, and a null cost fails Nav2's loader) and
#: leaves room for about 3e8 of them in one sum below float32's 3.4e38.
BLOCKED_EDGE_COST = 1e30

#: Largest id Nav2 can hold: its loader reads ids as C++ ``unsigned int``.
MAX_ID = 2**32 - 1

NODE_TYPES = frozenset({"Point"})
EDGE_TYPES = frozenset({"LineString", "MultiLineString"})

_DIGITS = re.compile(r"[0-9]+")


class SegmentScores(NamedTuple):
    """Figures of straight segments a -> b, each (E,): ``objective`` (invasiveness +
    time_weight x duration), ``invasiveness`` (integral of I dt), ``duration`` s at the
    optimal speed, ``length`` m, and ``blocked`` (bool: the segment leaves the field's
    bounds or touches an obstacle inflated by the clearance). Blocked segments' figures
    are still integrated (the field held constant beyond its bounds), so they are finite."""

    objective: np.ndarray
    invasiveness: np.ndarray
    duration: np.ndarray
    length: np.ndarray
    blocked: np.ndarray


@dataclass(frozen=True, eq=False)
class RouteGraph:
    """The graph a route-graph document describes, as arrays: ``node_ids`` (N,) and
    ``positions`` (N, 2) m of its nodes; for each edge (E,), the index of its feature in
    the document's ``features`` (``edge_features``), its id (``edge_ids``) and the indices
    of its start and end nodes (``start_nodes``, ``end_nodes``). Ids are the integers
    Nav2 reads (a digit string counts as its number)."""

    node_ids: np.ndarray
    positions: np.ndarray
    edge_features: np.ndarray
    edge_ids: np.ndarray
    start_nodes: np.ndarray
    end_nodes: np.ndarray

    @property
    def starts(self) -> np.ndarray:
        """(E, 2) m: each edge's start node position."""
        return self.positions[self.start_nodes]

    @property
    def ends(self) -> np.ndarray:
        """(E, 2) m: each edge's end node position."""
        return self.positions[self.end_nodes]


def score_segments(field: CrowdField, model: CostModel, starts: np.ndarray,
                   ends: np.ndarray, clearance: float = 0.0,
                   free: FreeSpace | None = None) -> SegmentScores:
    """Score the straight segments starts[k] -> ends[k] ((E, 2) m) on a static field at the
    optimal speed under ``model``: objective and invasiveness (the planner's direct-segment
    integrals, :func:`core.cost.model.integrate_segments`, forward), duration s, length m,
    and whether each is blocked for a robot of radius ``clearance`` m (an end outside the
    field's bounds, or the segment touching an obstacle inflated by the clearance; ``free``
    is that free space if the caller has it already). Vectorised over all segments."""
    starts = np.ascontiguousarray(starts, dtype=np.float64).reshape(-1, 2)
    ends = np.ascontiguousarray(ends, dtype=np.float64).reshape(-1, 2)
    if free is None:
        free = FreeSpace(field, clearance)
    b = field.bounds
    # The bounds are convex: a segment stays inside them iff both its ends do.
    inside = np.ones(len(starts), dtype=bool)
    for p in (starts, ends):
        inside &= ((p[:, 0] >= b.xmin) & (p[:, 0] <= b.xmax)
                   & (p[:, 1] >= b.ymin) & (p[:, 1] <= b.ymax))
    blocked = ~inside
    if inside.any():
        blocked[inside] = ~free.segments_free(starts[inside], ends[inside])
    seg = integrate_segments(field, starts, ends, model)
    return SegmentScores(seg.objective_forward, seg.invasiveness_forward, seg.duration,
                         seg.length, blocked)


def score_route_graph(field: CrowdField | TimeDependentField, model: CostModel, graph: RouteGraph,
                      clearance: float = 0.0, depart_at: float | None = None,
                      free: FreeSpace | None = None) -> SegmentScores:
    """Score every edge of ``graph`` (:func:`score_segments` from its start node to its end
    node). On a time-dependent field every edge is scored on the snapshot at ``depart_at``
    (s, the field's clock; default its first time), as if each were entered then; a static
    field ignores ``depart_at``."""
    if is_time_dependent(field):
        field = field.at(float(field.times[0]) if depart_at is None else float(depart_at))
    return score_segments(field, model, graph.starts, graph.ends, clearance, free)


def edge_costs(scores: SegmentScores, cost_scale: float = 1.0) -> np.ndarray:
    """(E,) ``properties.cost`` of scored edges: ``cost_scale`` x the objective, and
    :data:`BLOCKED_EDGE_COST` where the edge is blocked."""
    if not (math.isfinite(cost_scale) and cost_scale > 0):
        raise InvalidParameterError(
            f"cost_scale must be a finite number > 0, got {cost_scale}", parameter="cost_scale")
    return np.where(scores.blocked, BLOCKED_EDGE_COST, cost_scale * scores.objective)


def parse_route_graph(document: Any, max_features: int | None = None) -> RouteGraph:
    """The route graph of a parsed GeoJSON document (as :func:`json.loads` gives it), read
    as Nav2's loader reads it: nodes are Point features, edges LineString or
    MultiLineString features (their coordinates are never read, however nested), others
    are ignored. Raises :class:`InvalidGraphError` naming the member at fault for a
    document that is not a FeatureCollection, a feature that is not an object, a node or
    edge whose ``properties`` is not an object, an id (``id``, ``startid``, ``endid``) that
    is missing or not an integer in [0, 2^32) or a string of digits, a node whose
    coordinates are not two finite numbers, two nodes with one id, an edge whose start or
    end names no node, an edge whose ``metadata`` is not an object, or a graph without a
    node or an edge (Nav2 refuses those). ``max_features``: more features raise
    :class:`core.errors.LimitExceededError`."""
    if not isinstance(document, dict) or document.get("type") != "FeatureCollection":
        got = document.get("type") if isinstance(document, dict) else type(document).__name__
        raise InvalidGraphError(
            f"a route graph is a GeoJSON FeatureCollection (type \"FeatureCollection\"), got "
            f"{got!r}", parameter="type")
    features = document.get("features")
    if not isinstance(features, list):
        raise InvalidGraphError("features must be a list of GeoJSON features",
                                parameter="features")
    if max_features is not None and len(features) > max_features:
        raise LimitExceededError(
            f"a route graph may hold at most {max_features} features, got {len(features)}",
            parameter="features", limit="route graph features", maximum=max_features,
            actual=len(features))
    node_ids: list[int] = []
    positions: list[tuple[float, float]] = []
    node_at: dict[int, int] = {}  # node id -> its index
    node_feature: list[int] = []
    edges: list[tuple[int, int, int, int]] = []  # (feature, id, startid, endid)
    for i, feature in enumerate(features):
        if not isinstance(feature, dict):
            raise InvalidGraphError(f"features[{i}] must be a GeoJSON Feature (an object)",
                                    parameter=f"features[{i}]", feature=i)
        geometry = feature.get("geometry")
        kind = geometry.get("type") if isinstance(geometry, dict) else None
        if kind not in NODE_TYPES and kind not in EDGE_TYPES:
            continue  # not part of the graph (Nav2 skips it too); kept as sent
        properties = feature.get("properties")
        if not isinstance(properties, dict):
            raise InvalidGraphError(
                f"features[{i}] is a {'node' if kind in NODE_TYPES else 'edge'} "
                "(a " + kind + ") and needs properties (an object with its id)",
                parameter=f"features[{i}].properties", feature=i)
        ident = _id(properties, "id", i)
        if kind in NODE_TYPES:
            if ident in node_at:
                first = node_feature[node_at[ident]]
                raise InvalidGraphError(
                    f"features[{i}] is a node with id {ident}, as is features[{first}]: node "
                    "ids must be unique (Nav2 would keep only the last)",
                    parameter=f"features[{i}].properties.id", feature=i, property="id")
            node_at[ident] = len(node_ids)
            node_ids.append(ident)
            node_feature.append(i)
            positions.append(_position(geometry, i))
        else:
            metadata = properties.get("metadata")
            if metadata is not None and not isinstance(metadata, dict):
                raise InvalidGraphError(
                    f"features[{i}].properties.metadata must be an object (Nav2 reads it as "
                    "key/value pairs), got " + type(metadata).__name__,
                    parameter=f"features[{i}].properties.metadata", feature=i,
                    property="metadata")
            edges.append((i, ident, _id(properties, "startid", i), _id(properties, "endid", i)))
    if not node_ids or not edges:
        raise InvalidGraphError(
            f"a route graph needs at least one node (a Point feature) and one edge (a "
            f"LineString or MultiLineString feature); got {len(node_ids)} node(s) and "
            f"{len(edges)} edge(s)", parameter="features")
    ends = np.empty((len(edges), 2), dtype=np.int64)
    for k, (i, _, start, end) in enumerate(edges):
        for side, (name, node) in enumerate((("startid", start), ("endid", end))):
            at = node_at.get(node)
            if at is None:
                raise InvalidGraphError(
                    f"features[{i}] is an edge whose {name} {node} names no node (no Point "
                    "feature has that id)", parameter=f"features[{i}].properties.{name}",
                    feature=i, property=name)
            ends[k, side] = at
    table = np.array([e[:2] for e in edges], dtype=np.int64).reshape(-1, 2)
    return RouteGraph(np.array(node_ids, dtype=np.int64),
                      np.array(positions, dtype=np.float64).reshape(-1, 2),
                      table[:, 0], table[:, 1], ends[:, 0].copy(), ends[:, 1].copy())


def annotate_route_graph(document: dict[str, Any], graph: RouteGraph, scores: SegmentScores,
                         cost_scale: float = 1.0) -> dict[str, Any]:
    """Write the scores into the document, in place, and return it: each edge's
    ``properties.cost`` becomes :func:`edge_costs` (added after its other properties if it
    had none), and its ``properties.metadata`` (created if missing, other keys kept)
    gains ``invasiveness``, ``duration`` s, ``length`` m, ``mean_speed`` m/s (length /
    duration, 0 for an edge of no length) and ``blocked``. Nothing else changes: other
    members, features and properties keep their values and order."""
    costs = edge_costs(scores, cost_scale).tolist()
    with np.errstate(divide="ignore", invalid="ignore"):
        speed = np.where(scores.duration > 0, scores.length / scores.duration, 0.0)
    columns = zip(graph.edge_features.tolist(), costs, scores.invasiveness.tolist(),
                  scores.duration.tolist(), scores.length.tolist(), speed.tolist(),
                  scores.blocked.tolist())
    features = document["features"]
    for i, cost, invasiveness, duration, length, mean_speed, blocked in columns:
        properties = features[i]["properties"]
        properties["cost"] = cost
        metadata = properties.get("metadata")
        if metadata is None:
            metadata = properties["metadata"] = {}
        metadata["invasiveness"] = invasiveness
        metadata["duration"] = duration
        metadata["length"] = length
        metadata["mean_speed"] = mean_speed
        metadata["blocked"] = blocked
    return document


def _id(properties: dict[str, Any], name: str, i: int) -> int:
    """The integer id ``properties[name]`` of features[i] (Nav2's ``unsigned int``), or an
    :class:`InvalidGraphError` naming it."""
    value = properties.get(name)
    if isinstance(value, bool):  # (a bool is an int to Python, not to Nav2)
        number = None
    elif isinstance(value, int):
        number = value
    elif isinstance(value, float) and value.is_integer():
        number = int(value)  # Nav2's loader casts a number like 3.0 to 3
    elif isinstance(value, str) and _DIGITS.fullmatch(value):
        number = int(value)
    else:
        number = None
    if number is None or not 0 <= number <= MAX_ID:
        what = "is missing" if name not in properties else f"is {value!r}"
        raise InvalidGraphError(
            f"features[{i}].properties.{name} {what}: it must be an integer id in [0, "
            f"{MAX_ID}] (or a string of digits)", parameter=f"features[{i}].properties.{name}",
            feature=i, property=name)
    return number


def _position(geometry: dict[str, Any], i: int) -> tuple[float, float]:
    """A node's [x, y] (m) from its Point geometry, or an :class:`InvalidGraphError`."""
    coordinates = geometry.get("coordinates")
    if (isinstance(coordinates, list) and len(coordinates) >= 2
            and all(isinstance(c, (int, float)) and not isinstance(c, bool)
                    and math.isfinite(c) for c in coordinates[:2])):
        return float(coordinates[0]), float(coordinates[1])
    shown = repr(coordinates)
    shown = shown if len(shown) <= 80 else shown[:77] + "..."
    raise InvalidGraphError(
        f"features[{i}] is a node whose coordinates must be [x, y], two finite numbers in "
        f"metres, got {shown}", parameter=f"features[{i}].geometry.coordinates",
        feature=i, property="coordinates")
