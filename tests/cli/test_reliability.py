"""Issue #13, one test (or a few) per numbered case: no stale results, no lost files, no code
run from checkpoints, every bad input a one-line error naming the file and field.

Each CLI case asserts the exit status, that the message names the file and the field, and
that nothing in the output location changed (a listing with hashes before and after).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from z3d.cli.main import app

pytestmark = pytest.mark.usefixtures("one_thread")

REPO = Path(__file__).resolve().parents[2]


def snapshot(root: Path) -> dict[str, str]:
    """``{relative path: sha256}`` of every file under ``root`` (directories as ``<dir>``)."""
    if not root.exists():
        return {}
    if root.is_file():
        return {".": hashlib.sha256(root.read_bytes()).hexdigest()}
    out = {}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        out[rel] = "<dir>" if path.is_dir() else hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def invoke(*args: str, env: dict[str, str] | None = None):
    return CliRunner().invoke(app, [str(a) for a in args], env=env)


def one_line_error(result) -> str:
    """The stderr of a failed command: exactly one line (``error: ...`` or ``z3d <command>: ...``)."""
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in result.output, result.stderr + result.stdout
    return lines[0]


@pytest.fixture()
def occupied(tmp_path: Path) -> Path:
    """A non-empty output directory holding someone's file."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    return out


# -- 1. a rerun of eval / demo resumes only the same run ------------------------------------------
def _eval_args(bundle: Path, world: Path, out: Path, *extra: str) -> list[str]:
    return ["eval", "--checkpoint", bundle, "--data", world, "--protocol", "1to1", "--out", out,
            "--methods", "Reprojection", "--max-per-bucket", "1", "--num-steps", "2", *extra]  # fmt: skip


def test_1_eval_rerun_of_another_run_is_refused(eval_bundle, eval_world, tmp_path):
    out = tmp_path / "eval"
    first = invoke(*_eval_args(eval_bundle, eval_world, out))
    assert first.exit_code == 0, first.output
    identity = json.loads((out / "run.json").read_text())
    assert {
        "checkpoint",
        "methods",
        "protocol",
        "num_steps",
        "samples",
        "seed",
        "gt",
        "data_root",
        "split",
    } <= set(identity)
    before = snapshot(out)
    for flag, value, field in (
        ("--num-steps", "3", "num_steps"),
        ("--seed", "7", "seed"),
        ("--samples", "2", "samples"),
        ("--methods", "3DFM oracle", "methods"),
        ("--gt", "3dfm", "gt"),
    ):
        args = _eval_args(eval_bundle, eval_world, out)
        if flag in args:
            i = args.index(flag)
            args[i + 1] = value
        else:
            args += [flag, value]
        result = invoke(*args)
        assert result.exit_code == 2, (flag, result.output)
        line = one_line_error(result)
        assert "run.json" in line and field in line and "--overwrite" in line, line
        assert snapshot(out) == before, flag
    again = invoke(*_eval_args(eval_bundle, eval_world, out))  # the same run resumes
    assert again.exit_code == 0 and snapshot(out)["samples.jsonl"] == before["samples.jsonl"]
    fresh = invoke(*_eval_args(eval_bundle, eval_world, out, "--seed", "7", "--overwrite"))
    assert fresh.exit_code == 0 and json.loads((out / "run.json").read_text())["seed"] == 7


def test_1_another_checkpoint_is_another_run(eval_bundle, tmp_path):
    from z3d.eval.runner import claim_run_dir, model_digest

    copy = tmp_path / "z3d"
    shutil.copytree(eval_bundle / "z3d_1to1", copy)
    assert model_digest(copy) == model_digest(eval_bundle / "z3d_1to1")  # where it lives does not count
    weights = copy / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1
    weights.write_bytes(bytes(data))
    assert model_digest(copy) != model_digest(eval_bundle / "z3d_1to1")
    out = tmp_path / "run"
    claim_run_dir(out, {"checkpoint": {"z3d": "a"}, "solver": "euler"})
    before = snapshot(out)
    with pytest.raises(ValueError, match=r"run\.json.*differs in checkpoint, solver"):
        claim_run_dir(out, {"checkpoint": {"z3d": "b"}, "solver": "heun"})
    assert snapshot(out) == before
    # Results of an unknown run (no run.json) are never adopted.
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "samples.jsonl").write_text("{}\n")
    with pytest.raises(ValueError, match="no run.json"):
        claim_run_dir(legacy, {"seed": 0})


def test_1_demo_passes_its_identity(monkeypatch, tmp_path):
    """The demo's settings (steps, samples, seed, bundle digests) reach the runner's identity."""
    import z3d.eval.runner as runner
    from z3d.demo import DemoConfig, run_demo

    seen = {}

    def fake_evaluate(methods, root, out, *, identity, overwrite, **kw):
        seen.update(identity=identity, overwrite=overwrite)
        raise ValueError("stop")

    monkeypatch.setattr(runner, "evaluate", fake_evaluate)
    with pytest.raises(ValueError, match="stop"):
        run_demo(tmp_path, config=DemoConfig(protocols=("1to1",), num_steps=3, num_samples=2, seed=5))
    assert seen["identity"]["num_steps"] == {"Z3D": 4, "others": 3}  # Z3D: the demo's 4 Euler steps
    assert seen["identity"]["solver"] == {"Z3D": "euler", "others": "euler"}
    assert seen["identity"]["samples"]["Z3D"] == 2
    assert set(seen["identity"]["checkpoint"]) >= {"backbone", "z3d"} and seen["overwrite"] is False


# -- 2. train refuses a non-empty run directory ----------------------------------------------------
@pytest.mark.parametrize("family", ["lvsm", "dd", "z3d", "backbone"])
def test_2_train_refuses_a_nonempty_run_dir(family, eval_world, tmp_path):
    out = tmp_path / "run"
    (out / "checkpoints" / "step_00000010").mkdir(parents=True)
    (out / "history.jsonl").write_text("[1, 0.5]\n")
    before = snapshot(out)
    args = {
        "lvsm": ["train", "lvsm", "--data", eval_world, "--out", out, "--steps", "1"],
        "dd": ["train", "dd", "--data", eval_world, "--out", out, "--backbone", tmp_path, "--steps", "1"],
        "z3d": ["train", "z3d", "--config", "toy", "--data", eval_world, "--out", out],
        "backbone": ["train", "backbone", "--data", eval_world, "--out", out, "--steps", "1"],
    }[family]
    result = invoke(*args)
    assert result.exit_code == 2, result.output
    line = one_line_error(result)
    assert "--out" in line and str(out) in line and "--resume" in line
    assert snapshot(out) == before


def test_2_overwrite_clears_only_the_runs_files_and_the_loop_guards_too(tmp_path):
    sys.path.insert(0, str(REPO / "tests" / "train"))
    from regression_task import RegressionTask

    from z3d.train.loop import TrainConfig, claim_run_dir, train

    out = tmp_path / "run"
    (out / "checkpoints" / "step_00000001").mkdir(parents=True)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds another run's checkpoints"):
        train(
            RegressionTask(), TrainConfig(steps=1, batch_size=2, mixed_precision="no"), out_dir=out, cpu=True
        )
    with pytest.raises(ValueError, match="give one"):
        claim_run_dir(out, resume=True, overwrite=True)
    claim_run_dir(out, resume=False, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


# -- 3. commands that write a directory refuse a non-empty one ------------------------------------
def _dir_commands(tmp: Path, out: Path) -> dict[str, list]:
    return {
        "convert": ["convert", tmp / "model.pt", "--out", out],
        "bundle": ["bundle", "--out", out, "--backbone", tmp],
        "features": ["features", "--backbone", tmp, "--data", tmp, "--out", out],
        "figures": ["figures", "--eval-dir", tmp, "--out", out],
        "analyze": ["analyze", "layers", "--backbone", tmp, "--data", tmp, "--out", out],
        "probe": ["probe", "ldi", "--backbone", tmp, "--data", tmp, "--out", out],
        "backbone-export": ["train", "backbone-export", "--run", tmp, "--out", out],
    }


@pytest.mark.parametrize("command", list(_dir_commands(Path("."), Path("."))))
def test_3_directory_writers_refuse_a_nonempty_out(command, occupied, tmp_path):
    before = snapshot(occupied)
    result = invoke(*_dir_commands(tmp_path, occupied)[command])
    assert result.exit_code == 2, result.output
    line = one_line_error(result)
    assert "--out" in line and str(occupied) in line and "--overwrite" in line
    assert snapshot(occupied) == before


def test_3_world_generate_adds_but_never_clobbers_scenes(tmp_path):
    root = tmp_path / "world"
    scene = root / "train" / "train_s0_00001"
    scene.mkdir(parents=True)
    (scene / "scene.json").write_text("{}")
    before = snapshot(root)
    result = invoke("world", "generate", "--out", root, "--scenes", "2", "--views", "2", "--res", "16",
                    "--workers", "1", "--no-furniture")  # fmt: skip
    assert result.exit_code == 2, result.output
    line = one_line_error(result)
    assert "--out" in line and "train_s0_00001" in line and "--start-index" in line
    assert snapshot(root) == before


# -- 4. no code runs from a checkpoint ---------------------------------------------------------------
class _Payload:
    """Unpickling this touches a file: the sign that a checkpoint ran code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _trained_run(tmp_path: Path) -> tuple[Path, object, object]:
    sys.path.insert(0, str(REPO / "tests" / "train"))
    from regression_task import RegressionTask

    from z3d.train.loop import TrainConfig, train

    config = TrainConfig(steps=4, batch_size=2, mixed_precision="no", ckpt_every=2, val_every=0, log_every=1)
    out = tmp_path / "run"
    train(RegressionTask(), config, out_dir=out, cpu=True)
    return out, RegressionTask, config


def test_4_checkpoints_hold_no_pickles_and_planted_ones_never_run(tmp_path):
    from z3d.train.loop import export_checkpoint, list_checkpoints, train

    out, task_cls, config = _trained_run(tmp_path)
    ckpt = list_checkpoints(out)[-1]
    names = {p.name for p in ckpt.iterdir()}
    assert {"ema.safetensors", "scheduler.json"} <= names
    assert not any(n.startswith("custom_checkpoint") for n in names)
    marker = tmp_path / "pwned"
    torch.save({"x": _Payload(marker)}, ckpt / "custom_checkpoint_0.pkl")  # planted beside the real state
    export_checkpoint(task_cls(), config, ckpt, tmp_path / "export")  # the backbone-export path
    train(task_cls(), config, out_dir=out, resume=True, cpu=True)  # the --resume path
    assert not marker.exists()


def test_4_an_old_style_checkpoint_with_code_is_refused(tmp_path):
    from z3d.train.loop import export_checkpoint, list_checkpoints

    out, task_cls, config = _trained_run(tmp_path)
    ckpt = list_checkpoints(out)[-1]
    (ckpt / "ema.safetensors").unlink()
    (ckpt / "scheduler.json").unlink()
    marker = tmp_path / "pwned"
    for i in range(2):
        torch.save({"state": _Payload(marker)}, ckpt / f"custom_checkpoint_{i}.pkl")
    with pytest.raises(ValueError, match=r"custom_checkpoint_0\.pkl: refused"):
        export_checkpoint(task_cls(), config, ckpt, tmp_path / "export")
    assert not marker.exists()


def test_4_no_unsafe_load_in_the_tree():
    """Every torch.load passes weights_only=True; nothing calls pickle.load or registers pickled state."""
    for path in (REPO / "src" / "z3d").rglob("*.py"):
        text = path.read_text()
        assert "weights_only=False" not in text, path
        assert "pickle.load" not in text and "register_for_checkpointing(" not in text, path
        for line in (ln for ln in text.splitlines() if "torch.load(" in ln):
            assert "weights_only=True" in line, (path, line)


# -- 5. predict resolves --checkpoint like eval (default: toy) -------------------------------------
def test_5_predict_accepts_a_bundle_a_member_and_the_toy_name(eval_bundle, tmp_path):
    from z3d.cli.predict import resolve_checkpoint
    from z3d.zoo import resolve_bundle

    toy = resolve_bundle("toy")
    assert resolve_checkpoint("toy") == (toy.models["z3d_2to4"], toy.backbone_dir)
    assert resolve_checkpoint(str(eval_bundle)) == (eval_bundle / "z3d_2to4", eval_bundle / "backbone")
    assert resolve_checkpoint(str(eval_bundle / "z3d_1to1")) == (
        eval_bundle / "z3d_1to1",
        eval_bundle / "backbone",
    )
    images, targets = _predict_inputs(tmp_path, num_targets=2)
    result = invoke("predict", "--images", *images, "--targets", targets, "--checkpoint", eval_bundle,
                    "--out", tmp_path / "p", "--steps", "1", "--precision", "no", "--fov-tolerance", "inf")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "p" / "predictions.json").read_text())["targets"][1]["name"] == "t1"


def _predict_inputs(tmp_path: Path, *, num_targets: int, size: tuple[int, int] = (56, 56), **target_kw):
    from z3d.data.overlap import look_at

    rng = np.random.default_rng(0)
    images = []
    for i in range(2):
        path = tmp_path / f"src{i}.png"
        Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(path)
        images.append(path)
    K = [[40.0, 0, (size[0] - 1) / 2], [0, 40.0, (size[1] - 1) / 2], [0, 0, 1]]
    targets = [
        {"name": f"t{i}", "K": K, "width": size[0], "height": size[1],
         "cam_from_world": look_at(np.array([np.cos(0.3 * i), np.sin(0.3 * i), 0.2]) * 2, np.zeros(3)).tolist(),
         **target_kw}
        for i in range(num_targets)
    ]  # fmt: skip
    path = tmp_path / "targets.json"
    path.write_text(json.dumps(targets))
    return images, path


# -- 6. validation before any model work ------------------------------------------------------------
def test_6_unwritable_out_parent_and_too_many_sources(eval_bundle, tmp_path):
    images, targets = _predict_inputs(tmp_path, num_targets=1)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    before = snapshot(tmp_path)
    result = invoke("predict", "--images", *images, "--targets", targets, "--checkpoint", eval_bundle,
                    "--out", blocker / "out")  # fmt: skip
    assert result.exit_code == 2
    line = one_line_error(result)
    assert "--out" in line and str(blocker) in line
    many = images * 9  # 18 sources; the model's DiT has 16 view embeddings
    result = invoke("predict", "--images", *many, "--targets", targets, "--checkpoint", eval_bundle,
                    "--out", tmp_path / "out")  # fmt: skip
    assert result.exit_code == 2
    line = one_line_error(result)
    assert "--images" in line and "max_views" in line and "config.json" in line
    assert snapshot(tmp_path) == before


# -- 7. targets in fixed chunks; per-target noise; bounded translations; finite outputs ------------
@pytest.fixture(scope="module")
def tiny_pipe():
    sys.path.insert(0, str(REPO / "tests"))
    from test_pipeline import tiny_pipeline

    return tiny_pipeline()


def _poses(n: int, offset: float = 0.0) -> torch.Tensor:
    from z3d.data.overlap import look_at

    return torch.from_numpy(
        np.stack(
            [
                look_at(np.array([np.cos(0.3 * i + offset), np.sin(0.3 * i + offset), 0.2]) * 2, np.zeros(3))
                for i in range(n)
            ]
        )  # fmt: skip
    )


@pytest.fixture(scope="module")
def pipe_images(tmp_path_factory):
    d = tmp_path_factory.mktemp("imgs")
    rng = np.random.default_rng(0)
    paths = []
    for i in range(2):
        Image.fromarray(rng.integers(0, 255, (42, 56, 3), dtype=np.uint8)).save(d / f"{i}.png")
        paths.append(d / f"{i}.png")
    return paths


def _K(n: int) -> torch.Tensor:
    return torch.tensor([[40.0, 0, 27.5], [0, 40.0, 20.5], [0, 0, 1]], dtype=torch.float64).expand(n, 3, 3)


def test_7_a_targets_depth_depends_only_on_its_chunk(tiny_pipe, pipe_images):
    assert tiny_pipe.target_group_size == 4  # no training metadata: the documented default
    kw = dict(num_steps=2, seed=3, targets_K=_K(6))
    poses = _poses(6)
    calls = []
    full = tiny_pipe(
        pipe_images, targets_cam_from_world=poses, progress=lambda d, t: calls.append((d, t)), **kw
    )
    assert calls == [(4, 6), (6, 6)]
    moved = poses.clone()
    moved[4:] = _poses(2, offset=1.0)  # change only the second chunk
    other = tiny_pipe(pipe_images, targets_cam_from_world=moved, **kw)
    torch.testing.assert_close(other.depth[:4], full.depth[:4], rtol=0, atol=0)
    assert not torch.equal(other.depth[4:], full.depth[4:])
    alone = tiny_pipe(pipe_images, targets_cam_from_world=poses[:4], **{**kw, "targets_K": _K(4)})
    torch.testing.assert_close(alone.depth, full.depth[:4], rtol=0, atol=0)  # noise of i: (seed, i) only


def test_7_far_translation_and_non_finite_output_name_the_target(tiny_pipe, pipe_images, monkeypatch):
    poses = _poses(2)
    poses[1, :3, 3] = 1e20
    with pytest.raises(
        ValueError, match=r"targets_cam_from_world\[1\] \('far'\): translation is .* median depth"
    ):
        tiny_pipe(pipe_images, targets_cam_from_world=poses, targets_K=_K(2), num_steps=1,
                  target_names=["near", "far"])  # fmt: skip
    decode = type(tiny_pipe.model).decode

    def nan_decode(self, tokens, **kw):
        out = decode(self, tokens, **kw)
        out.depth[:, 1] = float("nan")
        return out

    monkeypatch.setattr(type(tiny_pipe.model), "decode", nan_decode)
    with pytest.raises(ValueError, match=r"\('b'\): the model produced non-finite depth"):
        tiny_pipe(pipe_images, targets_cam_from_world=_poses(2), targets_K=_K(2), num_steps=1,
                  target_names=["a", "b"])  # fmt: skip


# -- 8. target intrinsics a pose12 model cannot honour ------------------------------------------------
def test_8_pose12_refuses_another_field_of_view(tiny_pipe, pipe_images):
    import math

    from z3d.pipeline import Z3DPipeline, _field_of_view

    call = Z3DPipeline.__call__  # the check on (tiny_pipe's class turns it off for random FoV estimates)
    first = call(tiny_pipe, pipe_images, targets_cam_from_world=_poses(1), targets_K=_K(1), num_steps=1,
                 fov_tolerance=None)  # fmt: skip
    fov_x, fov_y = _field_of_view(first.source_K, (42, 56)).mean(dim=0).tolist()  # the sources' FoV
    K_same = _K(1).clone()  # the output grid is the input grid here (56x42 -> 56x42)
    K_same[:, 0, 0], K_same[:, 1, 1] = 56 / (2 * math.tan(fov_x / 2)), 42 / (2 * math.tan(fov_y / 2))
    call(tiny_pipe, pipe_images, targets_cam_from_world=_poses(1), targets_K=K_same, num_steps=1)
    for factor in (1e-9, 2.0, 1e30):
        K = K_same.clone()
        K[:, 0, 0] *= factor
        K[:, 1, 1] *= factor
        with pytest.raises(
            ValueError, match=r"targets_K\[0\]: field of view .* \(pose12\) ignores target intrinsics"
        ):
            call(tiny_pipe, pipe_images, targets_cam_from_world=_poses(1), targets_K=K, num_steps=1)


def test_8_ray_conditioned_models_accept_any_field_of_view(pipe_images):
    sys.path.insert(0, str(REPO / "tests"))
    from test_pipeline import tiny_pipeline
    from z3d.pipeline import Z3DPipeline

    pipe = tiny_pipeline(seed=1, camera_conditioning="rays")  # per-token rays carry the target K
    K = _K(1).clone()
    K[:, 0, 0] = K[:, 1, 1] = 5.0
    Z3DPipeline.__call__(pipe, pipe_images, targets_cam_from_world=_poses(1), targets_K=K, num_steps=1)


# -- 9. mining rebuilds what it should and goes on past a bad scene -----------------------------------
def test_9_mine_rebuilds_overlap_and_reports_bad_scenes(tmp_path):
    from z3d.data.mining import mine_scene
    from z3d.data.overlap import box_room_scene
    from z3d.data.scene import read_scene, write_scene

    root = tmp_path / "data"
    dirs = [Path(write_scene(box_room_scene(f"room_{i}", num_views=6, height=24, width=24, split="test",
                                             seed=i), root)) for i in range(3)]  # fmt: skip
    for d in dirs:
        mine_scene(d)
    (dirs[0] / "overlap.npy").unlink()  # deleted while scene.json still lists it
    (dirs[1] / "overlap.npy").write_bytes(b"garbage")  # stale and unreadable: --recompute rebuilds it
    result = invoke("data", "mine", "--root", root, "--recompute")
    assert result.exit_code == 0, result.output
    for d in dirs:
        assert read_scene(d).overlap is not None
    depth = np.load(dirs[1] / "depth.npy")
    depth[2, 0, 0] = np.nan
    np.save(dirs[1] / "depth.npy", depth)
    bad_before = snapshot(dirs[1])
    good_before = {d: (d / "scene.json").stat().st_mtime_ns for d in (dirs[0], dirs[2])}
    result = invoke("data", "mine", "--root", root, "--recompute")
    assert result.exit_code == 2
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 2 and "room_1" in errors[0] and "depth.npy" in errors[0] and "depth[2]" in errors[0]
    assert "1 of 3 scenes failed" in errors[1]
    assert snapshot(dirs[1]) == bad_before
    assert all((d / "scene.json").stat().st_mtime_ns != t for d, t in good_before.items())  # still mined


# -- 10. eval validates each scene when it opens it ------------------------------------------------
def test_10_eval_names_file_scene_and_view_before_scoring(eval_bundle, eval_world, tmp_path):
    world = tmp_path / "world"
    shutil.copytree(eval_world, world)
    depth_path = world / "test" / "room_1" / "depth.npy"
    depth = np.load(depth_path)
    depth[3, 5, 5] = np.inf
    np.save(depth_path, depth)
    out = tmp_path / "eval"
    result = invoke(*_eval_args(eval_bundle, world, out))
    assert result.exit_code == 2
    line = one_line_error(result)
    assert str(depth_path) in line and "depth[3]" in line
    assert not out.exists()  # nothing scored, nothing half-written


# -- 11. depth PNG range, 16-bit sources, nerfstudio numbers ---------------------------------------
def test_11_png_beyond_range_is_zero_and_16bit_sources_keep_their_range(tmp_path):
    from z3d.cli.targets import TargetSet, write_outputs
    from z3d.pipeline import read_source_images

    depth = torch.tensor([[[1.0, 70.0], [2.0, 0.0]]])  # 70 m > 65.535 m at png_scale 1000
    pred = type("P", (), {})()
    pred.depth, pred.depth_std, pred.depth_error, pred.refined = depth, None, None, None
    pred.targets_cam_from_world, pred.targets_K = torch.eye(4)[None], torch.eye(3)[None]
    pred.image_size, pred.scale, pred.scale_source = (2, 2), 1.0, "3dfm"
    pred.source_cam_from_world, pred.source_K = torch.eye(4)[None], torch.eye(3)[None]
    targets = TargetSet(names=("t",), cam_from_world=np.eye(4)[None], K=np.eye(3)[None], sizes=((2, 2),))
    write_outputs(tmp_path, pred, targets, png_scale=1000.0)
    stored = np.asarray(Image.open(tmp_path / "t_depth.png"))
    assert stored.tolist() == [[1000, 0], [2000, 0]]
    grey = (np.arange(64 * 48, dtype=np.uint16).reshape(48, 64) * 20).astype(np.uint16)  # up to 61420
    Image.fromarray(grey).save(tmp_path / "g16.png")
    (img,) = read_source_images([tmp_path / "g16.png"])
    rgb = np.asarray(img)
    assert rgb.shape == (48, 64, 3) and rgb.min() == 0 and 200 < rgb.max() < 255  # not clipped to white
    np.testing.assert_allclose(rgb[..., 0], np.round(grey / 65535 * 255), atol=1)


@pytest.mark.parametrize("value", ["abc", None, [1], True])
def test_11_nerfstudio_bad_focal_names_the_field(value, tmp_path):
    images, _ = _predict_inputs(tmp_path, num_targets=1)
    doc = {"fl_x": value, "cx": 27.5, "cy": 27.5, "w": 56, "h": 56,
           "frames": [{"file_path": "t.png", "transform_matrix": np.eye(4).tolist()}]}  # fmt: skip
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps(doc))
    result = invoke("predict", "--images", *images, "--targets", path, "--out", tmp_path / "out")
    assert result.exit_code == 2
    line = one_line_error(result)
    assert str(path) in line and "frames[0].fl_x" in line and not (tmp_path / "out").exists()


# -- 12. one-line errors, --debug / Z3D_DEBUG, one file mode ------------------------------------------
def test_12_one_line_errors_and_debug(tmp_path):
    result = invoke("convert", tmp_path / "missing.pt", "--out", tmp_path / "out")
    assert result.exit_code == 2 and "missing.pt" in one_line_error(result)
    debug = invoke("--debug", "convert", tmp_path / "missing.pt", "--out", tmp_path / "out")
    assert isinstance(debug.exception, FileNotFoundError)
    env = invoke("convert", tmp_path / "missing.pt", "--out", tmp_path / "out", env={"Z3D_DEBUG": "1"})
    assert isinstance(env.exception, FileNotFoundError)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    result = invoke("convert", tmp_path / "bad.pt", "--out", tmp_path / "out", "--arch", "vggt_toy")
    assert result.exit_code == 2 and "bad.pt" in one_line_error(result) and not (tmp_path / "out").exists()
    result = invoke("data", "mine", "--root", tmp_path, "--high", "x")
    assert result.exit_code == 2 and "--high" in one_line_error(result)


def test_12_predict_checkpoint_errors_are_one_line(eval_bundle, tmp_path):
    images, targets = _predict_inputs(tmp_path, num_targets=1)
    broken = tmp_path / "model"
    shutil.copytree(eval_bundle / "z3d_1to1", broken)
    shutil.copytree(eval_bundle / "backbone", broken / "backbone")
    (broken / "model.safetensors").write_bytes(b"\x00" * 16)
    result = invoke("predict", "--images", *images, "--targets", targets, "--checkpoint", broken,
                    "--out", tmp_path / "out", "--fov-tolerance", "inf")  # fmt: skip
    assert result.exit_code == 2, result.output
    assert "model.safetensors" in one_line_error(result) and not (tmp_path / "out").exists()


def test_12_weights_and_config_share_one_file_mode(tmp_path):
    from z3d.backbones.checkpoint import save_pretrained
    from z3d.backbones.vggt import VGGT, vggt_toy_config
    from z3d.utils.io import file_mode

    directory = save_pretrained(VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=28)),
                                tmp_path / "bb", arch="vggt_toy")  # fmt: skip
    modes = {p.name: p.stat().st_mode & 0o777 for p in directory.iterdir()}
    assert modes == {"config.json": file_mode(), "model.safetensors": file_mode()}


# -- 13. the command tree imports no torch -----------------------------------------------------------
def test_13_cli_import_and_help_skip_torch():
    code = "import sys, z3d.cli.main; print(sorted(m for m in ('torch', 'numpy') if m in sys.modules))"
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
    helped = subprocess.run([sys.executable, "-m", "z3d.cli.main", "predict", "--help"], env=env,
                            capture_output=True, text=True)  # fmt: skip
    assert helped.returncode == 0 and "--checkpoint" in helped.stdout
