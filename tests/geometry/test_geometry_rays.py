"""Per-token camera geometry: Plücker rays of patch centres and the reprojected-depth prior."""

from __future__ import annotations

import math

import pytest
import torch

from z3d.geometry.rays import (
    fill_nearest_values,
    patch_centers,
    patch_plucker_rays,
    prior_dim,
    render_source_views,
    reprojected_depth,
    reprojection_prior,
    zbuffer_splat,
    zbuffer_splat_values,
)


def _K(f: float, H: int, W: int) -> torch.Tensor:
    return torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _pose(yaw: float, t: tuple[float, float, float]) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float64)
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


def test_patch_centers_are_pixel_centres_of_each_patch():
    uv = patch_centers((2, 3), 4)
    assert uv.shape == (6, 2)
    assert uv[0].tolist() == [1.5, 1.5]  # pixels 0..3 -> centre 1.5
    assert uv[5].tolist() == [9.5, 5.5]  # row 1, col 2


def test_rays_of_the_reference_camera_have_zero_moment_and_follow_K():
    K = _K(50.0, 28, 28)[None, None]
    ref = _pose(0.3, (1.0, -2.0, 0.5))
    rays = patch_plucker_rays(ref[None, None], K, ref[None], grid=(2, 2), patch_size=14,
                              translation_scale=torch.ones(1))  # fmt: skip
    d, m = rays[0, 0, :, :3], rays[0, 0, :, 3:]
    assert torch.allclose(d.norm(dim=-1), torch.ones(4), atol=1e-6)
    assert torch.allclose(m, torch.zeros_like(m), atol=1e-6)
    # Patch (0, 0) is centred at u = v = 6.5, i.e. 7 px left of and above the principal point.
    expected = torch.tensor([-7.0 / 50, -7.0 / 50, 1.0])
    assert torch.allclose(d[0], expected / expected.norm(), atol=1e-6)


def test_rays_carry_intrinsics_and_are_world_frame_invariant():
    ref, tgt = _pose(0.1, (0.0, 0.0, 0.0)), _pose(-0.4, (0.5, 0.1, -0.3))
    scale = torch.tensor([2.0])
    args = dict(grid=(2, 2), patch_size=14, translation_scale=scale)
    wide = patch_plucker_rays(tgt[None, None], _K(20.0, 28, 28)[None, None], ref[None], **args)
    narrow = patch_plucker_rays(tgt[None, None], _K(80.0, 28, 28)[None, None], ref[None], **args)
    assert (wide - narrow).abs().max() > 0.05  # the field of view changes the rays
    # Moving the whole world (a rigid change of frame) changes nothing.
    world = _pose(1.1, (3.0, -1.0, 2.0))
    moved = patch_plucker_rays(
        (tgt @ world)[None, None], _K(20.0, 28, 28)[None, None], (ref @ world)[None], **args
    )
    assert torch.allclose(wide, moved, atol=1e-5)
    # The moment scales with the translation scale, the direction does not.
    half = patch_plucker_rays(tgt[None, None], _K(20.0, 28, 28)[None, None], ref[None],
                              grid=(2, 2), patch_size=14, translation_scale=scale / 2)  # fmt: skip
    assert torch.allclose(half[..., :3], wide[..., :3], atol=1e-6)
    assert torch.allclose(half[..., 3:] * 2, wide[..., 3:], atol=1e-5)


def test_zbuffer_keeps_the_nearest_point():
    uv = torch.tensor([[1.2, 0.9], [0.8, 1.1], [5.0, 5.0], [-1.0, 0.0]], dtype=torch.float64)
    z = torch.tensor([3.0, 2.0, 1.0, 1.0], dtype=torch.float64)
    out = zbuffer_splat(uv, z, 3, 3)
    assert out[1, 1] == 2.0  # two points land on (1, 1): the nearer wins
    assert int((out > 0).sum()) == 1  # the others fall outside the image


def test_zbuffer_carries_the_values_of_the_nearest_point():
    uv = torch.tensor([[1.2, 0.9], [0.8, 1.1], [0.0, 2.0]], dtype=torch.float64)
    z = torch.tensor([3.0, 2.0, 4.0], dtype=torch.float64)
    values = torch.tensor([[10.0, 20.0, 30.0], [-1.0, -2.0, -3.0]], dtype=torch.float64)  # [K=2, N=3]
    depth, out = zbuffer_splat_values(uv, z, values, 3, 3)
    assert torch.equal(depth, zbuffer_splat(uv, z, 3, 3))
    assert out[:, 1, 1].tolist() == [20.0, -2.0]  # the nearer of the two points on (1, 1)
    assert out[:, 2, 0].tolist() == [30.0, -3.0]
    assert int((out[0] != 0).sum()) == 2  # nothing elsewhere


def test_nearest_fill_takes_the_nearest_observed_pixel():
    values = torch.arange(2 * 3 * 4, dtype=torch.float64).reshape(2, 3, 4)
    observed = torch.zeros(3, 4, dtype=torch.bool)
    observed[0, 0] = observed[2, 3] = True
    out = fill_nearest_values(values, observed)
    assert torch.equal(out[:, 0, 1], values[:, 0, 0]) and torch.equal(out[:, 2, 2], values[:, 2, 3])
    assert torch.equal(out[:, observed], values[:, observed])  # observed pixels are kept
    assert torch.equal(
        fill_nearest_values(values, torch.zeros(3, 4, dtype=torch.bool)), torch.zeros_like(values)
    )


def test_rendering_a_view_into_itself_returns_its_image():
    H = W = 14
    gen = torch.Generator().manual_seed(0)
    depth = 1.0 + torch.rand(1, 1, H, W, dtype=torch.float64, generator=gen)
    image = torch.rand(1, 1, 3, H, W, generator=gen)
    K, T = _K(12.0, H, W)[None, None], _pose(0.2, (0.3, 0.0, -1.0))[None, None]
    rendered, out = render_source_views(image, depth, K, T, K, T, translation_scale=torch.ones(1))
    assert rendered.shape == (1, 1, 3, H, W) and rendered.dtype == image.dtype
    torch.testing.assert_close(rendered, image)
    assert torch.allclose(out.double(), depth, atol=1e-5)


def test_rendering_moves_pixels_with_their_depth_and_fills_every_hole():
    """A plane at z = 2 seen by a source; a target slid sideways sees the source's columns shifted."""
    H = W = 28
    f = 28.0
    K = _K(f, H, W)[None, None]
    depth = torch.full((1, 1, H, W), 2.0, dtype=torch.float64)
    image = torch.linspace(0, 1, W).expand(1, 1, 3, H, W).clone()  # colour = column
    src = torch.eye(4, dtype=torch.float64)[None, None]
    tgt = _pose(0.0, (-4.0 / f * 2.0, 0.0, 0.0))[None, None]  # camera 4 px of disparity to the right
    rendered, out = render_source_views(image, depth, K, src, K, tgt, translation_scale=torch.ones(1))
    # Target column j shows source column j + 4; the last 4 columns saw nothing and are filled.
    torch.testing.assert_close(rendered[0, 0, :, :, : W - 4], image[0, 0, :, :, 4:])
    assert bool((out[0, 0, :, W - 4 :] == 0).all()) and bool((out[0, 0, :, : W - 4] > 0).all())
    torch.testing.assert_close(rendered[0, 0, :, :, W - 4 :], image[0, 0, :, :, W - 1 :].expand(3, H, 4))


def test_reprojecting_a_view_into_itself_returns_its_depth():
    H = W = 14
    depth = 1.0 + torch.rand(1, 1, H, W, dtype=torch.float64)
    K, T = _K(12.0, H, W)[None, None], _pose(0.2, (0.3, 0.0, -1.0))[None, None]
    out = reprojected_depth(depth, K, T, K, T, translation_scale=torch.ones(1))
    assert torch.allclose(out.double(), depth, atol=1e-5)


def test_reprojection_of_a_plane_matches_its_analytic_depth():
    """A fronto-parallel plane at z = 2 seen by a source, reprojected into a target moved back by 1."""
    H = W = 28
    K = _K(30.0, H, W)
    depth = torch.full((1, 1, H, W), 2.0, dtype=torch.float64)
    src = torch.eye(4, dtype=torch.float64)
    tgt = _pose(0.0, (0.0, 0.0, 1.0))  # target camera 1 unit behind the source: plane at z = 3
    out = reprojected_depth(depth, K[None, None], src[None, None], K[None, None], tgt[None, None],
                            translation_scale=torch.ones(1))  # fmt: skip
    seen = out > 0
    assert seen.float().mean() > 0.3  # the plane covers the target's centre
    assert torch.allclose(out[seen].double(), torch.full_like(out[seen].double(), 3.0), atol=1e-5)
    # Translations scaled by 1/2 with the depth halved: the same geometry in other units.
    half = reprojected_depth(depth / 2, K[None, None], src[None, None], K[None, None], tgt[None, None],
                             translation_scale=torch.full((1,), 0.5))  # fmt: skip
    assert torch.allclose(half[seen].double(), torch.full_like(half[seen].double(), 1.5), atol=1e-5)


def test_prior_pools_log_depth_and_coverage_per_cell():
    depth = torch.zeros(1, 1, 8, 8)  # a 2 x 2 grid of 4-pixel patches, 2 x 2 cells of 2 x 2 pixels
    depth[0, 0, :2, :2] = 2.0  # cell (0, 0) of patch (0, 0): fully observed
    depth[0, 0, 0, 2] = 4.0  # cell (0, 1) of patch (0, 0): one pixel of four
    depth[0, 0, 7, 7] = 1.0  # cell (1, 1) of patch (1, 1)
    prior = reprojection_prior(depth, grid=(2, 2), patch_size=4, cells=2)
    assert prior.shape == (1, 1, 4, prior_dim(2))
    log_depth, coverage = prior[0, 0, 0, :4], prior[0, 0, 0, 4:]
    assert log_depth[0] == pytest.approx(math.log(2.0)) and coverage[0] == 1.0
    assert log_depth[1] == pytest.approx(math.log(4.0)) and coverage[1] == 0.25
    assert log_depth[2:].abs().sum() == 0 and coverage[2:].sum() == 0
    assert prior[0, 0, 1].abs().sum() == 0 and prior[0, 0, 2].abs().sum() == 0  # nothing observed
    assert prior[0, 0, 3, 7] == 0.25  # patch (1, 1), cell (1, 1): coverage of its one pixel
    with pytest.raises(ValueError, match="divisible"):
        reprojection_prior(depth, grid=(2, 2), patch_size=4, cells=3)
