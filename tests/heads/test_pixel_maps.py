"""The pixel heads' maps of the landed source depth: mask, confidence, gap; the nearest landed
pixel's gap and distance; each view's mean gap."""

from __future__ import annotations

import torch

from z3d.heads.pixel_maps import error_pixel_inputs, fill_inputs, view_gap


def test_error_pixel_inputs_mark_landed_pixels_and_their_gap() -> None:
    depth = torch.tensor([[2.0, 2.0, 2.0]])
    landed = torch.tensor([[0.0, 1.0, 20.0]])  # none; half; far beyond the clamp
    conf = torch.tensor([[1.0, 2.0, 4.0]])
    maps = error_pixel_inputs(depth[None], conf[None], landed)  # broadcast [1, 1, 3] -> [1, 3, 1, 3]
    assert maps.shape == (1, 3, 1, 3)
    torch.testing.assert_close(maps[0, 0, 0], torch.tensor([0.0, 1.0, 1.0]))
    torch.testing.assert_close(maps[0, 1, 0], conf[0].log())
    torch.testing.assert_close(
        maps[0, 2, 0], torch.tensor([0.0, 2.0, 0.1]).log().clamp(-1, 1) * torch.tensor([0, 1, 1])
    )


def test_view_gap_is_the_mean_landed_gap_and_inf_where_nothing_landed() -> None:
    depth = torch.ones(3, 1, 4, 4)
    landed = torch.zeros(3, 1, 4, 4)
    landed[0, 0, :2] = 1.0 / 1.1  # half the view landed, log gap log 1.1 there
    landed[1] = torch.exp(torch.tensor(3.0))  # all landed, the gap clamped to 1
    pixels = error_pixel_inputs(depth, torch.ones_like(depth), landed)
    gap = view_gap(pixels)  # [3, 1]
    torch.testing.assert_close(gap[:2, 0], torch.tensor([torch.tensor(1.1).log().item(), 1.0]))
    assert gap[2, 0] == float("inf")


def test_fill_inputs_read_the_nearest_landed_pixels_gap_and_distance() -> None:
    depth = torch.ones(2, 1, 6, 9)
    landed = torch.zeros(2, 1, 6, 9)
    landed[0, 0, 2, 1] = 1.0 / 1.2  # two landed pixels: gap log 1.2 on the left, -log 1.5 on the right
    landed[0, 0, 2, 7] = 1.5
    pixels = error_pixel_inputs(depth, torch.ones_like(depth), landed)
    fill = fill_inputs(pixels)  # [2, 1, 2, 6, 9]
    assert fill.shape == (2, 1, 2, 6, 9)
    gap, distance = fill[0, 0, 0], fill[0, 0, 1] * torch.tensor(9.0).log1p()  # log1p(max(H, W))
    torch.testing.assert_close(gap[:, :4], torch.full((6, 4), torch.tensor(1.2).log().item()))
    torch.testing.assert_close(gap[:, 5:], torch.full((6, 4), -torch.tensor(1.5).log().item()))
    assert float(distance[2, 1]) == 0.0 and float(distance[2, 7]) == 0.0
    corner = torch.tensor(float((9 + 9) ** 0.5)).log1p()  # 3 down and 3 across from either
    torch.testing.assert_close(distance[5, 4], corner)
    assert bool((fill[1, 0, 0] == 0).all()) and bool((fill[1, 0, 1] == 1).all())  # nothing landed
