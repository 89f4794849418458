"""Textured triangle meshes for the toy world: one small container and a few primitives.

Every asset of the toy world (room shells, Sweet Home 3D furniture, fallback primitives, the
samurai monastery) is converted into a :class:`TexturedMesh`, the only thing the renderer
reads. Coordinates are metres in the world frame (z up) unless a docstring says otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class Material:
    """Surface appearance: a flat colour, optionally replaced by an image texture.

    Attributes:
        colour: ``[3]`` float RGB in ``[0, 1]`` (used where there is no texture).
        texture: ``[h, w, 3]`` uint8 RGB image sampled with wrapping UVs, or ``None``.
    """

    colour: np.ndarray
    texture: np.ndarray | None = None

    def __post_init__(self) -> None:
        colour = np.asarray(self.colour, dtype=np.float64).reshape(-1)
        if colour.shape != (3,) or not np.all(np.isfinite(colour)):
            raise ValueError(f"Material.colour: expected 3 finite values, got {self.colour!r}")
        object.__setattr__(self, "colour", np.clip(colour, 0.0, 1.0))
        if self.texture is not None:
            tex = np.asarray(self.texture)
            if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8 or min(tex.shape[:2]) < 1:
                raise ValueError(f"Material.texture: expected [h, w, 3] uint8, got {tex.shape} {tex.dtype}")
            object.__setattr__(self, "texture", np.ascontiguousarray(tex))


@dataclass(frozen=True, kw_only=True)
class TexturedMesh:
    """A triangle mesh whose faces each point at one material.

    Attributes:
        vertices: ``[V, 3]`` float64 positions.
        faces: ``[F, 3]`` int64 vertex indices.
        uv: ``[V, 2]`` float32 texture coordinates (OBJ convention: v points up the image).
        face_material: ``[F]`` int32 index into ``materials``.
        materials: the materials the faces use.

    Shapes: V vertices, F faces.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_material: np.ndarray
    materials: tuple[Material, ...]

    def __post_init__(self) -> None:
        vertices = np.asarray(self.vertices, dtype=np.float64)
        faces = np.asarray(self.faces, dtype=np.int64)
        uv = np.asarray(self.uv, dtype=np.float32)
        face_material = np.asarray(self.face_material, dtype=np.int32)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.all(np.isfinite(vertices)):
            raise ValueError(f"TexturedMesh.vertices: expected finite [V, 3], got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"TexturedMesh.faces: expected [F, 3], got {faces.shape}")
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise ValueError("TexturedMesh.faces: vertex index out of range")
        if uv.shape != (len(vertices), 2):
            raise ValueError(f"TexturedMesh.uv: expected [{len(vertices)}, 2], got {uv.shape}")
        if face_material.shape != (len(faces),):
            raise ValueError(
                f"TexturedMesh.face_material: expected [{len(faces)}], got {face_material.shape}"
            )
        if face_material.size and (face_material.min() < 0 or face_material.max() >= len(self.materials)):
            raise ValueError("TexturedMesh.face_material: material index out of range")
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)
        object.__setattr__(self, "uv", uv)
        object.__setattr__(self, "face_material", face_material)
        object.__setattr__(self, "materials", tuple(self.materials))

    @property
    def num_faces(self) -> int:
        """Number of triangles."""
        return int(len(self.faces))

    def bounds(self) -> np.ndarray:
        """Axis-aligned bounds ``[2, 3]`` (min row, max row)."""
        if len(self.vertices) == 0:
            return np.zeros((2, 3))
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def transformed(self, world_from_local: np.ndarray) -> TexturedMesh:
        """Return the mesh with a 4x4 affine transform applied to its vertices."""
        T = np.asarray(world_from_local, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"world_from_local: expected [4, 4], got {T.shape}")
        vertices = self.vertices @ T[:3, :3].T + T[:3, 3]
        faces = self.faces
        if np.linalg.det(T[:3, :3]) < 0:
            faces = faces[:, ::-1]  # keep the winding (and so the normals) outward after a mirror
        return TexturedMesh(
            vertices=vertices,
            faces=faces,
            uv=self.uv,
            face_material=self.face_material,
            materials=self.materials,
        )


def concatenate(meshes: Sequence[TexturedMesh]) -> TexturedMesh:
    """Join meshes into one, keeping every face's material."""
    if not meshes:
        return TexturedMesh(
            vertices=np.zeros((0, 3)),
            faces=np.zeros((0, 3), np.int64),
            uv=np.zeros((0, 2), np.float32),
            face_material=np.zeros((0,), np.int32),
            materials=(),
        )
    vertex_offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    material_offsets = np.cumsum([0] + [len(m.materials) for m in meshes[:-1]])
    return TexturedMesh(
        vertices=np.concatenate([m.vertices for m in meshes]),  # (sum V, 3)
        faces=np.concatenate([m.faces + o for m, o in zip(meshes, vertex_offsets)]),  # (sum F, 3)
        uv=np.concatenate([m.uv for m in meshes]),  # (sum V, 2)
        face_material=np.concatenate([m.face_material + o for m, o in zip(meshes, material_offsets)]),
        materials=tuple(mat for m in meshes for mat in m.materials),
    )


def translation(offset: Sequence[float]) -> np.ndarray:
    """A 4x4 translation matrix."""
    T = np.eye(4)
    T[:3, 3] = offset
    return T


def yaw_transform(yaw: float, offset: Sequence[float]) -> np.ndarray:
    """A 4x4 rigid transform: rotation by ``yaw`` radians about +z, then a translation."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = translation(offset)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def quad_mesh(
    corners: np.ndarray, material: Material, *, uv_scale_m: float = 1.0, uv_offset: Sequence[float] = (0, 0)
) -> TexturedMesh:
    """A planar quad as two triangles, with UVs in metres along its two edges.

    Args:
        corners: ``[4, 3]`` corners in order (c0, c1, c2, c3) around the quad; the normal of
            the winding is ``(c1 - c0) x (c3 - c0)``.
        material: material of both triangles.
        uv_scale_m: metres covered by one texture repeat.
        uv_offset: UV offset (in repeats) so neighbouring quads do not look identical.

    Returns:
        The quad; its UV u runs along ``c0 -> c1`` and v along ``c0 -> c3``.
    """
    corners = np.asarray(corners, dtype=np.float64)
    if corners.shape != (4, 3):
        raise ValueError(f"corners: expected [4, 3], got {corners.shape}")
    len_u = np.linalg.norm(corners[1] - corners[0])
    len_v = np.linalg.norm(corners[3] - corners[0])
    uv = np.array([[0, 0], [len_u, 0], [len_u, len_v], [0, len_v]]) / uv_scale_m + np.asarray(uv_offset)
    return TexturedMesh(
        vertices=corners,
        faces=np.array([[0, 1, 2], [0, 2, 3]]),
        uv=uv,
        face_material=np.zeros(2, np.int32),
        materials=(material,),
    )


def box_mesh(size: Sequence[float], centre: Sequence[float], material: Material) -> TexturedMesh:
    """An axis-aligned box with outward-facing triangles and UVs in metres.

    Args:
        size: ``(sx, sy, sz)`` edge lengths.
        centre: ``(cx, cy, cz)`` box centre.
        material: material of every face.
    """
    half = np.asarray(size, dtype=np.float64) / 2.0
    c = np.asarray(centre, dtype=np.float64)
    quads = []
    for axis in range(3):
        u_axis, v_axis = [(1, 2), (2, 0), (0, 1)][axis]
        for sign in (-1.0, 1.0):
            corners = np.zeros((4, 3))
            corners[:, axis] = sign * half[axis]
            for k, (su, sv) in enumerate([(-1, -1), (1, -1), (1, 1), (-1, 1)]):
                corners[k, u_axis] = su * half[u_axis]
                corners[k, v_axis] = sv * half[v_axis]
            if sign < 0:
                corners = corners[::-1]  # flip the winding so the normal points outward
            quads.append(quad_mesh(corners + c, material))
    return concatenate(quads)


def cylinder_mesh(
    radius: float, height: float, centre_bottom: Sequence[float], material: Material, *, segments: int = 16
) -> TexturedMesh:
    """A closed z-aligned cylinder standing on ``centre_bottom``."""
    if radius <= 0 or height <= 0 or segments < 3:
        raise ValueError(f"cylinder_mesh: radius, height > 0 and segments >= 3 (got {radius}, {height})")
    angles = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)  # (n, 2)
    bottom = np.concatenate([ring, np.zeros((segments, 1))], axis=1)
    top = np.concatenate([ring, np.full((segments, 1), height)], axis=1)
    centres = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, height]])
    vertices = np.concatenate([bottom, top, centres]) + np.asarray(centre_bottom, dtype=np.float64)
    idx = np.arange(segments)
    nxt = (idx + 1) % segments
    side = np.concatenate(
        [np.stack([idx, nxt, nxt + segments], 1), np.stack([idx, nxt + segments, idx + segments], 1)]
    )
    cap_bottom = np.stack([np.full(segments, 2 * segments), nxt, idx], 1)
    cap_top = np.stack([np.full(segments, 2 * segments + 1), idx + segments, nxt + segments], 1)
    faces = np.concatenate([side, cap_bottom, cap_top])  # (4n, 3)
    uv = np.concatenate(
        [
            np.stack([angles * radius, np.zeros(segments)], 1),
            np.stack([angles * radius, np.full(segments, height)], 1),
            np.zeros((2, 2)),
        ]
    )
    return TexturedMesh(
        vertices=vertices,
        faces=faces,
        uv=uv,
        face_material=np.zeros(len(faces), np.int32),
        materials=(material,),
    )
