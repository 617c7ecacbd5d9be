"""Obstacle polygons of blocked pixels: exactly the blocked pixels (area, centres in and
out), merged regions, never shrunk by simplifying, and fast on the largest real map."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import ndimage

from core.site import blocked_polygons, blocked_rectangles, read_map

DATA = Path(__file__).resolve().parents[4] / "shared" / "data" / "maps" / "nav2"

grids = st.integers(1, 14).flatmap(lambda h: st.integers(1, 14).flatmap(
    lambda w: arrays(bool, (h, w))))
placements = st.tuples(st.sampled_from([0.03, 0.05, 0.1, 1.0]),
                       st.tuples(st.floats(-50, 50), st.floats(-50, 50)))


def centres(shape, resolution, origin):
    rows, cols = np.indices(shape)
    return (origin[0] + (cols + 0.5) * resolution, origin[1] + (rows + 0.5) * resolution)


@settings(max_examples=150, deadline=None)
@given(grids, placements)
def test_polygons_cover_exactly_the_blocked_pixels(blocked, placement):
    resolution, origin = placement
    polygons = blocked_polygons(blocked, resolution, origin)
    count = int(blocked.sum())
    area = sum(p.area for p in polygons)
    assert area == pytest.approx(count * resolution ** 2, rel=1e-9, abs=1e-12)
    assert all(p.is_valid and p.geom_type == "Polygon" for p in polygons)
    union = shapely.union_all(polygons)
    x, y = centres(blocked.shape, resolution, origin)
    inside = shapely.contains_xy(union, x, y) if polygons else np.zeros(blocked.shape, bool)
    assert np.array_equal(inside, blocked)
    # merged: no more pieces than 4-connected regions, no fewer than 8-connected ones
    four = ndimage.label(blocked)[1]
    eight = ndimage.label(blocked, structure=np.ones((3, 3)))[1]
    assert eight <= len(polygons) <= four


@settings(max_examples=100, deadline=None)
@given(grids)
def test_rectangles_tile_the_blocked_pixels_without_overlap(blocked):
    rectangles = blocked_rectangles(blocked)
    painted = np.zeros(blocked.shape, dtype=int)
    for c0, r0, c1, r1 in rectangles:  # (the test's own painter; the code has no loop)
        painted[r0:r1, c0:c1] += 1
    assert np.array_equal(painted, blocked.astype(int))


@settings(max_examples=100, deadline=None)
@given(grids, st.sampled_from([0.05, 0.2, 1.0]))
def test_simplified_obstacles_never_shrink(blocked, tolerance):
    original = blocked_polygons(blocked, 0.1, (0.0, 0.0))
    simplified = blocked_polygons(blocked, 0.1, (0.0, 0.0), simplify=tolerance)
    if not original:
        assert simplified == []
        return
    cover = shapely.union_all(simplified)
    assert shapely.union_all(original).difference(cover).area <= 1e-12
    # and grow by at most the tolerance
    assert cover.difference(shapely.union_all(original).buffer(tolerance + 1e-9)).area <= 1e-9


def test_holes_are_kept():
    blocked = np.ones((5, 5), dtype=bool)
    blocked[2, 2] = False
    (polygon,) = blocked_polygons(blocked, 1.0, (0.0, 0.0))
    assert len(polygon.interiors) == 1 and polygon.area == 24


def test_a_free_grid_has_no_polygons():
    assert blocked_polygons(np.zeros((3, 4), dtype=bool), 0.05, (0.0, 0.0)) == []


def test_the_warehouse_reads_and_polygonises_within_two_seconds():
    if not DATA.is_dir():
        pytest.skip(f"no map data at {DATA}")
    yaml_text, image = (DATA / "warehouse.yaml").read_bytes(), (DATA / "warehouse.pgm").read_bytes()
    started = time.perf_counter()
    m = read_map(yaml_text, image)
    polygons = blocked_polygons(m.blocked, m.resolution, m.origin)
    seconds = time.perf_counter() - started
    assert seconds < 2.0
    assert sum(p.area for p in polygons) == pytest.approx(
        np.count_nonzero(m.blocked) * m.resolution ** 2, rel=1e-9)
