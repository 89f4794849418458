"""The one training loop (HF accelerate): same script on a CPU, a GPU, or many nodes.

A model family plugs in through :class:`TrainTask`; the loop owns the optimiser, LR
schedule, EMA, gradient accumulation, mixed precision, logging, validation, atomic
checkpoints and exact resumption (see ``sampler.py`` for why the data order and the noise
do not depend on the number of processes).

A run directory belongs to one run: :func:`claim_run_dir` refuses a non-empty one unless the
call resumes it (``--resume``) or starts over (``--overwrite``, which removes the run's own
files, ``RUN_OUTPUTS``, and nothing else).

Checkpoints hold no pickle that could run code: accelerate writes the model (safetensors),
the optimiser and the RNG states (read back with ``weights_only=True``); the loop itself
writes the EMA (``ema.safetensors``) and the LR schedule (``scheduler.json``) instead of
registering them with accelerate, whose custom-object loader unpickles them in full
(code included). A ``custom_checkpoint_*.pkl`` in a checkpoint is never unpickled
with code execution: an older checkpoint's are read with ``weights_only=True`` (plain
tensors and numbers only), anything else in them is refused.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from z3d.train.ema import EMA
from z3d.train.optim import OptimConfig, build_optimizer
from z3d.train.sampler import PositionedDataset, StreamSampler
from z3d.utils.runtime import bf16_supported


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Loop settings. Effective batch = ``batch_size`` x processes x ``grad_accum``."""

    steps: int = 1000
    batch_size: int = 8
    grad_accum: int = 1
    optim: OptimConfig = field(default_factory=OptimConfig)
    ema_decay: float = 0.9995
    ema_warmup: bool = True
    mixed_precision: Literal["auto", "no", "bf16"] = "auto"
    log_every: int = 10
    val_every: int = 200
    val_batches: int = 4
    ckpt_every: int = 500
    keep_checkpoints: int = 2
    num_workers: int = 0
    seed: int = 0


class TrainTask(Protocol):
    """What a model family provides to the loop."""

    def build_model(self) -> nn.Module: ...

    def train_dataset(self) -> Dataset: ...

    def val_dataset(self) -> Dataset | None: ...

    def collate(self, items: list[tuple[Any, int]]) -> Any:
        """Batch ``(item, stream_position)`` pairs; keep the positions: they seed the noise."""
        ...

    def loss(
        self, model: nn.Module, batch: Any, *, seed: int
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]: ...

    def export(self, model: nn.Module, directory: Path) -> None: ...


@dataclass
class TrainResult:
    """Where the run wrote its outputs, and the logged training losses ``(step, loss)``."""

    out_dir: Path
    model_dir: Path
    history: list[tuple[int, float]]


def unwrap_model(model: nn.Module) -> nn.Module:
    """The model inside a ``DistributedDataParallel`` wrapper (which keeps it in ``.module``), else itself."""
    return getattr(model, "module", model)


def _reset_accelerate_state() -> None:
    """Forget accelerate's process-wide singleton state between runs of one process.

    accelerate keeps one ``AcceleratorState`` per process and refuses a second Accelerator
    with another precision; a library that trains several models in one process (tests,
    notebooks, the bf16-vs-fp32 benchmark) must reset it. Never under a distributed launch,
    where the state holds the process group.
    """
    from accelerate.state import AcceleratorState, GradientState

    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        return
    AcceleratorState._reset_state(reset_partial_state=True)
    GradientState._reset_state()


def build_accelerator(config: TrainConfig, *, cpu: bool | None = None):
    """The single place that creates the ``Accelerator``."""
    from accelerate import Accelerator

    _reset_accelerate_state()
    device = "cpu" if cpu or not torch.cuda.is_available() else "cuda"
    precision = config.mixed_precision
    if precision == "auto":
        precision = "bf16" if bf16_supported(device) else "no"
    return Accelerator(
        gradient_accumulation_steps=config.grad_accum, mixed_precision=precision, cpu=device == "cpu"
    )


def _loader(
    task: TrainTask, dataset: Dataset, config: TrainConfig, acc, *, start: int, count: int, seed: int
):
    sampler = StreamSampler(
        len(dataset),  # type: ignore[arg-type]
        seed=seed,
        batch_size=config.batch_size,
        num_processes=acc.num_processes,
        process_index=acc.process_index,
        start_micro_step=start,
        num_micro_steps=count,
    )
    return DataLoader(
        PositionedDataset(dataset),
        batch_size=config.batch_size,
        sampler=sampler,
        collate_fn=task.collate,
        num_workers=config.num_workers,
        persistent_workers=False,
    )


RUN_OUTPUTS = ("checkpoints", "history.jsonl", "logs", "model", "run_config.json")
EMA_NAME = "ema.safetensors"
SCHEDULER_NAME = "scheduler.json"
_LEGACY_CUSTOM = ("custom_checkpoint_0.pkl", "custom_checkpoint_1.pkl")  # (scheduler, EMA)


def claim_run_dir(out_dir: str | Path, *, resume: bool, overwrite: bool) -> None:
    """Refuse a non-empty run directory unless ``resume``; ``overwrite`` clears the run's own files.

    Raises:
        ValueError: naming the directory and what it holds.
    """
    from z3d.utils.io import is_nonempty, remove_outputs

    out_dir = Path(out_dir)
    if int(os.environ.get("RANK", "0")) != 0:
        return  # under a distributed launch rank 0 decides (the others would see its new files)
    if resume and overwrite:
        raise ValueError("--resume, --overwrite: give one (continue the run, or start it over)")
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out: {out_dir} exists and is not a directory")
    if resume or not is_nonempty(out_dir):
        return
    if not overwrite:
        held = sorted(p.name for p in out_dir.iterdir())
        shown = ", ".join(held[:5]) + (", ..." if len(held) > 5 else "")
        raise ValueError(
            f"--out: {out_dir} is not empty (holds {shown}); pass --resume to continue its run, "
            "--overwrite to start over, or another --out"
        )
    remove_outputs(out_dir, RUN_OUTPUTS)


def list_checkpoints(out_dir: str | Path) -> list[Path]:
    """A run's complete checkpoints, oldest first.

    ``step_<8 digits>`` only: a ``step_N.tmp`` left by a crash mid-save is never listed.
    """
    return sorted((Path(out_dir) / "checkpoints").glob("step_????????"))


def _latest_checkpoint(out_dir: Path) -> Path | None:
    ckpts = list_checkpoints(out_dir)
    return ckpts[-1] if ckpts else None


def _save_extra_state(directory: Path, scheduler, ema: EMA) -> None:
    """The EMA as safetensors (decay and update count in its metadata), the schedule as JSON."""
    from safetensors.torch import save_file

    from z3d.utils.io import file_mode

    meta = {"decay": repr(float(ema.decay)), "num_updates": str(int(ema.num_updates))}
    save_file(
        {k: v.detach().cpu().contiguous() for k, v in ema.shadow.items()},
        str(directory / EMA_NAME),
        metadata=meta,
    )
    (directory / EMA_NAME).chmod(file_mode())
    (directory / SCHEDULER_NAME).write_text(json.dumps(scheduler.state_dict()) + "\n")


def _load_extra_state(directory: Path, scheduler, ema: EMA) -> None:
    """Restore the EMA and the schedule without unpickling anything that could run code."""
    from safetensors import safe_open

    ema_path, sched_path = directory / EMA_NAME, directory / SCHEDULER_NAME
    if ema_path.is_file() and sched_path.is_file():
        with safe_open(str(ema_path), framework="pt") as f:
            meta = f.metadata() or {}
            shadow = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is not a mapping)
        try:
            state = {"decay": float(meta["decay"]), "num_updates": int(meta["num_updates"]), "shadow": shadow}
            ema.load_state_dict(state)
            scheduler.load_state_dict(json.loads(sched_path.read_text()))
        except (KeyError, ValueError, TypeError, json.JSONDecodeError) as err:
            raise ValueError(f"{directory}: {EMA_NAME} / {SCHEDULER_NAME}: malformed ({err})") from None
        return
    legacy = [directory / name for name in _LEGACY_CUSTOM]
    if not all(p.is_file() for p in legacy):
        raise FileNotFoundError(
            f"{directory}: missing {EMA_NAME} / {SCHEDULER_NAME} (not a complete checkpoint)"
        )
    import pickle

    states = []
    for path in legacy:  # an older checkpoint: plain tensors and numbers only, never code
        try:
            states.append(torch.load(str(path), map_location="cpu", weights_only=True))
        except (pickle.UnpicklingError, RuntimeError, EOFError, OSError) as err:
            raise ValueError(
                f"{path}: refused (holds objects other than tensors and numbers; it is never unpickled "
                f"with code execution): {' '.join(str(err).split())[:200]}"
            ) from None
    scheduler.load_state_dict(states[0])
    ema.load_state_dict(states[1])


def _load_checkpoint(acc, checkpoint: Path, scheduler, ema: EMA) -> None:
    """``acc.load_state`` of the checkpoint's accelerate files (no custom pickles), then the EMA and schedule.

    accelerate insists that the ``custom_checkpoint_*.pkl`` files match its registered objects
    and would unpickle them with code execution, so it reads a view of the checkpoint without them.
    """
    import re
    import tempfile

    with tempfile.TemporaryDirectory(prefix=".z3d_ckpt_") as view:
        for entry in checkpoint.iterdir():
            if not re.fullmatch(r"custom_checkpoint_\d+\.pkl", entry.name):
                os.symlink(entry.resolve(), Path(view) / entry.name)
        acc.load_state(view)
    _load_extra_state(checkpoint, scheduler, ema)


def _save_checkpoint(acc, out_dir: Path, step: int, keep: int, scheduler, ema: EMA) -> None:
    final = out_dir / "checkpoints" / f"step_{step:08d}"
    tmp = final.with_name(final.name + ".tmp")
    if acc.is_main_process:
        shutil.rmtree(tmp, ignore_errors=True)
    acc.wait_for_everyone()
    acc.save_state(str(tmp))
    acc.wait_for_everyone()
    if acc.is_main_process:
        _save_extra_state(tmp, scheduler, ema)
        os.replace(tmp, final)  # a checkpoint directory exists only once complete
        for old in list_checkpoints(out_dir)[:-keep]:
            shutil.rmtree(old, ignore_errors=True)
    acc.wait_for_everyone()


def _mean_across(acc, value: torch.Tensor) -> float:
    return acc.gather(value.detach().float().reshape(1)).mean().item()


def _prepare(task: TrainTask, config: TrainConfig, acc):
    """The model, optimiser, schedule and EMA of a run (a checkpoint restores all four)."""
    model = task.build_model()
    optimizer, scheduler = build_optimizer(model, config.optim, total_steps=config.steps)
    model, optimizer = acc.prepare(model, optimizer)
    ema = EMA(acc.unwrap_model(model), decay=config.ema_decay, warmup=config.ema_warmup)
    # The scheduler and EMA are checkpointed by the loop (safetensors / JSON), not registered
    # with accelerate (see the module docstring).
    return model, optimizer, scheduler, ema


def _export_ema(task: TrainTask, acc, model: nn.Module, ema: EMA, directory: Path) -> None:
    """Export an fp32 copy of the model holding the EMA weights (the training model is untouched)."""
    final = copy.deepcopy(acc.unwrap_model(model)).float()
    ema.copy_to(final)
    task.export(final.eval(), directory)


def train(
    task: TrainTask,
    config: TrainConfig,
    *,
    out_dir: str | Path,
    resume: bool = False,
    cpu: bool | None = None,
    on_step: Callable[[int, float], None] | None = None,
) -> TrainResult:
    """Train ``task`` for ``config.steps`` optimiser steps; export the EMA weights to ``out_dir/model``."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    out_dir = Path(out_dir)
    is_rank0 = int(os.environ.get("RANK", "0")) == 0
    held = [n for n in ("history.jsonl", "model") if (out_dir / n).exists()]
    held += ["checkpoints"] if list_checkpoints(out_dir) else []
    if is_rank0 and not resume and held:
        raise ValueError(
            f"--out: {out_dir} holds another run's {', '.join(held)}; pass --resume to continue it "
            "or --overwrite to start over"
        )
    acc = build_accelerator(config, cpu=cpu)
    model, optimizer, scheduler, ema = _prepare(task, config, acc)
    step, history_path = 0, out_dir / "history.jsonl"
    if resume and (ckpt := _latest_checkpoint(out_dir)) is not None:
        _load_checkpoint(acc, ckpt, scheduler, ema)
        step = int(ckpt.name.split("_")[1])
    history = (
        [tuple(json.loads(line)) for line in history_path.read_text().splitlines()]
        if history_path.exists()
        else []
    )
    history = [(s, v) for s, v in history if s <= step]
    writer = None
    if acc.is_main_process:
        out_dir.mkdir(parents=True, exist_ok=True)
        history_path.write_text("".join(json.dumps([s, v]) + "\n" for s, v in history))
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out_dir / "logs"))
    train_set, val_set = task.train_dataset(), task.val_dataset()
    remaining = config.steps - step
    loader = _loader(
        task,
        train_set,
        config,
        acc,
        start=step * config.grad_accum,
        count=remaining * config.grad_accum,
        seed=config.seed,
    )
    effective = config.batch_size * acc.num_processes * config.grad_accum
    progress = Progress(
        TextColumn("[bold]train"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeRemainingColumn(),
        disable=not acc.is_main_process,
    )
    model.train()
    with progress:
        bar = progress.add_task("train", total=config.steps, completed=step, info="")
        t0, micro, running = time.perf_counter(), 0, []
        for batch in loader:
            with acc.accumulate(model):
                with acc.autocast():
                    loss, _details = task.loss(model, batch, seed=config.seed)
                acc.backward(loss)
                if acc.sync_gradients and config.optim.grad_clip > 0:
                    acc.clip_grad_norm_(model.parameters(), config.optim.grad_clip)
                optimizer.step()
                optimizer.zero_grad(set_to_none=True)
            running.append(_mean_across(acc, loss))
            micro += 1
            if not acc.sync_gradients:
                continue
            scheduler.step()
            ema.update(acc.unwrap_model(model))
            step += 1
            value = sum(running) / len(running)
            running = []
            if acc.is_main_process:
                history.append((step, value))
                with history_path.open("a") as f:
                    f.write(json.dumps([step, value]) + "\n")
                if step % config.log_every == 0 or step == config.steps:
                    rate = micro * config.batch_size * acc.num_processes / (time.perf_counter() - t0)
                    writer.add_scalar("train/loss", value, step)
                    writer.add_scalar("train/lr", scheduler.get_last_lr()[0], step)
                    progress.update(
                        bar, info=f"loss {value:.4f}  {rate:.1f} samples/s  (eff. batch {effective})"
                    )
            if on_step is not None:
                on_step(step, value)
            progress.update(bar, completed=step)
            if val_set is not None and config.val_every and step % config.val_every == 0:
                val = evaluate(task, model, val_set, config, acc)
                if writer is not None:
                    writer.add_scalar("val/loss", val, step)
            if config.ckpt_every and step % config.ckpt_every == 0 and step < config.steps:
                _save_checkpoint(acc, out_dir, step, config.keep_checkpoints, scheduler, ema)
    model_dir = out_dir / "model"
    if acc.is_main_process:
        _export_ema(task, acc, model, ema, model_dir)
        writer.close()
    acc.wait_for_everyone()
    # Tear the process group down here, not at interpreter exit: a gloo group left to the exit
    # handlers can abort a rank after its work is done ("terminate called without an active
    # exception"), failing a finished launch. A no-op in a single process.
    acc.end_training()
    return TrainResult(out_dir=out_dir, model_dir=model_dir, history=list(history))


def checkpoint_dir(out_dir: str | Path, step: int | None = None) -> Path:
    """A run's checkpoint directory: ``step_<step>``, or the latest when ``step`` is None.

    Raises:
        FileNotFoundError: no such checkpoint (naming the run and what it has).
    """
    out_dir = Path(out_dir)
    if step is None:
        latest = _latest_checkpoint(out_dir)
        if latest is None:
            raise FileNotFoundError(f"{out_dir / 'checkpoints'}: no checkpoint in this run")
        return latest
    path = out_dir / "checkpoints" / f"step_{step:08d}"
    if not path.is_dir():
        have = [int(p.name.split("_")[1]) for p in list_checkpoints(out_dir)]
        raise FileNotFoundError(f"{path}: no checkpoint at step {step} (the run has steps {have})")
    return path


def export_checkpoint(
    task: TrainTask,
    config: TrainConfig,
    checkpoint: str | Path,
    directory: str | Path,
    *,
    weights: Literal["ema", "raw"] = "ema",
) -> Path:
    """Export the EMA (or the raw, optimised) weights a checkpoint holds.

    The checkpoint is restored through the same accelerate state as ``--resume`` (model,
    optimiser, schedule, EMA), so the EMA export equals what the run would have written had
    it ended at that step, before any later update. Runs on the CPU.
    """
    if weights not in ("ema", "raw"):
        raise ValueError(f"weights: expected 'ema' or 'raw', got {weights!r}")
    acc = build_accelerator(config, cpu=True)
    model, _, scheduler, ema = _prepare(task, config, acc)
    _load_checkpoint(acc, Path(checkpoint), scheduler, ema)
    if weights == "ema":
        _export_ema(task, acc, model, ema, Path(directory))
    else:
        task.export(copy.deepcopy(acc.unwrap_model(model)).float().eval(), Path(directory))
    return Path(directory)


@torch.no_grad()
def evaluate(task: TrainTask, model: nn.Module, dataset: Dataset, config: TrainConfig, acc) -> float:
    """Mean loss over the first ``val_batches`` batches of a fixed validation stream."""
    model.eval()
    loader = _loader(task, dataset, config, acc, start=0, count=config.val_batches, seed=config.seed + 1)
    losses = []
    for batch in loader:
        with acc.autocast():
            loss, _ = task.loss(model, batch, seed=config.seed + 1)
        losses.append(_mean_across(acc, loss))
    model.train()
    return sum(losses) / max(1, len(losses))
