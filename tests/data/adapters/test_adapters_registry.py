"""The adapter registry, ``convert_dataset``'s argument checks and the shared view helpers."""

from __future__ import annotations

import numpy as np
import pytest

from z3d.data.adapters import ADAPTERS, convert_dataset, get_adapter
from z3d.data.adapters.base import (
    Adapter,
    AdapterInfo,
    View,
    ViewRecord,
    even_subsample,
    resize_view,
    rigid_transform,
)


def test_registry_names_all_eight_datasets() -> None:
    assert sorted(ADAPTERS) == [
        "7scenes",
        "dtu",
        "hm3d",
        "hypersim",
        "megadepth",
        "nrgbd",
        "replica",
        "taskonomy",
    ]
    for name, cls in ADAPTERS.items():
        assert cls.info.dataset == name
        assert cls.info.default_split in ("train", "ood")
    assert get_adapter("SevenScenes").info.dataset == "7scenes"


def test_convert_rejects_bad_arguments(tmp_path) -> None:
    with pytest.raises(ValueError, match="unknown 'scannet'"):
        convert_dataset("scannet", tmp_path, tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="missing"):
        convert_dataset("dtu", tmp_path / "nope", tmp_path / "out")
    with pytest.raises(ValueError, match="split"):
        convert_dataset("dtu", tmp_path, tmp_path / "out", split="val")
    with pytest.raises(FileNotFoundError, match="no dtu scenes"):
        convert_dataset("dtu", tmp_path, tmp_path / "out")


def test_even_subsample() -> None:
    assert even_subsample(10, None) == list(range(10))
    assert even_subsample(10, 3) == [0, 4, 9]
    assert even_subsample(3, 8) == [0, 1, 2]
    with pytest.raises(ValueError, match="max_views"):
        even_subsample(3, 0)


def test_resize_crops_to_aspect_and_shifts_K() -> None:
    h, w = 40, 80
    K = np.array([[50.0, 0.0, 39.5], [0.0, 50.0, 19.5], [0.0, 0.0, 1.0]])
    depth = np.tile(np.arange(w, dtype=np.float32), (h, 1)) + 1  # depth = column index + 1
    view = View(
        name="v",
        image=np.zeros((h, w, 3), np.uint8),
        depth=depth,
        K=K,
        cam_from_world=np.eye(4),
        source="mem",
    )
    out = resize_view(view, (20, 20))  # centre 40x40 crop (columns 20..59), then halve
    assert out.depth.shape == (20, 20) and out.image.shape == (20, 20, 3)
    np.testing.assert_allclose(
        out.K, [[25.0, 0.0, (39.5 - 20 + 0.5) / 2 - 0.5], [0.0, 25.0, 9.5], [0.0, 0.0, 1.0]]
    )
    # nearest: output column j takes crop column 2j + 1, i.e. source column 2j + 21
    np.testing.assert_array_equal(out.depth[0], np.arange(20) * 2 + 21 + 1)


def test_rigid_transform_projects_rounding_and_rejects_reflections() -> None:
    T = np.eye(4)
    T[0, 1] = 1e-4  # rounding in a text file
    R = rigid_transform(T, where="f.txt", field="pose")[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match=r"f.txt: pose: rotation"):
        rigid_transform(np.diag([1.0, 1.0, -1.0, 1.0]), where="f.txt", field="pose")
    with pytest.raises(ValueError, match="last row"):
        rigid_transform(np.ones((4, 4)), where="f.txt", field="pose")


class _MixedSizes(Adapter):
    """In-memory views of several sizes and orientations (MegaDepth-like)."""

    info = AdapterInfo(
        dataset="mixed", units="relative", is_metric=False, licence="none", default_split="train"
    )
    sizes = ((30, 40), (60, 80), (40, 30), (30, 40))

    def list_scenes(self, src, *, split):
        return ["s"]

    def list_views(self, src, scene_id):
        def load(i):
            h, w = self.sizes[i]
            K = np.array([[w / 2, 0.0, (w - 1) / 2], [0.0, w / 2, (h - 1) / 2], [0.0, 0.0, 1.0]])
            return View(
                name=f"v{i}", image=np.full((h, w, 3), i, np.uint8), depth=np.ones((h, w), np.float32),
                K=K, cam_from_world=np.eye(4), source=f"mem{i}",
            )  # fmt: skip

        return [ViewRecord(name=f"v{i}", load=lambda i=i: load(i), size=s) for i, s in enumerate(self.sizes)]


def test_native_size_is_the_common_one_and_other_orientation_is_dropped(tmp_path) -> None:
    scene = _MixedSizes().load_scene(tmp_path, "s", split="train")
    assert scene.images.shape == (3, 30, 40, 3)
    assert scene.meta["view_names"] == ["v0", "v1", "v3"] and scene.meta["dropped_views"] == ["v2"]
    np.testing.assert_allclose(scene.K[1], scene.K[0])  # 60x80 halved to 30x40 (same field of view)
    assert scene.name == "mixed_s"
