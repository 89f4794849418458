"""The viewer app in-process with a stub model: the gizmo's release, saving without clobbering, stop."""

from __future__ import annotations

import socket
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from z3d.geometry import validate_cam_from_world
from z3d.viewer.conventions import viser_from_cam_from_world
from z3d.viewer.engine import ViewerPrediction
from z3d.viewer.inputs import default_scene_dir, inputs_from_scene

pytest.importorskip("viser", reason="the viewer needs viser (pip install z3d[viewer])")


class _StubModels:
    """Depth 2 everywhere, instantly; records the requests."""

    method_names = ("Z3D",)
    checkpoint = "stub"

    def __init__(self) -> None:
        self.requests = []
        self.hold = None  # a threading.Event to wait for before answering, if set
        self.with_error = False  # answer with an error head's expected |error| too

    def predict(self, request):
        self.requests.append(request)
        validate_cam_from_world(request.cam_from_world)  # raises on a non-rigid camera, as the pipeline does
        if self.hold is not None:
            self.hold.wait(10)
        depth = np.full((8, 8), 2.0, np.float32)
        return ViewerPrediction(
            request=request, depth=depth, depth_std=0.1 * depth, K=np.eye(3), points=np.zeros((1, 3), np.float32),
            record=None, run_s=0.0, depth_error=0.2 * depth if self.with_error else None,
        )  # fmt: skip

    def context(self):
        return SimpleNamespace(points=np.zeros((1, 3), np.float32), colors=np.zeros((1, 3), np.uint8))


def _wait_shown(app, request_id: int) -> dict:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        shown = app.state()["shown"]
        if shown and shown["request_id"] == request_id:
            return shown
        time.sleep(0.02)
    raise TimeoutError(request_id)


@pytest.fixture
def app(tmp_path):
    from z3d.viewer.app import ViewerApp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    written = []

    def save(directory, pred, name):
        (directory / f"{name}.txt").write_text("x")
        written.append(name)

    viewer = ViewerApp(
        inputs_from_scene(default_scene_dir()), models=_StubModels(), port=port, out_dir=tmp_path / "out",
        save_prediction=save,
    )  # fmt: skip
    yield viewer
    viewer.stop()
    assert not viewer.worker._thread.is_alive()


def test_gizmo_release_predicts_at_the_gizmo_pose(app):
    first = _wait_shown(app, 1)
    np.testing.assert_allclose(first["cam_from_world"], app.inputs.cameras[0].cam_from_world, atol=1e-9)
    target = app.inputs.cameras[3].cam_from_world
    app.gizmo.wxyz, app.gizmo.position = viser_from_cam_from_world(target)  # as a drag leaves it
    app._on_gizmo(SimpleNamespace(phase="update"))  # still dragging: nothing yet
    assert app.state()["latest_request"] == 1
    app._on_gizmo(SimpleNamespace(phase="end"))
    shown = _wait_shown(app, 2)
    np.testing.assert_allclose(shown["cam_from_world"], target, atol=1e-9)
    assert shown["gt_camera"] == app.inputs.cameras[3].name  # on a GT camera: the GT panel is shown


def test_saves_never_overwrite(app):
    _wait_shown(app, 1)
    cams = [app.save_camera(), app.save_camera()]
    preds = [app.save_prediction(), app.save_prediction()]
    assert [p.name for p in cams] == ["camera_001.json", "camera_002.json"]
    assert [p.name for p in preds] == ["prediction_001", "prediction_002"]
    assert all((p / "virtual_001.txt").is_file() for p in preds)
    with pytest.raises(ValueError, match="method"):
        app.configure(method="LVSM")


def test_an_error_names_its_request(app):
    """The error state names the request it belongs to, so a later request never inherits it."""
    _wait_shown(app, 1)
    sheared = app.inputs.cameras[0].cam_from_world.copy()
    sheared[0, 1] += 0.5  # not a rotation: the stub raises, as the pipeline does
    app.models.hold = release = threading.Event()
    bad_id = app.move_camera(sheared)
    deadline = time.monotonic() + 10
    while app.state()["error_request"] != bad_id and time.monotonic() < deadline:
        time.sleep(0.02)
    assert app.state()["error_request"] == bad_id and "rotation" in app.state()["error"]
    good_id = app.snap_to_camera(0)  # held in predict: the old error is still the state's
    state = app.state()
    assert state["latest_request"] == good_id and state["error_request"] == bad_id
    release.set()
    shown = _wait_shown(app, good_id)
    assert shown["gt_camera"] == app.inputs.cameras[0].name
    assert app.state()["error"] is None and app.state()["error_request"] is None


def test_the_expected_error_panel_shows_only_with_an_error_head(app):
    _wait_shown(app, 1)
    assert not app.error_panel.visible  # the stub's first answer has no expected error
    app.models.with_error = True
    app.gizmo.wxyz, app.gizmo.position = viser_from_cam_from_world(app.inputs.cameras[2].cam_from_world)
    app._on_gizmo(SimpleNamespace(phase="end"))
    _wait_shown(app, 2)
    assert app.error_panel.visible
