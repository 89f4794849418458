"""Metric names: the one set of string constants shared by logs (JSONL keys) and reports.

Each name has a :class:`MetricInfo` in :data:`METRIC_INFO` with its display labels and
whether higher is better (the runner's best-bold / second-underlined ranking reads it).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "ABS_REL",
    "ABS_REL_SEEN",
    "ABS_REL_UNSEEN",
    "ACC_MEAN",
    "ACC_MEDIAN",
    "ALIGN_SCALE",
    "ALIGN_SHIFT",
    "COMP_MEAN",
    "COMP_MEDIAN",
    "DELTA1",
    "DELTA1_SEEN",
    "DELTA1_UNSEEN",
    "DELTA2",
    "DELTA3",
    "ERROR_SPEARMAN",
    "GRAD_MEAN",
    "GRAD_MEAN_DIFF",
    "GRAD_P50",
    "GRAD_P90",
    "GRAD_P99",
    "GRAD_SPIKE_EXCESS",
    "GRAD_WASSERSTEIN",
    "HOLE_FRACTION",
    "ICP_FITNESS",
    "METRIC_INFO",
    "MetricInfo",
    "NUM_VALID",
    "RMSE",
    "UNSEEN_FRACTION",
]

# Depth (per target view, after alignment).
ABS_REL = "abs_rel"
DELTA1 = "delta1"
DELTA2 = "delta2"
DELTA3 = "delta3"
RMSE = "rmse"
NUM_VALID = "num_valid"
ALIGN_SCALE = "align_scale"
ALIGN_SHIFT = "align_shift"

# Depth on the target pixels the sources saw / did not see (GT visibility; pooled per sample).
ABS_REL_SEEN = "abs_rel_seen"
ABS_REL_UNSEEN = "abs_rel_unseen"
DELTA1_SEEN = "delta1_seen"
DELTA1_UNSEEN = "delta1_unseen"
UNSEEN_FRACTION = "unseen_fraction"  # valid target pixels whose surface no source view sees

# Point clouds (per scene).
ACC_MEAN = "acc_mean"
ACC_MEDIAN = "acc_median"
COMP_MEAN = "comp_mean"
COMP_MEDIAN = "comp_median"
ICP_FITNESS = "icp_fitness"

# Depth gradients (smoothness figure).
GRAD_MEAN = "grad_mean"
GRAD_P50 = "grad_p50"
GRAD_P90 = "grad_p90"
GRAD_P99 = "grad_p99"
GRAD_MEAN_DIFF = "grad_mean_diff"
GRAD_WASSERSTEIN = "grad_wasserstein"
GRAD_SPIKE_EXCESS = "grad_spike_excess"

# Reprojection diagnostics.
HOLE_FRACTION = "hole_fraction"  # valid target pixels no source observed (filled, not seen)
# Spearman of a method's learnt expected |error| (Z3D's error head) with its |error|, per view, averaged
ERROR_SPEARMAN = "error_spearman"


@dataclass(frozen=True, kw_only=True)
class MetricInfo:
    """How a metric is shown in reports.

    Attributes:
        label: Plain-text / Markdown column label.
        latex: LaTeX column label (arrow included where the paper has one).
        higher_is_better: Ranking direction; ``None`` for diagnostics that are not ranked.
    """

    label: str
    latex: str
    higher_is_better: bool | None


METRIC_INFO: dict[str, MetricInfo] = {
    ABS_REL: MetricInfo(label="AbsRel ↓", latex=r"AbsRel$\downarrow$", higher_is_better=False),
    DELTA1: MetricInfo(label="δ<1.25 ↑", latex=r"$\delta<1.25$ $\uparrow$", higher_is_better=True),
    DELTA2: MetricInfo(label="δ<1.25² ↑", latex=r"$\delta<1.25^2$ $\uparrow$", higher_is_better=True),
    DELTA3: MetricInfo(label="δ<1.25³ ↑", latex=r"$\delta<1.25^3$ $\uparrow$", higher_is_better=True),
    RMSE: MetricInfo(label="RMSE ↓", latex=r"RMSE$\downarrow$", higher_is_better=False),
    ABS_REL_SEEN: MetricInfo(
        label="AbsRel seen ↓", latex=r"AbsRel$_\mathrm{seen}\downarrow$", higher_is_better=False
    ),
    ABS_REL_UNSEEN: MetricInfo(
        label="AbsRel unseen ↓", latex=r"AbsRel$_\mathrm{unseen}\downarrow$", higher_is_better=False
    ),
    DELTA1_SEEN: MetricInfo(
        label="δ<1.25 seen ↑", latex=r"$\delta_\mathrm{seen}<1.25$ $\uparrow$", higher_is_better=True
    ),
    DELTA1_UNSEEN: MetricInfo(
        label="δ<1.25 unseen ↑", latex=r"$\delta_\mathrm{unseen}<1.25$ $\uparrow$", higher_is_better=True
    ),
    UNSEEN_FRACTION: MetricInfo(label="unseen", latex="unseen", higher_is_better=None),
    NUM_VALID: MetricInfo(label="#valid", latex=r"\#valid", higher_is_better=None),
    ALIGN_SCALE: MetricInfo(label="scale", latex="$s$", higher_is_better=None),
    ALIGN_SHIFT: MetricInfo(label="shift", latex="$t$", higher_is_better=None),
    ACC_MEAN: MetricInfo(label="Acc. M ↓", latex=r"Acc. M$\downarrow$", higher_is_better=False),
    ACC_MEDIAN: MetricInfo(label="Acc. Md ↓", latex=r"Acc. Md$\downarrow$", higher_is_better=False),
    COMP_MEAN: MetricInfo(label="Comp. M ↓", latex=r"Comp. M$\downarrow$", higher_is_better=False),
    COMP_MEDIAN: MetricInfo(label="Comp. Md ↓", latex=r"Comp. Md$\downarrow$", higher_is_better=False),
    ICP_FITNESS: MetricInfo(label="ICP fitness", latex="ICP fitness", higher_is_better=None),
    GRAD_MEAN: MetricInfo(label="mean |∇d|", latex=r"mean $|\nabla d|$", higher_is_better=None),
    GRAD_P50: MetricInfo(label="p50 |∇d|", latex=r"p50 $|\nabla d|$", higher_is_better=None),
    GRAD_P90: MetricInfo(label="p90 |∇d|", latex=r"p90 $|\nabla d|$", higher_is_better=None),
    GRAD_P99: MetricInfo(label="p99 |∇d|", latex=r"p99 $|\nabla d|$", higher_is_better=None),
    GRAD_MEAN_DIFF: MetricInfo(
        label="Δ mean |∇d|", latex=r"$\Delta$ mean $|\nabla d|$", higher_is_better=None
    ),
    GRAD_WASSERSTEIN: MetricInfo(
        label="W1(|∇d|) ↓", latex=r"$W_1(|\nabla d|)\downarrow$", higher_is_better=False
    ),
    GRAD_SPIKE_EXCESS: MetricInfo(label="spikes ↓", latex=r"spikes$\downarrow$", higher_is_better=False),
    HOLE_FRACTION: MetricInfo(label="holes", latex="holes", higher_is_better=None),
    ERROR_SPEARMAN: MetricInfo(
        label="error ρ ↑", latex=r"$\rho_\mathrm{error}\uparrow$", higher_is_better=True
    ),
}
