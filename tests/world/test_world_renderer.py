"""Renderer vs analytic scenes (plane, box, sphere), LDI conventions, textures, determinism."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from z3d.world.mesh import Material, TexturedMesh, box_mesh, quad_mesh
from z3d.world.renderer import RenderConfig, RenderScene, invert_pose, pixel_rays, render_view
from z3d.world.trajectories import intrinsics, look_at

H, W = 40, 48
GREY = Material(colour=(0.5, 0.5, 0.5))


def _camera(eye, target) -> tuple[np.ndarray, np.ndarray]:
    return intrinsics(W, H, 60.0), look_at(np.asarray(eye, float), np.asarray(target, float))


def _rays(K: np.ndarray, cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    o, d = pixel_rays(K, invert_pose(cam_from_world), H, W)
    return o.reshape(H, W, 3), d.reshape(H, W, 3)


def test_smoke_shapes_and_dtypes() -> None:
    scene = RenderScene([(box_mesh((1, 1, 1), (0, 0, 0), GREY), 7)])
    K, T = _camera((3, -2, 1.5), (0, 0, 0))
    out = render_view(scene, K, T, height=H, width=W, config=RenderConfig(ldi_layers=3))
    assert out.rgb.shape == (H, W, 3) and out.rgb.dtype == np.uint8
    assert out.depth.shape == (H, W) and out.depth.dtype == np.float32
    assert out.ldi.shape == (3, H, W) and out.ldi.dtype == np.float32
    assert out.instance.shape == (H, W) and out.instance.dtype == np.int32
    assert set(np.unique(out.instance)) == {-1, 7}
    np.testing.assert_array_equal(out.ldi[0], out.depth)
    np.testing.assert_array_equal(out.instance == -1, out.depth == 0)


def test_plane_depth_matches_analytic() -> None:
    """A tilted camera above the plane z = 0: t = -o_z / d_z is the exact z-depth."""
    plane = quad_mesh(np.array([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0.0]]), GREY)
    K, T = _camera((0.3, -0.2, 1.6), (2.0, 3.0, 0.0))
    out = render_view(RenderScene([(plane, 0)]), K, T, height=H, width=W, config=RenderConfig(ldi_layers=2))
    o, d = _rays(K, T)
    t = -o[..., 2] / d[..., 2]
    on_plane = np.all(np.abs(o + t[..., None] * d)[..., :2] < 50, axis=-1)
    expected = np.where((t > 0) & np.isfinite(t) & on_plane, t, 0.0)
    assert (expected > 0).mean() > 0.5
    np.testing.assert_allclose(out.depth, expected, atol=1e-4, rtol=1e-5)
    # Cross-check the depth convention: z-depth is the camera-frame z of the hit point.
    hit = o + out.depth[..., None] * d
    z_cam = (hit @ T[:3, :3].T + T[:3, 3])[..., 2]
    np.testing.assert_allclose(z_cam[out.depth > 0], out.depth[out.depth > 0], atol=1e-5)
    assert not out.ldi[1].any(), "a plane has a single surface"


def _slab(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    t_near = np.minimum(t1, t2).max(axis=-1)
    t_far = np.maximum(t1, t2).min(axis=-1)
    return t_near, t_far


def test_box_front_and_back_faces_match_analytic() -> None:
    """Layer 0 is the entry face of a box, layer 1 its back face (ray-slab intersection)."""
    lo, hi = np.array([-0.6, -0.4, 0.0]), np.array([0.5, 0.7, 0.9])
    box = box_mesh(hi - lo, (lo + hi) / 2, GREY)
    K, T = _camera((2.5, -2.0, 1.7), (0.0, 0.1, 0.4))
    out = render_view(RenderScene([(box, 0)]), K, T, height=H, width=W, config=RenderConfig())
    o, d = _rays(K, T)
    t_near, t_far = _slab(o, d, lo, hi)
    hit = (t_far > t_near) & (t_near > 0)
    # Skip rays that graze an edge, where float32 may round either way.
    robust = hit & (t_far - t_near > 1e-3)
    assert robust.sum() > 200
    np.testing.assert_allclose(out.ldi[0][robust], t_near[robust], atol=1e-4)
    np.testing.assert_allclose(out.ldi[1][robust], t_far[robust], atol=2e-4)
    assert not out.ldi[2][robust].any(), "a convex box has exactly two surfaces"
    assert not out.depth[~hit & (np.abs(t_far - t_near) > 1e-3)].any()


def test_sphere_depth_matches_analytic_within_tessellation() -> None:
    """An icosphere lies inside the true sphere: 0 <= d_mesh - d_sphere <= sagitta / cos."""
    radius, centre = 1.0, np.array([0.2, 0.1, 1.0])
    ico = trimesh.creation.icosphere(subdivisions=6, radius=radius)
    mesh = TexturedMesh(
        vertices=ico.vertices + centre,
        faces=ico.faces,
        uv=np.zeros((len(ico.vertices), 2)),
        face_material=np.zeros(len(ico.faces), np.int32),
        materials=(GREY,),
    )
    K, T = _camera((0.0, -4.0, 1.5), centre)
    out = render_view(RenderScene([(mesh, 0)]), K, T, height=H, width=W, config=RenderConfig(ldi_layers=2))
    o, d = _rays(K, T)
    oc = o - centre
    a, b, c = (d * d).sum(-1), 2 * (oc * d).sum(-1), (oc * oc).sum(-1) - radius**2
    disc = b * b - 4 * a * c
    t_in = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    t_out = (-b + np.sqrt(np.maximum(disc, 0))) / (2 * a)
    cos_inc = np.sqrt(np.maximum(disc, 0)) / (np.sqrt(a) * 2 * radius)  # |cos| of incidence at the hit
    inner = cos_inc > 0.3  # away from the silhouette
    assert inner.sum() > 100
    edge = np.linalg.norm(
        ico.vertices[ico.edges_unique[:, 0]] - ico.vertices[ico.edges_unique[:, 1]], axis=1
    ).max()
    sagitta = edge**2 / (6 * radius)  # bound on the distance between a small triangle and its sphere cap
    bound = sagitta / cos_inc[inner] / np.linalg.norm(d[inner], axis=-1) + 1e-5
    err_in = out.ldi[0][inner] - t_in[inner]
    err_out = t_out[inner] - out.ldi[1][inner]
    assert err_in.min() > -1e-4 and np.all(err_in <= bound)
    assert err_out.min() > -1e-4 and np.all(err_out <= bound)
    assert np.abs(err_in).max() < 3e-4  # the tessellation is fine enough for ~1e-4
    assert np.abs(err_in).mean() < 1e-4


def test_ldi_ordering_nested_boxes() -> None:
    """Nested boxes: 4 surfaces along central rays, non-decreasing, zero-filled after the last."""
    outer = box_mesh((2, 2, 2), (0, 0, 0), GREY)
    inner = box_mesh((0.6, 0.6, 0.6), (0, 0, 0), Material(colour=(0.9, 0.1, 0.1)))
    K, T = _camera((0, -6, 0), (0, 0, 0))
    out = render_view(
        RenderScene([(outer, 0), (inner, 1)]), K, T, height=H, width=W, config=RenderConfig(ldi_layers=6)
    )
    ldi = out.ldi
    both = (ldi[1:] > 0) & (ldi[:-1] > 0)
    assert np.all(ldi[1:][both] >= ldi[:-1][both])
    assert not np.any((ldi[:-1] == 0) & (ldi[1:] > 0)), "layers are packed: no surface after an empty layer"
    centre = ldi[:, H // 2, W // 2]
    np.testing.assert_allclose(centre[:4], [5.0, 5.7, 6.3, 7.0], atol=1e-4)
    assert centre[4] == 0
    assert out.instance[H // 2, W // 2] == 0


def test_texture_lookup_by_barycentric_uv() -> None:
    """A 2x2 texture on a quad facing the camera: each image quadrant shows one texel."""
    texture = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 255]]], dtype=np.uint8)
    # Quad in the plane y = 2, u along +x, v along +z (up): texel row 0 is the top (v = 1).
    quad = quad_mesh(
        np.array([[-1, 2, -1], [1, 2, -1], [1, 2, 1], [-1, 2, 1.0]]),
        Material(colour=(0, 0, 0), texture=texture),
        uv_scale_m=2.0,
    )
    config = RenderConfig(ambient=1.0, directional_strength=0.0, point_strength=0.0)
    K = intrinsics(W, H, 30.0)
    out = render_view(
        RenderScene([(quad, 0)]),
        K,
        look_at(np.zeros(3), np.array([0, 1.0, 0])),
        height=H,
        width=W,
        config=config,
    )
    q = out.rgb
    np.testing.assert_array_equal(q[5, 5], [255, 0, 0])  # top-left
    np.testing.assert_array_equal(q[5, W - 6], [0, 255, 0])  # top-right
    np.testing.assert_array_equal(q[H - 6, 5], [0, 0, 255])  # bottom-left
    np.testing.assert_array_equal(q[H - 6, W - 6], [255, 255, 255])  # bottom-right


def test_shading_and_shadows() -> None:
    """A point light lights the floor; a box between them casts a shadow (and it is deterministic)."""
    floor = quad_mesh(
        np.array([[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0.0]]), Material(colour=(1, 1, 1))
    )
    blocker = box_mesh((0.6, 0.6, 0.1), (0, 0, 1.0), GREY)
    scene = RenderScene([(floor, 0), (blocker, 1)], point_lights=np.array([[0.0, 0.0, 2.0]]))
    K, T = _camera((0.01, -0.01, 4.0), (0, 0, 0))
    cfg = RenderConfig(ambient=0.2, directional_strength=0.0, point_strength=0.8)
    a = render_view(scene, K, T, height=H, width=W, config=cfg)
    b = render_view(scene, K, T, height=H, width=W, config=cfg)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    no_shadow = render_view(scene, K, T, height=H, width=W, config=replace(cfg, shadows=False))
    floor_px = a.instance == 0
    shadowed = floor_px & (a.rgb[..., 0] < no_shadow.rgb[..., 0])
    assert shadowed.sum() > 10
    # Shadowed pixels see only the ambient term.
    np.testing.assert_allclose(a.rgb[shadowed][:, 0], 0.2 * 255, atol=1.0)


def test_raises() -> None:
    with pytest.raises(ValueError, match="ldi_layers"):
        RenderConfig(ldi_layers=0)
    with pytest.raises(ValueError, match="parts"):
        RenderScene([])
    scene = RenderScene([(box_mesh((1, 1, 1), (0, 0, 0), GREY), 0)])
    bad_T = np.eye(4)
    bad_T[0, 0] = 2.0
    with pytest.raises(ValueError, match="cam_from_world"):
        render_view(scene, intrinsics(8, 8, 60), bad_T, height=8, width=8, config=RenderConfig())
    with pytest.raises(ValueError, match="colour"):
        Material(colour=(1.0, 0.0))
