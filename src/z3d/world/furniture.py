"""Sweet Home 3D furniture: catalogue reader, model loader and on-disk model cache.

Debian's ``sweethome3d-furniture`` ships zip files ``/usr/share/sweethome3d/furniture/*.sh3f``;
each holds OBJ/MTL models and ``PluginFurnitureCatalog.properties`` with keys ``name#N``,
``category#N``, ``model#N``, ``width#N`` / ``depth#N`` / ``height#N`` (cm), ``elevation#N``,
``dropOnTopElevation#N`` (cm above the piece's base), ``modelRotation#N`` (3x3 row-major),
``doorOrWindow#N`` and ``creator#N``; the header has ``license=``.

Models are Y-up with their front towards +Z, in arbitrary units. A loaded model is brought
into the *asset frame* used by the layout: apply ``modelRotation``, scale the bounding box to
the catalogue width (x), height (y) and depth (z), then turn Y-up into z-up, so that in the
asset frame x spans the width, y the depth, the front faces -y, z is up, the footprint is
centred on the origin and the base sits at z = 0.

Models are extracted lazily (only the files under the model's folder) and cached as ``.npz``
under ``$Z3D_CACHE/furniture`` (default ``~/.cache/z3d/furniture``).
"""

from __future__ import annotations

import io
import os
import re
import zipfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from z3d.utils.io import atomic_path
from z3d.world.mesh import Material, TexturedMesh

DEFAULT_FURNITURE_DIR = Path("/usr/share/sweethome3d/furniture")
FURNITURE_ENV = "Z3D_FURNITURE_DIR"
CACHE_ENV = "Z3D_CACHE"
# Bump when the conversion to the asset frame changes, so stale cache entries are not reused.
CACHE_VERSION = 1
MAX_TEXTURE_SIDE = 256

_CATALOGUE_FILE = "PluginFurnitureCatalog.properties"
_ESCAPES = {"t": "\t", "n": "\n", "r": "\r", "f": "\f"}
# Y-up (x, y, z) -> z-up (x, -z, y): a proper rotation (+90 deg about x); the model's +Z front
# becomes -y in the asset frame.
_ZUP_FROM_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True, kw_only=True)
class CatalogItem:
    """One piece of furniture as the catalogue describes it (sizes in metres).

    Attributes:
        collection: catalogue file stem (``"Scopia"``, ``"KatorLegaz"``, ...) or ``"procedural"``.
        item_id: the catalogue's ``id#N`` (unique per collection).
        name: display name.
        category: catalogue category (``"Living room"``, ``"Kitchen"``, ...).
        model: path of the OBJ inside the zip, or ``None`` for procedural items.
        width: size along the asset x axis.
        depth: size along the asset y axis (front to back).
        height: size along z.
        elevation: height of the base above the floor.
        drop_on_top: height above the base where other items can stand, ``None`` if unset.
        model_rotation: row-major 3x3 rotation applied to the raw model, ``None`` = identity.
        creator: who made the model.
        licence: the collection's licence statement.
        door_or_window: whether the catalogue marks it as a door or window.
    """

    collection: str
    item_id: str
    name: str
    category: str
    model: str | None
    width: float
    depth: float
    height: float
    elevation: float = 0.0
    drop_on_top: float | None = None
    model_rotation: tuple[float, ...] | None = None
    creator: str = ""
    licence: str = ""
    door_or_window: bool = False

    @property
    def key(self) -> str:
        """A file-name-safe unique key: collection plus item id."""
        return re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{self.collection}__{self.item_id}")

    @property
    def support_height(self) -> float:
        """Height above the floor of the surface small items are put on."""
        top = self.drop_on_top if self.drop_on_top is not None and self.drop_on_top > 0 else self.height
        return self.elevation + top


def _unescape(value: str) -> str:
    """Decode Java properties escapes (``\\uXXXX``, ``\\t``, ``\\:``...)."""
    out, k = [], 0
    while k < len(value):
        ch = value[k]
        if ch != "\\" or k + 1 == len(value):
            out.append(ch)
            k += 1
            continue
        nxt = value[k + 1]
        if nxt == "u" and re.fullmatch(r"[0-9a-fA-F]{4}", value[k + 2 : k + 6] or ""):
            out.append(chr(int(value[k + 2 : k + 6], 16)))
            k += 6
        else:
            out.append(_ESCAPES.get(nxt, nxt))
            k += 2
    return "".join(out)


def parse_properties(text: str) -> dict[str, str]:
    """Parse a Java ``.properties`` document (comments, continuations, escapes)."""
    props: dict[str, str] = {}
    logical: list[str] = []
    pending = ""
    for raw in text.splitlines():
        line = pending + (raw.lstrip() if pending else raw)
        stripped = line.lstrip()
        if not pending and (not stripped or stripped[0] in "#!"):
            continue
        trailing = len(line) - len(line.rstrip("\\"))
        if trailing % 2 == 1:  # odd number of backslashes: the line continues
            pending = line[:-1]
            continue
        pending = ""
        logical.append(stripped)
    for line in logical:
        match = re.match(r"(?:\\.|[^=:\s\\])+", line)
        if match is None:
            continue
        rest = line[match.end() :].lstrip()
        if rest[:1] in ("=", ":"):
            rest = rest[1:].lstrip()  # "key = value", "key: value" and "key value" are all valid
        props[_unescape(match.group(0))] = _unescape(rest)
    return props


def _float(props: dict[str, str], key: str, default: float | None = None) -> float | None:
    value = props.get(key, "").strip()
    if not value:
        return default
    try:
        return float(value)
    except ValueError:
        raise ValueError(f"{_CATALOGUE_FILE}: {key}: not a number: {value!r}") from None


def read_catalogue(sh3f_path: Path) -> list[CatalogItem]:
    """Read the items of one ``.sh3f`` furniture library.

    Args:
        sh3f_path: the zip file.

    Returns:
        Its items, in catalogue order.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a zip, no catalogue, or a malformed field (naming file and key).
    """
    sh3f_path = Path(sh3f_path)
    if not sh3f_path.is_file():
        raise FileNotFoundError(f"furniture library {sh3f_path}: no such file")
    try:
        with zipfile.ZipFile(sh3f_path) as archive:
            text = archive.read(_CATALOGUE_FILE).decode("latin-1")
    except (zipfile.BadZipFile, KeyError) as err:
        raise ValueError(f"{sh3f_path}: not a furniture library with {_CATALOGUE_FILE} ({err})") from None
    props = parse_properties(text)
    licence = props.get("license", "")
    indices = sorted(int(k.split("#")[1]) for k in props if re.fullmatch(r"name#\d+", k))
    items = []
    for n in indices:
        try:
            rotation = props.get(f"modelRotation#{n}")
            rot = tuple(float(x) for x in rotation.split()) if rotation else None
            if rot is not None and len(rot) != 9:
                raise ValueError(f"modelRotation#{n}: expected 9 numbers, got {rotation!r}")
            drop = _float(props, f"dropOnTopElevation#{n}")
            items.append(
                CatalogItem(
                    collection=sh3f_path.stem,
                    item_id=props.get(f"id#{n}", f"{sh3f_path.stem}#{n}"),
                    name=props[f"name#{n}"],
                    category=props.get(f"category#{n}", ""),
                    model=props[f"model#{n}"].lstrip("/"),
                    width=_float(props, f"width#{n}") / 100.0,
                    depth=_float(props, f"depth#{n}") / 100.0,
                    height=_float(props, f"height#{n}") / 100.0,
                    elevation=_float(props, f"elevation#{n}", 0.0) / 100.0,
                    drop_on_top=None if drop is None or drop < 0 else drop / 100.0,
                    model_rotation=rot,
                    creator=props.get(f"creator#{n}", ""),
                    licence=licence,
                    door_or_window=props.get(f"doorOrWindow#{n}", "false").strip() == "true",
                )
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{sh3f_path}: item #{n}: {err}") from None
    return items


def resolve_furniture_root(root: Path | str | None = "auto") -> Path | None:
    """Where the furniture libraries are, or ``None`` to use procedural primitives.

    ``"auto"`` reads ``$Z3D_FURNITURE_DIR`` (an empty value forces the fallback) and otherwise
    uses :data:`DEFAULT_FURNITURE_DIR` when it holds ``.sh3f`` files.
    """
    if root is None:
        return None
    if root == "auto":
        env = os.environ.get(FURNITURE_ENV)
        if env is not None:
            root = env.strip() or None
            if root is None:
                return None
        else:
            root = DEFAULT_FURNITURE_DIR
    path = Path(root)
    return path if path.is_dir() and any(path.glob("*.sh3f")) else None


def default_cache_dir() -> Path:
    """``$Z3D_CACHE/furniture`` or ``~/.cache/z3d/furniture``."""
    base = os.environ.get(CACHE_ENV)
    return (Path(base) if base else Path.home() / ".cache" / "z3d") / "furniture"


def _material_from_trimesh(material: object) -> Material:
    """Our material from a trimesh Simple/PBR material (texture downsampled, alpha dropped)."""
    from PIL import Image

    colour = getattr(material, "main_color", None)
    colour = np.array([180, 180, 180]) if colour is None else np.asarray(colour)[:3]
    image = getattr(material, "image", None)
    if image is None:
        image = getattr(material, "baseColorTexture", None)
    texture = None
    if image is not None:
        image = image.convert("RGB")
        scale = MAX_TEXTURE_SIDE / max(image.size)
        if scale < 1.0:
            size = (max(1, round(image.width * scale)), max(1, round(image.height * scale)))
            image = image.resize(size, Image.BILINEAR)
        texture = np.asarray(image, dtype=np.uint8)
        colour = texture.reshape(-1, 3).mean(axis=0)
    return Material(colour=np.asarray(colour, dtype=np.float64) / 255.0, texture=texture)


def _load_raw_model(sh3f_path: Path, model: str) -> TexturedMesh:
    """The OBJ of one catalogue item as a single mesh in its own (Y-up) frame."""
    import trimesh

    folder = model.rsplit("/", 1)[0] + "/" if "/" in model else ""
    with zipfile.ZipFile(sh3f_path) as archive:
        files = {
            n[len(folder) :]: archive.read(n)
            for n in archive.namelist()
            if n.startswith(folder) and not n.endswith("/")
        }
    obj_name = model[len(folder) :]
    if obj_name not in files:
        raise ValueError(f"{sh3f_path}: model {model!r} not in the archive")
    scene = trimesh.load(
        io.BytesIO(files[obj_name]),
        file_type="obj",
        resolver=trimesh.resolvers.ZipResolver(files),
        force="scene",
    )
    vertices, faces, uvs, face_material, materials = [], [], [], [], []
    offset = 0
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name]
        if not hasattr(geom, "faces") or len(geom.faces) == 0:
            continue
        visual = geom.visual
        uv = getattr(visual, "uv", None)
        material = getattr(visual, "material", None)
        if material is not None:
            mat = _material_from_trimesh(material)
        else:
            colours = getattr(visual, "face_colors", None)
            mean = np.asarray(colours)[:, :3].mean(axis=0) if colours is not None else np.full(3, 180.0)
            mat = Material(colour=mean / 255.0)
        if uv is None or len(uv) != len(geom.vertices):
            uv = np.zeros((len(geom.vertices), 2))
            mat = Material(colour=mat.colour)  # no UVs: the texture cannot be mapped
        vertices.append(trimesh.transform_points(np.asarray(geom.vertices, dtype=np.float64), transform))
        faces.append(np.asarray(geom.faces, dtype=np.int64) + offset)
        uvs.append(np.asarray(uv, dtype=np.float32))
        face_material.append(np.full(len(geom.faces), len(materials), np.int32))
        materials.append(mat)
        offset += len(geom.vertices)
    if not faces:
        raise ValueError(f"{sh3f_path}: model {model!r} has no triangles")
    return TexturedMesh(
        vertices=np.concatenate(vertices),
        faces=np.concatenate(faces),
        uv=np.concatenate(uvs),
        face_material=np.concatenate(face_material),
        materials=tuple(materials),
    )


def to_asset_frame(raw: TexturedMesh, item: CatalogItem) -> TexturedMesh:
    """Rotate, scale to the catalogue box and turn Y-up into the z-up asset frame (module doc)."""
    v = raw.vertices
    if item.model_rotation is not None:
        v = v @ np.asarray(item.model_rotation, dtype=np.float64).reshape(3, 3).T
    lo, hi = v.min(axis=0), v.max(axis=0)
    extent = np.maximum(hi - lo, 1e-9)
    target = np.array([item.width, item.height, item.depth])
    v = (v - (lo + hi) / 2.0) * (target / extent)  # centred, catalogue size (Y-up)
    v[:, 1] += item.height / 2.0  # base at y = 0
    v = v @ _ZUP_FROM_YUP.T
    return TexturedMesh(
        vertices=v, faces=raw.faces, uv=raw.uv, face_material=raw.face_material, materials=raw.materials
    )


def save_mesh_npz(path: Path, mesh: TexturedMesh) -> None:
    """Write a mesh (with its materials and textures) to ``path`` atomically."""
    arrays: dict[str, np.ndarray] = {
        "vertices": mesh.vertices.astype(np.float32),
        "faces": mesh.faces.astype(np.int32),
        "uv": mesh.uv.astype(np.float32),
        "face_material": mesh.face_material.astype(np.int32),
        "colours": np.array([m.colour for m in mesh.materials], dtype=np.float32).reshape(-1, 3),
    }
    tex_index = []
    for k, material in enumerate(mesh.materials):
        tex_index.append(k if material.texture is not None else -1)
        if material.texture is not None:
            arrays[f"texture_{k}"] = material.texture
    arrays["texture_index"] = np.asarray(tex_index, dtype=np.int32)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


def load_mesh_npz(path: Path) -> TexturedMesh:
    """Read a mesh written by :func:`save_mesh_npz`."""
    with np.load(path) as data:
        materials = tuple(
            Material(colour=colour, texture=data[f"texture_{k}"] if k >= 0 else None)
            for colour, k in zip(data["colours"], data["texture_index"])
        )
        return TexturedMesh(
            vertices=data["vertices"].astype(np.float64),
            faces=data["faces"].astype(np.int64),
            uv=data["uv"],
            face_material=data["face_material"],
            materials=materials,
        )


class FurnitureLibrary:
    """Catalogue items of some Sweet Home 3D collections, with cached asset-frame meshes.

    Args:
        root: folder holding the ``.sh3f`` files.
        collections: collection names (file stems) to read; ``None`` = all.
        cache_dir: where converted meshes are kept (default :func:`default_cache_dir`).
        memory_items: how many meshes to keep in memory.
    """

    def __init__(
        self,
        root: Path,
        *,
        collections: tuple[str, ...] | None = None,
        cache_dir: Path | None = None,
        memory_items: int = 64,
    ) -> None:
        self.root = Path(root)
        available = {p.stem: p for p in sorted(self.root.glob("*.sh3f"))}
        names = tuple(available) if collections is None else collections
        missing = [c for c in names if c not in available]
        if missing:
            raise FileNotFoundError(
                f"furniture root {self.root}: no collection(s) {missing} (have {sorted(available)})"
            )
        self._paths = {c: available[c] for c in names}
        self.items: list[CatalogItem] = [item for c in names for item in read_catalogue(available[c])]
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self._memory: OrderedDict[str, TexturedMesh] = OrderedDict()
        self._memory_items = memory_items

    @property
    def collections(self) -> tuple[str, ...]:
        """The collections this library reads."""
        return tuple(self._paths)

    def _cache_path(self, item: CatalogItem) -> Path:
        archive = self._paths[item.collection]
        stamp = f"{archive.stat().st_size}"
        return self.cache_dir / f"v{CACHE_VERSION}" / item.collection / f"{item.key}-{stamp}.npz"

    def mesh(self, item: CatalogItem) -> TexturedMesh:
        """The item's mesh in the asset frame (from memory, the disk cache, or the zip)."""
        if item.key in self._memory:
            self._memory.move_to_end(item.key)
            return self._memory[item.key]
        if item.collection not in self._paths or item.model is None:
            raise ValueError(
                f"furniture item {item.key}: not from this library's collections {self.collections}"
            )
        path = self._cache_path(item)
        mesh = None
        if path.is_file():
            try:
                mesh = load_mesh_npz(path)
            except (OSError, ValueError, KeyError):
                mesh = None  # a damaged cache entry is rebuilt below
        if mesh is None:
            mesh = to_asset_frame(_load_raw_model(self._paths[item.collection], item.model), item)
            save_mesh_npz(path, mesh)
        self._memory[item.key] = mesh
        while len(self._memory) > self._memory_items:
            self._memory.popitem(last=False)
        return mesh
