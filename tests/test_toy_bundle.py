"""The shipped ``toy`` bundle: it loads strictly, reproduces stored outputs, and the demo runs on it.

The reference outputs in ``tests/reference/toy_bundle_outputs.npz`` were computed from the shipped weights
with this file's ``_outputs`` (fp32, no autocast, fixed seeds). After retraining, regenerate them
with ``Z3D_WRITE_REFERENCE=1 python3 -m pytest tests/test_toy_bundle.py -k reference``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from z3d.backbones.checkpoint import load_pretrained
from z3d.baselines.depth_diffusion import load_depth_diffusion
from z3d.baselines.lvsm import LVSMPlus3DFM, load_lvsm
from z3d.data.dataset import SceneDataset
from z3d.demo import DemoConfig, demo_scenes_root, run_demo
from z3d.eval.methods import DepthDiffusionMethod, LVSMMethod, ReprojectionMethod, Z3DMethod
from z3d.pipeline import Z3DPipeline
from z3d.zoo import resolve_bundle

REFERENCE = Path(__file__).parent / "reference" / "toy_bundle_outputs.npz"
STEPS = 4


@pytest.fixture(scope="module")
def bundle():
    return resolve_bundle("toy")


pytestmark = pytest.mark.usefixtures("one_thread")


def test_bundle_is_complete_and_small(bundle):
    assert set(bundle.models) == {"z3d_2to4", "dd_2to4", "lvsm"}  # the final models (docs/models.md)
    size = sum(p.stat().st_size for p in bundle.root.rglob("*.safetensors"))
    assert size <= 40e6, f"shipped weights are {size / 1e6:.1f} MB"
    scenes = sorted((demo_scenes_root(bundle.root) / "test").iterdir())
    assert 3 <= len(scenes) <= 5 and (demo_scenes_root(bundle.root) / "ATTRIBUTION.md").is_file()
    text = (demo_scenes_root(bundle.root) / "ATTRIBUTION.md").read_text()
    assert "Public domain" in text and "Attribution 3.0" not in text  # CC0 furniture only
    # The weights were trained on rooms with CC-BY models: their creators travel with them.
    assert "Attribution 3.0" in (bundle.root / "TRAINING_DATA_ATTRIBUTION.md").read_text()


def _outputs(bundle) -> dict[str, np.ndarray]:
    """Deterministic fp32 outputs of every shipped model on the first demo sample."""
    sample = SceneDataset(demo_scenes_root(bundle.root), "test", num_sources=1, num_targets=1,
                          sequence_key="1to1:high")[0]  # fmt: skip
    scale = float(sample.sources.depth[0][sample.sources.valid[0]].median())
    backbone = load_pretrained(bundle.backbone_dir)
    z3d = Z3DPipeline.from_pretrained(bundle.model_dir("z3d_2to4"), backbone=backbone, mixed_precision="no")
    dd = load_depth_diffusion(bundle.model_dir("dd_2to4"), backbone=backbone)
    lvsm = LVSMPlus3DFM(load_lvsm(bundle.model_dir("lvsm")), backbone)
    methods = {
        "z3d": Z3DMethod(z3d, num_steps=STEPS),
        "dd": DepthDiffusionMethod(dd, num_steps=STEPS, bf16=False),
        "lvsm": LVSMMethod(lvsm),
        "reprojection": ReprojectionMethod(backbone, bf16=False),
    }
    outputs = {k: m.predict(sample, scale=scale, seed=0) for k, m in methods.items()}
    arrays = {k: out.depth.numpy() for k, out in outputs.items()}
    arrays["z3d_expected_error"] = outputs["z3d"].expected_error.numpy()  # the shipped error head's
    return arrays


def test_bundled_weights_reproduce_reference_outputs(bundle):
    outputs = _outputs(bundle)
    if os.environ.get("Z3D_WRITE_REFERENCE") == "1":
        REFERENCE.parent.mkdir(exist_ok=True)
        np.savez_compressed(REFERENCE, **outputs)
        pytest.skip(f"wrote {REFERENCE}")
    with np.load(REFERENCE) as ref:
        assert set(ref.files) == set(outputs)
        for key, value in outputs.items():
            np.testing.assert_allclose(value, ref[key], rtol=1e-4, atol=1e-4 * float(np.abs(ref[key]).max()))


def test_from_pretrained_name(bundle):
    pipe = Z3DPipeline.from_pretrained("toy")
    direct = Z3DPipeline.from_pretrained(bundle.model_dir("z3d_2to4"))
    for (name, a), (_, b) in zip(pipe.model.state_dict().items(), direct.model.state_dict().items()):
        assert torch.equal(a, b), name
    assert all(p.dtype == torch.float32 for p in pipe.model.parameters())  # fp16 on disk, fp32 loaded


def test_demo_smoke_on_one_scene(bundle, tmp_path):
    """The demo on one bundled scene with the shipped weights (few steps; the real run uses 50)."""
    scenes = tmp_path / "one"
    src = sorted((demo_scenes_root(bundle.root) / "test").iterdir())[0]  # it has no 2to4:low: skipped
    (scenes / "test").mkdir(parents=True)
    (scenes / "test" / src.name).symlink_to(src)
    config = DemoConfig(scenes=str(scenes), max_per_scene=1, max_scenes_records=1, num_steps=3, num_samples=2)
    result = run_demo(tmp_path / "out", config=config)
    for protocol in ("1to1", "2to4"):
        means = result.tables[protocol]["test/all"]
        assert {"Z3D", "DD", "LVSM+3DFM", "Reprojection", "3DFM oracle"} == set(means)
        assert all(0 <= m["delta1"] <= 1 for m in means.values())
        assert (tmp_path / "out" / protocol / "figures" / "qualitative.png").is_file()
