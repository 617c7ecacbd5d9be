"""Pictures of fields, plans and trees (matplotlib's Agg canvas, no display, no pyplot).

Like the paper's figures: (a) the field as a heat map of density or variance with the mean
velocity as arrows, the naive plan dotted, the social plan solid, the start as a circle and
the goal as a cross; (b) the minimally invasive tree, edges coloured by invasiveness per
metre, with a colour bar.

Figures are built on ``matplotlib.figure.Figure`` with their own Agg canvas, never through
pyplot, so that threads may draw different figures at once: pyplot's global current figure
is the state that must not be shared, and matplotlib keeps its fonts per thread. Texts are
plain (Unicode superscripts, no ``$...$``), because mathtext's parser is one object shared
by every thread. A figure itself belongs to the thread that draws it.

Pictures are bounded: no side is over ``max_side_px`` and no picture has more than
``max_pixels`` (a picture too large for them is drawn smaller, with the same aspect), and a
grid finer than the picture is drawn from every k-th node, so that the memory of a picture
follows its pixels (about 30 bytes each at the peak) and not its field.
"""

from __future__ import annotations

import io
import math
from typing import Callable, Literal, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import PathPatch
from matplotlib.path import Path as MplPath

from core.field.crowd import CrowdField
from core.search.trees import ShortestPathTree

Layer = Literal["density", "variance", "speed"]

#: Arrows per axis of the velocity field.
ARROWS = 18


def auto_layer(field: CrowdField) -> Layer:
    """Density, unless it is uniform and the variance is not (then variance)."""
    if np.ptp(field.density) < 1e-9 and np.ptp(field.variance) > 1e-9:
        return "variance"
    return "density"


#: Longest side of a picture (px): a tall, narrow field drawn at full width would otherwise
#: make a picture of tens of thousands of pixels (2400 x 88,320 for a 1 m x 40 m field).
MAX_SIDE_PX = 2400

#: Most pixels in a picture by default (about 2000 x 2000; some 120 MB to draw).
MAX_PIXELS = 4_000_000

#: Shortest side of a picture (px): room for the axes' labels.
MIN_SIDE_PX = 200

#: Pixels per velocity arrow along either side, at least: a thin, long field would
#: otherwise get hundreds of rows of arrows drawn over each other.
PX_PER_ARROW = 24


def picture_size(field: CrowdField, width_px: int = 800, max_side_px: int = MAX_SIDE_PX,
                 max_pixels: int = MAX_PIXELS) -> tuple[int, int]:
    """(width, height) in pixels of a picture of ``field`` asked ``width_px`` wide: the
    height follows the field's aspect; a picture with a side over ``max_side_px`` or more
    than ``max_pixels`` pixels is made smaller with the same aspect, and no side is below
    :data:`MIN_SIDE_PX` (nor above the caps: an extreme aspect gives up the aspect)."""
    b = field.bounds
    aspect = b.height / b.width * 0.92  # the colour bar takes some of the width
    width = float(min(width_px, max_side_px))
    height = width * aspect
    scale = min(1.0, max_side_px / height, math.sqrt(max_pixels / (width * height)))
    width, height = width * scale, height * scale
    width = min(max(width, MIN_SIDE_PX), max_side_px)
    height = min(max(height, MIN_SIDE_PX), max_side_px, max(max_pixels // int(width),
                                                             MIN_SIDE_PX))
    return int(width), int(height)


def new_figure(field: CrowdField, width_px: int = 800, dpi: int = 100,
               max_side_px: int = MAX_SIDE_PX,
               max_pixels: int = MAX_PIXELS) -> tuple[Figure, object]:
    """A figure of :func:`picture_size` whose axes keep the field's aspect ratio."""
    b = field.bounds
    width, height = picture_size(field, width_px, max_side_px, max_pixels)
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_xlim(b.xmin, b.xmax)
    ax.set_ylim(b.ymin, b.ymax)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return fig, ax


def draw_field(fig: Figure, ax, field: CrowdField, layer: Layer | None = None,
               arrows: bool = True) -> None:
    """Heat map of ``layer`` with a colour bar, velocity arrows and obstacles."""
    layer = layer or auto_layer(field)
    b = field.bounds
    # A grid finer than the picture is drawn from every k-th node (still a node or more per
    # pixel either way): the picture barely changes, and its memory follows its pixels.
    width_px, height_px = fig.get_size_inches() * fig.dpi
    ny, nx = field.shape
    step_x, step_y = max(nx // int(width_px), 1), max(ny // int(height_px), 1)
    nodes = (slice(None, None, step_y), slice(None, None, step_x))
    if layer == "density":
        values, label, cmap = field.density[nodes], "density (people/m²)", "Reds"
    elif layer == "variance":
        values, label, cmap = field.variance[nodes], "velocity variance (m²/s²)", "Purples"
    else:
        values = np.hypot(field.velocity_x[nodes], field.velocity_y[nodes])
        label, cmap = "mean speed (m/s)", "Blues"
    # Grid values sit on nodes that span the bounds inclusively, and imshow puts values at
    # pixel centres: reach half a cell past the bounds so that each centre is its node.
    dx, dy = field.spacing[0] * step_x, field.spacing[1] * step_y
    x_last = b.xmin + (values.shape[1] - 1) * dx
    y_last = b.ymin + (values.shape[0] - 1) * dy
    extent = (b.xmin - dx / 2, x_last + dx / 2, b.ymin - dy / 2, y_last + dy / 2)
    image = ax.imshow(values, origin="lower", extent=extent, cmap=cmap,
                      interpolation="bilinear", aspect="equal")
    ax.set_xlim(b.xmin, b.xmax)
    ax.set_ylim(b.ymin, b.ymax)
    fig.colorbar(image, ax=ax, label=label, shrink=0.85)
    if arrows and np.any(np.hypot(field.velocity_x, field.velocity_y) > 1e-6):
        columns = min(ARROWS, max(int(width_px) // PX_PER_ARROW, 2))
        rows = min(max(int(ARROWS * b.height / b.width), 2),
                   max(int(height_px) // PX_PER_ARROW, 2))
        xs = np.linspace(b.xmin, b.xmax, columns + 2)[1:-1]
        ys = np.linspace(b.ymin, b.ymax, rows + 2)[1:-1]
        gx, gy = np.meshgrid(xs, ys)
        sample = field.sample(np.column_stack([gx.ravel(), gy.ravel()]))
        ax.quiver(gx.ravel(), gy.ravel(), sample.velocity[:, 0], sample.velocity[:, 1],
                  color="#1f3b73", alpha=0.7, width=0.003)
    draw_obstacles(ax, field)


def draw_obstacles(ax, field: CrowdField) -> None:
    for polygon in field.obstacles:
        rings = [np.asarray(polygon.exterior.coords)] + [np.asarray(r.coords)
                                                         for r in polygon.interiors]
        codes = np.concatenate([[MplPath.MOVETO] + [MplPath.LINETO] * (len(r) - 2)
                                + [MplPath.CLOSEPOLY] for r in rings])
        ax.add_patch(PathPatch(MplPath(np.concatenate(rings), codes), facecolor="#555555",
                               edgecolor="black", linewidth=0.5, zorder=3))


def draw_plans(ax, social: np.ndarray | None, naive: np.ndarray | None,
               start: Sequence[float] | None, goal: Sequence[float] | None) -> None:
    """Naive plan dotted, social plan solid, start as a circle, goal as a cross."""
    if naive is not None:
        ax.plot(naive[:, 0], naive[:, 1], ":", color="black", linewidth=2.2, label="naive",
                zorder=4)
    if social is not None:
        ax.plot(social[:, 0], social[:, 1], "-", color="#0a7d2c", linewidth=2.4,
                label="social", zorder=5)
    if start is not None:
        ax.plot(*start, "o", markersize=10, markerfacecolor="white", markeredgecolor="black",
                markeredgewidth=2, zorder=6)
    if goal is not None:
        ax.plot(*goal, "x", markersize=12, color="black", markeredgewidth=3, zorder=6)
    if social is not None or naive is not None:
        ax.legend(loc="upper right", framealpha=0.85)


def draw_tree(fig: Figure, ax, tree: ShortestPathTree, max_edges: int = 60_000) -> None:
    """Tree edges coloured by the invasiveness (objective) per metre of each arc."""
    rm = tree.roadmap
    points = np.vstack([rm.vertices, tree.root.point[None]])
    child = np.flatnonzero(tree.parent >= 0)
    if len(child) > max_edges:  # thin evenly for very large trees
        child = child[np.linspace(0, len(child) - 1, max_edges).astype(int)]
    parent = tree.parent[child]
    length = np.hypot(*(points[child] - points[parent]).T)
    with np.errstate(divide="ignore", invalid="ignore"):
        per_metre = np.where(length > 0, np.abs(tree.cost[child] - tree.cost[parent]) / length,
                             0.0)
    segments = np.stack([points[parent], points[child]], axis=1)
    high = float(np.percentile(per_metre, 99)) if len(per_metre) else 1.0
    lines = LineCollection(segments, array=per_metre, cmap="viridis", linewidths=0.6,
                           zorder=2)
    lines.set_clim(0.0, max(high, 1e-9))
    ax.add_collection(lines)
    fig.colorbar(lines, ax=ax, label="invasiveness per metre", shrink=0.85)
    ax.plot(*tree.root.point, "o", markersize=10, markerfacecolor="white",
            markeredgecolor="black", markeredgewidth=2, zorder=6)


def plan_figure(field: CrowdField, social: np.ndarray | None = None,
                naive: np.ndarray | None = None, start: Sequence[float] | None = None,
                goal: Sequence[float] | None = None, layer: Layer | None = None,
                title: str | None = None, width_px: int = 800) -> Figure:
    """Figure (a): the field with both plans."""
    fig, ax = new_figure(field, width_px)
    draw_field(fig, ax, field, layer)
    draw_plans(ax, social, naive, start, goal)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


def tree_figure(field: CrowdField, tree: ShortestPathTree, title: str | None = None,
                width_px: int = 800) -> Figure:
    """Figure (b): the minimally invasive tree from its root."""
    fig, ax = new_figure(field, width_px)
    draw_obstacles(ax, field)
    draw_tree(fig, ax, tree)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


def png_bytes(fig: Figure) -> bytes:
    """The figure as PNG bytes."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return buffer.getvalue()


def render_png(compose: Callable[[], Figure]) -> bytes:
    """Compose a figure and encode it as PNG bytes. Threads may call this at once: each
    figure is its own (see the module's docstring), so nothing is serialised here."""
    return png_bytes(compose())
