"""The LDI probe: widened head, last-layer-only training, loss, average baseline, metrics, CLI."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from z3d.backbones.checkpoint import save_pretrained
from z3d.backbones.vggt import VGGT, vggt_toy_config
from z3d.data.sample import Views, Z3DSample, collate
from z3d.eval.metrics import AlignmentConfig
from z3d.probes.ldi import (
    LDIHead,
    LDIHeadConfig,
    LDIPrediction,
    LDIProbe,
    LDIProbeConfig,
    average_ldi,
    depth_head_of,
    ldi_loss,
    ldi_view_metrics,
    markdown_table,
    probe_views,
)
from z3d.probes.ldi_task import load_ldi_head, save_ldi_head, spread_indices
from z3d.train.optim import OptimConfig, build_optimizer

L = 4


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def backbone() -> VGGT:
    torch.manual_seed(0)
    return VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=56)).eval()


def _taps(backbone: VGGT, B: int, S: int) -> tuple[list[torch.Tensor], tuple[int, int]]:
    with torch.no_grad():
        tokens = backbone.encode(torch.rand(B, S, 3, 56, 56))
    return list(tokens.patch_taps()), tokens.grid


@pytest.mark.parametrize(("B", "S", "chunk"), [(1, 1, 8), (2, 2, 1)])
def test_shapes_and_init_matches_backbone_depth(backbone: VGGT, B: int, S: int, chunk: int) -> None:
    taps, grid = _taps(backbone, B, S)
    depth_head = depth_head_of(backbone)
    head = LDIHead.from_depth_head(depth_head, num_layers=L)
    assert head.dpt.config == replace(depth_head.config, output_dim=2 * L)
    head = LDIHead(replace(head.config, dpt=replace(head.config.dpt, frames_chunk_size=chunk)))
    head.load_state_dict(LDIHead.from_depth_head(depth_head, num_layers=L).state_dict())
    with torch.no_grad():
        pred = head(taps, grid=grid)
        ref = backbone.decode_depth(taps, grid=grid)
    for name in ("depth", "log_depth", "conf"):
        assert getattr(pred, name).shape == (B, S, L, 56, 56), name
    torch.testing.assert_close(pred.depth, pred.log_depth.exp())
    # Before training every layer is the backbone's depth (and confidence).
    for k in range(L):
        torch.testing.assert_close(pred.depth[:, :, k], ref.depth, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(pred.conf[:, :, k], ref.conf, rtol=1e-5, atol=1e-6)


def test_only_the_last_layer_trains(backbone: VGGT) -> None:
    probe = LDIProbe(backbone, LDIHead.from_depth_head(depth_head_of(backbone), num_layers=L))
    trainable = [n for n, p in probe.named_parameters() if p.requires_grad]
    assert trainable == ["head.dpt.scratch.output_conv2.2.weight", "head.dpt.scratch.output_conv2.2.bias"]
    before = {n: p.detach().clone() for n, p in probe.named_parameters()}
    optimizer, _ = build_optimizer(
        probe, OptimConfig(lr=1e-2, warmup_frac=0.0, constant_until_frac=1.0), total_steps=1
    )
    probe.train()
    assert not probe.backbone.training  # the frozen 3DFM stays in inference mode
    images = torch.rand(1, 2, 3, 56, 56)
    gt = torch.rand(1, 2, L, 56, 56) + 0.5
    loss, _ = ldi_loss(probe(images), gt, config=LDIProbeConfig())
    loss.backward()
    optimizer.step()
    for name, p in probe.named_parameters():
        changed = not torch.equal(p.detach(), before[name])
        assert changed == (name in trainable), name
        assert (p.grad is not None) == (name in trainable), name


def test_loss_uses_valid_layers_only() -> None:
    gt = torch.tensor([2.0, 3.0, 4.0, 0.0]).reshape(1, 1, 2, 1, 2)  # layer 2 has no surface on pixel 2
    log_depth = torch.log(torch.tensor([1.0, 5.0, 4.0, 7.0])).reshape(1, 1, 2, 1, 2)
    pred = LDIPrediction(depth=log_depth.exp(), log_depth=log_depth, conf=torch.ones_like(log_depth))
    loss, details = ldi_loss(pred, gt, config=LDIProbeConfig(loss="l1_log"))
    # valid entries: 2 vs 1, 3 vs 5, 4 vs 4 (the 7 predicted where there is no surface is ignored)
    mean_err = (math.log(2.0) + math.log(5 / 3)) / 3
    assert math.isclose(float(loss), mean_err, rel_tol=1e-6)
    assert math.isclose(float(details["l1_log_l1"]), 1.5 * mean_err, rel_tol=1e-6)
    assert math.isclose(float(details["l1_log_l2"]), 0.0, abs_tol=1e-7)
    # confidence-weighted: c·err - α log c with c = 2 everywhere
    pred2 = replace(pred, conf=torch.full_like(log_depth, 2.0))
    loss2, _ = ldi_loss(pred2, gt, config=LDIProbeConfig(loss="conf_l1_log", conf_alpha=0.5))
    assert math.isclose(float(loss2), 2 * mean_err - 0.5 * math.log(2.0), rel_tol=1e-6)
    with pytest.raises(ValueError, match="gt_ldi"):
        ldi_loss(pred, torch.zeros_like(gt), config=LDIProbeConfig())


def test_few_steps_of_probe_training_lower_the_loss(backbone: VGGT) -> None:
    probe = LDIProbe(backbone, LDIHead.from_depth_head(depth_head_of(backbone), num_layers=L))
    optimizer = torch.optim.Adam([p for p in probe.parameters() if p.requires_grad], lr=3e-2)
    images = torch.rand(2, 2, 3, 56, 56)
    gt = torch.linspace(1.0, 3.0, L)[None, None, :, None, None].expand(2, 2, L, 56, 56).contiguous()
    losses = []
    for _ in range(8):
        loss, _ = ldi_loss(probe(images), gt, config=LDIProbeConfig())
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0], losses


def test_average_ldi_by_hand() -> None:
    # Two views, 3 layers, 1x2 pixels; 0 = no surface; layer 3 is never hit.
    a = torch.tensor([[[2.0, 4.0]], [[0.0, 8.0]], [[0.0, 0.0]]])
    b = torch.tensor([[[4.0, 0.0]], [[6.0, 0.0]], [[0.0, 0.0]]])
    avg = average_ldi([a[None], b[None]])  # two batches of one view
    torch.testing.assert_close(avg.mean_scalar, torch.tensor([10 / 3, 7.0, 24 / 5]))
    expected_map = torch.tensor([[[3.0, 4.0]], [[6.0, 8.0]], [[4.8, 4.8]]])
    torch.testing.assert_close(avg.mean_map, expected_map)
    assert avg.predict("mean_scalar", num_views=2).shape == (2, 3, 1, 2)
    torch.testing.assert_close(avg.predict("mean_map", num_views=1)[0], expected_map)
    with pytest.raises(ValueError, match="no valid"):
        average_ldi([torch.zeros(1, 3, 1, 2)])


def test_view_metrics_alignment_and_counting() -> None:
    torch.manual_seed(1)
    gt = torch.rand(2, 3, 8, 8, dtype=torch.float64) + 1.0  # [N, L, H, W]
    gt[0, 2] = 0.0  # view 0 has no layer 3
    gt[1, 2, :, 1:] = 0.0  # view 1 has 8 pixels of layer 3: below min_valid = 16
    pred = 3.0 * gt + 0.5  # affine per layer: perfect after alignment
    m = ldi_view_metrics(pred, gt, alignment=AlignmentConfig(mode="lstsq"), min_valid=16)
    assert m.counted.tolist() == [[True, True, False], [True, True, False]]
    torch.testing.assert_close(m.abs_rel[m.counted], torch.zeros(4, dtype=torch.float64), atol=1e-9, rtol=0)
    torch.testing.assert_close(m.delta1[m.counted], torch.ones(4, dtype=torch.float64))
    assert m.has_any.all() and float(m.abs_rel_all.abs().max()) < 1e-9
    # A wrong layer shows up in its own column and in the pooled score.
    pred[:, 1] = torch.rand(2, 8, 8, dtype=torch.float64) + 1.0
    m = ldi_view_metrics(pred, gt, alignment=AlignmentConfig(mode="lstsq"), min_valid=16)
    assert float(m.abs_rel[:, 0].max()) < 1e-9 and bool((m.abs_rel[:, 1] > 0.01).all())
    assert bool((m.abs_rel_all > 0.005).all())


def test_raises(backbone: VGGT) -> None:
    head = LDIHead.from_depth_head(depth_head_of(backbone), num_layers=L)
    taps, grid = _taps(backbone, 1, 1)
    with pytest.raises(ValueError, match="taps"):
        head(taps[:3], grid=grid)
    with pytest.raises(ValueError, match="grid"):
        head(taps, grid=(grid[0], grid[1] + 1))
    with pytest.raises(ValueError, match="num_layers"):
        LDIHeadConfig(num_layers=0)
    with pytest.raises(ValueError, match="output_dim"):
        LDIHeadConfig(dpt=replace(depth_head_of(backbone).config, output_dim=4))
    with pytest.raises(ValueError, match="depth_head"):
        depth_head_of(torch.nn.Linear(2, 2))
    views = Views(
        images=torch.rand(1, 3, 4, 4),
        depth=torch.ones(1, 4, 4),
        valid=torch.ones(1, 4, 4, dtype=torch.bool),
        K=torch.eye(3)[None],
        cam_from_world=torch.eye(4)[None],
    )
    with pytest.raises(ValueError, match="ldi"):
        probe_views(collate([Z3DSample(sources=views, targets=views)]), num_layers=L)


def test_probe_views_pads_and_normalises() -> None:
    depth = torch.full((1, 4, 4), 2.0)
    views = Views(
        images=torch.rand(1, 3, 4, 4),
        depth=depth,
        valid=depth > 0,
        K=torch.eye(3)[None],
        cam_from_world=torch.eye(4)[None],
        ldi=torch.stack([depth, 2 * depth], dim=1),  # [1, 2, 4, 4]
    )
    images, gt, scale = probe_views(collate([Z3DSample(sources=views, targets=views)]), num_layers=L)
    assert images.shape == (1, 2, 3, 4, 4) and gt.shape == (1, 2, L, 4, 4)
    assert scale.tolist() == [2.0]
    assert gt[0, :, 0].unique().tolist() == [1.0] and gt[0, :, 1].unique().tolist() == [2.0]
    assert gt[0, :, 2:].abs().sum() == 0  # padded layers: no surface


def test_config_roundtrip(backbone: VGGT, tmp_path: Path) -> None:
    head = LDIHead.from_depth_head(depth_head_of(backbone), num_layers=L)
    with torch.no_grad():
        head.last_layer.weight.add_(0.01 * torch.randn_like(head.last_layer.weight))
    save_ldi_head(head, tmp_path / "probe", backbone_dir="somewhere")
    loaded = load_ldi_head(tmp_path / "probe")
    assert loaded.config == head.config
    taps, grid = _taps(backbone, 1, 2)
    with torch.no_grad():
        torch.testing.assert_close(loaded(taps, grid=grid).depth, head(taps, grid=grid).depth)
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_ldi_head(tmp_path / "nothing")


def test_markdown_table_marks_best_and_second() -> None:
    rows = [{"m": "a", "x": 0.3, "y": 0.1}, {"m": "b", "x": 0.1, "y": None}, {"m": "c", "x": 0.2, "y": 0.5}]
    text = markdown_table(rows, [("m", "M"), ("x", "X"), ("y", "Y")], rank={"x": False, "y": True})
    lines = text.splitlines()
    assert lines[0] == "| M | X | Y |" and len(lines) == 5
    assert "**0.100**" in lines[3] and "<u>0.200</u>" in lines[4] and "| 0.300 |" in lines[2]
    assert "**0.500**" in lines[4] and "–" in lines[3]
    assert spread_indices(10, 3) == [0, 4, 9] and spread_indices(3, None) == [0, 1, 2]


def _tiny_world(root: Path) -> Path:
    """Two train scenes and one test scene of the toy world at 56 px, 4 views, 4 LDI layers, mined 1to1."""
    from z3d.data.mining import MiningConfig, mine_scene
    from z3d.world.generate import WorldConfig, write_generated_scene
    from z3d.world.renderer import RenderConfig

    for split, count in (("train", 2), ("test", 1)):
        cfg = WorldConfig(
            split=split,
            seed=3,
            num_views=4,
            width=56,
            height=56,
            furniture_root=None,
            render=replace(RenderConfig(), ldi_layers=L),
        )
        for index in range(count):
            summary = write_generated_scene(cfg, index, str(root))
            mine_scene(Path(summary.path), mining_config=MiningConfig(settings=((1, 1),)))
    return root


def test_cli_probe_ldi_smoke(backbone: VGGT, tmp_path: Path) -> None:
    from z3d.cli.probe import app

    world = _tiny_world(tmp_path / "world")
    ckpt = save_pretrained(backbone, tmp_path / "backbone", arch="vggt_toy")
    out = tmp_path / "out"
    args = ["ldi", "--backbone", str(ckpt), "--data", str(world), "--out", str(out), "--steps", "3"]
    result = CliRunner().invoke(app, [*args, "--batch-size", "2", "--max-eval-samples", "2", "--cpu"])
    assert result.exit_code == 0, result.output
    table = (out / "ldi.md").read_text()
    assert "VGGT-LDI (linear probe)" in table and "Avg LDI (per-pixel mean)" in table
    rows = json.loads((out / "ldi.json").read_text())["rows"]
    assert [r["key"] for r in rows] == ["avg_mean_map", "avg_mean_scalar", "init", "probe"]
    for row in rows:
        assert 0.0 <= row["abs_rel"] < 10.0 and 0.0 <= row["delta1"] <= 1.0 and row["num_views"] > 0
    assert load_ldi_head(out / "train" / "model").config.num_layers == L
    again = CliRunner().invoke(app, args)  # a finished probe is never replaced unasked
    assert again.exit_code == 2 and "--overwrite" in again.output
    bad = CliRunner().invoke(app, [*args, "--eval-split", "ood", "--overwrite"])
    assert bad.exit_code == 1 and "ood" in bad.output
