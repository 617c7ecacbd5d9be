"""Crowd flow fields: density, mean velocity and velocity variance on a regular grid.

A :class:`CrowdField` holds four grids of shape (ny, nx) whose nodes span the bounds
inclusively (row 0 at ymin, column 0 at xmin) plus the obstacle polygons of the workspace.
Values between nodes are bilinear. Fields are immutable (read-only arrays) and identified by
a content digest, so they can key caches and be shared between threads.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from core.errors import InvalidFieldError, InvalidObstacleError

GRID_NAMES = ("density", "velocity_x", "velocity_y", "variance")

#: Largest magnitude accepted for grid values and coordinates: far beyond any crowd or site,
#: small enough that the cost arithmetic cannot overflow.
MAX_MAGNITUDE = 1e6


class Bounds(NamedTuple):
    """Axis-aligned workspace rectangle in metres."""

    xmin: float
    ymin: float
    xmax: float
    ymax: float

    @property
    def width(self) -> float:
        return self.xmax - self.xmin

    @property
    def height(self) -> float:
        return self.ymax - self.ymin

    @property
    def area(self) -> float:
        return self.width * self.height


class FlowSample(NamedTuple):
    """Field values at N points: density (N,) 1/m^2, velocity (N, 2) m/s, variance (N,) m^2/s^2."""

    density: np.ndarray
    velocity: np.ndarray
    variance: np.ndarray


@dataclass(frozen=True)
class FlowComponent:
    """One component flow of a superposition: its own density, velocity and variance grids.

    Grids are (ny, nx) arrays in the same layout as :class:`CrowdField`; ``variance`` is the
    scalar variance E||V - mu_i||^2 of this component's velocities (m^2/s^2).
    """

    density: np.ndarray
    velocity_x: np.ndarray
    velocity_y: np.ndarray
    variance: np.ndarray


def _has_negative_zero(values: np.ndarray) -> bool:
    """Whether an array holds -0.0 (one comparison and, where it has zeros, a sign test)."""
    zeros = values == 0
    return bool(zeros.any() and np.signbit(values[zeros]).any())


def _digest_of(bounds: Sequence[float], grids: Sequence[np.ndarray],
               obstacles: Sequence[BaseGeometry]) -> str:
    """The v1 content digest of a field's values exactly as given (signed zeros included)."""
    hasher = hashlib.sha256(b"crowdpath-field-v1")
    hasher.update(np.asarray(bounds, dtype="<f8").tobytes())
    hasher.update(np.asarray(grids[0].shape, dtype="<i8").tobytes())
    for grid in grids:
        hasher.update(np.ascontiguousarray(grid, dtype="<f8").tobytes())
    for polygon in obstacles:
        hasher.update(shapely.to_wkb(polygon, byte_order=1))
    return hasher.hexdigest()[:32]


#: Memory a shapely polygon holds beyond its coordinates' 16 bytes each, with its Python
#: object (measured: about 530 B for a box, 250 B for a 40-gon; rounded up as a bound).
POLYGON_OVERHEAD_BYTES = 600


def obstacle_nbytes(obstacles: Sequence[BaseGeometry]) -> int:
    """Approximate memory obstacles hold, in bytes: 16 a coordinate and
    :data:`POLYGON_OVERHEAD_BYTES` a polygon (GEOS's allocations are not visible to Python,
    so this is an estimate from measured resident memory, rounded up)."""
    if not obstacles:
        return 0
    coordinates = int(shapely.get_num_coordinates(np.asarray(obstacles, dtype=object)).sum())
    return 16 * coordinates + POLYGON_OVERHEAD_BYTES * len(obstacles)


def _readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _as_grid(name: str, values: object, shape: tuple[int, int] | None) -> np.ndarray:
    try:
        grid = np.array(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidFieldError(
            f"{name} must be a rectangular grid of numbers ({exc})", parameter=name
        ) from None
    if grid.ndim != 2:
        raise InvalidFieldError(
            f"{name} must be a 2-D grid (ny rows of nx values), got {grid.ndim} dimension(s)",
            parameter=name,
        )
    if grid.shape[0] < 2 or grid.shape[1] < 2:
        raise InvalidFieldError(
            f"{name} needs at least 2 x 2 nodes to interpolate, got {grid.shape[0]} x "
            f"{grid.shape[1]}",
            parameter=name,
        )
    if shape is not None and grid.shape != shape:
        raise InvalidFieldError(
            f"{name} has shape {grid.shape[0]} x {grid.shape[1]} but density has "
            f"{shape[0]} x {shape[1]}: all grids must have the same shape",
            parameter=name,
            shape=list(grid.shape),
            expected=list(shape),
        )
    if not np.all(np.isfinite(grid)):
        row, col = np.argwhere(~np.isfinite(grid))[0]
        raise InvalidFieldError(
            f"{name} has a non-finite value (NaN or infinity) at row {row}, column {col}",
            parameter=name,
            row=int(row),
            column=int(col),
        )
    if np.any(np.abs(grid) > MAX_MAGNITUDE):
        row, col = np.argwhere(np.abs(grid) > MAX_MAGNITUDE)[0]
        raise InvalidFieldError(
            f"{name} is {grid[row, col]:g} at row {row}, column {col}; values must be within "
            f"±{MAX_MAGNITUDE:g} (people/m^2, m/s, m^2/s^2)", parameter=name,
            row=int(row), column=int(col))
    return np.ascontiguousarray(grid)


def _check_non_negative(name: str, grid: np.ndarray) -> None:
    if np.any(grid < 0):
        row, col = np.argwhere(grid < 0)[0]
        raise InvalidFieldError(
            f"{name} must be >= 0 but is {grid[row, col]:g} at row {row}, column {col}",
            parameter=name,
            row=int(row),
            column=int(col),
        )


#: Largest |x|, |y| of bounds and obstacle vertices (m): far beyond any venue, and small
#: enough that extents, squares and geometry operations stay finite.
MAX_COORDINATE = 1e9


def _check_bounds(bounds: Sequence[float]) -> Bounds:
    try:
        values = [float(v) for v in bounds]
    except (TypeError, ValueError):
        raise InvalidFieldError(
            "bounds must be four numbers [xmin, ymin, xmax, ymax]", parameter="bounds"
        ) from None
    if len(values) != 4 or not all(np.isfinite(values)):
        raise InvalidFieldError(
            "bounds must be four finite numbers [xmin, ymin, xmax, ymax]", parameter="bounds"
        )
    box = Bounds(*values)
    if any(abs(v) > MAX_COORDINATE for v in values):
        raise InvalidFieldError(
            f"bounds must be within ±{MAX_COORDINATE:g} m, got {values}", parameter="bounds")
    if not (box.xmax > box.xmin and box.ymax > box.ymin):
        raise InvalidFieldError(
            f"bounds are empty or inverted: need xmin < xmax and ymin < ymax, got {values}",
            parameter="bounds",
        )
    return box


def _check_obstacles(obstacles: Sequence[BaseGeometry]) -> tuple[shapely.Polygon, ...]:
    polygons: list[shapely.Polygon] = []
    for index, geometry in enumerate(obstacles):
        where = f"obstacles[{index}]"
        if not isinstance(geometry, (shapely.Polygon, shapely.MultiPolygon)):
            raise InvalidObstacleError(
                f"{where} must be a Polygon or MultiPolygon, got {geometry.geom_type}",
                parameter=where,
            )
        if geometry.is_empty:
            raise InvalidObstacleError(f"{where} is empty", parameter=where)
        # Before any geometry operation: GEOS overflows on coordinates near 1e308.
        coordinates = shapely.get_coordinates(geometry)
        if not np.all(np.abs(coordinates) <= MAX_COORDINATE):
            raise InvalidObstacleError(
                f"{where} has a vertex beyond ±{MAX_COORDINATE:g} m (the largest bounds a "
                "field may have); clip it to the field's bounds", parameter=where,
                reason="coordinates out of range")
        if not geometry.is_valid:
            reason = shapely.is_valid_reason(geometry)
            raise InvalidObstacleError(
                f"{where} is not a valid polygon ({reason}); fix self-intersections or "
                "ring orientation, e.g. by splitting it into simple polygons",
                parameter=where,
                reason=reason,
            )
        parts = geometry.geoms if isinstance(geometry, shapely.MultiPolygon) else [geometry]
        polygons.extend(shapely.normalize(part) for part in parts)
    return tuple(polygons)


def _check_free_space(box: Bounds, polygons: Sequence[shapely.Polygon]) -> None:
    """Raise InvalidObstacleError (naming ``obstacles``) if the obstacles leave no free
    space inside the bounds: nothing could be planned on such a field. The union is only
    formed when the obstacles' areas inside the bounds add up to the bounds' area at least,
    so a field whose obstacles cannot cover it costs one intersection per polygon."""
    if not polygons:
        return
    area = shapely.box(*box)
    inside = shapely.intersection(np.asarray(polygons, dtype=object), area)
    if float(np.sum(shapely.area(inside))) < area.area * (1 - 1e-12):
        return
    free = area.difference(shapely.union_all(inside))
    if free.is_empty or free.area <= area.area * 1e-12:
        raise InvalidObstacleError(
            f"the obstacles cover the whole field [{box.xmin:g}, {box.ymin:g}, {box.xmax:g}, "
            f"{box.ymax:g}], leaving no free space to plan in; leave some of it free",
            parameter="obstacles", bounds=list(box))


@dataclass(frozen=True, eq=False)
class CrowdField:
    """A crowd flow field over a bounded 2-D workspace with obstacles.

    Grids are (ny, nx) float64 arrays, node (i, j) at x = xmin + j * dx, y = ymin + i * dy;
    density in people/m^2, velocities in m/s, variance (E||V - mu||^2) in m^2/s^2. Build one
    with :meth:`from_grids` or :meth:`superpose`, which validate their input.
    """

    bounds: Bounds
    density: np.ndarray
    velocity_x: np.ndarray
    velocity_y: np.ndarray
    variance: np.ndarray
    obstacles: tuple[shapely.Polygon, ...] = ()
    digest: str = field(init=False)
    _cells: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # -0.0 and 0.0 are one value: kept as 0.0, so that the digest (a field's id) cannot
        # tell them apart and a snapshot a + w (b - a) of a field constant in time (which
        # makes 0.0 of -0.0) is its slices' field, digest included.
        for name in GRID_NAMES:
            grid = getattr(self, name)
            if _has_negative_zero(grid):
                object.__setattr__(self, name, _readonly(grid + 0.0))
        object.__setattr__(self, "bounds", Bounds(*(float(v) + 0.0 for v in self.bounds)))
        if self.obstacles and _has_negative_zero(shapely.get_coordinates(self.obstacles)):
            object.__setattr__(self, "obstacles", tuple(shapely.transform(
                np.asarray(self.obstacles, dtype=object), lambda xy: xy + 0.0)))
        grids = np.stack([self.density, self.velocity_x, self.velocity_y, self.variance])
        g00, g01 = grids[:, :-1, :-1], grids[:, :-1, 1:]
        g10, g11 = grids[:, 1:, :-1], grids[:, 1:, 1:]
        cells = np.concatenate([g00, g01 - g00, g10 - g00, g11 - g01 - g10 + g00])
        # Cell-major (cell, term, quantity): a cell's 16 coefficients are adjacent (two cache
        # lines), so compiled code reads a sample's values from one place.
        by_cell = np.ascontiguousarray(cells.reshape(4, 4, -1).transpose(2, 0, 1))
        object.__setattr__(self, "_cells", _readonly(by_cell))
        object.__setattr__(self, "digest", self._compute_digest())

    @classmethod
    def from_grids(
        cls,
        bounds: Sequence[float],
        density: object,
        velocity_x: object,
        velocity_y: object,
        variance: object,
        obstacles: Sequence[BaseGeometry] = (),
    ) -> "CrowdField":
        """Validate grids (same shape, finite, density and variance >= 0) and build a field.

        Raises :class:`InvalidFieldError` naming the offending grid and node, or
        :class:`InvalidObstacleError` for a bad polygon.
        """
        box = _check_bounds(bounds)
        rho = _as_grid("density", density, None)
        grids = [rho] + [
            _as_grid(name, values, rho.shape)
            for name, values in zip(GRID_NAMES[1:], (velocity_x, velocity_y, variance))
        ]
        _check_non_negative("density", grids[0])
        _check_non_negative("variance", grids[3])
        polygons = _check_obstacles(obstacles)
        _check_free_space(box, polygons)
        return cls(box, *(_readonly(g) for g in grids), obstacles=polygons)

    @classmethod
    def superpose(
        cls,
        bounds: Sequence[float],
        components: Sequence[FlowComponent],
        obstacles: Sequence[BaseGeometry] = (),
    ) -> "CrowdField":
        """Mix component flows into one field (moments of the mixture of their velocities).

        rho = sum rho_i, mu = sum rho_i mu_i / rho, s2 = sum rho_i (s2_i + ||mu_i - mu||^2) / rho;
        where rho = 0 the mixture has mu = 0 and s2 = 0.
        """
        if not components:
            raise InvalidFieldError("a superposition needs at least one component flow",
                                    parameter="components")
        checked = []
        shape = None
        for k, comp in enumerate(components):
            prefix = f"components[{k}]."
            grids = []
            for name in GRID_NAMES:
                grid = _as_grid(prefix + name, getattr(comp, name), shape)
                shape = grid.shape
                grids.append(grid)
            _check_non_negative(prefix + "density", grids[0])
            _check_non_negative(prefix + "variance", grids[3])
            checked.append(grids)
        rho_i = np.stack([g[0] for g in checked])
        mu_i = np.stack([np.stack([g[1], g[2]], axis=-1) for g in checked])
        s2_i = np.stack([g[3] for g in checked])
        rho = rho_i.sum(axis=0)
        occupied = rho > 0
        safe_rho = np.where(occupied, rho, 1.0)
        mu = np.einsum("k...,k...c->...c", rho_i, mu_i) / safe_rho[..., None]
        spread = np.sum((mu_i - mu[None]) ** 2, axis=-1)
        s2 = np.sum(rho_i * (s2_i + spread), axis=0) / safe_rho
        mu[~occupied] = 0.0
        s2[~occupied] = 0.0
        return cls.from_grids(bounds, rho, mu[..., 0], mu[..., 1], s2, obstacles)

    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape (ny, nx)."""
        return self.density.shape  # type: ignore[return-value]

    @property
    def spacing(self) -> tuple[float, float]:
        """Grid spacing (dx, dy) in metres."""
        ny, nx = self.shape
        return self.bounds.width / (nx - 1), self.bounds.height / (ny - 1)

    @property
    def cells(self) -> np.ndarray:
        """Bilinear coefficients ((ny - 1) (nx - 1), 4, 4) of every cell, read-only:
        [cell, term, quantity], quantities (rho, mu_x, mu_y, s2), terms their values at the
        cell's lower-left node, their x slopes, y slopes and cross terms, all per grid unit
        (see :meth:`interpolate_grid`); cell (row, col) is row * (nx - 1) + col."""
        return self._cells

    @property
    def nbytes(self) -> int:
        """Memory the field holds, in bytes: its grids, their cell coefficients and its
        obstacles (:func:`obstacle_nbytes`), so that a cache counts what it really keeps."""
        return self.grid_nbytes + obstacle_nbytes(self.obstacles)

    @property
    def grid_nbytes(self) -> int:
        """Memory of the grids and their cell coefficients alone, in bytes."""
        return int(self._cells.nbytes + 4 * self.density.nbytes)

    def sample(self, points: np.ndarray) -> FlowSample:
        """Bilinear field values at points (N, 2) in metres; points are clamped to the bounds."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        xmin, ymin, _, _ = self.bounds
        dx, dy = self.spacing
        values = self.interpolate_grid((points[:, 0] - xmin) / dx, (points[:, 1] - ymin) / dy)
        return FlowSample(values[0], values[1:3].T.copy(), values[3])

    def interpolate_grid(self, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """Bilinear (rho, mu_x, mu_y, s2) as a (4, N) array at fractional grid coordinates.

        gx = (x - xmin) / dx and gy = (y - ymin) / dy; coordinates are clamped to the grid.
        This is the hot loop of cost integration, hence grid units and a transposed result.
        """
        ny, nx = self.shape
        gx = np.clip(gx, 0.0, nx - 1.0)
        gy = np.clip(gy, 0.0, ny - 1.0)
        col = np.minimum(gx.astype(np.intp), nx - 2)
        row = np.minimum(gy.astype(np.intp), ny - 2)
        tx = gx - col
        ty = gy - row
        # One gather of the cell's 16 bilinear coefficients (4 values x 4 terms) per point;
        # np.take is much faster than fancy indexing for this.
        c = np.take(self._cells, row * (nx - 1) + col, axis=0).transpose(1, 2, 0)
        values = c[0] + c[1] * tx
        values += (c[2] + c[3] * tx) * ty
        return values

    def _compute_digest(self) -> str:
        return _digest_of(self.bounds, (self.density, self.velocity_x, self.velocity_y,
                                        self.variance), self.obstacles)

    @classmethod
    def restore(
        cls,
        digest: str,
        bounds: Sequence[float],
        density: object,
        velocity_x: object,
        velocity_y: object,
        variance: object,
        obstacles: Sequence[BaseGeometry] = (),
    ) -> "CrowdField":
        """Build a stored field again under the digest it was stored with (its id).

        Fields stored before signed zeros were kept as 0.0 may hold -0.0, and their digest is
        that of the values as written: such a field is rebuilt as any field (0.0 for -0.0)
        but keeps its digest, so its id, its roadmaps' ids and the caches keyed by it stay
        what they were. Raises :class:`InvalidFieldError` when neither the field's digest nor
        that of the values as written is ``digest`` (the record is not what was stored).
        """
        field_ = cls.from_grids(bounds, density, velocity_x, velocity_y, variance, obstacles)
        if field_.digest != digest:
            grids = [_as_grid(name, values, None) for name, values in
                     zip(GRID_NAMES, (density, velocity_x, velocity_y, variance))]
            if _digest_of(_check_bounds(bounds), grids, _check_obstacles(obstacles)) != digest:
                raise InvalidFieldError(f"stored field {digest} does not match its digest")
            object.__setattr__(field_, "digest", digest)
        return field_


def uniform_field(
    bounds: Sequence[float],
    density: float,
    velocity: tuple[float, float] = (0.0, 0.0),
    variance: float = 0.0,
    shape: tuple[int, int] = (2, 2),
    obstacles: Sequence[BaseGeometry] = (),
) -> CrowdField:
    """A field with the same density (1/m^2), velocity (m/s) and variance (m^2/s^2) everywhere."""
    ones = np.ones(shape)
    return CrowdField.from_grids(
        bounds, density * ones, velocity[0] * ones, velocity[1] * ones, variance * ones, obstacles
    )
