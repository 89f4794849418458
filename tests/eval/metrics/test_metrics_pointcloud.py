"""Tests for z3d.eval.metrics.pointcloud: hand-computed Accuracy / Completion, ICP, Spann3R."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from z3d.eval.metrics import METRIC_INFO
from z3d.eval.metrics.alignment import AlignmentConfig
from z3d.eval.metrics.pointcloud import (
    ACC_MEAN,
    ACC_MEDIAN,
    COMP_MEAN,
    COMP_MEDIAN,
    ICP_FITNESS,
    POINTCLOUD_METRICS,
    PointCloudConfig,
    accuracy_completion,
    average_over_scenes,
    evaluate_pointcloud,
    icp_point_to_point,
    spann3r_config,
    spann3r_prealign,
)

NO_ALIGN = PointCloudConfig(alignment=AlignmentConfig(mode="none"))


def _rotation(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def _rigid(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _scene(S: int, H: int = 6, W: int = 8, seed: int = 0):
    """S views of a bumpy surface: GT depth, K and cam_from_world (all float64 tensors)."""
    g = torch.Generator().manual_seed(seed)
    depth = 2.0 + 0.5 * torch.rand(S, H, W, generator=g, dtype=torch.float64)
    K = torch.tensor([[8.0, 0, (W - 1) / 2], [0, 8.0, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    poses = [_rigid(_rotation([0.2, 1, 0.1], 0.1 * s), [0.3 * s, -0.1 * s, 0.05 * s]) for s in range(S)]
    return depth, K.expand(S, 3, 3).clone(), torch.tensor(np.stack(poses))


def test_smoke():
    depth, K, cam_from_world = _scene(2)
    out = evaluate_pointcloud(depth * 1.1, depth, K, cam_from_world)
    assert set(out) == set(POINTCLOUD_METRICS)


def test_accuracy_completion_hand_computed():
    # pred: (0,0,0), (1,0,0), (5,0,0); GT: (0,0,0), (0,0,3)
    # Accuracy (pred -> GT): 0; 1; min(5, sqrt(25+9)) = 5        -> mean 2, median 1
    # Completion (GT -> pred): 0; min(3, sqrt(10), sqrt(34)) = 3 -> mean 1.5, median 1.5
    pred = np.array([[0.0, 0, 0], [1, 0, 0], [5, 0, 0]])
    gt = np.array([[0.0, 0, 0], [0, 0, 3]])
    out = accuracy_completion(pred, gt)
    assert out == pytest.approx({ACC_MEAN: 2.0, ACC_MEDIAN: 1.0, COMP_MEAN: 1.5, COMP_MEDIAN: 1.5})
    assert accuracy_completion(torch.from_numpy(pred), gt) == out
    assert accuracy_completion(pred, gt, max_query_points=3) == out  # no fewer points than asked: all


def test_accuracy_completion_query_subset():
    """Subsampled queries still search all of the other set, and estimate the full means."""
    rng = np.random.default_rng(0)
    gt = rng.uniform(size=(4000, 3))
    pred = gt + rng.normal(scale=0.05, size=gt.shape)
    full = accuracy_completion(pred, gt)
    sub = accuracy_completion(pred, gt, max_query_points=1000, seed=3)
    assert sub != full and sub == accuracy_completion(pred, gt, max_query_points=1000, seed=3)
    for key in (ACC_MEAN, COMP_MEAN):
        assert sub[key] == pytest.approx(full[key], rel=0.05)
    # One far-off predicted point among identical ones: a query set of just it gives its distance.
    one = accuracy_completion(np.array([[10.0, 0, 0]]), np.zeros((5, 3)), max_query_points=1)
    assert one[ACC_MEAN] == 10.0 and one[COMP_MEAN] == 10.0


def test_accuracy_completion_workers_are_exact():
    """Threaded nearest-neighbour queries give the same numbers; the default follows torch."""
    rng = np.random.default_rng(1)
    gt = rng.uniform(size=(3000, 3))
    pred = gt + rng.normal(scale=0.1, size=gt.shape)
    one = accuracy_completion(pred, gt, workers=1)
    assert accuracy_completion(pred, gt, workers=2) == one
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert accuracy_completion(pred, gt) == one
    finally:
        torch.set_num_threads(threads)
    with pytest.raises(ValueError, match="workers"):
        accuracy_completion(pred, gt, workers=0)


def test_evaluate_pointcloud_hand_computed():
    # A 1x2 image, K = [[1, 0, 0.5], [0, 1, 0], [0, 0, 1]]: pixel columns 0 and 1 have x/z = -0.5, +0.5.
    # GT depth [2, 2] -> (-1, 0, 2), (1, 0, 2); pred depth [2, 4] -> (-1, 0, 2), (2, 0, 4).
    # Accuracy: 0 and |(2,0,4) - (1,0,2)| = sqrt(5)   -> mean = median = sqrt(5)/2
    # Completion: 0 and |(1,0,2) - (-1,0,2)| = 2 (vs sqrt(5)) -> mean = median = 1
    K = torch.tensor([[[1.0, 0, 0.5], [0, 1, 0], [0, 0, 1]]], dtype=torch.float64)
    gt = torch.tensor([[[2.0, 2.0]]], dtype=torch.float64)
    pred = torch.tensor([[[2.0, 4.0]]], dtype=torch.float64)
    expected = {ACC_MEAN: math.sqrt(5) / 2, ACC_MEDIAN: math.sqrt(5) / 2, COMP_MEAN: 1.0, COMP_MEDIAN: 1.0}
    out = evaluate_pointcloud(pred, gt, K, torch.eye(4, dtype=torch.float64)[None], config=NO_ALIGN)
    assert out == pytest.approx(expected)
    # distances do not depend on where the camera is in the world
    pose = torch.tensor(_rigid(_rotation([1, 2, 3], 0.7), [1.0, -2.0, 0.5]))[None]
    assert evaluate_pointcloud(pred, gt, K, pose, config=NO_ALIGN) == pytest.approx(expected)
    # invalid GT pixels (0, NaN) and masked pixels contribute no points
    gt3 = torch.tensor([[[2.0, 2.0, 0.0, float("nan"), 2.0]]], dtype=torch.float64)
    pred3 = torch.tensor([[[2.0, 4.0, 9.0, 9.0, 9.0]]], dtype=torch.float64)
    mask = torch.tensor([[[True, True, True, True, False]]])
    assert evaluate_pointcloud(pred3, gt3, K, pose, mask, config=NO_ALIGN) == pytest.approx(expected)


@pytest.mark.parametrize("S", [1, 3])
@pytest.mark.parametrize("scope", ["per_view", "joint"])
def test_aligned_protocol_recovers_affine_depth(S, scope):
    depth, K, cam_from_world = _scene(S)
    pred = (depth - 0.1) / 0.5  # gt = 0.5 pred + 0.1, the same affine map in every view
    out = evaluate_pointcloud(pred, depth, K, cam_from_world, config=PointCloudConfig(alignment_scope=scope))
    assert set(out) == set(POINTCLOUD_METRICS)
    assert all(v < 1e-6 for v in out.values())
    assert evaluate_pointcloud(pred, depth, K, cam_from_world, config=NO_ALIGN)[ACC_MEAN] > 1.0


def test_view_without_valid_pixels_is_skipped():
    depth, K, cam_from_world = _scene(2)
    gt = depth.clone()
    gt[1] = 0.0
    out = evaluate_pointcloud(depth * 2.0, gt, K, cam_from_world)
    assert all(v < 1e-6 for v in out.values())


def test_icp_recovers_small_rigid_transform():
    rng = np.random.default_rng(0)
    target = rng.uniform(-1, 1, size=(400, 3)) * np.array([1.0, 0.7, 0.4])
    true = _rigid(_rotation([0.3, -1, 0.5], math.radians(2.0)), [0.02, -0.015, 0.01])
    source = target @ true[:3, :3].T + true[:3, 3]  # the target moved by `true`
    result = icp_point_to_point(source, target, max_correspondence_distance=0.1)
    np.testing.assert_allclose(result.target_from_source @ true, np.eye(4), atol=1e-8)
    assert result.fitness == 1.0 and result.inlier_rmse < 1e-8
    assert 0 < result.num_iterations <= 30
    R = result.target_from_source[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_icp_threshold_rejects_far_points():
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    far = pts + 5.0  # every pair beyond the threshold: nothing moves
    result = icp_point_to_point(far, pts, max_correspondence_distance=0.1)
    np.testing.assert_array_equal(result.target_from_source, np.eye(4))
    assert result.fitness == 0.0 and result.num_iterations == 0


def test_spann3r_prealign_undoes_scale_and_z_shift():
    # pred = a * gt + (0, 0, b): median z-shift + median-norm scale maps it back exactly.
    rng = np.random.default_rng(1)
    gt = rng.normal(size=(101, 3)) + np.array([0.0, 0.0, 3.0])
    pred = 0.5 * gt + np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(spann3r_prealign(pred, gt), gt, atol=1e-12)


def test_spann3r_protocol():
    depth, K, cam_from_world = _scene(1, H=12, W=16)
    cfg = spann3r_config("m")
    assert cfg.protocol == "spann3r" and cfg.icp_threshold == 0.1
    assert spann3r_config("mm").icp_threshold == 100.0
    # A single view scaled about its camera centre is a similarity the protocol removes.
    out = evaluate_pointcloud(depth * 0.8, depth, K, cam_from_world, config=cfg)
    assert out[ICP_FITNESS] == pytest.approx(1.0)
    assert all(out[k] < 1e-6 for k in POINTCLOUD_METRICS)
    assert ICP_FITNESS in METRIC_INFO
    # a real error survives the protocol
    noisy = depth.clone()
    noisy[0, ::2, ::2] += 0.3
    assert evaluate_pointcloud(noisy, depth, K, cam_from_world, config=cfg)[ACC_MEAN] > 0.01


def test_average_over_scenes():
    # plain mean over scenes: (1 + 3)/2 = 2, (0.5 + 1.5)/2 = 1
    scenes = [{ACC_MEAN: 1.0, ACC_MEDIAN: 0.5}, {ACC_MEAN: 3.0, ACC_MEDIAN: 1.5}]
    assert average_over_scenes(scenes) == {ACC_MEAN: 2.0, ACC_MEDIAN: 1.0}
    with pytest.raises(ValueError, match="per_scene"):
        average_over_scenes([])
    with pytest.raises(ValueError, match=r"per_scene\[1\]"):
        average_over_scenes([{ACC_MEAN: 1.0}, {COMP_MEAN: 1.0}])


def test_raises():
    depth, K, cam_from_world = _scene(2)
    with pytest.raises(ValueError, match="mask: no valid pixels"):
        evaluate_pointcloud(depth, torch.zeros_like(depth), K, cam_from_world)
    with pytest.raises(ValueError, match="K"):
        evaluate_pointcloud(depth, depth, K[:1], cam_from_world)
    bad_pose = cam_from_world.clone()
    bad_pose[0, :3, :3] *= 2.0
    with pytest.raises(ValueError, match="cam_from_world"):
        evaluate_pointcloud(depth, depth, K, bad_pose)
    with pytest.raises(ValueError, match="gt_depth"):
        evaluate_pointcloud(depth, depth[:, :-1], K, cam_from_world)
    with pytest.raises(ValueError, match="config.protocol"):
        evaluate_pointcloud(depth, depth, K, cam_from_world, config=PointCloudConfig(protocol="dtu"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="config.alignment_scope"):
        evaluate_pointcloud(depth, depth, K, cam_from_world, config=PointCloudConfig(alignment_scope="x"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="points_gt"):
        accuracy_completion(np.zeros((3, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="points_pred"):
        accuracy_completion(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="units"):
        spann3r_config("cm")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_correspondence_distance"):
        icp_point_to_point(np.zeros((3, 3)), np.zeros((3, 3)), max_correspondence_distance=0.0)


def test_deterministic():
    depth, K, cam_from_world = _scene(2, seed=4)
    g = torch.Generator().manual_seed(5)
    pred = depth + 0.05 * torch.randn(depth.shape, generator=g, dtype=torch.float64)
    for cfg in (PointCloudConfig(), spann3r_config()):
        assert evaluate_pointcloud(pred, depth, K, cam_from_world, config=cfg) == evaluate_pointcloud(
            pred.numpy(), depth.numpy(), K.numpy(), cam_from_world.numpy(), config=cfg
        )
