"""Layer-subset analysis (supplement §5, DECISIONS §2): which DPT taps carry the depth?

Real target tokens are decoded through every non-empty subset of the backbone's DPT taps;
the taps left out are completed by each fill mode of
:func:`~z3d.backbones.base.fill_taps` (``replicate``, ``zeros``, ``source_mean``). The full
set needs no filling and appears once. For 4 taps that is 14 × 3 + 1 = 43 decodes.

Protocol (DECISIONS §1–2):

- Targets are encoded jointly with the sources (sources first), as Z3D's target tokens are;
  ``source_mean`` fills from the sources encoded *alone*, which is all inference has.
- **vs full**: AbsRel of the subset decode against the full-layer decode of the same tokens,
  with no alignment (same model, same units); the full set scores exactly 0.
- **vs GT**: AbsRel and δ<1.25 against GT depth after the project's per-view alignment
  (DECISIONS §13); views without valid GT are skipped there.

Each score is a mean over target views. Results are a list of dicts (one row per decode), a
Markdown table and a bar figure (matplotlib's Agg canvas, no pyplot state).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from z3d.backbones.base import FILL_MODES, FillMode, fill_taps
from z3d.data.sample import Z3DSample
from z3d.eval.metrics import AlignmentConfig, abs_rel, evaluate_depth
from z3d.eval.metrics.names import ABS_REL, DELTA1
from z3d.probes.ldi import markdown_table
from z3d.utils.shapes import check_shapes

ABS_REL_VS_FULL = "abs_rel_vs_full"
ABS_REL_VS_GT = "abs_rel_vs_gt"
DELTA1_VS_GT = "delta1_vs_gt"


@dataclass(frozen=True, kw_only=True)
class LayerAnalysisConfig:
    """Which decodes and how they are scored.

    Attributes:
        fill_modes: fill modes of the partial subsets.
        alignment: per-view alignment of the GT comparison (DECISIONS §13).
    """

    fill_modes: tuple[FillMode, ...] = FILL_MODES
    alignment: AlignmentConfig = AlignmentConfig()

    def __post_init__(self) -> None:
        bad = [m for m in self.fill_modes if m not in FILL_MODES]
        if bad or not self.fill_modes:
            raise ValueError(
                f"LayerAnalysisConfig.fill_modes: need a non-empty subset of {FILL_MODES}, got {bad}"
            )


@dataclass(frozen=True)
class SubsetCase:
    """One decode: the tap positions kept and the fill mode (None for the full set)."""

    taps: tuple[int, ...]
    fill: FillMode | None


def subset_cases(num_taps: int, fill_modes: Sequence[FillMode] = FILL_MODES) -> list[SubsetCase]:
    """Every non-empty subset of ``range(num_taps)`` × fill mode, the full set once, by size."""
    cases = []
    for size in range(1, num_taps + 1):
        for taps in itertools.combinations(range(num_taps), size):
            modes: Sequence[FillMode | None] = [None] if size == num_taps else fill_modes
            cases += [SubsetCase(taps=taps, fill=mode) for mode in modes]
    return cases


@torch.no_grad()
def decode_subsets(
    backbone: nn.Module,
    src_images: torch.Tensor,
    tgt_images: torch.Tensor,
    *,
    cases: Sequence[SubsetCase],
) -> tuple[torch.Tensor, dict[SubsetCase, torch.Tensor]]:
    """The full-layer decode of the targets and the decode of every case.

    Args:
        backbone: a :class:`~z3d.backbones.base.TokenBackbone`.
        src_images: source views (RGB in [0, 1]).
        tgt_images: target views.
        cases: the decodes (:func:`subset_cases`).

    Returns:
        ``(full_depth, {case: depth})``.

    Shapes:
        src_images B S_src 3 H W, tgt_images B S_tgt 3 H W -> depths B S_tgt H W
    """
    check_shapes(src_images=(src_images, "B S_src 3 H W"), tgt_images=(tgt_images, "B S_tgt 3 H W"))
    num_src = src_images.shape[1]
    joint = backbone.encode(torch.cat([src_images, tgt_images], dim=1))  # sources first (DECISIONS §1)
    targets = [t[:, num_src:].float() for t in joint.patch_taps()]  # L x [B, S_tgt, P, C]
    sources = None
    if any(c.fill == "source_mean" for c in cases):
        sources = [t.float() for t in backbone.encode(src_images).patch_taps()]  # sources alone
    full = backbone.decode_depth(targets, grid=joint.grid).depth  # [B, S_tgt, H, W]
    depths = {}
    for case in cases:
        if case.fill is None:
            if len(case.taps) != len(targets):
                raise ValueError(f"cases: {case} leaves taps out but has no fill mode")
            depths[case] = full  # the same decode: its error against itself is exactly 0
        else:
            kept = {k: targets[k] for k in case.taps}
            taps = fill_taps(kept, num_taps=len(targets), fill=case.fill, source_taps=sources)
            depths[case] = backbone.decode_depth(taps, grid=joint.grid).depth
    return full, depths


class _CaseScores:
    """Running sums of one case's per-view scores."""

    def __init__(self) -> None:
        self.vs_full = 0.0
        self.num_views = 0
        self.vs_gt = torch.zeros(2, dtype=torch.float64)  # abs_rel, delta1
        self.num_gt_views = 0

    def add(
        self, depth: torch.Tensor, full: torch.Tensor, gt: torch.Tensor, config: LayerAnalysisConfig
    ) -> None:
        """Shapes: depth, full, gt N H W."""
        self.vs_full += float(abs_rel(depth, full).sum())
        self.num_views += depth.shape[0]
        has_gt = (torch.isfinite(gt) & (gt > 0)).flatten(1).any(1)  # [N]
        if bool(has_gt.any()):
            scores = evaluate_depth(depth[has_gt], gt[has_gt], config=config.alignment)
            self.vs_gt += torch.stack([scores[ABS_REL].sum(), scores[DELTA1].sum()])
            self.num_gt_views += int(has_gt.sum())

    def summary(self) -> dict[str, float | None]:
        n, m = self.num_views, self.num_gt_views
        return {
            ABS_REL_VS_FULL: self.vs_full / n if n else None,
            ABS_REL_VS_GT: float(self.vs_gt[0]) / m if m else None,
            DELTA1_VS_GT: float(self.vs_gt[1]) / m if m else None,
            "num_views": n,
        }


def analyze_layers(
    backbone: nn.Module,
    samples: Iterable[Z3DSample],
    *,
    config: LayerAnalysisConfig | None = None,
) -> list[dict[str, Any]]:
    """Decode the target views of batched ``samples`` through every tap subset and score them.

    Args:
        backbone: a :class:`~z3d.backbones.base.TokenBackbone` with a depth head.
        samples: batched samples (``collate``); target depth is the GT.
        config: fill modes and alignment.

    Returns:
        One row per decode, in :func:`subset_cases` order: ``subset`` (tap layers joined by
        ``+``), ``layers``, ``num_taps``, ``fill`` (``"–"`` for the full set), ``abs_rel_vs_full``,
        ``abs_rel_vs_gt``, ``delta1_vs_gt``, ``num_views``.
    """
    config = config or LayerAnalysisConfig()
    tap_layers = tuple(backbone.tap_layers)
    cases = subset_cases(len(tap_layers), config.fill_modes)
    scores = {case: _CaseScores() for case in cases}
    device = next(backbone.parameters()).device
    for sample in samples:
        src = sample.sources.images.to(device)
        tgt = sample.targets.images.to(device)
        full, depths = decode_subsets(backbone, src, tgt, cases=cases)
        gt = sample.targets.depth.reshape(-1, *full.shape[-2:]).double()  # [B*S_tgt, H, W]
        full_views = full.reshape(gt.shape).double().cpu()
        for case, depth in depths.items():
            scores[case].add(depth.reshape(gt.shape).double().cpu(), full_views, gt, config)
    rows = []
    for case in cases:
        layers = [tap_layers[k] for k in case.taps]
        rows.append(
            {
                "subset": "+".join(str(i) for i in layers),
                "layers": layers,
                "num_taps": len(layers),
                "fill": case.fill or "–",
                **scores[case].summary(),
            }
        )
    return rows


def layer_table_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """The analysis as a Markdown table (best / second best marked per column)."""
    columns = [
        ("subset", "Layers"),
        ("fill", "Fill"),
        (ABS_REL_VS_FULL, "AbsRel vs full ↓"),
        (ABS_REL_VS_GT, "AbsRel vs GT ↓"),
        (DELTA1_VS_GT, "δ<1.25 vs GT ↑"),
    ]
    rank = {ABS_REL_VS_FULL: False, ABS_REL_VS_GT: False, DELTA1_VS_GT: True}
    # The full set is 0 against itself by construction: rank the partial subsets only.
    return markdown_table(rows, columns, rank=rank, rank_rows=[r["fill"] != "–" for r in rows], digits=4)


def layer_figure(rows: Sequence[Mapping[str, Any]], path: str | Path, *, title: str = "") -> Path:
    """Bar chart of AbsRel vs the full decode and vs GT per subset and fill mode, saved as PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from z3d.utils.io import atomic_path

    subsets = list(dict.fromkeys(r["subset"] for r in rows))
    fills = list(dict.fromkeys(r["fill"] for r in rows if r["fill"] != "–"))
    width = 0.8 / max(1, len(fills))
    fig = Figure(figsize=(max(8.0, 0.6 * len(subsets) * max(1, len(fills)) / 2), 6.5), layout="constrained")
    FigureCanvasAgg(fig)  # the Agg canvas, without touching pyplot's global backend
    axes = fig.subplots(2, 1, sharex=True)
    for ax, key, label in (
        (axes[0], ABS_REL_VS_FULL, "AbsRel vs full decode"),
        (axes[1], ABS_REL_VS_GT, "AbsRel vs GT"),
    ):
        for j, fill in enumerate(fills):
            xs, ys = [], []
            for i, subset in enumerate(subsets):
                row = next((r for r in rows if r["subset"] == subset and r["fill"] == fill), None)
                if row is not None and row.get(key) is not None:
                    xs.append(i + (j - (len(fills) - 1) / 2) * width)
                    ys.append(row[key])
            ax.bar(xs, ys, width=width, label=fill)
        full = [
            (i, r[key]) for i, s in enumerate(subsets) for r in rows if r["subset"] == s and r["fill"] == "–"
        ]
        if full and full[0][1] is not None:
            ax.bar([full[0][0]], [full[0][1]], width=width, color="black", label="all taps")
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    handles, labels = axes[1].get_legend_handles_labels()
    fig.legend(
        handles, labels, loc="outside upper center", ncols=len(labels), title="fill of the missing taps"
    )
    axes[1].set_xticks(
        range(len(subsets)), [f"{{{s.replace('+', ',')}}}" for s in subsets], rotation=45, ha="right"
    )
    axes[1].set_xlabel("DPT tap layers decoded from the target tokens")
    if title:
        axes[0].set_title(title)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    return path
