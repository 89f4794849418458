"""Figure makers of the evaluation suite (``z3d figures``), drawn from saved prediction records.

Each maker takes ``list[PredictionRecord]`` (:mod:`z3d.eval.records`) and an output path, writes
one PNG atomically and returns the path. matplotlib is imported only inside the makers and
drawn on an explicit Agg canvas, so importing this package selects no backend.
"""

from z3d.eval.figures.gradients import gradient_maps
from z3d.eval.figures.pointclouds import pointcloud_renders
from z3d.eval.figures.qualitative import qualitative_grid
from z3d.eval.figures.uncertainty import uncertainty_map

__all__ = ["gradient_maps", "pointcloud_renders", "qualitative_grid", "uncertainty_map"]
