"""Multi-view point-cloud metrics: Accuracy and Completion (DECISIONS.md §14, DATA_EVAL.md §1).

Per scene, the predicted target depths and the GT target depths are unprojected with the GT
intrinsics and the GT target poses (the query poses the model was given) into world points;
a pixel contributes to both clouds exactly when it is valid (``mask`` ∧ GT finite and > 0 ∧
prediction finite), so the two clouds are pixel-aligned.

- **Accuracy**: distance from every predicted point to its nearest GT point (tree on GT).
- **Completion**: distance from every GT point to its nearest predicted point (tree on pred).
- Both as mean and median; per scene, then the plain mean over scenes
  (:func:`average_over_scenes`; the "median" column is the mean of per-scene medians).

Protocols (:data:`PointCloudProtocol`):

- ``aligned`` (default): each target depth is first aligned to its GT per view (§13; or jointly
  over the scene's views with ``alignment_scope="joint"``).
- ``spann3r``: the Spann3R / CUT3R protocol. Raw predicted points and GT points are expressed in
  the first target view's GT camera frame; both get their z shifted by their own median z;
  the prediction is scaled by ``σ_gt / clip(σ_pred, 1e-3, 1e3)`` where ``σ`` is the median
  distance to the per-axis median point; the GT median z is added back to both, and then a rigid
  point-to-point ICP (identity start, correspondence threshold 0.1 m, or 100 for DTU in mm, up
  to 30 iterations) moves the prediction onto the GT. See :func:`spann3r_config`.

ICP is plain numpy + ``scipy.spatial.cKDTree`` (Kabsch update per iteration, Open3D's default
convergence test). Units are the dataset's (DTU mm, others m).

Degenerate input: a scene with no valid pixel raises ``ValueError``; a view without valid
pixels contributes no points (and is not aligned).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np
import torch
from scipy.spatial import cKDTree

from z3d.eval.metrics._inputs import ArrayLike, as_bool_mask, as_float64, median_1d, valid_pixels
from z3d.eval.metrics.alignment import AlignmentConfig, align_with_config
from z3d.eval.metrics.names import ACC_MEAN, ACC_MEDIAN, COMP_MEAN, COMP_MEDIAN, ICP_FITNESS
from z3d.geometry import invert_rigid, unproject_depth, validate_cam_from_world, validate_intrinsics
from z3d.utils.shapes import check_shapes

__all__ = [
    "ACC_MEAN",
    "ACC_MEDIAN",
    "COMP_MEAN",
    "COMP_MEDIAN",
    "ICP_FITNESS",
    "POINTCLOUD_METRICS",
    "AlignmentScope",
    "IcpResult",
    "PointCloudConfig",
    "PointCloudProtocol",
    "accuracy_completion",
    "average_over_scenes",
    "depth_to_world_points",
    "evaluate_pointcloud",
    "icp_point_to_point",
    "spann3r_config",
    "spann3r_prealign",
]

PointCloudProtocol = Literal["aligned", "spann3r"]
AlignmentScope = Literal["per_view", "joint"]
POINTCLOUD_METRICS: tuple[str, ...] = (ACC_MEAN, ACC_MEDIAN, COMP_MEAN, COMP_MEDIAN)

# Spann3R's ICP correspondence threshold per unit system (0.1 m; DTU is in mm).
SPANN3R_ICP_THRESHOLD: dict[str, float] = {"m": 0.1, "mm": 100.0}
# Spann3R clips the predicted median norm before dividing by it.
_SIGMA_CLIP = (1e-3, 1e3)


@dataclass(frozen=True, kw_only=True)
class PointCloudConfig:
    """Point-cloud evaluation settings (DECISIONS.md §14).

    Attributes:
        protocol: ``aligned`` (per-view depth alignment, then metrics) or ``spann3r``.
        alignment: The depth alignment of the ``aligned`` protocol.
        alignment_scope: One ``(s, t)`` per target view, or one for all views of the scene.
        icp_threshold: ICP correspondence distance in scene units; ``None`` skips ICP.
        icp_max_iterations: ICP iteration cap (Open3D's default is 30).
        max_query_points: subsample each direction's query points to this many
            (:func:`accuracy_completion`); None queries all.
    """

    protocol: PointCloudProtocol = "aligned"
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    alignment_scope: AlignmentScope = "per_view"
    icp_threshold: float | None = None
    icp_max_iterations: int = 30
    max_query_points: int | None = None


def spann3r_config(units: Literal["m", "mm"] = "m") -> PointCloudConfig:
    """The Spann3R / CUT3R protocol: median pre-alignment + ICP at 0.1 m (100 for DTU in mm)."""
    if units not in SPANN3R_ICP_THRESHOLD:
        raise ValueError(f"units: expected one of {tuple(SPANN3R_ICP_THRESHOLD)}, got {units!r}")
    return PointCloudConfig(protocol="spann3r", icp_threshold=SPANN3R_ICP_THRESHOLD[units])


@dataclass(frozen=True, kw_only=True)
class IcpResult:
    """Result of :func:`icp_point_to_point`.

    Attributes:
        target_from_source: Rigid 4x4 transform mapping source points onto the target.
        fitness: Fraction of source points with a correspondence within the threshold.
        inlier_rmse: RMS distance of those correspondences.
        num_iterations: Kabsch updates performed.
    """

    target_from_source: np.ndarray
    fitness: float
    inlier_rmse: float
    num_iterations: int


# --------------------------------------------------------------------------- point sets


def _as_points(points: ArrayLike, *, field: str) -> np.ndarray:
    """``[N, 3]`` float64 numpy array, raising ``ValueError`` naming ``field`` otherwise."""
    arr = as_float64(points, field=field).cpu().numpy()
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{field}: expected shape [N, 3], got {tuple(arr.shape)}")
    if arr.shape[0] == 0:
        raise ValueError(f"{field}: empty point set")
    if not np.isfinite(arr).all():
        raise ValueError(f"{field}: points must be finite")
    return arr


def _query_subset(points: np.ndarray, max_points: int | None, seed: int) -> np.ndarray:
    """At most ``max_points`` of ``points`` drawn without replacement (all when None or fewer)."""
    if max_points is None or len(points) <= max_points:
        return points
    keep = np.random.default_rng(seed).choice(len(points), size=max_points, replace=False)
    return points[np.sort(keep)]


def _query_workers(workers: int | None) -> int:
    """Threads for ``cKDTree.query``: ``workers`` when given (≥ 1), else torch's thread count."""
    if workers is None:
        return max(1, torch.get_num_threads())
    if workers < 1:
        raise ValueError(f"workers: must be >= 1, got {workers}")
    return workers


def accuracy_completion(
    points_pred: ArrayLike,
    points_gt: ArrayLike,
    *,
    max_query_points: int | None = None,
    seed: int = 0,
    workers: int | None = None,
) -> dict[str, float]:
    """Accuracy (pred → nearest GT) and Completion (GT → nearest pred), mean and median.

    Args:
        points_pred: Predicted points (any frame shared with the GT).
        points_gt: GT points.
        max_query_points: when set, each direction queries at most this many points, drawn
            uniformly at random (``seed``) from the query set; the nearest neighbours are
            still searched among *all* points of the other set, so both statistics stay
            unbiased estimates (nearest-neighbour queries off the surface are what is slow).
        seed: seed of that draw.
        workers: threads of the nearest-neighbour queries (exact either way); None uses
            torch's thread count, so ``--threads`` bounds this stage as it bounds the models.

    Returns:
        ``{ACC_MEAN, ACC_MEDIAN, COMP_MEAN, COMP_MEDIAN}`` as floats, in the points' units.

    Raises:
        ValueError: on a shape other than ``[N, 3]``, an empty set or non-finite points.

    Shapes:
        points_pred: [N, 3]; points_gt: [M, 3].
    """
    pred = _as_points(points_pred, field="points_pred")
    gt = _as_points(points_gt, field="points_gt")
    workers = _query_workers(workers)
    acc, _ = cKDTree(gt).query(_query_subset(pred, max_query_points, seed), workers=workers)  # [N']
    comp, _ = cKDTree(pred).query(_query_subset(gt, max_query_points, seed + 1), workers=workers)  # [M']
    return {
        ACC_MEAN: float(np.mean(acc)),
        ACC_MEDIAN: float(np.median(acc)),
        COMP_MEAN: float(np.mean(comp)),
        COMP_MEDIAN: float(np.median(comp)),
    }


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares rigid ``dst ≈ R src + t`` as a 4x4 matrix (proper rotation, det +1)."""
    mu_src, mu_dst = src.mean(0), dst.mean(0)
    cov = (src - mu_src).T @ (dst - mu_dst)  # [3, 3]
    U, _, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0  # reflection guard
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = mu_dst - R @ mu_src
    return T


def _apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]  # [N, 3]


def icp_point_to_point(
    points_source: ArrayLike,
    points_target: ArrayLike,
    *,
    max_correspondence_distance: float,
    max_iterations: int = 30,
    relative_fitness: float = 1e-6,
    relative_rmse: float = 1e-6,
) -> IcpResult:
    """Rigid point-to-point ICP from the identity (Spann3R uses Open3D's with these defaults).

    Each iteration pairs every transformed source point with its nearest target point, keeps
    pairs closer than ``max_correspondence_distance``, and composes the Kabsch fit of those
    pairs onto the current transform. It stops after ``max_iterations`` updates, when fewer than
    3 pairs remain, or when fitness and inlier RMSE change by less than ``relative_fitness`` and
    ``relative_rmse`` (absolute changes, as in Open3D).

    Args:
        points_source: Points to move (the prediction).
        points_target: Fixed points (the GT).
        max_correspondence_distance: Pair threshold in the points' units.
        max_iterations: Iteration cap.
        relative_fitness: Convergence tolerance on the fitness.
        relative_rmse: Convergence tolerance on the inlier RMSE.

    Returns:
        The :class:`IcpResult`.

    Shapes:
        points_source: [N, 3]; points_target: [M, 3].
    """
    if not max_correspondence_distance > 0:
        raise ValueError(f"max_correspondence_distance: must be > 0, got {max_correspondence_distance}")
    src = _as_points(points_source, field="points_source")
    dst = _as_points(points_target, field="points_target")
    tree = cKDTree(dst)
    workers = _query_workers(None)

    def pairs(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        dist, idx = tree.query(
            _apply(T, src), distance_upper_bound=max_correspondence_distance, workers=workers
        )
        ok = np.isfinite(dist)  # beyond the bound cKDTree returns inf
        rmse = float(np.sqrt(np.mean(dist[ok] ** 2))) if ok.any() else 0.0
        return ok, idx, float(ok.mean()), rmse

    T = np.eye(4)
    ok, idx, fitness, rmse = pairs(T)
    num_iterations = 0
    while num_iterations < max_iterations and ok.sum() >= 3:
        T = _kabsch(_apply(T, src[ok]), dst[idx[ok]]) @ T
        num_iterations += 1
        ok, idx, new_fitness, new_rmse = pairs(T)
        converged = abs(new_fitness - fitness) < relative_fitness and abs(new_rmse - rmse) < relative_rmse
        fitness, rmse = new_fitness, new_rmse
        if converged:
            break
    return IcpResult(target_from_source=T, fitness=fitness, inlier_rmse=rmse, num_iterations=num_iterations)


def spann3r_prealign(points_pred: ArrayLike, points_gt: ArrayLike) -> np.ndarray:
    """Spann3R's median z-shift + median-norm scale of the prediction, in the first view's frame.

    ``X' = s (X_pred - [0, 0, m_pred]) + [0, 0, m_gt]`` with ``m`` the median z of each set,
    ``s = σ_gt / clip(σ_pred, 1e-3, 1e3)``, ``σ = median ||p - c||`` of the z-shifted set and
    ``c`` its per-axis median. No rotation is estimated (the frames are assumed to coincide).

    Args:
        points_pred: Predicted points in the first target view's camera frame.
        points_gt: GT points in the same frame.

    Returns:
        The pre-aligned predicted points, float64.

    Shapes:
        points_pred: [N, 3]; points_gt: [M, 3] -> [N, 3].
    """
    pred = torch.from_numpy(_as_points(points_pred, field="points_pred"))
    gt = torch.from_numpy(_as_points(points_gt, field="points_gt"))
    m_pred, m_gt = median_1d(pred[:, 2]), median_1d(gt[:, 2])
    z_axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    pred_shifted = pred - m_pred * z_axis  # [N, 3]
    gt_shifted = gt - m_gt * z_axis  # [M, 3]

    def sigma(p: torch.Tensor) -> torch.Tensor:
        centre = torch.stack([median_1d(p[:, k]) for k in range(3)])  # [3]
        return median_1d((p - centre).norm(dim=-1))

    scale = sigma(gt_shifted) / sigma(pred_shifted).clamp(*_SIGMA_CLIP)
    return (scale * pred_shifted + m_gt * z_axis).numpy()


# --------------------------------------------------------------------------- scenes


def depth_to_world_points(
    depth: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, valid: torch.Tensor
) -> np.ndarray:
    """World points of the valid pixels of several views, concatenated view by view.

    Shapes:
        depth: [S, H, W]; K: [S, 3, 3]; cam_from_world: [S, 4, 4]; valid: [S, H, W] -> [N, 3].
    """
    points = unproject_depth(depth, K, world_from_cam=invert_rigid(cam_from_world))  # [S, H, W, 3]
    return points[valid].cpu().numpy()  # [N, 3]


def _aligned_depth(
    pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, config: PointCloudConfig
) -> torch.Tensor:
    """Aligned predicted depth of the views that have valid pixels (others are left as is).

    Shapes:
        pred, gt, valid: [S, H, W] -> [S, H, W].
    """
    has_pixels = valid.flatten(1).any(1)  # [S]
    out = pred.clone()
    p, g, v = pred[has_pixels], gt[has_pixels], valid[has_pixels]  # [S', H, W]
    if config.alignment_scope == "joint":
        n, H, W = p.shape
        joint = align_with_config(
            p.reshape(1, n * H, W), g.reshape(1, n * H, W), v.reshape(1, n * H, W), config=config.alignment
        )
        out[has_pixels] = joint.depth.reshape(n, H, W)  # [S', H, W]
    else:
        out[has_pixels] = align_with_config(p, g, v, config=config.alignment).depth
    return out


def evaluate_pointcloud(
    pred_depth: ArrayLike,
    gt_depth: ArrayLike,
    K: ArrayLike,
    cam_from_world: ArrayLike,
    mask: ArrayLike | None = None,
    *,
    config: PointCloudConfig | None = None,
) -> dict[str, float]:
    """Accuracy / Completion of one scene's target views (DECISIONS.md §14).

    Args:
        pred_depth: Predicted z-depth of the target views.
        gt_depth: GT z-depth (invalid: 0, negative, non-finite).
        K: GT intrinsics in pixels (OpenCV, integer pixel centres).
        cam_from_world: GT target poses (OpenCV, world -> camera).
        mask: Optional extra pixel mask (e.g. DTU's eroded object masks).
        config: Protocol settings (default: per-view IRLS alignment, no ICP).

    Returns:
        ``{ACC_MEAN, ACC_MEDIAN, COMP_MEAN, COMP_MEDIAN}`` (plus ``ICP_FITNESS`` when ICP ran),
        in the scene's units.

    Raises:
        ValueError: naming the field on bad shapes or cameras, an unknown protocol, or a scene
            with no valid pixel.

    Shapes:
        pred_depth, gt_depth, mask: [S, H, W]; K: [S, 3, 3]; cam_from_world: [S, 4, 4].
    """
    config = config or PointCloudConfig()
    if config.protocol not in get_args(PointCloudProtocol):
        raise ValueError(
            f"config.protocol: expected one of {get_args(PointCloudProtocol)}, got {config.protocol!r}"
        )
    if config.alignment_scope not in get_args(AlignmentScope):
        raise ValueError(
            f"config.alignment_scope: expected one of {get_args(AlignmentScope)}, got {config.alignment_scope!r}"
        )
    pred, gt = as_float64(pred_depth, field="pred_depth"), as_float64(gt_depth, field="gt_depth")
    K, cam_from_world = as_float64(K, field="K"), as_float64(cam_from_world, field="cam_from_world")
    check_shapes(
        pred_depth=(pred, "S H W"),
        gt_depth=(gt, "S H W"),
        K=(K, "S 3 3"),
        cam_from_world=(cam_from_world, "S 4 4"),
    )
    validate_intrinsics(K, field="K")
    validate_cam_from_world(cam_from_world, field="cam_from_world")
    valid = valid_pixels(pred, gt, as_bool_mask(mask, pred.shape))
    if not bool(valid.any()):
        raise ValueError("mask: no valid pixels in the scene (need GT > 0 and finite, finite prediction)")

    points_gt = depth_to_world_points(gt, K, cam_from_world, valid)  # [N, 3]
    if config.protocol == "aligned":
        points_pred = depth_to_world_points(_aligned_depth(pred, gt, valid, config), K, cam_from_world, valid)
    else:
        # Spann3R works in the first view's camera frame, then maps back with its GT pose.
        view0_from_world = cam_from_world[0].cpu().numpy()
        world_from_view0 = invert_rigid(cam_from_world[0]).cpu().numpy()
        raw = depth_to_world_points(pred, K, cam_from_world, valid)  # [N, 3]
        pre = spann3r_prealign(_apply(view0_from_world, raw), _apply(view0_from_world, points_gt))
        points_pred = _apply(world_from_view0, pre)  # [N, 3]

    metrics: dict[str, float] = {}
    if config.icp_threshold is not None:
        icp = icp_point_to_point(
            points_pred,
            points_gt,
            max_correspondence_distance=config.icp_threshold,
            max_iterations=config.icp_max_iterations,
        )
        points_pred = _apply(icp.target_from_source, points_pred)
        metrics[ICP_FITNESS] = icp.fitness
    return {
        **accuracy_completion(points_pred, points_gt, max_query_points=config.max_query_points),
        **metrics,
    }


def average_over_scenes(per_scene: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Plain mean over scenes of each metric (the paper's aggregation).

    Raises:
        ValueError: on an empty sequence or scenes with different metric names.
    """
    if len(per_scene) == 0:
        raise ValueError("per_scene: no scenes to average")
    keys = set(per_scene[0])
    for i, scene in enumerate(per_scene):
        if set(scene) != keys:
            raise ValueError(f"per_scene[{i}]: metric names {sorted(scene)} differ from {sorted(keys)}")
    return {k: float(np.mean([scene[k] for scene in per_scene])) for k in per_scene[0]}
