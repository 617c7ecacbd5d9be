"""Crowd flow fields: density, mean velocity and velocity variance on a grid over a bounded
workspace with obstacles, static (:class:`CrowdField`) or over time
(:class:`TimeDependentField`), and the grid cells points fall in."""

from core.field.cells import PointCells, point_cells
from core.field.crowd import Bounds, CrowdField, FlowComponent, FlowSample, uniform_field
from core.field.timed import TimeDependentField, is_time_dependent

__all__ = ["Bounds", "CrowdField", "FlowComponent", "FlowSample", "PointCells",
           "TimeDependentField", "is_time_dependent", "point_cells", "uniform_field"]
