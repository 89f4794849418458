"""CPU ray-cast renderer (Embree through ``embreex``): RGB, z-depth, layered depth and instance ids.

Rays go through integer pixel centres (OpenCV convention, ``z3d.geometry.projection.camera_rays``)
with directions whose camera-frame z is 1, so the ray parameter of a hit *is* its z-depth.
The layered depth image (LDI) holds the first ``L`` surfaces along each ray, found by
restarting the ray a small ``eps`` past each hit; both front and back faces count, so a
closed box seen from outside has its front face in layer 0 and its back face in layer 1.

Shading is deterministic: albedo (texture by barycentric UV lookup, nearest texel with
wrapping, or the material colour) times ambient + Lambertian terms from one fixed
directional light and optional point lights with hard shadows (one occlusion ray each).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from embreex import mesh_construction, rtcore_scene

from z3d.geometry.cameras import invert_rigid, validate_cam_from_world, validate_intrinsics
from z3d.geometry.projection import camera_rays
from z3d.world.mesh import TexturedMesh

# Embree reports a miss as tfar = 1e37; anything beyond this is "no surface".
_MISS_T = 1e30


@dataclass(frozen=True, kw_only=True)
class RenderConfig:
    """How a view is shaded and how many surfaces it records.

    Attributes:
        ldi_layers: number of surfaces recorded per pixel (layer 0 is the depth map).
        restart_eps: offset (in ray-parameter units = metres of z-depth) past a hit before
            looking for the next surface; also merges coincident faces (shared edges,
            duplicated double-sided faces).
        ambient: ambient light fraction.
        light_dir_world: direction *towards* the fixed directional light (z up).
        directional_strength: weight of the directional light.
        point_strength: weight of the point lights (at distance ``point_falloff_m``: half).
        point_falloff_m: distance at which a point light's contribution halves.
        shadows: cast one occlusion ray per point light and pixel.
        background_rgb: colour of pixels whose ray hits nothing (0-1).
    """

    ldi_layers: int = 4
    restart_eps: float = 1e-4
    ambient: float = 0.35
    light_dir_world: tuple[float, float, float] = (0.35, -0.55, 0.76)
    directional_strength: float = 0.35
    point_strength: float = 0.55
    point_falloff_m: float = 3.5
    shadows: bool = True
    background_rgb: tuple[float, float, float] = (0.62, 0.74, 0.88)

    def __post_init__(self) -> None:
        if self.ldi_layers < 1:
            raise ValueError(f"RenderConfig.ldi_layers: expected >= 1, got {self.ldi_layers}")
        if not self.restart_eps > 0:
            raise ValueError(f"RenderConfig.restart_eps: expected > 0, got {self.restart_eps}")


@dataclass(frozen=True, kw_only=True)
class RenderOutput:
    """One rendered view.

    Attributes:
        rgb: ``[H, W, 3]`` uint8.
        depth: ``[H, W]`` float32 z-depth, 0 where the ray hits nothing.
        ldi: ``[L, H, W]`` float32 z-depth of the first L surfaces, 0 = no surface; ``ldi[0] == depth``.
        instance: ``[H, W]`` int32 instance id of the first surface, -1 = none.

    Shapes: H, W pixels; L layers.
    """

    rgb: np.ndarray
    depth: np.ndarray
    ldi: np.ndarray
    instance: np.ndarray


class RenderScene:
    """Triangle soup of many instances, compiled for Embree and per-face lookups.

    The Embree scene is built on first use and is not picklable, so build a ``RenderScene``
    inside the worker process that renders it.

    Args:
        parts: ``(mesh, instance_id)`` pairs; ``instance_id >= 0``.
        point_lights: ``[P, 3]`` world positions of point lights (may be empty).
    """

    def __init__(
        self, parts: Sequence[tuple[TexturedMesh, int]], *, point_lights: np.ndarray | None = None
    ) -> None:
        parts = [(m, int(i)) for m, i in parts if m.num_faces > 0]
        if not parts:
            raise ValueError("RenderScene.parts: need at least one non-empty mesh")
        if any(i < 0 for _, i in parts):
            raise ValueError("RenderScene.parts: instance ids must be >= 0")
        triangles, corner_uv, face_instance, face_material = [], [], [], []
        colours, texture_of_material, textures = [], [], []
        for mesh, instance_id in parts:
            triangles.append(mesh.vertices[mesh.faces])  # (F, 3, 3)
            corner_uv.append(mesh.uv[mesh.faces])  # (F, 3, 2)
            face_instance.append(np.full(mesh.num_faces, instance_id, np.int32))
            face_material.append(mesh.face_material + len(colours))
            for material in mesh.materials:
                colours.append(material.colour)
                if material.texture is None:
                    texture_of_material.append(-1)
                else:
                    texture_of_material.append(len(textures))
                    textures.append(material.texture)
        self.triangles = np.concatenate(triangles).astype(np.float32)  # (F, 3, 3)
        self.corner_uv = np.concatenate(corner_uv).astype(np.float32)  # (F, 3, 2)
        self.face_instance = np.concatenate(face_instance)  # (F,)
        self.face_material = np.concatenate(face_material).astype(np.int32)  # (F,)
        self.material_colour = np.asarray(colours, dtype=np.float32).reshape(-1, 3)  # (M, 3)
        self.material_texture = np.asarray(texture_of_material, dtype=np.int32)  # (M,)
        self.textures = textures
        lights = np.zeros((0, 3)) if point_lights is None else np.asarray(point_lights, dtype=np.float64)
        if lights.ndim != 2 or lights.shape[1] != 3:
            raise ValueError(f"RenderScene.point_lights: expected [P, 3], got {lights.shape}")
        self.point_lights = lights
        self._embree: rtcore_scene.EmbreeScene | None = None

    @property
    def num_faces(self) -> int:
        """Number of triangles in the scene."""
        return int(len(self.triangles))

    def bounds(self) -> np.ndarray:
        """Axis-aligned bounds ``[2, 3]`` of all triangles."""
        flat = self.triangles.reshape(-1, 3)
        return np.stack([flat.min(axis=0), flat.max(axis=0)]).astype(np.float64)

    def _scene(self) -> rtcore_scene.EmbreeScene:
        if self._embree is None:
            scene = rtcore_scene.EmbreeScene()
            mesh_construction.TriangleMesh(scene, self.triangles)
            self._embree = scene
        return self._embree

    def intersect(
        self, origins: np.ndarray, directions: np.ndarray, *, t_max: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        """First hit of each ray.

        Args:
            origins: ``[R, 3]`` ray origins (world).
            directions: ``[R, 3]`` ray directions (need not be unit length; ``t`` is in their units).
            t_max: ``[R]`` optional far limits.

        Returns:
            ``t`` [R] float64 (inf on a miss), ``face`` [R] int64 (-1 on a miss), ``u``, ``v`` [R]
            barycentrics of vertices 1 and 2, ``normal`` [R, 3] unnormalised geometric normal.
        """
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        if len(o) == 0:
            empty = np.zeros(0)
            return {
                "t": empty,
                "face": empty.astype(np.int64),
                "u": empty,
                "v": empty,
                "normal": np.zeros((0, 3)),
            }
        kwargs = {} if t_max is None else {"dists": np.ascontiguousarray(t_max, dtype=np.float32)}
        hit = self._scene().run(o, d, output=1, **kwargs)
        face = hit["primID"].astype(np.int64)
        t = hit["tfar"].astype(np.float64)
        missed = (face < 0) | (t > _MISS_T)
        face[missed] = -1
        t[missed] = np.inf
        return {"t": t, "face": face, "u": hit["u"], "v": hit["v"], "normal": hit["Ng"]}

    def occluded(self, origins: np.ndarray, directions: np.ndarray, t_max: np.ndarray) -> np.ndarray:
        """``[R]`` bool: whether anything lies on each ray before ``t_max``."""
        if len(origins) == 0:
            return np.zeros(0, bool)
        hit = self.intersect(origins, directions, t_max=t_max)
        return hit["face"] >= 0

    def albedo(self, face: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``[R, 3]`` float albedo at hits given by face index and barycentrics."""
        material = self.face_material[face]
        albedo = self.material_colour[material].astype(np.float64)  # (R, 3)
        texture_idx = self.material_texture[material]
        for tex_id in np.unique(texture_idx[texture_idx >= 0]):
            sel = np.nonzero(texture_idx == tex_id)[0]
            w = np.stack([1.0 - u[sel] - v[sel], u[sel], v[sel]], axis=1)  # (r, 3)
            uv = np.einsum("rk,rkc->rc", w, self.corner_uv[face[sel]])  # (r, 2)
            tex = self.textures[tex_id]
            h, w_px = tex.shape[:2]
            frac = uv - np.floor(uv)  # wrap (textures repeat)
            col = np.minimum((frac[:, 0] * w_px).astype(np.int64), w_px - 1)
            row = np.minimum(((1.0 - frac[:, 1]) * h).astype(np.int64), h - 1)  # OBJ v points up
            albedo[sel] = tex[row, col] / 255.0
        return albedo


def invert_pose(cam_from_world: np.ndarray) -> np.ndarray:
    """``world_from_cam`` of a rigid ``cam_from_world`` (numpy wrapper of ``invert_rigid``).

    Shapes:
        [4, 4] -> [4, 4].
    """
    return invert_rigid(torch.as_tensor(np.asarray(cam_from_world, dtype=np.float64))).numpy()


def pixel_rays(
    K: np.ndarray, world_from_cam: np.ndarray, height: int, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """World rays through pixel centres, with camera-frame z of each direction equal to 1.

    Shapes:
        K [3, 3], world_from_cam [4, 4] -> origins [H*W, 3], directions [H*W, 3] (row-major pixels).
    """
    o, d = camera_rays(
        torch.as_tensor(np.asarray(K, dtype=np.float64)),
        torch.as_tensor(np.asarray(world_from_cam, dtype=np.float64)),
        height,
        width,
    )  # [H, W, 3] each
    return o.reshape(-1, 3).numpy(), d.reshape(-1, 3).numpy()  # (H*W, 3)


def _shade(
    scene: RenderScene,
    hit: dict[str, np.ndarray],
    origins: np.ndarray,
    directions: np.ndarray,
    config: RenderConfig,
) -> np.ndarray:
    """Lambertian + ambient radiance ``[R, 3]`` for rays that hit something."""
    albedo = scene.albedo(hit["face"], hit["u"], hit["v"])
    normal = hit["normal"].astype(np.float64)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    # Single-sided walls and models with arbitrary winding: always light the side we see.
    flip = np.einsum("rc,rc->r", normal, directions) > 0
    normal[flip] *= -1.0
    light_dir = np.asarray(config.light_dir_world, dtype=np.float64)
    light_dir /= np.linalg.norm(light_dir)
    light = config.ambient + config.directional_strength * np.clip(normal @ light_dir, 0.0, None)
    points = origins + hit["t"][:, None] * directions
    for light_pos in scene.point_lights:
        to_light = light_pos - points  # (R, 3)
        dist = np.linalg.norm(to_light, axis=1)
        unit = to_light / np.maximum(dist, 1e-9)[:, None]
        lambert = np.clip(np.einsum("rc,rc->r", normal, unit), 0.0, None)
        falloff = 1.0 / (1.0 + (dist / config.point_falloff_m) ** 2)
        if config.shadows:
            lit = lambert > 0
            start = points[lit] + 1e-3 * normal[lit]  # lift off the surface to avoid self-hits
            blocked = scene.occluded(start, unit[lit], dist[lit] - 2e-3)
            lambert[np.nonzero(lit)[0][blocked]] = 0.0
        light = light + config.point_strength * lambert * falloff
    return albedo * light[:, None]


def render_rays(
    scene: RenderScene, origins: np.ndarray, directions: np.ndarray, config: RenderConfig
) -> dict[str, np.ndarray]:
    """Render arbitrary rays: radiance of the first hit, the first L hit parameters, instance ids.

    Args:
        scene: the compiled scene.
        origins: ``[R, 3]`` world ray origins.
        directions: ``[R, 3]`` world ray directions (the hit parameter ``t`` is in their units).
        config: render settings.

    Returns:
        ``rgb`` [R, 3] float in [0, 1], ``layers`` [L, R] float64 (0 = no surface),
        ``instance`` [R] int32 (-1 = none).
    """
    num_rays = len(origins)
    layers = np.zeros((config.ldi_layers, num_rays))
    rgb = np.tile(np.asarray(config.background_rgb, dtype=np.float64), (num_rays, 1))
    instance = np.full(num_rays, -1, np.int32)
    first = scene.intersect(origins, directions)
    hit = first["face"] >= 0
    layers[0, hit] = first["t"][hit]
    instance[hit] = scene.face_instance[first["face"][hit]]
    if hit.any():
        sub = {k: v[hit] for k, v in first.items()}
        rgb[hit] = _shade(scene, sub, origins[hit], directions[hit], config)
    alive = np.nonzero(hit)[0]
    t_acc = first["t"][hit]
    for layer in range(1, config.ldi_layers):
        if len(alive) == 0:
            break
        t_start = t_acc + config.restart_eps
        nxt = scene.intersect(origins[alive] + t_start[:, None] * directions[alive], directions[alive])
        found = nxt["face"] >= 0
        alive, t_acc = alive[found], t_start[found] + nxt["t"][found]
        layers[layer, alive] = t_acc
    return {"rgb": np.clip(rgb, 0.0, 1.0), "layers": layers, "instance": instance}


def render_view(
    scene: RenderScene,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    *,
    height: int,
    width: int,
    config: RenderConfig,
) -> RenderOutput:
    """Render one pinhole view (OpenCV camera, integer pixel centres).

    Args:
        scene: the compiled scene (world frame, metres).
        K: ``[3, 3]`` intrinsics in pixels.
        cam_from_world: ``[4, 4]`` world-to-camera rigid transform (OpenCV axes).
        height: image height in pixels.
        width: image width in pixels.
        config: render settings.

    Returns:
        The view's RGB, z-depth, LDI and instance ids.

    Shapes:
        K [3, 3], cam_from_world [4, 4] -> rgb [H, W, 3], depth [H, W], ldi [L, H, W], instance [H, W].
    """
    K = np.asarray(K, dtype=np.float64)
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    validate_intrinsics(K, field="K")
    validate_cam_from_world(cam_from_world, field="cam_from_world")
    origins, directions = pixel_rays(K, invert_pose(cam_from_world), height, width)
    out = render_rays(scene, origins, directions, config)
    ldi = out["layers"].reshape(config.ldi_layers, height, width).astype(np.float32)  # (L, H, W)
    rgb = np.round(out["rgb"] * 255.0).astype(np.uint8).reshape(height, width, 3)  # (H, W, 3)
    return RenderOutput(
        rgb=rgb,
        depth=ldi[0].copy(),
        ldi=ldi,
        instance=out["instance"].reshape(height, width),
    )
