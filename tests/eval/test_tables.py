"""Means and the paper's table layout: groups, best bold / second underlined, the oracle unranked."""

from __future__ import annotations

import pytest

from z3d.eval.metrics.names import ABS_REL, ACC_MEAN, COMP_MEAN, DELTA1
from z3d.eval.tables import format_latex, format_markdown, mean_table, summarize


def _row(method: str, bucket: str, abs_rel: float, delta1: float, acc: float = 0.1) -> dict:
    return {
        "sample_id": f"{bucket}-{method}-{abs_rel}", "method": method, "split": "test", "bucket": bucket,
        "protocol": "1to1", "gt": "true", "scene": "s", "source_idx": [0], "target_idx": [1], "seed": 0,
        ABS_REL: abs_rel, DELTA1: delta1, ACC_MEAN: acc, COMP_MEAN: acc,
    }  # fmt: skip


@pytest.fixture
def rows() -> list[dict]:
    return [
        _row("Z3D", "high", 0.10, 0.90), _row("Z3D", "high", 0.20, 0.80),  # mean 0.15 / 0.85
        _row("DD", "high", 0.30, 0.70),
        _row("Reprojection", "high", 0.20, 0.85),
        _row("3DFM oracle", "high", 0.01, 0.99),
        _row("Z3D", "low", 0.40, 0.60),
        _row("DD", "low", 0.50, 0.55),
    ]  # fmt: skip


def test_means(rows):
    table = mean_table(rows)
    assert list(table) == ["test/high", "test/low", "test/all"]
    assert table["test/high"]["Z3D"][ABS_REL] == pytest.approx(0.15)
    assert table["test/high"]["Z3D"]["num_samples"] == 2
    assert table["test/all"]["Z3D"][ABS_REL] == pytest.approx((0.1 + 0.2 + 0.4) / 3)
    assert list(table["test/high"]) == [
        "Z3D",
        "DD",
        "Reprojection",
        "3DFM oracle",
    ]  # paper order, oracle last


def test_markdown_ranks(rows):
    text = format_markdown(mean_table(rows), metrics=(ABS_REL, DELTA1), title="t")
    lines = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| ")}
    z3d, dd, rep, oracle = (lines[m].split("|")[2:-1] for m in ("Z3D", "DD", "Reprojection", "3DFM oracle"))
    # test/high AbsRel: Z3D 0.150 best (the oracle's 0.010 is not ranked), reprojection second.
    assert z3d[0].strip() == "**0.150**" and rep[0].strip() == "<u>0.200</u>" and dd[0].strip() == "0.300"
    assert oracle[0].strip() == "*0.010*"
    # δ: higher is better.
    assert z3d[1].strip() == "**0.850**" and rep[1].strip() == "**0.850**"  # a tie shares the rank
    assert dd[1].strip() == "<u>0.700</u>"
    # test/low: reprojection and the oracle have no rows -> a dash.
    assert rep[2].strip() == "–"


def test_latex(rows):
    tex = format_latex(mean_table(rows), metrics=(ABS_REL,), caption="a_b")
    assert r"\textbf{0.150}" in tex and r"\underline{0.200}" in tex and r"\textit{0.010}" in tex
    assert r"\multicolumn{1}{c}{test/high}" in tex and r"a\_b" in tex and "--" in tex
    assert tex.count(r"\\") == 2 + 4  # two header rows, four methods


def test_summarize_writes_files(rows, tmp_path):
    summarize(rows, tmp_path, title="x")
    assert {p.name for p in tmp_path.iterdir()} == {"summary.json", "table.md", "table.tex"}


def test_combine_runs_and_unranked_diagnostics(rows):
    from z3d.eval.metrics.names import HOLE_FRACTION
    from z3d.eval.tables import combine_runs

    for r in rows:
        r[HOLE_FRACTION] = 0.5 if r["method"] == "Reprojection" else 0.0
    means = mean_table(rows)
    table = combine_runs([("run a", means), ("run b", means)], group="low")
    assert list(table) == ["run a", "run b"] and table["run a"]["Z3D"][ABS_REL] == pytest.approx(0.4)
    text = format_markdown(table, metrics=(HOLE_FRACTION,))
    assert "**" not in text and "<u>" not in text  # a diagnostic is never ranked
    with pytest.raises(ValueError, match="'<split>/mid'"):
        combine_runs([("run a", means)], group="mid")
