"""Layer-subset analysis: the cases, exactness of the full decode, the rows, table, figure and CLI."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib
import pytest
import torch
from typer.testing import CliRunner

from z3d.backbones.base import FILL_MODES, fill_taps
from z3d.backbones.checkpoint import save_pretrained
from z3d.backbones.vggt import VGGT, vggt_toy_config
from z3d.data.sample import Views, Z3DSample, collate
from z3d.probes.layers import (
    ABS_REL_VS_FULL,
    ABS_REL_VS_GT,
    DELTA1_VS_GT,
    LayerAnalysisConfig,
    SubsetCase,
    analyze_layers,
    decode_subsets,
    layer_figure,
    layer_table_markdown,
    subset_cases,
)

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def backbone() -> VGGT:
    torch.manual_seed(0)
    return VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=56)).eval()


def _views(S: int, *, with_depth: bool = True) -> Views:
    depth = torch.rand(S, 56, 56) + 1.0 if with_depth else torch.zeros(S, 56, 56)
    return Views(
        images=torch.rand(S, 3, 56, 56),
        depth=depth,
        valid=depth > 0,
        K=torch.eye(3).expand(S, 3, 3),
        cam_from_world=torch.eye(4).expand(S, 4, 4),
    )


def test_subset_cases_count_and_order() -> None:
    cases = subset_cases(4, FILL_MODES)
    assert len(cases) == 14 * 3 + 1 == len(set(cases))  # the full set once: its fill does not matter
    assert [c.fill for c in cases if len(c.taps) == 4] == [None]
    assert {c.taps for c in cases} == {
        tuple(k for k in range(4) if mask >> k & 1) for mask in range(1, 16)
    }  # every non-empty subset
    assert [len(c.taps) for c in cases] == sorted(len(c.taps) for c in cases)
    assert len(subset_cases(4, ("zeros",))) == 15 and len(subset_cases(2, FILL_MODES)) == 2 * 3 + 1
    with pytest.raises(ValueError, match="fill_modes"):
        LayerAnalysisConfig(fill_modes=("nearest",))  # type: ignore[arg-type]


@pytest.mark.parametrize(("B", "S_src", "S_tgt"), [(1, 1, 1), (2, 2, 1)])
def test_decode_subsets_shapes_and_exact_full_decode(backbone: VGGT, B: int, S_src: int, S_tgt: int) -> None:
    src, tgt = torch.rand(B, S_src, 3, 56, 56), torch.rand(B, S_tgt, 3, 56, 56)
    cases = subset_cases(4, FILL_MODES)
    full, depths = decode_subsets(backbone, src, tgt, cases=cases)
    assert full.shape == (B, S_tgt, 56, 56) and set(depths) == set(cases)
    assert all(d.shape == full.shape for d in depths.values())
    assert torch.equal(depths[SubsetCase(taps=(0, 1, 2, 3), fill=None)], full)
    # Independently: encode jointly, keep the targets, decode all taps through fill_taps.
    with torch.no_grad():
        tokens = backbone.encode(torch.cat([src, tgt], dim=1))
        targets = [t[:, S_src:] for t in tokens.patch_taps()]
        all_taps = fill_taps(dict(enumerate(targets)), num_taps=4, fill="zeros")
        assert torch.equal(backbone.decode_depth(all_taps, grid=tokens.grid).depth, full)
        # replicate of one tap = that tap in all four DPT inputs
        one = backbone.decode_depth([targets[2]] * 4, grid=tokens.grid).depth
    assert torch.equal(depths[SubsetCase(taps=(2,), fill="replicate")], one)
    assert not torch.equal(depths[SubsetCase(taps=(2,), fill="zeros")], full)


def test_analyze_layers_rows_table_and_figure(backbone: VGGT, tmp_path: Path) -> None:
    samples = [
        collate([Z3DSample(sources=_views(1), targets=_views(2)) for _ in range(2)]),
        collate([Z3DSample(sources=_views(1), targets=_views(2, with_depth=False))]),  # no GT: skipped vs GT
    ]
    rows = analyze_layers(backbone, samples)
    assert len(rows) == 43
    full = [r for r in rows if r["fill"] == "–"]
    assert len(full) == 1 and full[0]["subset"] == "+".join(map(str, backbone.tap_layers))
    assert full[0][ABS_REL_VS_FULL] == 0.0
    partial = [r for r in rows if r["fill"] != "–"]
    assert all(r[ABS_REL_VS_FULL] >= 0.0 for r in partial)
    assert any(r[ABS_REL_VS_FULL] > 0.0 for r in partial if r["fill"] == "zeros")
    for r in rows:
        assert r["num_views"] == 6 and 0.0 <= r[DELTA1_VS_GT] <= 1.0 and r[ABS_REL_VS_GT] > 0.0
    assert {r["fill"] for r in partial} == set(FILL_MODES)
    table = layer_table_markdown(rows)
    assert len(table.splitlines()) == 2 + 43 and "| 0+1+2+3 | – | 0.0000 |" in table
    backend = matplotlib.get_backend()
    path = layer_figure(rows, tmp_path / "fig" / "layers.png", title="tiny")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert matplotlib.get_backend() == backend  # no global backend switch


def test_cli_analyze_layers_smoke(backbone: VGGT, tmp_path: Path) -> None:
    from z3d.cli.analyze import app
    from z3d.data.mining import MiningConfig, mine_scene
    from z3d.data.overlap import box_room_scene
    from z3d.data.scene import write_scene

    root = tmp_path / "data"
    scene = box_room_scene("room", num_views=6, height=56, width=56, split="test", seed=0)
    mine_scene(write_scene(scene, root), mining_config=MiningConfig(settings=((1, 1),)))
    ckpt = save_pretrained(backbone, tmp_path / "backbone", arch="vggt_toy")
    out = tmp_path / "out"
    args = ["layers", "--backbone", str(ckpt), "--data", str(root), "--split", "test", "--out", str(out)]
    result = CliRunner().invoke(app, [*args, "--max-samples", "2", "--fill", "replicate,zeros"])
    assert result.exit_code == 0, result.output
    rows = json.loads((out / "layers.json").read_text())["rows"]
    assert len(rows) == 14 * 2 + 1 and rows[-1][ABS_REL_VS_FULL] == 0.0
    assert (out / "layers.md").read_text().startswith("# Layer-subset analysis (VGGT)")
    assert (out / "layers.png").stat().st_size > 0
    bad = CliRunner().invoke(app, [*args[:-1], str(tmp_path / "out2"), "--fill", "nearest"])
    assert bad.exit_code == 1 and "fill_modes" in bad.output
