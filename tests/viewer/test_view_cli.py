"""``z3d view``'s bad inputs: one-line errors before anything starts, or a message while it serves."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from z3d.cli.main import app

REPO_SRC = Path(__file__).resolve().parents[2] / "src"


def _run(*args: str):
    return CliRunner().invoke(app, ["view", *args])


def _flat(text: str) -> str:
    """CLI output without whitespace and rich's box characters (long messages wrap)."""
    return "".join(ch for ch in text if not ch.isspace() and ch not in "│╭╮╰╯─")


def test_missing_scene_names_the_file(tmp_path):
    result = _run(str(tmp_path / "no_scene"))
    assert result.exit_code == 2
    assert "no_scene/scene.json:notfound" in _flat(result.output)


def test_images_need_targets(tmp_path):
    result = _run("--images", str(tmp_path / "a.png"))
    assert result.exit_code == 2 and "--targets" in result.output


def test_bad_sources(tmp_path):
    result = _run("--sources", "0,x")
    assert result.exit_code == 2 and "--sources" in result.output


def test_port_in_use_is_an_error():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = _run("--port", str(port))
    assert result.exit_code == 2 and f"--port:127.0.0.1:{port}isnotavailable" in _flat(result.output)


def test_checkpoint_that_does_not_load_is_reported_and_served(tmp_path, free_port):
    if os.environ.get("CI", "").lower() != "true":
        pytest.importorskip("viser", reason="the viewer needs viser (pip install z3d[viewer])")
    from z3d.viewer.control import wait_until_up

    broken = tmp_path / "broken_model"
    broken.mkdir()
    (broken / "config.json").write_text("{not json")
    port, control_port = free_port(), free_port()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_SRC), os.environ.get("PYTHONPATH", "")])}
    process = subprocess.Popen(
        [sys.executable, "-m", "z3d.cli.main", "view", "--model", str(broken), "--port", str(port),
         "--control-port", str(control_port), "--out", str(tmp_path / "out")],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=tmp_path,
    )  # fmt: skip
    try:
        state = wait_until_up(control_port, process=process).state()
        assert not state["ready"] and state["methods"] == []
        assert str(broken) in state["model_error"] and "could not load" in state["model_error"]
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass  # the page is still served
    finally:
        process.send_signal(signal.SIGTERM)
        out, _ = process.communicate(timeout=30)
    assert process.returncode == 0, out
    assert f"--model {broken}: could not load" in out


def test_image_inputs_read_with_predicts_parsers(tmp_path):
    """`--images` + `--targets` become viewer inputs; a target of another size has its K rescaled."""
    import json

    import numpy as np
    from PIL import Image

    from z3d.cli.view import _image_inputs

    for name in ("a.png", "b.png"):
        Image.fromarray(np.zeros((20, 40, 3), np.uint8)).save(tmp_path / name)
    K = [[40.0, 0, 39.5], [0, 40.0, 19.5], [0, 0, 1]]  # on an 80x40 target: the sources are half size
    doc = {
        "targets": [{"name": "t", "cam_from_world": np.eye(4).tolist(), "K": K, "width": 80, "height": 40}]
    }
    (tmp_path / "targets.json").write_text(json.dumps(doc))
    inputs = _image_inputs([tmp_path / "a.png", tmp_path / "b.png"], tmp_path / "targets.json")
    assert inputs.num_sources == 2 and inputs.source_cam_from_world is None and inputs.image_size == (40, 20)
    np.testing.assert_allclose(inputs.cameras[0].K, [[20.0, 0, 19.5], [0, 20.0, 9.5], [0, 0, 1]])
    doc["targets"][0]["width"] = 60
    (tmp_path / "targets.json").write_text(json.dumps(doc))
    result = _run(
        "--images",
        str(tmp_path / "a.png"),
        str(tmp_path / "b.png"),
        "--targets",
        str(tmp_path / "targets.json"),
    )
    assert result.exit_code == 2 and "aspectratiodiffers" in _flat(result.output)
