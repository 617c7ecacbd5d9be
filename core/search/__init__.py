"""Searches over a roadmap: Dijkstra shortest-path trees rooted at query points
(:mod:`core.search.trees`, on the heap of :mod:`core.search.dijkstra`), their time-dependent
counterpart (:mod:`core.search.timed`), and matrices read off many trees at once
(:mod:`core.search.matrix`)."""

from core.search.matrix import PointProblem, read_cells
from core.search.timed import TimeTree, evaluate_path_at, grow_time_tree
from core.search.trees import PointLink, ShortestPathTree, TreeDirection, grow_tree, link_point

__all__ = ["PointLink", "PointProblem", "ShortestPathTree", "TimeTree", "TreeDirection",
           "evaluate_path_at", "grow_time_tree", "grow_tree", "link_point", "read_cells"]
