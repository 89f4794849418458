"""Tests for z3d.baselines.reprojection: exact reprojection, z-buffer, holes filled and flagged."""

from __future__ import annotations

import math

import pytest
import torch

from z3d.baselines.reprojection import ReprojectionConfig, fill_nearest, reproject_to_targets

H, W = 6, 8
F64 = torch.float64


def _K(f: float = 10.0, cx: float = (W - 1) / 2, cy: float = (H - 1) / 2) -> torch.Tensor:
    return torch.tensor([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], dtype=F64)


def _cam_from_world(center, R: torch.Tensor | None = None) -> torch.Tensor:
    """A camera at world position ``center`` with world->camera rotation ``R``."""
    R = torch.eye(3, dtype=F64) if R is None else R
    T = torch.eye(4, dtype=F64)
    T[:3, :3] = R
    T[:3, 3] = -R @ torch.tensor(center, dtype=F64)
    return T


def _rot_y(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=F64)


def test_smoke():
    depth = torch.full((1, H, W), 3.0, dtype=F64)
    out = reproject_to_targets(
        depth, _K()[None], torch.eye(4, dtype=F64)[None], _K()[None], _cam_from_world([0.1, 0, 0])[None]
    )
    assert out.depth.shape == out.is_observed.shape == (1, H, W)


def test_plane_translated_camera_exact():
    # Fronto-parallel plane z = 4 seen by a source at the origin (f = 10). The target stands at
    # (0.4, 0, 2), half-way to the plane, with f = 5 and cx + 1: its pixel (i, j) sees exactly
    # the plane point source pixel (i, j) sees (u_t = 5 (x - 0.4)/2 + cx + 1 = 10 x/4 + cx = u_s),
    # so the target sees only what the source sees, at depth 4 - 2 = 2.
    depth = torch.full((1, H, W), 4.0, dtype=F64)
    K_tgt = _K(f=5.0, cx=(W - 1) / 2 + 1.0)
    out = reproject_to_targets(
        depth, _K()[None], torch.eye(4, dtype=F64)[None], K_tgt[None], _cam_from_world([0.4, 0.0, 2.0])[None]
    )
    assert out.is_observed.all()
    torch.testing.assert_close(out.depth, torch.full((1, H, W), 2.0, dtype=F64), rtol=0, atol=1e-12)


def test_same_camera_reproduces_any_depth():
    # Target = source camera (an arbitrary pose): every pixel maps onto itself.
    g = torch.Generator().manual_seed(0)
    depth = 1.0 + 3.0 * torch.rand(1, H, W, generator=g, dtype=F64)
    pose = _cam_from_world([0.3, -0.2, 1.0], _rot_y(0.4))
    out = reproject_to_targets(depth, _K()[None], pose[None], _K()[None], pose[None])
    assert out.is_observed.all()
    torch.testing.assert_close(out.depth, depth, rtol=0, atol=1e-12)


def test_holes_filled_and_flagged():
    # Target translated by 0.8 along x: plane points shift by f * 0.8 / 4 = 2 pixels, so target
    # column j sees source column j + 2 and the last two columns are outside the source frustum.
    depth = torch.full((1, H, W), 4.0, dtype=F64)
    target = _cam_from_world([0.8, 0.0, 0.0])[None]
    out = reproject_to_targets(depth, _K()[None], torch.eye(4, dtype=F64)[None], _K()[None], target)
    assert out.is_observed[0, :, : W - 2].all() and not out.is_observed[0, :, W - 2 :].any()
    torch.testing.assert_close(out.depth, torch.full((1, H, W), 4.0, dtype=F64))  # filled from column W-3
    unfilled = reproject_to_targets(
        depth,
        _K()[None],
        torch.eye(4, dtype=F64)[None],
        _K()[None],
        target,
        config=ReprojectionConfig(fill="none"),
    )
    assert (unfilled.depth[0, :, W - 2 :] == 0).all() and (unfilled.depth[0, :, : W - 2] == 4).all()


def test_fill_nearest_hand_computed():
    # [1, _, _, 3]: column 1 is 1 px from the 1 and 2 px from the 3; column 2 the other way round.
    depth = torch.tensor([[1.0, 0.0, 0.0, 3.0]], dtype=F64)
    observed = torch.tensor([[True, False, False, True]])
    torch.testing.assert_close(fill_nearest(depth, observed), torch.tensor([[1.0, 1.0, 3.0, 3.0]], dtype=F64))
    assert (fill_nearest(depth, torch.zeros_like(observed)) == 0).all()


def test_zbuffer_keeps_nearest_surface():
    # Two sources at the same pose: a far plane (4) and a near plane (2). The near one wins, in
    # either order; a third source with invalid depth contributes nothing.
    far = torch.full((H, W), 4.0, dtype=F64)
    near = torch.full((H, W), 2.0, dtype=F64)
    invalid = torch.full((H, W), float("nan"), dtype=F64)
    K = _K().expand(3, 3, 3)
    poses = torch.eye(4, dtype=F64).expand(3, 4, 4)
    for stack in ([far, near, invalid], [near, invalid, far]):
        out = reproject_to_targets(torch.stack(stack), K, poses, _K()[None], torch.eye(4, dtype=F64)[None])
        assert out.is_observed.all() and (out.depth == 2.0).all()
    # valid_src masks the near plane out: the far plane shows
    valid = torch.ones(3, H, W, dtype=torch.bool)
    valid[1] = False
    out = reproject_to_targets(
        torch.stack([far, near, invalid]),
        K,
        poses,
        _K()[None],
        torch.eye(4, dtype=F64)[None],
        valid_src=valid,
    )
    assert (out.depth == 4.0).all()


def test_target_sees_nothing():
    # Target looking away (rotated 180° about y): no point in front of it -> depth 0, unobserved.
    depth = torch.full((1, H, W), 4.0, dtype=F64)
    target = _cam_from_world([0.0, 0.0, 0.0], _rot_y(math.pi))[None]
    out = reproject_to_targets(depth, _K()[None], torch.eye(4, dtype=F64)[None], _K()[None], target)
    assert not out.is_observed.any() and (out.depth == 0).all()


def test_image_size():
    depth = torch.full((1, H, W), 4.0, dtype=F64)
    K_small = _K(cx=1.5, cy=1.0)
    out = reproject_to_targets(
        depth,
        _K()[None],
        torch.eye(4, dtype=F64)[None],
        K_small[None],
        torch.eye(4, dtype=F64)[None],
        image_size=(3, 4),
    )
    assert out.depth.shape == (1, 3, 4) and out.is_observed.all() and (out.depth == 4.0).all()


@pytest.mark.parametrize("B", [None, 2])
@pytest.mark.parametrize("S", [1, 2])
def test_shapes(B, S):
    num_tgt = 3
    lead = () if B is None else (B,)
    depth = torch.full((*lead, S, H, W), 4.0, dtype=F64)
    K_src = _K().expand(*lead, S, 3, 3)
    cfw_src = torch.eye(4, dtype=F64).expand(*lead, S, 4, 4)
    K_tgt = _K().expand(*lead, num_tgt, 3, 3)
    cfw_tgt = torch.stack([_cam_from_world([0.1 * k, 0.0, 0.0]) for k in range(num_tgt)]).expand(
        *lead, num_tgt, 4, 4
    )
    out = reproject_to_targets(depth, K_src, cfw_src, K_tgt, cfw_tgt)
    assert out.depth.shape == out.is_observed.shape == (*lead, num_tgt, H, W)
    assert out.depth.dtype == F64 and out.is_observed.dtype == torch.bool
    assert (out.depth == 4.0).all()


def test_float32():
    depth = torch.full((1, H, W), 4.0)
    out = reproject_to_targets(depth, _K()[None].float(), torch.eye(4)[None], _K()[None], torch.eye(4)[None])
    assert out.depth.dtype == torch.float32 and out.is_observed.all()


def test_raises():
    depth = torch.full((1, H, W), 4.0, dtype=F64)
    eye = torch.eye(4, dtype=F64)[None]
    with pytest.raises(ValueError, match="K_tgt"):
        reproject_to_targets(depth, _K()[None], eye, _K(), eye)
    bad = eye.clone()
    bad[0, 0, 0] = 2.0
    with pytest.raises(ValueError, match="cam_from_world_tgt"):
        reproject_to_targets(depth, _K()[None], eye, _K()[None], bad)
    with pytest.raises(ValueError, match="valid_src"):
        reproject_to_targets(depth, _K()[None], eye, _K()[None], eye, valid_src=torch.ones(1, H, W))
    with pytest.raises(ValueError, match="depth_src"):
        reproject_to_targets(depth[0], _K()[None], eye, _K()[None], eye)
    with pytest.raises(ValueError, match="config.fill"):
        reproject_to_targets(
            depth, _K()[None], eye, _K()[None], eye, config=ReprojectionConfig(fill="linear")
        )  # type: ignore[arg-type]


def test_deterministic():
    g = torch.Generator().manual_seed(1)
    depth = 1.0 + torch.rand(2, H, W, generator=g, dtype=F64)
    poses = torch.stack([_cam_from_world([0, 0, 0]), _cam_from_world([0.2, 0.1, 0.0], _rot_y(0.1))])
    target = _cam_from_world([0.1, 0.0, -0.3], _rot_y(-0.15))[None]
    a = reproject_to_targets(depth, _K().expand(2, 3, 3), poses, _K()[None], target)
    b = reproject_to_targets(depth, _K().expand(2, 3, 3), poses, _K()[None], target)
    assert torch.equal(a.depth, b.depth) and torch.equal(a.is_observed, b.is_observed)
    assert a.is_observed.any() and not a.is_observed.all()  # a mix of observed and filled pixels


def test_the_mirrored_world_reprojects_to_the_flipped_depth():
    """Reprojection is mirror-equivariant under mirror_cam_from_world / mirror_intrinsics.

    The pixel-centre convention of both (column u -> W - 1 - u) is what makes the z-buffered
    splat land on the flipped pixels exactly.
    """
    from z3d.geometry.cameras import mirror_cam_from_world, mirror_intrinsics

    g = torch.Generator().manual_seed(3)
    depth = 2.0 + torch.rand(1, H, W, generator=g, dtype=F64)
    K_src, K_tgt = _K(cx=3.2), _K(f=9.0, cx=4.1, cy=2.2)
    src, tgt = (
        _cam_from_world([0.1, -0.1, 0.0], _rot_y(0.05)),
        _cam_from_world([0.25, 0.05, 0.2], _rot_y(-0.1)),
    )
    plain = reproject_to_targets(depth, K_src[None], src[None], K_tgt[None], tgt[None])
    mirrored = reproject_to_targets(
        depth.flip(-1), mirror_intrinsics(K_src, W)[None], mirror_cam_from_world(src)[None],
        mirror_intrinsics(K_tgt, W)[None], mirror_cam_from_world(tgt)[None],
    )  # fmt: skip
    assert 0.3 < float(plain.is_observed.double().mean()) < 1.0  # a real reprojection, with holes
    assert torch.equal(mirrored.is_observed.flip(-1), plain.is_observed)
    seen = plain.is_observed
    torch.testing.assert_close(mirrored.depth.flip(-1)[seen], plain.depth[seen], rtol=0, atol=1e-12)
