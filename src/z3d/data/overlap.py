"""Co-visibility of camera pairs by depth reprojection with an occlusion test (DATA_EVAL §4.2).

For views i, j: the valid pixels of i (on a stride grid of at most ``max_points``) are lifted
to world points with i's depth, projected into j, and *accepted* when they land inside j's
image in front of the camera and agree with j's depth at the nearest pixel,
``|z - d_j| < rel_tol * d_j`` (or ``< abs_tol``): a point hidden behind a nearer surface in
j fails this test. ``o_ij = accepted / valid points of i`` and the co-visibility is
``C_ij = min(o_ij, o_ji)`` (mutual visibility, paper supplement §1), with ``C_ii = 1``.
Scenes with more than ``max_views`` cameras are subsampled evenly first (paper: 1000).

:func:`directional_overlap` is vectorised over all pairs. An exact frustum cull first drops
pairs that cannot share an accepted point (about 70 % of them along a long walk through a
room); each source view is then projected into blocks of its candidate targets with one
matrix product (``K [R | t]`` folded into one 3x4 matrix per target; ~10x faster on a CPU
than batched 3x3 products of :func:`z3d.geometry.projection.project_points`), with block
sizes bounded by ``max_block_elements`` so memory stays flat and blocks stay in cache.
:func:`overlap_matrix_loop` is the straightforward per-pair reference built on
``unproject_depth`` / ``project_points``; tests check the two agree to 1e-9.

The module also holds an analytic box-room scene (:func:`box_room_depth`,
:func:`random_walk_cameras`) used by the tests and benchmarks of the data pipeline, so they
do not depend on the renderer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from z3d.data.scene import Scene
from z3d.geometry.cameras import invert_rigid
from z3d.geometry.projection import camera_rays, project_points, unproject_depth
from z3d.utils.shapes import check_shapes


@dataclass(frozen=True, kw_only=True)
class OverlapConfig:
    """How co-visibility is measured.

    Attributes:
        rel_tol: accept a reprojected point when ``|z - d| < rel_tol * d`` (DATA_EVAL: 0.05).
        abs_tol: if set, use ``|z - d| < abs_tol`` instead (e.g. 0.05 m for metric indoor data).
        max_points: source pixels per view are taken on the coarsest integer stride grid with at
            most this many points (64x48 = 3072 points at stride 1).
        max_views: cameras are subsampled evenly to at most this many per scene.
        max_lookup_pixels: :func:`scene_overlap` keeps an integer-stride subgrid of at most this
            many pixels of each depth map (the others are never read).
        max_block_elements: bound on source-points x target-views processed at once.
    """

    rel_tol: float = 0.05
    abs_tol: float | None = None
    max_points: int = 4096
    max_views: int = 1000
    max_lookup_pixels: int = 1 << 16
    max_block_elements: int = 1 << 18


def subsample_views(num_views: int, max_views: int) -> np.ndarray:
    """Indices of at most ``max_views`` evenly spaced views out of ``num_views`` (all if fewer)."""
    if max_views <= 0:
        raise ValueError(f"max_views: must be positive, got {max_views}")
    if num_views <= max_views:
        return np.arange(num_views)
    return np.unique(np.linspace(0, num_views - 1, max_views).round().astype(np.int64))


def pixel_stride(H: int, W: int, max_points: int) -> int:
    """Smallest integer stride whose grid ``ceil(H/s) * ceil(W/s)`` has at most ``max_points``."""
    stride = max(1, math.floor(math.sqrt(H * W / max_points)))
    while math.ceil(H / stride) * math.ceil(W / stride) > max_points:
        stride += 1
    return stride


def _source_points(
    depth: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor, stride: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """World points and validity of the strided source pixels.

    Shapes:
        depth [N, H, W], K [N, 3, 3], cam_from_world [N, 4, 4] -> points [N, P, 3], valid [N, P].
    """
    sub = depth[:, ::stride, ::stride]  # [N, h, w]
    # Pixel (i*s, j*s) of the full image is pixel (i, j) of the strided one when fx, fy, cx, cy
    # are divided by s (integer pixel centres), so the points are exact, not resampled.
    K_sub = K.clone()
    K_sub[:, :2, :] = K[:, :2, :] / stride
    points = unproject_depth(sub, K_sub, world_from_cam=invert_rigid(cam_from_world))  # [N, h, w, 3]
    valid = torch.isfinite(sub) & (sub > 0)  # [N, h, w]
    N = depth.shape[0]
    points = torch.where(valid[..., None], points, torch.zeros_like(points))
    return points.reshape(N, -1, 3), valid.reshape(N, -1)  # [N, P, 3], [N, P]


def _accept(
    uv: torch.Tensor, z: torch.Tensor, depth_tgt: torch.Tensor, tgt_idx: torch.Tensor, cfg: OverlapConfig
) -> torch.Tensor:
    """Reference acceptance rule (used by the loop): in-frustum and consistent with the target depth.

    Shapes:
        uv [..., P, 2], z [..., P], depth_tgt [N, H, W], tgt_idx [...] or broadcastable to
        uv's leading dims -> accepted [..., P] bool.
    """
    _, H, W = depth_tgt.shape
    col = torch.round(uv[..., 0])  # nearest pixel centre (integer-centre convention)
    row = torch.round(uv[..., 1])
    inside = (z > 0) & (col >= 0) & (col <= W - 1) & (row >= 0) & (row <= H - 1)
    lin = row.clamp(0, H - 1).long() * W + col.clamp(0, W - 1).long()  # [..., P]
    lin = lin + tgt_idx[..., None] * (H * W)
    d = depth_tgt.reshape(-1).take(lin)  # [..., P]
    tol = cfg.rel_tol * d if cfg.abs_tol is None else torch.full_like(d, cfg.abs_tol)
    return inside & torch.isfinite(d) & (d > 0) & ((z - d).abs() < tol)


def _projection_matrices(K: torch.Tensor, cam_from_world: torch.Tensor) -> torch.Tensor:
    """``K [R | t]`` per view: homogeneous world points to ``(u*z, v*z, z)``.

    Shapes:
        K [N, 3, 3], cam_from_world [N, 4, 4] -> [N, 3, 4].
    """
    return K @ cam_from_world[:, :3, :]  # [N, 3, 4]


def _candidate_pairs(
    depth_sub: torch.Tensor, valid: torch.Tensor, K: torch.Tensor, world_from_cam: torch.Tensor,
    proj: torch.Tensor, stride: int, H: int, W: int, block: int,
) -> torch.Tensor:  # fmt: skip
    """Pairs (i, j) where a point of i can possibly be accepted by j; all others have o_ij = 0.

    The valid points of view i lie in the convex hull of its image corners at its min and max
    valid depth (8 vertices). If all 8 lie strictly outside one half-space bounding j's
    accepted region (z > 0, -1 <= u <= W, -1 <= v <= H; a pixel of margin on the
    ``round(u) in [0, W-1]`` test), no point of i can be accepted, so the cull is exact.

    Shapes:
        depth_sub [N, h, w], valid [N, h*w], K [N, 3, 3], world_from_cam [N, 4, 4],
        proj [N, 3, 4] -> [N, N] bool.
    """
    N, h, w = depth_sub.shape
    flat_d, flat_v = depth_sub.reshape(N, -1), valid.reshape(N, -1)
    d_min = torch.where(flat_v, flat_d, torch.inf).amin(dim=1)  # [N]
    d_max = torch.where(flat_v, flat_d, -torch.inf).amax(dim=1)  # [N]
    has_points = flat_v.any(dim=1)
    d_min, d_max = torch.where(has_points, d_min, 1.0), torch.where(has_points, d_max, 1.0)
    u1, v1 = float((w - 1) * stride), float((h - 1) * stride)
    corners = torch.tensor([[0.0, 0.0, 1.0], [u1, 0.0, 1.0], [0.0, v1, 1.0], [u1, v1, 1.0]], dtype=K.dtype)
    rays = torch.linalg.solve(K[:, None], corners.to(K.device)[None, :, :, None])[..., 0]  # [N, 4, 3], z = 1
    verts = torch.cat([rays * d_min[:, None, None], rays * d_max[:, None, None]], dim=1)  # [N, 8, 3]
    verts = (
        verts @ world_from_cam[:, :3, :3].transpose(1, 2) + world_from_cam[:, None, :3, 3]
    )  # [N, 8, 3] world
    verts_h = torch.cat([verts, torch.ones_like(verts[..., :1])], dim=-1)  # [N, 8, 4]
    pu, pv, pz = proj[:, 0], proj[:, 1], proj[:, 2]  # [N, 4] each
    planes = torch.stack([pz, pu + pz, W * pz - pu, pv + pz, H * pz - pv], dim=1)  # [N, 5, 4] (>= 0 inside)
    may = torch.empty(N, N, dtype=torch.bool, device=depth_sub.device)
    step = max(1, block // (N * 40))
    for s0 in range(0, N, step):
        vals = torch.einsum("tqk,svk->stqv", planes, verts_h[s0 : s0 + step])  # [Bs, N, 5, 8]
        may[s0 : s0 + step] = ~(vals < 0).all(dim=-1).any(dim=-1)
    return may & has_points[:, None]


def directional_overlap(
    depth: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    *,
    config: OverlapConfig | None = None,
) -> torch.Tensor:
    """``o[i, j]``: the fraction of view i's valid points that view j sees (vectorised, blocked).

    Pairs whose frusta cannot share an accepted point are culled exactly first (see
    :func:`_candidate_pairs`); each remaining source view is then projected into blocks of its
    candidate targets with one matrix product per block.

    Args:
        depth: z-depth per view; 0 or non-finite = invalid.
        K: intrinsics in pixels (OpenCV, integer pixel centres).
        cam_from_world: world-to-camera rigid transforms (OpenCV).
        config: tolerances and block sizes (``max_views`` is not applied here).

    Returns:
        The directional overlap, in the dtype of ``depth`` (the diagonal is computed, not set).

    Shapes:
        depth [N, H, W], K [N, 3, 3], cam_from_world [N, 4, 4] -> [N, N].
    """
    cfg = config or OverlapConfig()
    check_shapes(depth=(depth, "N H W"), K=(K, "N 3 3"), cam_from_world=(cam_from_world, "N 4 4"))
    N, H, W = depth.shape
    if H * W >= 1 << 24 and depth.dtype == torch.float32:
        depth = depth.double()  # pixel indices are formed in floating point: keep them exact
    K, cam_from_world = K.to(depth.dtype), cam_from_world.to(depth.dtype)
    depth = torch.where(torch.isfinite(depth) & (depth > 0), depth, torch.zeros_like(depth))
    stride = pixel_stride(H, W, cfg.max_points)
    points, valid = _source_points(depth, K, cam_from_world, stride)
    P = points.shape[1]
    # Invalid source points get the homogeneous coordinate (0, 0, 0, 0): their projected z is
    # 0, so the z > 0 test rejects them without a separate mask.
    points_h = torch.cat([points, valid[..., None].to(points.dtype)], dim=-1).transpose(1, 2)  # [N, 4, P]
    points_h = points_h.contiguous()
    proj = _projection_matrices(K, cam_from_world)  # [N, 3, 4]
    may = _candidate_pairs(
        depth[:, ::stride, ::stride], valid, K, invert_rigid(cam_from_world), proj,
        stride, H, W, cfg.max_block_elements,
    )  # fmt: skip
    depth_flat = depth.reshape(-1)  # [N*H*W]
    out = torch.zeros(N, N, dtype=depth.dtype, device=depth.device)
    # Small blocks stay in cache: the elementwise work is memory-bound on a CPU.
    block = max(1, cfg.max_block_elements // P)
    for src in range(N):
        candidates = torch.nonzero(may[src])[:, 0]  # [M]
        for c0 in range(0, candidates.numel(), block):
            tgt = candidates[c0 : c0 + block]  # [Bt]
            uvz = (proj[tgt].reshape(-1, 4) @ points_h[src]).view(-1, 3, P)  # [Bt, 3, P]
            z = uvz[:, 2]  # [Bt, P]
            front = z > 0
            inv_z = torch.where(front, z, 1.0).reciprocal_()
            col = torch.round_(uvz[:, 0] * inv_z)
            row = torch.round_(uvz[:, 1] * inv_z)
            inside = front & (col >= 0) & (col <= W - 1) & (row >= 0) & (row <= H - 1)
            lin = row.clamp_(0, H - 1).mul_(W).add_(col.clamp_(0, W - 1)).long()  # [Bt, P] pixel index
            d = depth_flat.take(lin.add_(tgt[:, None] * (H * W)))  # [Bt, P] target depth there
            tol = cfg.rel_tol * d if cfg.abs_tol is None else cfg.abs_tol
            ok = inside & (d > 0) & ((z - d).abs() < tol)  # the occlusion / consistency test
            out[src, tgt] = ok.sum(dim=-1).to(depth.dtype)
    return out / valid.sum(dim=1).clamp(min=1).to(depth.dtype)[:, None]


def covisibility(directional: torch.Tensor) -> torch.Tensor:
    """``C = min(o, o^T)`` with ones on the diagonal.

    Shapes:
        directional [N, N] -> [N, N].
    """
    C = torch.minimum(directional, directional.transpose(0, 1))
    C.fill_diagonal_(1.0)
    return C


def overlap_matrix(
    depth: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    *,
    config: OverlapConfig | None = None,
) -> torch.Tensor:
    """The symmetric co-visibility matrix of all given views (vectorised).

    Shapes:
        depth [N, H, W], K [N, 3, 3], cam_from_world [N, 4, 4] -> [N, N].
    """
    return covisibility(directional_overlap(depth, K, cam_from_world, config=config))


def directional_overlap_loop(
    depth: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    pairs: list[tuple[int, int]],
    *,
    config: OverlapConfig | None = None,
) -> torch.Tensor:
    """Reference: ``o[i, j]`` for each ``(i, j)`` in ``pairs``, one pair at a time.

    Shapes:
        depth [N, H, W], K [N, 3, 3], cam_from_world [N, 4, 4] -> [len(pairs)].
    """
    cfg = config or OverlapConfig()
    N, H, W = depth.shape
    K, cam_from_world = K.to(depth.dtype), cam_from_world.to(depth.dtype)
    points, valid = _source_points(depth, K, cam_from_world, pixel_stride(H, W, cfg.max_points))
    out = torch.zeros(len(pairs), dtype=depth.dtype)
    for idx, (i, j) in enumerate(pairs):
        pts = points[i][valid[i]]  # [P_i, 3]
        if pts.shape[0] == 0:
            continue
        uv, z = project_points(pts, K[j], cam_from_world[j])  # [P_i, 2], [P_i]
        accepted = _accept(uv, z, depth, torch.tensor(j), cfg)
        out[idx] = accepted.sum().to(out.dtype) / pts.shape[0]
    return out


def seen_by_views(
    depth: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    other_depth: torch.Tensor,
    other_K: torch.Tensor,
    other_cam_from_world: torch.Tensor,
    *,
    config: OverlapConfig | None = None,
) -> torch.Tensor:
    """Per pixel of each view: does any of the *other* views see its surface point?

    The co-visibility rule per pixel, at full resolution: a valid pixel is lifted with its own
    depth, projected into every other view and accepted where it lands inside the image, in
    front of the camera and within the depth tolerance of that view's depth (so a point
    hidden behind a nearer surface is not seen). Evaluation uses it to split a target view
    into the part the sources saw and the part a method must hallucinate.

    Shapes:
        depth [N, H, W], K [N, 3, 3], cam_from_world [N, 4, 4]; other_depth [M, H', W'],
        other_K [M, 3, 3], other_cam_from_world [M, 4, 4] -> seen [N, H, W] bool (False on
        invalid pixels).
    """
    cfg = config or OverlapConfig()
    check_shapes(
        depth=(depth, "N H W"), K=(K, "N 3 3"), cam_from_world=(cam_from_world, "N 4 4"),
        other_depth=(other_depth, "M H2 W2"), other_K=(other_K, "M 3 3"),
        other_cam_from_world=(other_cam_from_world, "M 4 4"),
    )  # fmt: skip
    dtype = torch.float64
    depth, other_depth = depth.to(dtype), other_depth.to(dtype)
    other_depth = torch.where(torch.isfinite(other_depth) & (other_depth > 0), other_depth, 0.0)
    N, H, W = depth.shape
    points, valid = _source_points(depth, K.to(dtype), cam_from_world.to(dtype), stride=1)  # [N, HW, 3]
    seen = torch.zeros(N, H * W, dtype=torch.bool)
    other_K, other_cam_from_world = other_K.to(dtype), other_cam_from_world.to(dtype)
    for j in range(other_depth.shape[0]):
        uv, z = project_points(points, other_K[j], other_cam_from_world[j])  # [N, HW, 2], [N, HW]
        seen |= _accept(uv, z, other_depth, torch.tensor(j), cfg)
    return (seen & valid).reshape(N, H, W)


def overlap_matrix_loop(
    depth: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    *,
    config: OverlapConfig | None = None,
) -> torch.Tensor:
    """Reference co-visibility matrix by a per-pair loop (slow; for tests and benchmarks).

    Shapes:
        depth [N, H, W], K [N, 3, 3], cam_from_world [N, 4, 4] -> [N, N].
    """
    N = depth.shape[0]
    pairs = [(i, j) for i in range(N) for j in range(N) if i != j]
    values = directional_overlap_loop(depth, K, cam_from_world, pairs, config=config)
    o = torch.eye(N, dtype=depth.dtype)
    for (i, j), value in zip(pairs, values):
        o[i, j] = value
    return covisibility(o)


def scene_overlap(
    depth: np.ndarray | torch.Tensor,
    K: np.ndarray | torch.Tensor,
    cam_from_world: np.ndarray | torch.Tensor,
    *,
    config: OverlapConfig | None = None,
    device: torch.device | str | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The full ``[N, N]`` co-visibility of a scene, computed over at most ``max_views`` views.

    Views left out by the even subsampling get 0 everywhere except their diagonal 1, so they
    never become mining candidates.

    Returns:
        ``(overlap, view_idx)``: the float32 matrix and the indices of the views it covers.

    Shapes:
        depth [N, H, W], K [N, 3, 3], cam_from_world [N, 4, 4] -> overlap [N, N], view_idx [M].
    """
    cfg = config or OverlapConfig()
    N, H, W = depth.shape
    view_idx = subsample_views(N, cfg.max_views)
    # Target depth lookups use an exact integer-stride subgrid of at most max_lookup_pixels, so
    # 1000 large views never have to sit in memory at full resolution.
    step = pixel_stride(H, W, cfg.max_lookup_pixels)
    if isinstance(depth, torch.Tensor):
        d = depth[torch.as_tensor(view_idx), ::step, ::step]
    else:  # read view by view from a (memory-mapped) array
        d = torch.from_numpy(
            np.stack([np.asarray(depth[i, ::step, ::step], dtype=np.float32) for i in view_idx])
        )
    k = torch.as_tensor(np.asarray(K))[torch.as_tensor(view_idx)].to(torch.float64)
    k[:, :2, :] /= step
    T = torch.as_tensor(np.asarray(cam_from_world))[torch.as_tensor(view_idx)].to(torch.float64)
    # float32 is ample for a 5% depth-consistency test and halves the memory traffic.
    C = overlap_matrix(d.float().to(device), k.float().to(device), T.float().to(device), config=cfg)
    full = np.zeros((N, N), dtype=np.float32)
    full[np.ix_(view_idx, view_idx)] = C.cpu().numpy().astype(np.float32)
    np.fill_diagonal(full, 1.0)
    return full, view_idx


# --------------------------------------------------------------------------- analytic test scene


def look_at(
    eye: np.ndarray, target: np.ndarray, *, up: tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """OpenCV ``cam_from_world`` of a camera at ``eye`` looking at ``target`` (z-up world).

    Shapes:
        eye [3], target [3] -> [4, 4].
    """
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = np.stack([right, down, forward], axis=1)
    world_from_cam[:3, 3] = eye
    return np.linalg.inv(world_from_cam)


def random_walk_cameras(
    num_views: int, *, rng: np.random.Generator, room_size: tuple[float, float, float] = (6.0, 5.0, 3.0)
) -> np.ndarray:
    """Cameras on a smooth random walk at standing height inside a box room, heading slowly turning.

    Shapes:
        -> cam_from_world [num_views, 4, 4].
    """
    size = np.asarray(room_size)
    pos = size * np.array([0.5, 0.5, 0.0]) + np.array([0.0, 0.0, 1.6])
    heading = rng.uniform(0, 2 * np.pi)
    poses = []
    for _ in range(num_views):
        heading += rng.normal(0.0, 0.25)
        step = 0.15 * np.array([np.cos(heading), np.sin(heading), 0.0])
        pos = np.clip(pos + step, [0.8, 0.8, 1.2], size - np.array([0.8, 0.8, 1.0]))
        target = pos + np.array([np.cos(heading), np.sin(heading), rng.uniform(-0.3, 0.1)])
        poses.append(look_at(pos, target))
    return np.stack(poses)


def box_room_depth(
    K: np.ndarray,
    cam_from_world: np.ndarray,
    H: int,
    W: int,
    *,
    room_size: tuple[float, float, float] = (6.0, 5.0, 3.0),
    pillar: tuple[tuple[float, float, float], tuple[float, float, float]] | None = (
        (2.5, 2.0, 0.0),
        (3.0, 2.6, 3.0),
    ),
) -> np.ndarray:
    """Analytic z-depth of an axis-aligned box room ``[0, size]`` seen from inside, with an
    optional axis-aligned pillar (``(lo, hi)`` corners) that occludes part of the walls.

    Shapes:
        K [N, 3, 3], cam_from_world [N, 4, 4] -> depth [N, H, W] float32.
    """
    world_from_cam = invert_rigid(torch.as_tensor(cam_from_world, dtype=torch.float64))
    origins, dirs = camera_rays(torch.as_tensor(K, dtype=torch.float64), world_from_cam, H, W)
    o, d = origins.numpy(), dirs.numpy()  # [N, H, W, 3]; z-component of d (camera frame) is 1
    size = np.asarray(room_size)
    with np.errstate(divide="ignore", invalid="ignore"):
        exit_t = np.where(d > 0, (size - o) / d, np.where(d < 0, -o / d, np.inf)).min(axis=-1)
        t = exit_t
        if pillar is not None:
            lo, hi = np.asarray(pillar[0]), np.asarray(pillar[1])
            t_a, t_b = (lo - o) / d, (hi - o) / d
            t_near = np.nanmax(np.minimum(t_a, t_b), axis=-1)
            t_far = np.nanmin(np.maximum(t_a, t_b), axis=-1)
            hit = (t_near <= t_far) & (t_near > 0)
            t = np.where(hit & (t_near < exit_t), t_near, exit_t)
    return t.astype(np.float32)


def box_room_intrinsics(num_views: int, H: int, W: int, *, hfov_deg: float = 70.0) -> np.ndarray:
    """Centred pinhole intrinsics (integer pixel centres) with the given horizontal FoV.

    Shapes:
        -> [num_views, 3, 3] float64.
    """
    f = (W / 2) / math.tan(math.radians(hfov_deg) / 2)
    K = np.array([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])
    return np.repeat(K[None], num_views, axis=0)


def box_room_scene(
    name: str,
    *,
    num_views: int = 8,
    height: int = 24,
    width: int = 32,
    split: str = "train",
    seed: int = 0,
    with_ldi: bool = False,
) -> Scene:
    """A small analytic :class:`~z3d.data.scene.Scene` (box room, pillar, random-walk cameras).

    Colours are a function of the world point (a checkerboard tinted by height) so views agree;
    the optional LDI has the analytic first surface as layer 0 and the room's far wall as layer 1
    where the pillar is hit first.

    Shapes:
        images [N, H, W, 3], depth [N, H, W], ldi [N, 2, H, W] when ``with_ldi``.
    """
    rng = np.random.default_rng(seed)
    cam_from_world = random_walk_cameras(num_views, rng=rng)
    K = box_room_intrinsics(num_views, height, width)
    depth = box_room_depth(K, cam_from_world, height, width)
    points = unproject_depth(
        torch.from_numpy(depth).double(),
        torch.from_numpy(K),
        world_from_cam=invert_rigid(torch.from_numpy(cam_from_world)),
    ).numpy()  # [N, H, W, 3]
    checker = (np.floor(points[..., 0] * 2) + np.floor(points[..., 1] * 2) + np.floor(points[..., 2] * 2)) % 2
    images = np.stack([0.3 + 0.5 * checker, 0.2 + 0.2 * points[..., 2] / 3.0, 0.8 - 0.4 * checker], axis=-1)
    ldi = None
    if with_ldi:
        walls = box_room_depth(K, cam_from_world, height, width, pillar=None)
        second = np.where(walls > depth + 1e-4, walls, 0.0)
        ldi = np.stack([depth, second], axis=1).astype(np.float32)
    return Scene(
        name=name,
        split=split,  # type: ignore[arg-type]
        images=(np.clip(images, 0, 1) * 255).astype(np.uint8),
        depth=depth,
        K=K,
        cam_from_world=cam_from_world,
        units="m",
        is_metric=True,
        ldi=ldi,
        meta={"dataset": "box_room", "seed": seed},
    )
