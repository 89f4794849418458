"""The prediction worker (newest request wins, errors reported), camera checks, panels, inputs."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from z3d.viewer.engine import PredictionWorker, ViewerPrediction, ViewRequest, camera_warnings
from z3d.viewer.inputs import default_scene_dir, inputs_from_scene
from z3d.viewer.panels import map_panel


def _request(idx: int) -> ViewRequest:
    return ViewRequest(
        request_id=idx, method="Z3D", cam_from_world=np.eye(4), K=np.eye(3), num_steps=1, num_samples=1,
        seed=0, submitted_at=time.perf_counter(),
    )  # fmt: skip


def _fake(request: ViewRequest) -> ViewerPrediction:
    time.sleep(0.2)
    if request.method == "boom":
        raise ValueError("cam_from_world: boom")
    return ViewerPrediction(
        request=request, depth=np.ones((2, 2), np.float32), depth_std=None, K=np.eye(3),
        points=np.zeros((0, 3), np.float32), record=None, run_s=0.2,
    )  # fmt: skip


def test_worker_newest_request_wins():
    done, started, errors = [], [], []
    finished = threading.Event()

    def on_done(pred):
        done.append(pred.request.request_id)
        if pred.request.request_id == 4:
            finished.set()

    worker = PredictionWorker(_fake, on_start=lambda r: started.append(r.request_id), on_done=on_done,
                              on_error=lambda r, e: errors.append(e))  # fmt: skip
    try:
        for idx in range(1, 5):  # 1 starts; 2 and 3 are replaced while it runs; 1's result is stale
            worker.submit(_request(idx))
            time.sleep(0.01)
        assert finished.wait(10)
    finally:
        worker.stop()
    assert done == [4] and started == [1, 4] and not errors
    assert worker.num_superseded == 3  # 2, 3 replaced while waiting; 1 dropped when it finished
    assert not worker._thread.is_alive()


def test_worker_reports_errors_and_keeps_going():
    errors, done = [], []
    ok = threading.Event()
    worker = PredictionWorker(_fake, on_start=lambda r: None,
                              on_done=lambda p: (done.append(p.request.request_id), ok.set()),
                              on_error=lambda r, e: errors.append(str(e)))  # fmt: skip
    try:
        worker.submit(ViewRequest(**{**_request(1).__dict__, "method": "boom"}))
        time.sleep(0.5)
        worker.submit(_request(2))
        assert ok.wait(10)
    finally:
        worker.stop()
    assert errors == ["cam_from_world: boom"] and done == [2]


def test_camera_warnings():
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, size=(2000, 3)) + [0, 0, 3]  # a cloud 2..4 in front of the origin
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 31.5], [0, 0, 1]])
    assert camera_warnings(points, np.eye(4), K, (64, 64), scale=3.0) == ()
    behind = np.diag([-1.0, 1.0, -1.0, 1.0])  # turned around (a rotation by 180° about y)
    assert "sees none" in camera_warnings(points, behind, K, (64, 64), scale=3.0)[0]
    shell = rng.normal(size=(40000, 3))
    shell = 0.1 * shell / np.linalg.norm(shell, axis=1, keepdims=True)  # a closed box of radius 0.1
    assert "inside" in camera_warnings(np.concatenate([points, shell]), np.eye(4), K, (64, 64), scale=3.0)[0]


def test_map_panel():
    depth = np.linspace(1, 2, 28 * 28, dtype=np.float32).reshape(28, 28)
    depth[0, 0] = 0.0  # invalid
    image, (lo, hi) = map_panel(depth, units="m")
    k = 256 // 28 + 1
    assert image.dtype == np.uint8 and image.shape == (28 * k + 26, 28 * k, 3)
    assert (image[:k, :k] == 0).all()  # invalid pixel black
    assert 1.0 < lo < hi < 2.0
    _, (lo2, hi2) = map_panel(depth, vmin=0.5, vmax=3.0)
    assert (lo2, hi2) == (0.5, 3.0)


def test_inputs_from_bundled_scene():
    inputs = inputs_from_scene(default_scene_dir())
    assert inputs.num_sources == 2 and inputs.source_views == (0, 6)  # the first 2to4 sequence
    assert inputs.cameras[0].name == "view 001" and all(c.has_gt for c in inputs.cameras)
    assert len(inputs.cameras) == 10 and inputs.metric_scale > 0


def test_inputs_raise(tmp_path):
    with pytest.raises(FileNotFoundError, match="scene.json"):
        inputs_from_scene(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="--sources"):
        inputs_from_scene(default_scene_dir(), source_views=[0, 99])


def test_worker_survives_a_failing_display():
    errors, shown = [], []
    ok = threading.Event()

    def on_done(pred):
        if pred.request.request_id == 1:
            raise RuntimeError("display failed")
        shown.append(pred.request.request_id)
        ok.set()

    worker = PredictionWorker(
        _fake, on_start=lambda r: None, on_done=on_done, on_error=lambda r, e: errors.append(str(e))
    )
    try:
        worker.submit(_request(1))
        time.sleep(0.5)
        worker.submit(_request(2))
        assert ok.wait(10)
    finally:
        worker.stop()
    assert errors == ["display failed"] and shown == [2]
