"""SceneDataset and Mixture: shapes for any S_src -> S_tgt, determinism, DataLoader, weights."""

from __future__ import annotations

import pickle
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from z3d.data.dataset import Mixture, SceneDataset, resize_views
from z3d.data.mining import MiningConfig, mine_scene, sequence_score
from z3d.data.overlap import box_room_scene
from z3d.data.sample import Views, Z3DSample, collate
from z3d.data.scene import read_scene, write_scene

H, W = 24, 32


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("scenes")
    for idx in range(2):
        scene_dir = write_scene(
            box_room_scene(f"room_{idx:03d}", num_views=10, seed=idx, with_ldi=True), root
        )
        mine_scene(scene_dir, mining_config=MiningConfig(sequences_per_anchor=2))
    write_scene(box_room_scene("plain", num_views=4, split="test"), root)  # neither mined nor overlap
    return root


def _assert_same(a: Z3DSample, b: Z3DSample) -> None:
    for group in ("sources", "targets"):
        for key in ("images", "depth", "valid", "K", "cam_from_world", "ldi"):
            x, y = getattr(getattr(a, group), key), getattr(getattr(b, group), key)
            assert (x is None) == (y is None)
            if x is not None:
                torch.testing.assert_close(x, y)
    assert a.meta == b.meta


@pytest.mark.parametrize(("num_sources", "num_targets"), [(1, 1), (2, 4), (1, 3), (2, 1)])
def test_shapes(root: Path, num_sources: int, num_targets: int) -> None:
    ds = SceneDataset(root, "train", num_sources=num_sources, num_targets=num_targets)
    mined = f"{num_sources}to{num_targets}" in ("1to1", "2to4")
    assert ds.mode == ("sequences" if mined else "overlap")
    sample = ds[len(ds) - 1]
    for views, S in ((sample.sources, num_sources), (sample.targets, num_targets)):
        assert views.images.shape == (S, 3, H, W) and views.images.dtype == torch.float32
        assert views.depth.shape == (S, H, W) and views.valid.dtype == torch.bool
        assert views.K.shape == (S, 3, 3) and views.cam_from_world.shape == (S, 4, 4)
        assert views.ldi is not None and views.ldi.shape == (S, 2, H, W)
        assert float(views.images.min()) >= 0.0 and float(views.images.max()) <= 1.0
    meta = sample.meta
    assert len(meta["source_idx"]) == num_sources and len(meta["target_idx"]) == num_targets
    assert not set(meta["source_idx"]) & set(meta["target_idx"])
    scene = read_scene(root / "train" / meta["scene"])
    idx = meta["source_idx"] + meta["target_idx"]
    np.testing.assert_array_equal(
        torch.cat([sample.sources.depth, sample.targets.depth]).numpy(), scene.depth[idx]
    )
    if not mined:  # sampled on the fly: the default overlap band holds
        assert 0.3 <= sequence_score(scene.overlap, idx, num_sources) < 0.95


def test_per_item_determinism_and_epochs(root: Path) -> None:
    kwargs = dict(num_sources=1, num_targets=3, seed=5, length=12)
    a, b = SceneDataset(root, "train", **kwargs), SceneDataset(root, "train", **kwargs)
    _assert_same(a[3], b[3])
    _assert_same(a[3], a[3])
    first = [a[i].meta["target_idx"] for i in range(12)]
    a.set_epoch(1)
    assert [a[i].meta["target_idx"] for i in range(12)] != first
    a.set_epoch(0)
    assert [a[i].meta["target_idx"] for i in range(12)] == first
    c = SceneDataset(root, "train", **{**kwargs, "seed": 6})
    assert [c[i].meta["target_idx"] for i in range(12)] != first
    with pytest.raises(IndexError):
        a[12]


def test_dataloader_two_workers(root: Path) -> None:
    ds = SceneDataset(root, "train", num_sources=2, num_targets=4)
    ds[0]  # fill the cache: it must not travel to the workers
    assert len(pickle.loads(pickle.dumps(ds))._cache) == 0
    loader = DataLoader(ds, batch_size=3, num_workers=2, collate_fn=collate)
    batches = list(loader)
    assert sum(batch.sources.images.shape[0] for batch in batches) == len(ds)
    batch = batches[0]
    assert batch.is_batched and batch.sources.images.shape == (3, 2, 3, H, W)
    assert batch.targets.depth.shape == (3, 4, H, W) and batch.targets.ldi.shape == (3, 4, 2, H, W)
    assert len(batch.meta) == 3
    batch.validate()
    _assert_same(batch, collate([ds[0], ds[1], ds[2]]))


def test_sequence_key_and_overlap_range(root: Path) -> None:
    ds = SceneDataset(root, "train", num_sources=1, num_targets=1, sequence_key="1to1:low")
    assert all(ds[i].meta["bucket"] == "low" for i in range(len(ds)))
    both = SceneDataset(root, "train", num_sources=1, num_targets=1, sequence_key="1to1")
    assert set(both.key_names) == {"1to1:high", "1to1:low"}
    band = SceneDataset(root, "train", num_sources=1, num_targets=1, overlap_range=(0.6, 0.95))
    assert 0 < len(band) < len(both)
    for i in range(len(band)):
        meta = band[i].meta
        overlap = read_scene(root / "train" / meta["scene"]).overlap
        assert 0.6 <= overlap[meta["source_idx"][0], meta["target_idx"][0]] < 0.95
    with pytest.raises(ValueError, match="does not match"):
        SceneDataset(root, "train", num_sources=1, num_targets=2, sequence_key="1to1")
    with pytest.raises(ValueError, match="no scene has sequences"):
        SceneDataset(root, "train", num_sources=1, num_targets=1, sequence_key="1to1:medium")
    with pytest.raises(ValueError, match="z3d data mine"):
        SceneDataset(root, "test", num_sources=1, num_targets=1)
    with pytest.raises(ValueError, match="no scenes"):
        SceneDataset(root, "ood", num_sources=1, num_targets=1)


def test_resolution(root: Path) -> None:
    ds = SceneDataset(root, "train", num_sources=1, num_targets=1, resolution=(12, 16))
    sample = ds[0]
    assert sample.sources.images.shape == (1, 3, 12, 16) and sample.targets.ldi.shape == (1, 2, 12, 16)
    K = sample.sources.K[0]
    torch.testing.assert_close(K[0, 2], torch.tensor(7.5))  # centred principal point stays centred
    torch.testing.assert_close(K[1, 2], torch.tensor(5.5))
    full = SceneDataset(root, "train", num_sources=1, num_targets=1)[0]
    torch.testing.assert_close(K[0, 0], full.sources.K[0, 0, 0] / 2)


def test_resize_views_crop_keeps_rays() -> None:
    """After a crop + resize, a pixel's ray hits the same 3D point as before."""
    S = 1
    images = torch.rand(S, 3, 24, 32)
    depth = torch.rand(S, 24, 32) + 1
    K = torch.tensor([[[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]]])
    _, d2, K2, _ = resize_views(images, depth, K, (12, 12))
    # Output pixel (row 5, col 5) comes from input pixel (row 10 or 11, col 14 or 15) after cropping
    # a 24x24 centre square (x0 = 4) and halving: its centre maps to (u, v) = (14.5, 10.5).
    u2, v2 = 5.0, 5.0
    x_out = ((u2 - K2[0, 0, 2]) / K2[0, 0, 0], (v2 - K2[0, 1, 2]) / K2[0, 1, 1])
    x_in = ((14.5 - K[0, 0, 2]) / K[0, 0, 0], (10.5 - K[0, 1, 2]) / K[0, 1, 1])
    torch.testing.assert_close(torch.stack(x_out), torch.stack(x_in))
    assert d2.shape == (1, 12, 12)


def test_mixture_weights_and_repr(root: Path) -> None:
    a = SceneDataset(root, "train", num_sources=1, num_targets=1, seed=1)
    b = SceneDataset(root, "train", num_sources=1, num_targets=3, seed=2, length=7)
    mix = Mixture([(a, 0.8), (b, 0.2)], length=300, seed=3)
    counts = Counter(mix[i].meta["component"] for i in range(len(mix)))
    assert abs(counts[0] / 300 - 0.8) < 0.07
    again = eval(repr(mix), {"Mixture": Mixture, "SceneDataset": SceneDataset})  # noqa: S307
    assert repr(again) == repr(mix)
    _assert_same(again[17], mix[17])
    mix.set_epoch(2)
    assert a.epoch == 2 and b.epoch == 2
    assert len(Mixture([(a, 1.0), (b, 3.0)])) == len(a) + len(b)
    with pytest.raises(ValueError, match="weights"):
        Mixture([(a, 0.0)])


def test_sample_validation_errors() -> None:
    views = Views(
        images=torch.rand(2, 3, 4, 5),
        depth=torch.ones(2, 4, 5),
        valid=torch.ones(2, 4, 5, dtype=torch.bool),
        K=torch.eye(3).expand(2, 3, 3),
        cam_from_world=torch.eye(4).expand(2, 4, 4),
    )
    Z3DSample(sources=views, targets=views).validate()
    with pytest.raises(ValueError, match="targets.depth"):
        Views(**{**views.__dict__, "depth": torch.ones(2, 4, 6)}).validate(name="targets")
    with pytest.raises(ValueError, match="sources.valid"):
        Views(**{**views.__dict__, "valid": torch.ones(2, 4, 5)}).validate(name="sources")
    with pytest.raises(ValueError, match="images"):
        Views(**{**views.__dict__, "images": views.images * 2}).validate()
    small = Views(**{**views.__dict__, "images": torch.rand(2, 3, 2, 2), "depth": torch.ones(2, 2, 2),
                     "valid": torch.ones(2, 2, 2, dtype=torch.bool)})  # fmt: skip
    with pytest.raises(ValueError, match="disagrees"):
        Z3DSample(sources=views, targets=small).validate()
    with pytest.raises(ValueError, match="different shapes"):
        collate([Z3DSample(sources=views, targets=views), Z3DSample(sources=views, targets=small)])
