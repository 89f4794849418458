"""Per-token camera geometry: Plücker rays of patch centres and a reprojected-depth prior.

Both are expressed in **source 0's camera frame** with translations divided by the pose scale
(source 0's median depth, DECISIONS §5), exactly as the 12-d relative pose is, so they are
invariant to the world frame and to the scene's units.

* :func:`patch_plucker_rays`: the ray through the centre of every patch of a view, as
  Plücker coordinates ``(d, o × d)`` (unit direction ``d``, origin ``o`` = the camera centre).
  Unlike the 12-d pose it carries the intrinsics: a wider field of view spreads the
  directions.
* :func:`reprojection_prior`: the sources' depth z-buffered into every target camera (nearest
  source point wins, as the reprojection baseline), then pooled per patch on a ``cells x cells``
  sub-grid: the log of the mean observed depth of each cell and the fraction of its pixels
  that some source point reached (its coverage). Unobserved cells read 0 / 0.
* :func:`render_source_views`: the same z-buffer carrying the sources' colours, holes filled
  by the nearest observed pixel: a geometric rendering of every target view, which the 3DFM
  can encode as if it were a photograph (``"rays_render"``).
* :func:`warp_source_indices`: the same reprojection in token space: for every target patch,
  the source patch that sees its surface, so a source's own token can be handed to it.

Conventions: OpenCV cameras, ``K`` in pixels, pixel (row i, col j) centred at ``(u, v) = (j, i)``.
"""

from __future__ import annotations

import torch

from z3d.geometry.cameras import relative_pose
from z3d.geometry.projection import project_points, reproject_depth
from z3d.utils.shapes import check_shapes

PLUCKER_DIM = 6


def patch_centers(
    grid: tuple[int, int], patch_size: int, *, device=None, dtype=torch.float64
) -> torch.Tensor:
    """Pixel coordinates ``(u, v)`` of every patch centre, row-major over the patch grid.

    Shapes:
        -> ``[h*w, 2]``.
    """
    h, w = grid
    offset = (patch_size - 1) / 2.0  # pixel j is centred at u = j
    rows = torch.arange(h, device=device, dtype=dtype) * patch_size + offset
    cols = torch.arange(w, device=device, dtype=dtype) * patch_size + offset
    v, u = torch.meshgrid(rows, cols, indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1)  # [h*w, 2]


def patch_plucker_rays(
    cam_from_world: torch.Tensor,
    K: torch.Tensor,
    cam_from_world_ref: torch.Tensor,
    *,
    grid: tuple[int, int],
    patch_size: int,
    translation_scale: torch.Tensor,
) -> torch.Tensor:
    """Plücker coordinates ``(d, o × d)`` of every patch-centre ray, in the reference camera's frame.

    Args:
        cam_from_world: the views' poses (OpenCV).
        K: the views' intrinsics in pixels (of the image the patch grid tiles).
        cam_from_world_ref: the reference camera (source 0) of each sample.
        grid: the patch grid ``(h, w)``.
        patch_size: pixels per patch side.
        translation_scale: multiplies translations (``1 / median depth of source 0``) per sample.

    Returns:
        float32 rays; the first three channels are the unit direction, the last three the moment.

    Shapes:
        cam_from_world [B, S, 4, 4], K [B, S, 3, 3], cam_from_world_ref [B, 4, 4],
        translation_scale [B] -> [B, S, h*w, 6].
    """
    check_shapes(
        cam_from_world=(cam_from_world, "B S 4 4"), K=(K, "B S 3 3"),
        cam_from_world_ref=(cam_from_world_ref, "B 4 4"), translation_scale=(translation_scale, "B"),
    )  # fmt: skip
    T = cam_from_world.double()
    ref_from_cam = relative_pose(cam_from_world_ref.double()[:, None], T)  # [B, S, 4, 4]: ref <- cam
    uv = patch_centers(grid, patch_size, device=T.device)  # [P, 2]
    Kd = K.double()
    x = (uv[None, None, :, 0] - Kd[..., 0:1, 2]) / Kd[..., 0:1, 0]  # [B, S, P]
    y = (uv[None, None, :, 1] - Kd[..., 1:2, 2]) / Kd[..., 1:2, 1]
    dirs_cam = torch.stack([x, y, torch.ones_like(x)], dim=-1)  # [B, S, P, 3]
    d = dirs_cam @ ref_from_cam[..., :3, :3].transpose(-1, -2)  # [B, S, P, 3]
    d = d / d.norm(dim=-1, keepdim=True)
    o = ref_from_cam[..., :3, 3] * translation_scale.double()[:, None, None]  # [B, S, 3]
    m = torch.cross(o[:, :, None].expand_as(d), d, dim=-1)  # [B, S, P, 3]
    return torch.cat([d, m], dim=-1).float()  # [B, S, P, 6]


def prior_dim(cells: int) -> int:
    """Channels per token of :func:`reprojection_prior`: log-depth and coverage per cell."""
    return 2 * cells * cells


def zbuffer_splat(uv: torch.Tensor, z: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Nearest-depth splat of points ``(uv, z)`` to the nearest target pixel; 0 where none lands.

    Shapes:
        uv [N, 2] (pixel coordinates, centres at integers), z [N] -> [H, W].
    """
    return zbuffer_splat_values(uv, z, None, H, W)[0]


def zbuffer_splat_values(
    uv: torch.Tensor, z: torch.Tensor, values: torch.Tensor | None, H: int, W: int
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """:func:`zbuffer_splat`, carrying each winning point's ``values`` (e.g. its colour) along.

    Where several points land on one pixel the nearest wins (ties: any one of them); pixels
    no point reaches read depth 0 and values 0.

    Shapes:
        uv [N, 2], z [N], values [K, N] -> depth [H, W], values [K, H, W] (None without values).
    """
    col, row = torch.round(uv[:, 0]), torch.round(uv[:, 1])
    keep = (z > 0) & torch.isfinite(z) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    flat = (row[keep] * W + col[keep]).long()
    out = torch.full((H * W,), float("inf"), dtype=z.dtype, device=z.device)
    out = out.scatter_reduce(0, flat, z[keep], reduce="amin")
    depth = torch.where(torch.isfinite(out), out, torch.zeros_like(out)).reshape(H, W)
    if values is None:
        return depth, None
    wins = z[keep] <= out[flat]  # the nearest point of its pixel
    splat = torch.zeros(values.shape[0], H * W, dtype=values.dtype, device=values.device)
    splat[:, flat[wins]] = values[:, keep][:, wins]
    return depth, splat.reshape(-1, H, W)


def fill_nearest_values(values: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """Give every unobserved pixel the values of its nearest observed pixel (Euclidean; ties fixed).

    An image without any observed pixel is returned as zeros.

    Shapes:
        values [K, H, W], observed [H, W] bool -> [K, H, W].
    """
    if not bool(observed.any()):
        return torch.zeros_like(values)
    if bool(observed.all()):
        return values.clone()
    from scipy.ndimage import distance_transform_edt

    _, (rows, cols) = distance_transform_edt((~observed).cpu().numpy(), return_indices=True)  # [H, W] each
    rows_t = torch.from_numpy(rows.astype("int64")).to(values.device)
    cols_t = torch.from_numpy(cols.astype("int64")).to(values.device)
    return values[:, rows_t, cols_t]


def _in_reference_frame(cam_from_world: torch.Tensor, ref: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``cam_from_ref`` with translations times ``scale`` (the normalised frame of source 0).

    Shapes:
        cam_from_world [B, S, 4, 4], ref [B, 1, 4, 4], scale [B] -> [B, S, 4, 4] float64.
    """
    out = relative_pose(cam_from_world.double(), ref.double())  # cam <- ref
    out[..., :3, 3] *= scale.double()[:, None, None]
    return out


def reprojected_depth(
    source_depth: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    *,
    translation_scale: torch.Tensor,
) -> torch.Tensor:
    """Normalised source depth z-buffered into every target view.

    ``source_depth`` must already be in the normalised units, those of the poses' translations
    multiplied by ``translation_scale`` (source 0's median depth ≈ 1).

    Shapes:
        source_depth [B, S_src, H, W], K_src [B, S_src, 3, 3], cam_from_world_src [B, S_src, 4, 4],
        K_tgt [B, S_tgt, 3, 3], cam_from_world_tgt [B, S_tgt, 4, 4], translation_scale [B]
        -> [B, S_tgt, H, W] (0 where no source point landed).
    """
    return _splat_sources(
        source_depth,
        None,
        K_src,
        cam_from_world_src,
        K_tgt,
        cam_from_world_tgt,
        translation_scale=translation_scale,
    )[0]


def render_source_views(
    source_images: torch.Tensor,
    source_depth: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    *,
    translation_scale: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The sources' pixels forward-warped into every target camera: a geometric rendering.

    Each source pixel is moved to the target pixel its depth puts it at, the nearest point
    winning (the z-buffer of :func:`reprojected_depth`, so the observed pixels are the same);
    every pixel no source point reaches (disocclusions, outside every frustum, cracks) takes
    the colour of its nearest observed pixel, so the image has no holes.

    Returns:
        ``(images, depth)``: the rendered target images and the reprojected depth
        (:func:`reprojected_depth`'s, 0 where no source point landed).

    Shapes:
        source_images [B, S_src, 3, H, W], source_depth [B, S_src, H, W] (normalised units),
        K_src [B, S_src, 3, 3], cam_from_world_src [B, S_src, 4, 4], K_tgt [B, S_tgt, 3, 3],
        cam_from_world_tgt [B, S_tgt, 4, 4], translation_scale [B]
        -> [B, S_tgt, 3, H, W] (source_images' dtype), [B, S_tgt, H, W].
    """
    check_shapes(source_images=(source_images, "B S 3 H W"), source_depth=(source_depth, "B S H W"))
    depth, images = _splat_sources(
        source_depth, source_images, K_src, cam_from_world_src, K_tgt, cam_from_world_tgt,
        translation_scale=translation_scale,
    )  # fmt: skip
    filled = torch.stack(
        [fill_nearest_values(im, d > 0) for im, d in zip(images.flatten(0, 1), depth.flatten(0, 1))]
    ).reshape(images.shape)  # [B, S_tgt, 3, H, W]
    return filled.to(source_images.dtype), depth


def _splat_sources(
    source_depth: torch.Tensor,
    source_images: torch.Tensor | None,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    *,
    translation_scale: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Z-buffer every source pixel into every target (depth, and the images when given).

    Shapes:
        source_depth [B, S_src, H, W], source_images [B, S_src, 3, H, W] -> [B, S_tgt, H, W]
        float32, [B, S_tgt, 3, H, W] float64 (unfilled: 0 where nothing landed) or None.
    """
    B, S_src, H, W = source_depth.shape
    S_tgt = cam_from_world_tgt.shape[1]
    ref = cam_from_world_src[:, :1]
    src_in_ref = _in_reference_frame(cam_from_world_src, ref, translation_scale)  # src <- ref
    tgt_in_ref = _in_reference_frame(cam_from_world_tgt, ref, translation_scale)  # tgt <- ref
    depth = source_depth.double()  # [B, S_src, H, W]
    out = torch.zeros(B, S_tgt, H, W, dtype=torch.float64, device=source_depth.device)
    images = None
    if source_images is not None:
        images = torch.zeros(B, S_tgt, 3, H, W, dtype=torch.float64, device=source_depth.device)
        colours = source_images.double().permute(0, 2, 1, 3, 4).reshape(B, 3, -1)  # [B, 3, S_src*H*W]
    for b in range(B):
        for t in range(S_tgt):
            uv, z = reproject_depth(
                depth[b], K_src[b].double(), src_in_ref[b],
                K_tgt[b, t].double().expand(S_src, 3, 3), tgt_in_ref[b, t].expand(S_src, 4, 4),
            )  # fmt: skip  # [S_src, H, W, 2], [S_src, H, W]
            valid = (depth[b] > 0) & torch.isfinite(depth[b])
            z = torch.where(valid, z, torch.zeros_like(z))
            values = None if images is None else colours[b]
            out[b, t], splat = zbuffer_splat_values(uv.reshape(-1, 2), z.reshape(-1), values, H, W)
            if images is not None:
                images[b, t] = splat
    return out.float(), images


def reprojection_prior(
    depth_tgt: torch.Tensor, *, grid: tuple[int, int], patch_size: int, cells: int
) -> torch.Tensor:
    """Pool a reprojected target depth map into per-token features (log-depth, coverage per cell).

    Each patch is split into ``cells x cells`` cells (``patch_size`` must be divisible by
    ``cells``); a cell's log-depth is the log of the mean of its observed (> 0) pixels, 0 when
    none is observed, and its coverage the fraction observed.

    Shapes:
        depth_tgt [B, S, H, W] -> [B, S, h*w, 2*cells²] (log-depth cells first, then coverage).
    """
    if patch_size % cells:
        raise ValueError(f"reprojection_prior: patch_size {patch_size} is not divisible by cells={cells}")
    B, S, H, W = depth_tgt.shape
    h, w = grid
    if (h * patch_size, w * patch_size) != (H, W):
        raise ValueError(f"reprojection_prior: grid {grid} x patch {patch_size} does not tile {H}x{W}")
    k = patch_size // cells
    observed = (depth_tgt > 0).float()
    pooled = depth_tgt.reshape(B, S, h, cells, k, w, cells, k)
    obs = observed.reshape(B, S, h, cells, k, w, cells, k)
    count = obs.sum(dim=(4, 7))  # [B, S, h, cells, w, cells]
    total = (pooled * obs).sum(dim=(4, 7))
    mean = total / count.clamp(min=1)
    log_depth = torch.where(count > 0, torch.log(mean.clamp(min=1e-6)), torch.zeros_like(mean))
    coverage = count / (k * k)
    # -> [B, S, h, w, cells, cells] -> [B, S, h*w, cells²]
    log_depth = log_depth.permute(0, 1, 2, 4, 3, 5).reshape(B, S, h * w, cells * cells)
    coverage = coverage.permute(0, 1, 2, 4, 3, 5).reshape(B, S, h * w, cells * cells)
    return torch.cat([log_depth, coverage], dim=-1)  # [B, S, P, 2*cells²]


__all__ = [
    "PLUCKER_DIM",
    "fill_nearest_values",
    "patch_centers",
    "patch_plucker_rays",
    "prior_dim",
    "reprojected_depth",
    "render_source_views",
    "reprojection_prior",
    "warp_source_indices",
    "zbuffer_splat",
    "zbuffer_splat_values",
]


def warp_source_indices(
    depth_tgt: torch.Tensor,
    K_tgt: torch.Tensor,
    cam_from_world_tgt: torch.Tensor,
    K_src: torch.Tensor,
    cam_from_world_src: torch.Tensor,
    *,
    grid: tuple[int, int],
    patch_size: int,
    translation_scale: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """For every target patch, the source patch that sees its surface (token-space reprojection).

    The surface point of a target patch is its centre ray at the patch's mean observed depth
    (``depth_tgt``, e.g. :func:`reprojected_depth`); it is projected into every source, and the
    first source (source 0 first) in whose image it lands gives the patch it falls in.

    Returns:
        ``(index, valid)``: the flat source-token index ``s * P + p`` into the sources' patch
        tokens, and whether the patch had an observed depth and landed in some source.

    Shapes:
        depth_tgt [B, S_tgt, H, W] (normalised units, 0 = unobserved), K_tgt [B, S_tgt, 3, 3],
        cam_from_world_tgt [B, S_tgt, 4, 4], K_src [B, S_src, 3, 3], cam_from_world_src
        [B, S_src, 4, 4], translation_scale [B] -> index [B, S_tgt, P] int64, valid [B, S_tgt, P].
    """
    B, S_tgt, H, W = depth_tgt.shape
    S_src = cam_from_world_src.shape[1]
    h, w = grid
    P = h * w
    observed = (depth_tgt > 0).double()
    cells = depth_tgt.double().reshape(B, S_tgt, h, patch_size, w, patch_size)
    obs = observed.reshape(B, S_tgt, h, patch_size, w, patch_size)
    count = obs.sum(dim=(3, 5)).reshape(B, S_tgt, P)
    z = (cells * obs).sum(dim=(3, 5)).reshape(B, S_tgt, P) / count.clamp(min=1)  # mean observed depth
    uv = patch_centers(grid, patch_size, device=depth_tgt.device)  # [P, 2]
    Kt = K_tgt.double()
    x = (uv[None, None, :, 0] - Kt[..., 0:1, 2]) / Kt[..., 0:1, 0] * z  # [B, S_tgt, P]
    y = (uv[None, None, :, 1] - Kt[..., 1:2, 2]) / Kt[..., 1:2, 1] * z
    p_tgt = torch.stack([x, y, z], dim=-1)  # [B, S_tgt, P, 3] in the target camera (normalised units)
    ref = cam_from_world_src[:, :1]  # [B, 1, 4, 4]
    tgt_in_ref = _in_reference_frame(cam_from_world_tgt, ref, translation_scale)  # tgt <- ref
    src_in_ref = _in_reference_frame(cam_from_world_src, ref, translation_scale)  # src <- ref
    index = torch.zeros(B, S_tgt, P, dtype=torch.long, device=depth_tgt.device)
    valid = torch.zeros(B, S_tgt, P, dtype=torch.bool, device=depth_tgt.device)
    for s in reversed(range(S_src)):  # source 0 last, so it wins where several see the point
        src_from_tgt = relative_pose(src_in_ref[:, s, None], tgt_in_ref)  # [B, S_tgt, 4, 4]
        Ks = K_src.double()[:, s, None].expand(B, S_tgt, 3, 3)
        uv_src, zs = project_points(p_tgt, Ks, src_from_tgt)  # [B, S_tgt, P, 2], [B, S_tgt, P]
        u, v = uv_src[..., 0], uv_src[..., 1]
        col, row = torch.floor((u + 0.5) / patch_size), torch.floor((v + 0.5) / patch_size)
        lands = (zs > 1e-9) & (col >= 0) & (col < w) & (row >= 0) & (row < h) & (count > 0)
        flat = (s * P + row.clamp(0, h - 1) * w + col.clamp(0, w - 1)).long()
        index = torch.where(lands, flat, index)
        valid = valid | lands
    return index, valid
