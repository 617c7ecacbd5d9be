"""Nav2 occupancy maps read exactly as nav2_map_server's ``map_io.cpp`` reads them.

A map is a YAML text naming the image's resolution (m/pixel), origin (the world position of
the image's lower-left pixel corner, m), thresholds and mode, and the image itself (PGM, PNG,
BMP: anything Pillow decodes). Every pixel becomes one occupancy value of the ROS
``OccupancyGrid`` convention: 0 free, 100 occupied, -1 unknown, 1..99 (scale mode) a
probability in percent. The image's first row is the map's top (largest y); the grid kept
here has row 0 at the bottom, as the world's y axis and the crowd fields' grids do.
"""

from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import yaml
from PIL import Image, UnidentifiedImageError

from core.errors import InvalidMapError, LimitExceededError
from core.field.crowd import MAX_COORDINATE

#: Largest pixel (m): a map's bounds must stay within the fields' coordinates.
MAX_RESOLUTION = 1000.0

#: The ROS OccupancyGrid values.
FREE, OCCUPIED, UNKNOWN = 0, 100, -1
MODES = ("trinary", "scale", "raw")
UNKNOWN_AS = ("obstacle", "free")

MapMode = Literal["trinary", "scale", "raw"]


@dataclass(frozen=True, eq=False)
class OccupancyMap:
    """An occupancy grid placed in the world: ``values`` (height, width) int8 with row 0 the
    bottom row (smallest y), pixel (i, j) covering x in [x0 + j res, x0 + (j + 1) res] and
    y in [y0 + i res, y0 + (i + 1) res] m, where (x0, y0) is ``origin``. ``unknown`` says
    whether unknown pixels (-1) block the robot ("obstacle") or not ("free")."""

    resolution: float
    origin: tuple[float, float]
    values: np.ndarray
    mode: MapMode = "trinary"
    unknown: Literal["obstacle", "free"] = "obstacle"
    blocked: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        values = np.asarray(self.values, dtype=np.int8)
        values.setflags(write=False)
        object.__setattr__(self, "values", values)
        blocked = values == OCCUPIED
        if self.unknown == "obstacle":
            blocked |= values == UNKNOWN
        blocked.setflags(write=False)
        object.__setattr__(self, "blocked", blocked)

    @property
    def width(self) -> int:
        """Pixels per row (along x)."""
        return int(self.values.shape[1])

    @property
    def height(self) -> int:
        """Rows (along y)."""
        return int(self.values.shape[0])

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) in metres: the outer edges of the outer pixels."""
        x, y = self.origin
        return (x, y, x + self.width * self.resolution, y + self.height * self.resolution)

    @property
    def free_area(self) -> float:
        """Area of the pixels that do not block the robot, m^2."""
        return float(self.blocked.size - np.count_nonzero(self.blocked)) * self.resolution ** 2


@dataclass(frozen=True)
class MapParameters:
    """The YAML's keys, checked: what map_server's ``loadMapYaml`` reads."""

    image: str
    resolution: float
    origin: tuple[float, float]
    negate: bool
    occupied_thresh: float
    free_thresh: float
    mode: MapMode


def read_map(yaml_text: bytes | str, image: bytes, unknown: str = "obstacle",
             max_pixels: int | None = None) -> OccupancyMap:
    """The occupancy map of a Nav2 map_server YAML text and the bytes of the image it names
    (the YAML's ``image`` path is required but not followed: the image is given). Pixels
    become occupancy values by map_server's rules for the YAML's mode (trinary by default;
    scale; raw), the image's top row becoming the grid's last. ``unknown`` ("obstacle" or
    "free") says what unknown pixels are to the robot. An image of more than ``max_pixels``
    pixels (width x height, read from its header before any pixel is decoded) raises
    LimitExceededError; a bad YAML key, mode or image raises InvalidMapError naming it."""
    if unknown not in UNKNOWN_AS:
        raise InvalidMapError(f"unknown must be one of {', '.join(UNKNOWN_AS)}, not "
                              f"{unknown!r}", parameter="unknown")
    params = read_parameters(yaml_text)
    picture = open_image(image, max_pixels)
    values = occupancy_values(picture, params)
    return OccupancyMap(params.resolution, params.origin, np.flipud(values), params.mode,
                        unknown)  # type: ignore[arg-type]


def read_parameters(yaml_text: bytes | str) -> MapParameters:
    """The checked keys of a map_server YAML text (InvalidMapError naming ``yaml.<key>``)."""
    try:
        data = yaml.safe_load(yaml_text)
    except yaml.YAMLError as exc:
        raise InvalidMapError(f"the map YAML does not parse: {exc}", parameter="yaml") from None
    except (ValueError, RecursionError) as exc:  # e.g. undecodable bytes
        raise InvalidMapError(f"the map YAML cannot be read: {exc}", parameter="yaml") from None
    if not isinstance(data, dict):
        raise InvalidMapError("the map YAML must be a mapping of keys (image, resolution, "
                              "origin, negate, occupied_thresh, free_thresh, mode)",
                              parameter="yaml")
    image = _required(data, "image")
    if not isinstance(image, str) or not image:
        raise _bad("image", "must be the image's file name (a string)")
    resolution = _number(data, "resolution")
    if not 0 < resolution <= MAX_RESOLUTION:
        raise _bad("resolution", f"must be > 0 and at most {MAX_RESOLUTION:g} (metres per "
                   f"pixel), got {resolution}")
    origin = _required(data, "origin")
    if (not isinstance(origin, list) or len(origin) != 3
            or not all(_finite(v) is not None for v in origin)):
        raise _bad("origin", "must be [x, y, yaw]: three finite numbers (m, m, rad)")
    if max(abs(_finite(origin[0])), abs(_finite(origin[1]))) > MAX_COORDINATE:
        raise _bad("origin", f"x and y must be within +-{MAX_COORDINATE:g} m")
    if _finite(origin[2]) != 0.0:
        raise _bad("origin", f"yaw must be 0: rotated maps are not supported (got "
                   f"{origin[2]} rad); rotate the image instead")
    negate = _required(data, "negate")
    if isinstance(negate, bool):
        negated = negate
    elif isinstance(negate, int) and negate in (0, 1):
        negated = bool(negate)
    else:
        raise _bad("negate", f"must be 0 or 1 (or a boolean), got {str(negate)[:40]!r}")
    occupied, free = _number(data, "occupied_thresh"), _number(data, "free_thresh")
    for key, value in (("occupied_thresh", occupied), ("free_thresh", free)):
        if not 0.0 <= value <= 1.0:
            raise _bad(key, f"must be within [0, 1], got {value}")
    mode = data.get("mode", "trinary")
    if mode not in MODES:
        raise _bad("mode", f"must be one of {', '.join(MODES)}, got {str(mode)[:40]!r}")
    return MapParameters(image, resolution, (float(origin[0]), float(origin[1])), negated,
                         occupied, free, mode)


def _required(data: dict[str, Any], key: str) -> Any:
    if key not in data or data[key] is None:
        raise _bad(key, "is required (a Nav2 map YAML names image, resolution, origin, "
                   "negate, occupied_thresh and free_thresh)")
    return data[key]


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _finite(value: Any) -> float | None:
    """A YAML number as a finite float, or None (not a number, infinite, NaN, or an integer
    too large for a float)."""
    if not _is_number(value):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None


def _number(data: dict[str, Any], key: str) -> float:
    value = _required(data, key)
    number = _finite(value)
    if number is None:
        raise _bad(key, f"must be a finite number, got {str(value)[:40]!r}")
    return number


def _bad(key: str, problem: str) -> InvalidMapError:
    return InvalidMapError(f"yaml.{key} {problem}", parameter=f"yaml.{key}")


def image_size(image: bytes) -> tuple[int, int]:
    """(width, height) in pixels from an image's header, without decoding its pixels
    (InvalidMapError naming ``image`` if it is no image Pillow reads)."""
    with _opened(image) as picture:
        return picture.size


def open_image(image: bytes, max_pixels: int | None = None) -> Image.Image:
    """The decoded image, once its header says it has at most ``max_pixels`` pixels."""
    with _opened(image) as picture:
        width, height = picture.size
        if max_pixels is not None and width * height > max_pixels:
            raise LimitExceededError(
                f"the map image has {width} x {height} = {width * height} pixels; at most "
                f"{max_pixels} are allowed", parameter="image", limit="map image pixels",
                maximum=max_pixels, actual=width * height)
        try:
            picture.load()
        except (OSError, ValueError, SyntaxError) as exc:  # truncated or corrupt pixel data
            raise InvalidMapError(f"the map image cannot be decoded: {exc}",
                                  parameter="image") from None
        return picture


class _opened:
    """Pillow's lazy open of image bytes as a context (the header only; pixels on load)."""

    def __init__(self, image: bytes) -> None:
        self._image = image

    def __enter__(self) -> Image.Image:
        try:
            with warnings.catch_warnings():
                # Our own pixel limit is the one that applies; Pillow's bomb check raises
                # anyway far beyond it.
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                return Image.open(io.BytesIO(self._image))
        except Image.DecompressionBombError as exc:
            raise LimitExceededError(f"the map image is too large to decode: {exc}",
                                     parameter="image", limit="map image pixels") from None
        except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
            raise InvalidMapError(f"the map image cannot be read (PGM, PNG or BMP): {exc}",
                                  parameter="image") from None

    def __exit__(self, *exc: object) -> None:
        return None


#: Pillow modes of one channel of more than 8 bits: shade = value / 65535.
WIDE_GRAY = ("I;16", "I;16L", "I;16B", "I;16N", "I")


def channels(picture: Image.Image) -> tuple[np.ndarray, np.ndarray | None]:
    """The image's colour (height, width, 3) and alpha (height, width) (None: no alpha
    channel) as floats within [0, 1], image row 0 first. Grey images give their one channel
    three times, as GraphicsMagick's red, green and blue of a grey pixel are equal."""
    if picture.mode in WIDE_GRAY:
        grey = np.asarray(picture, dtype=np.float64) / 65535.0
        return np.repeat(grey[:, :, None], 3, axis=2), None
    has_alpha = picture.mode in ("RGBA", "LA", "PA", "La", "RGBa") or (
        picture.mode == "P" and "transparency" in picture.info)
    rgba = np.asarray(picture.convert("RGBA" if has_alpha else "RGB"), dtype=np.float64)
    rgba /= 255.0
    return rgba[:, :, :3], (rgba[:, :, 3] if has_alpha else None)


def occupancy_values(picture: Image.Image, params: MapParameters) -> np.ndarray:
    """The int8 occupancy value of every pixel (image row 0 first), by map_io.cpp's rules.

    shade = the mean of red, green and blue (in trinary mode with an alpha channel, the
    opacity joins the mean: map_server's ``MaxRGB - alphaQuantum``, its alpha quantum being a
    transparency); occ = shade if negate else 1 - shade. Trinary: occ > occupied_thresh is
    100, occ < free_thresh is 0, else -1. Scale: a pixel not fully opaque is -1, then the
    same two thresholds, else rint((occ - free) / (occupied - free) * 100). Raw: round(shade *
    255) if within 0..100, else -1."""
    colour, alpha = channels(picture)
    if params.mode == "trinary" and alpha is not None:
        shade = (colour.sum(axis=2) + alpha) / 4.0
    else:
        shade = colour.mean(axis=2)
    occ = shade if params.negate else 1.0 - shade
    occupied, free = params.occupied_thresh, params.free_thresh
    if params.mode == "raw":
        # std::round rounds halves away from zero (np.round would round them to even)
        level = np.floor(shade * 255.0 + 0.5)
        return np.where((level >= FREE) & (level <= OCCUPIED), level, UNKNOWN).astype(np.int8)
    values = np.full(occ.shape, UNKNOWN, dtype=np.int8)
    if params.mode == "scale":
        with np.errstate(divide="ignore", invalid="ignore"):  # occupied == free: no middle
            middle = np.nan_to_num(np.rint((occ - free) / (occupied - free) * 100.0))
        between = (occ <= occupied) & (occ >= free)
        values[between] = middle[between].astype(np.int8)
    values[occ > occupied] = OCCUPIED
    values[occ < free] = FREE
    if params.mode == "scale" and alpha is not None:
        values[alpha < 1.0] = UNKNOWN
    return values
