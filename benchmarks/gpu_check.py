"""One prepared GPU check of VGGT-1B-shaped Z3D training and sampling (issue #17).

Runs in minutes on one GPU and prints a JSON report, then a short table. Sections, in the
order they run (each guarded: a failure is recorded as an error string and the next section
runs; once ``--budget-s`` is spent, the remaining sections are skipped with a note):

1. ``build``: VGGT-1B with random weights (no checkpoint is reachable) and the ``vggt1b``
   Z3D preset's model on the device; the aggregator and the denoiser in bf16, the DPT/camera
   heads in fp32 (they decode in fp32, as the pipeline does). Parameter counts are checked
   against the same configs built on the meta device and against the README's figures; the
   FLOPs of one training sample of each stage are counted here (``FlopCounterMode``).
2. ``encode_decode``: a 2-view 518² batch encoded (bf16 autocast) and its depth decoded.
3. ``sampling``: 1 -> 1 and 2 -> 4, with and without the cross-attention K/V cache, for 50
   steps and a few-step setting: s per target view, and GFLOP/s against a same-dtype dense
   matmul measured in the same section (``benchmarks/sampling.py``'s probe).
4. ``numerics``: one DiT forward in bf16 (autocast, and bf16 weights) vs fp32 (TF32 off).
5. ``train_stage1`` / ``train_stage2``: N optimiser steps of each stage through the project's
   own loop (:func:`z3d.train.loop.train`) and task (:class:`~z3d.train.z3d_task.Z3DTask`) at
   the preset's per-device batch (halved on out-of-memory until it fits), activation
   checkpointing on: s/step, samples/s, peak memory against the README's estimate, model FLOP
   utilisation against the device's bf16 peak. The inference model of ``build`` is freed
   first, so the training peak holds only what training holds (the frozen backbone included).

The training samples are synthetic and in memory (:class:`SyntheticSamples`): random images,
positive random depth, random poses, at the preset's resolution; no dataset or toy world is
read. The task subclass only swaps in these samples, initialises the model on the device and
exports nothing at the end; the loss, the optimiser, EMA, accumulation and precision are the
project's own. A micro-batch is one optimiser step here (``grad_accum=1``); the preset's
accumulation is reported as a projection.

    python benchmarks/gpu_check.py --out runs/gpu_check.json     # on a GPU (< 8 min on an H100)
    python benchmarks/gpu_check.py --dry-run                     # the same code at toy size on a CPU
    bash benchmarks/gpu_check.sh                                 # on a bare GPU machine (docs/gpu-check.md)
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import importlib.metadata
import importlib.util
import json
import math
import platform
import statistics
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import torch
from torch import nn
from torch.utils.data import Dataset
from torch.utils.flop_counter import FlopCounterMode

from z3d.backbones.vggt import VGGT, VGGTConfig, vggt_1b_config, vggt_toy_config
from z3d.data.sample import Views, Z3DSample
from z3d.diffusion.dit import DiT
from z3d.diffusion.sampling import sample_tokens
from z3d.model import Z3DModel
from z3d.train.loop import train
from z3d.train.z3d_task import Z3D_PRESETS, Z3DTask, Z3DTrainConfig, Z3DTrainModule
from z3d.utils.runtime import RuntimeConfig, setup_runtime

SCHEMA = "z3d-gpu-check/1"
GB = 1e9  # decimal GB, the README's unit

# Dense bf16 peaks (TFLOP/s, no sparsity) by device name: the first row whose substrings all occur.
PEAK_BF16_TFLOPS: tuple[tuple[tuple[str, ...], float], ...] = (
    (("H200",), 989.0),
    (("H100", "PCIE"), 756.0),
    (("H100", "HBM3"), 989.0),  # the SXM part reports itself as "NVIDIA H100 80GB HBM3"
    (("H100", "SXM"), 989.0),
    (("A100",), 312.0),
)

# What the README states for the full-size run ("Going to VGGT-1B on a GPU cluster").
README = {
    "backbone_params": 1_190_596_120,  # VGGT-1B without the track head (tests/backbones/test_vggt.py)
    "denoiser_params": 1.21e9,  # "DiT 2048 x 12 blocks x 16 heads (1.21 B parameters)"
    "sampling_weights_gb": 5.0,  # "Sampling needs only the bf16 weights (≈ 5 GB for 3DFM + DiT)"
    "train_bytes_per_denoiser_param": 16 + 4,  # fp32 weights + grads + AdamW (16 B) + fp32 EMA (4 B)
    "backbone_bytes_per_param": 2,  # "the frozen VGGT-1B 2.4 GB in bf16"
    "activations_gb": "low tens of GB at 16 samples per GPU",
    "device_gb": 80.0,  # "an 80 GB A100/H100 fits a per-device batch of 16"
}


def peak_bf16_tflops(device_name: str) -> float | None:
    """The device's dense bf16 peak from :data:`PEAK_BF16_TFLOPS`; None when unknown."""
    name = device_name.upper()
    for needles, peak in PEAK_BF16_TFLOPS:
        if all(n in name for n in needles):
            return peak
    return None


# -- sizes ------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class Sizes:
    """Everything that differs between the full-size check and its CPU dry run."""

    name: Literal["full", "dry_run"]
    preset: str  # a Z3D_PRESETS key
    backbone: Callable[[], VGGTConfig]
    resolution: int
    steps: int
    warmup_steps: int
    many_steps: int  # the paper's sampling setting (50)
    few_steps: int
    matmul_size: int
    matmul_seconds: float
    repeats: int  # timed sampling runs per setting; the fastest is kept
    min_section_s: dict[str, float] = field(
        default_factory=dict
    )  # a section starts only with this much budget left
    nominal: bool  # compare with the README's figures


FULL = Sizes(
    name="full", preset="vggt1b", backbone=vggt_1b_config, resolution=518, steps=6, warmup_steps=2, many_steps=50, few_steps=4,
    matmul_size=8192, matmul_seconds=1.0, repeats=2, nominal=True,
    # rough H100 costs, with margin: a section that may not finish inside the budget does not start
    min_section_s={"build": 30, "encode_decode": 10, "sampling": 60, "numerics": 15, "train_stage1": 90, "train_stage2": 90},
)  # fmt: skip
DRY_RUN = Sizes(
    name="dry_run",
    preset="toy",
    backbone=lambda: vggt_toy_config(embed_dim=16, depth=4, num_heads=2, img_size=28),
    resolution=28, steps=2, warmup_steps=1, many_steps=8, few_steps=2, matmul_size=256, matmul_seconds=0.1,
    repeats=1, nominal=False,
)  # fmt: skip


# -- synthetic samples --------------------------------------------------------------------------
class SyntheticSamples(Dataset):
    """In-memory samples of the task's shapes: random RGB, depth in [1, 5], random poses.

    A small pool is drawn once (seeded) and cycled, so a step costs no data generation.

    Args:
        num_sources, num_targets: views per sample.
        resolution: square image size.
        length: items per epoch.
        pool: distinct samples drawn.
    """

    def __init__(
        self, *, num_sources: int, num_targets: int, resolution: int, length: int = 100_000, pool: int = 4
    ) -> None:
        gen = torch.Generator().manual_seed(0)
        self.length = length
        self.items = [
            Z3DSample(
                sources=_random_views(num_sources, resolution, gen),
                targets=_random_views(num_targets, resolution, gen),
                meta={"dataset": "synthetic", "index": i},
            ).validate()
            for i in range(pool)
        ]

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> Z3DSample:
        return self.items[index % len(self.items)]


def _random_views(num_views: int, size: int, gen: torch.Generator) -> Views:
    angles = 0.2 * torch.randn(num_views, 3, generator=gen)
    cam_from_world = torch.eye(4).repeat(num_views, 1, 1)  # [S, 4, 4]
    cam_from_world[:, :3, :3] = torch.linalg.matrix_exp(_skew(angles))
    cam_from_world[:, :3, 3] = 0.5 * torch.randn(num_views, 3, generator=gen)
    K = torch.tensor(
        [[float(size), 0.0, size / 2 - 0.5], [0.0, float(size), size / 2 - 0.5], [0.0, 0.0, 1.0]]
    )
    return Views(
        images=torch.rand(num_views, 3, size, size, generator=gen),
        depth=1.0 + 4.0 * torch.rand(num_views, size, size, generator=gen),
        valid=torch.ones(num_views, size, size, dtype=torch.bool),
        K=K.repeat(num_views, 1, 1),  # [S, 3, 3]
        cam_from_world=cam_from_world,
    )


def _skew(v: torch.Tensor) -> torch.Tensor:
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*v.shape[:-1], 3, 3)


class CheckTask(Z3DTask):
    """:class:`Z3DTask` on :class:`SyntheticSamples`: no validation set, nothing exported.

    The model is built on the device (a 1.2 B-parameter init on the CPU costs tens of
    seconds) and calibrated afterwards, exactly as ``Z3DTask.build_model`` calibrates it.
    """

    def __init__(self, config: Z3DTrainConfig, *, backbone: VGGT, device: torch.device, dataset: Dataset):
        super().__init__(config, backbone=backbone, calibrate=True, device=device)
        self._train_set = dataset

    @staticmethod
    def check_config(config: Z3DTrainConfig) -> None:
        """Synthetic samples need no ``data.root``."""

    def val_dataset(self) -> Dataset | None:
        return None

    def build_model(self) -> Z3DTrainModule:
        calibrate, self._calibrate_enabled = self._calibrate_enabled, False
        try:
            with torch.device(self.device):
                module = super().build_model()
        finally:
            self._calibrate_enabled = calibrate
        if calibrate:
            self.calibrate(module.z3d)
        return module

    def export(self, model: torch.nn.Module, directory: Path) -> None:
        """A timing run keeps no weights."""


# -- measuring ------------------------------------------------------------------------------------
def to_bf16(module: torch.nn.Module) -> torch.nn.Module:
    """Weights to bf16 in place, normalisation layers kept fp32 (they compute in fp32 under autocast;
    the CPU's layer norm refuses an fp32 input with bf16 parameters)."""
    module.to(torch.bfloat16)
    for m in module.modules():
        if isinstance(m, (nn.LayerNorm, nn.GroupNorm)):
            m.float()
    return module


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _autocast(device: torch.device):
    return torch.autocast(device.type, dtype=torch.bfloat16)


def _free(device: torch.device) -> None:
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()


def _memory_gb(device: torch.device) -> float | None:
    return torch.cuda.memory_allocated(device) / GB if device.type == "cuda" else None


def _peak_gb(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / GB if device.type == "cuda" else None


def _peak_reserved_gb(device: torch.device) -> float | None:
    return torch.cuda.max_memory_reserved(device) / GB if device.type == "cuda" else None


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def count_flops(fn: Callable[[], Any], device: torch.device) -> int:
    """FLOPs (multiply-add = 2) of ``fn``, attention included.

    Attention runs only on kernels the counter has a formula for: the math path on a CPU (its
    flash kernel has none); flash / memory-efficient (math as the fallback) on CUDA, not cuDNN.
    """
    from torch.nn.attention import SDPBackend, sdpa_kernel

    backends = [SDPBackend.MATH]
    if device.type == "cuda":
        backends = [SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION, SDPBackend.MATH]
    with torch.no_grad(), sdpa_kernel(backends), FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def _time(fn: Callable[[], Any], device: torch.device) -> float:
    _sync(device)
    start = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - start


def _dense_matmul_gflops(dtype: torch.dtype, device: torch.device, *, size: int, seconds: float) -> float:
    """``benchmarks/sampling.py``'s same-dtype matmul probe (the practical peak)."""
    path = Path(__file__).resolve().with_name("sampling.py")
    spec = importlib.util.spec_from_file_location("z3d_gpu_check_sampling", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module.dense_matmul_gflops(dtype, device, size=size, seconds=seconds)


def is_oom(err: BaseException) -> bool:
    """Whether ``err`` is an out-of-memory error of the device."""
    text = str(err).lower()
    return isinstance(err, torch.OutOfMemoryError) or "out of memory" in text or "alloc_failed" in text


def run_halving(run: Callable[[int], dict], batch_size: int, *, can_retry: Callable[[], bool]) -> dict:
    """``run(batch)`` at ``batch_size``, halving the batch after each out-of-memory error.

    Returns:
        ``run``'s result plus ``batch_size`` and ``attempts`` (one entry per try).

    Raises:
        the last error when even batch 1 fails, when the error is not an OOM, or when
        ``can_retry()`` says there is no time for another try.
    """
    attempts: list[dict] = []
    while True:
        error: BaseException | None = None
        try:
            result = run(batch_size)
        except Exception as err:  # noqa: BLE001 -- re-raised unless it is an OOM we can retry
            if not is_oom(err) or batch_size == 1 or not can_retry():
                raise
            error = err
        if error is None:
            attempts.append({"batch_size": batch_size, "error": None})
            return {**result, "batch_size": batch_size, "attempts": attempts}
        attempts.append({"batch_size": batch_size, "error": f"{type(error).__name__}: {str(error)[:200]}"})
        del error  # drop the traceback's frames (and the tensors they hold) before retrying
        gc.collect()
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
        batch_size //= 2


# -- the check -------------------------------------------------------------------------------------
@dataclass
class Check:
    """State shared by the sections (what ``build`` made, what later sections measured)."""

    sizes: Sizes
    device: torch.device
    budget_s: float
    batch_overrides: dict[int, int | None]
    start: float = field(default_factory=time.perf_counter)
    backbone: VGGT | None = None
    model: Z3DModel | None = None  # the bf16 inference model
    train_flops: dict[int, dict[str, int]] = field(default_factory=dict)
    matmul_gflops: float | None = None
    peak_tflops: float | None = None

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def preset(self, stage: int) -> Z3DTrainConfig:
        backbone = self.backbone
        return Z3D_PRESETS[self.sizes.preset][stage](
            token_dim=backbone.token_dim, num_taps=len(backbone.tap_layers)
        )

    def images(self, num_views: int, *, batch: int = 1, seed: int = 0) -> torch.Tensor:
        gen = torch.Generator().manual_seed(seed)
        r = self.sizes.resolution
        return torch.rand(batch, num_views, 3, r, r, generator=gen).to(self.device)


def _params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _count_check(count: int, meta: int, nominal: float | None, *, rel: float) -> dict:
    return {
        "params": count, "meta_params": meta, "readme_params": nominal,
        "matches_meta": count == meta,
        "matches_readme": None if nominal is None else abs(count - nominal) <= rel * nominal,
    }  # fmt: skip


def section_build(check: Check) -> dict:
    device, sizes = check.device, check.sizes
    torch.manual_seed(0)
    _reset_peak(device)
    before = _memory_gb(device)
    with torch.device(device):
        backbone = VGGT(sizes.backbone()).eval().requires_grad_(False)
    to_bf16(backbone.aggregator)  # the heads stay fp32: they decode in fp32, as the pipeline does
    check.backbone = backbone
    config = check.preset(1)
    with torch.device(device):
        model = Z3DModel(config.model, backbone)
    to_bf16(model.denoiser)
    check.model = model.eval()
    with torch.device("meta"):
        meta_backbone, meta_denoiser = _params(VGGT(sizes.backbone())), _params(DiT(config.model.dit))
    allocated_gb = None if before is None else _memory_gb(device) - before
    weights_gb = sum(p.numel() * p.element_size() for p in model.parameters()) / GB  # backbone included
    for stage in (1, 2):
        check.train_flops[stage] = _train_flops_per_sample(check, check.preset(stage))
    return {
        "device": str(device), "preset": sizes.preset, "resolution": sizes.resolution,
        "backbone": _count_check(_params(backbone), meta_backbone, README["backbone_params"] if sizes.nominal else None, rel=0.0),
        "denoiser": _count_check(_params(model.denoiser), meta_denoiser, README["denoiser_params"] if sizes.nominal else None, rel=0.02),
        "dit": {"width": config.model.dit.width, "depth": config.model.dit.depth, "num_heads": config.model.dit.num_heads},
        "weights_gb": weights_gb, "allocated_gb": allocated_gb,
        "readme_sampling_weights_gb": README["sampling_weights_gb"] if sizes.nominal else None,
        "peak_gb": _peak_gb(device),
        "train_flops_per_sample": {f"stage{s}": f for s, f in check.train_flops.items()},
    }  # fmt: skip


def _train_flops_per_sample(check: Check, config: Z3DTrainConfig) -> dict[str, int]:
    """Forward FLOPs of one training sample: the frozen backbone's, and the denoiser's."""
    device, backbone, denoiser = check.device, check.backbone, check.model.denoiser
    num_src, num_tgt = config.data.num_sources, config.data.num_targets
    src, tgt = check.images(num_src), check.images(num_tgt, seed=1)
    from z3d.train.features import encode_features

    with _autocast(device):
        backbone_flops = count_flops(lambda: encode_features(backbone, src, tgt), device)
        taps, tokens, grid = encode_features(backbone, src, tgt)
        t, pose12 = torch.full((1,), 0.5, device=device), torch.zeros(1, num_tgt, 12, device=device)
        denoiser_flops = count_flops(
            lambda: denoiser(tokens, t, pose12, grid=grid, sources=list(taps)), device
        )
    return {"backbone_forward": backbone_flops, "denoiser_forward": denoiser_flops}


def section_encode_decode(check: Check) -> dict:
    device, backbone = check.device, check.backbone
    images = check.images(2)  # [1, 2, 3, R, R]
    out: dict[str, Any] = {}

    def encode():
        with torch.no_grad(), _autocast(device):
            out["tokens"] = backbone.encode(images)

    def decode():
        with torch.no_grad():
            tokens = out["tokens"]
            out["depth"] = backbone.decode_depth([t.float() for t in tokens.patch_taps()], grid=tokens.grid)

    encode(), decode()  # warm-up: kernels, allocator
    _reset_peak(device)
    encode_s = min(_time(encode, device) for _ in range(3))
    decode_s = min(_time(decode, device) for _ in range(3))
    depth = out["depth"].depth
    return {
        "images": list(images.shape), "depth": list(depth.shape), "depth_is_finite": bool(torch.isfinite(depth).all()),
        "encode_s": encode_s, "decode_s": decode_s, "total_s": encode_s + decode_s, "peak_gb": _peak_gb(device),
        "encode_flops": count_flops(encode, device),
    }  # fmt: skip


def section_sampling(check: Check) -> dict:
    sizes = check.sizes
    check.matmul_gflops = _dense_matmul_gflops(
        torch.bfloat16, check.device, size=sizes.matmul_size, seconds=sizes.matmul_seconds
    )
    rows = _sampling_rows(check, 1, 1) + _sampling_rows(check, 2, 4)
    return {"matmul_gflops": check.matmul_gflops, "matmul_size": sizes.matmul_size, "rows": rows}


def _sampling_rows(check: Check, num_src: int, num_tgt: int) -> list[dict]:
    """``num_src -> num_tgt`` sampling, many and few steps, with and without the K/V cache."""
    device, model, sizes = check.device, check.model, check.sizes
    if model is None:
        raise RuntimeError("the inference model was freed for training: run sampling before training")
    with torch.no_grad(), _autocast(device):
        tokens = check.backbone.encode(check.images(num_src))
    sources, grid = [t.float() for t in tokens.patch_taps()], tokens.grid  # L x [1, S_src, P, C]
    pose12 = 0.1 * torch.randn(1, num_tgt, 12, generator=torch.Generator().manual_seed(0)).to(device)
    flops = _sampling_flops(model.denoiser, sources, pose12, grid, device)

    def sample(num_steps: int, use_cache: bool) -> torch.Tensor:
        gen = torch.Generator(device=device).manual_seed(0)
        with torch.no_grad(), _autocast(device):
            return sample_tokens(
                model.denoiser, sources=sources, pose12=pose12, grid=grid, config=model.config.flow,
                generator=gen, num_steps=num_steps, use_cache=use_cache,
            )  # fmt: skip

    sample(1, True), sample(1, False)  # warm-up: diffusers, kernels, the allocator
    rows = []
    for num_steps in (sizes.many_steps, sizes.few_steps):
        for use_cache in (True, False):
            _reset_peak(device)
            runs = [
                _time(lambda s=num_steps, c=use_cache: sample(s, c), device) for _ in range(sizes.repeats)
            ]
            seconds = min(runs)
            per_step = flops["step_cached"] if use_cache else flops["step_uncached"]
            executed = num_steps * per_step + (flops["context"] if use_cache else 0)
            gflops = executed / seconds / 1e9
            rows.append({
                "setting": f"{num_src}to{num_tgt}", "steps": num_steps, "cache": use_cache,
                "total_s": seconds, "s_per_target_view": seconds / num_tgt,
                "gflop": executed / 1e9, "gflops": gflops,
                "fraction_of_matmul": gflops / check.matmul_gflops, "peak_gb": _peak_gb(device),
            })  # fmt: skip
    return rows


def _sampling_flops(denoiser: DiT, sources, pose12, grid, device) -> dict[str, int]:
    batch, num_tgt = pose12.shape[:2]
    x = torch.randn(batch, num_tgt, grid[0] * grid[1], denoiser.config.in_dim, device=device)
    t = torch.full((batch,), 0.5, device=device)
    with _autocast(device):
        context = denoiser.precompute_context(sources, source_grid=grid)
        return {
            "context": count_flops(lambda: denoiser.precompute_context(sources, source_grid=grid), device),
            "step_cached": count_flops(lambda: denoiser(x, t, pose12, grid=grid, context=context), device),
            "step_uncached": count_flops(lambda: denoiser(x, t, pose12, grid=grid, sources=sources), device),
        }


def section_numerics(check: Check) -> dict:
    """One DiT forward in fp32 (TF32 off) against bf16 autocast, with fp32 and with bf16 weights."""
    device, config = check.device, check.preset(1).model.dit
    torch.manual_seed(1)
    with torch.device(device):
        model = DiT(config).eval()
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():  # adaLN-Zero and the final layer start at 0: the output would be 0
            if not p.detach().abs().max() > 0:
                p.copy_(0.02 * torch.randn(p.shape, generator=gen))
    grid = (check.sizes.resolution // check.backbone.patch_size,) * 2
    P = grid[0] * grid[1]
    x = torch.randn(1, 1, P, config.in_dim, generator=gen).to(device)
    sources = [
        torch.randn(1, 1, P, config.source_dim, generator=gen).to(device) for _ in range(config.num_taps)
    ]
    t, pose12 = torch.full((1,), 0.5, device=device), 0.1 * torch.randn(1, 1, 12, generator=gen).to(device)

    def forward(m: DiT) -> torch.Tensor:
        with torch.no_grad():
            return m(x, t, pose12, grid=grid, sources=sources).float()

    tf32 = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        ref = forward(model)
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = tf32
    with _autocast(device):
        autocast_out = forward(model)
        to_bf16(model)
        bf16_out = forward(model)
    result = {"tokens": P, "ref_abs_max": float(ref.abs().max())}
    for name, out in (("bf16_autocast", autocast_out), ("bf16_weights", bf16_out)):
        err = (out - ref).abs()
        result[name] = {
            "max_abs_err": float(err.max()),
            "max_rel_err": float(err.max() / ref.abs().max()),  # relative to the largest output
            "rel_l2": float((out - ref).norm() / ref.norm()),
            "is_finite": bool(torch.isfinite(out).all()),
        }
    # bf16 operands land between 1e-3 and 1e-2 on one matmul; 12 blocks may compound that.
    result["tolerance_rel_l2"] = 5e-2
    result["within_tolerance"] = all(
        result[k]["is_finite"] and result[k]["rel_l2"] < 5e-2 for k in ("bf16_autocast", "bf16_weights")
    )
    return result


def section_train(check: Check, stage: int) -> dict:
    device, sizes = check.device, check.sizes
    if check.model is not None:  # the inference model: not part of training's memory
        check.model = None
        _free(device)
    preset = check.preset(stage)
    preset_batch = check.batch_overrides.get(stage) or preset.train.batch_size

    def run(batch_size: int) -> dict:
        return _train_once(check, preset, stage, batch_size)

    def can_retry() -> bool:
        return check.elapsed() + sizes.min_section_s.get(f"train_stage{stage}", 0.0) < check.budget_s

    result = run_halving(run, preset_batch, can_retry=can_retry)
    batch = result["batch_size"]
    s_step = result["s_per_step"]
    flops = check.train_flops.get(stage)
    readme_states = None
    if sizes.nominal:
        readme_states = (
            README["train_bytes_per_denoiser_param"] * result["denoiser_params"]
            + README["backbone_bytes_per_param"] * _params(check.backbone)
        ) / GB
    if flops is not None and s_step:
        model_flops = batch * (flops["backbone_forward"] + 3 * flops["denoiser_forward"])
        hardware_flops = batch * (flops["backbone_forward"] + 4 * flops["denoiser_forward"])  # + recompute
        result["model_tflops_per_s"] = model_flops / s_step / 1e12
        result["hardware_tflops_per_s"] = hardware_flops / s_step / 1e12
    if check.matmul_gflops and result.get("model_tflops_per_s"):
        result["model_fraction_of_matmul"] = result["model_tflops_per_s"] * 1e3 / check.matmul_gflops
    peak = check.peak_tflops
    result["mfu"] = result.get("model_tflops_per_s", 0) / peak if peak and s_step else None
    result["hfu"] = result.get("hardware_tflops_per_s", 0) / peak if peak and s_step else None
    effective = preset.effective_batch or preset_batch
    for gpus in (1, 8):
        accum = effective / (batch * gpus)
        result[f"projected_s_per_preset_step_{gpus}gpu"] = accum * s_step if s_step else None
    result.update({
        "stage": stage, "preset_batch_size": preset_batch, "preset_effective_batch": preset.effective_batch,
        "preset_steps": preset.train.steps,
        "projected_hours_8gpu": (preset.train.steps * result["projected_s_per_preset_step_8gpu"] / 3600) if s_step else None,
        "preset_activation_checkpointing": preset.model.dit.activation_checkpointing,
        "readme_states_gb": readme_states,
        "readme_device_gb": README["device_gb"] if sizes.nominal else None,
        "activations_gb": None if readme_states is None or result["peak_gb"] is None else result["peak_gb"] - readme_states,
        "fits_readme_device": None if result["peak_gb"] is None or not sizes.nominal else result["peak_gb"] < README["device_gb"],
    })  # fmt: skip
    return result


def check_train_config(preset: Z3DTrainConfig, sizes: Sizes, batch_size: int) -> Z3DTrainConfig:
    """The preset as the check trains it: ``sizes.steps`` steps of one micro-batch each, bf16,
    activation checkpointing, no validation / checkpoints / workers, calibrated on one batch."""
    train_cfg = replace(
        preset.train, steps=sizes.steps, batch_size=batch_size, grad_accum=1, mixed_precision="bf16",
        log_every=1, val_every=0, ckpt_every=0, num_workers=0,
    )  # fmt: skip
    dit = replace(preset.model.dit, activation_checkpointing=True)
    return replace(
        preset, model=replace(preset.model, dit=dit), train=train_cfg, effective_batch=None,
        calibration_samples=batch_size, data=replace(preset.data, resolution=(sizes.resolution,) * 2),
    )  # fmt: skip


def _train_once(check: Check, preset: Z3DTrainConfig, stage: int, batch_size: int) -> dict:
    device, sizes = check.device, check.sizes
    config = check_train_config(preset, sizes, batch_size)
    train_cfg, dit = config.train, config.model.dit
    dataset = SyntheticSamples(
        num_sources=config.data.num_sources, num_targets=config.data.num_targets, resolution=sizes.resolution
    )
    task = CheckTask(config, backbone=check.backbone, device=device, dataset=dataset)
    _free(device)
    _reset_peak(device)
    baseline = _memory_gb(device)
    marks: list[tuple[float, float]] = []
    peak: list[float | None] = [None, None]

    def on_step(step: int, loss: float) -> None:
        _sync(device)
        marks.append((time.perf_counter(), loss))
        peak[:] = (
            _peak_gb(device),
            _peak_reserved_gb(device),
        )  # before the loop's final export copies the model

    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="z3d_gpu_check_") as out_dir:
        train(task, train_cfg, out_dir=out_dir, cpu=device.type == "cpu", on_step=on_step)
    total = time.perf_counter() - start
    times = [t for t, _ in marks]
    durations = [b - a for a, b in zip(times, times[1:])][max(0, sizes.warmup_steps - 1) :]
    s_step = statistics.median(durations) if durations else None
    losses = [v for _, v in marks]
    with torch.device("meta"):
        denoiser_params = _params(DiT(dit))
    del task, dataset
    _free(device)
    return {
        "steps": len(marks), "timed_steps": len(durations), "s_per_step": s_step,
        "s_per_step_all": durations, "samples_per_s": batch_size / s_step if s_step else None,
        "first_step_s": times[0] - start if times else None, "wall_s": total,
        "losses": losses, "losses_finite": all(math.isfinite(v) for v in losses),
        "peak_gb": peak[0], "peak_reserved_gb": peak[1], "baseline_gb": baseline, "denoiser_params": denoiser_params,
    }  # fmt: skip


SECTIONS: dict[str, Callable[[Check], dict]] = {
    "build": section_build,
    "encode_decode": section_encode_decode,
    "sampling": section_sampling,
    "numerics": section_numerics,
    "train_stage1": lambda check: section_train(check, 1),
    "train_stage2": lambda check: section_train(check, 2),
}
NEEDS_BUILD = {"encode_decode", "sampling", "numerics", "train_stage1", "train_stage2"}


# -- report -----------------------------------------------------------------------------------------
def environment(device: torch.device) -> dict:
    def version(name: str) -> str | None:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return None

    env = {
        "python": platform.python_version(), "torch": torch.__version__, "cuda": torch.version.cuda,
        "accelerate": version("accelerate"), "diffusers": version("diffusers"), "device_type": device.type,
    }  # fmt: skip
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        env.update(
            device_name=props.name,
            device_memory_gb=props.total_memory / GB,
            capability=f"{props.major}.{props.minor}",
        )
    else:
        env.update(
            device_name=f"CPU ({platform.processor() or platform.machine()}) x{torch.get_num_threads()}"
        )
    return env


def run_check(sizes: Sizes, device: torch.device, *, budget_s: float, sections: list[str],
              batch_overrides: dict[int, int | None] | None = None, out: Path | None = None) -> dict:  # fmt: skip
    """Run ``sections`` in order, each guarded; write the report after each to ``out``."""
    setup_runtime(RuntimeConfig(seed=0))
    check = Check(sizes=sizes, device=device, budget_s=budget_s, batch_overrides=batch_overrides or {})
    env = environment(device)
    check.peak_tflops = peak_bf16_tflops(env["device_name"]) if device.type == "cuda" else None
    report = {
        "schema": SCHEMA, "mode": sizes.name,
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "budget_s": budget_s,
        "environment": env, "peak_bf16_tflops": check.peak_tflops, "readme": README if sizes.nominal else None,
        "synthetic_data": "in-memory random images, depth in [1, 5] and poses (SyntheticSamples)",
        "sections": {name: {"status": "pending"} for name in sections},
    }  # fmt: skip
    interrupted = False
    for name in sections:
        entry = report["sections"][name]
        left = budget_s - check.elapsed()
        if interrupted:
            entry.update(status="skipped", note="interrupted")
        elif left <= 0 or left < sizes.min_section_s.get(name, 0.0):
            entry.update(
                status="skipped",
                note=f"time budget of {budget_s:.0f} s spent (elapsed {check.elapsed():.0f} s)",
            )
        elif name in NEEDS_BUILD and check.backbone is None:
            entry.update(status="skipped", note="needs the build section")
        else:
            start = time.perf_counter()
            try:
                entry.update(status="ok", result=SECTIONS[name](check))
            except KeyboardInterrupt:
                interrupted = True
                entry.update(status="error", error="interrupted (time limit)")
            except Exception as err:  # noqa: BLE001 -- recorded; the next section runs
                entry.update(status="error", error=f"{type(err).__name__}: {err}"[:2000],
                             traceback=traceback.format_exc()[-3000:])  # fmt: skip
            entry["seconds"] = time.perf_counter() - start
            _free(device)
        print(f"[gpu_check] {name}: {entry['status']} ({entry.get('seconds', 0):.1f} s, elapsed {check.elapsed():.0f} s)",
              flush=True)  # fmt: skip
        report["wall_s"] = check.elapsed()
        if out is not None:
            _write_json(report, out)
    return report


def _write_json(report: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=2, default=str))
    tmp.replace(path)


def _fmt(value: Any, spec: str = ".3g") -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "NO"
    return format(value, spec)


def format_table(report: dict) -> str:
    """The short table printed last."""
    env, sections = report["environment"], report["sections"]
    lines = [f"z3d gpu check ({report['mode']}) on {env['device_name']}, torch {env['torch']}, "
             f"{report.get('wall_s', 0):.0f} s of a {report['budget_s']:.0f} s budget"]  # fmt: skip
    lines.append(f"{'section':<14} {'status':<8} {'s':>6}  summary")
    for name, entry in sections.items():
        result = entry.get("result") or {}
        summary = entry.get("error") or entry.get("note") or _summary(name, result)
        lines.append(
            f"{name:<14} {entry['status']:<8} {_fmt(entry.get('seconds'), '.1f'):>6}  {summary[:150]}"
        )
    train_rows = [(n, e["result"]) for n, e in sections.items() if n.startswith("train") and e.get("result")]
    if train_rows:
        lines.append("")
        lines.append(f"{'training':<13} {'batch':>5} {'s/step':>7} {'samp/s':>7} {'peak GB':>8} {'README GB':>10} "
                     f"{'TFLOP/s':>8} {'MFU':>6} {'8-GPU h':>8}")  # fmt: skip
        for name, r in train_rows:
            readme = "-" if r["readme_states_gb"] is None else f"{r['readme_states_gb']:.1f}+act"
            mfu = "-" if r["mfu"] is None else f"{100 * r['mfu']:.0f}%"
            lines.append(
                f"{name:<13} {r['batch_size']:>5} {_fmt(r['s_per_step']):>7} {_fmt(r['samples_per_s']):>7} "
                f"{_fmt(r['peak_gb'], '.1f'):>8} {readme:>10} {_fmt(r.get('model_tflops_per_s')):>8} {mfu:>6} "
                f"{_fmt(r['projected_hours_8gpu'], '.0f'):>8}"
            )
    sampling = sections.get("sampling", {}).get("result")
    if sampling:
        lines.append("")
        lines.append(f"{'sampling':<9} {'steps':>5} {'cache':>5} {'s/view':>8} {'GFLOP/s':>9} {'%matmul':>7}"
                     f"   (bf16 matmul {sampling['matmul_gflops']:.4g} GFLOP/s)")  # fmt: skip
        for r in sampling["rows"]:
            lines.append(f"{r['setting']:<9} {r['steps']:>5} {'on' if r['cache'] else 'off':>5} "
                         f"{r['s_per_target_view']:>8.3g} {r['gflops']:>9.3g} {100 * r['fraction_of_matmul']:>6.0f}%")  # fmt: skip
    return "\n".join(lines)


def _summary(name: str, r: dict) -> str:
    if not r:
        return ""
    if name == "build":
        b, d = r["backbone"], r["denoiser"]
        return (f"backbone {b['params'] / 1e6:.1f}M (meta {_fmt(b['matches_meta'])}, README {_fmt(b['matches_readme'])}), "
                f"DiT {d['params'] / 1e6:.1f}M (meta {_fmt(d['matches_meta'])}, README {_fmt(d['matches_readme'])}), "
                f"weights {_fmt(r['weights_gb'], '.2f')} GB")  # fmt: skip
    if name == "encode_decode":
        return (f"2 views {r['images'][-1]}²: encode {r['encode_s']:.3g} s, decode {r['decode_s']:.3g} s, "
                f"peak {_fmt(r['peak_gb'], '.2f')} GB, finite {_fmt(r['depth_is_finite'])}")  # fmt: skip
    if name == "sampling":
        return f"{len(r['rows'])} runs (table below)"
    if name == "numerics":
        a, w = r["bf16_autocast"], r["bf16_weights"]
        return (f"rel L2 autocast {a['rel_l2']:.2e}, bf16 weights {w['rel_l2']:.2e}; max rel {w['max_rel_err']:.2e}; "
                f"within {r['tolerance_rel_l2']:g}: {_fmt(r['within_tolerance'])}")  # fmt: skip
    if name.startswith("train"):
        tried = ",".join(str(a["batch_size"]) for a in r["attempts"])
        return f"batch {r['batch_size']} (tried {tried}), loss finite {_fmt(r['losses_finite'])}"
    return ""


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dry-run", action="store_true", help="tiny sizes on the CPU (what the test runs)")
    parser.add_argument("--device", default=None, help="default: cuda when available (cpu with --dry-run)")
    parser.add_argument(
        "--budget-s", type=float, default=450.0, help="skip the remaining sections after this"
    )
    parser.add_argument("--sections", default=",".join(SECTIONS), help=f"comma list of {', '.join(SECTIONS)}")
    parser.add_argument("--steps", type=int, default=None, help="training steps per stage (full: 6)")
    parser.add_argument("--warmup-steps", type=int, default=None, help="untimed first steps (full: 2)")
    parser.add_argument("--few-steps", type=int, default=None, help="the few-step sampling setting (4)")
    parser.add_argument(
        "--stage1-batch", type=int, default=None, help="per-device batch (default: the preset's)"
    )
    parser.add_argument(
        "--stage2-batch", type=int, default=None, help="per-device batch (default: the preset's)"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="write the JSON report here (after each section)"
    )
    parser.add_argument("--no-json", action="store_true", help="print only the table")
    args = parser.parse_args(argv)
    sizes = DRY_RUN if args.dry_run else FULL
    overrides = {"steps": args.steps, "warmup_steps": args.warmup_steps, "few_steps": args.few_steps}
    sizes = dataclasses.replace(sizes, **{k: v for k, v in overrides.items() if v is not None})
    if sizes.warmup_steps >= sizes.steps:
        raise SystemExit(f"--warmup-steps {sizes.warmup_steps} must be below --steps {sizes.steps}")
    device = torch.device(args.device or ("cpu" if args.dry_run or not torch.cuda.is_available() else "cuda"))
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available")
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        raise SystemExit(f"--sections: unknown {unknown}; choose from {list(SECTIONS)}")
    report = run_check(
        sizes, device, budget_s=args.budget_s, sections=sections, out=args.out,
        batch_overrides={1: args.stage1_batch, 2: args.stage2_batch},
    )  # fmt: skip
    if not args.no_json:
        print(json.dumps(report, indent=2, default=str))
    print(format_table(report))
    return report


if __name__ == "__main__":
    main()
