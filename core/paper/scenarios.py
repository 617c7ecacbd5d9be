"""Named scenes: the three scenarios and the concert hall of Kiss et al. (ACRA 2019).

The paper gives the macroscopic properties of each scene (its Table I) but no sizes, grids or
start and goal points. The choices made here, each documented on its builder, keep the
paper's ranges of density, speed and variance, put start and goal where the paper's figures
show them qualitatively, and size the scenes so that the naive plans cost about what the
paper's do. Grids have 0.1 m cells.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import shapely

from core.field.crowd import CrowdField, FlowComponent

#: Node spacing (m) of every scenario grid.
SPACING = 0.1


@dataclass(frozen=True, eq=False)
class Scenario:
    """A field with a suggested start and goal (m) and what it is meant to show."""

    name: str
    title: str
    description: str
    field: CrowdField
    start: tuple[float, float]
    goal: tuple[float, float]


def _grid(width: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    nx = int(round(width / SPACING)) + 1
    ny = int(round(height / SPACING)) + 1
    return np.meshgrid(np.linspace(0.0, width, nx), np.linspace(0.0, height, ny))


def density_scenario() -> Scenario:
    """A stationary crowd gathered around a point of interest.

    A round crowd of radius 3.5 m with a soft edge (logistic, 0.4 m) around the centre
    (7.5, 7.5) of a 15 m x 15 m square: rho = 0.5 + 1 / (1 + exp((r - 3.5) / 0.4)), so 0.5
    to 1.5 people/m^2 as in Table I; mu = 0; s2 = 1 m^2/s^2. Start and goal 0.5 m from the
    left and right walls on the centre line, 14 m apart: the naive plan crosses the crowd.
    """
    x, y = _grid(15.0, 15.0)
    r = np.hypot(x - 7.5, y - 7.5)
    rho = 0.5 + 1.0 / (1.0 + np.exp((r - 3.5) / 0.4))
    zero = np.zeros_like(x)
    field = CrowdField.from_grids((0, 0, 15, 15), rho, zero, zero, np.ones_like(x))
    return Scenario("density", "Density: a crowd around a point of interest",
                    density_scenario.__doc__ or "", field, (0.5, 7.5), (14.5, 7.5))


def velocity_scenario() -> Scenario:
    """A crowd orbiting a point: a counter-clockwise vortex of unit speed.

    rho = 1 people/m^2; mu of norm 1 m/s tangent to circles around (7.5, 7.5) of a
    15 m x 15 m square, its speed ramping up as tanh(r / 0.5) within the core to avoid the
    singularity; s2 = 0.25. Start (2.5, 7.5) and goal (12.5, 7.5) face each other across
    the centre, so the straight line crosses the flow everywhere: the plan swings round
    with it.
    """
    x, y = _grid(15.0, 15.0)
    dx, dy = x - 7.5, y - 7.5
    r = np.hypot(dx, dy)
    speed = np.tanh(r / 0.5)
    with np.errstate(invalid="ignore", divide="ignore"):
        ux = np.where(r > 0, -dy / r, 0.0)
        uy = np.where(r > 0, dx / r, 0.0)
    ones = np.ones_like(x)
    field = CrowdField.from_grids((0, 0, 15, 15), ones, speed * ux, speed * uy, 0.25 * ones)
    return Scenario("velocity", "Velocity: a crowd orbiting a point",
                    velocity_scenario.__doc__ or "", field, (2.5, 7.5), (12.5, 7.5))


def variance_scenario() -> Scenario:
    """Two opposite vertical flows plus a standing crowd, as a superposition.

    On a 10 m x 14 m floor, up- and down-flows of 1 m/s, each of density x / 20 people/m^2
    (more people on the right, none on the left) and variance 0.25; a standing flow of
    density 1 - x / 10 keeps the total density at 1. The mixture has mu = 0 and
    s2 = 0.25 + x / 10, from 0.25 on the left to 1.25 on the right as in Table I. Start
    (8, 1) and goal (8, 13) lie on the right: the plan bows left into calmer crowd.
    """
    x, _ = _grid(10.0, 14.0)
    lane = x / 20.0
    zero = np.zeros_like(x)
    quarter = np.full_like(x, 0.25)
    up = FlowComponent(lane, zero, np.ones_like(x), quarter)
    down = FlowComponent(lane, zero, -np.ones_like(x), quarter)
    standing = FlowComponent(1.0 - x / 10.0, zero, zero, quarter)
    field = CrowdField.superpose((0, 0, 10, 14), [up, down, standing])
    return Scenario("variance", "Variance: opposite flows over a standing crowd",
                    variance_scenario.__doc__ or "", field, (8.0, 1.0), (8.0, 13.0))


def concert_hall_scenario() -> Scenario:
    """An audience leaving a concert hall: inner room, two doors, outer room, main exit.

    Outer room 20 m x 14 m; the inner room (x 3..17, y 7..13.5, 0.2 m walls) opens to the
    outer room through a left door (x 5..6.5) and a right door (x 13.5..15) in its lower wall;
    the main exit is a 3 m gap in the middle of the outer room's bottom wall. The audience
    (0.6 people/m^2 in the inner room) walks to its nearest door at 1 m/s, then from the doors
    to the exit; more people use the right door (density peak 2.5 vs 1.5) and the exit draws
    a crowd of 2.5 people/m^2; variance is 0.2 m^2/s^2, rising to 0.8 where streams merge at
    the doors and the exit. Start in the bottom right (18, 1.5), goal in the inner room
    (10, 11): entering by the right door, or crossing between doors and exit, is costly.
    """
    width, height = 20.0, 14.0
    x, y = _grid(width, height)
    wall = 0.2
    left_door, right_door, exit_x = (5.0, 6.5), (13.5, 15.0), (8.5, 11.5)
    inner = (3.0, 7.0, 17.0, 13.5)
    walls = [
        shapely.box(inner[0], inner[1], inner[0] + wall, inner[3]),          # left
        shapely.box(inner[2] - wall, inner[1], inner[2], inner[3]),          # right
        shapely.box(inner[0], inner[3] - wall, inner[2], inner[3]),          # top
        shapely.box(inner[0], inner[1], left_door[0], inner[1] + wall),      # bottom pieces
        shapely.box(left_door[1], inner[1], right_door[0], inner[1] + wall),
        shapely.box(right_door[1], inner[1], inner[2], inner[1] + wall),
        shapely.box(0.0, 0.0, exit_x[0], wall),                              # outer bottom wall
        shapely.box(exit_x[1], 0.0, width, wall),
    ]
    doors = np.array([[np.mean(left_door), inner[1]], [np.mean(right_door), inner[1]]])
    exit_point = np.array([np.mean(exit_x), 0.0])
    in_inner = (x > inner[0]) & (x < inner[2]) & (y > inner[1]) & (y < inner[3])
    # Heading: inside, toward the nearest door; outside, toward the exit.
    to_door = np.stack([doors[:, 0, None, None] - x, doors[:, 1, None, None] - y], axis=-1)
    door_distance = np.hypot(to_door[..., 0], to_door[..., 1])
    nearest = np.argmin(door_distance, axis=0)
    heading = np.where(in_inner[..., None], np.take_along_axis(
        to_door, nearest[None, ..., None], axis=0)[0], np.stack([exit_point[0] - x,
                                                                  exit_point[1] - y], axis=-1))
    norm = np.maximum(np.hypot(heading[..., 0], heading[..., 1]), 1e-9)
    speed = np.tanh(norm / 0.5)
    mu_x, mu_y = speed * heading[..., 0] / norm, speed * heading[..., 1] / norm

    def blob(cx: float, cy: float, sigma: float) -> np.ndarray:
        return np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma**2))

    rho = (0.6 * in_inner + 0.1 * ~in_inner + 1.5 * blob(*doors[0], 1.0)
           + 2.5 * blob(*doors[1], 1.0) + 2.5 * blob(*exit_point, 1.5))
    # Streams from the doors to the exit.
    for door, strength in ((doors[0], 0.6), (doors[1], 1.0)):
        t = np.clip(((x - door[0]) * (exit_point[0] - door[0]) + (y - door[1]) *
                     (exit_point[1] - door[1])) / np.sum((exit_point - door) ** 2), 0, 1)
        px, py = door[0] + t * (exit_point[0] - door[0]), door[1] + t * (exit_point[1] - door[1])
        rho += strength * np.exp(-((x - px) ** 2 + (y - py) ** 2) / (2 * 0.8**2)) * ~in_inner
    s2 = 0.2 + 0.6 * np.maximum.reduce([blob(*doors[0], 1.2), blob(*doors[1], 1.2),
                                        blob(*exit_point, 1.8)])
    field = CrowdField.from_grids((0, 0, width, height), rho, mu_x, mu_y, s2, walls)
    return Scenario("concert_hall", "Concert hall: an audience leaving",
                    concert_hall_scenario.__doc__ or "", field, (18.0, 1.5), (10.0, 11.0))


SCENARIOS: dict[str, Callable[[], Scenario]] = {
    "density": density_scenario,
    "velocity": velocity_scenario,
    "variance": variance_scenario,
    "concert_hall": concert_hall_scenario,
}


def scenario(name: str) -> Scenario:
    """The scenario called ``name`` (one of :data:`SCENARIOS`)."""
    from core.errors import InvalidParameterError

    try:
        return SCENARIOS[name]()
    except KeyError:
        raise InvalidParameterError(f"unknown scenario {name!r}; choose one of "
                                    f"{', '.join(SCENARIOS)}", parameter="scenario") from None


def swapping_lanes_scenario() -> Scenario:
    """Two lanes that swap direction: a time-dependent field (:mod:`core.field.timed`).

    A 20 m x 10 m corridor split by a wall (2 m to 18 m, y 4.5 m to 5.5 m) into a lower lane
    (y < 4.5 m) and an upper lane (y > 5.5 m), each with 1 person/m^2 walking at 1 m/s
    (variance 0.1 m^2/s^2). At times 0 s and 240 s the upper lane walks +x (east) and the
    lower lane -x; at 120 s and 360 s they have swapped; the day repeats every 480 s
    (``period``), linear in time in between. Start (1, 5) and goal (19, 5) sit at the two
    ends of the wall, so a plan east rides the upper lane when departing near 0 s and the
    lower lane when departing near 120 s. 0.25 m cells.
    """
    spacing = 0.25
    nx, ny = int(20 / spacing) + 1, int(10 / spacing) + 1
    x, y = np.meshgrid(np.linspace(0.0, 20.0, nx), np.linspace(0.0, 10.0, ny))
    upper = 1.0 / (1.0 + np.exp(-(y - 5.0) / 0.15))  # 0 in the lower lane, 1 in the upper
    east = upper - (1.0 - upper)  # +1 upper, -1 lower: the flow at times 0 and 240
    rho = np.ones_like(x)
    zero = np.zeros_like(x)
    var = 0.1 * np.ones_like(x)
    times = [0.0, 120.0, 240.0, 360.0]
    signs = [1.0, -1.0, 1.0, -1.0]
    from core.field.timed import TimeDependentField  # noqa: PLC0415

    field = TimeDependentField.from_grids(
        (0, 0, 20, 10), times, [rho] * 4, [s * east for s in signs], [zero] * 4, [var] * 4,
        obstacles=[shapely.box(2.0, 4.5, 18.0, 5.5)], period=480.0)
    return Scenario("swapping_lanes", "Two lanes that swap direction every 120 s",
                    swapping_lanes_scenario.__doc__ or "", field,  # type: ignore[arg-type]
                    (1.0, 5.0), (19.0, 5.0))


#: Scenes whose field has a time axis (kept apart: the paper's experiments and figures run
#: over :data:`SCENARIOS`, static fields).
TIME_SCENARIOS: dict[str, Callable[[], Scenario]] = {
    "swapping_lanes": swapping_lanes_scenario,
}
