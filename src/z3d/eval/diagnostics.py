"""Diagnostics of a trained Z3D model: does it see geometry, or regress a mean room?

Five measurements on mined samples of a dataset (``z3d analyze z3d``):

* **identity probe** — every target is replaced by source 0 itself (same pose, same K):
  the denoiser only has to copy what the 3DFM already knows. Z3D's AbsRel is compared with
  the 3DFM oracle's (the 3DFM's own depth of source 0, decoded from its tokens).
* **fit** — AbsRel on training rooms against held-out rooms (under- vs over-fitting), beside
  the 3DFM oracle's and reprojection's on the same samples: the two splits' samples differ in
  difficulty, so the split-to-split change of Z3D / oracle (and Z3D − reprojection) is what
  separates over-fitting from harder samples, not Z3D's own AbsRel.
* **σ bands** — the flow-matching velocity MSE at fixed noise levels σ (band midpoints):
  where along the noise scale the model has learned something.
* **steps** — AbsRel and depth-gradient W1 against the number of Euler steps; a model that
  regresses the conditional mean scores the same at 1 step as at 50.
* **uncertainty** — Spearman correlation, over the valid pixels of each target, between the
  per-pixel std of several samples and the |error| of their mean, averaged over samples; with
  an error head (``Z3DConfig.error_head``), the same for its learnt expected error.

AbsRel and gradient W1 are those of the evaluation runner (:func:`z3d.eval.runner.score_prediction`,
per-view alignment as in the tables), so the numbers compare with ``z3d eval``'s.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from z3d.data.sample import Z3DSample
from z3d.eval.methods import OracleMethod, ReprojectionMethod
from z3d.eval.metrics.names import ABS_REL, GRAD_WASSERSTEIN
from z3d.eval.metrics.uncertainty import spearman
from z3d.eval.runner import EvalConfig, iter_samples, sample_seed, score_prediction
from z3d.model import encode_source_tokens, encode_target_tokens, relative_pose12, source_depth_scale
from z3d.pipeline import Z3DPipeline


@dataclass(frozen=True, kw_only=True)
class DiagnosticsConfig:
    """What :func:`run_diagnostics` measures.

    Attributes:
        protocol: ``1to1`` or ``2to4`` (the model's training setting).
        split: held-out split; ``train_split`` is the fit's other side.
        samples: samples per measurement (evenly taken from both buckets, in mined order).
        steps: Euler step counts of the steps measurement.
        num_steps: Euler steps of the other measurements.
        uncertainty_samples: samples drawn per target for the std map.
        sigma_bands: edges of the σ bands of the velocity MSE.
        seed: noise seed (per sample: ``sample_seed(seed, id)``).
    """

    protocol: str = "1to1"
    split: str = "test"
    train_split: str = "train"
    samples: int = 20
    steps: tuple[int, ...] = (1, 2, 4, 10, 50)
    num_steps: int = 50
    uncertainty_samples: int = 4
    sigma_bands: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
    seed: int = 0
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        if self.samples < 1:
            raise ValueError(f"samples: must be >= 1, got {self.samples}")
        if self.uncertainty_samples < 2:
            raise ValueError(f"uncertainty_samples: must be >= 2, got {self.uncertainty_samples}")
        if not self.steps or min(self.steps) < 1:
            raise ValueError(f"steps: need positive step counts, got {self.steps}")
        edges = self.sigma_bands
        if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])) or edges[0] < 0 or edges[-1] > 1:
            raise ValueError(f"sigma_bands: need increasing edges in [0, 1], got {edges}")


def patch_border_ratio(depth: torch.Tensor, patch_size: int) -> float:
    """How much a depth map jumps at patch borders: mean |Δ log d| across them over inside patches.

    Neighbour differences (horizontal and vertical) are split by whether the pair straddles a
    border of the ``patch_size`` grid; 1.0 means no patch structure, a blocky map (a model that
    predicts each patch on its own) scores above 1, GT depth of the toy rooms about 0.9.

    Shapes:
        depth ``[..., H, W]`` (positive; non-positive pixels are clamped) -> scalar.
    """
    log_d = torch.log(depth.double().clamp(min=1e-6))
    dx = (log_d[..., :, 1:] - log_d[..., :, :-1]).abs()  # [..., H, W-1]
    dy = (log_d[..., 1:, :] - log_d[..., :-1, :]).abs()  # [..., H-1, W]
    col_border = (torch.arange(dx.shape[-1]) % patch_size) == patch_size - 1
    row_border = (torch.arange(dy.shape[-2]) % patch_size) == patch_size - 1
    across = torch.cat([dx[..., col_border].flatten(), dy[..., row_border, :].flatten()])
    inside = torch.cat([dx[..., ~col_border].flatten(), dy[..., ~row_border, :].flatten()])
    if across.numel() == 0 or inside.numel() == 0:
        raise ValueError(
            f"patch_border_ratio: a {tuple(depth.shape[-2:])} map has no patch border of size {patch_size}"
        )
    return float(across.mean() / inside.mean().clamp(min=1e-12))


def _samples(root, config: DiagnosticsConfig, split: str) -> list[tuple[str, Z3DSample]]:
    """The first ``config.samples`` samples of ``split``, spread over scenes and buckets."""
    eval_cfg = replace(config.eval, protocol=config.protocol, split=split, max_per_scene=1)
    out = []
    for item in iter_samples(root, eval_cfg):
        out.append(item)
        if len(out) >= config.samples:
            break
    if not out:
        raise ValueError(f"{root}: no {config.protocol} samples in split {split!r}")
    return out


def _metric_scale(sample: Z3DSample) -> float:
    """Source 0's median GT depth: the caller's units, as ``z3d eval`` hands them over."""
    return float(source_depth_scale(sample.sources.depth[None], sample.sources.valid[None])[0])


def _predict(
    pipeline: Z3DPipeline,
    sample: Z3DSample,
    *,
    seed: int,
    num_steps: int,
    num_samples: int = 1,
    point_estimate: str | None = None,
):
    src, tgt = sample.sources, sample.targets
    scale = _metric_scale(sample)
    return pipeline(
        src.images, targets_cam_from_world=tgt.cam_from_world, targets_K=tgt.K,
        source_cam_from_world=src.cam_from_world, metric_scale=scale,
        num_steps=num_steps, num_samples=num_samples, seed=seed,
        fov_tolerance=None,  # the dataset's own cameras are measured, never refused (as z3d eval)
        point_estimate=point_estimate,
    )  # fmt: skip


def _score(depth: torch.Tensor, sample: Z3DSample, config: DiagnosticsConfig) -> dict[str, float]:
    tgt = sample.targets
    metrics, _, _ = score_prediction(
        depth, tgt.depth, tgt.valid, tgt.K, tgt.cam_from_world, config=config.eval
    )
    return metrics


def _mean(rows: Sequence[dict[str, float]], key: str) -> float | None:
    values = [r[key] for r in rows if key in r and np.isfinite(r[key])]
    return float(np.mean(values)) if values else None


def identity_sample(sample: Z3DSample) -> Z3DSample:
    """The sample with its one target replaced by source 0 (pose, K, image and GT)."""
    src = sample.sources

    def first(x):
        return None if x is None else x[:1].clone()

    target = replace(
        src, images=first(src.images), depth=first(src.depth), valid=first(src.valid), K=first(src.K),
        cam_from_world=first(src.cam_from_world), ldi=first(src.ldi),
    )  # fmt: skip
    return replace(sample, targets=target)


def identity_probe(pipeline: Z3DPipeline, samples, config: DiagnosticsConfig) -> dict[str, Any]:
    """Z3D at source 0's own camera against the 3DFM's own depth of source 0."""
    z3d_rows, oracle_rows = [], []
    for sid, sample in samples:
        probe = identity_sample(sample)
        pred = _predict(pipeline, probe, seed=sample_seed(config.seed, sid), num_steps=config.num_steps)
        z3d_rows.append(_score(pred.depth, probe, config))
        oracle_rows.append(_score(pred.source_depth[:1], probe, config))  # the 3DFM's depth of source 0
    z3d, oracle = _mean(z3d_rows, ABS_REL), _mean(oracle_rows, ABS_REL)
    return {
        "z3d_abs_rel": z3d,
        "oracle_abs_rel": oracle,
        "ratio": None if not z3d or not oracle else z3d / oracle,
        "samples": len(z3d_rows),
    }


def fit(pipeline: Z3DPipeline, train_samples, test_samples, config: DiagnosticsConfig) -> dict[str, Any]:
    """AbsRel on training rooms and on held-out rooms, with the 3DFM oracle's and reprojection's.

    ``{split}_abs_rel`` is Z3D's mean AbsRel on a split, ``{split}_oracle_abs_rel`` and
    ``{split}_reprojection_abs_rel`` the references' on the same samples (the pipeline's frozen
    3DFM, scored as ``z3d eval`` scores them), ``{split}_oracle_ratio`` Z3D's / the oracle's.
    """
    references = {
        "oracle": OracleMethod(pipeline.model.backbone),
        "reprojection": ReprojectionMethod(pipeline.model.backbone),
    }
    out: dict[str, Any] = {}
    for name, samples in (("train", train_samples), ("held_out", test_samples)):
        rows: dict[str, list[dict[str, float]]] = {"z3d": [], "oracle": [], "reprojection": []}
        for sid, s in samples:
            seed, scale = sample_seed(config.seed, sid), _metric_scale(s)
            rows["z3d"].append(
                _score(_predict(pipeline, s, seed=seed, num_steps=config.num_steps).depth, s, config)
            )
            for ref, method in references.items():
                rows[ref].append(_score(method.predict(s, scale=scale, seed=seed).depth, s, config))
        z3d, oracle = _mean(rows["z3d"], ABS_REL), _mean(rows["oracle"], ABS_REL)
        out[f"{name}_abs_rel"] = z3d
        out[f"{name}_oracle_abs_rel"] = oracle
        out[f"{name}_reprojection_abs_rel"] = _mean(rows["reprojection"], ABS_REL)
        out[f"{name}_oracle_ratio"] = None if not z3d or not oracle else z3d / oracle
        out[f"{name}_samples"] = len(rows["z3d"])
    return out


def steps_sweep(pipeline: Z3DPipeline, samples, config: DiagnosticsConfig) -> list[dict[str, Any]]:
    """AbsRel and gradient W1 against the number of Euler steps (the same noise for every count).

    The samples are scored whatever the model's ``point_estimate`` (the sweep measures the sampler).
    """
    table = []
    for steps in config.steps:
        rows = [
            _score(
                _predict(
                    pipeline, s, seed=sample_seed(config.seed, sid), num_steps=steps, point_estimate="samples"
                ).depth,
                s,
                config,
            )
            for sid, s in samples
        ]
        table.append(
            {"steps": steps, "abs_rel": _mean(rows, ABS_REL), "grad_w1": _mean(rows, GRAD_WASSERSTEIN)}
        )
    return table


def _uncertainty_predictions(pipeline: Z3DPipeline, samples, config: DiagnosticsConfig):
    """``(sample, prediction)`` with ``config.uncertainty_samples`` samples each, as the uncertainty row draws them."""
    for sid, s in samples:
        pred = _predict(
            pipeline, s, seed=sample_seed(config.seed, sid), num_steps=config.num_steps,
            num_samples=config.uncertainty_samples,
        )  # fmt: skip
        yield s, pred


def uncertainty_inputs(pipeline: Z3DPipeline, root, config: DiagnosticsConfig):
    """The uncertainty row's ``(sample, prediction)`` pairs on ``config.split`` of ``root``, for analyses."""
    yield from _uncertainty_predictions(pipeline, _samples(root, config, config.split), config)


def view_errors(sample: Z3DSample, pred) -> Iterator[tuple[int, torch.Tensor, np.ndarray]]:
    """``(view, valid, |error|)`` of each target view with 3 or more valid pixels.

    Shapes:
        valid [H, W] (GT-valid and finite predicted depth); |error| [valid pixels], in the GT's units.
    """
    tgt = sample.targets
    for v in range(tgt.depth.shape[0]):
        valid = tgt.valid[v] & torch.isfinite(pred.depth[v])
        if int(valid.sum()) >= 3:
            yield v, valid, (pred.depth[v] - tgt.depth[v]).abs()[valid].numpy()


def uncertainty(pipeline: Z3DPipeline, samples, config: DiagnosticsConfig) -> dict[str, Any]:
    """Spearman(std, |error|) over each target's valid pixels, averaged over targets.

    The error is the model's point estimate's (``Z3DConfig.point_estimate``); the std the samples';
    ``spearman_learnt_error`` the same for the error head's ``depth_error`` (None without one).
    """
    rhos, learnt = [], []
    for s, pred in _uncertainty_predictions(pipeline, samples, config):
        for v, valid, err in view_errors(s, pred):
            rho = spearman(pred.depth_std[v][valid].numpy(), err)
            if np.isfinite(rho):
                rhos.append(rho)
            if pred.depth_error is not None:
                rho = spearman(pred.depth_error[v][valid].numpy(), err)
                if np.isfinite(rho):
                    learnt.append(rho)
    return {
        "spearman_std_error": float(np.mean(rhos)) if rhos else None,
        "spearman_learnt_error": float(np.mean(learnt)) if learnt else None,
        "targets": len(rhos),
    }


@torch.no_grad()
def sigma_band_losses(pipeline: Z3DPipeline, samples, config: DiagnosticsConfig) -> list[dict[str, Any]]:
    """Velocity MSE of the standardised target tokens at each σ band's midpoint."""
    from z3d.diffusion.schedules import velocity_target

    model = pipeline.model
    device = pipeline.device
    edges = config.sigma_bands
    mids = [(a + b) / 2 for a, b in zip(edges, edges[1:])]
    losses: list[list[float]] = [[] for _ in mids]
    for sid, s in samples:
        src, tgt = s.sources, s.targets
        taps, grid = encode_source_tokens(model.backbone, src.images[None].to(device))
        tokens = encode_target_tokens(
            model.backbone, src.images[None].to(device), tgt.images[None].to(device)
        )
        x0 = model.standardizer.normalize(tokens)
        scale = source_depth_scale(src.depth[None], src.valid[None])  # [1]
        pose12 = relative_pose12(src.cam_from_world[None, 0], tgt.cam_from_world[None], scale).to(device)
        source_depth = model.backbone.decode_depth(taps, grid=grid).depth.float().cpu()
        tgt_geo, src_geo = model.camera_geometry(
            cam_from_world_src=src.cam_from_world[None], K_src=src.K[None],
            cam_from_world_tgt=tgt.cam_from_world[None], K_tgt=tgt.K[None],
            pose_scale=scale, grid=grid, source_depth=source_depth, source_taps=taps,
            source_images=src.images[None].to(device),
        )  # fmt: skip
        gen = torch.Generator().manual_seed(sample_seed(config.seed, sid))
        noise = torch.randn(x0.shape, generator=gen).to(device)
        for k, sigma in enumerate(mids):
            t = torch.full((1,), sigma, device=device)
            x_t = (1 - sigma) * x0 + sigma * noise
            v = model.denoiser(
                x_t, t, pose12, grid=grid, sources=taps,
                target_geometry=None if tgt_geo is None else tgt_geo.to(device),
                source_geometry=None if src_geo is None else src_geo.to(device),
            )  # fmt: skip
            losses[k].append(float(torch.mean((v.float() - velocity_target(x0, noise)) ** 2)))
    return [
        {"sigma_low": a, "sigma_high": b, "velocity_mse": float(np.mean(vals))}
        for (a, b), vals in zip(zip(edges, edges[1:]), losses)
    ]


def run_diagnostics(pipeline: Z3DPipeline, root, config: DiagnosticsConfig) -> dict[str, Any]:
    """All five measurements; a JSON-ready dict."""
    test = _samples(root, config, config.split)
    train = _samples(root, config, config.train_split)
    return {
        "config": {
            "protocol": config.protocol,
            "split": config.split,
            "train_split": config.train_split,
            "samples": config.samples,
            "num_steps": config.num_steps,
            "seed": config.seed,
            "uncertainty_samples": config.uncertainty_samples,
            "conditioning": getattr(pipeline.model.config.dit, "camera_conditioning", "pose12"),
        },  # fmt: skip
        "sample_ids": [sid for sid, _ in test],
        "identity": identity_probe(pipeline, test, config),
        "fit": fit(pipeline, train, test, config),
        "sigma_bands": sigma_band_losses(pipeline, test, config),
        "steps": steps_sweep(pipeline, test, config),
        "uncertainty": uncertainty(pipeline, test, config),
    }


def diagnostics_markdown(report: dict[str, Any]) -> str:
    """The report as Markdown tables."""

    def f(x) -> str:
        return "–" if x is None else f"{x:.3f}"

    idn, fit_, unc = report["identity"], report["fit"], report["uncertainty"]
    lines = [
        f"Z3D diagnostics ({report['config']['protocol']}, split `{report['config']['split']}`, "
        f"{report['config']['samples']} samples, conditioning `{report['config']['conditioning']}`)",
        "",
        "| measurement | value |",
        "|---|---|",
        f"| identity probe: Z3D AbsRel / 3DFM oracle AbsRel | {f(idn['z3d_abs_rel'])} / {f(idn['oracle_abs_rel'])} "
        f"(ratio {f(idn['ratio'])}) |",
        f"| AbsRel on train rooms / held-out rooms | {f(fit_['train_abs_rel'])} / {f(fit_['held_out_abs_rel'])} |",
        f"| the same samples, 3DFM oracle: train / held-out | {f(fit_['train_oracle_abs_rel'])} / "
        f"{f(fit_['held_out_oracle_abs_rel'])} |",
        f"| the same samples, reprojection: train / held-out | {f(fit_['train_reprojection_abs_rel'])} / "
        f"{f(fit_['held_out_reprojection_abs_rel'])} |",
        f"| Z3D / oracle: train / held-out (over-fitting: the held-out ratio above the train one) | "
        f"{f(fit_['train_oracle_ratio'])} / {f(fit_['held_out_oracle_ratio'])} |",
        f"| Spearman(per-pixel std of {report['config']['uncertainty_samples']} samples, abs error) "
        f"| {f(unc['spearman_std_error'])} |",
        *(
            [
                f"| Spearman(the error head's expected abs error, abs error) | {f(unc['spearman_learnt_error'])} |"
            ]
            if unc.get("spearman_learnt_error") is not None
            else []
        ),
        "",
        "| Euler steps | AbsRel | gradient W1 |",
        "|---|---|---|",
        *[f"| {r['steps']} | {f(r['abs_rel'])} | {f(r['grad_w1'])} |" for r in report["steps"]],
        "",
        "| σ band | velocity MSE |",
        "|---|---|",
        *[
            f"| [{r['sigma_low']:.1f}, {r['sigma_high']:.1f}) | {f(r['velocity_mse'])} |"
            for r in report["sigma_bands"]
        ],
    ]
    return "\n".join(lines) + "\n"
