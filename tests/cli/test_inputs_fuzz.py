"""Fuzzing the input readers: mutated targets files (z3d JSON, nerfstudio, COLMAP) and scenes.

Whatever the mutation, a reader either succeeds or raises the project's own error types
(``ValueError`` / ``FileNotFoundError``, whose messages name the file) -- never a
``TypeError``, ``KeyError``, ``IndexError``, ``AttributeError`` or numpy error from deep inside.
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from z3d.cli.targets import read_targets

PROJECT_ERRORS = (ValueError, FileNotFoundError)
# Derandomised, so CI runs the same examples every time; Z3D_FUZZ_EXAMPLES=400 searches deeper.
FUZZ = settings(
    max_examples=int(os.environ.get("Z3D_FUZZ_EXAMPLES", "60")),
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**6), 10**6)
    | st.floats(allow_nan=True)
    | st.text(max_size=5),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4)
    ),
    max_leaves=10,
)


def _pose(offset: float = 0.0) -> list[list[float]]:
    T = np.eye(4)
    T[:3, 3] = [offset, 0.0, 2.0]
    return T.tolist()


Z3D_DOC = {
    "targets": [
        {
            "name": "t0",
            "cam_from_world": _pose(),
            "K": [[40, 0, 27.5], [0, 40, 27.5], [0, 0, 1]],
            "width": 56,
            "height": 56,
        }
    ],
    "sources": [{"image": "a.png", "cam_from_world": _pose(0.5)}],
    "metric_scale": 2.0,
}
NERFSTUDIO_DOC = {
    "fl_x": 40.0, "fl_y": 40.0, "cx": 28.0, "cy": 28.0, "w": 56, "h": 56, "k1": 0.0,
    "frames": [{"file_path": "images/a.png", "transform_matrix": _pose()},
               {"file_path": "images/t0.png", "transform_matrix": _pose(1.0)}],
}  # fmt: skip


def _paths(doc) -> list[list]:
    """Every key/index path into a JSON document (the root included)."""
    out: list[list] = [[]]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += [[k, *p] for p in _paths(v)]
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += [[i, *p] for p in _paths(v)]
    return out


@st.composite
def mutated(draw, base):
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(doc)
        path = draw(st.sampled_from(paths))
        action = draw(st.sampled_from(["replace", "delete", "add"]))
        if not path:
            if action == "replace":
                doc = draw(json_values)
            continue
        parent = doc
        try:
            for key in path[:-1]:
                parent = parent[key]
        except (KeyError, IndexError, TypeError):
            continue
        key = path[-1]
        if action == "replace":
            parent[key] = draw(json_values)
        elif action == "delete":
            del parent[key]
        elif isinstance(parent, dict):
            parent[draw(st.text(max_size=6))] = draw(json_values)
        elif isinstance(parent, list):
            parent.append(draw(json_values))
    return doc


def _read(text: str, name: str = "targets.json") -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / name
        path.write_text(text)
        with contextlib.suppress(PROJECT_ERRORS):
            read_targets(path, image_names=["a.png"])


@FUZZ
@given(doc=mutated(Z3D_DOC))
def test_z3d_json_targets(doc):
    _read(json.dumps(doc))


@FUZZ
@given(doc=mutated(NERFSTUDIO_DOC))
def test_nerfstudio_targets(doc):
    _read(json.dumps(doc), "transforms.json")


@FUZZ
@given(text=st.text(max_size=60))
def test_targets_that_are_not_json(text):
    _read(text)


COLMAP_CAMERAS = "# Camera list\n1 PINHOLE 56 56 40 40 28 28\n2 SIMPLE_RADIAL 56 56 40 28 28 0.01\n"
COLMAP_IMAGES = (
    "# Image list\n1 1 0 0 0 0 0 2 1 a.png\n\n2 0.9950042 0.0998334 0 0 0.5 0 2 2 t0.png\n1.0 2.0 -1\n"
)


@st.composite
def mutated_lines(draw, text: str):
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1)) if lines else 0
        action = draw(st.sampled_from(["token", "drop", "dup", "garbage"]))
        if not lines:
            lines = [draw(st.text(max_size=20))]
        elif action == "token":
            tokens = lines[i].split() or [""]
            j = draw(st.integers(0, len(tokens) - 1))
            tokens[j] = draw(st.sampled_from(["nan", "inf", "-1", "0", "1e308", "x", "", "PINHOLE", "99"]))
            lines[i] = " ".join(tokens)
        elif action == "drop":
            del lines[i]
        elif action == "dup":
            lines.insert(i, lines[i])
        else:
            lines[i] = draw(st.text(max_size=20))
    return "\n".join(lines) + "\n"


@FUZZ
@given(cameras=mutated_lines(COLMAP_CAMERAS), images=mutated_lines(COLMAP_IMAGES))
def test_colmap_targets(cameras, images):
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "cameras.txt").write_text(cameras)
        (Path(d) / "images.txt").write_text(images)
        with contextlib.suppress(PROJECT_ERRORS):
            read_targets(Path(d), image_names=["a.png"])


# -- read_scene on mutated scene files -----------------------------------------------------------
@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    from z3d.data.mining import mine_scene
    from z3d.data.overlap import box_room_scene
    from z3d.data.scene import write_scene

    root = tmp_path_factory.mktemp("fuzz_scene")
    path = Path(
        write_scene(box_room_scene("room", num_views=4, height=16, width=16, split="test", seed=0), root)
    )
    mine_scene(path)
    return path


def _read_scene_copy(scene_dir: Path, mutate) -> None:
    from z3d.data.scene import read_scene

    with tempfile.TemporaryDirectory() as d:
        copy_dir = Path(d) / scene_dir.name
        shutil.copytree(scene_dir, copy_dir)
        mutate(copy_dir)
        with contextlib.suppress(PROJECT_ERRORS):
            read_scene(copy_dir, mmap=False)


@FUZZ
@given(data=st.data())
def test_read_scene_with_a_mutated_scene_json(scene_dir, data):
    doc = json.loads((scene_dir / "scene.json").read_text())
    new = data.draw(mutated(doc))
    _read_scene_copy(scene_dir, lambda d: (d / "scene.json").write_text(json.dumps(new)))


@FUZZ
@given(
    name=st.sampled_from(["rgb.npy", "depth.npy", "overlap.npy", "scene.json"]),
    cut=st.integers(0, 400),
    junk=st.binary(max_size=16),
)
def test_read_scene_with_a_damaged_file(scene_dir, name, cut, junk):
    def damage(d: Path) -> None:
        path = d / name
        if not path.exists():
            return
        raw = path.read_bytes()
        path.write_bytes(raw[:cut] + junk + raw[cut + len(junk) :])

    _read_scene_copy(scene_dir, damage)
