"""Co-visibility by depth reprojection: properties, the loop reference, occlusion, subsampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from z3d.data.overlap import (
    OverlapConfig,
    box_room_depth,
    box_room_intrinsics,
    directional_overlap,
    directional_overlap_loop,
    overlap_matrix,
    overlap_matrix_loop,
    pixel_stride,
    random_walk_cameras,
    scene_overlap,
    seen_by_views,
    subsample_views,
)

H, W = 24, 32


def _views(num_views: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    cam_from_world = random_walk_cameras(num_views, rng=np.random.default_rng(seed))
    K = box_room_intrinsics(num_views, H, W)
    depth = box_room_depth(K, cam_from_world, H, W)
    return torch.from_numpy(depth).double(), torch.from_numpy(K), torch.from_numpy(cam_from_world)


def test_smoke_symmetric_unit_diagonal() -> None:
    depth, K, T = _views(8)
    C = overlap_matrix(depth, K, T)
    assert C.shape == (8, 8)
    torch.testing.assert_close(C, C.T)
    torch.testing.assert_close(torch.diag(C), torch.ones(8, dtype=C.dtype))
    assert float(C.min()) >= 0 and float(C.max()) <= 1
    # Neighbours on a slow walk overlap strongly; self-projection accepts every valid point.
    assert float(torch.diagonal(C, 1).min()) > 0.3
    torch.testing.assert_close(torch.diag(directional_overlap(depth, K, T)), torch.ones(8, dtype=C.dtype))


@pytest.mark.parametrize("max_points", [4096, 200])
@pytest.mark.parametrize("block", [1 << 18, 500])
def test_vectorised_matches_loop(max_points: int, block: int) -> None:
    depth, K, T = _views(7, seed=1)
    depth[2, :5] = 0.0  # invalid pixels are neither sources nor valid targets
    cfg = OverlapConfig(max_points=max_points, max_block_elements=block)
    fast = overlap_matrix(depth, K, T, config=cfg)
    slow = overlap_matrix_loop(depth, K, T, config=cfg)
    torch.testing.assert_close(fast, slow, atol=1e-9, rtol=0)
    assert float(fast.sum()) > 7.5  # not trivially all-zero off the diagonal


def test_frustum_cull_is_exact() -> None:
    from z3d.data.overlap import _candidate_pairs, _source_points, invert_rigid

    cam_from_world = random_walk_cameras(30, rng=np.random.default_rng(0))
    h, w = 12, 16
    K = box_room_intrinsics(30, h, w)
    depth = torch.from_numpy(box_room_depth(K, cam_from_world, h, w)).double()
    K_t, T = torch.from_numpy(K), torch.from_numpy(cam_from_world)
    _, valid = _source_points(depth, K_t, T, 1)
    may = _candidate_pairs(depth, valid, K_t, invert_rigid(T), K_t @ T[:, :3, :], 1, h, w, 1 << 18)
    o = directional_overlap_loop(depth, K_t, T, [(i, j) for i in range(30) for j in range(30)]).view(30, 30)
    assert bool((o[~may] == 0).all())  # nothing culled that the loop sees
    assert 0.1 < float((~may).float().mean()) < 0.9  # and the cull does remove pairs


def test_float32_matches_float64() -> None:
    depth, K, T = _views(6, seed=2)
    C64 = overlap_matrix(depth, K, T)
    C32 = overlap_matrix(depth.float(), K.float(), T.float())
    assert float((C64 - C32.double()).abs().max()) < 0.01


def test_turned_away_camera_drops_to_zero() -> None:
    depth, K, T = _views(6, seed=3)
    C = overlap_matrix(depth, K, T)
    turned = T.clone()
    turned[3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0, 1.0], dtype=T.dtype)) @ T[3]  # 180 deg about y
    depth_turned = depth.clone()
    depth_turned[3] = torch.from_numpy(box_room_depth(K[3:4].numpy(), turned[3:4].numpy(), H, W))[0]
    C_turned = overlap_matrix(depth_turned, K, turned)
    others = [0, 1, 2, 4, 5]
    assert float(C[3, others].max()) > 0.3
    assert float(C_turned[3, others].max()) < 0.02
    torch.testing.assert_close(C_turned[others][:, others], C[others][:, others])


def test_occlusion_rejects_hidden_points() -> None:
    depth, K, T = _views(4, seed=4)
    o = directional_overlap(depth, K, T)
    # View 1 now sees a surface at half the distance: the points of view 0 that used to land on
    # its walls are hidden behind that surface and must be rejected.
    occluded = depth.clone()
    occluded[1] *= 0.5
    o_occ = directional_overlap(occluded, K, T)
    assert float(o[0, 1]) > 0.3 and float(o_occ[0, 1]) < 0.02
    # An absolute tolerance is an alternative to the relative one.
    o_abs = directional_overlap(depth, K, T, config=OverlapConfig(abs_tol=0.05))
    assert abs(float(o_abs[0, 1]) - float(o[0, 1])) < 0.1


def test_loop_on_pairs() -> None:
    depth, K, T = _views(5, seed=5)
    o = directional_overlap(depth, K, T)
    pairs = [(0, 3), (4, 1), (2, 2)]
    values = directional_overlap_loop(depth, K, T, pairs)
    torch.testing.assert_close(values, torch.stack([o[i, j] for i, j in pairs]), atol=1e-9, rtol=0)


def test_subsample_and_scene_overlap() -> None:
    assert subsample_views(5, 10).tolist() == [0, 1, 2, 3, 4]
    idx = subsample_views(1500, 1000)
    assert len(idx) == 1000 and idx[0] == 0 and idx[-1] == 1499 and np.all(np.diff(idx) >= 1)
    depth, K, T = _views(9, seed=6)
    full, view_idx = scene_overlap(
        depth.numpy().astype(np.float32), K.numpy(), T.numpy(), config=OverlapConfig(max_views=5)
    )
    assert view_idx.tolist() == [0, 2, 4, 6, 8] and full.dtype == np.float32
    sub = overlap_matrix(depth[view_idx].float(), K[view_idx].float(), T[view_idx].float()).numpy()
    np.testing.assert_allclose(full[np.ix_(view_idx, view_idx)], sub)
    np.testing.assert_array_equal(np.diag(full), np.ones(9))
    left_out = [1, 3, 5, 7]
    assert np.all(full[left_out][:, view_idx] == 0)


def test_pixel_stride() -> None:
    for h, w, p in [(48, 64, 4096), (480, 640, 3072), (7, 5, 1), (100, 100, 99)]:
        s = pixel_stride(h, w, p)
        assert -(-h // s) * -(-w // s) <= p
        assert s == 1 or -(-h // (s - 1)) * -(-w // (s - 1)) > p
    assert pixel_stride(48, 64, 4096) == 1


def test_raises_on_bad_shapes() -> None:
    depth, K, T = _views(3)
    with pytest.raises(ValueError, match="K"):
        overlap_matrix(depth, K[:2], T)
    with pytest.raises(ValueError, match="cam_from_world"):
        overlap_matrix(depth, K, T[..., :3, :])


def test_scene_overlap_lookup_subgrid_is_exact() -> None:
    depth, K, T = _views(5, seed=8)
    cfg = OverlapConfig(max_lookup_pixels=H * W // 4)  # stride 2
    full, _ = scene_overlap(depth.numpy().astype(np.float32), K.numpy(), T.numpy(), config=cfg)
    K_half = K.clone()
    K_half[:, :2, :] /= 2
    expected = overlap_matrix(depth[:, ::2, ::2].float(), K_half.float(), T.float(), config=cfg)
    np.testing.assert_allclose(full, expected.numpy(), atol=1e-6)
    assert np.abs(full - overlap_matrix(depth, K, T).numpy()).max() < 0.1  # close to full resolution


def test_seen_by_views_per_pixel() -> None:
    depth, K, T = _views(5, seed=4)
    # Per pixel at stride 1, the share of view 0 seen by view 1 is the directional overlap.
    seen = seen_by_views(depth[:1], K[:1], T[:1], depth[1:2], K[1:2], T[1:2])  # [1, H, W]
    o = directional_overlap(depth, K, T, config=OverlapConfig(max_points=H * W))
    valid = depth[0] > 0
    assert abs(float(seen[0][valid].double().mean()) - float(o[0, 1])) < 1e-9
    # A view sees all of itself; several others see at least what each one sees.
    assert bool(seen_by_views(depth[:1], K[:1], T[:1], depth[:1], K[:1], T[:1])[0][valid].all())
    union = seen_by_views(depth[:1], K[:1], T[:1], depth[1:], K[1:], T[1:])
    assert bool((union | ~seen).all()) and int(union.sum()) >= int(seen.sum())
    # A nearer surface in front of the other view hides what it used to see.
    hidden = seen_by_views(depth[:1], K[:1], T[:1], 0.5 * depth[1:2], K[1:2], T[1:2])
    assert float(seen.double().mean()) > 0.3 and not bool(hidden.any())
    # Invalid pixels are never seen.
    holes = depth[:1].clone()
    holes[:, :4] = 0.0
    assert not bool(seen_by_views(holes, K[:1], T[:1], depth[1:2], K[1:2], T[1:2])[:, :4].any())
