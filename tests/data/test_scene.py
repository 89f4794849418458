"""The common scene format: round trip, validation messages, atomic writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from z3d.data import scene as scene_mod
from z3d.data.overlap import box_room_scene
from z3d.data.scene import (
    Scene,
    list_scenes,
    read_scene,
    read_scene_header,
    update_scene,
    write_scene,
)


def _full_scene(tmp_path: Path) -> Scene:
    scene = box_room_scene("room_000", num_views=6, with_ldi=True)
    N, H, W = scene.depth.shape
    scene.instance = np.arange(N * H * W, dtype=np.int32).reshape(N, H, W) % 5 - 1
    overlap = np.full((N, N), 0.25, dtype=np.float32)
    np.fill_diagonal(overlap, 1.0)
    scene.overlap = overlap
    scene.sequences = {"1to1:high": [[0, 1], [2, 3]], "2to4": [[0, 1, 2, 3, 4, 5]]}
    mesh = tmp_path / "room.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    scene.mesh_path = str(mesh)
    return scene


def test_roundtrip(tmp_path: Path) -> None:
    scene = _full_scene(tmp_path)
    scene_dir = write_scene(scene, tmp_path / "root")
    assert scene_dir == tmp_path / "root" / "train" / "room_000"
    for mmap in (True, False):
        back = read_scene(scene_dir, mmap=mmap)
        assert isinstance(back.depth, np.memmap) == mmap
        for key in ("images", "depth", "valid", "K", "cam_from_world", "ldi", "instance", "overlap"):
            np.testing.assert_array_equal(np.asarray(getattr(back, key)), getattr(scene, key), err_msg=key)
            assert getattr(back, key).dtype == getattr(scene, key).dtype, key
        assert back.sequences == scene.sequences
        assert back.meta == scene.meta
        assert (back.name, back.split, back.units, back.is_metric) == ("room_000", "train", "m", True)
        assert back.mesh_path == "room.obj" and back.mesh_file.read_text().startswith("v 0 0 0")
    assert read_scene(scene_dir, load_ldi=False).ldi is None
    header = read_scene_header(scene_dir)
    assert (header.num_views, header.height, header.width, header.num_layers) == (6, 24, 32, 2)
    doc = json.loads((scene_dir / "scene.json").read_text())
    assert doc["format_version"] == scene_mod.FORMAT_VERSION and doc["format"] == "z3d-scene"
    # A scene read from disk can be written elsewhere (its relative mesh path resolves).
    write_scene(read_scene(scene_dir), tmp_path / "copy")
    assert read_scene(tmp_path / "copy" / "train" / "room_000").mesh_file.is_file()


def test_given_valid_zeroes_depth(tmp_path: Path) -> None:
    scene = box_room_scene("room_001", num_views=3)
    valid = scene.valid.copy()
    valid[1, 5, 7] = False
    scene.valid = valid
    back = read_scene(write_scene(scene, tmp_path))
    assert back.depth[1, 5, 7] == 0 and not back.valid[1, 5, 7]
    assert back.valid.sum() == valid.sum()


def _edit_json(scene_dir: Path, edit) -> None:
    doc = json.loads((scene_dir / "scene.json").read_text())
    edit(doc)
    (scene_dir / "scene.json").write_text(json.dumps(doc))


def _nan_pose(doc: dict) -> None:
    doc["cam_from_world"][2][0][3] = float("nan")


def _reflect_pose(doc: dict) -> None:
    for row in doc["cam_from_world"][4][:3]:
        row[0] = -row[0]


def _bad_focal(doc: dict) -> None:
    doc["K"][1][0][0] = -5.0


BROKEN = {
    "missing rgb": (lambda d: (d / "rgb.npy").unlink(), FileNotFoundError, ["rgb.npy"]),
    "missing ldi": (lambda d: (d / "ldi.npy").unlink(), FileNotFoundError, ["ldi.npy"]),
    "depth shape": (
        lambda d: np.save(d / "depth.npy", np.ones((3, 24, 33), np.float32)),
        ValueError,
        ["depth.npy", "depth", "shape"],
    ),
    "depth dtype": (
        lambda d: np.save(d / "depth.npy", np.ones((3, 24, 32), np.float64)),
        ValueError,
        ["depth.npy", "dtype"],
    ),
    "depth nan": (
        lambda d: np.save(d / "depth.npy", np.full((3, 24, 32), np.nan, np.float32)),
        ValueError,
        ["depth.npy", "depth[0]", "non-finite"],
    ),
    "ldi shape": (
        lambda d: np.save(d / "ldi.npy", np.ones((3, 2, 24, 31), np.float32)),
        ValueError,
        ["ldi.npy", "ldi"],
    ),
    "nan pose": (
        lambda d: _edit_json(d, _nan_pose),
        ValueError,
        ["scene.json", "cam_from_world[2]", "finite"],
    ),
    "reflection": (
        lambda d: _edit_json(d, _reflect_pose),
        ValueError,
        ["scene.json", "cam_from_world[4]", "det"],
    ),
    "bad focal": (lambda d: _edit_json(d, _bad_focal), ValueError, ["scene.json", "K[1]", "fx"]),
    "units": (
        lambda d: _edit_json(d, lambda doc: doc.update(units="cm")),
        ValueError,
        ["scene.json", "units", "cm"],
    ),
    "version": (
        lambda d: _edit_json(d, lambda doc: doc.update(format_version=99)),
        ValueError,
        ["scene.json", "format_version"],
    ),
    "sequence index": (
        lambda d: _edit_json(d, lambda doc: doc.update(sequences={"1to1": [[0, 9]]})),
        ValueError,
        ["scene.json", "sequences['1to1'][0]"],
    ),
    "sequence key": (
        lambda d: _edit_json(d, lambda doc: doc.update(sequences={"one-to-one": [[0, 1]]})),
        ValueError,
        ["scene.json", "one-to-one"],
    ),
    "missing json": (lambda d: (d / "scene.json").unlink(), FileNotFoundError, ["scene.json"]),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_reader_rejects_broken_scene(tmp_path: Path, case: str) -> None:
    scene = box_room_scene("room_003", num_views=6 if case == "reflection" else 3, with_ldi=True)
    scene_dir = write_scene(scene, tmp_path / "scenes")
    assert read_scene(scene_dir).num_views == scene.num_views  # intact before the damage
    damage, error, words = BROKEN[case]
    damage(scene_dir)
    with pytest.raises(error) as info:
        read_scene(scene_dir)
    message = str(info.value)
    for word in words:
        assert word in message, (word, message)


def test_writer_rejects_invalid_scene_and_writes_nothing(tmp_path: Path) -> None:
    scene = box_room_scene("room_004", num_views=3)
    bad = Scene(**{**scene.__dict__, "images": scene.images.astype(np.float32)})
    with pytest.raises(ValueError, match="images: expected dtype uint8"):
        write_scene(bad, tmp_path)
    bad_units = Scene(**{**scene.__dict__, "units": "feet"})
    with pytest.raises(ValueError, match="units"):
        write_scene(bad_units, tmp_path)
    reflected = scene.cam_from_world.copy()
    reflected[1, :3, 0] *= -1
    with pytest.raises(ValueError, match=r"cam_from_world\[1\]"):
        write_scene(Scene(**{**scene.__dict__, "cam_from_world": reflected}), tmp_path)
    with pytest.raises(ValueError, match="meta: not JSON-serialisable"):
        write_scene(Scene(**{**scene.__dict__, "meta": {"scale": float("nan")}}), tmp_path)
    assert not (tmp_path / "train").exists() or not any((tmp_path / "train").iterdir())


def test_crash_mid_write_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    scene = box_room_scene("room_005", num_views=3, with_ldi=True)
    original = scene_mod._save_npy
    calls = []

    def failing_save(path: Path, arr: np.ndarray) -> None:
        calls.append(path)
        if len(calls) == 2:
            raise RuntimeError("simulated crash")
        original(path, arr)

    monkeypatch.setattr(scene_mod, "_save_npy", failing_save)
    with pytest.raises(RuntimeError, match="simulated crash"):
        write_scene(scene, tmp_path)
    assert list((tmp_path / "train").iterdir()) == []  # no scene and no temporary directory
    # A crash while replacing an existing scene keeps the old one intact.
    monkeypatch.setattr(scene_mod, "_save_npy", original)
    scene_dir = write_scene(scene, tmp_path)
    changed = Scene(**{**scene.__dict__, "depth": scene.depth * 2})
    calls.clear()
    monkeypatch.setattr(scene_mod, "_save_npy", failing_save)
    with pytest.raises(RuntimeError):
        write_scene(changed, tmp_path)
    assert [p.name for p in (tmp_path / "train").iterdir()] == ["room_005"]
    np.testing.assert_array_equal(read_scene(scene_dir).depth, scene.depth)


def test_update_scene(tmp_path: Path) -> None:
    scene_dir = write_scene(box_room_scene("room_006", num_views=4), tmp_path)
    overlap = np.eye(4, dtype=np.float32)
    overlap[0, 1] = overlap[1, 0] = 0.5
    update_scene(scene_dir, overlap=overlap, sequences={"1to1:high": [[0, 1]]}, meta={"mining": {"seed": 3}})
    back = read_scene(scene_dir)
    np.testing.assert_array_equal(back.overlap, overlap)
    assert back.sequences == {"1to1:high": [[0, 1]]}
    assert back.meta["mining"] == {"seed": 3} and back.meta["dataset"] == "box_room"
    asymmetric = overlap.copy()
    asymmetric[0, 1] = 0.1
    with pytest.raises(ValueError, match="overlap.npy: overlap: matrix is not symmetric"):
        update_scene(scene_dir, overlap=asymmetric)
    with pytest.raises(ValueError, match=r"sequences\['2to4'\]\[0\]"):
        update_scene(scene_dir, sequences={"2to4": [[0, 1]]})
    np.testing.assert_array_equal(read_scene(scene_dir).overlap, overlap)  # unchanged by the failures


def test_list_scenes(tmp_path: Path) -> None:
    for name, split in (("b", "train"), ("a", "train"), ("c", "test")):
        write_scene(box_room_scene(name, num_views=2, split=split), tmp_path)
    (tmp_path / "train" / ".a.tmp").mkdir()  # an unfinished write is not a scene
    assert [p.name for p in list_scenes(tmp_path, "train")] == ["a", "b"]
    assert [p.name for p in list_scenes(tmp_path)] == ["a", "b", "c"]
    assert list_scenes(tmp_path, "ood") == []
    with pytest.raises(ValueError, match="split"):
        list_scenes(tmp_path, "validation")
