"""`z3d predict`: target formats, written outputs, and bad input failing before any model work."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import typer
from PIL import Image
from typer.testing import CliRunner

from z3d.backbones.vggt import VGGT, vggt_toy_config
from z3d.cli.predict import colorize, predict, read_targets
from z3d.data.overlap import look_at
from z3d.diffusion.dit import dit_tiny
from z3d.model import Z3DConfig, Z3DModel
from z3d.pipeline import PreprocessConfig, Z3DPipeline

W, H = 56, 42


pytestmark = pytest.mark.usefixtures("one_thread")


def _app() -> typer.Typer:
    app = typer.Typer()
    app.command("predict")(predict)
    app.command("noop")(lambda: None)
    return app


def _cams(num: int, offset: float = 0.0) -> np.ndarray:
    return np.stack(
        [
            look_at(np.array([np.cos(0.3 * i + offset), np.sin(0.3 * i + offset), 0.2]) * 2, np.zeros(3))
            for i in range(num)
        ]
    )


def _K() -> np.ndarray:
    return np.array([[40.0, 0, (W - 1) / 2], [0, 40.0, (H - 1) / 2], [0, 0, 1]])


@pytest.fixture(scope="module")
def setup(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("predict")
    torch.manual_seed(0)
    backbone = VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=56))
    model = Z3DModel(Z3DConfig(backbone_arch="vggt_toy", dit=dit_tiny(64, depth=1, num_heads=2)), backbone)
    Z3DPipeline(model, preprocess=PreprocessConfig(target_size=56)).save_pretrained(root / "ckpt")
    rng = np.random.default_rng(0)
    for name in ("a.png", "b.png"):
        Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(root / name)
    targets = [
        {"name": f"t{i}", "cam_from_world": T.tolist(), "K": _K().tolist(), "width": W, "height": H}
        for i, T in enumerate(_cams(3, offset=0.5))
    ]
    sources = [{"image": n, "cam_from_world": T.tolist()} for n, T in zip(("a.png", "b.png"), _cams(2))]
    (root / "targets.json").write_text(json.dumps({"targets": targets, "sources": sources}))
    return {
        "root": root,
        "ckpt": root / "ckpt",
        "a": root / "a.png",
        "b": root / "b.png",
        "targets": root / "targets.json",
    }


def _args(setup, out: Path, *, targets: Path | None = None, images=None) -> list[str]:
    images = images or [setup["a"], setup["b"]]
    return [
        "predict", "--images", *map(str, images), "--targets", str(targets or setup["targets"]),
        "--checkpoint", str(setup["ckpt"]), "--out", str(out), "--steps", "2", "--precision", "no",
        "--fov-tolerance", "inf",  # a random backbone's field-of-view estimate is noise
    ]  # fmt: skip


def test_predict_writes_every_output(setup, tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(_app(), [*_args(setup, out), "--num-samples", "2"])
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "predictions.json").read_text())
    assert manifest["scale_source"] == "source_poses" and len(manifest["targets"]) == 3
    total = 0
    for row in manifest["targets"]:
        depth = np.load(out / row["files"]["depth_npy"])
        assert depth.shape == (H, W) and depth.dtype == np.float32 and (depth > 0).all()
        png = np.asarray(Image.open(out / row["files"]["depth_png"]))
        assert png.dtype in (np.uint16, np.int32) and png.shape == (H, W)  # PIL reads 16-bit as I;16
        np.testing.assert_allclose(png, np.clip(np.round(depth * 1000), 0, 65535), atol=1)
        assert np.asarray(Image.open(out / row["files"]["depth_color"])).shape == (H, W, 3)
        assert (
            np.load(out / row["files"]["std_npy"]).shape == (H, W)
            and (out / row["files"]["std_png"]).is_file()
        )
        total += int((depth > 0).sum())
    header = (out / "points.ply").read_bytes()[:300].decode("ascii", errors="ignore")
    assert f"element vertex {total}\n" in header
    assert "t0" in result.output  # the summary table


def test_single_sample_writes_no_uncertainty(setup, tmp_path):
    doc = json.loads(setup["targets"].read_text())
    # Sources named by image: only the given images' poses are used (one pose: no similarity fit).
    result = CliRunner().invoke(_app(), _args(setup, tmp_path / "out", images=[setup["a"]]))
    assert result.exit_code == 0, result.output
    assert not list((tmp_path / "out").glob("*_std.*"))
    assert json.loads((tmp_path / "out" / "predictions.json").read_text())["scale_source"] == "3dfm"
    # Unnamed sources are aligned with --images, so their count must match.
    doc["sources"] = [{"cam_from_world": s["cam_from_world"]} for s in doc["sources"]]
    (tmp_path / "t.json").write_text(json.dumps(doc))
    result = CliRunner().invoke(
        _app(), _args(setup, tmp_path / "out2", images=[setup["a"]], targets=tmp_path / "t.json")
    )
    assert result.exit_code != 0 and "2sourcesfor1--images" in _flat(result.output)


def _write_nerfstudio(path: Path, poses: np.ndarray, names: list[str]) -> None:
    frames = []
    for T, name in zip(poses, names):
        c2w_gl = np.linalg.inv(T) @ np.diag([1.0, -1, -1, 1])
        frames.append({"file_path": f"images/{name}", "transform_matrix": c2w_gl.tolist()})
    K = _K()
    doc = {
        "fl_x": K[0, 0],
        "fl_y": K[1, 1],
        "cx": K[0, 2] + 0.5,
        "cy": K[1, 2] + 0.5,
        "w": W,
        "h": H,
        "frames": frames,
    }
    path.write_text(json.dumps(doc))


def _write_colmap(directory: Path, poses: np.ndarray, names: list[str]) -> None:
    from z3d.geometry.pose_encoding import mat_to_quat

    directory.mkdir(parents=True, exist_ok=True)
    K = _K()
    (directory / "cameras.txt").write_text(
        f"# CAMERA_ID MODEL WIDTH HEIGHT PARAMS\n1 PINHOLE {W} {H} {K[0, 0]} {K[1, 1]} {K[0, 2] + 0.5} {K[1, 2] + 0.5}\n"
    )
    lines = ["# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", "# POINTS2D"]
    for idx, (T, name) in enumerate(zip(poses, names), start=1):
        x, y, z, w = mat_to_quat(torch.from_numpy(T[:3, :3])).tolist()
        lines += [f"{idx} {w} {x} {y} {z} {T[0, 3]} {T[1, 3]} {T[2, 3]} 1 {name}", ""]
    (directory / "images.txt").write_text("\n".join(lines) + "\n")


def test_nerfstudio_and_colmap_match_z3d_json(setup, tmp_path):
    reference = read_targets(setup["targets"], image_names=["a.png", "b.png"])
    poses = np.concatenate([json_poses(setup["targets"], "sources"), reference.cam_from_world])
    names = ["a.png", "b.png", "t0.png", "t1.png", "t2.png"]
    _write_nerfstudio(tmp_path / "transforms.json", poses, names)
    _write_colmap(tmp_path / "colmap", poses, names)
    for path in (tmp_path / "transforms.json", tmp_path / "colmap", tmp_path / "colmap" / "images.txt"):
        parsed = read_targets(path, image_names=["a.png", "b.png"])
        assert parsed.names == ("t0", "t1", "t2") and parsed.sizes == ((W, H),) * 3
        np.testing.assert_allclose(parsed.cam_from_world, reference.cam_from_world, atol=1e-9)
        np.testing.assert_allclose(parsed.K, reference.K, atol=1e-9)
        np.testing.assert_allclose(parsed.source_cam_from_world, reference.source_cam_from_world, atol=1e-9)


def json_poses(path: Path, key: str) -> np.ndarray:
    return np.asarray([s["cam_from_world"] for s in json.loads(path.read_text())[key]])


def _flat(text: str) -> str:
    """CLI output without whitespace and rich's box characters (long messages wrap)."""
    return "".join(ch for ch in text if not ch.isspace() and ch not in "│╭╮╰╯─")


def _bad_targets(tmp_path: Path, mutate) -> Path:
    doc = {
        "targets": [
            {
                "name": "t0",
                "cam_from_world": _cams(1)[0].tolist(),
                "K": _K().tolist(),
                "width": W,
                "height": H,
            }
        ]
    }
    mutate(doc["targets"][0])
    path = tmp_path / "bad_targets.json"
    path.write_text(json.dumps(doc))
    return path


def _scaled_rotation(t):
    t["cam_from_world"][0] = [2.0 * v for v in t["cam_from_world"][0]]  # a scaled, not rigid, row


def _nan_pose(t):
    t["cam_from_world"][1][3] = float("nan")


def _other_aspect(t):
    t["width"], t["height"] = 56, 56


@pytest.mark.parametrize(
    ("case", "expect"),
    [
        ("broken_image", ["broken.png", "--images[1]", "cannotreadimage"]),
        ("missing_image", ["missing.png", "notfound"]),
        ("mismatched_sizes", ["small.png", "differs"]),
        ("no_intrinsics", ["bad_targets.json", "targets[0]", "'K'"]),
        ("non_rigid", ["bad_targets.json", "targets[0]", "cam_from_world"]),
        ("nan", ["bad_targets.json", "targets[0]", "cam_from_world", "NaN"]),
        ("aspect", ["bad_targets.json", "aspectratio"]),
        ("colmap_camera", ["images.txt", "CAMERA_ID7", "withoutintrinsics"]),
    ],
)
def test_bad_input_fails_before_model_work(setup, tmp_path, monkeypatch, case, expect):
    def no_model(*_a, **_k):
        raise AssertionError("the model was loaded before the inputs were validated")

    monkeypatch.setattr(Z3DPipeline, "from_pretrained", no_model)
    images, targets = [setup["a"], setup["b"]], setup["targets"]
    if case == "broken_image":
        (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
        images = [setup["a"], tmp_path / "broken.png"]
    elif case == "missing_image":
        images = [tmp_path / "missing.png"]
    elif case == "mismatched_sizes":
        Image.new("RGB", (30, 30)).save(tmp_path / "small.png")
        images = [setup["a"], tmp_path / "small.png"]
    elif case == "no_intrinsics":
        targets = _bad_targets(tmp_path, lambda t: t.pop("K"))
    elif case == "non_rigid":
        targets = _bad_targets(tmp_path, _scaled_rotation)
    elif case == "nan":
        targets = _bad_targets(tmp_path, _nan_pose)
    elif case == "aspect":
        targets = _bad_targets(tmp_path, _other_aspect)
    elif case == "colmap_camera":
        _write_colmap(tmp_path / "colmap", _cams(3), ["a.png", "b.png", "t.png"])
        text = (tmp_path / "colmap" / "images.txt").read_text().replace(" 1 t.png", " 7 t.png")
        (tmp_path / "colmap" / "images.txt").write_text(text)
        targets = tmp_path / "colmap"
    out = tmp_path / "out"
    result = CliRunner().invoke(_app(), _args(setup, out, targets=targets, images=images))
    assert result.exit_code != 0
    flat = _flat(result.output)
    for piece in expect:
        assert piece in flat, (piece, result.output)
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_existing_output_needs_overwrite(setup, tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    monkeypatch.setattr(Z3DPipeline, "from_pretrained", lambda *a, **k: pytest.fail("model loaded"))
    result = CliRunner().invoke(_app(), _args(setup, out))
    assert result.exit_code != 0 and "--overwrite" in _flat(result.output) and (out / "keep.txt").is_file()


def test_colorize_orders_values():
    values = np.linspace(1.0, 5.0, 20).reshape(4, 5)
    rgb = colorize(values, valid=values < 4.9)
    assert rgb.shape == (4, 5, 3) and (rgb[-1, -1] == 0).all()  # invalid -> black
    brightness = rgb[..., 1].astype(float).ravel()[:-1]  # the green channel rises along the ramp
    assert np.all(np.diff(brightness) >= 0) and brightness[-1] > brightness[0]


def test_solver_option(setup, tmp_path):
    result = CliRunner().invoke(_app(), [*_args(setup, tmp_path / "heun"), "--solver", "heun"])
    assert result.exit_code == 0, result.output
    assert len(json.loads((tmp_path / "heun" / "predictions.json").read_text())["targets"]) == 3
    result = CliRunner().invoke(_app(), [*_args(setup, tmp_path / "bad"), "--solver", "rk4"])
    assert result.exit_code != 0 and "rk4" in _flat(result.output)
    assert not (tmp_path / "bad").exists()  # rejected before any model work


def test_point_estimate_option(setup, tmp_path):
    """--point-estimate conditional_mean writes the 1-step depth and the samples' std (the effect on a
    model whose samples differ: tests/test_pipeline.py); a bad value is refused before any model work."""
    runs = {
        "mean": ["--point-estimate", "conditional_mean", "--steps", "3", "--num-samples", "2"],
        "one": ["--steps", "1", "--num-samples", "2"],
        "sampled": ["--steps", "3", "--num-samples", "2"],
    }
    for name, extra in runs.items():
        result = CliRunner().invoke(_app(), [*_args(setup, tmp_path / name), *extra])
        assert result.exit_code == 0, result.output
    depth = {name: sorted((tmp_path / name).glob("*_depth.npy")) for name in runs}
    assert (
        len(depth["mean"]) == 3
        and (tmp_path / "mean" / depth["mean"][0].name.replace("depth", "std")).exists()
    )
    for mean, one, sampled in zip(depth["mean"], depth["one"], depth["sampled"], strict=True):
        np.testing.assert_allclose(np.load(mean), np.load(one), rtol=1e-5, atol=1e-6)
        assert np.load(mean).shape == np.load(sampled).shape
    result = CliRunner().invoke(_app(), [*_args(setup, tmp_path / "bad"), "--point-estimate", "median"])
    assert result.exit_code != 0 and "--point-estimate:'median'" in _flat(result.output)
    assert not (tmp_path / "bad").exists()


def test_a_model_with_an_error_head_writes_the_expected_error(setup, tmp_path):
    import dataclasses

    from z3d.heads.error import ErrorHeadConfig
    from z3d.probes.error_task import with_error_head

    torch.manual_seed(0)
    backbone = VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=56))
    dit = dataclasses.replace(dit_tiny(64, depth=1, num_heads=2), camera_conditioning="rays_render")
    config = Z3DConfig(backbone_arch="vggt_toy", dit=dit, point_estimate="conditional_mean")
    plain = Z3DPipeline(Z3DModel(config, backbone), preprocess=PreprocessConfig(target_size=56))
    with_error_head(plain, ErrorHeadConfig(token_dim=64, patch_size=14, hidden_dim=16)).save_pretrained(
        tmp_path / "ckpt"
    )
    args = _args(setup, tmp_path / "out")
    args[args.index("--checkpoint") + 1] = str(tmp_path / "ckpt")
    result = CliRunner().invoke(_app(), args)
    assert result.exit_code == 0, result.output
    for row in json.loads((tmp_path / "out" / "predictions.json").read_text())["targets"]:
        error = np.load(tmp_path / "out" / row["files"]["error_npy"])
        depth = np.load(tmp_path / "out" / row["files"]["depth_npy"])
        assert (
            error.shape == depth.shape
            and (error > 0).all()
            and (tmp_path / "out" / row["files"]["error_png"]).is_file()
        )
        np.testing.assert_allclose(error, np.exp(-2.0) * depth, rtol=1e-5)  # the head's constant start
        assert row["mean_expected_error"] == pytest.approx(float(error.mean()), rel=1e-5)
        assert "refined" not in row  # no depth refiner in this model
