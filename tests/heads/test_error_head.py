"""The error head: its layout, its start, and the loss it is fitted by."""

from __future__ import annotations

import pytest
import torch

from z3d.heads.error import ErrorHead, ErrorHeadConfig, laplace_nll
from z3d.heads.pixel_maps import error_pixel_inputs


def _head(**kw) -> ErrorHead:
    return ErrorHead(ErrorHeadConfig(token_dim=8, patch_size=4, hidden_dim=16, **kw))


def test_error_head_starts_at_a_constant_scale_and_keeps_each_token_in_its_patch() -> None:
    torch.manual_seed(0)
    head = _head()
    grid = (3, 5)  # h, w -> 12 x 20 pixels
    tokens = [torch.randn(2, 1, 15, 8), torch.randn(2, 1, 15, 8)]
    pixels = torch.randn(2, 1, 3, 12, 20)
    out = head(tokens, pixels, grid=grid)
    assert out.shape == (2, 1, 12, 20)
    torch.testing.assert_close(out, torch.full_like(out, -2.0))  # the zeroed last conv: b = e^-2
    with torch.no_grad():
        for p in head.conv2.parameters():
            p.normal_()
    base = head(tokens, pixels, grid=grid)
    moved = [t.clone() for t in tokens]
    moved[0][:, :, 7] += 3.0  # the token at row 1, column 2 of the grid: pixels 4..7 x 8..11
    changed = (head(moved, pixels, grid=grid) - base).abs().amax(dim=(0, 1)) > 1e-6  # [H, W]
    rows, cols = torch.nonzero(changed, as_tuple=True)
    # two 3x3 convolutions reach 2 pixels past the patch, no farther
    assert rows.min() >= 4 - 2 and rows.max() <= 7 + 2 and cols.min() >= 8 - 2 and cols.max() <= 11 + 2
    assert changed[4:8, 8:12].all()
    with pytest.raises(ValueError, match="token inputs"):
        head(tokens[:1], pixels, grid=grid)
    with pytest.raises(ValueError, match="num_token_inputs"):
        ErrorHeadConfig(token_dim=8, num_token_inputs=0)


def test_laplace_nll_is_least_at_the_mean_absolute_residual() -> None:
    residual = torch.randn(1, 8, 8, generator=torch.Generator().manual_seed(1)) * 0.3
    valid = torch.ones(1, 8, 8, dtype=torch.bool)
    valid[0, 0, 0] = False
    residual[0, 0, 0] = 100.0  # off the valid pixels: ignored
    best = residual[valid].abs().mean().log()
    nll = [
        float(laplace_nll(torch.full_like(residual, float(best + d)), residual, valid))
        for d in (-0.1, 0, 0.1)
    ]
    assert nll[1] < nll[0] and nll[1] < nll[2]


def test_free_level_nll_scores_only_the_pattern_within_each_view() -> None:
    gen = torch.Generator().manual_seed(2)
    residual = torch.randn(3, 6, 6, generator=gen)
    valid = torch.rand(3, 6, 6, generator=gen) > 0.2
    log_b = torch.randn(3, 6, 6, generator=gen)
    shifted = log_b + torch.tensor([1.0, -2.0, 0.5])[:, None, None]  # another level per view
    free = laplace_nll(log_b, residual, valid, free_level=True)
    torch.testing.assert_close(laplace_nll(shifted, residual, valid, free_level=True), free)
    assert float(free) <= float(laplace_nll(log_b, residual, valid))  # the best level is no worse
    # a different pattern scores differently
    assert not torch.isclose(laplace_nll(log_b.flip(-1), residual, valid, free_level=True), free)


def test_bilinear_token_maps_have_no_patch_borders() -> None:
    torch.manual_seed(0)
    head = _head(token_upsample="bilinear", num_token_inputs=1)
    with torch.no_grad():
        for p in head.conv2.parameters():
            p.normal_()
    grid, pixels = (3, 5), torch.zeros(1, 1, 3, 12, 20)
    tokens = [torch.randn(1, 1, 15, 8)]
    out = head(tokens, pixels, grid=grid)
    assert out.shape == (1, 1, 12, 20)
    moved = [tokens[0].clone()]
    moved[0][:, :, 7] += 3.0 * torch.randn(
        8
    )  # row 1, column 2 (not a constant: the LayerNorm would remove it)
    changed = (head(moved, pixels, grid=grid) - out).abs()[0, 0] > 1e-6  # [H, W]
    assert changed[4:8, 8:12].all() and changed[:, 4:8].any() and changed[:, 12:16].any()
    with pytest.raises(ValueError, match="token_upsample"):
        ErrorHeadConfig(token_dim=8, token_upsample="nearest")


@torch.no_grad()
def test_error_head_with_fill_inputs_tells_how_far_a_pixel_is_from_the_landed_points() -> None:
    torch.manual_seed(0)
    plain, filled = _head(), _head(fill_inputs=True)
    for head in (plain, filled):
        for p in head.conv2.parameters():
            p.normal_(generator=torch.Generator().manual_seed(3))
    tokens = [torch.zeros(1, 1, 15, 8), torch.zeros(1, 1, 15, 8)]
    depth = torch.ones(1, 1, 12, 20)
    near, far = torch.zeros_like(depth), torch.zeros_like(depth)
    near[..., 6, 1] = far[..., 6, 19] = 1.0  # one landed point, at the left or the right end
    pixels = [error_pixel_inputs(depth, torch.ones_like(depth), landed) for landed in (near, far)]

    def column_4(head: ErrorHead, index: int) -> torch.Tensor:  # 3 pixels from the left point
        return head(tokens, pixels[index], grid=(3, 5))[..., 4]

    # two 3x3 convolutions see 2 pixels around: there the plain head cannot tell a point 3
    # pixels away from one 15 away, the filled one reads the distance
    torch.testing.assert_close(column_4(plain, 0), column_4(plain, 1))
    assert float((column_4(filled, 0) - column_4(filled, 1)).abs().max()) > 1e-4
    assert set(filled.state_dict()) == set(plain.state_dict())  # one wider first convolution
    assert filled.conv1.in_channels == plain.conv1.in_channels + 2
    with pytest.raises(ValueError, match="fill_inputs"):
        ErrorHeadConfig(token_dim=8, fill_inputs=1)
