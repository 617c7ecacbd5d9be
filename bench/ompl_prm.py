"""OMPL's PRM* on a crowdpath field, driven from Python, for the side-by-side in core_bench.

Imported only inside the benchmark's OMPL subprocess (``ompl`` is an optional, pip-installed
extra that is not a dependency of crowdpath). The adapter gives OMPL the same workspace and
the same cost as crowdpath:

* state validity: a point test against the field's free space (shapely, prepared geometry);
* motion validity: an exact shapely segment test (no discretisation, like crowdpath's);
* optimisation objective: ``motionCost`` integrates crowdpath's objective along the motion
  with :func:`core.integrate_segments`.

OMPL's ``PRM::solve`` grows the roadmap in the calling thread while a second C++ thread
searches for solutions; with a Python objective that thread needs the GIL, which the calling
thread holds, so ``solve`` never returns (the benchmark probes this in a bounded child). The
roadmap is therefore grown with ``growRoadmap`` to exactly n milestones, and the query that
``solve`` would make is reproduced: start, then goal, joined to their k* nearest milestones
(k = ceil(e (1 + 1/d) log n), OMPL's ``KStarStrategy``) with OMPL's edge-weight convention
(``motionCost(neighbour, new)``), then a shortest path on OMPL's undirected roadmap.
"""

from __future__ import annotations

import math
import time
from array import array
from dataclasses import dataclass

import numpy as np
import shapely
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou
from scipy.sparse import csr_array
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from core import CostModel, CrowdField, FreeSpace, integrate_segments

#: OMPL's PRM* neighbour constant e (1 + 1/d) for d = 2.
K_PRM_CONSTANT = math.e * (1.0 + 1.0 / 2.0)


class CallbackClock:
    """Counts calls of one Python callback and the seconds spent inside it."""

    def __init__(self) -> None:
        self.calls = 0
        self.seconds = 0.0

    def as_dict(self) -> dict[str, float]:
        return {"calls": self.calls, "seconds": self.seconds}


class ShapelyValidityChecker(ob.StateValidityChecker):
    """A state is valid when its point lies in crowdpath's free space."""

    def __init__(self, si: ob.SpaceInformation, free: FreeSpace) -> None:
        super().__init__(si)
        self.free = free
        self.clock = CallbackClock()

    def isValid(self, state: ob.State) -> bool:  # OMPL's method name
        began = time.perf_counter()
        x, y = float(state[0]), float(state[1])
        b = self.free.bounds
        ok = b.xmin <= x <= b.xmax and b.ymin <= y <= b.ymax
        if ok and self.free.has_obstacles:
            ok = not bool(shapely.intersects_xy(self.free.blocked, x, y))
        self.clock.calls += 1
        self.clock.seconds += time.perf_counter() - began
        return ok


class ShapelyMotionValidator(ob.MotionValidator):
    """A motion is valid when its straight segment misses every obstacle (exact test)."""

    def __init__(self, si: ob.SpaceInformation, free: FreeSpace) -> None:
        super().__init__(si)
        self.free = free
        self.clock = CallbackClock()

    def segment_free(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        """Whether the segment a -> b stays in free space."""
        if not self.free.has_obstacles:
            return True
        return not bool(shapely.intersects(self.free.blocked, shapely.LineString([a, b])))

    def checkMotion(self, s1: ob.State, s2: ob.State) -> bool:  # OMPL's method name
        began = time.perf_counter()
        ok = self.segment_free((s1[0], s1[1]), (s2[0], s2[1]))
        self.clock.calls += 1
        self.clock.seconds += time.perf_counter() - began
        return ok


class InvasivenessObjective(ob.OptimizationObjective):
    """crowdpath's objective as an OMPL motion cost; records every (a, b, cost) it computes.

    PRM computes exactly one motion cost per edge it adds, so the records are the roadmap's
    weighted edges (OMPL's PlannerData does not carry the weights).
    """

    def __init__(self, si: ob.SpaceInformation, field: CrowdField, model: CostModel) -> None:
        super().__init__(si)
        self.field = field
        self.model = model
        self.clock = CallbackClock()
        self.records = array("d")

    def cost_between(self, a: tuple[float, float], b: tuple[float, float]) -> float:
        """crowdpath's objective integral along the segment a -> b."""
        costs = integrate_segments(self.field, np.array([a]), np.array([b]), self.model)
        return float(costs.objective_forward[0])

    def motionCost(self, s1: ob.State, s2: ob.State) -> ob.Cost:  # OMPL's method name
        began = time.perf_counter()
        a, b = (s1[0], s1[1]), (s2[0], s2[1])
        value = self.cost_between(a, b)
        self.records.extend((a[0], a[1], b[0], b[1], value))
        self.clock.calls += 1
        self.clock.seconds += time.perf_counter() - began
        return ob.Cost(value)


@dataclass
class OmplRoadmap:
    """An OMPL PRM* roadmap grown to ``milestones`` vertices, with its weighted edges.

    ``vertices`` (V, 2) are the milestones that have at least one edge; ``edges`` (E, 2)
    index them; ``weights`` (E,) are OMPL's edge weights (cost from edges[:, 0] to
    edges[:, 1], used by OMPL for both directions).
    """

    milestones: int
    vertices: np.ndarray
    edges: np.ndarray
    weights: np.ndarray
    seconds: float
    callbacks: dict[str, dict[str, float]]
    motion: ShapelyMotionValidator
    objective: InvasivenessObjective


def grow_prm_star(field: CrowdField, model: CostModel, milestones: int, seed: int) -> OmplRoadmap:
    """Grow OMPL's PRM* (Python validity, motion and cost callbacks) to ``milestones``."""
    ou.setLogLevel(ou.LogLevel.LOG_WARN)
    ou.RNG.setSeed(seed + 1)  # OMPL takes 0 as "no seed"
    space, si, checker, motion = _space_information(field)
    objective = InvasivenessObjective(si, field, model)
    b = field.bounds
    pdef, planner = _prm_star(si, objective, (b.xmin, b.ymin), (b.xmax, b.ymax))
    done = ob.PlannerTerminationCondition(lambda: planner.milestoneCount() >= milestones)
    began = time.perf_counter()
    planner.growRoadmapPtc(done)
    seconds = time.perf_counter() - began
    records = np.frombuffer(objective.records, dtype=np.float64).reshape(-1, 5)
    if len(records) != planner.edgeCount():
        raise RuntimeError(
            f"expected one motion cost per edge, got {len(records)} costs for "
            f"{planner.edgeCount()} edges"
        )
    ends = records[:, :4].reshape(-1, 2)
    vertices, index = np.unique(ends, axis=0, return_inverse=True)
    roadmap = OmplRoadmap(
        milestones=int(planner.milestoneCount()),
        vertices=vertices,
        edges=index.reshape(-1, 2),
        weights=records[:, 4].copy(),
        seconds=seconds,
        callbacks={
            "state_validity": checker.clock.as_dict(),
            "motion_validity": motion.clock.as_dict(),
            "motion_cost": objective.clock.as_dict(),
        },
        motion=motion,
        objective=objective,
    )
    # Keep the OMPL objects alive as long as the roadmap (they own the callbacks).
    roadmap._keep = (space, si, checker, pdef, planner)  # type: ignore[attr-defined]
    return roadmap


@dataclass(frozen=True)
class OmplQuery:
    """A start -> goal query answered the way PRM::solve would on an OmplRoadmap.

    ``points`` (V + 2, 2) and ``edges`` (E', 2) are the roadmap with the start (index V) and
    goal (V + 1) joined; ``path`` is OMPL's answer and ``ompl_cost`` its cost as OMPL sees it
    (the sum of its undirected edge weights).
    """

    points: np.ndarray
    edges: np.ndarray
    path: np.ndarray
    ompl_cost: float
    seconds: float


def query(roadmap: OmplRoadmap, start: tuple[float, float], goal: tuple[float, float]) -> OmplQuery:
    """Join start then goal to their k* nearest milestones and search the undirected graph.

    Mirrors PRM::solve's addMilestone for each query state (motion checked neighbour -> new,
    weight motionCost(neighbour, new)) and its A* over undirected edges (Dijkstra here: the
    same shortest path, as OMPL's heuristic is the zero motionCostHeuristic by default).
    """
    began = time.perf_counter()
    points: list[tuple[float, float]] = [(float(x), float(y)) for x, y in roadmap.vertices]
    extra_edges: list[tuple[int, int]] = []
    extra_weights: list[float] = []
    milestones = roadmap.milestones
    queries: tuple[tuple[float, float], ...] = (
        (float(start[0]), float(start[1])),
        (float(goal[0]), float(goal[1])),
    )
    for new in queries:
        milestones += 1  # OMPL counts the new milestone before choosing k
        k = math.ceil(K_PRM_CONSTANT * math.log(milestones))
        tree = cKDTree(np.asarray(points))
        _, nearest = tree.query(new, k=min(k, len(points)))
        new_index = len(points)
        for neighbour in np.atleast_1d(nearest):
            other = points[int(neighbour)]
            if roadmap.motion.segment_free(other, new):
                extra_edges.append((int(neighbour), new_index))
                extra_weights.append(roadmap.objective.cost_between(other, new))
        points.append(new)
    size = len(points)
    edges = np.vstack([roadmap.edges, np.asarray(extra_edges, dtype=np.int64).reshape(-1, 2)])
    weights = np.concatenate([roadmap.weights, extra_weights])
    # A zero weight would be dropped by the sparse format; nudge it to a tiny positive value.
    weights = np.maximum(weights, 1e-300)
    graph = csr_array((weights, (edges[:, 0], edges[:, 1])), shape=(size, size))
    source, target = size - 2, size - 1
    cost, parent = dijkstra(graph, directed=False, indices=source, return_predecessors=True)
    if not np.isfinite(cost[target]):
        raise RuntimeError("OMPL roadmap does not connect start and goal")
    chain = [target]
    while chain[-1] != source:
        chain.append(int(parent[chain[-1]]))
    coordinates = np.asarray(points)
    return OmplQuery(
        points=coordinates,
        edges=edges,
        path=coordinates[chain[::-1]],
        ompl_cost=float(cost[target]),
        seconds=time.perf_counter() - began,
    )


def directed_path(field: CrowdField, model: CostModel, answer: OmplQuery) -> np.ndarray:
    """Best path on the same OMPL graph when each direction of an edge has its own cost.

    Separates what OMPL's samples and connections allow from what its undirected weights
    (one direction's cost used both ways) cost in a moving crowd.
    """
    points, edges = answer.points, answer.edges
    costs = integrate_segments(field, points[edges[:, 0]], points[edges[:, 1]], model)
    size = len(points)
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    weights = np.maximum(
        np.concatenate([costs.objective_forward, costs.objective_backward]), 1e-300
    )
    graph = csr_array((weights, (rows, cols)), shape=(size, size))
    source, target = size - 2, size - 1
    _, parent = dijkstra(graph, directed=True, indices=source, return_predecessors=True)
    chain = [target]
    while chain[-1] != source:
        chain.append(int(parent[chain[-1]]))
    return points[chain[::-1]]


def solve_probe(
    field: CrowdField,
    model: CostModel,
    python_objective: bool,
    milestones: int,
    seconds: float,
    start: tuple[float, float],
    goal: tuple[float, float],
) -> dict[str, object]:
    """Grow a small roadmap, then call PRM*'s own solve() with a timed termination condition.

    With ``python_objective`` the objective is :class:`InvasivenessObjective`, otherwise
    OMPL's C++ path-length objective (the validity callbacks are Python in both cases).
    Meant to run in a child process that the caller kills if it does not return.
    """
    ou.setLogLevel(ou.LogLevel.LOG_ERROR)
    _space, si, _checker, _motion = _space_information(field)
    objective = (
        InvasivenessObjective(si, field, model)
        if python_objective
        else ob.PathLengthOptimizationObjective(si)
    )
    pdef, planner = _prm_star(si, objective, start, goal)
    planner.growRoadmapPtc(
        ob.PlannerTerminationCondition(lambda: planner.milestoneCount() >= milestones)
    )
    before = int(planner.milestoneCount())
    began = time.perf_counter()
    status = planner.solve(ob.timedPlannerTerminationCondition(seconds))
    return {
        "status": status.asString(),
        "seconds": time.perf_counter() - began,
        "milestones_before": before,
        "milestones_after": int(planner.milestoneCount()),
        "solved": bool(pdef.hasExactSolution()),
    }


def _space_information(
    field: CrowdField,
) -> tuple[
    ob.RealVectorStateSpace, ob.SpaceInformation, ShapelyValidityChecker, ShapelyMotionValidator
]:
    """The plane over the field's bounds with crowdpath's free space as validity."""
    free = FreeSpace(field)
    b = field.bounds
    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    for axis, (low, high) in enumerate(((b.xmin, b.xmax), (b.ymin, b.ymax))):
        bounds.setLow(axis, low)
        bounds.setHigh(axis, high)
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    checker = ShapelyValidityChecker(si, free)
    motion = ShapelyMotionValidator(si, free)
    si.setStateValidityChecker(checker)
    si.setMotionValidator(motion)
    si.setup()
    return space, si, checker, motion


def _prm_star(
    si: ob.SpaceInformation,
    objective: ob.OptimizationObjective,
    start: tuple[float, float],
    goal: tuple[float, float],
) -> tuple[ob.ProblemDefinition, og.PRMstar]:
    """A set-up PRM* planner (its setup needs a problem definition with the objective)."""
    pdef = ob.ProblemDefinition(si)
    start_state, goal_state = si.allocState(), si.allocState()
    start_state[0], start_state[1] = start
    goal_state[0], goal_state[1] = goal
    pdef.setStartAndGoalStates(start_state, goal_state)
    pdef.setOptimizationObjective(objective)
    planner = og.PRMstar(si)
    planner.setProblemDefinition(pdef)
    planner.setup()
    return pdef, planner
