"""A field's optimal speed as a Nav2 speed mask: a map_server image in ``scale`` mode whose
cells read back as the speed limit in percent of the robot's maximum, with the map YAML and
the CostmapFilterInfo server parameters that tell Nav2's speed filter how to read it.

map_server (nav2_map_server, map_io.cpp) turns a pixel p of an 8-bit image into an
occupancy value: shade = p / 255, occ = 1 - shade (negate 0), and in scale mode with
free_thresh 0 and occupied_thresh 1 the value rint((occ - 0) / (1 - 0) * 100). The speed
filter of type 1 (speed limit in percent) then limits the speed to base + multiplier *
value percent of the maximum, and reads 0 as no limit. :func:`speed_pixels` picks the pixel
that reads back as each percentage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from core.cost.model import CostModel, optimal_speed
from core.errors import InvalidParameterError
from core.field.crowd import CrowdField

#: Cells sampled at once: bounds the sampling's temporaries (~200 B a point) to ~50 MB
#: whatever the mask's size.
CHUNK_CELLS = 1 << 18

#: map_server's reading of the mask (the YAML written by :func:`map_yaml`).
FREE_THRESH = 0.0
OCCUPIED_THRESH = 1.0


@dataclass(frozen=True, eq=False)
class SpeedMask:
    """Speed limits on a grid of square cells: ``percent`` (ny, nx) uint8, row 0 the top
    (largest y, as images and map_server go), each the optimal speed at the cell's centre in
    percent of the maximum speed (1..100), 0 on obstacles; ``origin`` (x, y) m the lower-left
    corner of the bottom-left cell; ``resolution`` m the side of a cell."""

    percent: np.ndarray
    origin: tuple[float, float]
    resolution: float

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx) cells."""
        return self.percent.shape  # type: ignore[return-value]

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """x (nx,) and y (ny,) m of the cell centres, y by row (row 0 the top)."""
        ny, nx = self.shape
        x0, y0 = self.origin
        x = x0 + (np.arange(nx) + 0.5) * self.resolution
        y = y0 + (ny - 0.5 - np.arange(ny)) * self.resolution
        return x, y


def mask_shape(width: float, height: float, resolution: float) -> tuple[int, int]:
    """(ny, nx) cells of ``resolution`` m covering a ``width`` x ``height`` m rectangle from
    its lower-left corner (the last row and column may reach past it when the resolution
    does not divide it)."""
    if not math.isfinite(max(width, height) / resolution):
        raise InvalidParameterError(f"resolution {resolution} m is too fine to count the "
                                    "cells of the bounds", parameter="resolution")
    # 1e-9 of a cell: a side that is a multiple of the resolution up to rounding gets no
    # sliver column.
    nx = max(1, math.ceil(width / resolution - 1e-9))
    ny = max(1, math.ceil(height / resolution - 1e-9))
    return ny, nx


def speed_mask(field: CrowdField, model: CostModel, resolution: float) -> SpeedMask:
    """The speed mask of a static ``field`` under ``model`` (whose ``max_speed``, m/s, is the
    100 %): cells of ``resolution`` m from the field's lower-left corner over its bounds,
    each holding the optimal speed v* (:func:`core.cost.model.optimal_speed`, clamped to the
    model's limits) at its centre as a percentage of max_speed, rounded, at least 1 (the
    speed filter reads 0 as no limit); cells whose centre lies in or on an obstacle hold 0.
    Centres past the bounds (a resolution that does not divide them) take the values at the
    bounds. Raises :class:`InvalidParameterError` without a max_speed or for a resolution
    that is not a positive finite length."""
    if model.max_speed is None:
        raise InvalidParameterError("a speed mask needs the robot's max_speed (its 100 %)",
                                    parameter="max_speed")
    if not (math.isfinite(resolution) and resolution > 0):
        raise InvalidParameterError(f"resolution must be a positive finite length (m), got "
                                    f"{resolution}", parameter="resolution")
    b = field.bounds
    ny, nx = mask_shape(b.width, b.height, resolution)
    mask = SpeedMask(np.empty((ny, nx), dtype=np.uint8), (b.xmin, b.ymin), float(resolution))
    x, y = mask.centres()
    blocked = shapely.union_all(np.asarray(field.obstacles, dtype=object)) if field.obstacles \
        else None
    if blocked is not None:
        shapely.prepare(blocked)
    flat = mask.percent.reshape(-1)
    rows = max(1, CHUNK_CELLS // nx)
    for top in range(0, ny, rows):  # row bands: bounded memory, each band vectorised
        gx, gy = np.meshgrid(x, y[top:top + rows])
        points = np.column_stack([gx.ravel(), gy.ravel()])
        s = field.sample(points)  # clamped to the bounds
        v = optimal_speed(s.density, np.sum(s.velocity**2, axis=1) + s.variance, model)
        percent = np.clip(np.rint(100.0 * v / model.max_speed), 1, 100)
        if blocked is not None:
            percent[shapely.intersects_xy(blocked, points[:, 0], points[:, 1])] = 0
        flat[top * nx:top * nx + len(points)] = percent
    mask.percent.setflags(write=False)
    return mask


def speed_pixels(percent: np.ndarray) -> np.ndarray:
    """The 8-bit pixels (uint8) map_server reads back as ``percent`` (integers 0..100) in
    scale mode (negate 0, thresholds 0 and 1): p = round(2.55 (100 - percent)). Then
    100 (1 - p / 255) is within 0.5 / 2.55 < 0.5 of the percentage, so rint gives it back."""
    percent = np.asarray(percent)
    return np.rint(2.55 * (100 - percent.astype(np.float64))).astype(np.uint8)


def pgm_bytes(percent: np.ndarray) -> bytes:
    """A binary (P5) 8-bit PGM of the percentages (ny, nx) 0..100, row 0 the top, encoded
    by :func:`speed_pixels`."""
    pixels = speed_pixels(percent)
    ny, nx = pixels.shape
    return f"P5\n{nx} {ny}\n255\n".encode("ascii") + np.ascontiguousarray(pixels).tobytes()


def map_yaml(image: str, resolution: float, origin: tuple[float, float]) -> str:
    """The map_server YAML of a speed mask image: scale mode, thresholds 0 and 1, not
    negated, ``resolution`` m a pixel and ``origin`` (x, y) m the lower-left pixel's
    corner (yaw 0)."""
    return (f"image: {image}\n"
            "mode: scale\n"
            f"resolution: {float(resolution)!r}\n"
            f"origin: [{float(origin[0])!r}, {float(origin[1])!r}, 0.0]\n"
            "negate: 0\n"
            f"occupied_thresh: {OCCUPIED_THRESH!r}\n"
            f"free_thresh: {FREE_THRESH!r}\n")


def filter_info_yaml(filter_info_topic: str = "/costmap_filter_info",
                     mask_topic: str = "/speed_filter_mask",
                     node: str = "costmap_filter_info_server") -> str:
    """The ROS 2 parameters of Nav2's CostmapFilterInfo server for a speed mask: type 1
    (speed limit in percent of the maximum), base 0 and multiplier 1, so the limit is the
    mask's value itself in percent; the topics it announces the filter and the mask on."""
    return (f"{node}:\n"
            "  ros__parameters:\n"
            "    use_sim_time: false\n"
            "    type: 1\n"
            f"    filter_info_topic: \"{filter_info_topic}\"\n"
            f"    mask_topic: \"{mask_topic}\"\n"
            "    base: 0.0\n"
            "    multiplier: 1.0\n")
