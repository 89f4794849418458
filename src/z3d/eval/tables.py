"""Means of the runner's per-sample rows, and the paper's table layout in Markdown and LaTeX.

Layout (the paper's main tables): one row per method, one column group per evaluated set
(``<split>/<bucket>`` and ``<split>/all``), and in each group Accuracy, Completion (point
clouds, mean) then AbsRel and δ<1.25 (depth). In every column the best method is bold and the
second underlined; the oracle is shown last, in italics, and is not ranked (it sees the
target images). Means are plain means over samples (each sample's target views are one
point cloud; its depth metrics are means over its target views).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from z3d.eval.methods import METHOD_NAMES, ORACLE
from z3d.eval.metrics.names import ABS_REL, ACC_MEAN, COMP_MEAN, DELTA1, METRIC_INFO
from z3d.utils.io import atomic_path, write_json_atomic

__all__ = ["TABLE_METRICS", "combine_runs", "format_latex", "format_markdown", "mean_table", "summarize"]

TABLE_METRICS = (ACC_MEAN, COMP_MEAN, ABS_REL, DELTA1)
_SKIP = {"sample_id", "method", "dataset", "split", "bucket", "scene", "protocol", "gt",
         "source_idx", "target_idx", "seed"}  # fmt: skip


def _ordered_methods(names: set[str]) -> list[str]:
    known = [m for m in METHOD_NAMES if m in names and m != ORACLE]
    other = sorted(n for n in names if n not in METHOD_NAMES)
    return known + other + ([ORACLE] if ORACLE in names else [])


def mean_table(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """``{group: {method: {metric: mean, "num_samples": n}}}`` with groups ``split/bucket``, ``split/all``.

    A metric missing from some rows (e.g. gradients of a tiny view) is averaged over the rows
    that have it.
    """
    groups: dict[str, dict[str, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for row in rows:
        for group in (f"{row['split']}/{row['bucket']}", f"{row['split']}/all"):
            groups[group][row["method"]].append(row)
    table: dict[str, dict[str, dict[str, float]]] = {}
    for group in sorted(groups, key=lambda g: (g.split("/")[0], g.endswith("/all"), g)):
        table[group] = {}
        for method in _ordered_methods(set(groups[group])):
            items = groups[group][method]
            keys = sorted(
                {k for r in items for k, v in r.items() if k not in _SKIP and isinstance(v, float | int)}
            )
            means = {k: float(np.mean([r[k] for r in items if k in r])) for k in keys}
            means["num_samples"] = len(items)
            table[group][method] = means
    return table


def _ranks(values: dict[str, float], higher_is_better: bool) -> dict[str, int]:
    """0 for the best, 1 for the second, others absent; NaNs never ranked.

    Values are compared as printed (3 decimals), so equal-looking cells share a rank.
    """
    shown = {m: round(v, 3) for m, v in values.items() if math.isfinite(v)}
    finite = sorted(set(shown.values()), reverse=higher_is_better)
    return {m: finite.index(v) for m, v in shown.items() if finite.index(v) < 2}


def _cells(table: dict, metrics: Sequence[str], bold, underline, italic) -> tuple[list[str], list[list[str]]]:
    groups = list(table)
    methods = _ordered_methods({m for g in groups for m in table[g]})
    body = [[m] for m in methods]
    for group in groups:
        for metric in metrics:
            info = METRIC_INFO[metric]
            values = {m: table[group][m].get(metric, math.nan) for m in table[group] if m != ORACLE}
            ranks = {} if info.higher_is_better is None else _ranks(values, info.higher_is_better)
            for row, method in zip(body, methods):
                value = table[group].get(method, {}).get(metric, math.nan)
                text = "–" if not math.isfinite(value) else f"{value:.3f}"
                if method == ORACLE and math.isfinite(value):
                    text = italic(text)
                elif ranks.get(method) == 0:
                    text = bold(text)
                elif ranks.get(method) == 1:
                    text = underline(text)
                row.append(text)
    return groups, body


def format_markdown(table: dict, *, metrics: Sequence[str] = TABLE_METRICS, title: str | None = None) -> str:
    """The table as Markdown: a header row of ``group metric`` labels."""
    groups, body = _cells(table, metrics, lambda t: f"**{t}**", lambda t: f"<u>{t}</u>", lambda t: f"*{t}*")
    header = ["method"] + [f"{g} {METRIC_INFO[m].label}".replace("|", r"\|") for g in groups for m in metrics]
    lines = [f"### {title}", ""] if title else []
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(c.replace("|", r"\|") for c in r) + " |" for r in body]
    counts = ", ".join(f"{g}: {max(v['num_samples'] for v in table[g].values())} samples" for g in groups)
    lines += ["", f"Bold: best, underlined: second (the oracle is not ranked). {counts}.", ""]
    return "\n".join(lines)


def format_latex(table: dict, *, metrics: Sequence[str] = TABLE_METRICS, caption: str | None = None) -> str:
    """The table as a LaTeX ``tabular`` (booktabs), groups as multicolumn headers."""

    def esc(text: str) -> str:
        return text.replace("_", r"\_").replace("&", r"\&").replace("%", r"\%")

    groups, body = _cells(
        table,
        metrics,
        lambda t: rf"\textbf{{{t}}}",
        lambda t: rf"\underline{{{t}}}",
        lambda t: rf"\textit{{{t}}}",
    )
    n = len(metrics)
    lines = [r"\begin{table}[t]", r"\centering"]
    lines.append(r"\begin{tabular}{l" + ("|" + "c" * n) * len(groups) + "}")
    lines.append(r"\toprule")
    lines.append(" & ".join(["Method"] + [rf"\multicolumn{{{n}}}{{c}}{{{esc(g)}}}" for g in groups]) + r" \\")
    lines.append(" & ".join([""] + [METRIC_INFO[m].latex for _ in groups for m in metrics]) + r" \\")
    lines.append(r"\midrule")
    lines += [" & ".join([esc(r[0])] + r[1:]).replace("–", "--") + r" \\" for r in body]
    lines += [r"\bottomrule", r"\end{tabular}"]
    if caption:
        lines.append(rf"\caption{{{esc(caption)}}}")
    lines.append(r"\end{table}")
    return "\n".join(lines) + "\n"


def summarize(rows: Sequence[dict[str, Any]], out: str | Path, *, title: str) -> dict:
    """Write ``summary.json``, ``table.md`` and ``table.tex`` in ``out``; returns the means."""
    out = Path(out)
    table = mean_table(rows)
    write_json_atomic(out / "summary.json", {"title": title, "means": table})
    with atomic_path(out / "table.md") as tmp:
        tmp.write_text(format_markdown(table, title=title))
    with atomic_path(out / "table.tex") as tmp:
        tmp.write_text(format_latex(table, caption=title))
    return table


def combine_runs(
    runs: Sequence[tuple[str, dict[str, dict[str, dict[str, float]]]]], *, group: str = "all"
) -> dict[str, dict[str, dict[str, float]]]:
    """One table from several runs' means: column group ``label`` = that run's ``<split>/<group>``.

    Args:
        runs: ``(label, means)`` pairs, ``means`` as in ``summary.json`` (:func:`mean_table`).
        group: which bucket of each run (``all``, ``high``, ``low``).

    Raises:
        ValueError: a run without that group.
    """
    table = {}
    for label, means in runs:
        matches = [g for g in means if g.endswith(f"/{group}")]
        if len(matches) != 1:
            raise ValueError(f"run {label!r}: expected one '<split>/{group}' group, found {sorted(means)}")
        table[label] = means[matches[0]]
    return table
