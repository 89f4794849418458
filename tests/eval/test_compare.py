"""Paired comparison: pairing by sample, the bootstrap interval, the verdict, errors, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from z3d.cli.main import app
from z3d.eval.compare import paired_comparison


def _rows(values_a, values_b, *, bucket="low", metric="abs_rel", a="Z3D", b="Reprojection"):
    rows = []
    for i, (va, vb) in enumerate(zip(values_a, values_b)):
        common = {"sample_id": f"s{i}", "split": "test", "protocol": "2to4", "gt": "true", "bucket": bucket}
        rows.append({**common, "method": a, metric: va})
        rows.append({**common, "method": b, metric: vb})
    return rows


def test_hand_valued_means_and_win_rate() -> None:
    rows = _rows([0.1, 0.2, 0.3, 0.4], [0.2, 0.2, 0.5, 0.3])
    c = paired_comparison(rows, a="Z3D", b="Reprojection", metric="abs_rel", num_bootstrap=200)
    assert c.num_pairs == 4
    assert c.mean_a == pytest.approx(0.25) and c.mean_b == pytest.approx(0.3)
    assert c.mean_diff == pytest.approx(-0.05)
    # lower AbsRel is better: a wins samples 0 and 2, ties sample 1 (half), loses sample 3
    assert c.a_better_fraction == pytest.approx(2.5 / 4)
    assert c.ci_low <= c.mean_diff <= c.ci_high


def test_ratio_of_the_means_and_its_interval() -> None:
    rng = np.random.default_rng(1)
    base = rng.uniform(0.2, 0.4, 80)
    c = paired_comparison(
        _rows(0.7 * base + rng.normal(0, 0.01, 80), base, b="DD"), a="Z3D", b="DD", metric="abs_rel"
    )
    assert c.ratio == pytest.approx(c.mean_a / c.mean_b)
    assert c.ratio_low < c.ratio < c.ratio_high and c.ratio_low > 0.67 and c.ratio_high < 0.73
    # The ratio's interval comes from the same resampled pairs as the difference's: with a
    # constant ratio per pair it collapses onto it, where the difference's still spreads.
    exact = paired_comparison(_rows(0.5 * base, base, b="DD"), a="Z3D", b="DD", metric="abs_rel")
    assert exact.ratio_low == pytest.approx(0.5) and exact.ratio_high == pytest.approx(0.5)
    assert exact.ci_high - exact.ci_low > 0.005
    # Undefined unless both means are positive.
    signed = paired_comparison(_rows([-0.1, 0.05], [0.2, 0.3]), a="Z3D", b="Reprojection", metric="abs_rel")
    assert np.isnan(signed.ratio) and np.isnan(signed.ratio_low)


def test_clear_difference_is_significant_in_the_right_direction() -> None:
    rng = np.random.default_rng(0)
    base = rng.uniform(0.2, 0.4, 60)
    better = paired_comparison(
        _rows(base - 0.05 + rng.normal(0, 0.01, 60), base), a="Z3D", b="Reprojection", metric="abs_rel"
    )
    assert better.ci_high < 0 and better.verdict == "Z3D better"
    # δ<1.25 is higher-is-better: a larger value of a is a win for a
    d1 = paired_comparison(
        _rows(base + 0.05, base, metric="delta1"), a="Z3D", b="Reprojection", metric="delta1"
    )
    assert d1.ci_low > 0 and d1.verdict == "Z3D better" and d1.a_better_fraction == 1.0
    worse = paired_comparison(_rows(base + 0.05, base), a="Z3D", b="Reprojection", metric="abs_rel")
    assert worse.verdict == "Reprojection better"


def test_noise_only_is_not_significant() -> None:
    rng = np.random.default_rng(1)
    base = rng.uniform(0.2, 0.4, 40)
    noise = rng.normal(0, 0.05, 40)
    c = paired_comparison(
        _rows(base + noise - noise.mean(), base), a="Z3D", b="Reprojection", metric="abs_rel"
    )
    assert c.ci_low < 0 < c.ci_high and c.verdict == "no significant difference"


def test_pairs_only_shared_samples_of_the_group() -> None:
    rows = _rows([0.1, 0.2], [0.3, 0.4]) + _rows([9.0], [0.0], bucket="high")
    rows[-1]["sample_id"] = rows[-2]["sample_id"] = "h0"
    rows.append({"sample_id": "only_a", "split": "test", "protocol": "2to4", "gt": "true", "bucket": "low",
                 "method": "Z3D", "abs_rel": 5.0})  # fmt: skip
    rows.append({**rows[0], "sample_id": "nan", "abs_rel": float("nan")})
    rows.append({**rows[1], "sample_id": "nan"})
    low = paired_comparison(rows, a="Z3D", b="Reprojection", metric="abs_rel", group="low")
    assert low.num_pairs == 2 and low.mean_diff == pytest.approx(-0.2)
    everything = paired_comparison(rows, a="Z3D", b="Reprojection", metric="abs_rel", group="all")
    assert everything.num_pairs == 3


def test_bootstrap_is_seeded() -> None:
    rng = np.random.default_rng(2)
    rows = _rows(list(rng.uniform(0.1, 0.5, 15)), list(rng.uniform(0.1, 0.5, 15)))
    kwargs = {"a": "Z3D", "b": "Reprojection", "metric": "abs_rel", "num_bootstrap": 50}
    one = paired_comparison(rows, seed=3, **kwargs)
    two = paired_comparison(rows, seed=3, **kwargs)
    other = paired_comparison(rows, seed=4, **kwargs)
    assert (one.ci_low, one.ci_high) == (two.ci_low, two.ci_high)
    assert (one.ci_low, one.ci_high) != (other.ci_low, other.ci_high)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"metric": "nope"}, "unknown"),
        ({"metric": "hole_fraction"}, "diagnostic"),
        ({"b": "Z3D"}, "both are"),
        ({"b": "DD"}, "no sample"),
        ({"num_bootstrap": 0}, "num_bootstrap"),
    ],
)
def test_errors(kwargs, message) -> None:
    args = {"a": "Z3D", "b": "Reprojection", "metric": "abs_rel", **kwargs}
    with pytest.raises(ValueError, match=message):
        paired_comparison(_rows([0.1], [0.2]), **args)


def test_cli_compare(tmp_path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    rows = _rows([0.1, 0.15, 0.12, 0.11], [0.3, 0.35, 0.32, 0.31])
    (run / "samples.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "cmp.json"
    result = CliRunner().invoke(
        app, ["eval", "compare", str(run), "--metrics", "abs_rel", "--group", "low", "--json", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "Z3D better" in result.output
    saved = json.loads(out.read_text())
    assert saved[0]["label"] == "run" and saved[0]["num_pairs"] == 4 and saved[0]["verdict"] == "Z3D better"
    assert saved[0]["ratio"] == pytest.approx(0.12 / 0.32)
    missing = CliRunner().invoke(app, ["eval", "compare", str(tmp_path / "nothing")])
    assert missing.exit_code != 0 and "missing" in missing.output


def test_cli_compare_against_another_run(tmp_path) -> None:
    """--against pairs method a of each run with method b of another run of the same samples."""
    new, old = tmp_path / "new", tmp_path / "old"
    for run, values in ((new, [0.1, 0.12, 0.11, 0.13]), (old, [0.2, 0.25, 0.22, 0.21])):
        run.mkdir()
        rows = _rows(values, [0.15] * 4)  # the same Reprojection in both: never compared here
        (run / "samples.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "cmp.json"
    result = CliRunner().invoke(
        app,
        ["eval", "compare", str(new), "--a", "Z3D", "--b", "Z3D", "--against", str(old),
         "--metrics", "abs_rel", "--json", str(out)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    saved = json.loads(out.read_text())[0]
    assert saved["b"] == "Z3D (old)" and saved["num_pairs"] == 4
    assert saved["mean_diff"] == pytest.approx(-0.105) and saved["verdict"] == "Z3D better"
