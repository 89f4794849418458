"""Predictions for the virtual camera, off the UI thread.

:class:`ViewerModels` loads the methods of a checkpoint once (the evaluation's loader,
:func:`z3d.eval.loading.build_methods`, so one backbone is shared) and predicts depth at one
camera with any of them. :class:`PredictionWorker` runs those predictions on its own thread:
a new request replaces the one waiting, and a result whose request was superseded while it
ran is dropped, so the viewer always converges on the newest camera with at most one
prediction running and one waiting.

Cameras are OpenCV ``cam_from_world`` (world -> camera); ``K`` is in pixels of the source
images (integer pixel centres); depth comes back on the model's grid (``image_size``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from z3d.viewer.inputs import ViewerInputs

__all__ = [
    "DEFAULT_NUM_STEPS",
    "PredictionWorker",
    "SourceContext",
    "ViewRequest",
    "ViewerModels",
    "ViewerPrediction",
    "camera_warnings",
]

# Euler steps the viewer starts with: few, for interactive latency on a CPU (the steps slider
# goes up to MAX_NUM_STEPS). One named constant, so that the solver/steps study can move it:
# 4 Euler steps are the fewest within 3 % of 50 on AbsRel and gradient W1 (docs/sampling.md).
DEFAULT_NUM_STEPS = 4
MAX_NUM_STEPS = 50
_MAX_SOURCE_POINTS = 60_000


@dataclass(frozen=True, kw_only=True)
class ViewRequest:
    """One prediction the viewer asks for.

    Shapes:
        cam_from_world [4, 4] (OpenCV, world -> camera); K [3, 3] (pixels of the source images).
    """

    request_id: int
    method: str
    cam_from_world: np.ndarray
    K: np.ndarray
    num_steps: int
    num_samples: int
    seed: int
    submitted_at: float  # time.perf_counter() when the camera was released


@dataclass(frozen=True, kw_only=True)
class SourceContext:
    """What every method shares about the sources, computed once by a Z3D call.

    Attributes:
        prediction: that Z3D call's output (source depth, the 3DFM's cameras, the scale).
        images: the sources at the model's resolution.
        K: the sources' intrinsics on that grid (the given ones rescaled, else the 3DFM's).
        cam_from_world: the sources' poses (the given ones, else the 3DFM's in source 0's frame).
        points, colors: the sources' 3DFM points in the world and their RGB.
        scale: source 0's median 3DFM depth in the caller's units (the baselines' scale).

    Shapes:
        images [S_src, 3, H, W]; K [S_src, 3, 3]; cam_from_world [S_src, 4, 4];
        points [N, 3] float32; colors [N, 3] uint8.
    """

    prediction: object  # z3d.pipeline.Z3DPrediction
    images: torch.Tensor
    K: torch.Tensor
    cam_from_world: torch.Tensor
    points: np.ndarray
    colors: np.ndarray
    scale: float


@dataclass(frozen=True, kw_only=True)
class ViewerPrediction:
    """One finished prediction at the virtual camera.

    ``record`` is a :class:`~z3d.pipeline.Z3DPrediction` with one target (for the baselines it
    is assembled from their depth and the shared source context), which is what the writers
    of ``z3d predict`` take.

    ``depth_error`` is the error head's expected |error| (Z3D with one, else None).

    Shapes:
        depth, depth_std, depth_error [H, W] float32; K [3, 3] on the output grid; points [N, 3] world.
    """

    request: ViewRequest
    depth: np.ndarray
    depth_std: np.ndarray | None
    K: np.ndarray
    points: np.ndarray
    record: object
    run_s: float
    warnings: tuple[str, ...] = ()
    depth_error: np.ndarray | None = None


def camera_warnings(
    points: np.ndarray,
    cam_from_world: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    *,
    scale: float,
) -> tuple[str, ...]:
    """Why a camera may be a bad query: it sees no source point, or sits inside the geometry.

    Args:
        points: the sources' points in the world.
        cam_from_world: the camera (OpenCV).
        K: its intrinsics on ``image_size``.
        image_size: ``(H, W)``.
        scale: a typical scene depth (source 0's median), for "too close".

    Shapes:
        points [N, 3]; cam_from_world [4, 4]; K [3, 3].
    """
    if len(points) == 0:
        return ()
    p_cam = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]  # [N, 3]
    z = p_cam[:, 2]
    front = z > 1e-6
    uv = p_cam[front, :2] / z[front, None] @ K[:2, :2].T + K[:2, 2]  # [N_front, 2]
    H, W = image_size
    inside = (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5)
    seen = z[front][inside]
    if seen.size < max(10, 0.002 * len(points)):
        return (
            "the virtual camera sees none of the sources' points: it looks away from the scene or is behind it",
        )
    near = float(np.median(seen))
    if near < 0.1 * scale:  # half of what it sees is within a tenth of the sources' typical depth
        return (
            f"the virtual camera is inside or against geometry (half of what it sees is nearer than {near:.3g})",
        )
    return ()


class ViewerModels:
    """The methods of one checkpoint, loaded once, predicting depth at a single camera.

    Args:
        checkpoint: a model bundle (directory or the name ``toy``: Z3D, DD and reprojection)
            or a Z3D pipeline directory (Z3D and reprojection).
        inputs: the viewer's sources (they choose the 1→1 / 2→4 stage of a bundle).
        device: torch device.

    Raises:
        Whatever loading raises (missing files, malformed configs, weights that do not fit).
    """

    def __init__(self, checkpoint: str | Path, inputs: ViewerInputs, *, device: str = "cpu") -> None:
        from z3d.eval.loading import build_methods, method_sources
        from z3d.eval.methods import DD, REPROJECTION, Z3D

        protocol = "2to4" if inputs.num_sources >= 2 else "1to1"
        sources = method_sources(checkpoint, protocol=protocol)
        names = (Z3D, REPROJECTION) + ((DD,) if sources.dd is not None else ())
        methods, backbone = build_methods(sources, names=names, device=device)
        by_name = {m.name: m for m in methods}
        self.inputs = inputs
        self.pipeline = by_name[Z3D].pipeline  # type: ignore[attr-defined]
        self.dd_model = by_name[DD].model if DD in by_name else None  # type: ignore[attr-defined]
        self.backbone = backbone
        self.method_names: tuple[str, ...] = (Z3D, REPROJECTION) + ((DD,) if DD in by_name else ())
        self.checkpoint = str(checkpoint)
        self._context: SourceContext | None = None

    # -- geometry on the model's grid ---------------------------------------------------------
    def output_K(self, K: np.ndarray) -> tuple[torch.Tensor, tuple[int, int]]:
        """``K`` (pixels of the source images) on the model's output grid, and that grid ``(H, W)``."""
        from z3d.pipeline import preprocess_intrinsics

        pre = self.pipeline.preprocess
        return preprocess_intrinsics(
            torch.as_tensor(np.asarray(K, dtype=np.float64)), self.inputs.image_size,
            mode=pre.mode, target_size=pre.target_size, patch_size=self.backbone.patch_size,
        )  # fmt: skip

    def z3d_call(
        self, cam_from_world: np.ndarray, K: np.ndarray, *, num_steps: int, num_samples: int, seed: int
    ):
        """The pipeline at one camera, exactly as a user would call it (returns a ``Z3DPrediction``)."""
        inputs = self.inputs
        src_pose = inputs.source_cam_from_world
        return self.pipeline(
            list(inputs.images),
            targets_cam_from_world=torch.as_tensor(np.asarray(cam_from_world, dtype=np.float64))[None],
            targets_K=torch.as_tensor(np.asarray(K, dtype=np.float64))[None],
            targets_image_size=inputs.image_size,
            source_cam_from_world=None if src_pose is None else torch.as_tensor(src_pose),
            metric_scale=inputs.metric_scale,
            num_steps=num_steps,
            num_samples=num_samples,
            seed=seed,
        )

    def context(self, prediction=None) -> SourceContext:
        """The shared source context, from ``prediction`` (a Z3D output) or a 1-step Z3D call."""
        if self._context is not None:
            return self._context
        if prediction is None:
            cam = self.inputs.cameras[0]
            prediction = self.z3d_call(cam.cam_from_world, cam.K, num_steps=1, num_samples=1, seed=0)
        self._context = self._build_context(prediction)
        return self._context

    def _build_context(self, prediction) -> SourceContext:
        from z3d.backbones.preprocess import preprocess_images
        from z3d.geometry.cameras import invert_rigid
        from z3d.geometry.projection import unproject_depth

        inputs, pre = self.inputs, self.pipeline.preprocess
        images = preprocess_images(
            list(inputs.images),
            mode=pre.mode,
            target_size=pre.target_size,
            patch_size=self.backbone.patch_size,
        )  # [S_src, 3, H, W]
        if inputs.source_K is not None:
            K = torch.stack([self.output_K(k)[0] for k in inputs.source_K]).float()  # [S_src, 3, 3]
        else:
            K = prediction.source_K.float()
        if inputs.source_cam_from_world is not None:
            poses = torch.as_tensor(inputs.source_cam_from_world).float()
        else:
            poses = prediction.source_cam_from_world.float()
        depth = prediction.source_depth  # [S_src, H, W], caller's units
        points, colors = [], []
        for idx in range(depth.shape[0]):
            world = unproject_depth(
                depth[idx].double(), K[idx].double(), world_from_cam=invert_rigid(poses[idx].double())
            )  # [H, W, 3]
            valid = torch.isfinite(depth[idx]) & (depth[idx] > 0)
            points.append(world[valid].float().numpy())
            colors.append((images[idx].permute(1, 2, 0)[valid] * 255).round().to(torch.uint8).numpy())
        pts, cols = np.concatenate(points), np.concatenate(colors)
        if len(pts) > _MAX_SOURCE_POINTS:  # a fixed stride keeps the cloud deterministic
            keep = np.linspace(0, len(pts) - 1, _MAX_SOURCE_POINTS).astype(np.int64)
            pts, cols = pts[keep], cols[keep]
        d0 = depth[0][torch.isfinite(depth[0]) & (depth[0] > 0)]
        return SourceContext(
            prediction=prediction, images=images, K=K, cam_from_world=poses, points=pts, colors=cols,
            scale=float(d0.median()) if d0.numel() else 1.0,
        )  # fmt: skip

    # -- one prediction ------------------------------------------------------------------------
    def predict(self, request: ViewRequest) -> ViewerPrediction:
        """Depth at ``request``'s camera with its method (validation errors are ValueErrors)."""
        from z3d.eval.methods import DD, REPROJECTION, Z3D

        if request.method not in self.method_names:
            raise ValueError(f"method: {request.method!r} is not one of {self.method_names}")
        start = time.perf_counter()
        pose = np.asarray(request.cam_from_world, dtype=np.float64)
        if request.method == Z3D:
            record = self.z3d_call(
                pose,
                request.K,
                num_steps=request.num_steps,
                num_samples=request.num_samples,
                seed=request.seed,
            )
            ctx = self.context(record)
        else:
            ctx = self.context()
            K_out, _grid = self.output_K(request.K)
            _validate_pose(pose, request.K)
            if request.method == REPROJECTION:
                depth = self._reproject(ctx, pose, K_out)[None]  # [1, 1, H, W]
            elif request.method == DD:
                depth = self._dd(ctx, pose, K_out, request)  # [N, 1, H, W]
            else:  # pragma: no cover - method_names guards this
                raise ValueError(request.method)
            record = _record(ctx, depth, pose, K_out)
        depth_np = record.depth[0].numpy().astype(np.float32)
        std = None if record.depth_std is None else record.depth_std[0].numpy().astype(np.float32)
        error = None if record.depth_error is None else record.depth_error[0].numpy().astype(np.float32)
        K_grid = record.targets_K[0].numpy().astype(np.float64)
        points = _lift(depth_np, K_grid, pose)
        warnings = camera_warnings(ctx.points, pose, K_grid, record.image_size, scale=ctx.scale)
        return ViewerPrediction(
            request=request, depth=depth_np, depth_std=std, K=K_grid, points=points, record=record,
            run_s=time.perf_counter() - start, warnings=warnings, depth_error=error,
        )  # fmt: skip

    def _reproject(self, ctx: SourceContext, pose: np.ndarray, K_out: torch.Tensor) -> torch.Tensor:
        from z3d.baselines.reprojection import reproject_to_targets

        out = reproject_to_targets(
            ctx.prediction.source_depth.double(), ctx.K.double(), ctx.cam_from_world.double(),
            K_out[None].double(), torch.as_tensor(pose)[None],
        )  # fmt: skip
        return out.depth.float()  # [1, H, W]

    def _dd(
        self, ctx: SourceContext, pose: np.ndarray, K_out: torch.Tensor, request: ViewRequest
    ) -> torch.Tensor:
        from z3d.data.sample import Views, Z3DSample
        from z3d.eval.methods import DepthDiffusionMethod

        S, _, H, W = ctx.images.shape

        def views(images: torch.Tensor, K: torch.Tensor, poses: torch.Tensor) -> Views:
            n = images.shape[0]
            return Views(
                images=images, depth=torch.zeros(n, H, W), valid=torch.zeros(n, H, W, dtype=torch.bool),
                K=K.float(), cam_from_world=poses.float(),
            )  # fmt: skip

        sample = Z3DSample(
            sources=views(ctx.images, ctx.K, ctx.cam_from_world),
            targets=views(torch.zeros(1, 3, H, W), K_out[None], torch.as_tensor(pose)[None]),
        )
        method = DepthDiffusionMethod(
            self.dd_model, num_steps=request.num_steps, num_samples=request.num_samples
        )
        out = method.predict(sample, scale=ctx.scale, seed=request.seed)
        return out.samples if out.samples is not None else out.depth[None]  # [N, 1, H, W]


def _validate_pose(pose: np.ndarray, K: np.ndarray) -> None:
    from z3d.geometry.cameras import validate_cam_from_world, validate_intrinsics

    validate_cam_from_world(torch.as_tensor(pose), field="cam_from_world")
    validate_intrinsics(torch.as_tensor(np.asarray(K, dtype=np.float64)), field="K")


def _record(ctx: SourceContext, samples: torch.Tensor, pose: np.ndarray, K_out: torch.Tensor):
    """A one-target ``Z3DPrediction`` of a baseline's samples ``[N, 1, H, W]``."""
    base = ctx.prediction
    samples = samples.float()
    return replace(
        base,
        depth=samples.mean(dim=0),
        depth_std=samples.std(dim=0, correction=0) if samples.shape[0] > 1 else None,
        depth_samples=samples,
        depth_conf=torch.ones_like(samples[0]),
        targets_K=K_out[None].float(),
        targets_cam_from_world=torch.as_tensor(pose)[None].float(),
    )


def _lift(depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """World points of the valid pixels of a depth map. Shapes: depth [H, W] -> [N, 3] float32."""
    from z3d.geometry.cameras import invert_rigid
    from z3d.geometry.projection import unproject_depth

    world = unproject_depth(
        torch.from_numpy(depth).double(),
        torch.as_tensor(K).double(),
        world_from_cam=invert_rigid(torch.as_tensor(cam_from_world).double()),
    ).numpy()  # [H, W, 3]
    valid = np.isfinite(depth) & (depth > 0)
    return world[valid].astype(np.float32)


class PredictionWorker:
    """Runs predictions on one background thread; the newest request wins.

    Args:
        predict: makes a prediction for a request (runs on the worker thread).
        on_start: called on the worker thread when a request starts.
        on_done: called with a finished prediction that is still the newest request.
        on_error: called with the request and the exception when a prediction fails.
    """

    def __init__(
        self,
        predict: Callable[[ViewRequest], ViewerPrediction],
        *,
        on_start: Callable[[ViewRequest], None],
        on_done: Callable[[ViewerPrediction], None],
        on_error: Callable[[ViewRequest, BaseException], None],
    ) -> None:
        self._predict, self._on_start, self._on_done, self._on_error = predict, on_start, on_done, on_error
        self._cond = threading.Condition()
        self._pending: ViewRequest | None = None
        self._latest_id = 0
        self._stopping = False
        self.num_superseded = 0
        self._thread = threading.Thread(target=self._loop, name="z3d-view-predict")
        self._thread.start()

    @property
    def latest_id(self) -> int:
        with self._cond:
            return self._latest_id

    def submit(self, request: ViewRequest) -> None:
        """Queue ``request``, replacing any request still waiting."""
        with self._cond:
            if self._pending is not None:
                self.num_superseded += 1
            self._pending = request
            self._latest_id = max(self._latest_id, request.request_id)
            self._cond.notify()

    def _loop(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return
                request, self._pending = self._pending, None
            try:
                self._on_start(request)
                prediction = self._predict(request)
                if request.request_id != self.latest_id:
                    with self._cond:
                        self.num_superseded += 1
                    continue
                self._on_done(prediction)
            except Exception as err:  # report any failure in the viewer, keep serving
                if request.request_id == self.latest_id:
                    self._on_error(request, err)

    def stop(self, timeout: float = 30.0) -> None:
        """Stop after the running prediction (if any); waiting requests are dropped."""
        with self._cond:
            self._stopping = True
            self._pending = None
            self._cond.notify()
        self._thread.join(timeout)
