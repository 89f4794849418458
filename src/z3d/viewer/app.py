"""The viser scene and GUI of ``z3d view``.

Scene (world = the cameras' world; viser poses via :mod:`z3d.viewer.conventions`):

- ``/sources/<i>``: the source cameras as frusta carrying their images;
- ``/sources/points``: the sources' 3DFM point cloud in its RGB;
- ``/cameras/<name>``: cameras to snap to (ground truth where the scene has depth), grey;
- ``/virtual``: a transform gizmo holding the virtual camera's frustum (orange); releasing it
  asks for a prediction;
- ``/prediction/points``: the predicted depth lifted into the world, in one distinct colour.

GUI: method / steps / samples, snapping (to a listed camera or to the browser's view), a
progress bar and status line, the depth and uncertainty panels (and the ground truth when the
virtual camera sits on a camera that has it), save buttons.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from z3d.viewer.conventions import (
    K_from_vertical_fov,
    cam_from_world_from_viser,
    up_direction,
    vertical_fov,
    viser_from_cam_from_world,
)
from z3d.viewer.engine import (
    DEFAULT_NUM_STEPS,
    MAX_NUM_STEPS,
    PredictionWorker,
    ViewerModels,
    ViewerPrediction,
    ViewRequest,
)
from z3d.viewer.inputs import NamedCamera, ViewerInputs
from z3d.viewer.panels import map_panel

__all__ = ["PREDICTION_COLOR", "PredictionSaver", "ViewerApp"]

PREDICTION_COLOR = (255, 110, 0)  # the predicted points and the virtual camera: orange
_SOURCE_COLOR = (30, 90, 200)
_CAMERA_COLOR = (150, 150, 150)
_MAX_SAMPLES = 16

# (directory, prediction, target name) -> writes the files of ``z3d predict`` into ``directory``
PredictionSaver = Callable[[Path, ViewerPrediction, str], None]


def _next_free(out: Path, stem: str, suffix: str = "") -> Path:
    """``out/stem_001suffix``, the first number not taken (nothing is ever overwritten)."""
    k = 1
    while (out / f"{stem}_{k:03d}{suffix}").exists():
        k += 1
    return out / f"{stem}_{k:03d}{suffix}"


class ViewerApp:
    """One running viewer: a viser server, its scene and GUI, and the prediction worker.

    Args:
        inputs: the scene.
        models: the loaded methods, or None when the checkpoint did not load.
        model_error: why it did not (shown in the viewer).
        host, port: where viser serves.
        num_samples: Z3D samples (the uncertainty is their per-pixel std).
        num_steps: Euler steps to start with.
        seed: the noise seed (the same camera always gives the same prediction).
        out_dir: where the save buttons write (new files only).
        save_prediction: writes a prediction's files (the CLI passes ``z3d predict``'s writers).
    """

    def __init__(
        self,
        inputs: ViewerInputs,
        *,
        models: ViewerModels | None,
        model_error: str | None = None,
        host: str = "127.0.0.1",
        port: int = 8080,
        num_samples: int = 4,
        num_steps: int = DEFAULT_NUM_STEPS,
        seed: int = 0,
        out_dir: Path = Path("z3d_view"),
        save_prediction: PredictionSaver | None = None,
    ) -> None:
        import viser

        self.inputs, self.models, self.model_error = inputs, models, model_error
        self.seed, self.out_dir, self._save_prediction = seed, Path(out_dir), save_prediction
        self._lock = threading.Lock()
        self._next_id = 0
        self._running: int | None = None
        self._shown: dict[str, Any] | None = None
        self._last: ViewerPrediction | None = None
        self._error: str | None = model_error
        self._error_request: int | None = None  # the request whose error ``_error`` is
        self._has_source_points = False
        self._nodes: dict[str, Any] = {}  # scene nodes the checkboxes toggle
        self._configuring = False
        self._K = np.asarray(inputs.cameras[0].K, dtype=np.float64)
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.url = f"http://{host}:{self.server.get_port()}/"
        self._scale = float(inputs.metric_scale or 1.0)
        self._build_scene()
        self._build_gui(num_samples=num_samples, num_steps=num_steps)
        self.worker: PredictionWorker | None = None
        if models is not None:
            self.worker = PredictionWorker(
                models.predict, on_start=self._on_start, on_done=self._on_done, on_error=self._on_error
            )
            self.submit(inputs.cameras[0].cam_from_world)

    # -- scene ---------------------------------------------------------------------------------
    def _frustum(self, name: str, cam_from_world: np.ndarray, K: np.ndarray, **kwargs):
        W, H = self.inputs.image_size
        wxyz, position = viser_from_cam_from_world(cam_from_world)
        return self.server.scene.add_camera_frustum(
            name, fov=vertical_fov(K, H), aspect=W / H, scale=0.12 * self._scale,
            thickness=0.006 * self._scale, wxyz=wxyz, position=position, **kwargs,
        )  # fmt: skip

    def _build_scene(self) -> None:
        inputs, scene = self.inputs, self.server.scene
        poses = [c.cam_from_world for c in inputs.cameras]
        if inputs.source_cam_from_world is not None:
            poses = [*inputs.source_cam_from_world, *poses]
        scene.set_up_direction(tuple(float(v) for v in up_direction(np.stack(poses))))
        if inputs.source_cam_from_world is not None:
            self._add_source_frusta(inputs.source_cam_from_world, inputs.source_K)
        for idx, cam in enumerate(inputs.cameras):
            self._frustum(f"/cameras/{idx:03d}", cam.cam_from_world, cam.K, color=_CAMERA_COLOR)
        wxyz, position = viser_from_cam_from_world(inputs.cameras[0].cam_from_world)
        self.gizmo = scene.add_transform_controls(
            "/virtual", scale=0.5 * self._scale, wxyz=wxyz, position=position
        )
        self.virtual_frustum = self._frustum_at_gizmo()

        self.gizmo.on_update(self._on_gizmo)

        # Frame the scene from behind and above the first camera.
        world_from_cam = np.linalg.inv(inputs.cameras[0].cam_from_world)
        back = world_from_cam[:3, 3] - 1.5 * self._scale * world_from_cam[:3, 2]
        self.server.initial_camera.position = tuple(
            float(v) for v in back + 0.8 * self._scale * up_direction(np.stack(poses))
        )
        self.server.initial_camera.look_at = tuple(float(v) for v in world_from_cam[:3, 3])

    def _add_source_frusta(self, poses: np.ndarray, Ks: np.ndarray | None) -> None:
        W, H = self.inputs.image_size
        for idx, pose in enumerate(poses):
            K = Ks[idx] if Ks is not None else K_from_vertical_fov(1.0, width=W, height=H)
            image = np.asarray(self.inputs.images[idx].convert("RGB"))
            self._frustum(f"/sources/{idx}", pose, K, color=_SOURCE_COLOR, image=image)

    def _frustum_at_gizmo(self):
        W, H = self.inputs.image_size
        return self.server.scene.add_camera_frustum(
            "/virtual/frustum", fov=vertical_fov(self._K, H), aspect=W / H, scale=0.15 * self._scale,
            thickness=0.01 * self._scale, color=PREDICTION_COLOR,
        )  # fmt: skip

    def _on_gizmo(self, event) -> None:
        if event.phase == "end":  # "camera released": the drag is over
            self.submit(self._gizmo_cam_from_world(), released_at=time.perf_counter())

    def _gizmo_cam_from_world(self) -> np.ndarray:
        wxyz = np.asarray(self.gizmo.wxyz, dtype=np.float64)
        wxyz = wxyz / max(float(np.linalg.norm(wxyz)), 1e-12)  # a unit quaternion: a rotation
        return cam_from_world_from_viser(wxyz, np.asarray(self.gizmo.position))

    def _place_gizmo(self, cam_from_world: np.ndarray, K: np.ndarray | None) -> None:
        wxyz, position = viser_from_cam_from_world(cam_from_world)
        self.gizmo.wxyz, self.gizmo.position = wxyz, position
        if K is not None and not np.allclose(K, self._K):
            self._K = np.asarray(K, dtype=np.float64)
            self.virtual_frustum.fov = vertical_fov(self._K, self.inputs.image_size[1])

    # -- GUI -------------------------------------------------------------------------------------
    def _build_gui(self, *, num_samples: int, num_steps: int) -> None:
        gui, inputs = self.server.gui, self.inputs
        model = self.models.checkpoint if self.models is not None else "(not loaded)"
        gui.add_markdown(f"**z3d view** · {inputs.name} · model `{model}`")
        methods = self.models.method_names if self.models is not None else ("Z3D",)
        self.method = gui.add_dropdown("Method", methods, initial_value=methods[0])
        self.steps = gui.add_slider("Steps", min=1, max=MAX_NUM_STEPS, step=1, initial_value=num_steps)
        self.samples = gui.add_slider(
            "Samples", min=1, max=max(_MAX_SAMPLES, num_samples), step=1, initial_value=num_samples
        )
        for handle in (self.method, self.steps, self.samples):
            handle.on_update(self._on_setting)
        names = [c.name + (" (GT)" if c.has_gt else "") for c in inputs.cameras]
        self.camera_choice = gui.add_dropdown("Camera", names, initial_value=names[0])
        snap = gui.add_button("Snap to camera")
        snap_view = gui.add_button("Snap to my view")
        snap.on_click(lambda _event: self.snap_to_camera(names.index(self.camera_choice.value)))

        @snap_view.on_click
        def _(event) -> None:
            if event.client is None:
                return
            # The browser's pose only: Z3D and DD are conditioned on the relative pose, and their
            # targets share the sources' intrinsics in training, so the virtual camera keeps its K.
            cam = event.client.camera
            pose = cam_from_world_from_viser(np.asarray(cam.wxyz), np.asarray(cam.position))
            self._place_gizmo(pose, None)
            self.submit(pose, released_at=time.perf_counter())

        self.progress = gui.add_progress_bar(100.0, visible=False, animated=True)  # striped: running
        self.status = gui.add_markdown(
            self._error_text(self.model_error) if self.model_error else "starting…"
        )
        self._build_panels()
        self.show_sources = gui.add_checkbox("Show source points", initial_value=True)
        self.show_pred = gui.add_checkbox("Show predicted points", initial_value=True)
        self.show_sources.on_update(lambda _e: self._set_visible("/sources/points", self.show_sources.value))
        self.show_pred.on_update(lambda _e: self._set_visible("/prediction/points", self.show_pred.value))
        save_pred = gui.add_button("Save prediction")
        save_cam = gui.add_button("Save camera")
        self.saved = gui.add_markdown("")
        save_pred.on_click(lambda _e: self._report_save(self.save_prediction))
        save_cam.on_click(lambda _e: self._report_save(self.save_camera))

    def _build_panels(self) -> None:
        """The image panels, in their own window docked left of the 3D view."""
        gui = self.server.gui
        blank = np.full((8, 8, 3), 255, dtype=np.uint8)
        self.image_window = gui.add_panel()
        with self.image_window.add_tab("Depth"):
            self.depth_panel = gui.add_image(blank, label="Predicted depth", format="png")
            self.std_panel = gui.add_image(blank, label="Uncertainty (std over samples)", format="png")
            self.error_panel = gui.add_image(
                blank, label="Expected |error| (the error head)", format="png", visible=False
            )
            self.gt_panel = gui.add_image(blank, label="Ground truth", format="png", visible=False)
        self.image_window.dock_left()
        self.image_window.set_width(300)

    def _set_visible(self, name: str, visible: bool) -> None:
        handle = self._nodes.get(name)
        if handle is not None:
            handle.visible = visible

    @staticmethod
    def _error_text(message: str) -> str:
        return f"**Error:** {message}"

    # -- requests --------------------------------------------------------------------------------
    def submit(
        self, cam_from_world: np.ndarray, *, K: np.ndarray | None = None, released_at: float | None = None
    ) -> int:
        """Ask for a prediction at ``cam_from_world`` (and ``K``, default: the virtual camera's).

        Returns:
            The request id (0 when no model is loaded).
        """
        if self.worker is None:
            return 0
        with self._lock:
            self._next_id += 1
            request = ViewRequest(
                request_id=self._next_id,
                method=str(self.method.value),
                cam_from_world=np.asarray(cam_from_world, dtype=np.float64),
                K=np.asarray(self._K if K is None else K, dtype=np.float64),
                num_steps=int(self.steps.value),
                num_samples=int(self.samples.value),
                seed=self.seed,
                submitted_at=time.perf_counter() if released_at is None else released_at,
            )
        self.worker.submit(request)
        return request.request_id

    def move_camera(self, cam_from_world: np.ndarray, *, K: np.ndarray | None = None) -> int:
        """Move the virtual camera (server side, as a script would) and predict there.

        A pose that is not a rigid transform is still submitted (its request reports the error)
        but never placed on the gizmo, so a later request (a snap, a setting) reads a valid pose.
        """
        from z3d.geometry import validate_cam_from_world

        released_at = time.perf_counter()
        T = np.asarray(cam_from_world, dtype=np.float64)
        try:
            validate_cam_from_world(T)
        except ValueError:
            pass  # the worker's pipeline call reports it, naming the field
        else:
            self._place_gizmo(T, K)
        return self.submit(cam_from_world, K=K, released_at=released_at)

    def configure(
        self, *, method: str | None = None, steps: int | None = None, samples: int | None = None
    ) -> int:
        """Set the GUI's method / steps / samples (as a user would) and predict with them."""
        if method is not None and method not in self.method.options:
            raise ValueError(f"method: {method!r} is not one of {tuple(self.method.options)}")
        for value, handle, top in (
            (steps, self.steps, MAX_NUM_STEPS),
            (samples, self.samples, self.samples.max),
        ):
            if value is not None and not 1 <= int(value) <= top:
                raise ValueError(f"{handle.label.lower()}: {value} is not in [1, {top}]")
        self._configuring = True  # viser runs update callbacks synchronously: one request, not three
        try:
            if method is not None:
                self.method.value = method
            if steps is not None:
                self.steps.value = int(steps)
            if samples is not None:
                self.samples.value = int(samples)
        finally:
            self._configuring = False
        return self.submit(self._gizmo_cam_from_world(), released_at=time.perf_counter())

    def _on_setting(self, _event) -> None:
        if not self._configuring:
            self.submit(self._gizmo_cam_from_world(), released_at=time.perf_counter())

    def snap_to_camera(self, idx: int) -> int:
        cam = self.inputs.cameras[idx]
        return self.move_camera(cam.cam_from_world, K=cam.K)

    def _on_start(self, request: ViewRequest) -> None:
        with self._lock:
            self._running = request.request_id
        self.progress.visible = True
        self.status.content = (
            f"running {request.method} ({request.num_samples} samples, {request.num_steps} steps)…"
        )

    def _on_error(self, request: ViewRequest, err: BaseException) -> None:
        message = f"{type(err).__name__}: {err}" if not isinstance(err, ValueError) else str(err)
        with self._lock:
            self._running, self._error, self._error_request = None, message, request.request_id
        self.progress.visible = False
        self.status.content = self._error_text(message)

    def _gt_camera(self, request: ViewRequest) -> NamedCamera | None:
        for cam in self.inputs.cameras:
            if (
                cam.has_gt
                and np.allclose(cam.cam_from_world, request.cam_from_world, atol=1e-6)
                and np.allclose(cam.K, request.K, atol=1e-6)
            ):
                return cam
        return None

    def _on_done(self, pred: ViewerPrediction) -> None:
        request, units = pred.request, self.inputs.units
        if not self._has_source_points and self.models is not None:
            self._add_source_points()
        depth_img, (lo, hi) = map_panel(pred.depth, cmap="turbo", units=units)
        self.depth_panel.image = depth_img
        valid = np.isfinite(pred.depth) & (pred.depth > 0)
        if pred.depth_std is not None:
            std_img, _ = map_panel(pred.depth_std, cmap="viridis", vmin=0.0, units=units, valid=valid)
            self.std_panel.image = std_img
            self.std_panel.visible = True
        else:
            self.std_panel.visible = False  # one sample: no spread to show
        if pred.depth_error is not None:
            error_img, _ = map_panel(pred.depth_error, cmap="viridis", vmin=0.0, units=units, valid=valid)
            self.error_panel.image = error_img
        self.error_panel.visible = pred.depth_error is not None  # a model without an error head, a baseline
        gt = self._gt_camera(request)
        metrics = ""
        if gt is not None:
            gt_img, _ = map_panel(gt.depth, cmap="turbo", vmin=lo, vmax=hi, units=units)
            self.gt_panel.image = gt_img
            self.gt_panel.visible = True
            if gt.depth.shape == pred.depth.shape:  # else the GT is on another pixel grid: no metric
                ok = (gt.depth > 0) & np.isfinite(pred.depth) & (pred.depth > 0)
                if ok.any():
                    absrel = float(np.mean(np.abs(pred.depth[ok] - gt.depth[ok]) / gt.depth[ok]))
                    metrics = f" · AbsRel vs GT {absrel:.3f} (unaligned)"
        else:
            self.gt_panel.visible = False
        node = self.server.scene.add_point_cloud(
            "/prediction/points", pred.points, colors=PREDICTION_COLOR, point_size=0.005 * self._scale,
            visible=bool(self.show_pred.value),
        )  # fmt: skip
        self._nodes["/prediction/points"] = node
        shown_at = time.perf_counter()
        latency = shown_at - request.submitted_at
        warn = "".join(f"\n\n⚠ {w}" for w in pred.warnings)
        self.status.content = (
            f"{request.method}: {request.num_samples} samples × {request.num_steps} steps, "
            f"{latency:.2f} s{metrics}{warn}"
        )
        self.progress.visible = False
        with self._lock:
            self._running, self._error, self._error_request, self._last = None, None, None, pred
            self._shown = {
                "request_id": request.request_id,
                "method": request.method,
                "cam_from_world": request.cam_from_world.tolist(),
                "K": request.K.tolist(),
                "num_steps": request.num_steps,
                "num_samples": request.num_samples,
                "seed": request.seed,
                "run_s": pred.run_s,
                "latency_s": latency,
                "released_epoch": time.time() - latency,  # wall clock, to compare with a browser's
                "panel_sha1": hashlib.sha1(depth_img.tobytes()).hexdigest(),
                "depth_median": float(np.median(pred.depth[pred.depth > 0]))
                if (pred.depth > 0).any()
                else None,
                "gt_camera": None if gt is None else gt.name,
                "warnings": list(pred.warnings),
            }

    def _add_source_points(self) -> None:
        assert self.models is not None
        ctx = self.models.context()
        if self.inputs.source_cam_from_world is None:  # place the sources where the 3DFM put them
            self._add_source_frusta(ctx.cam_from_world.double().numpy(), None)
        node = self.server.scene.add_point_cloud(
            "/sources/points", ctx.points, colors=ctx.colors, point_size=0.007 * self._scale,
            visible=bool(self.show_sources.value),
        )  # fmt: skip
        self._nodes["/sources/points"] = node
        self._has_source_points = True

    # -- saving ------------------------------------------------------------------------------------
    def _report_save(self, save: Callable[[], Path]) -> None:
        try:
            path = save()
        except (ValueError, OSError) as err:
            self.saved.content = self._error_text(str(err))
            return
        self.saved.content = f"saved `{path}`"

    def save_prediction(self) -> Path:
        """Write the shown prediction with ``z3d predict``'s writers into a new ``prediction_NNN/``."""
        from z3d.utils.io import atomic_dir

        with self._lock:
            pred = self._last
        if pred is None:
            raise ValueError("save prediction: no prediction is shown yet")
        if self._save_prediction is None:
            raise ValueError("save prediction: this viewer was started without a writer")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        directory = _next_free(self.out_dir, "prediction")
        with atomic_dir(directory) as tmp:
            self._save_prediction(tmp, pred, f"virtual_{pred.request.request_id:03d}")
        return directory

    def save_camera(self) -> Path:
        """Write the virtual camera as a ``z3d predict --targets`` JSON, ``camera_NNN.json`` (new file).

        With a scene directory the source images are written once beside it (``sources/``,
        never overwritten) so that ``z3d predict --images sources/*.png --targets camera_NNN.json``
        reproduces the viewer's Z3D prediction.
        """
        W, H = self.inputs.image_size
        inputs = self.inputs
        self.out_dir.mkdir(parents=True, exist_ok=True)
        pose = self._gizmo_cam_from_world()
        doc: dict[str, Any] = {
            "targets": [
                {
                    "name": "virtual",
                    "cam_from_world": pose.tolist(),
                    "K": self._K.tolist(),
                    "width": W,
                    "height": H,
                }
            ]
        }
        if inputs.source_cam_from_world is not None:
            doc["sources"] = [
                {"image": name, "cam_from_world": T.tolist()}
                for name, T in zip(inputs.image_names, inputs.source_cam_from_world)
            ]
        if inputs.metric_scale is not None:
            doc["metric_scale"] = inputs.metric_scale
        if inputs.scene_dir is not None:
            sources = self.out_dir / "sources"
            sources.mkdir(exist_ok=True)
            for name, image in zip(inputs.image_names, inputs.images):
                if not (sources / name).exists():
                    image.save(sources / name)
        path = _next_free(self.out_dir, "camera", ".json")
        with path.open("x") as f:  # "x": never replaces a file that appeared meanwhile
            f.write(json.dumps(doc, indent=2) + "\n")
        return path

    # -- state / lifecycle -------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """What the viewer shows now (the control endpoint's ``GET /state``)."""
        with self._lock:
            return {
                "url": self.url,
                "ready": self.models is not None,
                "model_error": self.model_error,
                "methods": list(self.models.method_names) if self.models is not None else [],
                "latest_request": self._next_id,
                "running": self._running,
                "error": self._error,
                "error_request": self._error_request,
                "shown": self._shown,
                "superseded": self.worker.num_superseded if self.worker is not None else 0,
                "source_views": list(self.inputs.source_views) if self.inputs.source_views else None,
                "cameras": [c.name for c in self.inputs.cameras],
                "clients": len(self.server.get_clients()),
            }

    def stop(self) -> None:
        """Stop the worker (after its running prediction) and the server."""
        if self.worker is not None:
            self.worker.stop()
        self.server.stop()
