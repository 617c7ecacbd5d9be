"""Figures are real, non-blank PNGs of the expected size."""

from __future__ import annotations

import io

import numpy as np
import pytest
from matplotlib.image import imread

from core import Planner, RoadmapParams, TreeDirection
from core.paper.figures import auto_layer, plan_figure, png_bytes, tree_figure
from core.paper.scenarios import SCENARIOS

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


def test_heat_map_pixels_are_centred_on_the_grid_nodes():
    # Nodes span the bounds inclusively; imshow centres values in pixels, so node j must be
    # the centre of pixel j (a half-cell shift would move every hot spot).
    from core import uniform_field
    from core.paper.figures import draw_field, new_figure

    field = uniform_field((2.0, -1.0, 12.0, 4.0), 1.0, shape=(6, 11))
    fig, ax = new_figure(field, 400)
    draw_field(fig, ax, field, "density", arrows=False)
    image = ax.get_images()[0]
    x0, x1, y0, y1 = image.get_extent()
    ny, nx = field.shape
    centres_x = x0 + (np.arange(nx) + 0.5) * (x1 - x0) / nx
    centres_y = y0 + (np.arange(ny) + 0.5) * (y1 - y0) / ny
    np.testing.assert_allclose(centres_x, np.linspace(2.0, 12.0, nx))
    np.testing.assert_allclose(centres_y, np.linspace(-1.0, 4.0, ny))
    assert ax.get_xlim() == (2.0, 12.0) and ax.get_ylim() == (-1.0, 4.0)


def test_pictures_drawn_by_threads_at_once_are_the_pictures_drawn_one_at_a_time(hall):
    """No lock serialises pictures: each figure is its own, so concurrent drawing must give
    byte for byte what serial drawing gives."""
    from concurrent.futures import ThreadPoolExecutor

    from core.paper import figures

    scene, planner, params, result = hall
    tree = planner.tree(scene.start, TreeDirection.FROM_ROOT, params)
    composers = [
        lambda: plan_figure(scene.field, result.path, result.baseline_path, scene.start,
                            scene.goal, title="social", width_px=300),
        lambda: plan_figure(SCENARIOS["variance"]().field, width_px=260),
        lambda: tree_figure(scene.field, tree, title="tree", width_px=280),
        lambda: plan_figure(SCENARIOS["velocity"]().field, layer="speed", width_px=240),
    ]
    serial = [figures.render_png(compose) for compose in composers]
    with ThreadPoolExecutor(4) as pool:
        for _ in range(3):
            concurrent = list(pool.map(figures.render_png, composers * 2))
            assert concurrent == serial * 2


@pytest.mark.parametrize("bounds", [(0.0, 0.0, 1.0, 40.0), (0.0, 0.0, 0.01, 1000.0),
                                    (0.0, 0.0, 40.0, 1.0)])
def test_no_side_of_a_picture_exceeds_the_cap_whatever_the_fields_shape(bounds):
    from core import uniform_field
    from core.paper.figures import MAX_SIDE_PX, new_figure

    field = uniform_field(bounds, 1.0)
    fig, _ = new_figure(field, 2400)
    width, height = fig.get_size_inches() * fig.dpi
    assert max(width, height) <= MAX_SIDE_PX + 1e-6
    image = decode(png_bytes(fig))
    assert max(image.shape[:2]) <= MAX_SIDE_PX


def test_a_grid_finer_than_the_picture_is_drawn_from_one_or_two_nodes_per_pixel():
    """A picture's memory follows its pixels, not its field: a 4 M-cell grid drawn 800 px
    wide took 162 MB more than a small one before it was thinned."""
    from core import uniform_field
    from core.paper.figures import draw_field, new_figure

    field = uniform_field((0.0, 0.0, 10.0, 8.0), 1.0, shape=(1201, 1501))
    fig, ax = new_figure(field, 300)
    draw_field(fig, ax, field, "density", arrows=False)
    drawn = ax.get_images()[0].get_array().shape
    width, height = fig.get_size_inches() * fig.dpi
    assert width <= drawn[1] <= 2 * width and height <= drawn[0] <= 2 * height
    x0, x1, y0, y1 = ax.get_images()[0].get_extent()
    assert x0 <= 0.0 and y0 <= 0.0 and x1 >= 10.0 - 1e-9 and y1 >= 8.0 - 1e-9  # all covered
