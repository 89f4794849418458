"""``z3d view`` end to end: a real server in a subprocess, a real (headless Chromium) browser.

The camera is driven through the viewer's control endpoint (``--control-port``), which calls
the same server-side code as the GUI's gizmo release. With ``Z3D_VIEWER_SCREENSHOT=path`` the
test also writes its screenshot there (``docs/images/viewer.png`` is made that way).

Skipped only where Chromium / chromedriver / selenium are missing locally; with ``CI=true``
those are failures.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO_SRC = Path(__file__).resolve().parents[2] / "src"
IN_CI = os.environ.get("CI", "").lower() == "true"


def _require_browser() -> None:
    from z3d.viewer.browser import chromium_available

    missing = []
    if not chromium_available():
        missing.append("chromium + chromium-driver (/usr/bin/chromium, /usr/bin/chromedriver)")
    for module in ("selenium", "viser"):
        try:
            __import__(module)
        except ImportError:
            missing.append(module)
    if missing:
        message = f"the browser test needs {', '.join(missing)}"
        if IN_CI:
            pytest.fail(message + " (CI=true: not skipped)")
        pytest.skip(message)


def _port_is_free(port: int) -> bool:
    """A new server can listen on ``port``: SO_REUSEADDR (as servers set it) passes TIME_WAIT
    connections left by the browser but, on Linux, never a socket still listening."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            s.listen()
        except OSError:
            return False
        return True


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_SRC), *filter(None, [env.get("PYTHONPATH")])])
    env["OMP_NUM_THREADS"] = "1"
    return env


def _start(args: list[str], tmp_path: Path) -> subprocess.Popen:
    log = (tmp_path / "viewer.log").open("w")
    return subprocess.Popen(
        [sys.executable, "-m", "z3d.cli.main", "view", *args],
        stdout=log, stderr=subprocess.STDOUT, env=_env(), cwd=tmp_path,
    )  # fmt: skip


def _stop(process: subprocess.Popen, tmp_path: Path) -> int:
    process.send_signal(signal.SIGINT)
    try:
        return process.wait(timeout=45)
    except subprocess.TimeoutExpired:
        process.kill()
        pytest.fail(f"the viewer did not exit on SIGINT; log:\n{(tmp_path / 'viewer.log').read_text()}")


def _moved(cam_from_world: np.ndarray) -> np.ndarray:
    """The camera stepped back 0.3 along its optical axis and yawed 10° about its y axis."""
    a = np.deg2rad(10.0)
    step = np.eye(4)
    step[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    step[2, 3] = 0.3  # the world moves +z in the camera: the camera moves back
    return step @ cam_from_world


def test_view_in_browser_moves_camera_and_predicts(tmp_path, free_port):
    _require_browser()
    from z3d.viewer import browser
    from z3d.viewer.control import wait_until_up

    port, control_port = free_port(), free_port()
    steps, samples = 2, 2
    process = _start(
        ["--port", str(port), "--control-port", str(control_port), "--steps", str(steps),
         "--samples", str(samples), "--out", str(tmp_path / "out")],
        tmp_path,
    )  # fmt: skip
    driver = None
    try:
        client = wait_until_up(control_port, process=process)
        state = client.state()
        assert state["ready"] and state["model_error"] is None, state
        first = client.wait_shown(1, timeout=90)

        driver = browser.open_chromium(state["url"])
        browser.wait_for(lambda: driver.find_elements("css selector", "canvas"), timeout=30, what="canvas")
        panel = browser.wait_for(
            lambda: browser.find_panel_image(driver, "Predicted depth"), timeout=30, what="depth panel"
        )
        browser.wait_for(lambda: client.state()["clients"] >= 1, timeout=30, what="browser connected")
        browser.wait_for(
            lambda: browser.element_pixels(panel).std() > 10, timeout=30, what="depth panel drawn"
        )
        browser.close_notifications(driver)
        shot = browser.wait_for(
            lambda: (lambda px: px if px[:, 320:940].std() > 10 else None)(browser.page_pixels(driver)),
            timeout=30, what="3D view rendered",
        )  # fmt: skip
        assert shot.std() > 20, "the screenshot is blank"
        if os.environ.get("Z3D_VIEWER_SCREENSHOT"):
            driver.save_screenshot(os.environ["Z3D_VIEWER_SCREENSHOT"])
        before = browser.element_pixels(panel)

        # Move the virtual camera through the server API and wait for that prediction.
        pose = _moved(np.asarray(first["cam_from_world"]))
        request_id = client.move(pose)
        shown = client.wait_shown(request_id, timeout=90)
        np.testing.assert_allclose(shown["cam_from_world"], pose, atol=1e-9)
        assert (shown["method"], shown["num_steps"], shown["num_samples"]) == ("Z3D", steps, samples)
        assert shown["panel_sha1"] != first["panel_sha1"]

        # The browser shows the new panel.
        browser.wait_for(
            lambda: (lambda px: px.shape != before.shape or np.abs(px.astype(int) - before).mean() > 1.0)(
                browser.element_pixels(browser.find_panel_image(driver, "Predicted depth"))
            ),
            timeout=30, what="depth panel updated in the browser",
        )  # fmt: skip

        # Exactly that camera: the saved depth equals Z3DPipeline called directly at that pose.
        saved = client.save()
        _check_against_pipeline(Path(saved["prediction"]), Path(saved["camera"]), state, shown, pose)

        # Bad cameras: a message in the viewer, and it keeps serving.
        away = pose.copy()
        away[2, 3] -= 50.0  # the camera 50 units forward along its axis: the whole scene behind it
        assert any("sees none" in w for w in client.wait_shown(client.move(away), timeout=90)["warnings"])
        sheared = pose.copy()
        sheared[0, 1] += 0.5  # not a rotation
        bad_id = client.move(sheared)
        browser.wait_for(
            lambda: (lambda st: st["error"] if st["error_request"] == bad_id else None)(client.state()),
            timeout=30, what="the error of a non-rigid camera",
        )  # fmt: skip
        state = client.state()
        assert state["error_request"] == bad_id and "cam_from_world" in state["error"], state
        assert client.wait_shown(client.snap(0), timeout=90)["gt_camera"] == "view 001"

        # A progress bar while a (longer) prediction runs, none once it is shown.
        # (50 steps x 16 samples: seconds long, so the page shows the bar even on a loaded machine)
        request_id = client.configure(steps=50, samples=16)
        browser.wait_for(lambda: _visible_progress_bars(driver) or None, timeout=90, interval=0.05,
                         what="progress bar while predicting")  # fmt: skip
        assert client.wait_shown(request_id, timeout=120)["num_steps"] == 50
        browser.wait_for(lambda: _visible_progress_bars(driver) == 0, timeout=30, what="progress bar hidden")

        # The method switch: the baselines at the same camera.
        for method in ("Reprojection", "DD"):
            shown = client.wait_shown(client.configure(method=method, steps=steps, samples=2), timeout=90)
            assert shown["method"] == method and shown["gt_camera"] == "view 001"
    finally:
        if driver is not None:
            driver.quit()
        code = _stop(process, tmp_path)
    assert code == 0, (tmp_path / "viewer.log").read_text()
    assert _port_is_free(port) and _port_is_free(control_port)


def _visible_progress_bars(driver) -> int:
    return driver.execute_script(
        "return [...document.querySelectorAll('[role=progressbar]')].filter(e => e.offsetParent !== null).length"
    )


def _check_against_pipeline(pred_dir: Path, camera_json: Path, state: dict, shown: dict, pose) -> None:
    import json

    import torch

    from z3d.cli.predict import read_targets
    from z3d.pipeline import Z3DPipeline
    from z3d.viewer.inputs import default_scene_dir, inputs_from_scene

    inputs = inputs_from_scene(default_scene_dir())
    assert list(inputs.source_views) == state["source_views"]
    pipe = Z3DPipeline.from_pretrained("toy")
    direct = pipe(
        list(inputs.images),
        targets_cam_from_world=torch.as_tensor(pose)[None],
        targets_K=torch.as_tensor(shown["K"], dtype=torch.float64)[None],
        source_cam_from_world=torch.as_tensor(inputs.source_cam_from_world),
        metric_scale=inputs.metric_scale,
        num_steps=shown["num_steps"],
        num_samples=shown["num_samples"],
        seed=shown["seed"],
    )
    manifest = json.loads((pred_dir / "predictions.json").read_text())
    (row,) = manifest["targets"]
    depth = np.load(pred_dir / row["files"]["depth_npy"])
    np.testing.assert_allclose(depth, direct.depth[0].numpy(), rtol=1e-4, atol=1e-4)
    std = np.load(pred_dir / row["files"]["std_npy"])
    np.testing.assert_allclose(std, direct.depth_std[0].numpy(), rtol=1e-3, atol=1e-4)
    assert (pred_dir / row["files"]["depth_png"]).is_file() and (pred_dir / "points.ply").is_file()
    np.testing.assert_allclose(row["cam_from_world"], pose, atol=1e-6)
    # The saved camera is a `z3d predict --targets` file for the same pose and sources.
    targets = read_targets(camera_json, image_names=list(inputs.image_names))
    np.testing.assert_allclose(targets.cam_from_world[0], pose, atol=1e-9)
    np.testing.assert_allclose(targets.source_cam_from_world, inputs.source_cam_from_world)
    assert all((camera_json.parent / "sources" / name).is_file() for name in inputs.image_names)
