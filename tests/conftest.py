"""Shared test configuration: seeded, deterministic, CPU-only, no network."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_REFERENCE = REPO_ROOT.parent / "shared" / "reference"


def reference_dirs() -> list[Path]:
    """``../shared/reference`` plus ``$Z3D_EXTRA_REFERENCES`` when set."""
    dirs = [SHARED_REFERENCE]
    extra = os.environ.get("Z3D_EXTRA_REFERENCES")
    if extra:
        dirs.append(Path(extra))
    return dirs


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip_gpu = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip_gpu)


@pytest.fixture
def free_port():
    """A factory of TCP ports on 127.0.0.1 that nothing listens on when it is called."""
    import socket

    def make() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return int(s.getsockname()[1])

    return make


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module (``pytestmark = pytest.mark.usefixtures("one_thread")``).

    Tiny models are dispatch-bound: one thread is as fast, and never oversubscribes a shared
    runner (two threads on a busy 2-core machine mostly wait on each other).
    """
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="session")
def box_world(tmp_path_factory) -> Path:
    """Two analytic box-room scenes x 6 views at 56², with overlap matrices, per split (train, test)."""
    from dataclasses import replace

    from z3d.data.overlap import box_room_scene, scene_overlap
    from z3d.data.scene import write_scene

    root = tmp_path_factory.mktemp("box_world")
    for split in ("train", "test"):
        for i in range(2):
            scene = box_room_scene(
                f"{split}_{i}", num_views=6, height=56, width=56, split=split, seed=10 * i + len(split)
            )
            overlap, _ = scene_overlap(scene.depth, scene.K, scene.cam_from_world)
            write_scene(replace(scene, overlap=overlap), root)
    return root


# -- models and scenes of the evaluation, bundle and demo tests ------------------------------
EVAL_RES = 56


@pytest.fixture(scope="session")
def eval_world(tmp_path_factory) -> Path:
    """Two analytic test scenes x 8 views at 56², mined for 1to1 and 2to4."""
    from z3d.data.mining import mine_scene
    from z3d.data.overlap import box_room_scene
    from z3d.data.scene import write_scene

    root = tmp_path_factory.mktemp("eval_world")
    for i in range(2):
        scene = box_room_scene(
            f"room_{i}", num_views=8, height=EVAL_RES, width=EVAL_RES, split="test", seed=7 + i
        )
        path = write_scene(scene, root)
        mine_scene(Path(path))
    return root


def _perturb(module: torch.nn.Module, seed: int) -> None:
    """Move a zero-initialised denoiser off its init, so its output depends on the inputs."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=gen))


@pytest.fixture(scope="session")
def eval_bundle(tmp_path_factory) -> Path:
    """A bundle of random tiny models (backbone, Z3D 1to1 + 2to4, DD, LVSM), weights as trained."""
    from z3d.backbones.checkpoint import save_pretrained
    from z3d.backbones.vggt import VGGT, vggt_toy_config
    from z3d.baselines.depth_diffusion import (
        DepthDiffusionConfig,
        DepthDiffusionModel,
        dd_dit_config,
        save_depth_diffusion,
    )
    from z3d.baselines.lvsm import LVSM, LVSMConfig, save_lvsm
    from z3d.diffusion.dit import dit_tiny
    from z3d.model import Z3DConfig, Z3DModel
    from z3d.pipeline import PreprocessConfig, Z3DPipeline
    from z3d.zoo import write_bundle

    root = tmp_path_factory.mktemp("eval_models")
    torch.manual_seed(0)
    backbone = VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=EVAL_RES)).eval()
    backbone_dir = save_pretrained(backbone, root / "backbone", arch="vggt_toy")
    z3d = Z3DModel(Z3DConfig(backbone_arch="vggt_toy", dit=dit_tiny(64, depth=1, num_heads=2)), backbone)
    _perturb(z3d.denoiser, 1)
    Z3DPipeline(z3d, preprocess=PreprocessConfig(target_size=EVAL_RES), mixed_precision="no").save_pretrained(
        root / "z3d"
    )
    dd = DepthDiffusionModel(
        DepthDiffusionConfig(backbone_arch="vggt_toy", dit=dd_dit_config(width=32, depth=1, num_heads=2)),
        backbone,
    )
    _perturb(dd.denoiser, 2)
    save_depth_diffusion(dd, root / "dd")
    save_lvsm(LVSM(LVSMConfig(patch_size=14, width=32, depth=2, num_heads=2)), root / "lvsm")
    models = {
        "z3d_1to1": root / "z3d",
        "z3d_2to4": root / "z3d",
        "dd_1to1": root / "dd",
        "lvsm": root / "lvsm",
    }
    return write_bundle(root / "bundle", backbone=backbone_dir, models=models, dtype=None).root
