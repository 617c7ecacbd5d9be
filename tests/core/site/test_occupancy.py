"""Nav2 maps read by map_server's rules: each mode on synthetic images, the row flip, the
origin and bounds, bad YAML keys named, and the real maps."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from core.errors import InvalidMapError, LimitExceededError
from core.site import OccupancyMap, image_size, read_map

DATA = Path(__file__).resolve().parents[4] / "shared" / "data" / "maps" / "nav2"


def encode(array: np.ndarray, fmt: str, mode: str | None = None) -> bytes:
    """An image file of an (h, w) or (h, w, c) uint8 array, image row 0 first."""
    buffer = io.BytesIO()
    Image.fromarray(np.asarray(array, dtype=np.uint8), mode).save(buffer, format=fmt)
    return buffer.getvalue()


def yaml_of(**overrides) -> str:
    keys = {"image": "map.pgm", "resolution": 0.05, "origin": [0.0, 0.0, 0.0], "negate": 0,
            "occupied_thresh": 0.65, "free_thresh": 0.196} | overrides
    return "\n".join(f"{k}: {v}" for k, v in keys.items() if v is not None) + "\n"


def trinary_rule(shade: np.ndarray, negate: bool, occupied: float, free: float) -> np.ndarray:
    occ = shade if negate else 1.0 - shade
    return np.where(occ > occupied, 100, np.where(occ < free, 0, -1))


# -- modes -----------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["PPM", "PNG", "BMP"])
@pytest.mark.parametrize("negate", [0, 1])
def test_trinary_thresholds_the_shade_of_every_grey_level(fmt, negate):
    levels = np.arange(256, dtype=np.uint8).reshape(16, 16)
    m = read_map(yaml_of(negate=negate), encode(levels, fmt))
    expected = trinary_rule(levels / 255.0, bool(negate), 0.65, 0.196)
    assert np.array_equal(m.values, np.flipud(expected))
    assert m.mode == "trinary" and m.values.dtype == np.int8


def test_colour_pixels_use_the_mean_of_their_channels():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, size=(9, 11, 3))
    m = read_map(yaml_of(mode="trinary"), encode(rgb, "PNG"))
    expected = trinary_rule(rgb.sum(axis=2) / 3.0 / 255.0, False, 0.65, 0.196)
    assert np.array_equal(m.values, np.flipud(expected))


def test_trinary_averages_the_opacity_in_with_the_colour():
    """map_server pushes MaxRGB - alphaQuantum (its alpha quantum is a transparency, so
    this is Pillow's alpha) into the channel mean."""
    rng = np.random.default_rng(2)
    rgba = rng.integers(0, 256, size=(8, 8, 4))
    rgba[0, 0] = (0, 0, 0, 255)  # opaque black: (0 + 0 + 0 + 1) / 4 = 0.25 -> occ 0.75
    m = read_map(yaml_of(), encode(rgba, "PNG", "RGBA"))
    shade = (rgba[:, :, :3].sum(axis=2) + rgba[:, :, 3]) / 4.0 / 255.0
    assert np.array_equal(m.values, np.flipud(trinary_rule(shade, False, 0.65, 0.196)))
    assert m.values[-1, 0] == 100


def test_scale_mode_interpolates_between_thresholds_and_transparency_is_unknown():
    rng = np.random.default_rng(3)
    rgba = rng.integers(0, 256, size=(10, 12, 4))
    rgba[:, :6, 3] = 255  # half opaque
    occupied, free = 0.8, 0.2
    m = read_map(yaml_of(mode="scale", occupied_thresh=occupied, free_thresh=free),
                 encode(rgba, "PNG", "RGBA"))
    occ = 1.0 - rgba[:, :, :3].sum(axis=2) / 3.0 / 255.0
    expected = np.where(occ > occupied, 100, np.where(
        occ < free, 0, np.rint((occ - free) / (occupied - free) * 100)))
    expected = np.where(rgba[:, :, 3] < 255, -1, expected)
    assert np.array_equal(m.values, np.flipud(expected))
    assert m.mode == "scale"


def test_scale_mode_of_an_opaque_grey_image_has_no_unknown():
    levels = np.arange(256, dtype=np.uint8).reshape(16, 16)
    m = read_map(yaml_of(mode="scale", occupied_thresh=1.0, free_thresh=0.0),
                 encode(levels, "PPM"))
    assert np.array_equal(np.sort(np.unique(m.values)), np.arange(101))


def test_raw_mode_keeps_levels_0_to_100_and_the_rest_is_unknown():
    levels = np.arange(256, dtype=np.uint8).reshape(16, 16)
    m = read_map(yaml_of(mode="raw"), encode(levels, "PPM"))
    expected = np.where(levels <= 100, levels.astype(int), -1)
    assert np.array_equal(m.values, np.flipud(expected))


# -- geometry --------------------------------------------------------------------------------
def test_the_first_image_row_is_the_top_of_the_map():
    image = np.full((4, 6), 255, dtype=np.uint8)
    image[0, 1] = 0  # top row, second column
    m = read_map(yaml_of(), encode(image, "PPM"))
    assert m.values[m.height - 1, 1] == 100
    assert np.count_nonzero(m.values == 100) == 1


@pytest.mark.parametrize("origin, res, shape", [((0.0, 0.0), 0.05, (3, 7)),
                                                ((-15.1, -25.0), 0.03, (11, 4)),
                                                ((2.5, -1.0), 1.0, (1, 1))])
def test_bounds_span_width_and_height_pixels_from_the_origin(origin, res, shape):
    image = np.full(shape, 255, dtype=np.uint8)
    m = read_map(yaml_of(resolution=res, origin=[origin[0], origin[1], 0]),
                 encode(image, "PPM"))
    xmin, ymin, xmax, ymax = m.bounds
    assert (xmin, ymin) == origin
    assert xmax == pytest.approx(origin[0] + shape[1] * res, abs=1e-12)
    assert ymax == pytest.approx(origin[1] + shape[0] * res, abs=1e-12)
    assert (m.height, m.width) == shape
    assert m.free_area == pytest.approx(shape[0] * shape[1] * res ** 2)


def test_unknown_pixels_block_or_not_as_asked():
    image = np.array([[0, 128, 255]], dtype=np.uint8)  # occupied, unknown, free
    as_obstacle = read_map(yaml_of(), encode(image, "PPM"))
    as_free = read_map(yaml_of(), encode(image, "PPM"), unknown="free")
    assert as_obstacle.blocked.tolist() == [[True, True, False]]
    assert as_free.blocked.tolist() == [[True, False, False]]
    assert as_free.free_area == pytest.approx(2 * 0.05 ** 2)


# -- errors ----------------------------------------------------------------------------------
WHITE = encode(np.full((2, 2), 255, dtype=np.uint8), "PPM")
NOISE = encode(np.random.default_rng(0).integers(0, 256, (64, 64)), "PNG")


@pytest.mark.parametrize("overrides, key", [
    ({"resolution": None}, "yaml.resolution"), ({"resolution": 0}, "yaml.resolution"),
    ({"resolution": "fine"}, "yaml.resolution"), ({"origin": None}, "yaml.origin"),
    ({"origin": "[1, 2]"}, "yaml.origin"), ({"origin": "[0, 0, 0.5]"}, "yaml.origin"),
    ({"negate": None}, "yaml.negate"), ({"negate": 2}, "yaml.negate"),
    ({"occupied_thresh": None}, "yaml.occupied_thresh"),
    ({"occupied_thresh": 1.5}, "yaml.occupied_thresh"),
    ({"free_thresh": -0.1}, "yaml.free_thresh"), ({"mode": "fancy"}, "yaml.mode"),
    ({"image": None}, "yaml.image"),
])
def test_a_bad_yaml_key_is_named(overrides, key):
    with pytest.raises(InvalidMapError) as caught:
        read_map(yaml_of(**overrides), WHITE)
    assert caught.value.parameter == key
    assert key in caught.value.message


@pytest.mark.parametrize("text", ["- a list\n", "key: [unclosed\n", b"\xff\xfe\x00bad"])
def test_yaml_that_is_no_mapping_is_refused(text):
    with pytest.raises(InvalidMapError) as caught:
        read_map(text, WHITE)
    assert caught.value.parameter == "yaml"


def test_negate_may_be_a_boolean():
    image = np.array([[0, 255]], dtype=np.uint8)
    assert read_map(yaml_of(negate="true"), encode(image, "PPM")).values.tolist() == [[0, 100]]


@pytest.mark.parametrize("image", [b"", b"not an image", NOISE[:len(NOISE) // 2]])
def test_an_unreadable_image_is_named(image):
    with pytest.raises(InvalidMapError) as caught:
        read_map(yaml_of(), image)
    assert caught.value.parameter == "image"


def test_a_bad_unknown_option_is_named():
    with pytest.raises(InvalidMapError) as caught:
        read_map(yaml_of(), WHITE, unknown="maybe")
    assert caught.value.parameter == "unknown"


def test_the_pixel_limit_is_checked_from_the_header():
    image = encode(np.full((30, 40), 255, dtype=np.uint8), "PNG")
    assert image_size(image) == (40, 30)
    with pytest.raises(LimitExceededError) as caught:
        read_map(yaml_of(), image, max_pixels=1199)
    assert caught.value.parameter == "image"
    assert read_map(yaml_of(), image, max_pixels=1200).width == 40


def test_the_map_is_frozen():
    m = read_map(yaml_of(), WHITE)
    assert isinstance(m, OccupancyMap)
    with pytest.raises(ValueError):
        m.values[0, 0] = 100


# -- the real maps ---------------------------------------------------------------------------
def real(name: str) -> OccupancyMap:
    if not DATA.is_dir():
        pytest.skip(f"no map data at {DATA}")
    return read_map((DATA / f"{name}.yaml").read_bytes(), (DATA / f"{name}.pgm").read_bytes())


def test_the_depot_is_30_by_15_metres():
    m = real("depot")
    xmin, ymin, xmax, ymax = m.bounds
    assert (xmin, ymin) == (0.0, 0.0)
    assert xmax == pytest.approx(30, abs=0.5) and ymax == pytest.approx(15, abs=0.5)
    assert xmax == pytest.approx(m.width * 0.05) and ymax == pytest.approx(m.height * 0.05)
    assert set(np.unique(m.values)) <= {0, 100, -1}
    assert 0 < m.free_area < (xmax - xmin) * (ymax - ymin)


def test_the_warehouse_origin_and_size():
    m = real("warehouse")
    assert m.origin == (-15.1, -25.0)
    assert (m.width, m.height) == (1006, 1674)
    assert m.resolution == 0.03
    assert np.count_nonzero(m.values == -1) > 0  # unknown outside the walls


def test_the_turtlebot_sandbox_defaults_to_trinary():
    m = real("tb3_sandbox")
    assert m.mode == "trinary" and m.origin == (-10.0, -10.0)
    assert m.bounds[2] == pytest.approx(-10 + m.width * 0.05)


def test_the_depot_speed_mask_reads_in_scale_mode():
    m = real("depot_speed")
    assert m.mode == "scale"
    assert m.values.min() >= -1 and m.values.max() <= 100
