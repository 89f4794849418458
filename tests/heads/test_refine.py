"""The depth refiner: its start, its reach, its invariance to the depth's units, its fill maps and
coarse branch, and its loss."""

from __future__ import annotations

import pytest
import torch

from z3d.heads.pixel_maps import error_pixel_inputs
from z3d.heads.refine import MAX_DELTA, DepthRefiner, DepthRefinerConfig, refine_loss


def _refiner(**kw) -> DepthRefiner:
    return DepthRefiner(DepthRefinerConfig(token_dim=8, patch_size=4, hidden_dim=16, **kw))


def _inputs(seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    depth = 1.0 + torch.rand(2, 1, 12, 20, generator=gen)
    landed = torch.where(torch.rand(2, 1, 12, 20, generator=gen) > 0.5, depth * 1.1, torch.zeros_like(depth))
    conf = 1.0 + torch.rand(2, 1, 12, 20, generator=gen)
    return depth, error_pixel_inputs(depth, conf, landed)


def _perturbed(refiner: DepthRefiner) -> DepthRefiner:
    with torch.no_grad():
        for p in refiner.conv_out.parameters():
            p.normal_(std=0.1, generator=torch.Generator().manual_seed(1))
    return refiner


def test_refiner_starts_as_the_identity_and_reaches_as_far_as_its_dilations() -> None:
    torch.manual_seed(0)
    refiner = _refiner()  # no token inputs, dilations (2, 4, 1)
    depth, pixels = _inputs()
    delta = refiner([], pixels, depth, grid=(3, 5))
    assert delta.shape == (2, 1, 12, 20)
    assert bool((delta == 0).all())  # the zeroed last layer: the depth unchanged
    _perturbed(refiner)
    base = refiner([], pixels, depth, grid=(3, 5))
    moved = pixels.clone()
    moved[..., 0, 6, 10] += 1.0  # one pixel's landed mask
    changed = (refiner([], moved, depth, grid=(3, 5)) - base).abs().amax(dim=(0, 1)) > 1e-7  # [H, W]
    rows, cols = torch.nonzero(changed, as_tuple=True)
    reach = 1 + 2 + 4 + 1 + 1  # conv_in, the dilated three, conv_out
    assert int(rows.max() - 6) <= reach and int(10 - cols.min()) <= reach
    assert int(cols.max() - 10) >= 4  # past a 3x3 neighbourhood: the dilations count
    assert bool(changed[6, 10])


@torch.no_grad()
def test_refiner_does_not_depend_on_the_depths_units_and_reads_its_tokens() -> None:
    torch.manual_seed(0)
    refiner = _perturbed(_refiner(num_token_inputs=2))
    depth, pixels = _inputs()
    tokens = [torch.randn(2, 1, 15, 8), torch.randn(2, 1, 15, 8)]
    delta = refiner(tokens, pixels, depth, grid=(3, 5))
    # metres or millimetres: the log depth less its mean and the pixel maps' ratios are the same
    torch.testing.assert_close(refiner(tokens, pixels, 1000.0 * depth, grid=(3, 5)), delta, atol=1e-4, rtol=0)
    other = [tokens[0], torch.randn(2, 1, 15, 8)]
    assert not torch.allclose(refiner(other, pixels, depth, grid=(3, 5)), delta)
    assert float(delta.abs().max()) <= MAX_DELTA
    with pytest.raises(ValueError, match="token inputs"):
        refiner(tokens[:1], pixels, depth, grid=(3, 5))


def test_refiner_config_refuses_bad_values() -> None:
    with pytest.raises(ValueError, match="num_token_inputs"):
        DepthRefinerConfig(token_dim=8, num_token_inputs=3)
    with pytest.raises(ValueError, match="dilations"):
        DepthRefinerConfig(token_dim=8, dilations=(2, 0))
    with pytest.raises(ValueError, match="conv_channels"):
        DepthRefinerConfig(token_dim=8, conv_channels=0)
    assert DepthRefinerConfig(token_dim=8, dilations=[1, 2]).dilations == (1, 2)  # from JSON lists
    for bound in (0, -0.1, MAX_DELTA + 0.5, True, "0.1"):
        with pytest.raises(ValueError, match="max_delta"):
            DepthRefinerConfig(token_dim=8, max_delta=bound)
    for gap in (0, -1.0, False):
        with pytest.raises(ValueError, match="max_view_gap"):
            DepthRefinerConfig(token_dim=8, max_view_gap=gap)
    with pytest.raises(ValueError, match="coarse_dilations"):
        DepthRefinerConfig(token_dim=8, coarse_dilations=(1, 17))
    with pytest.raises(ValueError, match="fill_inputs"):
        DepthRefinerConfig(token_dim=8, fill_inputs=1)


@torch.no_grad()
def test_refiner_bounds_its_correction_by_max_delta() -> None:
    depth, pixels = _inputs()
    free, bounded = _refiner(), _refiner(max_delta=0.05)
    bounded.load_state_dict(free.state_dict())  # the same weights, another bound
    for refiner in (free, bounded):
        with torch.no_grad():
            for p in refiner.conv_out.parameters():
                p.normal_(std=2.0, generator=torch.Generator().manual_seed(1))
    wide = free([], pixels, depth, grid=(3, 5))
    narrow = bounded([], pixels, depth, grid=(3, 5))
    assert float(wide.abs().max()) > 0.05  # the unbounded correction goes further
    torch.testing.assert_close(narrow, wide.clamp(-0.05, 0.05))


def test_refine_loss_ignores_each_views_level_and_scores_the_rest() -> None:
    gen = torch.Generator().manual_seed(0)
    residual = 0.1 * torch.randn(3, 8, 8, generator=gen)
    valid = torch.rand(3, 8, 8, generator=gen) > 0.3
    zero = torch.zeros_like(residual)
    base = refine_loss(zero, residual, valid)
    assert float(base) > 0.01
    offsets = torch.tensor([0.5, -1.0, 2.0])[:, None, None]  # one constant per view: what alignment removes
    torch.testing.assert_close(refine_loss(offsets.expand_as(residual), residual, valid), base)
    assert float(refine_loss(-residual, residual, valid)) < 1e-7  # the exact correction
    # pixels off the valid mask do not count
    noisy = torch.where(valid, zero, torch.full_like(zero, 5.0))
    torch.testing.assert_close(refine_loss(noisy, residual, valid), base)


@torch.no_grad()
def test_refiner_with_a_view_gap_corrects_only_the_views_whose_sources_agree() -> None:
    torch.manual_seed(0)
    depth, _ = _inputs()
    landed = torch.stack([depth[0] * 1.02, depth[1] * 2.0])  # view 0 agrees with its sources, view 1 not
    pixels = error_pixel_inputs(depth, 1.0 + depth, landed)
    free = _perturbed(_refiner())
    gated = _refiner(max_view_gap=0.1)
    gated.load_state_dict(free.state_dict())
    wide, narrow = free([], pixels, depth, grid=(3, 5)), gated([], pixels, depth, grid=(3, 5))
    torch.testing.assert_close(narrow[0], wide[0])
    assert bool((narrow[1] == 0).all()) and float(wide[1].abs().max()) > 0
    assert gated.corrects(pixels)[:, 0].tolist() == [True, False] and bool(free.corrects(pixels).all())
    none_landed = error_pixel_inputs(depth, 1.0 + depth, torch.zeros_like(depth))
    assert bool((gated([], none_landed, depth, grid=(3, 5)) == 0).all())


@torch.no_grad()
def test_refiner_with_fill_inputs_and_a_coarse_branch_reaches_the_whole_view() -> None:
    torch.manual_seed(0)
    depth = 1.0 + torch.rand(1, 1, 24, 40, generator=torch.Generator().manual_seed(0))
    landed = torch.zeros_like(depth)
    landed[..., :, :4] = depth[..., :, :4] * 1.1  # only a strip on the left landed
    pixels = error_pixel_inputs(depth, torch.ones_like(depth), landed)
    for kw in ({"fill_inputs": True}, {"coarse_dilations": (1, 2)}):
        refiner = _refiner(**kw)
        assert bool((refiner([], pixels, depth, grid=(6, 10)) == 0).all())  # still starts as the identity
        _perturbed(refiner)
        with torch.no_grad():  # a non-zero coarse branch, as training would make it
            for conv in refiner.coarse_convs:
                conv.weight.normal_(std=0.3, generator=torch.Generator().manual_seed(2))
        base = refiner([], pixels, depth, grid=(6, 10))
        moved = pixels.clone()
        moved[..., 2, :, :4] *= -1.0  # the landed strip's gap flips sign
        changed = (refiner([], moved, depth, grid=(6, 10)) - base).abs()[0, 0] > 1e-7  # [H, W]
        # past the fine convolutions' 9 pixels of reach: the fill maps or the coarse branch
        assert bool(changed[:, 20:].any()), kw
    # the shipped state dict (no coarse branch) still loads strictly
    plain = _refiner()
    assert set(_refiner(fill_inputs=True).state_dict()) == set(plain.state_dict())
