"""Depth Diffusion baseline: patches, the shared flow objective, shapes, exact decoding, checkpoints."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from z3d.backbones.vggt import VGGT, vggt_toy_config
from z3d.baselines.depth_diffusion import (
    DepthDiffusionConfig,
    DepthDiffusionModel,
    dd_dit_config,
    depth_to_patches,
    load_depth_diffusion,
    patches_to_depth,
    patchify,
    save_depth_diffusion,
    unpatchify,
)
from z3d.diffusion.dit import dit_tiny
from z3d.diffusion.flow_model import FrozenEncoderFlowModel
from z3d.diffusion.objective import flow_matching_loss
from z3d.diffusion.sampling import sample_flow
from z3d.diffusion.schedules import add_noise, dimension_shift, shift_sigmas, x0_from_velocity
from z3d.model import Z3DConfig, Z3DModel, relative_pose12

IMG = 56


@pytest.fixture(scope="module")
def backbone() -> VGGT:
    torch.manual_seed(0)
    return VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=IMG)).eval()


def _model(backbone: VGGT, condition: str = "depth") -> DepthDiffusionModel:
    torch.manual_seed(1)
    dit = dd_dit_config(width=32, depth=1, num_heads=2, condition=condition)
    return DepthDiffusionModel(DepthDiffusionConfig(dit=dit, condition=condition), backbone)


def _poses(B: int, S: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(S)
    poses = torch.eye(4).repeat(B, S, 1, 1)
    poses[..., :3, 3] = 0.3 * torch.randn(B, S, 3, generator=gen)
    return poses  # [B, S, 4, 4]


# -- patches ---------------------------------------------------------------------------------
@pytest.mark.parametrize(("C", "H", "W", "p"), [(1, 28, 56, 14), (3, 16, 24, 8), (6, 14, 14, 14)])
def test_patchify_roundtrip(C: int, H: int, W: int, p: int) -> None:
    x = torch.randn(2, 3, C, H, W)
    patches = patchify(x, p)
    assert patches.shape == (2, 3, (H // p) * (W // p), p * p * C)
    torch.testing.assert_close(unpatchify(patches, (H // p, W // p), p), x, rtol=0, atol=0)


def test_patchify_order() -> None:
    image = torch.arange(4 * 6, dtype=torch.float32).reshape(1, 4, 6)  # [C=1, H=4, W=6]
    patches = patchify(image, 2)  # grid 2 x 3
    assert patches.shape == (6, 4)
    torch.testing.assert_close(patches[0], torch.tensor([0.0, 1.0, 6.0, 7.0]))  # top-left block, row-major
    torch.testing.assert_close(patches[1], torch.tensor([2.0, 3.0, 8.0, 9.0]))  # grid is row-major
    torch.testing.assert_close(patches[3], torch.tensor([12.0, 13.0, 18.0, 19.0]))


def test_patchify_raises() -> None:
    with pytest.raises(ValueError, match="patch_size"):
        patchify(torch.zeros(1, 1, 15, 14), 14)
    with pytest.raises(ValueError, match="grid"):
        unpatchify(torch.zeros(1, 5, 196), (2, 2), 14)


def test_depth_patches_roundtrip() -> None:
    depth = 0.5 + 3 * torch.rand(2, 3, 28, 42)
    scale = torch.tensor([1.5, 0.25])
    patches = depth_to_patches(depth, scale, 14)
    assert patches.shape == (2, 3, 6, 196)
    torch.testing.assert_close(patches[1, 0, 0, 0], torch.log(depth[1, 0, 0, 0] / 0.25))
    torch.testing.assert_close(patches_to_depth(patches, scale, grid=(2, 3), patch_size=14), depth)
    with pytest.raises(ValueError, match="scale"):
        depth_to_patches(depth, torch.tensor([1.0, 0.0]), 14)


# -- the model -------------------------------------------------------------------------------
def test_smoke_and_frozen_backbone(backbone: VGGT) -> None:
    model = _model(backbone).train()
    assert not backbone.training and not any(p.requires_grad for p in model.backbone.parameters())
    src, tgt = torch.rand(1, 1, 3, IMG, IMG), torch.rand(1, 1, 3, IMG, IMG)
    cond = model.encode_sources(src)
    x0 = model.encode_targets(src, tgt)
    pose12 = relative_pose12(torch.eye(4)[None], _poses(1, 1), torch.ones(1))
    loss = model.flow_loss(
        cond.taps, x0, pose12, grid=cond.grid, generators=[torch.Generator().manual_seed(0)]
    )
    loss.backward()
    assert torch.isfinite(loss) and model.denoiser.x_embed.weight.grad is not None


@pytest.mark.parametrize(
    ("B", "S_src", "S_tgt", "condition"),
    [(1, 1, 1, "depth"), (2, 2, 4, "depth"), (2, 1, 3, "depth"), (1, 2, 3, "depth_conf")],
)
def test_shapes(backbone: VGGT, B: int, S_src: int, S_tgt: int, condition: str) -> None:
    model = _model(backbone, condition).eval()
    src, tgt = torch.rand(B, S_src, 3, IMG, IMG), torch.rand(B, S_tgt, 3, IMG, IMG)
    cond = model.encode_sources(src)
    assert len(cond.taps) == (2 if condition == "depth_conf" else 1) and cond.grid == (4, 4)
    assert all(t.shape == (B, S_src, 16, 196) for t in cond.taps)
    assert cond.median.shape == (B,) and cond.depth.shape == (B, S_src, IMG, IMG)
    # Source 0's log-ratio is centred on its median: its median log-ratio is 0.
    torch.testing.assert_close(
        cond.taps[0][:, 0].flatten(1).median(dim=1).values, torch.zeros(B), atol=1e-5, rtol=0
    )
    x0 = model.encode_targets(src, tgt)
    assert x0.shape == (B, S_tgt, 16, 196) and torch.isfinite(x0).all()
    gens = [torch.Generator().manual_seed(i) for i in range(B)]
    pose12 = relative_pose12(_poses(B, 1)[:, 0], _poses(B, S_tgt), torch.ones(B))
    assert model.flow_loss(cond.taps, x0, pose12, grid=cond.grid, generators=gens).shape == ()
    pred = model.predict(src, _poses(B, 1)[:, 0], _poses(B, S_tgt), scale=torch.full((B,), 2.0), num_steps=1)
    assert pred.depth.shape == (B, S_tgt, IMG, IMG) and (pred.depth > 0).all()
    assert pred.log_ratio.shape == (B, S_tgt, 16, 196)
    torch.testing.assert_close(pred.depth, 2.0 * torch.exp(unpatchify(pred.log_ratio, (4, 4), 14)[:, :, 0]))


def test_raises(backbone: VGGT) -> None:
    with pytest.raises(ValueError, match="token_dim"):
        DepthDiffusionConfig(dit=dit_tiny(32))
    with pytest.raises(ValueError, match="num_taps"):
        DepthDiffusionConfig(dit=dd_dit_config(width=32, depth=1, num_heads=2), condition="depth_conf")
    with pytest.raises(ValueError, match="patch_size"):
        dit = dd_dit_config(width=32, depth=1, num_heads=2, patch_size=8)
        DepthDiffusionModel(DepthDiffusionConfig(dit=dit, patch_size=8), backbone)
    model = _model(backbone)
    taps = [torch.zeros(2, 1, 16, 196)]
    with pytest.raises(ValueError, match="generators"):
        model.flow_loss(
            taps, torch.zeros(2, 1, 16, 196), torch.zeros(2, 1, 12), grid=(4, 4), generators=[None]
        )
    with pytest.raises(ValueError, match="src_images"):
        model.predict(torch.rand(1, 3, IMG, IMG), torch.eye(4)[None], _poses(1, 1))


def test_loss_uses_the_dimension_shift(backbone: VGGT) -> None:
    """α = sqrt(S_tgt·P·p² / 4096), recomputed here by hand from the same generators."""
    model = _model(backbone)
    with torch.no_grad():
        model.denoiser.final_layer.linear.weight.normal_(std=0.05)  # a non-zero velocity
    B, S, P, C = 2, 3, 16, 196
    x0, taps = torch.randn(B, S, P, C), [torch.randn(B, 1, P, C)]
    pose12 = torch.randn(B, S, 12)
    loss = model.flow_loss(
        taps, x0, pose12, grid=(4, 4), generators=[torch.Generator().manual_seed(i) for i in range(B)]
    )
    alpha = dimension_shift(S, P, C)
    assert alpha == pytest.approx((S * P * C / 4096) ** 0.5)
    sigmas, noises = [], []
    for i in range(B):
        g = torch.Generator().manual_seed(i)
        sigmas.append(shift_sigmas(torch.sigmoid(torch.randn(1, generator=g)), alpha))
        noises.append(torch.randn(S, P, C, generator=g))
    sigma, noise = torch.cat(sigmas), torch.stack(noises)
    with torch.no_grad():
        v = model.denoiser(add_noise(x0, noise, sigma), sigma, pose12, grid=(4, 4), sources=taps)
    torch.testing.assert_close(loss, torch.mean((v - (noise - x0)) ** 2))


def test_same_objective_as_z3d(backbone: VGGT) -> None:
    """DD and Z3D share one flow objective: Z3D's flow_loss is flow_matching_loss on standardised tokens."""
    assert DepthDiffusionModel.flow_loss is Z3DModel.flow_loss is FrozenEncoderFlowModel.flow_loss
    assert DepthDiffusionModel.sample is Z3DModel.sample
    torch.manual_seed(0)
    z3d = Z3DModel(Z3DConfig(dit=dit_tiny(backbone.token_dim, depth=1, num_heads=2)), backbone)
    with torch.no_grad():
        z3d.denoiser.final_layer.linear.weight.normal_(std=0.05)
    B, S, P, C = 2, 2, 16, backbone.token_dim
    x0 = torch.randn(B, S, P, C)
    sources = [torch.randn(B, 1, P, C) for _ in backbone.tap_layers]
    pose12 = torch.randn(B, S, 12)

    def gens():
        return [torch.Generator().manual_seed(7 + i) for i in range(B)]

    expected = z3d.flow_loss(sources, x0, pose12, grid=(4, 4), generators=gens())
    got = flow_matching_loss(
        z3d.denoiser,
        z3d.standardizer.normalize(x0),
        sources,
        pose12,
        grid=(4, 4),
        generators=gens(),
        flow=z3d.config.flow,
    )
    torch.testing.assert_close(got, expected)


def test_exact_velocity_decodes_exact_x0(backbone: VGGT) -> None:
    """With the exact velocity ε − x0, one x0-estimate and the Euler sampler return the depth exactly."""
    model = _model(backbone)
    B, S = 2, 3
    depth = 0.5 + 4 * torch.rand(B, S, IMG, IMG, dtype=torch.float64).float()
    scale = torch.tensor([1.3, 2.0])
    patches = depth_to_patches(depth, scale, 14)
    model.standardizer.calibrate([patches])  # non-trivial statistics
    x0 = model.standardizer.normalize(patches)
    noise = torch.randn_like(x0)
    sigma = torch.tensor([0.3, 0.9])
    x_t = add_noise(x0, noise, sigma)
    x0_hat = x0_from_velocity(x_t, noise - x0, sigma)
    decoded = model.decode(model.standardizer.denormalize(x0_hat), grid=(4, 4), scale=scale)
    torch.testing.assert_close(decoded, depth, rtol=1e-4, atol=1e-4)
    # The sampler: on a straight path the exact velocity at x_σ is (x_σ − x0) / σ.
    sampled = sample_flow(
        lambda x, s: (x - x0) / s.reshape(-1, 1, 1, 1), noise, shift=dimension_shift(S, 16, 196), num_steps=5
    )
    decoded = model.decode(model.standardizer.denormalize(sampled), grid=(4, 4), scale=scale)
    torch.testing.assert_close(decoded, depth, rtol=1e-4, atol=1e-4)


def test_config_roundtrip(backbone: VGGT, tmp_path) -> None:
    model = _model(backbone, "depth_conf").eval()
    model.standardizer.calibrate([torch.randn(4, 196) * 0.3 + 0.1])
    with torch.no_grad():
        model.denoiser.final_layer.linear.weight.normal_(std=0.05)
    save_depth_diffusion(model, tmp_path / "dd", backbone_dir=None)
    loaded = load_depth_diffusion(tmp_path / "dd", backbone=backbone)
    assert loaded.config == model.config
    src = torch.rand(1, 1, 3, IMG, IMG)
    a = model.predict(
        src, torch.eye(4)[None], _poses(1, 2), num_steps=2, generator=torch.Generator().manual_seed(0)
    )
    b = loaded.predict(
        src, torch.eye(4)[None], _poses(1, 2), num_steps=2, generator=torch.Generator().manual_seed(0)
    )
    torch.testing.assert_close(a.depth, b.depth, rtol=0, atol=0)
    with pytest.raises(ValueError, match="backbone"):
        load_depth_diffusion(tmp_path / "dd")  # none recorded, none given
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_depth_diffusion(tmp_path / "missing", backbone=backbone)


def test_output_conv_dd_saves_loads_and_reaches_the_depth(backbone: VGGT, tmp_path) -> None:
    """DD's output convolution: stored with the weights, and once trained it changes the depth."""
    torch.manual_seed(1)
    dit = dd_dit_config(width=32, depth=1, num_heads=2, camera_conditioning="rays_prior")
    model = DepthDiffusionModel(
        DepthDiffusionConfig(dit=dataclasses.replace(dit, output_conv=True)), backbone
    ).eval()
    with torch.no_grad():
        model.denoiser.final_layer.linear.weight.normal_(std=0.05)
    src = torch.rand(1, 2, 3, IMG, IMG, generator=torch.Generator().manual_seed(4))
    src_poses = _poses(1, 2)
    src_poses[:, 0] = torch.eye(4)

    def predict(m: DepthDiffusionModel) -> torch.Tensor:
        return m.predict(
            src, src_poses[:, 0], _poses(1, 2), num_steps=2, generator=torch.Generator().manual_seed(0),
            cam_from_world_src=src_poses, K_src=_K(1, 2, 40.0), K_tgt=_K(1, 2, 40.0),
        ).depth  # fmt: skip

    untrained = predict(model)
    with torch.no_grad():
        model.denoiser.output_conv.weight.normal_(std=0.05)
    trained = predict(model)
    assert (trained - untrained).abs().max() > 1e-4
    save_depth_diffusion(model, tmp_path / "dd", backbone_dir=None)
    loaded = load_depth_diffusion(tmp_path / "dd", backbone=backbone)
    assert loaded.config.dit.output_conv
    torch.testing.assert_close(predict(loaded), trained, rtol=0, atol=0)


# -- camera conditioning ------------------------------------------------------------------------
def _ray_model(backbone: VGGT, conditioning: str) -> DepthDiffusionModel:
    """A DD whose denoiser is perturbed off its zero init, so that its conditioning reaches the output."""
    torch.manual_seed(2)
    dit = dd_dit_config(width=32, depth=1, num_heads=2, camera_conditioning=conditioning)
    model = DepthDiffusionModel(DepthDiffusionConfig(dit=dit), backbone).eval()
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in model.denoiser.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=gen))
    return model


def _K(B: int, S: int, fx: float) -> torch.Tensor:
    K = torch.tensor([[fx, 0.0, IMG / 2], [0.0, fx, IMG / 2], [0.0, 0.0, 1.0]])
    return K.repeat(B, S, 1, 1)  # [B, S, 3, 3]


@pytest.mark.parametrize("conditioning", ["pose12", "rays", "rays_prior"])
def test_target_intrinsics_reach_dd_only_with_ray_conditionings(backbone: VGGT, conditioning: str) -> None:
    """As Z3D's: the paper's pose12 DD ignores a target's K; the rays (and the prior) carry it."""
    model = _ray_model(backbone, conditioning)
    src = torch.rand(1, 2, 3, IMG, IMG, generator=torch.Generator().manual_seed(4))
    src_poses = _poses(1, 2)
    src_poses[:, 0] = torch.eye(4)
    depths = []
    for fx in (30.0, 60.0):
        pred = model.predict(
            src, src_poses[:, 0], _poses(1, 3), num_steps=2, generator=torch.Generator().manual_seed(0),
            cam_from_world_src=src_poses, K_src=_K(1, 2, 40.0), K_tgt=_K(1, 3, fx),
        )  # fmt: skip
        assert pred.depth.shape == (1, 3, IMG, IMG) and torch.isfinite(pred.depth).all()
        depths.append(pred.depth)
    differs = (depths[0] - depths[1]).abs().max() > 1e-6
    assert bool(differs) == (conditioning != "pose12")


def test_ray_conditioned_dd_trains_and_refuses_what_it_cannot_take(backbone: VGGT) -> None:
    model = _ray_model(backbone, "rays_prior").train()
    src, tgt = torch.rand(2, 2, 3, IMG, IMG), torch.rand(2, 1, 3, IMG, IMG)
    cond = model.encode_sources(src)
    src_poses, tgt_poses = _poses(2, 2), _poses(2, 1)
    tgt_geo, src_geo = model.camera_geometry(
        cam_from_world_src=src_poses, K_src=_K(2, 2, 40.0), cam_from_world_tgt=tgt_poses, K_tgt=_K(2, 1, 40.0),
        pose_scale=torch.ones(2), grid=cond.grid, source_taps=cond.taps,
    )  # fmt: skip
    assert src_geo.shape == (2, 2, 16, 6) and tgt_geo.shape[:3] == (2, 1, 16) and tgt_geo.shape[-1] > 6
    # The prior's coverage of a target posed as source 0 is (nearly) complete; of a target
    # turned away from every source, empty.
    same_geo, _ = model.camera_geometry(
        cam_from_world_src=src_poses, K_src=_K(2, 2, 40.0), cam_from_world_tgt=src_poses[:, :1],
        K_tgt=_K(2, 1, 40.0), pose_scale=torch.ones(2), grid=cond.grid, source_taps=cond.taps,
    )  # fmt: skip
    cells = model.config.dit.prior_cells
    assert same_geo[..., 6 + cells * cells :].mean() > 0.95
    away = src_poses[:, :1].clone()
    away[:, :, :3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))  # 180 degrees about y
    away[:, :, :3, 3] = 0.0
    away_geo, _ = model.camera_geometry(
        cam_from_world_src=src_poses, K_src=_K(2, 2, 40.0), cam_from_world_tgt=away,
        K_tgt=_K(2, 1, 40.0), pose_scale=torch.ones(2), grid=cond.grid, source_taps=cond.taps,
    )  # fmt: skip
    assert away_geo[..., 6 + cells * cells :].max() == 0
    pose12 = relative_pose12(src_poses[:, 0], tgt_poses, torch.ones(2))
    loss = model.flow_loss(
        cond.taps, model.encode_targets(src, tgt), pose12, grid=cond.grid,
        generators=[torch.Generator().manual_seed(i) for i in range(2)],
        target_geometry=tgt_geo, source_geometry=src_geo,
    )  # fmt: skip
    loss.backward()
    assert torch.isfinite(loss) and model.denoiser.x_embed.weight.grad is not None
    with pytest.raises(ValueError, match="needs cam_from_world_src, K_src and K_tgt"):
        model.predict(src, src_poses[:, 0], tgt_poses, num_steps=1)
    with pytest.raises(ValueError, match="rays_warp"):
        DepthDiffusionConfig(
            dit=dd_dit_config(width=32, depth=1, num_heads=2, camera_conditioning="rays_warp")
        )


def _render_model(backbone: VGGT) -> DepthDiffusionModel:
    """DD handed the rendered view's 3DFM depth, predicting the clean patches as a correction of it."""
    torch.manual_seed(2)
    dit = dataclasses.replace(
        dd_dit_config(width=32, depth=1, num_heads=2, camera_conditioning="rays_render"),
        prediction="sample", warp_residual=True,
    )  # fmt: skip
    model = DepthDiffusionModel(DepthDiffusionConfig(dit=dit), backbone).eval()
    gen = torch.Generator().manual_seed(5)
    model.standardizer.calibrate([torch.randn(4, 1, 16, 196, generator=gen) * 0.3 + 0.1])
    return model


def test_rendered_view_dd_starts_as_the_3dfm_depth_of_the_rendering(backbone: VGGT) -> None:
    """Untrained (zero-initialised correction), the rays_render DD returns the rendering's 3DFM depth.

    One Euler step lands on the clean prediction exactly; more steps keep a trace of the noise
    below ``DiTConfig.sample_sigma_min`` (the velocity's floor on σ), as Z3D's untrained start does.
    """
    model = _render_model(backbone)
    src = torch.rand(1, 2, 3, IMG, IMG, generator=torch.Generator().manual_seed(4))
    src_poses = _poses(1, 2)
    src_poses[:, 0] = torch.eye(4)
    tgt_poses, K_src, K_tgt = _poses(1, 3), _K(1, 2, 40.0), _K(1, 3, 40.0)
    scale = torch.tensor([2.5])
    pred = model.predict(
        src, src_poses[:, 0], tgt_poses, scale=scale, num_steps=1, generator=torch.Generator().manual_seed(0),
        cam_from_world_src=src_poses, K_src=K_src, K_tgt=K_tgt,
    )  # fmt: skip
    condition = model.encode_sources(src)
    patches = model.render_targets(
        src, condition.depth, K_src=K_src, cam_from_world_src=src_poses, K_tgt=K_tgt,
        cam_from_world_tgt=tgt_poses, pose_scale=scale,
    )  # fmt: skip
    assert patches.shape == (1, 3, 16, 196)
    expected = patches_to_depth(patches, scale, grid=condition.grid, patch_size=14)
    torch.testing.assert_close(pred.depth, expected, rtol=1e-4, atol=1e-5)
    # The rendering depends on the target camera: another pose renders (and returns) other depth.
    other = model.render_targets(
        src, condition.depth, K_src=K_src, cam_from_world_src=src_poses, K_tgt=K_tgt,
        cam_from_world_tgt=_poses(1, 3) * 0 + torch.eye(4), pose_scale=scale,
    )  # fmt: skip
    assert (other - patches).abs().max() > 1e-3
    with pytest.raises(ValueError, match="render_patches"):
        model.camera_geometry(
            cam_from_world_src=src_poses, K_src=K_src, cam_from_world_tgt=tgt_poses, K_tgt=K_tgt,
            pose_scale=scale, grid=condition.grid, source_taps=condition.taps,
        )  # fmt: skip


def test_rendered_view_dd_features_carry_the_standardised_rendering(backbone: VGGT) -> None:
    """The target features: rays, prior, the rendered patch standardised as x0, its coverage."""
    model = _render_model(backbone)
    src = torch.rand(1, 1, 3, IMG, IMG, generator=torch.Generator().manual_seed(6))
    poses, K = torch.eye(4)[None, None], _K(1, 1, 40.0)
    condition = model.encode_sources(src)
    render = torch.randn(1, 1, 16, 196, generator=torch.Generator().manual_seed(7))
    tgt_geo, _ = model.camera_geometry(
        cam_from_world_src=poses, K_src=K, cam_from_world_tgt=poses, K_tgt=K, pose_scale=torch.ones(1),
        grid=condition.grid, source_taps=condition.taps, render_patches=render,
    )  # fmt: skip
    dit = model.config.dit
    assert tgt_geo.shape == (1, 1, 16, dit.target_geometry_dim)
    torch.testing.assert_close(tgt_geo[..., dit.warped_token_slice], model.standardizer.normalize(render))
    assert tgt_geo[..., -1].min() > 0.9  # the target is source 0: every patch is covered
