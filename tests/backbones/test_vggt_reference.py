"""Numerical equivalence with the official VGGT code, driven by the reference files.

Every ``*.safetensors`` + ``.json`` pair in ``../shared/reference`` (and in
``$Z3D_EXTRA_REFERENCES`` when set) becomes one test case: build the model from the sidecar's
config, load the stored parameters strictly, run ``input.images`` and compare every
``output.*`` tensor (and the ``debug.*`` tensors that localise a mismatch).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from conftest import SHARED_REFERENCE, reference_dirs
from z3d.backbones.checkpoint import load_state_dict_into
from z3d.backbones.vggt import VGGT, config_from_sidecar
from z3d.geometry.pose_encoding import pose_encoding_to_extri_intri


def _cases() -> list[Path]:
    found = []
    for d in reference_dirs():
        if d.is_dir():
            found += [p for p in sorted(d.glob("*.safetensors")) if p.with_suffix(".json").is_file()]
    return found


CASES = _cases()


def _scaled_tol(expected: torch.Tensor) -> dict:
    """The sidecars' recommendation for large-valued outputs: atol 1e-4 scaled by max(1, |ref|max)."""
    return {"rtol": 1e-4, "atol": 1e-4 * max(1.0, expected.abs().max().item())}


@pytest.fixture(scope="module", params=CASES, ids=[p.stem for p in CASES])
def reference(request):
    path: Path = request.param
    sidecar = json.loads(path.with_suffix(".json").read_text())
    tensors = load_file(str(path))
    model = VGGT(config_from_sidecar(sidecar["config"])).eval()
    params = {k: v for k, v in tensors.items() if k.split(".")[0] not in ("input", "output", "debug")}
    load_state_dict_into(model, params, source=str(path))
    with torch.no_grad():
        images = tensors["input.images"]
        out = model(images)
        layers = model.aggregator(images)
    return {"sidecar": sidecar, "tensors": tensors, "model": model, "out": out, "layers": layers}


def test_shipped_reference_files_found():
    if not SHARED_REFERENCE.is_dir():
        pytest.skip(f"{SHARED_REFERENCE} is absent")
    assert {"vggt_tiny_reference", "vggt_tiny_reference_b"} <= {p.stem for p in CASES}


def test_aggregated_tokens(reference):
    t, layers = reference["tensors"], reference["layers"]
    stored = sorted(int(k.rsplit(".", 1)[1]) for k in t if k.startswith("output.aggregated_tokens."))
    assert stored == list(range(len(layers)))
    for i in stored:
        torch.testing.assert_close(layers[i], t[f"output.aggregated_tokens.{i}"], rtol=1e-4, atol=1e-4)
    assert int(t["output.patch_start_idx"]) == reference["model"].patch_start_idx


def test_camera_outputs(reference):
    t, out = reference["tensors"], reference["out"]
    torch.testing.assert_close(out.pose_enc, t["output.pose_enc"], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(
        torch.stack(out.pose_enc_list), t["output.pose_enc_list"], rtol=1e-4, atol=1e-4
    )
    H, W = t["input.images"].shape[-2:]
    extrinsic, intrinsic = pose_encoding_to_extri_intri(out.pose_enc, (H, W))
    torch.testing.assert_close(extrinsic, t["output.extrinsic"], **_scaled_tol(t["output.extrinsic"]))
    torch.testing.assert_close(intrinsic, t["output.intrinsic"], **_scaled_tol(t["output.intrinsic"]))


@pytest.mark.parametrize(
    "ours, theirs",
    [
        ("depth", "output.depth"),
        ("depth_conf", "output.depth_conf"),
        ("world_points", "output.world_points"),
        ("world_points_conf", "output.world_points_conf"),
    ],
)
def test_dense_outputs(reference, ours, theirs):
    expected = reference["tensors"][theirs]
    actual = getattr(reference["out"], ours)
    if ours == "depth":
        expected = expected[..., 0]  # official [B, S, H, W, 1]; ours [B, S, H, W]
    torch.testing.assert_close(actual, expected, **_scaled_tol(expected))


def test_debug_intermediates(reference):
    """The stored intermediates, so that a mismatch can be localised."""
    t, model = reference["tensors"], reference["model"]
    images = t["input.images"]
    B, S, _, H, W = images.shape
    ps = model.patch_size
    with torch.no_grad():
        normalized = model.aggregator.normalize(images)
        torch.testing.assert_close(normalized, t["debug.images_normalized"], rtol=1e-5, atol=1e-5)
        pos = model.aggregator.patch_embed.interpolate_pos_encoding(H // ps, W // ps, is_square=H == W)
        torch.testing.assert_close(pos, t["debug.dino_pos_embed_interpolated"], rtol=1e-5, atol=1e-5)
        patches = model.aggregator.patch_embed(normalized.reshape(B * S, 3, H, W))
        torch.testing.assert_close(patches, t["debug.patch_tokens"], rtol=1e-4, atol=1e-4)
        taps = [x.reshape(B * S, 1, *x.shape[2:]) for x in reference["out"].tokens.patch_taps()]
        raw = model.depth_head.forward_raw(taps, grid=(H // ps, W // ps))
        torch.testing.assert_close(raw, t["debug.depth_head.pre_activation"], rtol=1e-4, atol=1e-4)


def test_rope_positions(reference):
    from z3d.layers.rope import patch_positions

    t, model = reference["tensors"], reference["model"]
    B, S, _, H, W = t["input.images"].shape
    ps = model.patch_size
    pos = patch_positions(B * S, H // ps, W // ps, num_special=model.patch_start_idx)
    assert torch.equal(pos, t["debug.rope_positions"])
