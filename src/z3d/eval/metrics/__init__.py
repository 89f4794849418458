"""Evaluation metrics as pure, typed functions (paper §4, DECISIONS.md §13–14).

- :mod:`~z3d.eval.metrics.alignment`: scale-and-shift alignment (``irls``, ``lstsq``,
  ``scale_only``, ``median``, ``none``) through one entry point, :func:`align_depth`.
- :mod:`~z3d.eval.metrics.depth`: AbsRel, δ < 1.25 / 1.25² / 1.25³, RMSE on a mask.
- :mod:`~z3d.eval.metrics.pointcloud`: Accuracy / Completion (mean, median) with
  ``scipy.spatial.cKDTree``, and the Spann3R protocol (median pre-alignment + rigid ICP).
- :mod:`~z3d.eval.metrics.gradients`: depth-gradient statistics for the smoothness figure.
- :mod:`~z3d.eval.metrics.names`: the metric-name constants shared by logs and reports.

Inputs are torch tensors or numpy arrays; computation is float64. Invalid GT (0, negative,
NaN, inf) and non-finite predictions are excluded automatically; an image (or scene) without
any valid pixel raises ``ValueError`` instead of returning NaN.
"""

from z3d.eval.metrics.alignment import (
    ALIGN_MODES,
    Alignment,
    AlignmentConfig,
    AlignMode,
    align_depth,
    align_with_config,
)
from z3d.eval.metrics.depth import (
    DEPTH_METRICS,
    abs_rel,
    delta_accuracy,
    depth_metrics,
    evaluate_depth,
    rmse,
)
from z3d.eval.metrics.gradients import (
    GradientSpace,
    GradientStats,
    compare_depth_gradients,
    depth_gradient_magnitude,
    gradient_distance,
    gradient_stats,
)
from z3d.eval.metrics.names import METRIC_INFO, MetricInfo
from z3d.eval.metrics.pointcloud import (
    POINTCLOUD_METRICS,
    IcpResult,
    PointCloudConfig,
    PointCloudProtocol,
    accuracy_completion,
    average_over_scenes,
    evaluate_pointcloud,
    icp_point_to_point,
    spann3r_config,
    spann3r_prealign,
)

__all__ = [
    "ALIGN_MODES",
    "DEPTH_METRICS",
    "METRIC_INFO",
    "POINTCLOUD_METRICS",
    "AlignMode",
    "Alignment",
    "AlignmentConfig",
    "GradientSpace",
    "GradientStats",
    "IcpResult",
    "MetricInfo",
    "PointCloudConfig",
    "PointCloudProtocol",
    "abs_rel",
    "accuracy_completion",
    "align_depth",
    "align_with_config",
    "average_over_scenes",
    "compare_depth_gradients",
    "delta_accuracy",
    "depth_gradient_magnitude",
    "depth_metrics",
    "evaluate_depth",
    "evaluate_pointcloud",
    "gradient_distance",
    "gradient_stats",
    "icp_point_to_point",
    "rmse",
    "spann3r_config",
    "spann3r_prealign",
]
