"""LVSM + 3DFM baseline: Plücker rays, synthesiser shapes and independence, loss, units, checkpoints."""

from __future__ import annotations

import math

import pytest
import torch

from z3d.backbones.vggt import VGGT, vggt_toy_config
from z3d.baselines.lvsm import (
    LVSM,
    LVSMConfig,
    LVSMLossConfig,
    LVSMPlus3DFM,
    load_lvsm,
    lvsm_loss,
    plucker_rays,
    rays_in_reference_frame,
    save_lvsm,
)
from z3d.geometry.cameras import invert_rigid

IMG = 56


def _rot_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _K(S: int, B: int = 1) -> torch.Tensor:
    K = torch.tensor([[40.0, 0.0, (IMG - 1) / 2], [0.0, 45.0, (IMG - 1) / 2], [0.0, 0.0, 1.0]])
    return K.repeat(B, S, 1, 1)  # [B, S, 3, 3]


def _poses(B: int, S: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    poses = torch.eye(4).repeat(B, S, 1, 1)
    for b in range(B):
        for s in range(S):
            angle = float(torch.rand(1, generator=gen)) - 0.5
            poses[b, s, :3, :3] = _rot_z(angle).float()
    poses[..., :3, 3] = 0.5 * torch.randn(B, S, 3, generator=gen)
    return poses  # [B, S, 4, 4] cam_from_world


@pytest.fixture(scope="module")
def lvsm() -> LVSM:
    torch.manual_seed(0)
    return LVSM(LVSMConfig(patch_size=14, width=32, depth=2, num_heads=2)).eval()


def test_plucker_rays_known_camera() -> None:
    R_wc = _rot_z(math.pi / 2)  # camera x axis points along world y
    centre = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    world_from_cam = torch.eye(4, dtype=torch.float64)
    world_from_cam[:3, :3], world_from_cam[:3, 3] = R_wc, centre
    K = torch.tensor([[10.0, 0.0, 2.0], [0.0, 10.0, 1.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    rays = plucker_rays(K, world_from_cam, 3, 5)
    assert rays.shape == (3, 5, 6)
    d, m = rays[..., :3], rays[..., 3:]
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(3, 5, dtype=torch.float64))
    torch.testing.assert_close(m, torch.cross(centre.expand_as(d), d, dim=-1))
    # The principal point (row 1, col 2) looks along the camera's z axis = world z here.
    torch.testing.assert_close(d[1, 2], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    # Pixel (row 1, col 3): camera direction (0.1, 0, 1), rotated: world (0, 0.1, 1) / |.|.
    torch.testing.assert_close(d[1, 3], torch.tensor([0.0, 0.1, 1.0], dtype=torch.float64) / math.sqrt(1.01))
    # Any point on the ray has the same moment, and the moment is orthogonal to the direction.
    torch.testing.assert_close(torch.cross(centre + 2.5 * d[2, 4], d[2, 4], dim=-1), m[2, 4])
    torch.testing.assert_close((d * m).sum(-1), torch.zeros(3, 5, dtype=torch.float64), atol=1e-12, rtol=0)


def test_rays_frame_and_scale_invariance() -> None:
    B, S = 2, 3
    poses, K = _poses(B, S), _K(S, B)
    scale = torch.tensor([1.0, 2.0])
    rays = rays_in_reference_frame(K, poses, poses[:, 0], scale, image_size=(IMG, IMG))
    assert rays.shape == (B, S, 6, IMG, IMG)
    # Source 0 sits at the origin of its own frame: zero moments, centre pixel along +z.
    torch.testing.assert_close(rays[:, 0, 3:], torch.zeros(B, 3, IMG, IMG), atol=1e-6, rtol=0)
    # A rigid change of world frame and a change of units (translations and scale x 3) change nothing.
    G = torch.eye(4)
    G[:3, :3], G[:3, 3] = _rot_z(1.0).float(), torch.tensor([4.0, -1.0, 2.0])
    moved = poses @ invert_rigid(G)  # cam_from_world' = cam_from_world @ world_from_world'
    moved[..., :3, 3] *= 3.0
    again = rays_in_reference_frame(K, moved, moved[:, 0], 3.0 * scale, image_size=(IMG, IMG))
    torch.testing.assert_close(again, rays, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(("B", "S_src", "S_tgt"), [(1, 1, 1), (2, 2, 4), (1, 2, 3)])
def test_shapes(lvsm: LVSM, B: int, S_src: int, S_tgt: int) -> None:
    poses = _poses(B, S_src + S_tgt)
    with torch.no_grad():
        out = lvsm(
            torch.rand(B, S_src, 3, IMG, IMG),
            src_K=_K(S_src, B),
            src_cam_from_world=poses[:, :S_src],
            tgt_K=_K(S_tgt, B),
            tgt_cam_from_world=poses[:, S_src:],
            scale=torch.ones(B),
        )
    assert out.shape == (B, S_tgt, 3, IMG, IMG)
    assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0


def test_bf16_autocast(lvsm: LVSM) -> None:
    """The training loop runs under bf16 autocast: the rays stay float32, the output is float32."""
    poses = _poses(1, 2)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = lvsm(
            torch.rand(1, 1, 3, IMG, IMG),
            src_K=_K(1),
            src_cam_from_world=poses[:, :1],
            tgt_K=_K(1),
            tgt_cam_from_world=poses[:, 1:],
            scale=torch.ones(1),
        )
    assert out.dtype == torch.float32 and torch.isfinite(out).all()


def test_targets_are_decoded_independently(lvsm: LVSM) -> None:
    src, poses = torch.rand(1, 2, 3, IMG, IMG), _poses(1, 4)

    def render(tgt_poses: torch.Tensor) -> torch.Tensor:
        return lvsm(
            src,
            src_K=_K(2),
            src_cam_from_world=poses[:, :2],
            tgt_K=_K(2),
            tgt_cam_from_world=tgt_poses,
            scale=torch.ones(1),
        )

    a = render(poses[:, 2:4])
    other = poses[:, 2:4].clone()
    other[:, 1, :3, 3] += 1.0  # move only target 1
    b = render(other)
    torch.testing.assert_close(a[:, 0], b[:, 0], atol=1e-6, rtol=0)
    assert not torch.allclose(a[:, 1], b[:, 1])


def test_raises(lvsm: LVSM) -> None:
    with pytest.raises(ValueError, match="num_heads"):
        LVSMConfig(width=30, num_heads=4)
    with pytest.raises(ValueError, match="src_K"):
        lvsm(
            torch.rand(1, 2, 3, IMG, IMG),
            src_K=_K(1),
            src_cam_from_world=_poses(1, 2),
            tgt_K=_K(1),
            tgt_cam_from_world=_poses(1, 1),
            scale=torch.ones(1),
        )
    with pytest.raises(ValueError, match="scale"):
        rays_in_reference_frame(
            _K(1), _poses(1, 1), _poses(1, 1)[:, 0], torch.zeros(1), image_size=(IMG, IMG)
        )


def test_loss_values() -> None:
    target = torch.rand(2, 3, 3, 8, 8) * 0.8
    total, details = lvsm_loss(target + 0.1, target, LVSMLossConfig(gradient_weight=1.0))
    torch.testing.assert_close(details["mse"], torch.tensor(0.01))
    torch.testing.assert_close(details["grad_l1"], torch.tensor(0.0), atol=1e-6, rtol=0)  # a constant offset
    torch.testing.assert_close(details["psnr"], torch.tensor(20.0))
    ramp = torch.arange(8.0).expand(1, 1, 3, 8, 8) / 8  # d/dx = 1/8, d/dy = 0
    _, details = lvsm_loss(ramp, torch.zeros_like(ramp), LVSMLossConfig(gradient_weight=1.0))
    torch.testing.assert_close(details["grad_l1"], torch.tensor(0.5 * (1 / 8 + 0.0)))
    assert total.shape == ()


def test_lvsm_plus_3dfm_units(lvsm: LVSM) -> None:
    torch.manual_seed(0)
    backbone = VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=IMG))
    model = LVSMPlus3DFM(lvsm, backbone)
    poses, src = _poses(1, 4), torch.rand(1, 2, 3, IMG, IMG)

    def run(poses: torch.Tensor, scale: torch.Tensor | None):
        return model(
            src,
            src_K=_K(2),
            src_cam_from_world=poses[:, :2],
            tgt_K=_K(2),
            tgt_cam_from_world=poses[:, 2:],
            scale=scale,
        )

    pred = run(poses, torch.tensor([1.5]))
    assert pred.images.shape == (1, 2, 3, IMG, IMG)
    assert pred.depth.shape == pred.conf.shape == (1, 2, IMG, IMG) and (pred.depth > 0).all()
    # The same scene in units 4x smaller: identical images, depth 4x larger.
    scaled = poses.clone()
    scaled[..., :3, 3] *= 4.0
    again = run(scaled, torch.tensor([6.0]))
    torch.testing.assert_close(again.images, pred.images, atol=1e-5, rtol=0)
    torch.testing.assert_close(again.depth, 4.0 * pred.depth, atol=1e-4, rtol=1e-4)
    assert run(poses, None).scale.shape == (1,)  # the 3DFM's own source-0 median
    with pytest.raises(TypeError, match="TokenBackbone"):
        LVSMPlus3DFM(lvsm, torch.nn.Linear(2, 2))


def test_config_roundtrip(lvsm: LVSM, tmp_path) -> None:
    save_lvsm(lvsm, tmp_path / "lvsm")
    loaded = load_lvsm(tmp_path / "lvsm")
    assert loaded.config == lvsm.config
    poses = _poses(1, 2)
    args = dict(
        src_K=_K(1),
        src_cam_from_world=poses[:, :1],
        tgt_K=_K(1),
        tgt_cam_from_world=poses[:, 1:],
        scale=torch.ones(1),
    )
    src = torch.rand(1, 1, 3, IMG, IMG)
    torch.testing.assert_close(loaded(src, **args), lvsm(src, **args), rtol=0, atol=0)
    with pytest.raises(ValueError, match="arch"):
        from z3d.baselines.depth_diffusion import read_model_dir

        read_model_dir(tmp_path / "lvsm", arch="depth_diffusion", config_cls=LVSMConfig)
