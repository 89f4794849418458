"""Checkpoint reading, strict loading with clear errors, z3d's own format and conversion."""

from __future__ import annotations

import pytest
import torch
from typer.testing import CliRunner

from z3d.backbones.checkpoint import (
    CheckpointError,
    load_backbone,
    load_pretrained,
    load_state_dict_into,
    read_state_dict,
    save_pretrained,
)
from z3d.backbones.vggt import VGGT, vggt_toy_config
from z3d.cli.main import app


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=56)).eval()


def test_pretrained_roundtrip(tiny, tmp_path):
    out = save_pretrained(tiny, tmp_path / "ckpt", arch="vggt")
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "model.safetensors"]
    loaded = load_pretrained(out)
    assert loaded.config == tiny.config
    images = torch.rand(1, 2, 3, 28, 28)
    with torch.no_grad():
        torch.testing.assert_close(loaded(images).depth, tiny(images).depth)
    assert not list(tmp_path.glob(".*tmp"))  # no temporary leftovers


def test_pt_is_read_with_weights_only(tiny, tmp_path):
    path = tmp_path / "model.pt"
    torch.save({"model": tiny.state_dict()}, path)
    state = read_state_dict(path)
    assert set(state) == set(tiny.state_dict())
    evil = tmp_path / "evil.pt"
    torch.save({"x": torch.zeros(1), "obj": object.__new__(CliRunner)}, evil)
    with pytest.raises(CheckpointError, match="evil.pt"):
        read_state_dict(evil)


def test_corrupt_and_missing_files(tmp_path):
    bad = tmp_path / "model.safetensors"
    bad.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="model.safetensors: cannot read"):
        read_state_dict(bad)
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        read_state_dict(tmp_path / "nope.pt")
    with pytest.raises(CheckpointError, match="unknown checkpoint type"):
        (tmp_path / "w.npz").write_bytes(b"")
        read_state_dict(tmp_path / "w.npz")


def test_mismatched_keys_are_named(tiny):
    state = dict(tiny.state_dict())
    del state["aggregator.camera_token"]
    state["aggregator.extra.weight"] = torch.zeros(1)
    state["depth_head.norm.weight"] = torch.zeros(7)
    model = VGGT(tiny.config)
    with pytest.raises(CheckpointError) as err:
        load_state_dict_into(model, state, source="ckpt.safetensors")
    msg = str(err.value)
    assert "ckpt.safetensors" in msg and "aggregator.camera_token" in msg
    assert "aggregator.extra.weight" in msg and "depth_head.norm.weight (checkpoint (7,)" in msg


def test_track_head_is_dropped_explicitly(tiny, tmp_path):
    state = dict(tiny.state_dict())
    state["track_head.tracker.query_ref_token"] = torch.zeros(1, 2, 8)
    model = VGGT(tiny.config)
    report = load_state_dict_into(model, state, source="x", drop_prefixes=("track_head.",))
    assert report.dropped == ("track_head.tracker.query_ref_token",)
    with pytest.raises(CheckpointError, match="unexpected keys"):
        load_state_dict_into(VGGT(tiny.config), state, source="x")


def test_meta_load_assigns(tiny):
    with torch.device("meta"):
        model = VGGT(tiny.config)
    load_state_dict_into(model, tiny.state_dict(), source="x")
    assert not any(p.is_meta for p in model.parameters())
    images = torch.rand(1, 1, 3, 28, 28)
    with torch.no_grad():
        torch.testing.assert_close(model.eval()(images).depth, tiny(images).depth)


def test_convert_cli(tiny, tmp_path, monkeypatch):
    # An upstream-style .pt of the toy preset, converted by the CLI.
    from z3d.backbones import registry

    src = tmp_path / "model.pt"
    torch.save(tiny.state_dict(), src)
    spec = registry.get_spec("vggt_toy")
    monkeypatch.setitem(
        registry.BACKBONES,
        "test_toy",
        lambda: registry.BackboneSpec("test_toy", spec.config_cls, spec.model_cls, lambda: tiny.config),
    )
    result = CliRunner().invoke(
        app, ["convert", str(src), "--out", str(tmp_path / "conv"), "--arch", "test_toy"]
    )
    assert result.exit_code == 0, result.output
    loaded = load_backbone(tmp_path / "conv")
    for k, v in tiny.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)
    bad = CliRunner().invoke(app, ["convert", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "x")])
    assert bad.exit_code != 0 and not (tmp_path / "x").exists()
