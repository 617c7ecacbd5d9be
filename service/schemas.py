"""Request and response models: the API contract (units in every description).

Request and response models are separate classes so generated clients get clean types.
Large responses (profiles, trees) are serialised directly from arrays; these models still
describe them exactly in the OpenAPI document.
"""

from __future__ import annotations

from enum import Enum
from typing import Annotated, Any, Literal, Union

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    RootModel,
    create_model,
    model_validator,
)

from core.cost.trajectory import DEFAULT_PROFILE_POINTS
from core.estimate.tracks import MAX_COORDINATE as MAX_TRACK_COORDINATE
from core.estimate.tracks import MAX_GAP, MAX_OBSERVED_INTERVALS, MAX_TIME, MIN_CELL_SIZE
from core.field.crowd import MAX_COORDINATE, MAX_MAGNITUDE

#: Bounds on request lists: part of the API contract (``maxItems`` in the OpenAPI document),
#: so that no body makes the service validate an unbounded list. The configurable limits of
#: :class:`service.settings.Settings` apply below them; each bound is at least ten times the
#: default of the limit it backs and is what a demanding client might send in one request.
#: Pairs of one batch (``max_batch``, default 1000, may not exceed it).
MAX_PAIRS = 10_000

#: Most samples a plan's profile may ask for (a 10 m path has about 800 in all).
MAX_PROFILE_POINTS = 10_000
#: Starts, and goals, of one matrix (``max_matrix_cells`` = starts x goals, default 40 000).
MAX_MATRIX_POINTS = 100_000
#: Points (and velocities) of one point query (``max_points``, default 100 000, may not
#: exceed it).
MAX_QUERY_POINTS = 1_000_000
#: Nodes along either axis of a grid: rows of a grid, values of a row (``max_grid_cells``
#: bounds nx * ny, default 4 000 000 = 2000 x 2000).
MAX_GRID_NODES = 100_000
#: Component flows of one superposed field.
MAX_COMPONENTS = 64
#: Obstacle geometries of one field, polygons of a MultiPolygon, rings of a polygon, and
#: positions of a ring (``max_obstacle_vertices`` bounds all positions, default 200 000).
MAX_GEOMETRIES = 100_000
MAX_RING_POSITIONS = 1_000_000
#: Tracks of one estimate (``max_tracks``, default 100 000, may not exceed it), and samples
#: of one track.
MAX_TRACKS = 1_000_000
#: Features of one route graph (the contract's bound; max_route_graph_features sits below).
MAX_ROUTE_GRAPH_FEATURES = 1_000_000
MAX_TRACK_SAMPLES = 1_000_000
#: Observed [from, to] intervals of one estimate: core's MAX_OBSERVED_INTERVALS (imported).

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]

#: Longest label (a field's name) a request may give, characters.
MAX_NAME_LENGTH = 200


def storable_text_problem(text: str) -> str | None:
    """Why ``text`` cannot be stored as it is, or None. PostgreSQL's ``text`` cannot hold
    U+0000 (NUL), and neither store can encode a lone surrogate (which a .npz string can
    carry): both stores refuse them alike, where the request is read."""
    if "\x00" in text:
        return ("must not contain the NUL character (U+0000, \\u0000), which cannot be "
                "stored; remove it")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return "must be valid Unicode text (it holds a lone surrogate); send it as UTF-8"
    return None


def _storable(text: str) -> str:
    problem = storable_text_problem(text)
    if problem is not None:
        raise ValueError(problem)
    return text


#: A label for people (a field's name): at most MAX_NAME_LENGTH characters, storable.
Label = Annotated[str, Field(max_length=MAX_NAME_LENGTH), AfterValidator(_storable)]


def core_range(limit: float) -> Any:
    """Declare [-limit, limit] in the spec for a number core checks (so the refusal keeps
    core's code and message, e.g. invalid_field naming the grid row and column)."""
    return Field(allow_inf_nan=False, json_schema_extra={"minimum": -limit, "maximum": limit})


#: Bounds and obstacle vertices, m (core.field.crowd checks them: invalid_field / invalid_obstacle).
Coordinate = Annotated[float, core_range(MAX_COORDINATE)]
#: Grid values: people/m^2, m/s, m^2/s^2 (core.field.crowd checks their magnitude: invalid_field).
GridValue = Annotated[float, core_range(MAX_MAGNITUDE)]
#: Track sample times, s, and positions, m (core.estimate.tracks checks them: invalid_tracks).
TrackTime = Annotated[float, core_range(MAX_TIME)]
TrackCoordinate = Annotated[float, core_range(MAX_TRACK_COORDINATE)]
Point = Annotated[list[FiniteFloat], Field(min_length=2, max_length=2,
                                           description="[x, y] in metres",
                                           examples=[[1.0, 2.0]])]
Velocity = Annotated[list[Annotated[float, Field(ge=-100, le=100)]], Field(
    min_length=2, max_length=2, description="[vx, vy] in m/s", examples=[[0.5, 0.0]])]
Grid = Annotated[list[Annotated[list[GridValue], Field(max_length=MAX_GRID_NODES)]],
                 Field(min_length=2, max_length=MAX_GRID_NODES)]
Position = Annotated[list[Coordinate], Field(min_length=2, max_length=3)]
Ring = Annotated[list[Position], Field(min_length=4, max_length=MAX_RING_POSITIONS)]
#: K grids, one per instant of a field's ``times``: (K, ny, nx) nested lists.
GridStack = Annotated[list[Grid], Field(min_length=2, max_length=MAX_GRID_NODES)]
#: Instants of a time-dependent field and departures, s on the field's clock (any clock:
#: seconds since midnight, Unix time).
FieldTime = Annotated[float, core_range(1e12)]
#: A departure, s on the field's clock: checked here (a static field ignores it).
DepartTime = Annotated[float, Field(ge=-1e12, le=1e12, allow_inf_nan=False)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PolygonGeometry(Strict):
    """GeoJSON Polygon: an exterior ring then holes, each closed, coordinates in metres."""

    type: Literal["Polygon"] = Field(description="Polygon")
    coordinates: Annotated[list[Ring], Field(min_length=1, max_length=MAX_GEOMETRIES)] = Field(
        description="Rings of [x, y] positions in metres, first = last",
        examples=[[[[4, 8], [6, 8], [6, 9], [4, 9], [4, 8]]]])


class MultiPolygonGeometry(Strict):
    """GeoJSON MultiPolygon, coordinates in metres."""

    type: Literal["MultiPolygon"] = Field(description="MultiPolygon")
    coordinates: Annotated[list[Annotated[list[Ring], Field(
        min_length=1, max_length=MAX_GEOMETRIES)]], Field(
        min_length=1, max_length=MAX_GEOMETRIES)] = Field(
        description="Polygons, each a list of rings in metres")


Geometry = Annotated[Union[PolygonGeometry, MultiPolygonGeometry], Field(discriminator="type")]
#: Obstacles of a field: one geometry or a list of them.
Obstacles = Geometry | Annotated[list[Geometry], Field(max_length=MAX_GEOMETRIES)]


class FlowComponentIn(Strict):
    """One component flow of a superposition, grids laid out as in a field upload."""

    density: Grid | GridStack = Field(description="people/m^2 at each grid node, ny rows of "
                                      "nx values (K such grids with times)")
    velocity_x: Grid | GridStack = Field(description="mean velocity, x component (m/s)")
    velocity_y: Grid | GridStack = Field(description="mean velocity, y component (m/s)")
    variance: Grid | GridStack = Field(description="scalar velocity variance E||V - mu||^2 "
                                       "(m^2/s^2)")


#: What a map id looks like: lower-case hex (32 digits today).
MAP_ID_PATTERN = r"^[0-9a-f]{1,64}$"
MapId = Annotated[str, Field(pattern=MAP_ID_PATTERN, max_length=64)]


class FieldUpload(Strict):
    """A crowd flow field: grids on nodes spanning the bounds inclusively, row 0 at ymin and
    column 0 at xmin (node (i, j) at x = xmin + j (xmax - xmin) / (nx - 1), y = ymin + i
    (ymax - ymin) / (ny - 1)). Give the four grids, or ``components`` to superpose."""

    name: Label | None = Field(None, description="Label for people; not part of the id",
                               examples=["atrium, Monday rush"])
    bounds: Annotated[list[Coordinate], Field(min_length=4, max_length=4)] | None = Field(
        None, description="[xmin, ymin, xmax, ymax] in metres; required unless map_id is "
        "given", examples=[[0, 0, 10, 10]])
    map_id: MapId | None = Field(
        None, description="A stored occupancy map (POST /v1/maps) to put the field on, "
        "instead of bounds: the bounds are the map's and its walls join the obstacles")
    density: Grid | GridStack | None = Field(
        None, description="people/m^2, ny rows of nx values; with times, K such grids "
        "(K, ny, nx)", examples=[[[1, 1], [1, 1]]])
    velocity_x: Grid | GridStack | None = Field(None, description="mean velocity x (m/s)",
                                                examples=[[[0, 0], [0, 0]]])
    velocity_y: Grid | GridStack | None = Field(None, description="mean velocity y (m/s)",
                                                examples=[[[0, 0], [0, 0]]])
    variance: Grid | GridStack | None = Field(None, description="velocity variance (m^2/s^2)",
                                              examples=[[[0.25, 0.25], [0.25, 0.25]]])
    times: Annotated[list[FieldTime], Field(min_length=2, max_length=10_000)] | None = Field(
        None, description="A time axis: K >= 2 strictly increasing instants in seconds (any "
        "clock); the grids (and each component's grids) are then (K, ny, nx), one slice per "
        "instant, linear in time between slices and holding the end slices outside "
        "[times[0], times[-1]] (unless a period is given). Without times the field is "
        "static.")
    period: float | None = Field(
        None, gt=0.0, le=1e12, description="With times: the clock wraps every period seconds "
        "(e.g. 86400 for a daily profile); must exceed times[-1] - times[0]. Between the last "
        "slice and the next period's first the field is linear in time.")
    components: list[FlowComponentIn] | None = Field(
        None, min_length=1, max_length=MAX_COMPONENTS,
        description="Component flows to superpose instead of the grids")
    obstacles: Obstacles | None = Field(
        None, description="Obstacle polygons (GeoJSON geometry or a list of them)")


class FieldSummaryOut(BaseModel):
    """A stored field's metadata."""

    id: str = Field(description="Content digest; the same field always gets the same id")
    name: str | None
    bounds: list[float] = Field(description="[xmin, ymin, xmax, ymax] in metres")
    shape: list[int] = Field(description="[ny, nx] grid nodes")
    spacing: list[float] = Field(description="[dx, dy] node spacing in metres")
    obstacle_count: int
    created: str = Field(description="Upload time, ISO 8601 UTC")
    href: str
    time_range: list[float] | None = Field(None, description="A time-dependent field's "
                                           "[times[0], times[-1]] in seconds; null if static")
    period: float | None = Field(None, description="A time-dependent field's period (s), "
                                 "or null")
    slices: int | None = Field(None, description="A time-dependent field's K slices, or null")
    map_id: str | None = Field(None, description="The occupancy map the field was made on, "
                               "or null")
    frame_id: str | None = Field(None, description="That map's frame (e.g. map), or null")


class FieldOut(FieldSummaryOut):
    """A field's metadata and, with ``include=grids``, its grids and obstacles."""

    density: list[list[float]] | list[list[list[float]]] | None = None
    velocity_x: list[list[float]] | list[list[list[float]]] | None = None
    velocity_y: list[list[float]] | list[list[list[float]]] | None = None
    variance: list[list[float]] | list[list[list[float]]] | None = None
    times: list[float] | None = Field(None, description="A time-dependent field's instants")
    obstacles: list[Geometry] | None = Field(None, description="GeoJSON Polygon and "
                                             "MultiPolygon geometries, metres")
    roadmaps: list["RoadmapStatusOut"] = Field(default_factory=list)


class FieldPage(BaseModel):
    """One page of fields in upload order; pass ``next`` as ``after`` for the next page."""

    items: list[FieldSummaryOut]
    next: str | None


class SamplerName(str, Enum):
    uniform = "uniform"
    halton = "halton"
    lattice = "lattice"


class ConnectionName(str, Enum):
    radius = "radius"
    k_nearest = "k_nearest"


#: What a roadmap id looks like: lower-case hex (24 digits today).
ROADMAP_ID_PATTERN = r"^[0-9a-f]{1,64}$"


class RoadmapSpec(Strict):
    """PRM* roadmap parameters (defaults in parentheses)."""

    samples: int | None = Field(None, ge=2, description="Vertices (service default)",
                                examples=[5000])
    seed: int = Field(0, ge=0, le=2**63 - 1, description="Random seed (0)")
    sampler: SamplerName = Field(SamplerName.halton, description="Vertex placement (halton)")
    connection: ConnectionName = Field(ConnectionName.radius,
                                       description="PRM* neighbour rule (radius)")
    radius_factor: float = Field(1.1, gt=1.0, le=10.0,
                                 description="gamma / gamma* of the PRM* radius (1.1)")
    clearance: float = Field(0.0, ge=0.0, le=1e3,
                             description="Robot radius inflating obstacles, metres (0)")


class RobotSpec(Strict):
    """Speed limits of the robot."""

    min_speed: float = Field(0.05, ge=0.001, le=100.0, description="m/s (0.05)")
    max_speed: float | None = Field(None, ge=0.001, le=100.0,
                                    description="m/s, null for unbounded (null)")


class PlannerName(str, Enum):
    social = "social"
    naive = "naive"


class PlanOptions(Strict):
    """Options shared by plans, batches, matrices and trees."""

    planner: PlannerName = Field(PlannerName.social, description="social (minimally invasive) "
                                 "or naive (shortest length)")
    robot: RobotSpec = Field(default_factory=RobotSpec, description="Speed limits")
    time_weight: float = Field(0.0, ge=0.0, le=1e6, description="lambda: objective adds "
                               "lambda per second of travel (needs robot.max_speed if > 0)")
    roadmap: RoadmapSpec = Field(default_factory=RoadmapSpec, description="PRM* parameters "
                                 "(built on first use); or give roadmap_id instead")
    roadmap_id: str | None = Field(None, pattern=ROADMAP_ID_PATTERN, description="The id of a "
                                   "roadmap of this field (from POST .../roadmaps, or the "
                                   "`roadmap.id` of an answer), to plan on it as it was built, "
                                   "instead of giving `roadmap`: 404 if the field has no such "
                                   "roadmap, 409 (with Retry-After) while it is still being "
                                   "built, 409 if its build failed",
                                   examples=["3f2a9c0d1e4b5a6978c1d2e3"])
    refine: bool = Field(True, description="Refine the roadmap path locally under the exact "
                         "cost (about a millisecond; false: the roadmap path itself, whose "
                         "figures matrices report)")
    depart_at: DepartTime | None = Field(
        None, description="Departure in seconds on the field's clock, for a time-dependent "
        "field (default: its first time): the robot at profile time t meets the field at "
        "depart_at + t. Trees are cached by departure buckets (CROWDPATH_DEPART_BUCKET, 1 s). "
        "A static field accepts and ignores it.", examples=[600])


class CappedPlanOptions(PlanOptions):
    """Options of plans and batches: those of :class:`PlanOptions` and a length cap
    (matrices and trees report roadmap paths of one weighting and take no cap: sending one
    there is a 422 naming it)."""

    max_detour: float | None = Field(
        None, ge=1.0, le=1e6, description="The least invasive path "
        "whose length is at most max_detour times the naive path's length (the `naive` "
        "totals of the answer; a ratio, >= 1). Default: the service's default_max_detour, "
        "unset unless the operator sets one (the paper's objective alone); null opts out of "
        "the service's default.", examples=[1.15])


class ProfileSpec(Strict):
    """How densely a plan's profile is sampled. Samples are those of the integration (pieces
    of half a grid cell), so times and cumulative invasiveness stay exact integrals and the
    last sample carries the totals, whatever the resolution."""

    max_points: int = Field(DEFAULT_PROFILE_POINTS, ge=2, le=MAX_PROFILE_POINTS,
                            description=f"Most samples, spread evenly in arc length "
                            f"({DEFAULT_PROFILE_POINTS})")
    spacing: float | None = Field(None, gt=0.0, le=1e9, description="About this many metres "
                                  "between samples, if that needs no more than max_points "
                                  "(null: max_points evenly)")


class PlanRequest(CappedPlanOptions):
    """Plan from start to goal."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"start": [1, 5], "goal": [9, 5]},
        {"start": [1, 5], "goal": [9, 5], "planner": "social", "refine": True,
         "robot": {"min_speed": 0.1, "max_speed": 1.5}, "time_weight": 0.2,
         "roadmap": {"samples": 20000, "seed": 1}}]})

    start: Point = Field(description="Start [x, y] in metres")
    goal: Point = Field(description="Goal [x, y] in metres")
    profile: ProfileSpec | bool = Field(
        default_factory=ProfileSpec,
        description=f"The speed profile's resolution; true for the default (at most "
                    f"{DEFAULT_PROFILE_POINTS} samples), false to leave the profile out (the "
                    "totals are the same either way)")


#: ROS names (frame ids): letters, digits, underscores, slashes, dots and dashes.
FRAME_ID_PATTERN = r"^[A-Za-z0-9_/.\-]{1,256}$"


class NavPathRequest(PlanRequest):
    """A plan (the body of ``POST .../plan``) as poses for Nav2: poses every
    ``path_density`` metres along its path in the frame ``frame_id``. Its ``profile``
    option is accepted and changes nothing: the timing follows the plan's full profile."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"start": [1, 5], "goal": [9, 5]},
        {"start": [1, 5], "goal": [9, 5], "path_density": 0.1, "frame_id": "map",
         "robot": {"min_speed": 0.1, "max_speed": 1.5}}]})

    path_density: float = Field(
        0.05, gt=0.0, le=1e6, description="Metres of arc length between consecutive poses "
        "(0.05); the last gap, before the goal, may be shorter. A path needing more than "
        "max_nav_poses poses is a 413 naming /path_density")
    frame_id: str = Field("map", pattern=FRAME_ID_PATTERN, description="The frame of the "
                          "path's header and of every pose's (map)")


class ProfileOut(BaseModel):
    """Samples along the path (equal-length arrays); a waypoint appears twice (heading
    changes there)."""

    s: list[float] = Field(description="arc length, m")
    t: list[float] = Field(description="time, s")
    x: list[float] = Field(description="m")
    y: list[float] = Field(description="m")
    speed: list[float] = Field(description="m/s")
    invasiveness_rate: list[float] = Field(description="I = rho (||mu - v||^2 + s2), per s")
    invasiveness: list[float] = Field(description="cumulative integral of I dt")


class TotalsOut(BaseModel):
    """Whole-path figures."""

    invasiveness: float = Field(description="integral of I dt")
    objective: float = Field(description="invasiveness + time_weight * duration")
    length: float = Field(description="m")
    duration: float = Field(description="s")


class RoadmapInfoOut(BaseModel):
    """The roadmap a plan ran on."""

    id: str
    samples: int
    seed: int
    sampler: SamplerName
    connection: ConnectionName
    radius_factor: float
    clearance: float
    vertices: int
    edges: int
    radius: float = Field(description="connection radius r_n, m")


class DetourOut(BaseModel):
    """How a plan with a max_detour met it."""

    max_detour: float = Field(description="The cap: most length / naive length")
    detour: float = Field(description="Achieved: the plan's length / the naive path's length")
    multiplier: float | None = Field(description="Lagrange multiplier on length of the last "
                                     "search (objective units per metre): 0 when the uncapped "
                                     "plan meets the cap, null when no roadmap path but the "
                                     "naive one does")
    binding: bool = Field(description="The uncapped plan is longer than the cap allows")
    naive_only: bool = Field(description="The answer is the naive path (no other path found "
                                         "within the cap is less invasive)")
    searches: int = Field(description="Dijkstras the multiplier search ran")


class PlanOut(BaseModel):
    """A plan, its profile and totals, and the naive plan's totals for comparison."""

    planner: PlannerName
    path: list[list[float]] = Field(description="waypoints [[x, y], ...] in metres")
    profile: ProfileOut | None = Field(None, description="The profile, sampled as the request's "
                                       "profile option asks (left out when it is false, and "
                                       "of batch items by default)")
    invasiveness: float
    objective: float
    length: float = Field(description="m")
    duration: float = Field(description="s")
    naive: TotalsOut
    improvement: float | None = Field(description="1 - invasiveness / naive invasiveness")
    refined: bool
    roadmap: RoadmapInfoOut
    detour: DetourOut | None = Field(None, description="With a max_detour (the request's or "
                                     "the service's default): the cap and how it was met")
    depart_at: float | None = Field(None, description="On a time-dependent field: the "
                                    "departure (s, field clock); null on a static field")
    arrive_at: float | None = Field(None, description="On a time-dependent field: depart_at "
                                    "+ duration; null on a static field")


class LineStringOut(BaseModel):
    """GeoJSON LineString of the path, metres."""

    type: Literal["LineString"]
    coordinates: list[list[float]]


#: A plan's Feature properties: every member of PlanOut but the path (its geometry).
PlanPropertiesOut = create_model(
    "PlanPropertiesOut", __doc__="The plan of a GeoJSON Feature: a PlanOut without its path "
    "(the Feature's geometry).",
    **{name: (info.annotation, info) for name, info in PlanOut.model_fields.items()
       if name != "path"})


class PlanFeatureOut(BaseModel):
    """A plan as a GeoJSON Feature: the path as geometry, the rest as properties."""

    type: Literal["Feature"]
    geometry: LineStringOut
    properties: PlanPropertiesOut


class RosTimeOut(BaseModel):
    """builtin_interfaces/Time: seconds on the field's clock as whole seconds and
    nanoseconds (0 <= nanosec < 10^9)."""

    sec: int
    nanosec: int


class RosHeaderOut(BaseModel):
    """std_msgs/Header."""

    frame_id: str
    stamp: RosTimeOut


class RosPointOut(BaseModel):
    """geometry_msgs/Point, m (z is 0)."""

    x: float
    y: float
    z: float


class RosQuaternionOut(BaseModel):
    """geometry_msgs/Quaternion: the heading yaw as a rotation about z, (0, 0, sin(yaw / 2),
    cos(yaw / 2))."""

    x: float
    y: float
    z: float
    w: float


class RosPoseOut(BaseModel):
    """geometry_msgs/Pose."""

    position: RosPointOut
    orientation: RosQuaternionOut


class RosPoseStampedOut(BaseModel):
    """geometry_msgs/PoseStamped: a pose and when the robot is there (departure + t)."""

    header: RosHeaderOut
    pose: RosPoseOut


class NavTimingOut(BaseModel):
    """When the robot is at a pose and how fast it goes there."""

    t: float = Field(description="s since departure")
    speed: float = Field(description="m/s")


class NavPathOut(BaseModel):
    """A plan as nav_msgs/Path (``header`` and ``poses``), with each pose's ``timing`` (same
    order), the plan's ``totals`` and the ``roadmap`` it ran on."""

    header: RosHeaderOut = Field(description="frame_id, and the departure as the stamp")
    poses: list[RosPoseStampedOut] = Field(description="Every path_density m along the path, "
                                           "the first at the start, the last at the goal")
    timing: list[NavTimingOut] = Field(description="One per pose")
    totals: TotalsOut
    roadmap: RoadmapInfoOut


class PairIn(Strict):
    """One start/goal pair of a batch."""

    start: Point = Field(description="Start [x, y] in metres")
    goal: Point = Field(description="Goal [x, y] in metres")


class BatchRequest(CappedPlanOptions):
    """Several start/goal pairs on one roadmap."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"pairs": [{"start": [1, 5], "goal": [9, 5]}, {"start": [1, 1], "goal": [9, 5]}]}]})

    pairs: list[PairIn] = Field(min_length=1, max_length=MAX_PAIRS, description="Start/goal "
                                "pairs (the service may allow fewer: max_batch)")
    profile: ProfileSpec | bool = Field(False, description="Each plan's profile resolution "
                                        "(as for a plan); false (the default) leaves them out")
    include_profile: bool = Field(False, description="Same as profile: true (kept for older "
                                  "clients)")


class ProblemCode(str, Enum):
    """Every ``code`` a problem detail of the service can carry (its ``type`` is
    ``https://crowdpath.dev/problems/`` + code). New codes come with a new API version."""

    # Core's planning errors (422 unless said).
    invalid_field = "invalid_field"
    invalid_obstacle = "invalid_obstacle"
    invalid_parameter = "invalid_parameter"
    out_of_bounds = "out_of_bounds"
    blocked_point = "blocked_point"
    no_connection = "no_connection"
    no_path = "no_path"
    invalid_tracks = "invalid_tracks"
    invalid_graph = "invalid_graph"


    invalid_map = "invalid_map"
    planning_error = "planning_error"
    limit_exceeded = "limit_exceeded"  # 413
    cancelled = "cancelled"  # 504
    # The HTTP layer's.
    validation_error = "validation_error"  # 422
    malformed_json = "malformed_json"  # 400
    malformed_npz = "malformed_npz"  # 400
    malformed_multipart = "malformed_multipart"  # 400
    untrusted_host = "untrusted_host"  # 400
    unauthorized = "unauthorized"  # 401
    forbidden = "forbidden"  # 403
    cross_site_request = "cross_site_request"  # 403
    not_found = "not_found"  # 404
    method_not_allowed = "method_not_allowed"  # 405
    not_acceptable = "not_acceptable"  # 406
    unsupported_media_type = "unsupported_media_type"  # 415
    too_many_requests = "too_many_requests"  # 429
    too_many_builds = "too_many_builds"  # 429
    internal_error = "internal_error"  # 500
    overloaded = "overloaded"  # 503
    build_queue_full = "build_queue_full"  # 503
    building_elsewhere = "building_elsewhere"  # 503
    build_died = "build_died"  # 503
    build_lost = "build_lost"  # 503, in a failed build's status
    roadmap_not_ready = "roadmap_not_ready"  # 409
    roadmap_failed = "roadmap_failed"  # 409
    build_cancelled = "build_cancelled"  # 409, in a cancelled build's status
    build_too_slow = "build_too_slow"  # 422 (and in a failed build's status)
    roadmap_ready = "roadmap_ready"  # 409
    build_not_cancellable = "build_not_cancellable"  # 409
    build_elsewhere = "build_elsewhere"  # 409
    store_unavailable = "store_unavailable"  # 503
    not_ready = "not_ready"  # 503
    timeout = "timeout"  # 504
    request_timeout = "request_timeout"  # 408: a body that paused or trickled
    insufficient_storage = "insufficient_storage"  # 507
    http_error = "http_error"  # any other HTTP error of the framework


class ProblemItemOut(BaseModel):
    """One validation error: where (a JSON pointer into the request) and what."""

    pointer: str = Field(description="JSON pointer to the input at fault")
    detail: str


class ProblemOut(BaseModel):
    """RFC 9457 problem detail. ``code`` says what went wrong, ``pointer`` (when an input is
    to blame) where; the optional members below appear where they apply."""

    type: str = Field(description="https://crowdpath.dev/problems/ + code")
    title: str
    status: int = Field(description="The HTTP status (or, in a batch, the item's status)")
    detail: str = Field(description="What went wrong and what to change, for people")
    code: ProblemCode
    pointer: str | None = Field(None, description="JSON pointer to the input at fault (into "
                                "the body, or /name for a query parameter)")
    instance: str | None = Field(None, description="The request's path")
    errors: list[ProblemItemOut] | None = Field(None, description="validation_error: every "
                                                "error found (at most 50)")
    id: str | None = Field(None, description="not_found: the unknown id; roadmap_not_ready "
                           "and roadmap_failed: the roadmap's id")
    href: str | None = Field(None, description="roadmap_not_ready and roadmap_failed: the "
                             "roadmap's status, to poll")
    error: "ProblemOut | None" = Field(None, description="roadmap_failed: the problem "
                                         "detail of the failed build")
    limit: str | None = Field(None, description="limit_exceeded and other refusals over a "
                              "limit: what is limited")
    maximum: float | None = Field(None, description="The limit's value (or the most allowed)")
    minimum: float | None = Field(None, description="The least allowed value")
    actual: float | None = Field(None, description="What the request asked for, against "
                                 "maximum")
    point: list[float] | None = Field(None, description="out_of_bounds, blocked_point, "
                                      "no_connection: the point at fault [x, y], m")
    bounds: list[float] | None = Field(None, description="out_of_bounds: the field's "
                                       "[xmin, ymin, xmax, ymax], m")
    clearance: float | None = Field(None, description="blocked_point: the robot radius "
                                    "obstacles were inflated by, m")
    start: list[float] | None = Field(None, description="no_path: the start [x, y], m")
    goal: list[float] | None = Field(None, description="no_path: the goal [x, y], m")
    shape: list[int] | None = Field(None, description="invalid_field: the grid's [ny, nx]")
    expected: list[int] | None = Field(None, description="invalid_field: the [ny, nx] it "
                                       "must have (density's)")
    row: int | None = Field(None, description="invalid_field: grid row at fault")
    slice: int | None = Field(None, description="invalid_field: the slice (index into times) "
                              "of a time-dependent field's grid at fault")
    index: int | None = Field(None, description="invalid_field: the index into times at fault")
    slices: int | None = Field(None, description="invalid_field: how many slices a grid has")
    instants: int | None = Field(None, description="invalid_field: how many instants times "
                                 "has (and so slices each grid must have)")
    span: float | None = Field(None, description="invalid_field: times[-1] - times[0], s "
                               "(a period must exceed it)")
    column: int | None = Field(None, description="invalid_field: grid column at fault")
    feature: int | None = Field(None, description="invalid_graph: index of the feature at "
                                "fault in the route graph's features")
    property: str | None = Field(None, description="invalid_graph: the property at fault "
                                 "(id, startid, endid, metadata, coordinates)")
    line: int | None = Field(None, description="invalid_tracks: line of the file at fault")
    sample: int | None = Field(None, description="invalid_tracks: sample index at fault")
    reason: str | None = Field(None, description="invalid_obstacle: why the geometry is "
                               "invalid; not_ready: store_full or warming_up; overloaded: "
                               "warming_up")
    free_fraction: float | None = Field(None, description="invalid_parameter (samples): the "
                                        "free share of the field's bounds")
    npz: str | None = Field(None, description="limit_exceeded of include=grids: where the "
                            "field's grids can be read instead")
    exit_code: int | None = Field(None, description="build_died: the build worker's exit "
                                  "code, negative for the signal that ended it (-9: killed, "
                                  "e.g. by the kernel for memory)")


class BatchItemOut(BaseModel):
    """One pair's outcome: a plan (status 200) or a problem detail."""

    status: int
    plan: PlanOut | None = None
    problem: ProblemOut | None = None


class BatchOut(BaseModel):
    results: list[BatchItemOut]


class MatrixAnnotation(str, Enum):
    """A figure a matrix can return for each cell."""

    invasiveness = "invasiveness"
    duration = "duration"
    length = "length"
    objective = "objective"


#: Most decimal places a matrix answer may be rounded to (float64 holds about 15-17).
MAX_MATRIX_PRECISION = 15


class MatrixRequest(PlanOptions):
    """Starts x goals."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"starts": [[1, 5], [1, 1]], "goals": [[9, 5], [9, 9]]},
        {"starts": [[1, 5], [1, 1]], "goals": [[9, 5], [9, 9]],
         "annotations": ["duration", "invasiveness"], "precision": 2}]})

    starts: list[Point] = Field(min_length=1, max_length=MAX_MATRIX_POINTS,
                                description="Start points [x, y] in metres (starts x goals "
                                "is limited by the service: max_matrix_cells)")
    goals: list[Point] = Field(min_length=1, max_length=MAX_MATRIX_POINTS,
                               description="Goal points [x, y] in metres")
    annotations: list[MatrixAnnotation] = Field(
        default_factory=lambda: list(MatrixAnnotation), min_length=1, max_length=4,
        description="Which figures to return (default: all four); the others are left out "
        "of the answer, as a routing table's annotations are")
    precision: int | None = Field(None, ge=0, le=MAX_MATRIX_PRECISION, description="Round "
                                  "every figure to this many decimal places (default: full "
                                  "precision), so that large matrices stay small")


class MatrixOut(BaseModel):
    """Figures of the best roadmap path per [start][goal]; null where no path exists. Only
    the requested ``annotations`` are present (by default all four)."""

    invasiveness: list[list[float | None]] | None = Field(None, description="integral of "
                                                          "I dt")
    objective: list[list[float | None]] | None = Field(None, description="invasiveness + "
                                                       "time_weight * duration")
    duration: list[list[float | None]] | None = Field(None, description="s")
    length: list[list[float | None]] | None = Field(None, description="m")
    trees_grown: int = Field(description="Dijkstra runs this request needed")
    problems: list["MatrixPointProblemOut"] = Field(
        default_factory=list, description="Starts and goals that cannot be used (outside "
        "the bounds, inside an obstacle, or seeing no roadmap vertex), starts first, each in "
        "index order: every cell of their rows (starts) or columns (goals) is null; the "
        "other cells are computed. Empty when every point is usable. (When every start or "
        "every goal is unusable the whole request is a 422 instead.)")
    roadmap: RoadmapInfoOut


class MatrixSideName(str, Enum):
    starts = "starts"
    goals = "goals"


class MatrixPointProblemOut(BaseModel):
    """Why one start (a null row) or goal (a null column) of a matrix has no cells."""

    side: MatrixSideName = Field(description="starts: row `index` is null; goals: column "
                                 "`index` is null")
    index: int = Field(description="Position of the point in the request's starts or goals")
    problem: "ProblemOut" = Field(description="What a plan from or to this point answers "
                                  "(its pointer names the point, e.g. /starts/3)")


class TreeDirectionName(str, Enum):
    from_root = "from_root"
    to_root = "to_root"


#: Most vertices a tree request may ask to keep (above any roadmap the service builds).
MAX_TREE_VERTICES = 100_000_000


class TreeArrayName(str, Enum):
    """A per-vertex array a tree answer can include besides points and cost."""

    parent = "parent"
    cost_per_metre = "cost_per_metre"


class TreeRequest(PlanOptions):
    """The shortest-path tree from a root (cost-to-come) or to it (cost-to-go)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"root": [1, 5], "direction": "from_root"}]})

    root: Point = Field(description="Root [x, y] in metres")
    direction: TreeDirectionName = Field(TreeDirectionName.from_root, description="from_root: "
                                         "cost-to-come from the root; to_root: cost-to-go")
    max_vertices: int | None = Field(None, ge=1, le=MAX_TREE_VERTICES, description="Keep "
                                     "only the vertices nearest the root by search weight "
                                     "(cost, ties broken by length), at most this many "
                                     "(null: every reached vertex)")
    radius: float | None = Field(None, ge=0.0, le=1e9, description="Keep only vertices whose "
                                 "tree path to or from the root is at most this many metres "
                                 "long (so also within this straight-line distance; null: "
                                 "no limit)")
    include: list[TreeArrayName] = Field(
        default_factory=lambda: list(TreeArrayName), max_length=2,
        description="Which per-vertex arrays besides points and cost to return (default "
        "both); [] answers the costs only, about half the bytes")


class TreeOut(BaseModel):
    """Tree over the roadmap: vertex i at points[i] (the root last), its parent index (-1
    for the root and unreached vertices), cost to or from the root, and the cost per metre
    of the arc to its parent (null where there is none).

    With ``max_vertices`` or ``radius`` only the kept vertices are listed (in roadmap order,
    the root last) and ``parent`` indexes into this answer's points; every kept vertex's
    parent is kept too, so the answer is still a tree. ``parent`` and ``cost_per_metre`` are
    present only if ``include`` asks for them.

    The tree's costs are those of roadmap paths. A plan to the same vertex may cost less: it
    compares the roadmap path with the direct segment between its two points (and refines
    the path locally), so its cost is at most the tree's, never more."""

    root: list[float]
    direction: TreeDirectionName
    points: list[list[float]]
    parent: list[int] | None = None
    cost: list[float | None]
    cost_per_metre: list[float | None] | None = None
    reached: int = Field(description="Roadmap vertices the tree reaches, whether kept or not "
                         "(the root not counted)")
    roadmap: RoadmapInfoOut


class PointQuery(Strict):
    """Field values and invasiveness at points."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"points": [[5, 5], [1, 1]], "velocities": [[0.5, 0], [0, 0]]}]})

    points: list[Point] = Field(min_length=1, max_length=MAX_QUERY_POINTS,
                                description="Points [x, y] in metres (the service may allow "
                                "fewer: max_points)")
    velocities: list[Velocity] | None = Field(None, max_length=MAX_QUERY_POINTS,
                                              description="Robot velocity [vx, vy] (m/s) at "
                                              "each point; standing still if omitted")
    robot: RobotSpec = Field(default_factory=RobotSpec, description="Speed limits for the "
                             "optimal speed")
    time_weight: float = Field(0.0, ge=0.0, le=1e6, description="lambda for the optimal speed")
    at: DepartTime | None = Field(None, description="Seconds on a time-dependent field's "
                                  "clock: the values at that time (default its first time); "
                                  "a static field accepts and ignores it")


class PointQueryOut(BaseModel):
    density: list[float] = Field(description="people/m^2")
    velocity: list[list[float]] = Field(description="mean crowd velocity, m/s")
    variance: list[float] = Field(description="m^2/s^2")
    optimal_speed: list[float] = Field(description="m/s")
    invasiveness_rate: list[float] = Field(description="I at the given velocities, per s")


class BuildStatusName(str, Enum):
    queued = "queued"
    building = "building"
    ready = "ready"
    failed = "failed"


class BuildStageName(str, Enum):
    """What a build is doing, in order: ``queued``; ``sampling`` vertices in free space;
    finding ``neighbours``; ``collision_checks`` of candidate edges; laying out the
    ``graph``; ``storing`` it; integrating ``arc_costs`` (explicit builds, so plans on the
    roadmap are fast); ``done`` (only with status ready) or ``failed`` (only with status
    failed)."""

    queued = "queued"
    sampling = "sampling"
    neighbours = "neighbours"
    collision_checks = "collision_checks"
    graph = "graph"
    storing = "storing"
    arc_costs = "arc_costs"
    done = "done"
    failed = "failed"


class RoadmapStatusOut(BaseModel):
    """A roadmap build: queued, building, ready or failed. Plan on it with ``roadmap_id``
    set to its ``id``."""

    id: str
    field_id: str
    status: BuildStatusName
    progress: float = Field(description="0..1; 1 only when ready")
    stage: BuildStageName | None = Field(None, description="What the build is doing; done "
                                         "exactly when status is ready")
    params: RoadmapSpec = Field(description="The parameters it was built with, samples "
                                "resolved: the same roadmap as `roadmap` in a request")
    vertices: int | None = None
    edges: int | None = None
    build_seconds: float | None = Field(None, description="Seconds the whole build took "
                                        "(sampling to the roadmap's store write, and for "
                                        "explicit builds its arc costs), once ready")
    error: ProblemOut | None = None
    href: str


class TrackIn(Strict):
    """One pedestrian's samples, in time order."""

    id: Annotated[Union[str, int], Field(description="Track id (unique in the request)")]
    t: list[TrackTime] = Field(max_length=MAX_TRACK_SAMPLES,
                                 description="Times, s (increasing)")
    x: list[TrackCoordinate] = Field(max_length=MAX_TRACK_SAMPLES, description="x, m")
    y: list[TrackCoordinate] = Field(max_length=MAX_TRACK_SAMPLES, description="y, m")


class ObservedInterval(RootModel[list[FiniteFloat]]):
    """[from, to] s in the tracks' clock, from < to."""

    root: list[FiniteFloat] = Field(min_length=2, max_length=2,
                                    description="[from, to] s in the tracks' clock, from < to",
                                    examples=[[0.0, 3600.0]])

    @model_validator(mode="after")
    def _ordered(self) -> ObservedInterval:
        if not self.root[0] < self.root[1]:
            raise ValueError(f"an observed interval needs from < to, got {self.root}")
        return self


class EstimateRequest(Strict):
    """Tracks to estimate a crowd flow field from, and the grid to estimate it on."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"tracks": [{"id": 1, "t": [0, 0.4, 0.8], "x": [1, 1.5, 2], "y": [2, 2, 2]}],
         "cell_size": 0.5, "name": "lobby, morning"}]})

    tracks: list[TrackIn] = Field(min_length=1, max_length=MAX_TRACKS, description="Pedestrian "
                                  "tracks (the service may allow fewer: max_tracks)")
    cell_size: float | None = Field(None, ge=MIN_CELL_SIZE, le=100,
                                    description="Grid spacing, m (0.5)")
    bounds: Annotated[list[Coordinate], Field(min_length=4, max_length=4)] | None = Field(
        None, description="[xmin, ymin, xmax, ymax] m; default: the data's extent + 1 m")
    map_id: MapId | None = Field(
        None, description="A stored occupancy map (POST /v1/maps) to estimate on, instead of "
        "bounds: the grid spans the map's bounds and the map's walls are the field's "
        "obstacles")
    bandwidth: float | None = Field(None, gt=0, le=100, description="Kernel bandwidth, m; "
                                    "chosen by cross-validation if omitted")
    window: Annotated[list[FiniteFloat | None], Field(min_length=2, max_length=2)] | None = \
        Field(None, description="[from, to] s: use only samples with from <= t < to")
    observed: list[ObservedInterval] | None = Field(
        None, min_length=1, max_length=MAX_OBSERVED_INTERVALS,
        description="When the cameras ran: [from, to] s intervals in the tracks' clock "
                    "(merged if they overlap; samples outside them are dropped). Densities "
                    "are people per m^2 while observed, so their total length is the time "
                    "densities are per. Default: inferred from the samples (see max_gap). "
                    "The window intersects them.")
    max_gap: float | None = Field(None, gt=0, le=1e9, description="Without `observed`: a "
                                  "stretch longer than this (s) with no sample anywhere is "
                                  "not observed, so sessions hours or days apart pool "
                                  "without their gaps "
                                  f"({MAX_GAP:g})")
    name: Label | None = Field(None, description="Label of the stored field")
    block_below: float | None = Field(None, ge=0, le=1e6, description="Turn cells whose "
                                      "support (kernel-weighted samples) is below this into "
                                      "obstacles, where unobserved means walls or out of "
                                      "view; by default they stay free with zero density")
    slice: float | None = Field(None, gt=0, le=1e9, allow_inf_nan=False, description=(
        "Estimate a time-dependent field: slices this many seconds apart, each from the "
        "tracks in a window this wide centred on its time (adjusted so that a whole number "
        "of windows tiles the observed span, or the period: the answer's estimate.slice). "
        "One bandwidth for all slices, cross-validated on the time-dependent model unless "
        "given; where a window has few samples its velocities shrink toward the static "
        "estimate of all the tracks, and a window nobody observed is that static estimate. "
        "Default: a static field"))
    period: float | None = Field(None, gt=0, le=1e9, allow_inf_nan=False, description=(
        "With slice: times wrap around this period (s, e.g. 86400 for a daily profile); the "
        "tracks' times are taken modulo it, so every period's samples pool by phase"))


class TrackFileFormat(str, Enum):
    """The layout of a tracks file: ETH/UCY frames (`frame ped_id x y`) or CSV."""

    frames = "frames"
    csv = "csv"


class EstimateSliceOut(BaseModel):
    """What one window of a time-dependent estimate held."""

    time: float = Field(description="The slice's time, s (the window's centre)")
    start: float = Field(description="The window's start, s (phase in [0, period) with one)")
    stop: float = Field(description="The window's end, s (exclusive)")
    tracks: int = Field(description="Tracks giving a velocity in the window")
    velocity_samples: int
    duration: float = Field(description="Observed time in the window, s")
    fallback: Literal["velocity", "all"] | None = Field(description=(
        "None: the window's own estimate; velocity: fewer tracks than needed, so velocity "
        "and variance are the static estimate's (density is the window's); all: nothing "
        "observed in the window, so the slice is the static estimate"))


class EstimateSummaryOut(BaseModel):
    """How a field was estimated."""

    bandwidth: float = Field(description="Kernel bandwidth, m")
    tracks: int
    samples: int
    velocity_samples: int = Field(description="Finite differences used")
    duration: float = Field(description="Observed time, s: the total length of `observed`; "
                            "densities are people per m^2 during it")
    observed: list[list[float]] = Field(description="The observed [from, to] s intervals "
                                        "used: given, or inferred from the samples (gaps over "
                                        "max_gap left out), intersected with the window")
    prior_variance: float = Field(description="Pooled variance sparse nodes shrink to, m^2/s^2")
    cell_size: list[float] = Field(description="[dx, dy] m")
    slice: float | None = Field(None, description="Time-dependent estimates: the slice width "
                                "used, s (the requested slice adjusted to tile the span)")
    period: float | None = Field(None, description="Time-dependent estimates: the period, s")
    static_bandwidth: float | None = Field(None, description="Time-dependent estimates: the "
                                           "bandwidth (m) of the static estimate of all the "
                                           "tracks, which sparse windows shrink toward")
    slices: list[EstimateSliceOut] | None = Field(None, description="Time-dependent "
                                                  "estimates: what each slice's window held")


class EstimatedFieldOut(FieldSummaryOut):
    """The stored field, with how it was estimated."""

    estimate: EstimateSummaryOut


#: A small route graph within a 10 m x 10 m field: three nodes and the corridors between
#: them both ways (edge ids apart from node ids, as in Nav2's graphs).
ROUTE_GRAPH_EXAMPLE: dict[str, Any] = {
    "type": "FeatureCollection", "name": "example_graph",
    "features": [
        {"type": "Feature", "properties": {"id": 0},
         "geometry": {"type": "Point", "coordinates": [1.0, 1.0]}},
        {"type": "Feature", "properties": {"id": 1},
         "geometry": {"type": "Point", "coordinates": [9.0, 1.0]}},
        {"type": "Feature", "properties": {"id": 2, "frame": "map"},
         "geometry": {"type": "Point", "coordinates": [9.0, 9.0]}},
        {"type": "Feature", "properties": {"id": 10, "startid": 0, "endid": 1},
         "geometry": {"type": "LineString", "coordinates": [[1.0, 1.0], [9.0, 1.0]]}},
        {"type": "Feature", "properties": {"id": 11, "startid": 1, "endid": 0},
         "geometry": {"type": "LineString", "coordinates": [[9.0, 1.0], [1.0, 1.0]]}},
        {"type": "Feature", "properties": {"id": 12, "startid": 1, "endid": 2,
                                           "metadata": {"speed_limit": 0.8}},
         "geometry": {"type": "MultiLineString",
                      "coordinates": [[[9.0, 1.0], [9.0, 9.0]]]}},
    ]}


class RouteGraphIn(BaseModel):
    """A Nav2 route-server graph, as its GeoJSON graph file loader reads it: Point features
    are nodes (``properties.id``; ``geometry.coordinates`` [x, y] in metres, the field's
    frame), LineString and MultiLineString features are directed edges
    (``properties.id``, ``startid``, ``endid``; their geometry is not read); other features
    are kept and ignored. Ids are integers in [0, 2^32) or strings of digits. Every member
    is kept in the answer."""

    model_config = ConfigDict(extra="allow",
                              json_schema_extra={"examples": [ROUTE_GRAPH_EXAMPLE]})

    type: Literal["FeatureCollection"] = Field(description="FeatureCollection")
    features: list[dict[str, Any]] = Field(
        max_length=MAX_ROUTE_GRAPH_FEATURES, description="Nodes, edges and any other "
        "features (at most max_route_graph_features)")


class RouteGraphOut(BaseModel):
    """The route graph as sent, every member kept in order, with each edge's
    ``properties.cost`` (cost_scale x the objective of crossing it start -> end, or
    1e30 if it is blocked) and ``properties.metadata`` gaining ``invasiveness``,
    ``duration`` (s), ``length`` (m), ``mean_speed`` (m/s) and ``blocked``."""

    model_config = ConfigDict(extra="allow")

    type: Literal["FeatureCollection"]
    features: list[dict[str, Any]]


class MapUpload(BaseModel):
    """A Nav2 map_server map as multipart/form-data parts: the YAML file and the image it
    names (PGM, PNG or BMP), and options."""

    yaml: bytes = Field(json_schema_extra={"format": "binary"},
                        description="The map's YAML file (image, resolution, origin, negate, "
                        "occupied_thresh, free_thresh, optional mode)")
    image: bytes = Field(json_schema_extra={"format": "binary"},
                         description="The image file the YAML names (its path is not "
                         "followed): PGM, PNG or BMP")
    frame_id: str = Field("map", min_length=1, max_length=MAX_NAME_LENGTH,
                          description="The map's TF frame, for people and robots (part of "
                          "the id)")
    unknown: Literal["obstacle", "free"] = Field(
        "obstacle", description="What unknown pixels (-1) are to the robot (part of the id)")
    name: str | None = Field(None, max_length=MAX_NAME_LENGTH, description="Label; not part "
                             "of the id")
    simplify: float | None = Field(None, gt=0, le=10, description="Smooth the obstacles' "
                                   "pixel staircases by up to this many metres; obstacles "
                                   "never lose a pixel (part of the id when given)")


class MapOut(BaseModel):
    """A stored occupancy map's metadata."""

    id: str = Field(description="Content digest of the YAML, image, frame_id, unknown and "
                    "simplify: the same upload always gets the same id")
    name: str | None
    frame_id: str
    resolution: float = Field(description="Metres per pixel")
    origin: list[float] = Field(description="[x, y] m: the lower-left corner of the image")
    width: int = Field(description="Pixels per row")
    height: int = Field(description="Rows of pixels")
    bounds: list[float] = Field(description="[xmin, ymin, xmax, ymax] in metres")
    free_area: float = Field(description="Area of the pixels the robot may cross, m^2")
    obstacles: int = Field(description="Obstacle polygons (GET .../obstacles.geojson)")
    mode: Literal["trinary", "scale", "raw"]
    unknown: Literal["obstacle", "free"]
    created: str = Field(description="Upload time, ISO 8601 UTC")
    href: str


class MapPage(BaseModel):
    """One page of maps in upload order; pass ``next`` as ``after`` for the next page."""

    items: list[MapOut]
    next: str | None


FieldOut.model_rebuild()
MatrixOut.model_rebuild()
