"""The linear LDI probe (paper §3.1, DATA_EVAL.md §5): do a 3DFM's features know hidden surfaces?

The probe is a copy of the backbone's own DPT depth head whose last 1x1 conv
(``scratch.output_conv2[2]``, 2 channels: depth logit, confidence logit) is widened to 2·L
channels: L depth logits, then L confidence logits. Every depth channel starts as the original
depth channel and every confidence channel as the original confidence channel, so before
training each layer predicts the backbone's depth. Only that conv is trained; on the frozen
DPT features it is a per-pixel linear map, which is what makes this a linear probe.

Choices the paper leaves open (DATA_EVAL.md §5.2, §6 q5), all config fields:

- **Targets.** The views of a sample are its sources then its targets, encoded jointly; each
  view's GT LDI (``0`` = no surface) is divided by the sample's median valid GT depth of view 0
  (DECISIONS §5's scale), because a 3DFM's depth is only defined up to scale.
- **Loss** (valid layer pixels only, mean over every valid (view, layer, pixel) of the batch):
  ``conf_l1_log`` (default) ``c·|log d̂ - log d| - α·log c``, VGGT's aleatoric form, so the
  confidence maps are trained too; ``l1_log`` plain ``|log d̂ - log d|``.
- **Metrics.** Per view and per layer, the prediction is aligned to that layer's GT by the
  project's depth alignment (DECISIONS §13: IRLS scale + shift) on that layer's valid pixels;
  a layer counts for a view when it has at least ``min_valid`` valid pixels. Per-layer AbsRel
  and δ<1.25 are means over the views where the layer counts; "all" pools every counted
  (layer, pixel) of a view after its per-layer alignment, then averages over views.
- **Average-LDI baseline.** Per pixel and layer, the mean of the normalised GT over the
  training samples where that layer has a surface (``mean_map``); pixels never hit take the
  layer's scalar mean. ``mean_scalar`` predicts each layer's scalar mean everywhere. Both are
  scored with the same alignment (a constant map can only be scaled: the alignment falls back
  to scale-only, so ``mean_scalar`` is the best constant).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import torch
from torch import nn

from z3d.data.sample import Z3DSample
from z3d.eval.metrics import AlignmentConfig, align_with_config, depth_metrics
from z3d.eval.metrics.names import ABS_REL, DELTA1, METRIC_INFO
from z3d.heads.dpt import DPTHead, DPTHeadConfig, activate
from z3d.utils.shapes import check_shapes

ProbeLoss = Literal["conf_l1_log", "l1_log"]
AverageKind = Literal["mean_map", "mean_scalar"]
AVERAGE_KINDS: tuple[AverageKind, ...] = ("mean_map", "mean_scalar")


# -- the probe head ------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class LDIHeadConfig:
    """The widened head.

    Attributes:
        dpt: config of the backbone's depth head (``output_dim`` 2: depth, confidence).
        num_layers: LDI layers predicted (the first L surfaces along each ray).
    """

    dpt: DPTHeadConfig = DPTHeadConfig()
    num_layers: int = 4

    def __post_init__(self) -> None:
        if self.num_layers < 1:
            raise ValueError(f"LDIHeadConfig.num_layers: must be >= 1, got {self.num_layers}")
        if self.dpt.output_dim != 2:
            raise ValueError(
                f"LDIHeadConfig.dpt.output_dim: a depth head has 2 outputs (depth, conf), got {self.dpt.output_dim}"
            )


@dataclass(frozen=True)
class LDIPrediction:
    """L depth layers per view. Shapes: depth, log_depth, conf B S L H W."""

    depth: torch.Tensor
    log_depth: torch.Tensor
    conf: torch.Tensor


class LDIHead(nn.Module):
    """A DPT depth head whose last 1x1 conv outputs L depth + L confidence logits.

    Everything but :attr:`last_layer` is frozen (``requires_grad=False``).

    Args:
        config: the head configuration.
    """

    def __init__(self, config: LDIHeadConfig):
        super().__init__()
        self.config = config
        self.dpt = DPTHead(replace(config.dpt, output_dim=2 * config.num_layers))
        self.dpt.requires_grad_(False)
        self.last_layer.requires_grad_(True)

    @property
    def last_layer(self) -> nn.Conv2d:
        """The trained 1x1 conv, ``head_features_2 -> 2·L``."""
        return self.dpt.scratch.output_conv2[2]

    @classmethod
    def from_depth_head(cls, depth_head: DPTHead, *, num_layers: int = 4) -> LDIHead:
        """Copy ``depth_head``; each new depth / conf channel starts as the original one."""
        head = cls(LDIHeadConfig(dpt=depth_head.config, num_layers=num_layers))
        source = depth_head.state_dict()
        prefix = "scratch.output_conv2.2."
        missing, unexpected = head.dpt.load_state_dict(
            {k: v for k, v in source.items() if not k.startswith(prefix)}, strict=False
        )
        if unexpected or sorted(missing) != [prefix + "bias", prefix + "weight"]:
            raise ValueError(f"LDIHead.from_depth_head: unexpected keys {unexpected}, missing {missing}")
        weight, bias = source[prefix + "weight"], source[prefix + "bias"]  # [2, F2, 1, 1], [2]
        rows = [0] * num_layers + [1] * num_layers  # L depth copies, then L conf copies
        with torch.no_grad():
            head.last_layer.weight.copy_(weight[rows])  # [2L, F2, 1, 1]
            head.last_layer.bias.copy_(bias[rows])  # [2L]
        return head

    def forward(self, taps: Sequence[torch.Tensor], *, grid: tuple[int, int]) -> LDIPrediction:
        """Decode L depth layers from patch tokens at every DPT tap.

        Args:
            taps: one ``[B, S, P, C]`` tensor per tap (special tokens dropped).
            grid: the patch grid (h, w), ``P = h·w``.

        Returns:
            The :class:`LDIPrediction` (depth in the backbone's units).

        Shapes:
            taps[k]: B S P C -> depth, log_depth, conf: B S L H W
        """
        if len(taps) != len(self.config.dpt.out_channels):
            raise ValueError(f"LDIHead: expected {len(self.config.dpt.out_channels)} taps, got {len(taps)}")
        dims = check_shapes(**{f"taps[{k}]": (t, "B S P C") for k, t in enumerate(taps)})
        if dims and dims["P"] != grid[0] * grid[1]:
            raise ValueError(
                f"LDIHead: taps have P={dims['P']} tokens, the grid {grid} needs {grid[0] * grid[1]}"
            )
        B, S = taps[0].shape[:2]
        chunk = self.config.dpt.frames_chunk_size or S
        raw = []
        for start in range(0, S, chunk):  # frames are independent: chunking only bounds memory
            frames = [t[:, start : start + chunk] for t in taps]  # [B, s, P, C] each
            out = self.dpt.forward_raw(frames, grid=grid)  # [B*s, 2L, H, W]
            raw.append(out.reshape(B, -1, *out.shape[1:]))  # [B, s, 2L, H, W]
        logits = torch.cat(raw, dim=1)  # [B, S, 2L, H, W]
        L = self.config.num_layers
        depth_logits, conf_logits = logits[:, :, :L], logits[:, :, L:]  # [B, S, L, H, W] each
        depth = activate(depth_logits, self.config.dpt.activation)
        # With exp the logit is log depth exactly (and finite where exp overflows).
        exact = self.config.dpt.activation == "exp"
        log_depth = depth_logits if exact else torch.log(depth.clamp_min(1e-6))
        conf = activate(conf_logits, self.config.dpt.conf_activation)
        return LDIPrediction(depth=depth, log_depth=log_depth, conf=conf)


def depth_head_of(backbone: nn.Module) -> DPTHead:
    """The backbone's DPT depth head (VGGT, WorldMirror); ValueError when it has none."""
    head = getattr(backbone, "depth_head", None)
    if not isinstance(head, DPTHead):
        raise ValueError(f"backbone: {type(backbone).__name__} has no DPT depth_head to probe")
    return head


class LDIProbe(nn.Module):
    """A frozen backbone + the :class:`LDIHead` on its DPT taps.

    Args:
        backbone: a 3DFM implementing :class:`~z3d.backbones.base.TokenBackbone` (frozen here).
        head: the probe head.
    """

    def __init__(self, backbone: nn.Module, head: LDIHead):
        super().__init__()
        self.backbone = backbone.eval().requires_grad_(False)
        self.head = head

    def train(self, mode: bool = True) -> LDIProbe:
        super().train(mode)
        self.backbone.eval()  # frozen: never in training mode
        return self

    def forward(self, images: torch.Tensor) -> LDIPrediction:
        """Images ``[B, S, 3, H, W]`` in [0, 1] -> L depth layers per view."""
        check_shapes(images=(images, "B S 3 H W"))
        taps, grid = encode_taps(self.backbone, images)
        return self.head(taps, grid=grid)


@torch.no_grad()
def encode_taps(backbone: nn.Module, images: torch.Tensor) -> tuple[list[torch.Tensor], tuple[int, int]]:
    """Patch tokens (float32) at every DPT tap, the views encoded jointly, without a graph.

    Shapes:
        images B S 3 H W -> L x [B, S, P, C], grid (h, w)
    """
    tokens = backbone.encode(images)
    return [t.float() for t in tokens.patch_taps()], tokens.grid


# -- data, loss ---------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class LDIProbeConfig:
    """The probe, its loss and its metrics.

    Attributes:
        num_layers: LDI layers (DATA_EVAL.md §5.1: 4).
        loss: ``conf_l1_log`` or ``l1_log`` (module docstring).
        conf_alpha: weight of ``-log c`` in ``conf_l1_log``.
        min_valid: valid pixels a (view, layer) needs to be scored.
        alignment: per-layer alignment before the metrics (DECISIONS §13).
    """

    num_layers: int = 4
    loss: ProbeLoss = "conf_l1_log"
    conf_alpha: float = 0.2
    min_valid: int = 16
    alignment: AlignmentConfig = AlignmentConfig()


def probe_views(sample: Z3DSample, *, num_layers: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Images, normalised GT LDI and the normalising scale of a batched sample.

    Views are the sources then the targets; the LDI is zero-padded (no surface) or cut to
    ``num_layers``; the scale is the median valid GT depth of view 0 (DECISIONS §5).

    Shapes:
        -> images B S 3 H W, gt_ldi B S L H W (scale units), scale B
    """
    from z3d.model import source_depth_scale

    if sample.sources.ldi is None or sample.targets.ldi is None:
        raise ValueError(
            "sample.ldi: the scenes have no ldi.npy (generate with `z3d world generate --ldi-layers 4`)"
        )
    images = torch.cat([sample.sources.images, sample.targets.images], dim=1)  # [B, S, 3, H, W]
    ldi = torch.cat([sample.sources.ldi, sample.targets.ldi], dim=1)  # [B, S, L', H, W]
    if ldi.shape[2] < num_layers:
        ldi = torch.nn.functional.pad(ldi, (0, 0, 0, 0, 0, num_layers - ldi.shape[2]))
    ldi = ldi[:, :, :num_layers].float()  # [B, S, L, H, W]
    scale = source_depth_scale(sample.sources.depth, sample.sources.valid).float()  # [B]
    return images, ldi / scale[:, None, None, None, None], scale


def ldi_loss(
    pred: LDIPrediction, gt_ldi: torch.Tensor, *, config: LDIProbeConfig
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The probe's loss on valid layer pixels only (module docstring).

    Returns:
        ``(total, details)``; details hold ``l1_log`` and ``l1_log_l{k}`` (k from 1) where layer k
        has valid pixels.

    Shapes:
        pred.*: B S L H W; gt_ldi: B S L H W (0 = no surface)
    """
    check_shapes(**{"pred.log_depth": (pred.log_depth, "B S L H W"), "gt_ldi": (gt_ldi, "B S L H W")})
    valid = torch.isfinite(gt_ldi) & (gt_ldi > 0)  # [B, S, L, H, W]
    if not bool(valid.any()):
        raise ValueError("gt_ldi: no valid layer pixel in the batch")
    log_gt = torch.log(torch.where(valid, gt_ldi, torch.ones_like(gt_ldi)))
    err = (pred.log_depth.float() - log_gt).abs()  # [B, S, L, H, W]
    if config.loss == "conf_l1_log":
        conf = pred.conf.float()
        per_pixel = conf * err - config.conf_alpha * torch.log(conf)
    else:
        per_pixel = err
    details = {"l1_log": err[valid].mean().detach()}
    for k in range(gt_ldi.shape[2]):
        if bool(valid[:, :, k].any()):
            details[f"l1_log_l{k + 1}"] = err[:, :, k][valid[:, :, k]].mean().detach()
    return per_pixel[valid].mean(), details


# -- the average-LDI baseline --------------------------------------------------------------
@dataclass(frozen=True)
class AverageLDI:
    """Training-set average of the normalised GT LDI. Shapes: mean_map L H W; mean_scalar L."""

    mean_map: torch.Tensor
    mean_scalar: torch.Tensor

    def predict(self, kind: AverageKind, *, num_views: int) -> torch.Tensor:
        """The baseline's prediction for ``num_views`` views: ``[num_views, L, H, W]``."""
        if kind == "mean_map":
            pred = self.mean_map
        elif kind == "mean_scalar":
            pred = self.mean_scalar[:, None, None].expand_as(self.mean_map)
        else:
            raise ValueError(f"kind: expected one of {AVERAGE_KINDS}, got {kind!r}")
        return pred.expand(num_views, *pred.shape)


def average_ldi(gt_batches: Iterable[torch.Tensor]) -> AverageLDI:
    """Per-pixel and per-layer means of GT LDI over valid entries (0 = no surface).

    Pixels that never have layer k take layer k's scalar mean; a layer never hit anywhere takes
    the mean over all layers.

    Shapes:
        each batch [..., L, H, W] -> mean_map L H W, mean_scalar L
    """
    sums = counts = None
    for gt in gt_batches:
        gt = gt.double().reshape(-1, *gt.shape[-3:])  # [N, L, H, W]
        valid = torch.isfinite(gt) & (gt > 0)
        batch_sum = torch.where(valid, gt, torch.zeros_like(gt)).sum(0)  # [L, H, W]
        if sums is None:
            sums, counts = batch_sum, valid.sum(0)
        elif batch_sum.shape != sums.shape:
            raise ValueError(
                f"gt_batches: LDI shape {tuple(batch_sum.shape)} differs from {tuple(sums.shape)}"
            )
        else:
            sums, counts = sums + batch_sum, counts + valid.sum(0)
    if sums is None or not bool(counts.sum() > 0):
        raise ValueError("gt_batches: no valid LDI pixel to average")
    layer_counts = counts.sum((1, 2))  # [L]
    overall = sums.sum() / counts.sum()
    scalar = torch.where(layer_counts > 0, sums.sum((1, 2)) / layer_counts.clamp_min(1), overall)  # [L]
    mean_map = torch.where(counts > 0, sums / counts.clamp_min(1), scalar[:, None, None])  # [L, H, W]
    return AverageLDI(mean_map=mean_map.float(), mean_scalar=scalar.float())


# -- metrics ------------------------------------------------------------------------------
@dataclass(frozen=True)
class LDIViewMetrics:
    """Per-view scores. Shapes: abs_rel, delta1, counted N L; abs_rel_all, delta1_all, has_any N."""

    abs_rel: torch.Tensor
    delta1: torch.Tensor
    counted: torch.Tensor
    abs_rel_all: torch.Tensor
    delta1_all: torch.Tensor
    has_any: torch.Tensor


def ldi_view_metrics(
    pred: torch.Tensor, gt: torch.Tensor, *, alignment: AlignmentConfig, min_valid: int = 16
) -> LDIViewMetrics:
    """Align each (view, layer) on its valid pixels, then AbsRel and δ<1.25 (module docstring).

    Entries of layers that do not count for a view are 0 and ``counted`` is False there.

    Shapes:
        pred, gt: N L H W -> see :class:`LDIViewMetrics`
    """
    check_shapes(pred=(pred, "N L H W"), gt=(gt, "N L H W"))
    pred, gt = pred.double(), gt.double()
    valid = torch.isfinite(gt) & (gt > 0) & torch.isfinite(pred)  # [N, L, H, W]
    counted = valid.flatten(2).sum(-1) >= max(1, min_valid)  # [N, L]
    N, L = counted.shape
    aligned = torch.zeros_like(gt)
    abs_rel, delta1 = torch.zeros(N, L, dtype=torch.float64), torch.zeros(N, L, dtype=torch.float64)
    for k in range(L):
        rows = counted[:, k]
        if bool(rows.any()):
            fit = align_with_config(pred[rows, k], gt[rows, k], config=alignment)
            aligned[rows, k] = fit.depth
            scores = depth_metrics(fit.depth, gt[rows, k])
            abs_rel[rows, k], delta1[rows, k] = scores[ABS_REL], scores[DELTA1]
    has_any = counted.any(1)  # [N]
    abs_rel_all, delta1_all = torch.zeros(N, dtype=torch.float64), torch.zeros(N, dtype=torch.float64)
    if bool(has_any.any()):
        H, W = gt.shape[-2:]
        mask = (valid & counted[:, :, None, None]).reshape(N, L * H, W)  # layers stacked: one map per view
        scores = depth_metrics(
            aligned.reshape(N, L * H, W)[has_any], gt.reshape(N, L * H, W)[has_any], mask[has_any]
        )
        abs_rel_all[has_any], delta1_all[has_any] = scores[ABS_REL], scores[DELTA1]
    return LDIViewMetrics(abs_rel, delta1, counted, abs_rel_all, delta1_all, has_any)


class LDIScores:
    """Running means over views of :class:`LDIViewMetrics` (per layer and "all")."""

    def __init__(self, num_layers: int):
        self.num_layers = num_layers
        self.sums = torch.zeros(2, num_layers, dtype=torch.float64)  # abs_rel, delta1
        self.counts = torch.zeros(num_layers, dtype=torch.float64)
        self.sums_all = torch.zeros(2, dtype=torch.float64)
        self.count_all = 0.0

    def add(self, m: LDIViewMetrics) -> None:
        w = m.counted.double()  # [N, L]
        self.sums += torch.stack([(m.abs_rel * w).sum(0), (m.delta1 * w).sum(0)])
        self.counts += w.sum(0)
        a = m.has_any.double()
        self.sums_all += torch.stack([(m.abs_rel_all * a).sum(), (m.delta1_all * a).sum()])
        self.count_all += float(a.sum())

    def summary(self) -> dict[str, float | None]:
        """``abs_rel_l{k}``, ``delta1_l{k}``, ``num_views_l{k}``, ``abs_rel``, ``delta1``, ``num_views``."""
        out: dict[str, float | None] = {}
        for k in range(self.num_layers):
            n = float(self.counts[k])
            out[f"{ABS_REL}_l{k + 1}"] = float(self.sums[0, k] / n) if n else None
            out[f"{DELTA1}_l{k + 1}"] = float(self.sums[1, k] / n) if n else None
            out[f"num_views_l{k + 1}"] = n
        n = self.count_all
        out[ABS_REL] = float(self.sums_all[0] / n) if n else None
        out[DELTA1] = float(self.sums_all[1] / n) if n else None
        out["num_views"] = n
        return out


# -- tables -------------------------------------------------------------------------------
def markdown_table(
    rows: Sequence[Mapping[str, Any]],
    columns: Sequence[tuple[str, str]],
    *,
    rank: Mapping[str, bool] | None = None,
    rank_rows: Sequence[bool] | None = None,
    digits: int = 3,
) -> str:
    """A Markdown table; in ranked columns the best value is bold and the second underlined.

    Args:
        rows: one mapping per row.
        columns: ``(key, label)`` per column.
        rank: column key -> higher is better.
        rank_rows: which rows take part in the ranking (default: all).
        digits: decimals of floats; None / missing values print as ``–``.
    """
    rank = rank or {}
    eligible = list(rank_rows) if rank_rows is not None else [True] * len(rows)
    marks: dict[tuple[int, str], str] = {}
    for key, higher in rank.items():
        values = [
            (r.get(key), i)
            for i, r in enumerate(rows)
            if eligible[i] and isinstance(r.get(key), (int, float))
        ]
        order = sorted({round(v, digits) for v, _ in values}, reverse=higher)
        for v, i in values:
            if order and round(v, digits) == order[0]:
                marks[(i, key)] = "**{}**"
            elif len(order) > 1 and round(v, digits) == order[1]:
                marks[(i, key)] = "<u>{}</u>"

    def cell(i: int, key: str) -> str:
        value = rows[i].get(key)
        if value is None:
            return "–"
        text = f"{value:.{digits}f}" if isinstance(value, float) else str(value)
        return marks.get((i, key), "{}").format(text)

    lines = ["| " + " | ".join(label for _, label in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(i, key) for key, _ in columns) + " |" for i in range(len(rows))]
    return "\n".join(lines) + "\n"


def ldi_table_markdown(rows: Sequence[Mapping[str, Any]], *, num_layers: int) -> str:
    """The paper's LDI table (AbsRel, δ<1.25 overall) plus the per-layer columns."""
    columns = [
        ("method", "Method"),
        (ABS_REL, METRIC_INFO[ABS_REL].label),
        (DELTA1, METRIC_INFO[DELTA1].label),
    ]
    for k in range(1, num_layers + 1):
        columns += [(f"{ABS_REL}_l{k}", f"L{k} AbsRel ↓"), (f"{DELTA1}_l{k}", f"L{k} δ<1.25 ↑")]
    rank = {key: key.startswith(DELTA1) for key, _ in columns[1:]}
    return markdown_table(rows, columns, rank=rank)
