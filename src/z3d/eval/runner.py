"""The evaluation runner: every method on the mined sequences of a dataset, resumable.

For a protocol ``k``to``m`` (``1to1`` or ``2to4``) and each overlap bucket (``high``,
``low``), the samples are the scenes' mined sequences ``"{k}to{m}:{bucket}"`` in their
stored order (optionally the first ``max_per_bucket``). Each method predicts the target
depth of each sample (:mod:`z3d.eval.methods`); per target view the depth is aligned to the
ground truth by IRLS scale and shift (DECISIONS §13) and scored (AbsRel, δ<1.25 /
1.25² / 1.25³, RMSE); the sample's target views form one point cloud for Accuracy /
Completion (§14); the depth-gradient statistics of the aligned prediction are compared with
the ground truth's (the smoothness figure); reprojection also records the fraction of
target pixels no source saw.

Seen and unseen pixels: from the dataset's depth, each valid target pixel is *seen* when
some source view sees its surface point (the co-visibility rule per pixel,
:func:`z3d.data.overlap.seen_by_views`: in the source's frustum, in front, within 5 % of the
source's depth, so occluded points are unseen). After the per-view alignment on all valid
pixels, AbsRel and δ<1.25 are also pooled over each sample's seen and its unseen pixels
(``abs_rel_seen`` … ``delta1_unseen``, when the region has at least
``MIN_REGION_PIXELS``): the unseen ones are what a method has to hallucinate.

Ground truth (``gt``): ``true`` uses the dataset's depth; ``3dfm`` the 3DFM's depth of the
real target images seen after the sources (DECISIONS §15), on the pixels where the dataset
has depth; the oracle is then the ground truth itself and is skipped.

Run identity: ``out/run.json`` holds what defines the run (:func:`run_identity`: methods,
protocol, ground truth, data root and split, seed, alignment and point-cloud protocol, plus
the caller's fields such as the checkpoint's digest, steps and samples). A rerun into the same
``out`` resumes only when they are equal; otherwise it is refused naming the differing
fields, and ``overwrite=True`` starts over. Which samples are scored (buckets, caps) is not
part of the identity: each sample's numbers do not depend on it (see ``EvalConfig.seed``), and
:func:`evaluate` returns the rows of the samples it was asked for.

Outputs in ``out``: ``samples.jsonl`` (one line per sample and method, appended and flushed
as they finish; a rerun skips the pairs already there and drops a torn last line),
``predictions/<sample>.npz`` for the first ``save_predictions`` samples of each bucket (the
input of ``z3d figures``), and :func:`summarize` writes the means and tables.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from z3d.data.dataset import SceneDataset
from z3d.data.overlap import seen_by_views
from z3d.data.sample import Z3DSample
from z3d.eval.methods import ORACLE, EvalMethod, MethodOutput, joint_3dfm_depth
from z3d.eval.metrics.alignment import AlignmentConfig, align_with_config
from z3d.eval.metrics.depth import depth_metrics
from z3d.eval.metrics.gradients import compare_depth_gradients
from z3d.eval.metrics.names import (
    ABS_REL,
    ABS_REL_SEEN,
    ABS_REL_UNSEEN,
    DELTA1,
    DELTA1_SEEN,
    DELTA1_UNSEEN,
    ERROR_SPEARMAN,
    HOLE_FRACTION,
    NUM_VALID,
    UNSEEN_FRACTION,
)
from z3d.eval.metrics.pointcloud import PointCloudConfig, evaluate_pointcloud
from z3d.eval.metrics.uncertainty import error_rank_correlation
from z3d.eval.records import PredictionRecord, save_record
from z3d.model import source_depth_scale
from z3d.utils.io import atomic_path
from z3d.utils.timing import timed

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_QUERY_POINTS",
    "HOLE_FRACTION",
    "MIN_REGION_PIXELS",
    "RUN_NAME",
    "SAMPLES_NAME",
    "EvalConfig",
    "GroundTruth",
    "evaluate",
    "iter_samples",
    "model_digest",
    "run_identity",
    "read_results",
    "sample_id",
    "sample_seed",
    "score_prediction",
]

GroundTruth = Literal["true", "3dfm"]
MIN_REGION_PIXELS = 100  # fewer seen / unseen pixels in a sample: no region metric for it
SAMPLES_NAME = "samples.jsonl"
PREDICTIONS_DIR = "predictions"
RUN_NAME = "run.json"
# What a run writes into its directory (removed by ``overwrite=True``; nothing else is touched).
RUN_OUTPUTS = (
    SAMPLES_NAME,
    PREDICTIONS_DIR,
    RUN_NAME,
    "summary.json",
    "table.md",
    "table.tex",
    "figures",
    "exports",
)
_PROTOCOLS = {"1to1": (1, 1), "2to4": (2, 4)}
DEFAULT_QUERY_POINTS = 20_000  # point-cloud NN queries per direction (PointCloudConfig.max_query_points)


@dataclass(frozen=True, kw_only=True)
class EvalConfig:
    """What is evaluated, and how.

    Attributes:
        protocol: ``1to1`` or ``2to4`` (sources to targets).
        split: dataset split (``test``, ``ood``, ...).
        buckets: overlap buckets of the mined sequences.
        gt: ``true`` (dataset depth) or ``3dfm`` (pseudo-GT, DECISIONS §15).
        max_per_scene: at most this many sequences per scene and bucket (None: all), the
            first ones in mined order.
        max_per_bucket: then at most this many per bucket (None: all), taken in order.
        resolution: ``(H, W)`` the views are resized to (None: as stored).
        seed: noise seed; every method draws sample ``sid``'s noise from :func:`sample_seed`
            ``(seed, sid)``, so a subset of the samples (fewer buckets, a lower cap)
            reproduces the full run's numbers for them.
        save_predictions: records written per bucket for the figures.
        alignment: the per-view depth alignment (DECISIONS §13).
        pointcloud: the point-cloud protocol (DECISIONS §14); the runner queries at most
            20 000 points per direction (``max_query_points``) to keep a sample's scoring
            well under a second.
    """

    protocol: str = "1to1"
    split: str = "test"
    buckets: tuple[str, ...] = ("high", "low")
    gt: GroundTruth = "true"
    max_per_scene: int | None = None
    max_per_bucket: int | None = None
    resolution: tuple[int, int] | None = None
    seed: int = 0
    save_predictions: int = 4
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    pointcloud: PointCloudConfig = field(
        default_factory=lambda: PointCloudConfig(max_query_points=DEFAULT_QUERY_POINTS)
    )

    def __post_init__(self) -> None:
        if self.protocol not in _PROTOCOLS:
            raise ValueError(f"protocol: expected one of {tuple(_PROTOCOLS)}, got {self.protocol!r}")
        if self.gt not in ("true", "3dfm"):
            raise ValueError(f"gt: expected 'true' or '3dfm', got {self.gt!r}")
        for name in ("max_per_scene", "max_per_bucket"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name}: must be >= 1, got {value}")
        if not self.buckets:
            raise ValueError("buckets: need at least one bucket")


def sample_id(meta: dict[str, Any]) -> str:
    """``<split>_<scene>_<bucket>_s<src…>_t<tgt…>``: unique per sequence, safe as a file name."""
    src = "-".join(str(i) for i in meta["source_idx"])
    tgt = "-".join(str(i) for i in meta["target_idx"])
    return f"{meta['split']}_{meta['scene']}_{meta['bucket']}_s{src}_t{tgt}"


def sample_seed(seed: int, sid: str) -> int:
    """The noise seed of sample ``sid`` in a run seeded ``seed``: a function of the two alone."""
    return (seed + zlib.crc32(sid.encode())) % (1 << 31)


def _plan(root: str | Path, config: EvalConfig) -> list[tuple[str, SceneDataset, list[int]]]:
    """``(bucket, dataset, selected indices)`` per bucket some scene of the split has mined.

    A bucket no scene has is skipped with a warning. Every scene is validated in full here,
    when it is opened (values too: a non-finite depth is an error naming the file, the scene
    and the view), before any sample is scored; each bucket's dataset reads the headers again.
    """
    from z3d.data.scene import list_scenes, read_scene

    k, m = _PROTOCOLS[config.protocol]
    scene_dirs = list_scenes(Path(root), config.split)
    if not scene_dirs:
        raise ValueError(f"{Path(root) / config.split}: no scenes")
    mined = [read_scene(d, mmap=True, load_ldi=False).sequences or {} for d in scene_dirs]
    plan = []
    for bucket in config.buckets:
        key = f"{config.protocol}:{bucket}"
        if not any(sequences.get(key) for sequences in mined):
            log.warning("%s: no scene has mined %s sequences; bucket skipped", Path(root) / config.split, key)
            continue
        dataset = SceneDataset(
            root, config.split, num_sources=k, num_targets=m,
            sequence_key=key, resolution=config.resolution, load_ldi=False,
        )  # fmt: skip
        plan.append((bucket, dataset, _selected(dataset, config)))
    return plan


def _selected(dataset: SceneDataset, config: EvalConfig) -> list[int]:
    """Indices kept by ``max_per_scene`` then ``max_per_bucket`` (the dataset is scene-major)."""
    picked, per_scene = [], {}
    for index, scene_idx in enumerate(dataset.pool_scene.tolist()):
        if config.max_per_scene is not None and per_scene.get(scene_idx, 0) >= config.max_per_scene:
            continue
        per_scene[scene_idx] = per_scene.get(scene_idx, 0) + 1
        picked.append(index)
    return picked if config.max_per_bucket is None else picked[: config.max_per_bucket]


def _plan_samples(plan: list[tuple[str, SceneDataset, list[int]]]) -> Iterator[tuple[str, Z3DSample]]:
    for bucket, dataset, indices in plan:
        for index in indices:
            with timed("data"):
                sample = dataset[index]
            yield bucket, sample


def _plan_size(plan: list[tuple[str, SceneDataset, list[int]]]) -> int:
    return sum(len(indices) for _, _, indices in plan)


def iter_samples(root: str | Path, config: EvalConfig) -> Iterator[tuple[str, Z3DSample]]:
    """``(bucket, sample)`` of every evaluated sequence, in a fixed order."""
    yield from _plan_samples(_plan(root, config))


def count_samples(root: str | Path, config: EvalConfig) -> int:
    """How many samples :func:`iter_samples` yields."""
    return _plan_size(_plan(root, config))


# -- scoring ---------------------------------------------------------------------------------
def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values))


def score_prediction(
    depth: torch.Tensor,
    gt_depth: torch.Tensor,
    gt_valid: torch.Tensor,
    K: torch.Tensor,
    cam_from_world: torch.Tensor,
    *,
    config: EvalConfig,
    seen: torch.Tensor | None = None,
) -> tuple[dict[str, float], torch.Tensor, torch.Tensor]:
    """Metrics of one sample's prediction, the aligned depth and each view's alignment scale.

    Views without a valid GT pixel are skipped; depth metrics are means over the remaining
    target views, point-cloud metrics are of their union, gradient metrics pool their pixels.
    With ``seen`` (the target pixels some source sees), AbsRel and δ<1.25 are also pooled over
    the seen and the unseen valid pixels of the scored views.

    Shapes:
        depth, gt_depth, gt_valid, seen [S_tgt, H, W]; K [S_tgt, 3, 3]; cam_from_world
        [S_tgt, 4, 4] -> aligned [S_tgt, H, W] (unscored views left as predicted), scales
        [S_tgt] (1 there).
    """
    valid = gt_valid & torch.isfinite(depth)
    keep = valid.flatten(1).any(1)  # [S_tgt]
    if not bool(keep.any()):
        raise ValueError("gt_valid: no target view has a valid pixel")
    alignment = align_with_config(depth[keep], gt_depth[keep], valid[keep], config=config.alignment)
    aligned = depth.double().clone()
    aligned[keep] = alignment.depth
    scales = torch.ones(depth.shape[0], dtype=torch.float64)
    scales[keep] = alignment.scale.double()
    per_view = depth_metrics(alignment.depth, gt_depth[keep], valid[keep])
    metrics = {name: _mean(v.tolist()) for name, v in per_view.items() if name != NUM_VALID}
    metrics[NUM_VALID] = float(per_view[NUM_VALID].sum())
    metrics.update(
        evaluate_pointcloud(
            depth[keep], gt_depth[keep], K[keep], cam_from_world[keep], valid[keep], config=config.pointcloud
        )
    )
    with contextlib.suppress(ValueError):  # too few neighbouring valid pixels: no smoothness entry
        metrics.update(compare_depth_gradients(aligned[keep], gt_depth[keep], valid[keep]))
    if seen is not None:
        metrics.update(_region_metrics(alignment.depth, gt_depth[keep], valid[keep], seen[keep]))
    return metrics, aligned.float(), scales


def _region_metrics(
    aligned: torch.Tensor, gt_depth: torch.Tensor, valid: torch.Tensor, seen: torch.Tensor
) -> dict[str, float]:
    """AbsRel / δ<1.25 pooled over the seen and the unseen valid pixels, and the unseen share.

    Shapes:
        aligned, gt_depth, valid, seen [S, H, W].
    """
    out = {UNSEEN_FRACTION: float((valid & ~seen).sum() / valid.sum().clamp_min(1))}
    for region, abs_rel, delta1 in (
        (seen, ABS_REL_SEEN, DELTA1_SEEN),
        (~seen, ABS_REL_UNSEEN, DELTA1_UNSEEN),
    ):
        mask = valid & region
        if int(mask.sum()) < MIN_REGION_PIXELS:
            continue
        pooled = depth_metrics(aligned.reshape(1, 1, -1), gt_depth.reshape(1, 1, -1), mask.reshape(1, 1, -1))
        out[abs_rel], out[delta1] = float(pooled[ABS_REL][0]), float(pooled[DELTA1][0])
    return out


def target_pixels_seen(sample: Z3DSample) -> torch.Tensor:
    """The valid target pixels whose surface some source view sees (dataset depth) ``[S_tgt, H, W]``."""
    src, tgt = sample.sources, sample.targets
    tgt_depth = torch.where(tgt.valid, tgt.depth, torch.zeros_like(tgt.depth))
    src_depth = torch.where(src.valid, src.depth, torch.zeros_like(src.depth))
    return seen_by_views(tgt_depth, tgt.K, tgt.cam_from_world, src_depth, src.K, src.cam_from_world)


def _ground_truth(sample: Z3DSample, config: EvalConfig, pseudo_gt: Callable | None, scale: float):
    tgt = sample.targets
    if config.gt == "true":
        return tgt.depth, tgt.valid
    if pseudo_gt is None:
        raise ValueError("gt='3dfm' needs the 3DFM (pseudo_gt)")
    depth = pseudo_gt(sample.sources.images, tgt.images, scale)  # [S_tgt, H, W]
    return depth, tgt.valid & (depth > 0) & torch.isfinite(depth)


# -- the JSONL log ---------------------------------------------------------------------------
def read_results(path: str | Path) -> list[dict[str, Any]]:
    """The complete lines of a ``samples.jsonl`` (a torn last line is ignored)."""
    path = Path(path)
    if not path.is_file():
        return []
    rows = []
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                log.warning("%s: dropping a torn last line", path)
                continue
            raise ValueError(f"{path}: line {i + 1} is not valid JSON") from None
    return rows


def _rewrite(path: Path, rows: list[dict[str, Any]]) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))


def _append(handle, row: dict[str, Any]) -> None:
    handle.write(json.dumps(row) + "\n")
    handle.flush()
    os.fsync(handle.fileno())


def _to_numpy(x: torch.Tensor) -> np.ndarray:
    return x.detach().float().cpu().numpy()


def _record(sample: Z3DSample, sid: str, bucket: str, gt, outputs: dict[str, tuple[MethodOutput, Any]]):
    depth, std, expected, rgb = {}, {}, {}, {}
    for name, (output, aligned, scales) in outputs.items():
        depth[name] = _to_numpy(aligned)
        if output.samples is not None:  # the spread of the samples, in the aligned units
            spread = output.samples.double().std(0, correction=0)  # [S_tgt, H, W]
            std[name] = _to_numpy(spread * scales.abs()[:, None, None])
        if output.expected_error is not None:  # likewise
            expected[name] = _to_numpy(output.expected_error.double() * scales.abs()[:, None, None])
        if output.rgb is not None:
            rgb[name] = _to_numpy(output.rgb)
    meta = {**dict(sample.meta), "sample_id": sid, "bucket": bucket}
    return PredictionRecord(
        source_images=_to_numpy(sample.sources.images),
        target_images=_to_numpy(sample.targets.images),
        gt_depth=_to_numpy(gt[0] * gt[1]),
        gt_valid=gt[1].numpy(),
        K=_to_numpy(sample.targets.K),
        cam_from_world=_to_numpy(sample.targets.cam_from_world),
        depth=depth,
        std=std,
        expected_error=expected,
        rgb=rgb,
        meta=meta,
    )


# -- run identity -----------------------------------------------------------------------------
def model_digest(directory: str | Path) -> str:
    """A digest of a model directory's ``config.json`` and weights (``*.safetensors``), in name order.

    Two directories with the same digest hold the same model, wherever they are.
    """
    directory = Path(directory)
    files = [directory / "config.json", *sorted(directory.glob("*.safetensors"))]
    digest = hashlib.blake2b(digest_size=16)
    for path in files:
        if not path.is_file():
            raise FileNotFoundError(f"{path}: missing (not a saved model directory?)")
        digest.update(path.name.encode() + b"\0")
        with open(path, "rb") as f:
            while chunk := f.read(1 << 22):
                digest.update(chunk)
    return digest.hexdigest()


def run_identity(
    config: EvalConfig, *, methods: Sequence[str], root: str | Path, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    """What defines an evaluation run: equal identities give equal rows for every sample.

    ``extra`` adds the caller's run-defining fields (the checkpoint's digest, ``num_steps``,
    ``samples``, ...); a new one (a future ``solver``) is one more key.
    """
    from z3d.utils.config import config_to_dict

    if config.gt == "3dfm":  # the oracle is the pseudo-GT itself: never run (see evaluate)
        methods = [m for m in methods if m != ORACLE]
    identity: dict[str, Any] = {
        "methods": list(methods),
        "protocol": config.protocol,
        "gt": config.gt,
        "data_root": str(Path(root).resolve()),
        "split": config.split,
        "seed": config.seed,
        "resolution": None if config.resolution is None else list(config.resolution),
        "alignment": config_to_dict(config.alignment),
        "pointcloud": config_to_dict(config.pointcloud),
    }
    identity.update(extra or {})
    return json.loads(json.dumps(identity))  # JSON-normal (tuples -> lists), as stored


def _differences(saved: dict[str, Any], identity: dict[str, Any]) -> list[str]:
    return sorted(
        k for k in set(saved) | set(identity) if saved.get(k, "<absent>") != identity.get(k, "<absent>")
    )


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."


def claim_run_dir(
    out: str | Path, identity: dict[str, Any], *, overwrite: bool = False, check_only: bool = False
) -> None:
    """Make ``out`` hold the run ``identity``: resume the same run, refuse another one.

    ``check_only`` raises what a claim would raise and changes nothing (a command's early
    check, before any model is loaded).

    Raises:
        ValueError: ``out`` holds another run (naming the differing fields), or results
            without a ``run.json`` (an unknown run); ``overwrite`` removes the runner's own
            outputs (``RUN_OUTPUTS``) and starts over.
    """
    from z3d.utils.io import read_json_object, remove_outputs, write_json_atomic

    out = Path(out)
    path = out / RUN_NAME
    if overwrite and check_only:
        return
    if overwrite:
        remove_outputs(out, RUN_OUTPUTS)
    if path.is_file():
        saved = read_json_object(path)
        diff = _differences(saved, identity)
        if diff:
            detail = "; ".join(f"{k}: {_short(saved.get(k))} -> {_short(identity.get(k))}" for k in diff)
            raise ValueError(
                f"{path}: --out holds another run (differs in {', '.join(diff)}: {detail}); "
                "pass --overwrite to start over, or another --out"
            )
        return
    leftovers = [name for name in (SAMPLES_NAME, PREDICTIONS_DIR) if (out / name).exists()]
    if leftovers:
        raise ValueError(
            f"{out}: holds {', '.join(leftovers)} but no {RUN_NAME}, so what run they belong to is unknown; "
            "pass --overwrite to start over, or another --out"
        )
    if not check_only:
        write_json_atomic(path, identity)


def evaluate(
    methods: Sequence[EvalMethod],
    root: str | Path,
    out: str | Path,
    *,
    config: EvalConfig,
    backbone: torch.nn.Module | None = None,
    progress: Callable[[int, int], None] | None = None,
    identity: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> list[dict[str, Any]]:
    """Run every method on every sample; returns the rows of the planned samples and methods.

    Args:
        methods: the methods, with distinct names.
        root: dataset root (``<split>/<scene>/`` with mined sequences).
        out: output directory.
        config: the protocol.
        backbone: the 3DFM, needed for ``gt='3dfm'``.
        progress: called with ``(done, total)`` after each sample.
        identity: the caller's run-defining fields (``run_identity``'s ``extra``).
        overwrite: start over in an ``out`` that holds another run.

    Raises:
        ValueError: ``out`` holds another run and not ``overwrite`` (see :func:`claim_run_dir`).
    """
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise ValueError(f"methods: duplicate names {names}")
    if config.gt == "3dfm":
        methods = [m for m in methods if not m.is_oracle]  # the oracle is the pseudo-GT itself
    pseudo_gt = None
    if config.gt == "3dfm":
        if backbone is None:
            raise ValueError("backbone: needed for gt='3dfm'")

        def pseudo_gt(src, tgt, scale):
            return joint_3dfm_depth(backbone, src, tgt, scale=scale, bf16=True)

    out = Path(out)
    plan = _plan(root, config)
    total = _plan_size(plan)
    if total == 0:
        raise ValueError(
            f"{Path(root) / config.split}: no mined {config.protocol} sequences in buckets {config.buckets} "
            f"(run `z3d data mine --root {root}`)"
        )
    out.mkdir(parents=True, exist_ok=True)
    claim_run_dir(out, run_identity(config, methods=[m.name for m in methods], root=root, extra=identity),
                  overwrite=overwrite)  # fmt: skip
    path = out / SAMPLES_NAME
    rows = read_results(path)
    _rewrite(path, rows)  # drops a torn last line before appending
    done = {(r["sample_id"], r["method"]) for r in rows}
    planned: set[str] = set()
    saved: dict[str, int] = {}
    with open(path, "a") as handle:
        for i, (bucket, sample) in enumerate(_plan_samples(plan)):
            sid = sample_id(sample.meta)
            planned.add(sid)
            todo = [m for m in methods if (sid, m.name) not in done]
            keep_record = saved.get(bucket, 0) < config.save_predictions
            record_path = out / PREDICTIONS_DIR / f"{sid}.npz"
            if keep_record:
                saved[bucket] = saved.get(bucket, 0) + 1
            if todo or (keep_record and not record_path.exists()):
                rows += _run_sample(
                    methods if keep_record and not record_path.exists() else todo,
                    sample, sid, bucket, config=config, pseudo_gt=pseudo_gt, handle=handle,
                    done=done, record_path=record_path if keep_record else None,
                )  # fmt: skip
            if progress is not None:
                progress(i + 1, total)
    wanted = {m.name for m in methods}
    return [r for r in rows if r["sample_id"] in planned and r["method"] in wanted]


def _run_sample(methods, sample, sid, bucket, *, config, pseudo_gt, handle, done, record_path):
    src0 = sample.sources
    scale = float(source_depth_scale(src0.depth[None], src0.valid[None])[0])
    gt = _ground_truth(sample, config, pseudo_gt, scale)
    tgt = sample.targets
    with timed("metrics"):
        seen = target_pixels_seen(sample)  # [S_tgt, H, W]
    seed = sample_seed(config.seed, sid)
    new_rows, outputs = [], {}
    for method in methods:
        with timed(f"predict/{method.name}"):
            output = method.predict(sample, scale=scale, seed=seed)
        with timed("metrics"):
            metrics, aligned, scales = score_prediction(
                output.depth, gt[0], gt[1], tgt.K, tgt.cam_from_world, config=config, seen=seen
            )
        if output.observed is not None:
            metrics[HOLE_FRACTION] = float((~output.observed & gt[1]).sum() / gt[1].sum().clamp_min(1))
        if output.expected_error is not None:
            with timed("metrics"):
                metrics[ERROR_SPEARMAN] = error_rank_correlation(
                    output.expected_error, output.depth, gt[0], gt[1]
                )
        outputs[method.name] = (output, aligned, scales)
        if (sid, method.name) in done:
            continue
        row = {
            "sample_id": sid,
            "method": method.name,
            "dataset": sample.meta.get("dataset"),
            "split": config.split,
            "bucket": bucket,
            "scene": sample.meta["scene"],
            "protocol": config.protocol,
            "gt": config.gt,
            "source_idx": list(sample.meta["source_idx"]),
            "target_idx": list(sample.meta["target_idx"]),
            "seed": seed,
            "solver": getattr(method, "solver", None),  # a sampler's ODE solver (Z3D, DD), else None
            **metrics,
        }
        _append(handle, row)
        done.add((sid, method.name))
        new_rows.append(row)
    if record_path is not None:
        with timed("records"):
            save_record(record_path, _record(sample, sid, bucket, gt, outputs))
    return new_rows
