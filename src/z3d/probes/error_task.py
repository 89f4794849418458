"""Training Z3D's pixel heads on its frozen outputs (``z3d train z3d-error``).

The denoiser is trained and frozen; :class:`z3d.heads.error.ErrorHead` learns, from what the
pipeline had and made for a target, the scale ``b`` of a Laplace law of the conditional mean's
log-depth error against the ground truth, and (``ErrorTrainConfig.refine``)
:class:`z3d.heads.refine.DepthRefiner`, from the same inputs, a correction of that log depth.
Like a probe each reads a frozen model and is fitted on training rooms (the denoiser's own or
rooms it never saw: on the toy world both gave the same validation scores, docs/models.md):

1. :func:`collect_error_examples` runs the pipeline (the conditional mean, one Euler step, the
   unmirrored pass, in the GT's units as ``z3d eval`` hands them over) on a split's mined
   sequences and keeps, per target view, the head's inputs (:class:`z3d.pipeline.ErrorInputs`)
   and the residual ``log d̂ − log d`` on the GT-valid pixels.
2. :func:`train_error_head` fits the head by :func:`error_head_loss` (the Laplace NLL of the
   pattern of ``b`` within each view, plus a little of the plain NLL for its level; AdamW,
   cosine decay, batches of views).
   With ``refine``, :func:`train_refiner` first fits the refiner (:func:`z3d.heads.refine.
   refine_loss`, the L1 of the refined log depth's error, each view's level free), and the
   error head then learns the refined depth's residual.
3. :func:`run_error_training` does it all in a run directory (examples cached there, so a rerun
   of the same run reuses them) and writes the pipeline with the heads beside its unchanged
   denoiser (``model/``).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from z3d.eval.metrics.depth import evaluate_depth
from z3d.eval.metrics.names import ABS_REL
from z3d.eval.metrics.uncertainty import error_rank_correlation
from z3d.eval.runner import EvalConfig, iter_samples, sample_id, sample_seed
from z3d.heads.error import ErrorHead, ErrorHeadConfig, laplace_nll
from z3d.heads.refine import MAX_DELTA, DepthRefiner, DepthRefinerConfig, refine_loss
from z3d.model import Z3DModel, source_depth_scale
from z3d.pipeline import Z3DPipeline
from z3d.utils.config import config_from_dict, config_to_dict
from z3d.utils.io import atomic_path, read_json_object, write_json_atomic

__all__ = [
    "ErrorTrainConfig",
    "aligned_abs_rel",
    "error_head_loss",
    "collect_error_examples",
    "error_spearman",
    "predict_refinement",
    "refined_examples",
    "run_error_training",
    "train_error_head",
    "train_refiner",
    "with_error_head",
]

RUN_CONFIG_NAME = "error_run.json"
EXAMPLE_KEYS = ("tokens", "rendered", "pixels", "depth", "residual", "valid")


@dataclass(frozen=True, kw_only=True)
class ErrorTrainConfig:
    """How the error head is fitted.

    Attributes:
        protocols: the settings whose training samples it sees (``1to1``, ``2to4``).
        split: the split of the dataset it is trained on.
        max_per_scene: mined sequences per scene and protocol.
        val_max_per_scene: the same on the validation data (``--val-data``).
        steps / batch_size / lr / weight_decay / seed: AdamW over batches of target views,
            the learning rate decayed by a cosine to 0.
        level_weight: the loss is the NLL with each view's level free (``laplace_nll(...,
            free_level=True)``: the pattern of ``b`` within a view) plus this weight times the
            plain NLL (its level, so that ``b · d̂`` stays an expected error).
        hidden_dim / token_kernel / feature_channels / conv_channels / num_token_inputs /
            fill_inputs: the head (:class:`z3d.heads.error.ErrorHeadConfig`; ``fill_inputs`` the
            nearest landed pixel's maps).
        refine: fit a depth refiner (:class:`z3d.heads.refine.DepthRefiner`) first, on the same
            examples, and the error head on the refined depth's residual; the model written
            carries both. Off: the error head alone, on the conditional mean as decoded (or,
            with ``keep_refiner``, as the given model's refiner corrects it).
        keep_refiner: keep the given model's trained refiner (it must have one; not with
            ``refine``) and fit the error head alone on the depth it refines: a new error head
            for a shipped refiner, its weights (and so the depth) unchanged.
        refine_steps / refine_lr: its AdamW steps (batches of ``batch_size`` views) and
            learning rate, decayed by a cosine to 0.
        refine_token_inputs / refine_conv_channels / refine_dilations / refine_max_delta /
            refine_max_view_gap / refine_fill_inputs / refine_coarse_dilations: the refiner
            (:class:`z3d.heads.refine.DepthRefinerConfig`; 0 token inputs: the pixel maps and
            the depth alone; ``max_delta`` the bound of its log-depth correction;
            ``max_view_gap`` the views it corrects, None: all; ``fill_inputs`` the nearest
            landed pixel's maps; ``coarse_dilations`` a quarter-resolution branch, empty: none).
    """

    protocols: tuple[str, ...] = ("1to1", "2to4")
    split: str = "train"
    max_per_scene: int = 4
    val_max_per_scene: int = 2
    steps: int = 1500
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0
    level_weight: float = 0.1
    hidden_dim: int = 128
    token_kernel: int = 1
    feature_channels: int = 4
    conv_channels: int = 16
    num_token_inputs: int = 2
    fill_inputs: bool = False
    refine: bool = False
    keep_refiner: bool = False
    refine_steps: int = 1500
    refine_lr: float = 1e-3
    refine_token_inputs: int = 0
    refine_conv_channels: int = 16
    refine_dilations: tuple[int, ...] = (2, 4, 1)
    refine_max_delta: float = MAX_DELTA
    refine_max_view_gap: float | None = None
    refine_fill_inputs: bool = False
    refine_coarse_dilations: tuple[int, ...] = ()


def with_error_head(
    pipeline: Z3DPipeline, head: ErrorHeadConfig, *, seed: int = 0, refiner: DepthRefiner | None = None
) -> Z3DPipeline:
    """A copy of ``pipeline`` whose model carries a fresh error head (initialised from ``seed``;
    the backbone, denoiser and statistics shared) and ``refiner`` (a trained depth refiner,
    shared; None: no refiner, whatever ``pipeline`` had)."""
    old = pipeline.model
    config = replace(old.config, error_head=head, refiner=None if refiner is None else refiner.config)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Z3DModel(config, old.backbone)
    model.denoiser, model.standardizer = old.denoiser, old.standardizer
    if refiner is not None:
        model.refiner = refiner
    return Z3DPipeline(
        model, preprocess=pipeline.preprocess, mixed_precision=pipeline.mixed_precision,
        metadata=dict(pipeline.metadata),
    )  # fmt: skip


@torch.no_grad()
def collect_error_examples(
    pipeline: Z3DPipeline,
    root: str | Path,
    *,
    protocol: str,
    split: str,
    max_per_scene: int,
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
) -> dict[str, torch.Tensor]:
    """The head's inputs and the conditional mean's log residual for every target view of a split.

    Returns:
        ``tokens``, ``rendered`` [V, P, C] (float16; ``rendered`` zeros without a rendered
        view), ``pixels`` [V, 3, H, W] (float16), ``depth`` [V, H, W] (the conditional mean,
        GT units), ``residual`` [V, H, W] (``log d̂ − log d``, 0 off the valid pixels),
        ``valid`` [V, H, W] (bool).
    """
    saved = pipeline.model.config
    # the unmirrored pass is what the head describes
    pipeline.model.config = replace(saved, mirror_average=False, point_estimate="conditional_mean")
    try:
        return _collect(
            pipeline,
            root,
            protocol=protocol,
            split=split,
            max_per_scene=max_per_scene,
            seed=seed,
            progress=progress,
        )
    finally:
        pipeline.model.config = saved


def _collect(pipeline, root, *, protocol, split, max_per_scene, seed, progress):
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in EXAMPLE_KEYS}
    plan = EvalConfig(protocol=protocol, split=split, max_per_scene=max_per_scene)
    for count, (_, sample) in enumerate(iter_samples(root, plan), start=1):
        src, tgt = sample.sources, sample.targets
        sid = sample_id(sample.meta)  # each sample's own noise, as z3d eval draws it
        scale = float(source_depth_scale(src.depth[None], src.valid[None])[0])
        pred = pipeline(
            src.images, targets_cam_from_world=tgt.cam_from_world, targets_K=tgt.K,
            source_cam_from_world=src.cam_from_world, metric_scale=scale, num_steps=1,
            seed=sample_seed(seed, sid), fov_tolerance=None, return_error_inputs=True,
        )  # fmt: skip
        inputs = pred.error_inputs
        valid = tgt.valid & (tgt.depth > 0) & torch.isfinite(inputs.depth) & (inputs.depth > 0)
        residual = inputs.depth.clamp_min(1e-6).log() - tgt.depth.clamp_min(1e-6).log()
        parts["tokens"].append(inputs.tokens[0].half())
        rendered = inputs.tokens[1] if len(inputs.tokens) > 1 else torch.zeros_like(inputs.tokens[0])
        parts["rendered"].append(rendered.half())
        parts["pixels"].append(inputs.pixels.half())
        parts["depth"].append(inputs.depth.float())
        parts["residual"].append(torch.where(valid, residual, torch.zeros_like(residual)).float())
        parts["valid"].append(valid)
        if progress is not None:
            progress(count)
    if not parts["tokens"]:
        raise ValueError(f"{root}: no {protocol} samples in split {split!r}")
    return {k: torch.cat(v) for k, v in parts.items()}


def _head_inputs(num_token_inputs: int, examples: dict[str, torch.Tensor], index: torch.Tensor):
    """A pixel head's token inputs ``num_token_inputs x [1, n, P, C]`` and pixel maps ``[1, n, 3, H, W]``."""
    keys = ("tokens", "rendered")[:num_token_inputs]
    return [examples[k][index].float()[None] for k in keys], examples["pixels"][index].float()[None]


def _grid(patch_size: int, examples: dict[str, torch.Tensor]) -> tuple[int, int]:
    H, W = examples["pixels"].shape[-2:]
    return H // patch_size, W // patch_size


@torch.no_grad()
def _predict(
    head: ErrorHead | DepthRefiner, examples: dict[str, torch.Tensor], batch_size: int
) -> torch.Tensor:
    """A pixel head's map of every example view, in batches; ``[V, H, W]``."""
    head.eval()
    out, grid, num_views = [], _grid(head.config.patch_size, examples), examples["tokens"].shape[0]
    for start in range(0, num_views, batch_size):
        index = torch.arange(start, min(start + batch_size, num_views))
        tokens, pixels = _head_inputs(head.config.num_token_inputs, examples, index)
        if isinstance(head, DepthRefiner):
            out.append(head(tokens, pixels, examples["depth"][index].float()[None], grid=grid)[0])
        else:
            out.append(head(tokens, pixels, grid=grid)[0])
    return torch.cat(out)


def predict_log_scale(
    head: ErrorHead, examples: dict[str, torch.Tensor], *, batch_size: int = 64
) -> torch.Tensor:
    """The head's ``log b`` of every example view; ``[V, H, W]``."""
    return _predict(head, examples, batch_size)


def _gt_depth(examples: dict[str, torch.Tensor], dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The examples' GT depth ``d̂ / exp(r)`` (the residual is ``log(d̂ / d)`` on the valid pixels),
    0 off them; ``[V, H, W]``."""
    gt = examples["depth"].to(dtype) / examples["residual"].to(dtype).exp()
    return torch.where(examples["valid"], gt, torch.zeros_like(gt))


def error_spearman(log_b: torch.Tensor, examples: dict[str, torch.Tensor]) -> float:
    """Spearman of the expected |error| ``b · d̂`` with the |error| ``|d̂ − d|``, per view, averaged.

    The diagnostics' uncertainty measure (``z3d analyze z3d``, ``z3d eval``'s ``error_spearman``:
    :func:`z3d.eval.metrics.uncertainty.error_rank_correlation`), on the examples' views.
    """
    depth = examples["depth"]
    return error_rank_correlation(log_b.exp() * depth, depth, _gt_depth(examples), examples["valid"])


def error_head_loss(
    log_b: torch.Tensor, residual: torch.Tensor, valid: torch.Tensor, *, config: ErrorTrainConfig
) -> torch.Tensor:
    """The training loss: the free-level NLL plus ``config.level_weight`` times the plain one."""
    pattern = laplace_nll(log_b, residual, valid, free_level=True)
    return pattern + config.level_weight * laplace_nll(log_b, residual, valid)


def _fit(
    module: nn.Module,
    num_views: int,
    loss_of: Callable[[torch.Tensor], torch.Tensor],
    *,
    steps: int,
    lr: float,
    config: ErrorTrainConfig,
    evaluate: Callable[[int], dict[str, Any]],
    log: Callable[[dict[str, Any]], None] | None,
    log_every: int,
    loss_key: str,
) -> list[dict[str, Any]]:
    """AdamW over random batches of views (``loss_of(index)``), cosine-decayed; the logged rows
    (the running training loss as ``loss_key``)."""
    gen = torch.Generator().manual_seed(config.seed)
    optim = torch.optim.AdamW(module.parameters(), lr=lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        optim, lambda step: 0.5 * (1.0 + math.cos(math.pi * min(step, steps) / steps))
    )
    history, running = [], []
    for step in range(1, steps + 1):
        module.train()
        loss = loss_of(torch.randint(num_views, (config.batch_size,), generator=gen))
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
        sched.step()
        running.append(float(loss.detach()))
        if step % log_every == 0 or step == steps:
            module.eval()
            row: dict[str, Any] = {"step": step, loss_key: float(np.mean(running)), **evaluate(step)}
            running = []
            history.append(row)
            if log is not None:
                log(row)
    module.eval()
    return history


def train_error_head(
    head: ErrorHead,
    examples: dict[str, torch.Tensor],
    *,
    config: ErrorTrainConfig,
    val_examples: dict[str, torch.Tensor] | None = None,
    log: Callable[[dict[str, Any]], None] | None = None,
    log_every: int = 250,
) -> list[dict[str, Any]]:
    """Fit ``head`` in place by :func:`error_head_loss`; the history of logged steps."""
    grid = _grid(head.config.patch_size, examples)

    def loss_of(index: torch.Tensor) -> torch.Tensor:
        tokens, pixels = _head_inputs(head.config.num_token_inputs, examples, index)
        log_b = head(tokens, pixels, grid=grid)[0]  # [batch, H, W]
        return error_head_loss(log_b, examples["residual"][index], examples["valid"][index], config=config)

    def evaluate(step: int) -> dict[str, Any]:
        if val_examples is None:
            return {}
        val_log_b = predict_log_scale(head, val_examples)
        r, valid = val_examples["residual"], val_examples["valid"]
        row = {
            "val_nll": float(laplace_nll(val_log_b, r, valid)),
            "val_nll_free_level": float(laplace_nll(val_log_b, r, valid, free_level=True)),
        }
        if step == config.steps:
            row["val_spearman"] = error_spearman(val_log_b, val_examples)
        return row

    return _fit(
        head, examples["tokens"].shape[0], loss_of, steps=config.steps, lr=config.lr, config=config,
        evaluate=evaluate, log=log, log_every=log_every, loss_key="train_nll",
    )  # fmt: skip


def predict_refinement(
    refiner: DepthRefiner, examples: dict[str, torch.Tensor], *, batch_size: int = 64
) -> torch.Tensor:
    """The refiner's correction ``δ`` of every example view's log depth; ``[V, H, W]``."""
    return _predict(refiner, examples, batch_size)


def refined_examples(examples: dict[str, torch.Tensor], delta: torch.Tensor) -> dict[str, torch.Tensor]:
    """The examples with the refined depth ``d̂ · exp(δ)`` and its residual (``r + δ``); the
    inputs (tokens, pixel maps) stay the unrefined estimate's, as the pipeline hands them over."""
    valid = examples["valid"]
    residual = torch.where(valid, examples["residual"] + delta, torch.zeros_like(delta))
    return {**examples, "depth": examples["depth"] * delta.exp(), "residual": residual}


def aligned_abs_rel(examples: dict[str, torch.Tensor], *, views_per_sample: int = 1) -> float:
    """The examples' AbsRel as ``z3d eval`` scores it: each view aligned to its GT (IRLS scale and
    shift, DECISIONS §13), averaged over a sample's views, then over samples."""
    per_view = evaluate_depth(examples["depth"].double(), _gt_depth(examples, torch.float64))[ABS_REL]  # [V]
    return float(per_view.reshape(-1, views_per_sample).mean(dim=1).mean())


def train_refiner(
    refiner: DepthRefiner,
    examples: dict[str, torch.Tensor],
    *,
    config: ErrorTrainConfig,
    val_examples: dict[str, torch.Tensor] | None = None,
    log: Callable[[dict[str, Any]], None] | None = None,
    log_every: int = 250,
) -> list[dict[str, Any]]:
    """Fit ``refiner`` in place by :func:`z3d.heads.refine.refine_loss`; the history of logged
    steps (``val_abs_rel``: the validation views' aligned AbsRel, refined; at the last step also
    ``val_abs_rel_unrefined``)."""
    grid = _grid(refiner.config.patch_size, examples)

    def loss_of(index: torch.Tensor) -> torch.Tensor:
        tokens, pixels = _head_inputs(refiner.config.num_token_inputs, examples, index)
        depth = examples["depth"][index].float()[None]
        delta = refiner(tokens, pixels, depth, grid=grid)[0]  # [batch, H, W]
        return refine_loss(delta, examples["residual"][index], examples["valid"][index])

    def evaluate(step: int) -> dict[str, Any]:
        if val_examples is None:
            return {}
        delta = predict_refinement(refiner, val_examples)
        row = {
            "val_loss": float(refine_loss(delta, val_examples["residual"], val_examples["valid"])),
            "val_abs_rel": aligned_abs_rel(refined_examples(val_examples, delta)),
        }
        if step == config.refine_steps:
            row["val_abs_rel_unrefined"] = aligned_abs_rel(val_examples)
        return row

    return _fit(
        refiner, examples["tokens"].shape[0], loss_of, steps=config.refine_steps, lr=config.refine_lr,
        config=config, evaluate=evaluate, log=log, log_every=log_every, loss_key="train_loss",
    )  # fmt: skip


def _weights_digest(directory: Path) -> str:
    digest = hashlib.md5()
    with open(directory / "model.safetensors", "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _examples(path: Path, make: Callable[[], dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The examples cached at ``path`` (safetensors), computed and written atomically if absent."""
    from safetensors.torch import load_file, save_file

    if path.is_file():
        return load_file(str(path))
    examples = make()
    with atomic_path(path) as tmp:
        save_file({k: v.contiguous() for k, v in examples.items()}, str(tmp))
    return examples


EXAMPLE_FIELDS = ("protocols", "split", "max_per_scene", "val_max_per_scene", "seed")
# 2: each sample draws its own noise seed, as z3d eval does (1, before 2026-12-25: one per bucket)
EXAMPLES_VERSION = 2


def _examples_identity(identity: dict[str, Any]) -> dict[str, Any]:
    """The part of a run's identity its cached examples depend on."""
    config = identity.get("config") or {}
    return {
        **{k: identity.get(k) for k in ("examples_version", "z3d_weights_md5", "data", "val_data")},
        **{k: config.get(k) for k in EXAMPLE_FIELDS},
    }


def run_error_training(
    z3d: str | Path,
    data: str | Path,
    out: str | Path,
    *,
    config: ErrorTrainConfig,
    val_data: str | Path | None = None,
    overwrite: bool = False,
    log: Callable[[str], None] = print,
) -> Path:
    """Collect the examples, fit the head, write ``out/model`` (the pipeline with its error head).

    A run directory holds ``error_run.json`` (what it is: the Z3D weights' digest, the data, the
    config). A rerun of the same run reuses its cached examples; another run in the directory
    needs ``overwrite``, which still reuses the examples when what they were collected from
    (the Z3D weights, the data, ``protocols``, ``split``, the per-scene counts, the seed) is the
    same, the examples being a deterministic function of it.
    """
    from z3d.zoo import resolve_pipeline

    out = Path(out)
    pipeline = Z3DPipeline.from_pretrained(z3d)
    token_inputs = max(config.num_token_inputs, config.refine_token_inputs if config.refine else 0)
    if pipeline.model.config.dit.camera_conditioning != "rays_render" and token_inputs == 2:
        raise ValueError(
            f"{z3d}: a {pipeline.model.config.dit.camera_conditioning!r} model has no rendered view"
        )
    if config.keep_refiner and (config.refine or pipeline.model.refiner is None):
        raise ValueError(
            f"{z3d}: keep_refiner needs a model with a refiner and refine=false"
            + (" (this model has none)" if pipeline.model.refiner is None else "")
        )
    refiner_config = None  # the heads' settings made before collecting: a bad one fails at once
    dim, patch = pipeline.model.config.dit.in_dim, pipeline.model.backbone.patch_size
    if config.refine:
        refiner_config = DepthRefinerConfig(
            token_dim=dim, num_token_inputs=config.refine_token_inputs, patch_size=patch,
            conv_channels=config.refine_conv_channels, dilations=config.refine_dilations,
            max_delta=config.refine_max_delta, max_view_gap=config.refine_max_view_gap,
            fill_inputs=config.refine_fill_inputs, coarse_dilations=config.refine_coarse_dilations,
        )  # fmt: skip
    head_config = ErrorHeadConfig(
        token_dim=dim, num_token_inputs=config.num_token_inputs, patch_size=patch, hidden_dim=config.hidden_dim,
        token_kernel=config.token_kernel, feature_channels=config.feature_channels,
        conv_channels=config.conv_channels, fill_inputs=config.fill_inputs,
    )  # fmt: skip
    z3d_dir, _ = resolve_pipeline(z3d)
    identity = {
        "z3d": str(z3d), "z3d_weights_md5": _weights_digest(Path(z3d_dir)), "examples_version": EXAMPLES_VERSION,
        "data": str(data), "val_data": None if val_data is None else str(val_data),
        "config": config_to_dict(config),
    }  # fmt: skip
    run_file = out / RUN_CONFIG_NAME
    previous = read_json_object(run_file) if run_file.is_file() else None
    if previous is not None and previous != identity and not overwrite:
        raise ValueError(f"{run_file}: another run is in {out} (pass --overwrite to start over)")
    if previous is None and out.exists() and any(out.iterdir()) and not overwrite:
        raise ValueError(f"{out}: not empty (pass --overwrite to start over)")
    if previous is None or _examples_identity(previous) != _examples_identity(identity):
        for stale in (out / "examples").glob("*.safetensors"):
            stale.unlink()
    (out / "examples").mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_file, identity)

    def collect(root, split, protocol, per_scene):
        def make():
            log(f"collecting {root} {split} {protocol} (up to {per_scene} per scene)")

            def progress(count: int) -> None:
                if count % 200 == 0:
                    log(f"  {count} samples")

            return collect_error_examples(
                pipeline, root, protocol=protocol, split=split, max_per_scene=per_scene, seed=config.seed,
                progress=progress,
            )  # fmt: skip

        return make

    parts = [
        _examples(
            out / "examples" / f"train_{p}.safetensors", collect(data, config.split, p, config.max_per_scene)
        )
        for p in config.protocols
    ]
    examples = {k: torch.cat([p[k] for p in parts]) for k in EXAMPLE_KEYS}
    val = None
    if val_data is not None:
        val = _examples(
            out / "examples" / "val_1to1.safetensors",
            collect(val_data, "test", "1to1", config.val_max_per_scene),
        )
    refiner, refine_history = (pipeline.model.refiner if config.keep_refiner else None), []
    if refiner_config is not None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            refiner = DepthRefiner(refiner_config)
        log(
            f"training the depth refiner on {examples['tokens'].shape[0]} views for {config.refine_steps} steps"
        )
        refine_history = train_refiner(
            refiner, examples, config=config, val_examples=val, log=lambda row: log(json.dumps(row))
        )
    if refiner is not None:  # the error head describes the refined depth
        examples = refined_examples(examples, predict_refinement(refiner, examples))
        if val is not None:
            val = refined_examples(val, predict_refinement(refiner, val))
    result = with_error_head(pipeline, head_config, seed=config.seed, refiner=refiner)
    log(f"training the error head on {examples['tokens'].shape[0]} views for {config.steps} steps")
    history = train_error_head(
        result.model.error_head,
        examples,
        config=config,
        val_examples=val,
        log=lambda row: log(json.dumps(row)),
    )
    with open(out / "history.jsonl", "w") as f:
        f.writelines(json.dumps({"part": "refiner", **row}) + "\n" for row in refine_history)
        f.writelines(json.dumps(row) + "\n" for row in history)
    kept = {}
    if config.keep_refiner:  # how the kept refiner was fitted, from the given model's record
        before = dict(pipeline.metadata.get("error_head_training") or {})
        kept = {"refiner_training": {k: v for k, v in before.items() if k != "history"}}
    result.metadata["error_head_training"] = {
        **identity,
        "views": int(examples["tokens"].shape[0]),
        "history": history,
        **({"refiner_history": refine_history} if refine_history else {}),
        **kept,
    }
    return result.save_pretrained(out / "model")


def load_error_train_config(payload: dict[str, Any], *, where: str) -> ErrorTrainConfig:
    """An :class:`ErrorTrainConfig` from a JSON object (unknown keys are errors)."""
    return config_from_dict(ErrorTrainConfig, payload, where=where)
