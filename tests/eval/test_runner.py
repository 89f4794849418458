"""The evaluation runner: every method scored, JSONL log, resumability, determinism, pseudo-GT."""

from __future__ import annotations

import math

import pytest
import torch

from z3d.eval.loading import build_methods, method_sources
from z3d.eval.methods import METHOD_NAMES, ORACLE, REPROJECTION, Z3D
from z3d.eval.metrics.names import (
    ABS_REL,
    ABS_REL_SEEN,
    ABS_REL_UNSEEN,
    ACC_MEAN,
    COMP_MEAN,
    DELTA1,
    DELTA1_SEEN,
    DELTA1_UNSEEN,
    GRAD_WASSERSTEIN,
    UNSEEN_FRACTION,
)
from z3d.eval.records import load_record
from z3d.eval.runner import (
    HOLE_FRACTION,
    SAMPLES_NAME,
    EvalConfig,
    evaluate,
    read_results,
    score_prediction,
)

STEPS = 2


@pytest.fixture(scope="module")
def methods_1to1(eval_bundle):
    sources = method_sources(eval_bundle, protocol="1to1")
    return build_methods(sources, num_steps=STEPS, num_samples=2)


def _config(**kw) -> EvalConfig:
    return EvalConfig(**{"protocol": "1to1", "max_per_bucket": 2, "save_predictions": 1, **kw})


def test_every_method_scored(eval_world, methods_1to1, tmp_path):
    methods, backbone = methods_1to1
    rows = evaluate(methods, eval_world, tmp_path, config=_config(), backbone=backbone)
    samples = {r["sample_id"] for r in rows}
    assert len(samples) == 4 and len(rows) == 4 * len(METHOD_NAMES)  # 2 buckets x 2
    for row in rows:
        for key in (ABS_REL, DELTA1, ACC_MEAN, COMP_MEAN):
            assert math.isfinite(row[key]), (row["method"], key)
        assert 0.0 <= row[DELTA1] <= 1.0 and row[ABS_REL] >= 0.0
        assert (HOLE_FRACTION in row) == (row["method"] == REPROJECTION)
        assert 0.0 <= row[UNSEEN_FRACTION] <= 1.0
        assert (ABS_REL_SEEN in row) or row[UNSEEN_FRACTION] > 0.9
    by_sample = {}
    for row in rows:  # visibility is of the sample (dataset depth), not of the method
        by_sample.setdefault(row["sample_id"], set()).add(row[UNSEEN_FRACTION])
    assert all(len(v) == 1 for v in by_sample.values())
    assert all(r[GRAD_WASSERSTEIN] >= 0 for r in rows if GRAD_WASSERSTEIN in r)
    assert read_results(tmp_path / SAMPLES_NAME) == rows
    records = sorted((tmp_path / "predictions").glob("*.npz"))
    assert len(records) == 2  # one per bucket
    record = load_record(records[0])
    assert set(record.methods) == set(METHOD_NAMES) and set(record.std) >= {Z3D}
    assert record.gt_depth.shape == (1, 56, 56) and "LVSM+3DFM" in record.rgb


def test_resume_and_determinism(eval_world, methods_1to1, tmp_path):
    methods, backbone = methods_1to1
    first = evaluate(methods, eval_world, tmp_path / "a", config=_config(), backbone=backbone)
    # A rerun does nothing new.
    again = evaluate(methods, eval_world, tmp_path / "a", config=_config(), backbone=backbone)
    assert again == first
    # A torn last line (a crash mid-write) is dropped and that pair recomputed identically.
    path = tmp_path / "a" / SAMPLES_NAME
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:20])
    resumed = evaluate(methods, eval_world, tmp_path / "a", config=_config(), backbone=backbone)
    assert resumed == first
    # A fresh directory with the same seed gives the same numbers; another seed does not.
    fresh = evaluate(methods, eval_world, tmp_path / "b", config=_config(), backbone=backbone)
    assert fresh == first
    other = evaluate(methods, eval_world, tmp_path / "c", config=_config(seed=5), backbone=backbone)
    z3d = [(r[ABS_REL], o[ABS_REL]) for r, o in zip(first, other) if r["method"] == Z3D]
    assert any(a != b for a, b in z3d)
    # A subset of the samples (one bucket) reproduces the full run's rows for them.
    low = evaluate(methods, eval_world, tmp_path / "d", config=_config(buckets=("low",)), backbone=backbone)
    assert low and low == [r for r in first if r["bucket"] == "low"]


def test_pseudo_gt_skips_the_oracle(eval_world, methods_1to1, tmp_path):
    methods, backbone = methods_1to1
    rows = evaluate(
        methods, eval_world, tmp_path, config=_config(gt="3dfm", max_per_bucket=1), backbone=backbone
    )
    assert {r["method"] for r in rows} == set(METHOD_NAMES) - {ORACLE}
    assert all(r["gt"] == "3dfm" for r in rows)
    with pytest.raises(ValueError, match="backbone"):
        evaluate(methods, eval_world, tmp_path / "x", config=_config(gt="3dfm"))


def test_score_prediction_hand_values():
    """A prediction off by an affine map scores perfectly; an outlier view costs what it should."""
    gt = torch.full((2, 4, 4), 2.0)
    gt[:, :, 2:] = 4.0
    K = torch.tensor([[4.0, 0, 1.5], [0, 4.0, 1.5], [0, 0, 1]]).expand(2, 3, 3)
    poses = torch.eye(4).expand(2, 4, 4)
    valid = torch.ones(2, 4, 4, dtype=torch.bool)
    metrics, aligned, scales = score_prediction(0.5 * gt + 1.0, gt, valid, K, poses, config=EvalConfig())
    assert metrics[ABS_REL] == pytest.approx(0.0, abs=1e-6) and metrics[DELTA1] == 1.0
    assert metrics[ACC_MEAN] == pytest.approx(0.0, abs=1e-6)
    torch.testing.assert_close(scales, torch.full((2,), 2.0, dtype=torch.float64), atol=1e-5, rtol=0)
    torch.testing.assert_close(aligned, gt, atol=1e-5, rtol=0)
    # A view without a valid pixel is skipped, not scored as NaN.
    valid[1] = False
    metrics, _, scales = score_prediction(0.5 * gt + 1.0, gt, valid, K, poses, config=EvalConfig())
    assert metrics[ABS_REL] == pytest.approx(0.0, abs=1e-6) and scales[1] == 1.0
    with pytest.raises(ValueError, match="gt_valid"):
        score_prediction(gt, gt, torch.zeros_like(valid), K, poses, config=EvalConfig())


def test_seen_and_unseen_regions_are_scored_apart():
    """Exact where the sources saw, flat where they did not: the regions' metrics say so."""
    S, H, W = 2, 16, 16
    gt = 2.0 + 2.0 * torch.rand(S, H, W, generator=torch.Generator().manual_seed(0))
    seen = torch.ones(S, H, W, dtype=torch.bool)
    seen[:, :, 12:] = False  # a quarter of each view hidden from the sources
    pred = torch.where(seen, gt, torch.full_like(gt, 3.0))  # a blurred guess where nothing was seen
    K = torch.tensor([[8.0, 0, 7.5], [0, 8.0, 7.5], [0, 0, 1]]).expand(S, 3, 3)
    poses = torch.eye(4).expand(S, 4, 4)
    valid = torch.ones(S, H, W, dtype=torch.bool)
    metrics, _, _ = score_prediction(pred, gt, valid, K, poses, config=EvalConfig(), seen=seen)
    assert metrics[UNSEEN_FRACTION] == pytest.approx(0.25)
    # one alignment per view, fitted on all its pixels (the robust fit follows the exact majority)
    assert metrics[ABS_REL_SEEN] < 0.01 and metrics[DELTA1_SEEN] == 1.0
    assert metrics[ABS_REL_UNSEEN] > 0.1 and metrics[DELTA1_UNSEEN] < 0.8
    assert metrics[ABS_REL_SEEN] < metrics[ABS_REL] < metrics[ABS_REL_UNSEEN]
    # A region with too few pixels gets no entry; without a mask there are no region metrics.
    tiny = torch.ones(S, H, W, dtype=torch.bool)
    tiny[0, 0, :3] = False
    metrics, _, _ = score_prediction(pred, gt, valid, K, poses, config=EvalConfig(), seen=tiny)
    assert ABS_REL_UNSEEN not in metrics and ABS_REL_SEEN in metrics
    metrics, _, _ = score_prediction(pred, gt, valid, K, poses, config=EvalConfig())
    assert UNSEEN_FRACTION not in metrics


def test_config_raises():
    with pytest.raises(ValueError, match="protocol"):
        EvalConfig(protocol="3to3")
    with pytest.raises(ValueError, match="gt"):
        EvalConfig(gt="lidar")  # type: ignore[arg-type]


def test_bad_inputs_are_named(eval_bundle, tmp_path):
    with pytest.raises(FileNotFoundError, match="no such pipeline"):
        method_sources(tmp_path / "nowhere", protocol="1to1")
    sources = method_sources(eval_bundle, protocol="2to4")
    assert sources.dd is not None and sources.dd.name == "dd_1to1"  # falls back to the other stage
    with pytest.raises(ValueError, match="unknown"):
        build_methods(sources, names=("Z3D", "NeRF"))
    # A corrupt samples.jsonl is an error naming the file and line, not silently ignored.
    path = tmp_path / SAMPLES_NAME
    path.write_text('{"a": 1}\nnot json\n{"b": 2}\n')
    with pytest.raises(ValueError, match="line 2"):
        read_results(path)


def test_missing_buckets_are_skipped_and_no_sequences_is_an_error(eval_world, methods_1to1, tmp_path):
    methods, backbone = methods_1to1
    rows = evaluate(
        methods[:1], eval_world, tmp_path, config=_config(buckets=("high", "nowhere")), backbone=backbone
    )
    assert {r["bucket"] for r in rows} == {"high"} and len(rows) == 2
    with pytest.raises(ValueError, match="no mined 1to1 sequences"):
        evaluate(
            methods[:1], eval_world, tmp_path / "x", config=_config(buckets=("nowhere",)), backbone=backbone
        )


def test_render_method_is_optional_and_is_the_oracle_at_a_source_camera(eval_world, eval_bundle, tmp_path):
    """Render+3DFM runs only when named; at source 0's own camera its rendering is the real image."""
    from dataclasses import replace

    from z3d.eval.methods import OPTIONAL_METHOD_NAMES, RENDER, OracleMethod
    from z3d.eval.runner import iter_samples

    assert RENDER in OPTIONAL_METHOD_NAMES and RENDER not in METHOD_NAMES
    sources = method_sources(eval_bundle, protocol="1to1")
    (render,), backbone = build_methods(sources, names=(RENDER,))
    _, sample = next(iter(iter_samples(eval_world, _config())))
    out = render.predict(sample, scale=1.0, seed=0)
    assert out.depth.shape == sample.targets.depth.shape and out.rgb.shape == sample.targets.images.shape
    assert 0.0 < float(out.observed.float().mean()) < 1.0  # some target pixels saw no source
    at_source = replace(sample, targets=sample.sources)
    torch.testing.assert_close(
        render.predict(at_source, scale=1.0, seed=0).depth,
        OracleMethod(backbone).predict(at_source, scale=1.0, seed=0).depth, rtol=1e-4, atol=1e-5,
    )  # fmt: skip
    rows = evaluate([render], eval_world, tmp_path, config=_config(max_per_bucket=1))
    assert {r["method"] for r in rows} == {RENDER} and all(HOLE_FRACTION in r for r in rows)
    with pytest.raises(ValueError, match="unknown"):
        build_methods(sources, names=("Render",))


def test_mirror_averaged_baseline_is_the_mean_with_its_mirrored_prediction_flipped_back(
    eval_world, eval_bundle
):
    """--mirror-average: (method(sample) + flip(method(mirror_sample(sample)))) / 2; refused for Z3D."""
    from z3d.data.sample import mirror_sample
    from z3d.eval.methods import DD, MethodOutput, MirrorAveraged, ReprojectionMethod
    from z3d.eval.runner import iter_samples

    _, sample = next(iter(iter_samples(eval_world, _config())))
    twice = mirror_sample(mirror_sample(sample))
    for field in ("images", "depth", "valid", "K", "cam_from_world"):
        torch.testing.assert_close(getattr(twice.targets, field), getattr(sample.targets, field))
    torch.testing.assert_close(mirror_sample(sample).sources.depth, sample.sources.depth.flip(-1))

    class ColumnRamp:  # depth = the column index: its mirrored prediction, flipped back, is reversed
        name, is_oracle, solver = "ramp", False, None

        def predict(self, sample, *, scale, seed):
            W = sample.targets.images.shape[-1]
            return MethodOutput(depth=torch.arange(W, dtype=torch.float32).expand(sample.targets.depth.shape))

    W = sample.targets.images.shape[-1]
    ramp = MirrorAveraged(ColumnRamp()).predict(sample, scale=1.0, seed=0)
    torch.testing.assert_close(ramp.depth, torch.full_like(ramp.depth, (W - 1) / 2))
    sources = method_sources(eval_bundle, protocol="1to1")
    (plain,), backbone = build_methods(sources, names=(REPROJECTION,))
    (both,), _ = build_methods(sources, names=(REPROJECTION,), mirror_average=(REPROJECTION,))
    assert isinstance(both, MirrorAveraged) and both.name == REPROJECTION
    a = plain.predict(sample, scale=2.0, seed=0)
    b = ReprojectionMethod(backbone).predict(mirror_sample(sample), scale=2.0, seed=0)
    out = both.predict(sample, scale=2.0, seed=0)
    torch.testing.assert_close(out.depth, 0.5 * (a.depth + b.depth.flip(-1)))
    torch.testing.assert_close(out.observed, a.observed)  # the coverage stays the unmirrored one's
    with pytest.raises(ValueError, match="Z3DConfig.mirror_average"):
        build_methods(sources, names=(Z3D, DD), mirror_average=(Z3D,))
    with pytest.raises(ValueError, match="not among the methods"):
        build_methods(sources, names=(REPROJECTION,), mirror_average=(DD,))


def test_a_learnt_expected_error_is_recorded_in_the_aligned_units(eval_world, tmp_path):
    """MethodOutput.expected_error -> experr__<m>, scaled by the view's alignment scale (as std__<m>)."""
    from z3d.eval.methods import MethodOutput

    class Doubled:  # twice the GT: the alignment scale is 1/2
        name, is_oracle, solver = "doubled", False, None

        def predict(self, sample, *, scale, seed):
            depth = torch.where(sample.targets.valid, 2.0 * sample.targets.depth, torch.ones(()))
            return MethodOutput(depth=depth, expected_error=torch.full_like(depth, 0.4))

    evaluate([Doubled()], eval_world, tmp_path, config=_config(max_per_bucket=1))
    record = load_record(sorted((tmp_path / "predictions").glob("*.npz"))[0])
    valid = record.gt_valid
    assert abs(float(record.expected_error["doubled"][valid].mean()) - 0.2) < 0.02


def test_error_spearman_scores_an_expected_error_against_the_unaligned_error(eval_world, tmp_path):
    from z3d.eval.methods import MethodOutput
    from z3d.eval.metrics.names import ERROR_SPEARMAN

    class Knows:  # GT plus a column ramp, and that ramp as its expected error: a perfect ranking
        name, is_oracle, solver = "knows", False, None

        def __init__(self, flip: bool) -> None:
            self.flip = flip

        def predict(self, sample, *, scale, seed):
            gt = sample.targets.depth
            ramp = torch.linspace(0.01, 0.5, gt.shape[-1]).expand(gt.shape)
            expected = ramp.flip(-1) if self.flip else ramp
            return MethodOutput(
                depth=torch.where(sample.targets.valid, gt, torch.ones(())) + ramp, expected_error=expected
            )

    good, bad = Knows(False), Knows(True)
    bad.name = "inverted"
    rows = evaluate([good, bad], eval_world, tmp_path, config=_config(max_per_bucket=1, save_predictions=0))
    by_method = {r["method"]: r[ERROR_SPEARMAN] for r in rows}
    assert by_method["knows"] > 0.99 and by_method["inverted"] < -0.99
