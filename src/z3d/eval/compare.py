"""Paired comparison of two methods on the same samples, with a bootstrap confidence interval.

The tables report plain means; whether one method *beats* another on a few dozen samples
needs the per-sample differences. Every method of a run saw the same inputs (same sources,
targets, seeds), so the samples pair up by ``sample_id`` and the noise of which rooms were
drawn cancels. Reported: both means, the mean difference ``a - b``, its 95 % percentile
bootstrap interval over samples (resampling the pairs), the ratio of the means ``a / b`` with its
interval from the same resamples (targets such as "Z3D / DD ≤ 0.70" are ratios), and how often
``a`` is better.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from z3d.eval.metrics.names import METRIC_INFO

__all__ = ["PairedComparison", "format_comparisons", "paired_comparison"]


@dataclass(frozen=True)
class PairedComparison:
    """``a`` against ``b`` on one metric over the samples both were scored on."""

    metric: str
    a: str
    b: str
    group: str
    num_pairs: int
    mean_a: float
    mean_b: float
    mean_diff: float  # mean of (a - b)
    ci_low: float  # 95 % bootstrap interval of mean_diff
    ci_high: float
    a_better_fraction: float  # share of pairs where a is strictly better (ties count half)
    higher_is_better: bool
    ratio: float = float("nan")  # mean_a / mean_b (NaN unless both means are positive)
    ratio_low: float = float("nan")  # 95 % bootstrap interval of the ratio, the same resamples
    ratio_high: float = float("nan")

    @property
    def verdict(self) -> str:
        """``a better`` / ``b better`` when the interval excludes 0 in that direction, else ``tie``."""
        if self.ci_low > 0 or self.ci_high < 0:
            a_wins = (self.ci_low > 0) == self.higher_is_better
            return f"{self.a} better" if a_wins else f"{self.b} better"
        return "no significant difference"

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "verdict": self.verdict}


def _in_group(row: dict[str, Any], group: str) -> bool:
    return group == "all" or row.get("bucket") == group


def paired_comparison(
    rows: Sequence[dict[str, Any]],
    *,
    a: str,
    b: str,
    metric: str,
    group: str = "all",
    num_bootstrap: int = 10_000,
    seed: int = 0,
) -> PairedComparison:
    """Compare methods ``a`` and ``b`` on ``metric`` over the samples both have (``samples.jsonl`` rows).

    Rows pair up by ``(split, protocol, gt, sample_id)``, so several runs' rows may be passed
    together. A sample one method lacks, or whose metric is missing or not finite for either,
    is left out.

    Raises:
        ValueError: unknown or unranked metric, ``a == b``, or no sample scored for both.
    """
    if metric not in METRIC_INFO:
        raise ValueError(f"metric: unknown {metric!r} (known: {sorted(METRIC_INFO)})")
    higher = METRIC_INFO[metric].higher_is_better
    if higher is None:
        raise ValueError(f"metric: {metric!r} is a diagnostic with no better direction; nothing to compare")
    if a == b:
        raise ValueError(f"a and b: both are {a!r}")
    if num_bootstrap < 1:
        raise ValueError(f"num_bootstrap: must be >= 1, got {num_bootstrap}")
    by_method: dict[str, dict[tuple, float]] = {a: {}, b: {}}
    for row in rows:
        method = row.get("method")
        if method not in by_method or not _in_group(row, group):
            continue
        value = row.get(metric)
        if isinstance(value, int | float) and np.isfinite(value):
            key = (row.get("split"), row.get("protocol"), row.get("gt"), row["sample_id"])
            by_method[method][key] = float(value)
    keys = sorted(set(by_method[a]) & set(by_method[b]))
    if not keys:
        found = sorted({str(r.get("method")) for r in rows})
        raise ValueError(
            f"no sample has {metric!r} for both {a!r} and {b!r} in group {group!r} (methods present: {found})"
        )
    values_a = np.array([by_method[a][k] for k in keys])  # [N]
    values_b = np.array([by_method[b][k] for k in keys])  # [N]
    diff = values_a - values_b  # [N]
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(diff), size=(num_bootstrap, len(diff)))  # [R, N]
    boot = diff[picks].mean(axis=1)  # [R]
    low, high = np.percentile(boot, [2.5, 97.5])
    ratio = ratio_low = ratio_high = float("nan")
    if values_a.mean() > 0 and values_b.mean() > 0:
        ratio = float(values_a.mean() / values_b.mean())
        boot_b = values_b[picks].mean(axis=1)  # [R]
        defined = boot_b > 0  # a resample of only b's zeros (or negatives) has no ratio
        if defined.any():
            boot_ratio = values_a[picks[defined]].mean(axis=1) / boot_b[defined]  # [R']
            ratio_low, ratio_high = (float(v) for v in np.percentile(boot_ratio, [2.5, 97.5]))
    wins = (diff > 0) if higher else (diff < 0)
    ties = diff == 0
    return PairedComparison(
        metric=metric,
        a=a,
        b=b,
        group=group,
        num_pairs=len(keys),
        mean_a=float(values_a.mean()),
        mean_b=float(values_b.mean()),
        mean_diff=float(diff.mean()),
        ci_low=float(low),
        ci_high=float(high),
        a_better_fraction=float((wins.sum() + 0.5 * ties.sum()) / len(diff)),
        higher_is_better=higher,
        ratio=ratio,
        ratio_low=ratio_low,
        ratio_high=ratio_high,
    )


def format_comparisons(results: Sequence[tuple[str, PairedComparison]]) -> str:
    """A Markdown table, a row per ``(label, comparison)``."""
    lines = [
        "| set | metric | n | a | b | mean a | mean b | a − b [95 % CI] | a / b [95 % CI] | a better in | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, c in results:
        arrow = "↑" if c.higher_is_better else "↓"
        ratio = "–" if np.isnan(c.ratio) else f"{c.ratio:.3f} [{c.ratio_low:.3f}, {c.ratio_high:.3f}]"
        lines.append(
            f"| {label} | {c.metric} {arrow} | {c.num_pairs} | {c.a} | {c.b} | {c.mean_a:.3f} | {c.mean_b:.3f} | "
            f"{c.mean_diff:+.3f} [{c.ci_low:+.3f}, {c.ci_high:+.3f}] | {ratio} | "
            f"{100 * c.a_better_fraction:.0f} % | {c.verdict} |"
        )
    return "\n".join(lines) + "\n"
