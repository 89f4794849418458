"""The Z3D DiT denoiser: shapes, zero-init, per-view conditioning, cache, gradients, config."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from z3d.diffusion.dit import DiT, DiTConfig, dit_tiny, dit_vggt_1b, sincos_pos_embed_2d
from z3d.diffusion.schedules import euler_step
from z3d.utils.config import config_from_dict, config_to_dict

WIDTH = 32
TAP_DIM = 24


def _config(**overrides) -> DiTConfig:
    return dataclasses.replace(dit_tiny(WIDTH, tap_dim=TAP_DIM), **overrides)


def _inputs(
    batch: int, num_src: int, num_tgt: int, grid: tuple[int, int], source_grid=None, *, seed: int = 0
):
    gen = torch.Generator().manual_seed(seed)
    h, w = grid
    hs, ws = grid if source_grid is None else source_grid
    x_t = torch.randn(batch, num_tgt, h * w, WIDTH, generator=gen)
    t = torch.rand(batch, generator=gen)
    pose12 = torch.randn(batch, num_tgt, 12, generator=gen)
    sources = [torch.randn(batch, num_src, hs * ws, TAP_DIM, generator=gen) for _ in range(4)]
    return x_t, t, pose12, sources


def _randomize(model: DiT, std: float = 0.2) -> DiT:
    """Give every parameter (zero-initialised ones included) a non-trivial value."""
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for param in model.parameters():
            param.copy_(torch.randn(param.shape, generator=gen) * std)
    return model


@pytest.mark.parametrize(
    ("batch", "num_src", "num_tgt", "grid", "source_grid"),
    [
        (1, 1, 1, (2, 3), None),  # 1 -> 1
        (2, 2, 4, (3, 2), None),  # 2 -> 4
        (1, 2, 3, (2, 5), (3, 3)),  # odd target count, rectangular, source grid of its own
    ],
)
@pytest.mark.parametrize("cross_attn_modulation", ["none", "adaln_zero"])
def test_shapes(batch, num_src, num_tgt, grid, source_grid, cross_attn_modulation) -> None:
    model = _randomize(DiT(_config(cross_attn_modulation=cross_attn_modulation)))
    x_t, t, pose12, sources = _inputs(batch, num_src, num_tgt, grid, source_grid)
    v = model(x_t, t, pose12, grid=grid, sources=sources, source_grid=source_grid)
    assert v.shape == x_t.shape
    assert torch.isfinite(v).all()
    cache = model.precompute_context(sources, source_grid=source_grid or grid)
    num_ctx = 4 * num_src * (source_grid or grid)[0] * (source_grid or grid)[1]
    assert len(cache.layers) == model.config.depth + 1
    assert cache.layers[0].keys.shape == (
        batch,
        model.config.num_heads,
        num_ctx,
        WIDTH // model.config.num_heads,
    )


def test_zero_init_first_step_is_identity() -> None:
    model = DiT(_config())
    x_t, t, pose12, sources = _inputs(2, 2, 3, (2, 3))
    v = model(x_t, t, pose12, grid=(2, 3), sources=sources)
    assert torch.count_nonzero(v) == 0  # the final projection starts at exactly zero
    assert torch.equal(euler_step(x_t, v, 1.0, 0.98), x_t)
    for block in model.blocks:
        assert torch.count_nonzero(block.adaLN_modulation.linear.weight) == 0
    assert torch.count_nonzero(model.final_layer.adaLN_modulation.linear.weight) == 0


@pytest.mark.parametrize("cross_attn_modulation", ["none", "adaln_zero"])
def test_cache_on_off_identical(cross_attn_modulation: str) -> None:
    model = _randomize(DiT(_config(cross_attn_modulation=cross_attn_modulation)))
    x_t, t, pose12, sources = _inputs(2, 2, 3, (3, 2))
    uncached = model(x_t, t, pose12, grid=(3, 2), sources=sources)
    cache = model.precompute_context(sources, source_grid=(3, 2))
    cached = model(x_t, t, pose12, grid=(3, 2), context=cache)
    assert torch.allclose(cached, uncached, atol=1e-6, rtol=0)
    # a cache repeated over the batch serves several noise samples per scene
    repeated = cache.repeat_batch(2)
    x2, t2, p2 = x_t.repeat_interleave(2, 0), t.repeat_interleave(2, 0), pose12.repeat_interleave(2, 0)
    assert torch.allclose(model(x2, t2, p2, grid=(3, 2), context=repeated)[::2], uncached, atol=1e-5)


def test_target_views_attend_jointly_and_are_conditioned_per_view() -> None:
    model = _randomize(DiT(_config()))
    x_t, t, pose12, sources = _inputs(1, 1, 3, (2, 3))
    base = model(x_t, t, pose12, grid=(2, 3), sources=sources)
    # Permuting the target views (tokens and poses together) permutes the output: conditioning
    # travels with each view, and nothing else distinguishes views.
    perm = torch.tensor([2, 0, 1])
    permuted = model(x_t[:, perm], t, pose12[:, perm], grid=(2, 3), sources=sources)
    assert torch.allclose(permuted, base[:, perm], atol=1e-5)
    # Changing only view 0's tokens changes view 2's output: joint self-attention.
    x_other = x_t.clone()
    x_other[:, 0] += 1.0
    changed = model(x_other, t, pose12, grid=(2, 3), sources=sources)
    assert not torch.allclose(changed[:, 2], base[:, 2], atol=1e-4)
    # The same tokens under two different poses give different outputs.
    same = model(x_t[:, :1].expand(1, 2, -1, -1), t, pose12[:, :2], grid=(2, 3), sources=sources)
    assert not torch.allclose(same[:, 0], same[:, 1], atol=1e-4)


def test_positions_depend_on_grid_shape() -> None:
    model = _randomize(DiT(_config()))
    x_t, t, pose12, sources = _inputs(1, 1, 1, (2, 3))
    a = model(x_t, t, pose12, grid=(2, 3), sources=sources)
    b = model(x_t, t, pose12, grid=(3, 2), sources=sources)
    assert not torch.allclose(a, b, atol=1e-4)
    pos = sincos_pos_embed_2d(2, 3, 16)
    assert pos.shape == (6, 16)
    cols = torch.tensor([0, 1, 2, 0, 1, 2])
    assert torch.allclose(pos[:, 0], torch.sin(cols.float()))  # first half: column, ω_0 = 1
    assert torch.allclose(pos[:, 8], torch.sin(torch.tensor([0.0, 0, 0, 1, 1, 1])))  # second half: row


def test_raises() -> None:
    model = DiT(_config())
    x_t, t, pose12, sources = _inputs(2, 1, 2, (2, 3))
    with pytest.raises(ValueError, match="grid"):
        model(x_t, t, pose12, grid=(3, 3), sources=sources)
    with pytest.raises(ValueError, match="sources"):
        model(x_t, t, pose12, grid=(2, 3), sources=sources[:3])
    with pytest.raises(ValueError, match=r"sources\[1\]"):
        bad = [sources[0], sources[1][..., :5], *sources[2:]]
        model(x_t, t, pose12, grid=(2, 3), sources=bad)
    with pytest.raises(ValueError, match="pose12"):
        model(x_t, t, pose12[:, :1], grid=(2, 3), sources=sources)
    with pytest.raises(ValueError, match="x_t"):
        model(x_t[..., :8], t, pose12, grid=(2, 3), sources=sources)
    with pytest.raises(ValueError, match="source_grid"):
        model(x_t, t, pose12, grid=(2, 3), sources=sources, source_grid=(2, 2))
    with pytest.raises(ValueError, match="exactly one"):
        model(x_t, t, pose12, grid=(2, 3))
    cache = model.precompute_context([s[:1] for s in sources], source_grid=(2, 3))
    with pytest.raises(ValueError, match="context"):
        model(x_t, t, pose12, grid=(2, 3), context=cache)
    with pytest.raises(ValueError, match="num_heads"):
        DiTConfig(width=30, depth=1, num_heads=4)
    with pytest.raises(ValueError, match="max_views"):
        DiT(_config(max_views=1))(
            x_t, t, pose12, grid=(2, 3), sources=[s.repeat(1, 2, 1, 1) for s in sources]
        )


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    model = DiT(_config(cross_attn_modulation="adaln_zero"))
    initial = {name: p.detach().clone() for name, p in model.named_parameters()}
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.0)
    x_t, t, pose12, sources = _inputs(2, 2, 2, (2, 3))
    target = torch.randn_like(x_t)
    got_grad = set()
    # Zero-init layers unlock one after another: output linear, then gates, then the branches.
    for _ in range(3):
        optimizer.zero_grad()
        loss = (model(x_t, t, pose12, grid=(2, 3), sources=sources) - target).square().mean()
        loss.backward()
        got_grad |= {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
        optimizer.step()
    names = {n for n, _ in model.named_parameters()}
    assert got_grad == names, f"no gradient for {sorted(names - got_grad)}"
    unchanged = [n for n, p in model.named_parameters() if torch.equal(p, initial[n])]
    assert not unchanged
    assert torch.count_nonzero(model.final_layer.linear.weight) > 0
    assert all(torch.count_nonzero(b.adaLN_modulation.linear.weight) > 0 for b in model.blocks)


def test_activation_checkpointing_matches() -> None:
    plain = _randomize(DiT(_config()))
    ckpt = DiT(_config(activation_checkpointing=True))
    ckpt.load_state_dict(plain.state_dict(), strict=True)
    x_t, t, pose12, sources = _inputs(1, 1, 2, (2, 2))
    outs = []
    for model in (plain, ckpt):
        out = model(x_t, t, pose12, grid=(2, 2), sources=sources)
        out.square().sum().backward()
        outs.append((out.detach(), model.blocks[0].attn.qkv.weight.grad.clone()))
    assert torch.allclose(outs[0][0], outs[1][0], atol=1e-6)
    assert torch.allclose(outs[0][1], outs[1][1], atol=1e-5)


def test_config_roundtrip_and_presets() -> None:
    config = _config(cross_attn_modulation="adaln_zero", qk_norm=False)
    reloaded_config = config_from_dict(DiTConfig, config_to_dict(config))
    assert reloaded_config == config
    model = _randomize(DiT(config))
    reloaded = DiT(reloaded_config)
    reloaded.load_state_dict(model.state_dict(), strict=True)
    x_t, t, pose12, sources = _inputs(1, 1, 2, (2, 2))
    assert torch.equal(
        model(x_t, t, pose12, grid=(2, 2), sources=sources),
        reloaded(x_t, t, pose12, grid=(2, 2), sources=sources),
    )
    full = dit_vggt_1b()
    assert (full.width, full.depth, full.num_heads, full.in_dim, full.source_dim) == (
        2048,
        12,
        16,
        2048,
        2048,
    )
    with torch.device("meta"):
        big = DiT(dataclasses.replace(full, depth=1))
    per_block = sum(p.numel() for p in big.blocks[0].parameters())
    assert per_block == pytest.approx(22 * 2048**2, rel=0.01)  # DECISIONS §9: ≈ 22·D² per block


# -- camera conditioning ---------------------------------------------------------------------
@pytest.mark.parametrize("conditioning", ["rays", "rays_prior", "rays_warp", "rays_render"])
def test_ray_conditionings_read_per_token_geometry(conditioning: str) -> None:
    cfg = _config(camera_conditioning=conditioning, prior_cells=2)
    model = _randomize(DiT(cfg)).eval()
    x_t, t, pose12, sources = _inputs(2, 2, 3, (2, 3))
    gen = torch.Generator().manual_seed(3)
    tgt_geo = torch.randn(2, 3, 6, cfg.target_geometry_dim, generator=gen)
    src_geo = torch.randn(2, 2, 6, cfg.source_geometry_dim, generator=gen)
    kwargs = dict(grid=(2, 3), sources=sources, target_geometry=tgt_geo, source_geometry=src_geo)
    with torch.no_grad():
        out = model(x_t, t, pose12, **kwargs)
        # One target token's geometry changes that token (and, through attention, others).
        moved = tgt_geo.clone()
        moved[0, 1, 4] += 1.0
        changed = model(x_t, t, pose12, **{**kwargs, "target_geometry": moved})
        assert (changed - out)[0, 1, 4].abs().max() > 1e-3
        assert torch.equal(changed[1], out[1])  # other samples untouched
        # Source geometry enters the context; the sampling cache carries it.
        src_moved = src_geo + 0.5
        assert (model(x_t, t, pose12, **{**kwargs, "source_geometry": src_moved}) - out).abs().max() > 1e-3
        cache = model.precompute_context(sources, source_grid=(2, 3), source_geometry=src_geo)
        cached = model(x_t, t, pose12, grid=(2, 3), context=cache, target_geometry=tgt_geo)
        assert torch.allclose(cached, out, atol=1e-5)
    with pytest.raises(ValueError, match="target_geometry: required"):
        model(x_t, t, pose12, grid=(2, 3), sources=sources, source_geometry=src_geo)
    with pytest.raises(ValueError, match="source_geometry: required"):
        model(x_t, t, pose12, grid=(2, 3), sources=sources, target_geometry=tgt_geo)


def test_camera_conditioning_dims_and_paper_default() -> None:
    assert _config().camera_conditioning == "pose12"
    assert (_config().target_geometry_dim, _config().source_geometry_dim) == (0, 0)
    assert not hasattr(DiT(_config()), "target_geometry_embed")  # the paper's model is unchanged
    assert _config(camera_conditioning="rays").target_geometry_dim == 6
    assert _config(camera_conditioning="rays_prior", prior_cells=7).target_geometry_dim == 6 + 2 * 49
    warp, render = (_config(camera_conditioning=c, prior_cells=2) for c in ("rays_warp", "rays_render"))
    assert warp.target_geometry_dim == render.target_geometry_dim == 6 + 8 + warp.in_dim + 1
    assert warp.warped_token_slice == render.warped_token_slice  # the same layout, another token
    with pytest.raises(ValueError, match="no warped token"):
        _ = _config(camera_conditioning="rays_prior").warped_token_slice
    with pytest.raises(ValueError, match="camera_conditioning"):
        _config(camera_conditioning="plucker")


# -- what the output means: velocity (the paper) or the clean sample ------------------------------
def _warp_inputs(cfg: DiTConfig):
    x_t, t, pose12, sources = _inputs(2, 1, 2, (2, 3))
    t = torch.tensor([0.7, 0.02])  # the second below sample_sigma_min
    gen = torch.Generator().manual_seed(5)
    tgt_geo = torch.randn(2, 2, 6, cfg.target_geometry_dim, generator=gen)
    tgt_geo[..., -1] = (torch.rand(2, 2, 6, generator=gen) > 0.5).float()  # the validity flag
    tgt_geo[..., cfg.warped_token_slice] *= tgt_geo[..., -1:]  # camera_geometry zeroes the unseen
    src_geo = torch.randn(2, 1, 6, cfg.source_geometry_dim, generator=gen)
    kwargs = dict(grid=(2, 3), sources=sources, target_geometry=tgt_geo, source_geometry=src_geo)
    return x_t, t, pose12, kwargs


def test_sample_prediction_returns_the_velocity_of_its_clean_tokens() -> None:
    cfg = _config(camera_conditioning="rays_warp", prior_cells=2, prediction="sample")
    x_t, t, pose12, kwargs = _warp_inputs(cfg)
    sigma = t.clamp_min(cfg.sample_sigma_min)[:, None, None, None]
    with torch.no_grad():
        v0 = DiT(cfg)(x_t, t, pose12, **kwargs)  # zero-initialised output: x̂0 = 0
        torch.testing.assert_close(v0, x_t / sigma)
        model = _randomize(DiT(cfg)).eval()
        v = model(x_t, t, pose12, **kwargs)
        x0_hat = x_t - sigma * v
        # One Euler step from σ to 0 lands on the predicted clean tokens.
        torch.testing.assert_close(x_t[:1] - t[0] * v[:1], x0_hat[:1], atol=1e-5, rtol=1e-5)
        # The residual variant adds exactly the warped token (0 where no source sees the patch).
        residual = DiT(dataclasses.replace(cfg, warp_residual=True)).eval()
        residual.load_state_dict(model.state_dict())
        warped = kwargs["target_geometry"][..., cfg.warped_token_slice]
        x0_res = x_t - sigma * residual(x_t, t, pose12, **kwargs)
        torch.testing.assert_close(x0_res, x0_hat + warped, atol=1e-5, rtol=1e-5)
        assert (warped[kwargs["target_geometry"][..., -1] == 0] == 0).all()
        # Zero-initialised, the residual model is the token-space reprojection.
        fresh = DiT(dataclasses.replace(cfg, warp_residual=True))(x_t, t, pose12, **kwargs)
        torch.testing.assert_close(x_t - sigma * fresh, warped, atol=1e-5, rtol=1e-5)


def test_prediction_config() -> None:
    assert (_config().prediction, _config().warp_residual) == ("velocity", False)  # the paper's
    with pytest.raises(ValueError, match="prediction"):
        _config(prediction="epsilon")
    with pytest.raises(ValueError, match="sample_sigma_min"):
        _config(prediction="sample", sample_sigma_min=0.0)
    with pytest.raises(ValueError, match="warp_residual needs"):
        _config(camera_conditioning="rays_warp", warp_residual=True)  # velocity: no clean sample to add to
    with pytest.raises(ValueError, match="warp_residual needs"):
        _config(camera_conditioning="rays", prediction="sample", warp_residual=True)
    cfg = _config(camera_conditioning="rays_warp", prediction="sample", warp_residual=True)
    assert config_from_dict(DiTConfig, config_to_dict(cfg)) == cfg
    render = _config(camera_conditioning="rays_render", prediction="sample", warp_residual=True)
    assert config_from_dict(DiTConfig, config_to_dict(render)) == render
    old = config_to_dict(_config(camera_conditioning="rays_warp"))  # a config written before these fields
    for key in ("prediction", "sample_sigma_min", "warp_residual"):
        old.pop(key)
    assert config_from_dict(DiTConfig, old).prediction == "velocity"


def test_the_training_loss_sees_the_predicted_clean_tokens() -> None:
    """flow_matching_loss's x̂0 is the sample prediction (σ ≥ σ_min); its loss is |x̂0 − x0|² / σ²."""
    from z3d.diffusion.objective import flow_matching_loss
    from z3d.diffusion.schedules import FlowMatchingConfig

    cfg = _config(camera_conditioning="rays_warp", prior_cells=2, prediction="sample", warp_residual=True)
    x_t, _, pose12, kwargs = _warp_inputs(cfg)
    x0 = torch.randn(x_t.shape, generator=torch.Generator().manual_seed(9))
    warped = kwargs["target_geometry"][..., cfg.warped_token_slice]
    gens = [torch.Generator().manual_seed(i) for i in range(2)]
    loss, x0_hat, sigma = flow_matching_loss(
        DiT(cfg), x0, kwargs["sources"], pose12, grid=(2, 3), generators=gens, flow=FlowMatchingConfig(),
        target_geometry=kwargs["target_geometry"], source_geometry=kwargs["source_geometry"], return_x0=True,
    )  # fmt: skip
    assert (sigma >= cfg.sample_sigma_min).all()
    torch.testing.assert_close(x0_hat, warped, atol=1e-5, rtol=1e-5)  # zero-initialised: the warp
    expected = (((warped - x0) / sigma[:, None, None, None]) ** 2).mean()
    torch.testing.assert_close(loss, expected, atol=1e-5, rtol=1e-5)


def test_output_conv_starts_unchanged_and_mixes_neighbouring_patches() -> None:
    grid = (3, 4)
    x_t, t, pose12, sources = _inputs(2, 1, 2, grid)
    plain = _randomize(DiT(_config()))
    conv = DiT(_config(output_conv=True))
    missing, unexpected = conv.load_state_dict(plain.state_dict(), strict=False)
    assert sorted(missing) == ["output_conv.bias", "output_conv.weight"] and not unexpected
    assert not conv.output_conv.weight.any() and not conv.output_conv.bias.any()  # zero-initialised
    torch.testing.assert_close(
        conv(x_t, t, pose12, grid=grid, sources=sources), plain(x_t, t, pose12, grid=grid, sources=sources)
    )

    # Trained, a patch's output depends on its neighbours' final-layer outputs, only on those
    # of its own view, and on nothing beyond the 3×3 neighbourhood.
    with torch.no_grad():
        conv.output_conv.weight.normal_(std=0.2)
    out = torch.randn(1, 2, grid[0] * grid[1], WIDTH)
    mixed = conv._convolve_output(out, grid)
    bumped = out.clone()
    bumped[0, 0, 0] += 1.0  # view 0, patch (0, 0)
    changed = (conv._convolve_output(bumped, grid) - mixed).abs().amax(-1)  # (1, S, P)
    near = torch.tensor([0, 1, 4, 5])  # (0,0), (0,1), (1,0), (1,1) on the 3×4 grid
    assert (changed[0, 0, near] > 1e-4).all()
    far = torch.tensor([p for p in range(12) if p not in near.tolist()])
    assert (changed[0, 0, far] == 0).all() and (changed[0, 1] == 0).all()


def test_output_conv_config_roundtrip() -> None:
    cfg = _config(output_conv=True)
    assert config_from_dict(DiTConfig, config_to_dict(cfg)) == cfg
    # A config written before the field existed reads as without it.
    old = config_to_dict(_config())
    old.pop("output_conv")
    assert config_from_dict(DiTConfig, old).output_conv is False
