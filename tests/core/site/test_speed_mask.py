"""Laws of speed masks (core.site.speed_mask): read back by map_server's scale rule, the
cells hold the optimal speed in percent of the maximum at their centres, obstacles 0,
placed by their YAML where the values were computed."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import shapely
import yaml

from core import CostModel, CrowdField, optimal_speed
from core.errors import InvalidParameterError
from core.site import filter_info_yaml, map_yaml, pgm_bytes, speed_mask, speed_pixels
from core.site.speed_mask import mask_shape
from tests.core.conftest import blob_field, vortex_field
from tests.core.site.map_server import read_map, read_pgm


def test_every_percentage_reads_back_through_map_servers_scale_rule():
    percent = np.arange(101).reshape(1, -1)
    meta, values = read_map(map_yaml("m.pgm", 0.05, (0.0, 0.0)), pgm_bytes(percent))
    assert meta["mode"] == "scale" and meta["negate"] == 0
    np.testing.assert_array_equal(values, percent)
    # (and the pixels are the ones map_server's formula inverts, one per percentage)
    assert len(np.unique(speed_pixels(percent))) == 101


def expected_percent(field: CrowdField, model: CostModel, x: np.ndarray,
                     y: np.ndarray) -> np.ndarray:
    points = np.column_stack([x.ravel(), y.ravel()])
    s = field.sample(points)
    v = optimal_speed(s.density, np.sum(s.velocity**2, axis=1) + s.variance, model)
    return (100 * v / model.max_speed).reshape(x.shape)


@pytest.mark.parametrize("resolution", [0.25, 0.1, 0.3])
@pytest.mark.parametrize("model", [CostModel(min_speed=0.05, max_speed=1.5),
                                   CostModel(min_speed=0.3, max_speed=0.8),
                                   CostModel(min_speed=0.05, max_speed=2.0, time_weight=0.5)])
def test_cells_read_back_as_the_optimal_speed_at_their_centres(resolution, model):
    obstacles = [shapely.box(4.0, 4.0, 6.0, 6.0), shapely.Point(2, 8).buffer(0.7)]
    field = vortex_field(obstacles=obstacles)
    mask = speed_mask(field, model, resolution)
    meta, values = read_map(map_yaml("speed_mask.pgm", mask.resolution, mask.origin),
                            pgm_bytes(mask.percent))
    ny, nx = values.shape
    assert (ny, nx) == mask.shape == mask_shape(10.0, 10.0, resolution)
    # The YAML places pixel (row, col) (row 0 the top) at origin + (col + 1/2, ny - row - 1/2)
    # * resolution, as map_server does; the values there are the optimal speed's percentage.
    x0, y0, _ = meta["origin"]
    r = meta["resolution"]
    cx = x0 + (np.arange(nx) + 0.5) * r
    cy = y0 + (ny - np.arange(ny) - 0.5) * r
    gx, gy = np.meshgrid(cx, cy)
    blocked = shapely.intersects_xy(shapely.union_all(obstacles), gx, gy)
    assert blocked.any() and (values[blocked] == 0).all()
    free = ~blocked
    want = expected_percent(field, model, gx, gy)
    assert np.abs(values[free] - want[free]).max() <= 0.5 + 1e-9  # rounded
    assert values[free].min() >= 1 and values.max() <= 100
    if math.isclose(10.0 / resolution, round(10.0 / resolution)):
        # A resolution dividing the bounds: the mask covers them exactly.
        assert (x0, y0) == (0.0, 0.0)
        assert x0 + nx * r == pytest.approx(10.0) and y0 + ny * r == pytest.approx(10.0)


def test_a_resolution_that_does_not_divide_the_bounds_covers_them():
    mask = speed_mask(blob_field(), CostModel(max_speed=1.5), 0.3)
    ny, nx = mask.shape
    assert nx * 0.3 >= 10.0 > (nx - 1) * 0.3 and ny * 0.3 >= 10.0 > (ny - 1) * 0.3


def test_slow_speeds_are_at_least_one_percent_and_fast_ones_at_most_a_hundred():
    # A standing crowd (v* = 1 m/s from variance 1) under a fast robot: 1 / 1000 -> 0.1 %,
    # kept at 1 (0 would mean no limit to the speed filter); under a slow one clamped to 100.
    field = blob_field()
    slow = speed_mask(field, CostModel(min_speed=0.001, max_speed=1000.0), 0.5)
    assert (slow.percent == 1).all()
    fast = speed_mask(field, CostModel(min_speed=0.05, max_speed=0.5), 0.5)
    assert (fast.percent == 100).all()


def test_a_large_mask_is_sampled_in_bands_with_the_same_values(monkeypatch):
    module = sys.modules["core.site.speed_mask"]  # (core.site.speed_mask is the function)

    field = vortex_field(obstacles=[shapely.box(4.0, 4.0, 6.0, 6.0)])
    model = CostModel(max_speed=1.5)
    whole = speed_mask(field, model, 0.1).percent
    monkeypatch.setattr(module, "CHUNK_CELLS", 7)  # one row a band
    np.testing.assert_array_equal(speed_mask(field, model, 0.1).percent, whole)


def test_a_mask_needs_a_maximum_speed_and_a_positive_resolution():
    field = blob_field()
    with pytest.raises(InvalidParameterError):
        speed_mask(field, CostModel(), 0.1)
    for resolution in (0.0, -1.0, float("nan"), float("inf"), 5e-324):
        with pytest.raises(InvalidParameterError):
            speed_mask(field, CostModel(max_speed=1.0), resolution)


def test_the_pgm_is_binary_8_bit_with_row_0_the_top():
    percent = np.array([[100, 50], [1, 0]], dtype=np.uint8)
    data = pgm_bytes(percent)
    assert data.startswith(b"P5\n2 2\n255\n") and len(data) == len(b"P5\n2 2\n255\n") + 4
    np.testing.assert_array_equal(read_pgm(data), speed_pixels(percent))
    assert read_pgm(data)[0, 0] == 0 and read_pgm(data)[1, 1] == 255


def test_the_filter_info_parameters_make_the_limit_the_value_in_percent():
    params = yaml.safe_load(filter_info_yaml())["costmap_filter_info_server"]["ros__parameters"]
    assert params["type"] == 1  # SPEED_FILTER_PERCENT
    assert (params["base"], params["multiplier"]) == (0.0, 1.0)
    assert params["mask_topic"] == "/speed_filter_mask"
    assert params["filter_info_topic"] == "/costmap_filter_info"


def test_a_speed_mask_reads_back_through_the_services_own_map_reader():
    """The mask's PGM and YAML, read by core.site.read_map (the reader of POST /v1/maps, by
    map_server's scale rule), give back every cell's percentage, placed where it was
    computed: the same cells, bottom row first, the same origin and resolution."""
    from core.site import read_map as read_site_map

    field = vortex_field()
    mask = speed_mask(field, CostModel(max_speed=1.5), 0.25)
    read = read_site_map(map_yaml("speed_mask.pgm", mask.resolution, mask.origin),
                         pgm_bytes(mask.percent))
    assert read.mode == "scale"
    assert read.resolution == mask.resolution and read.origin == tuple(mask.origin)
    np.testing.assert_array_equal(read.values, np.flipud(mask.percent).astype(np.int8))
