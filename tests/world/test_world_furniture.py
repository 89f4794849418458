"""Sweet Home 3D catalogue reader and model loader, on a synthetic .sh3f and (if installed) the real one."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from z3d.world.furniture import (
    FurnitureLibrary,
    load_mesh_npz,
    parse_properties,
    read_catalogue,
    resolve_furniture_root,
    save_mesh_npz,
)
from z3d.world.layout import LayoutConfig, classify
from z3d.world.primitives import ProceduralLibrary

CATALOGUE = """# PluginFurnitureCatalog.properties
license=Creative Commons Attribution 3.0 \\u00a9 Tester
id#1=Test#chest
name#1=Chest \\u20ac
category#1=Bedroom
model#1=/test/chest/chest.obj
width#1=100
depth#1=50
height#1=80
dropOnTopElevation#1=75
creator#1=Jane \\
    Doe
doorOrWindow#1=false

id#2=Test#door
name#2=Door
category#2=Doors and windows
model#2=/test/chest/chest.obj
width#2=90
depth#2=10
height#2=200
modelRotation#2=0 0 1 0 1 0 -1 0 0
doorOrWindow#2=true
"""

# A 2 x 1 x 4 (x, y, z) block in arbitrary units, Y-up, with a small marker cube on its +Z face
# (the Sweet Home 3D front); the main block is textured, the marker uses a flat colour.
_BLOCK = [(-1, 0, -2), (1, 0, -2), (1, 1, -2), (-1, 1, -2), (-1, 0, 2), (1, 0, 2), (1, 1, 2), (-1, 1, 2)]
_MARKER = [
    (-0.1, 0.4, 2),
    (0.1, 0.4, 2),
    (0.1, 0.6, 2),
    (-0.1, 0.6, 2),
    (-0.1, 0.4, 2.5),
    (0.1, 0.4, 2.5),
    (0.1, 0.6, 2.5),
    (-0.1, 0.6, 2.5),
]
_QUADS = [(1, 2, 3, 4), (5, 8, 7, 6), (1, 5, 6, 2), (2, 6, 7, 3), (3, 7, 8, 4), (5, 1, 4, 8)]


def _obj_text() -> str:
    lines = ["mtllib chest.mtl"]
    lines += [f"v {x} {y} {z}" for x, y, z in _BLOCK + _MARKER]
    lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1", "usemtl wood"]
    lines += [f"f {a}/1 {b}/2 {c}/3 {d}/4" for a, b, c, d in _QUADS]
    lines += ["usemtl red"] + [f"f {a + 8} {b + 8} {c + 8} {d + 8}" for a, b, c, d in _QUADS]
    return "\n".join(lines) + "\n"


def _write_sh3f(path: Path) -> Path:
    png = io.BytesIO()
    Image.fromarray(np.full((8, 8, 3), (10, 200, 30), np.uint8)).save(png, format="PNG")
    mtl = "newmtl wood\nKd 0.5 0.5 0.5\nmap_Kd wood.png\n\nnewmtl red\nKd 1 0 0\n"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("PluginFurnitureCatalog.properties", CATALOGUE.encode("latin-1"))
        z.writestr("test/chest/chest.obj", _obj_text())
        z.writestr("test/chest/chest.mtl", mtl)
        z.writestr("test/chest/wood.png", png.getvalue())
    return path


@pytest.fixture
def fake_root(tmp_path: Path) -> Path:
    root = tmp_path / "furniture"
    root.mkdir()
    _write_sh3f(root / "Fake.sh3f")
    return root


def test_parse_properties_escapes_and_continuations() -> None:
    props = parse_properties("# c\n! c\na=1\nb = two words\nc=x\\\n   y\nd:\\u00e9\\t\ne\n")
    assert props == {"a": "1", "b": "two words", "c": "xy", "d": "é\t", "e": ""}


def test_read_catalogue(fake_root: Path) -> None:
    chest, door = read_catalogue(fake_root / "Fake.sh3f")
    assert chest.name == "Chest €" and chest.creator == "Jane Doe" and chest.licence.endswith("© Tester")
    assert (chest.width, chest.depth, chest.height) == pytest.approx((1.0, 0.5, 0.8))
    assert chest.drop_on_top == pytest.approx(0.75) and chest.support_height == pytest.approx(0.75)
    assert chest.model == "test/chest/chest.obj" and chest.collection == "Fake"
    assert door.door_or_window and door.model_rotation == (0, 0, 1, 0, 1, 0, -1, 0, 0)
    assert classify(door, LayoutConfig()) == "skip"
    assert classify(chest, LayoutConfig()) == "floor"


def test_model_to_asset_frame_and_cache(fake_root: Path, tmp_path: Path) -> None:
    """Scaled to the catalogue box, z-up, base at 0, front (+Z in the model) towards -y."""
    cache = tmp_path / "cache"
    lib = FurnitureLibrary(fake_root, cache_dir=cache)
    chest = lib.items[0]
    mesh = lib.mesh(chest)
    lo, hi = mesh.bounds()
    np.testing.assert_allclose(hi - lo, [1.0, 0.5, 0.8], atol=1e-6)
    np.testing.assert_allclose([lo[0] + hi[0], lo[1] + hi[1], lo[2]], 0.0, atol=1e-6)
    red = mesh.face_material == [k for k, m in enumerate(mesh.materials) if m.texture is None][0]
    marker = mesh.vertices[np.unique(mesh.faces[red])]
    assert marker[:, 1].max() < lo[1] + 0.12 * 0.5, "the front marker must face -y"
    textured = [m for m in mesh.materials if m.texture is not None]
    assert len(textured) == 1 and tuple(textured[0].texture[0, 0]) == (10, 200, 30)
    cached = list(cache.rglob("*.npz"))
    assert len(cached) == 1
    again = FurnitureLibrary(fake_root, cache_dir=cache).mesh(chest)  # from the disk cache
    np.testing.assert_allclose(again.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(again.faces, mesh.faces)


def test_model_rotation_is_applied(fake_root: Path, tmp_path: Path) -> None:
    """The door item rotates the block 90 degrees about Y: its long axis must still fit the box."""
    lib = FurnitureLibrary(fake_root, cache_dir=tmp_path / "cache")
    door = lib.items[1]
    mesh = lib.mesh(door)
    lo, hi = mesh.bounds()
    np.testing.assert_allclose(hi - lo, [0.9, 0.1, 2.0], atol=1e-6)
    red = mesh.face_material == [k for k, m in enumerate(mesh.materials) if m.texture is None][0]
    marker = mesh.vertices[np.unique(mesh.faces[red])]
    # R maps the model's +Z marker to +X (row-major [[0,0,1],[0,1,0],[-1,0,0]] applied to (0,0,1)).
    assert marker[:, 0].min() > hi[0] - 0.2 * 0.9


def test_npz_roundtrip(tmp_path: Path) -> None:
    lib = ProceduralLibrary(seed=1)
    mesh = lib.mesh(next(it for it in lib.items if it.name == "Bookcase"))
    save_mesh_npz(tmp_path / "m.npz", mesh)
    back = load_mesh_npz(tmp_path / "m.npz")
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-6)
    assert [m.texture is None for m in back.materials] == [m.texture is None for m in mesh.materials]


def test_resolve_root_and_env(monkeypatch: pytest.MonkeyPatch, fake_root: Path, tmp_path: Path) -> None:
    monkeypatch.setenv("Z3D_FURNITURE_DIR", "")
    assert resolve_furniture_root("auto") is None
    monkeypatch.setenv("Z3D_FURNITURE_DIR", str(fake_root))
    assert resolve_furniture_root("auto") == fake_root
    assert resolve_furniture_root(None) is None
    assert resolve_furniture_root(tmp_path / "empty") is None


def test_raises(tmp_path: Path, fake_root: Path) -> None:
    with pytest.raises(FileNotFoundError, match="missing.sh3f"):
        read_catalogue(tmp_path / "missing.sh3f")
    (tmp_path / "bad.sh3f").write_text("not a zip")
    with pytest.raises(ValueError, match="bad.sh3f"):
        read_catalogue(tmp_path / "bad.sh3f")
    broken = tmp_path / "broken.sh3f"
    with zipfile.ZipFile(broken, "w") as z:
        z.writestr("PluginFurnitureCatalog.properties", "name#1=X\nmodel#1=/a.obj\nwidth#1=wide\n")
    with pytest.raises(ValueError, match="width#1"):
        read_catalogue(broken)
    with pytest.raises(FileNotFoundError, match="Nope"):
        FurnitureLibrary(fake_root, collections=("Nope",))


def test_real_catalogue_items_load(furniture_root: Path, tmp_path: Path) -> None:
    """A handful of real Sweet Home 3D models load into the asset frame at catalogue size."""
    lib = FurnitureLibrary(
        furniture_root, collections=("KatorLegaz", "BlendSwap-CC-0"), cache_dir=tmp_path / "cache"
    )
    assert len(lib.items) > 200
    usable = [it for it in lib.items if classify(it, LayoutConfig()) != "skip"]
    rng = np.random.default_rng(0)
    for item in [usable[k] for k in rng.choice(len(usable), size=5, replace=False)]:
        mesh = lib.mesh(item)
        lo, hi = mesh.bounds()
        np.testing.assert_allclose(hi - lo, [item.width, item.depth, item.height], rtol=1e-4, atol=1e-4)
        assert abs(lo[2]) < 1e-4 and mesh.num_faces > 10
        assert item.creator and item.licence
