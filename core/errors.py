"""Domain errors of the planning library.

Every error carries a stable machine-readable ``code``, a message that says what is wrong and
what to fix, the name of the offending input (``parameter``, e.g. ``"density"`` or
``"start"``) when there is one, and structured ``context``. No HTTP notions live here: the
service maps codes to status codes in one table.
"""

from __future__ import annotations

from typing import Any


class PlanningError(Exception):
    """Base class of every error raised by :mod:`core` on bad input or impossible queries."""

    code = "planning_error"

    def __init__(self, message: str, *, parameter: str | None = None, **context: Any) -> None:
        super().__init__(message)
        self.message = message
        self.parameter = parameter
        self.context = context


class InvalidFieldError(PlanningError):
    """The crowd flow field is malformed (shapes, non-finite or negative values, bounds)."""

    code = "invalid_field"


class InvalidObstacleError(InvalidFieldError):
    """An obstacle polygon is empty, invalid (e.g. self-intersecting) or not a polygon."""

    code = "invalid_obstacle"


class InvalidParameterError(PlanningError):
    """A planning parameter (roadmap size, speeds, time weight, ...) is out of range."""

    code = "invalid_parameter"


class OutOfBoundsError(PlanningError):
    """A query point lies outside the field's bounds."""

    code = "out_of_bounds"


class BlockedPointError(PlanningError):
    """A query point lies inside an (inflated) obstacle."""

    code = "blocked_point"


class NoConnectionError(PlanningError):
    """A free query point cannot see any roadmap vertex, so it cannot join the roadmap."""

    code = "no_connection"


class NoPathError(PlanningError):
    """Start and goal lie in different connected components of the roadmap."""

    code = "no_path"


class InvalidGraphError(PlanningError):
    """A route graph (a Nav2 route-server GeoJSON document) cannot be read: not a
    FeatureCollection, a node or edge without a usable id, an edge naming no node, two
    nodes with one id. ``parameter`` is the path of the member at fault (e.g.
    ``features[3].properties.endid``); ``feature`` (context) its feature's index."""

    code = "invalid_graph"


class LimitExceededError(PlanningError):
    """A request exceeds a configured size limit (samples, grid cells, batch size...)."""

    code = "limit_exceeded"


class CancelledError(PlanningError):
    """A computation stopped because its caller cancelled it (see :mod:`core.compute.cancel`)."""

    code = "cancelled"


class InvalidMapError(PlanningError):
    """A robot site's occupancy map (a Nav2 map_server YAML and its image) cannot be read:
    a YAML key is missing or out of range, the mode is unknown, the origin is rotated or the
    image is unreadable. ``parameter`` names the key (``"yaml.resolution"``) or ``"image"``."""

    code = "invalid_map"
