"""A robot site's own files: Nav2 maps in (:mod:`core.site.occupancy` reads a map_server
YAML and its image into an occupancy grid by map_server's rules), and the grid's blocked
pixels as obstacle polygons a crowd field takes (:mod:`core.site.polygons`)."""

from core.site.occupancy import OccupancyMap, image_size, read_map
from core.site.polygons import blocked_polygons, blocked_rectangles

__all__ = ["OccupancyMap", "blocked_polygons", "blocked_rectangles", "image_size", "read_map"]
