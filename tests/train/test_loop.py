"""The accelerate loop: learning, exact resume, accumulation and multi-process equivalence."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from regression_task import RegressionTask

from z3d.train.ema import EMA
from z3d.train.loop import TrainConfig, train
from z3d.train.optim import OptimConfig, lr_factor
from z3d.train.sampler import StreamSampler


def _cfg(**kw) -> TrainConfig:
    base = dict(
        steps=30,
        batch_size=4,
        mixed_precision="no",
        log_every=5,
        val_every=10,
        val_batches=2,
        ckpt_every=10,
        optim=OptimConfig(lr=3e-2),
    )
    base.update(kw)
    return TrainConfig(**base)


def test_loss_falls_and_exports(tmp_path):
    result = train(RegressionTask(), _cfg(), out_dir=tmp_path, cpu=True)
    losses = [v for _, v in result.history]
    assert len(losses) == 30
    assert sum(losses[-5:]) / 5 < 0.5 * sum(losses[:5]) / 5
    assert (result.model_dir / "model.safetensors").is_file()
    assert (tmp_path / "logs").is_dir() and any((tmp_path / "logs").iterdir())  # TensorBoard events
    assert not list((tmp_path / "checkpoints").glob("*.tmp"))


def test_resume_reproduces_uninterrupted_run(tmp_path):
    full = train(RegressionTask(), _cfg(), out_dir=tmp_path / "full", cpu=True).history

    class Killed(RuntimeError):
        pass

    def kill_at_23(step, _loss):
        if step == 23:
            raise Killed

    with pytest.raises(Killed):
        train(RegressionTask(), _cfg(), out_dir=tmp_path / "cut", cpu=True, on_step=kill_at_23)
    assert (tmp_path / "cut" / "checkpoints" / "step_00000020").is_dir()
    resumed = train(RegressionTask(), _cfg(), out_dir=tmp_path / "cut", resume=True, cpu=True).history
    assert [s for s, _ in resumed] == list(range(1, 31))
    torch.testing.assert_close(
        torch.tensor([v for _, v in resumed]), torch.tensor([v for _, v in full]), rtol=1e-5, atol=1e-6
    )


def test_accumulation_matches_large_batch(tmp_path):
    big = train(RegressionTask(), _cfg(steps=8, ckpt_every=0, val_every=0), out_dir=tmp_path / "a", cpu=True)
    acc = train(
        RegressionTask(),
        _cfg(steps=8, batch_size=2, grad_accum=2, ckpt_every=0, val_every=0),
        out_dir=tmp_path / "b",
        cpu=True,
    )
    torch.testing.assert_close(
        torch.tensor([v for _, v in acc.history]),
        torch.tensor([v for _, v in big.history]),
        rtol=1e-4,
        atol=1e-5,
    )


@pytest.mark.slow
def test_two_processes_match_one(tmp_path, free_port):
    if shutil.which("accelerate") is None:
        pytest.skip("accelerate CLI not installed")
    script = Path(__file__).with_name("regression_task.py")
    one = [sys.executable, str(script), "--out", str(tmp_path / "one"), "--batch-size", "4"]
    # accelerate 1.16 runs `--cpu --num_processes 2` as ONE process (its simple launcher); the
    # torchrun-based launcher behind --multi_gpu starts two, and our Accelerator(cpu=True) then
    # runs them as MULTI_CPU with gloo.
    two = [
        "accelerate",
        "launch",
        "--multi_gpu",
        "--num_processes",
        "2",
        "--num_machines",
        "1",
        "--mixed_precision",
        "no",
        "--dynamo_backend",
        "no",
        "--main_process_port",  # not the default 29500: an earlier launch may still hold it
        str(free_port()),
        str(script),
        "--out",
        str(tmp_path / "two"),
        "--batch-size",
        "2",
    ]
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}
    for name, cmd in (("one", one), ("two", two)):
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=script.parent, env=env)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        (tmp_path / f"{name}_stdout.txt").write_text(proc.stdout + proc.stderr)

    def read(d: str) -> list[float]:
        return [json.loads(line)[1] for line in (tmp_path / d / "history.jsonl").read_text().splitlines()]

    assert len(read("one")) == 6
    assert "eff. batch 4" in (tmp_path / "two_stdout.txt").read_text()  # really two processes
    torch.testing.assert_close(torch.tensor(read("two")), torch.tensor(read("one")), rtol=1e-4, atol=1e-5)


def test_lr_schedule_shape():
    cfg = OptimConfig()
    f = [lr_factor(s, 100, cfg) for s in range(100)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(v == 1.0 for v in f[10:30]) and f[99] == pytest.approx(1 / 70)
    assert all(a >= b for a, b in zip(f[30:], f[31:]))
    with pytest.raises(ValueError, match="warmup_frac"):
        OptimConfig(warmup_frac=0.5, constant_until_frac=0.3)


def test_stream_sampler_layout():
    one = list(StreamSampler(10, seed=3, batch_size=4, num_micro_steps=5))
    p0 = list(StreamSampler(10, seed=3, batch_size=2, num_processes=2, process_index=0, num_micro_steps=5))
    p1 = list(StreamSampler(10, seed=3, batch_size=2, num_processes=2, process_index=1, num_micro_steps=5))
    for m in range(5):
        assert sorted(one[4 * m : 4 * m + 4]) == sorted(p0[2 * m : 2 * m + 2] + p1[2 * m : 2 * m + 2])
    assert sorted(i for i, _ in one[:10]) == list(range(10))  # each epoch is a permutation
    resumed = list(StreamSampler(10, seed=3, batch_size=4, start_micro_step=2, num_micro_steps=3))
    assert resumed == one[8:]


def test_ema_tracks_and_restores():
    model = torch.nn.Linear(2, 2)
    ema = EMA(model, decay=0.5)
    with torch.no_grad():
        model.weight.add_(2.0)
    before = ema.shadow["weight"].clone()
    ema.update(model)
    torch.testing.assert_close(ema.shadow["weight"], before + 1.0)
    state = ema.state_dict()
    other = EMA(model, decay=0.9)
    other.load_state_dict(state)
    assert other.decay == 0.5 and other.num_updates == 1


def test_ema_warmup_forgets_the_initial_weights():
    """With warm-up the decay of update n is min(decay, (1+n)/(10+n)); without it a short run keeps its init."""
    from z3d.train.ema import EMA

    model = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        model.weight.fill_(0.0)
    plain, warm = EMA(model, decay=0.998), EMA(model, decay=0.998, warmup=True)
    with torch.no_grad():
        model.weight.fill_(1.0)  # the optimiser moved the weights once and for all
    for _ in range(400):
        plain.update(model)
        warm.update(model)
    assert warm.current_decay() == pytest.approx(401 / 410)
    assert float(plain.shadow["weight"]) == pytest.approx(1 - 0.998**400, rel=1e-4)  # ≈ 0.55: half the init
    assert float(warm.shadow["weight"]) > 0.999
