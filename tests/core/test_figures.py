"""Figures are real, non-blank PNGs of the expected size."""

from __future__ import annotations

import io

import numpy as np
import pytest
from matplotlib.image import imread

from core import Planner, RoadmapParams, TreeDirection
from core.figures import auto_layer, plan_figure, png_bytes, tree_figure
from core.scenarios import SCENARIOS

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def decode(data: bytes) -> np.ndarray:
    assert data[:8] == PNG_SIGNATURE
    return imread(io.BytesIO(data), format="png")


@pytest.fixture(scope="module")
def hall():
    scene = SCENARIOS["concert_hall"]()
    planner = Planner(scene.field)
    params = RoadmapParams(samples=1500)
    result = planner.plan(scene.start, scene.goal, roadmap=params)
    return scene, planner, params, result


def test_plan_figure_is_a_non_blank_png_of_the_requested_width(hall):
    scene, _, _, result = hall
    image = decode(png_bytes(plan_figure(scene.field, result.path, result.baseline_path,
                                         scene.start, scene.goal, width_px=640)))
    assert image.shape[1] == 640 and image.shape[0] > 200
    # Not blank: many distinct colours, and far from uniformly white.
    rgb = (image[..., :3] * 255).astype(int).reshape(-1, 3)
    assert len(np.unique(rgb, axis=0)) > 50
    assert rgb.mean() < 250


def test_tree_figure_is_a_non_blank_png(hall):
    scene, planner, params, _ = hall
    tree = planner.tree(scene.start, TreeDirection.FROM_ROOT, params)
    image = decode(png_bytes(tree_figure(scene.field, tree, width_px=500)))
    assert image.shape[1] == 500
    assert image[..., :3].std() > 0.05


def test_auto_layer_picks_variance_where_density_is_uniform():
    assert auto_layer(SCENARIOS["variance"]().field) == "variance"
    assert auto_layer(SCENARIOS["density"]().field) == "density"
