"""``Z3DPipeline``: source images + target cameras -> depth at the targets (paper §3.3).

What a call does, in order:

1. Validate every input (shapes, rigid poses, intrinsics, finiteness) before any model work.
2. Preprocess the source images to the backbone's resolution (VGGT's loader rule,
   :func:`z3d.backbones.preprocess.preprocess_images`) and rescale each target's ``K`` by
   the same rule, so depth comes out on the same pixel grid as the sources.
3. Encode the sources alone: patch tokens at every DPT tap (the denoiser's conditioning),
   plus the 3DFM's own source depth and cameras.
4. Resolve the scale (DECISIONS §5): a ``metric_scale`` the caller passes, else metric
   ``source_depth``, else a similarity fit of >= 2 posed source camera centres to the 3DFM's
   predicted ones, else the 3DFM's own units.
5. Sample target tokens ``num_samples`` times (flow matching, ``num_steps`` steps of the
   chosen ``solver``: Euler by default, :mod:`z3d.diffusion.sampling`),
   decode them with the frozen DPT head, return depth in the caller's units, and the
   per-pixel mean and standard deviation across samples. With ``point_estimate=
   "conditional_mean"`` the depth is instead the decoded clean estimate of the sampler's first
   evaluation (σ = 1, the denoiser's E[x0 | sources, pose]), the samples giving the spread.

A saved pipeline is a directory: ``config.json`` (the :class:`~z3d.model.Z3DConfig`, the
preprocessing, free metadata) + ``model.safetensors`` (denoiser + token standardiser) +
``backbone/`` (the frozen 3DFM in z3d's format, :func:`z3d.backbones.checkpoint.save_pretrained`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import torch
from PIL import Image
from torch import nn

from z3d.backbones.checkpoint import load_pretrained, load_state_dict_into, read_state_dict
from z3d.backbones.checkpoint import save_pretrained as save_backbone
from z3d.backbones.preprocess import PreprocessMode, preprocess_images, to_rgb
from z3d.diffusion.sampling import Solver, get_solver
from z3d.geometry.cameras import (
    camera_centers,
    mirror_cam_from_world,
    mirror_intrinsics,
    similarity_fit,
    validate_cam_from_world,
    validate_finite,
    validate_intrinsics,
)
from z3d.geometry.rays import reprojected_depth
from z3d.heads.pixel_maps import error_pixel_inputs
from z3d.model import (
    Z3DConfig,
    Z3DModel,
    Z3DPointEstimate,
    check_point_estimate,
    keep_seen_depth,
    relative_pose12,
    render_target_taps,
)
from z3d.utils.config import config_from_dict, config_to_dict
from z3d.utils.io import CONFIG_NAME, WEIGHTS_NAME, atomic_dir, read_json_object
from z3d.utils.runtime import bf16_supported
from z3d.utils.timing import timed

ScaleSource = Literal["metric_scale", "source_depth", "source_poses", "3dfm"]
Precision = Literal["auto", "no", "bf16"]
BACKBONE_DIR = "backbone"
FORMAT = "z3d-pipeline"
FORMAT_VERSION = 1
# Targets are denoised in consecutive chunks of the trained group size (the stage-2 data's
# num_targets; this when the metadata does not say): a target's depth depends only on its chunk.
DEFAULT_TARGET_GROUP = 4
MAX_RELATIVE_TRANSLATION = 100.0  # target translations, in units of source 0's median depth
FOV_TOLERANCE = 0.05  # relative field-of-view difference a pose12 model tolerates (it ignores K)
ProgressFn = Callable[[int, int], None]


@dataclass(frozen=True, kw_only=True)
class PreprocessConfig:
    """How images are brought to the backbone's resolution (VGGT's loader rule).

    Attributes:
        mode: ``crop`` (width -> ``target_size``, height by aspect, centre-cropped when taller)
            or ``pad`` (long side -> ``target_size``, padded white to a square).
        target_size: pixels; a multiple of the backbone's patch size.
    """

    mode: PreprocessMode = "crop"
    target_size: int = 518


@dataclass(frozen=True, kw_only=True)
class Z3DPrediction:
    """What one pipeline call returns (CPU float32 tensors; OpenCV cameras, K in pixels).

    Attributes:
        depth: z-depth at every target in the caller's units: the mean over samples, or with
            ``point_estimate="conditional_mean"`` the mean over samples of the decoded
            conditional mean (each sample's σ = 1 estimate, corrected by the
            ``Z3DConfig.refiner`` where the model has one); with ``Z3DConfig.mirror_average``,
            averaged with the same estimate of the mirrored world, flipped back (the samples
            and their std stay the unmirrored call's).
        depth_std: per-pixel standard deviation across samples (``num_samples > 1``, else None).
        depth_samples: every sample's depth.
        depth_conf: the DPT head's confidence, averaged over samples.
        targets_K: the targets' intrinsics rescaled to the output grid ``image_size``.
        targets_cam_from_world: the target poses as given.
        source_depth: the 3DFM's depth of the source views, in the caller's units.
        source_depth_conf: its confidence.
        source_cam_from_world: the 3DFM's source cameras (source 0's frame, caller's units).
        source_K: the 3DFM's source intrinsics (integer pixel centres).
        scale: caller units per 3DFM unit (depth in the 3DFM's units times ``scale``).
        scale_source: which input set the scale (DECISIONS §5 order).
        image_size: ``(H, W)`` of every depth map.
        reprojected_depth: the sources' 3DFM depth z-buffered into every target (the
            reprojection baseline's before its hole filling), 0 where no source point landed;
            with ``Z3DConfig.seen_tolerance`` the samples take it where they agree with it.
        depth_error: with a ``Z3DConfig.error_head`` and the conditional mean, its learnt
            expected absolute error ``b · d̂`` per pixel of the (unsnapped, refined) conditional mean
            (caller's units; ``b`` the Laplace scale of the log-depth error,
            :mod:`z3d.heads.error`), averaged over samples' noises and with ``mirror_average``
            over both passes; else None.
        refined: with a ``Z3DConfig.refiner`` and the conditional mean, whether it corrected each
            target (with ``max_view_gap``, those whose landed source depth agrees with the
            decoded one; for any sample's noise and, with ``mirror_average``, in either pass);
            else None.
        error_inputs: only with ``return_error_inputs=True``: what the error head reads, and
            the decoded conditional mean it describes (for training it).

    Shapes:
        depth, depth_std, depth_conf, reprojected_depth [S_tgt, H, W]; depth_samples [N, S_tgt, H, W];
        targets_K [S_tgt, 3, 3]; targets_cam_from_world [S_tgt, 4, 4];
        source_depth, source_depth_conf [S_src, H, W]; source_cam_from_world [S_src, 4, 4];
        source_K [S_src, 3, 3]; depth_error [S_tgt, H, W]; refined [S_tgt] (bool).
    """

    depth: torch.Tensor
    depth_std: torch.Tensor | None
    depth_samples: torch.Tensor
    depth_conf: torch.Tensor
    targets_K: torch.Tensor
    targets_cam_from_world: torch.Tensor
    source_depth: torch.Tensor
    source_depth_conf: torch.Tensor
    source_cam_from_world: torch.Tensor
    source_K: torch.Tensor
    scale: float
    scale_source: ScaleSource
    image_size: tuple[int, int]
    reprojected_depth: torch.Tensor
    depth_error: torch.Tensor | None = None
    refined: torch.Tensor | None = None
    error_inputs: ErrorInputs | None = None


@dataclass(frozen=True, kw_only=True)
class ErrorInputs:
    """What the pixel heads read for each target, from one noise's conditional mean.

    The inputs of :class:`z3d.heads.error.ErrorHead` and :class:`z3d.heads.refine.DepthRefiner`.

    Attributes:
        tokens: the conditional mean's clean target-tap tokens, then (``"rays_render"``) the
            rendered view's, both standardised.
        pixels: :func:`z3d.heads.pixel_maps.error_pixel_inputs` of that conditional mean.
        depth: that conditional mean decoded, unsnapped and unrefined, in the caller's units.

    Shapes:
        tokens 1 or 2 x [S_tgt, P, C]; pixels [S_tgt, 3, H, W]; depth [S_tgt, H, W].
    """

    tokens: list[torch.Tensor]
    pixels: torch.Tensor
    depth: torch.Tensor


# -- preprocessing geometry -------------------------------------------------------------------
def preprocessed_size(
    image_size: tuple[int, int], *, mode: PreprocessMode, target_size: int, patch_size: int
) -> tuple[int, int]:
    """``(H', W')`` that :func:`preprocess_images` gives an image of ``image_size = (W, H)``."""
    return _preprocess_geometry(image_size, mode=mode, target_size=target_size, patch_size=patch_size)[0]


def _preprocess_geometry(
    image_size: tuple[int, int], *, mode: PreprocessMode, target_size: int, patch_size: int
) -> tuple[tuple[int, int], tuple[float, float], tuple[int, int]]:
    """Output size ``(H', W')``, resize factors ``(sx, sy)`` and crop/pad offsets ``(dx, dy)``."""
    width, height = image_size
    if mode == "pad" and width < height:
        new_h, new_w = target_size, round(width * (target_size / height) / patch_size) * patch_size
    else:
        new_w, new_h = target_size, round(height * (target_size / width) / patch_size) * patch_size
    new_w, new_h = max(new_w, patch_size), max(new_h, patch_size)
    sx, sy = new_w / width, new_h / height
    if mode == "pad":
        return (target_size, target_size), (sx, sy), ((target_size - new_w) // 2, (target_size - new_h) // 2)
    if new_h > target_size:
        return (target_size, new_w), (sx, sy), (0, -((new_h - target_size) // 2))
    return (new_h, new_w), (sx, sy), (0, 0)


def preprocess_intrinsics(
    K: torch.Tensor,
    image_size: tuple[int, int],
    *,
    mode: PreprocessMode,
    target_size: int,
    patch_size: int,
) -> tuple[torch.Tensor, tuple[int, int]]:
    """Rescale intrinsics as :func:`preprocess_images` rescales an image of ``image_size``.

    With integer pixel centres a resize by ``s`` maps ``c -> (c + 0.5)·s − 0.5`` and
    ``f -> f·s``; a crop or pad then shifts the principal point.

    Args:
        K: intrinsics in pixels of the original image.
        image_size: the original ``(W, H)``.
        mode: the preprocessing mode.
        target_size: the preprocessing size.
        patch_size: the backbone's patch size.

    Returns:
        ``(K', (H', W'))``.

    Shapes:
        K [..., 3, 3] -> [..., 3, 3].
    """
    (out_h, out_w), (sx, sy), (dx, dy) = _preprocess_geometry(
        image_size, mode=mode, target_size=target_size, patch_size=patch_size
    )
    K = K.clone()
    K[..., 0, :] *= sx  # fx, skew, cx
    K[..., 1, :] *= sy  # fy, cy
    K[..., 0, 2] += 0.5 * sx - 0.5 + dx
    K[..., 1, 2] += 0.5 * sy - 0.5 + dy
    return K, (out_h, out_w)


# -- weights ------------------------------------------------------------------------------------
def _trainable_parts(model: Z3DModel) -> nn.Module:
    parts = {"denoiser": model.denoiser, "standardizer": model.standardizer}
    if model.error_head is not None:
        parts["error_head"] = model.error_head
    if model.refiner is not None:
        parts["refiner"] = model.refiner
    return nn.ModuleDict(parts)


def z3d_state_dict(model: Z3DModel) -> dict[str, torch.Tensor]:
    """The denoiser and standardiser tensors (``denoiser.*``, ``standardizer.*``; ``error_head.*``
    with a ``Z3DConfig.error_head``, ``refiner.*`` with a ``Z3DConfig.refiner``), CPU, contiguous."""
    return {k: v.detach().cpu().contiguous() for k, v in _trainable_parts(model).state_dict().items()}


def load_z3d_weights(model: Z3DModel, path: str | Path) -> None:
    """Strictly load ``denoiser.*`` + ``standardizer.*`` (+ ``error_head.*``, ``refiner.*``) from a
    ``model.safetensors``."""
    load_state_dict_into(_trainable_parts(model), read_state_dict(path), source=str(path))


def read_pipeline_config(
    directory: str | Path, *, backbone_dir: str | Path | None = None
) -> tuple[Z3DConfig, PreprocessConfig, dict[str, Any]]:
    """Read ``config.json`` of a saved pipeline (no weights): ``(config, preprocess, metadata)``.

    Args:
        directory: the pipeline directory.
        backbone_dir: where its backbone is (default ``directory/backbone``).

    Raises:
        FileNotFoundError: the directory, its config, weights or backbone is missing.
        ValueError: the config is malformed (naming the file and field).
    """
    directory = Path(directory)
    backbone_dir = Path(backbone_dir) if backbone_dir is not None else directory / BACKBONE_DIR
    for needed in (directory / CONFIG_NAME, directory / WEIGHTS_NAME, backbone_dir / CONFIG_NAME):
        if not needed.is_file():
            raise FileNotFoundError(f"{needed}: missing (not a saved Z3D pipeline directory?)")
    path = directory / CONFIG_NAME
    payload = read_json_object(path)
    if payload.get("format") != FORMAT:
        raise ValueError(f"{path}: field 'format' must be {FORMAT!r}")
    for key in ("z3d", "preprocess"):
        if key not in payload:
            raise ValueError(f"{path}: missing field {key!r}")
    config = config_from_dict(Z3DConfig, payload["z3d"], where=f"{path}:z3d")
    preprocess = config_from_dict(PreprocessConfig, payload["preprocess"], where=f"{path}:preprocess")
    return config, preprocess, dict(payload.get("metadata") or {})


def set_z3d_options(payload: dict[str, Any], *, where: str = "config.json", **options: Any) -> dict[str, Any]:
    """A pipeline ``config.json`` payload with ``z3d`` fields set, checked as loading checks it.

    For :func:`z3d.zoo.write_bundle`'s ``edit_config`` (``z3d bundle --z3d-fill`` /
    ``--z3d-seen-tolerance`` / ``--z3d-point-estimate`` / ``--z3d-mirror-average``): the inference
    choices made on a trained model (``Z3DConfig.fill``, ``"rendered"`` only with ``rays_render``;
    ``Z3DConfig.seen_tolerance``; ``Z3DConfig.point_estimate``; ``Z3DConfig.mirror_average``).
    """
    if payload.get("format") != FORMAT or not isinstance(payload.get("z3d"), dict):
        raise ValueError(f"{where}: not a Z3D pipeline config (field 'format' must be {FORMAT!r})")
    z3d = {**payload["z3d"], **options}
    try:
        config_from_dict(Z3DConfig, z3d, where=f"{where}:z3d")
    except ValueError as err:
        message = str(err)
        raise ValueError(message if message.startswith(where) else f"{where}: {message}") from None
    return {**payload, "z3d": z3d}


# -- inputs --------------------------------------------------------------------------------------
ImageInput = str | Path | Image.Image


def read_source_images(images: Sequence[ImageInput], *, field: str = "images") -> list[Image.Image]:
    """Open (and fully decode) every source image; all must exist, decode and share one size.

    Raises:
        FileNotFoundError / ValueError: naming ``field[i]`` and the file.
    """
    if len(images) == 0:
        raise ValueError(f"{field}: no source images given")
    pils: list[Image.Image] = []
    labels: list[str] = []
    for idx, item in enumerate(images):
        if isinstance(item, Image.Image):
            pils.append(item)
            labels.append(f"{field}[{idx}]")
            continue
        path = Path(item)
        labels.append(f"{field}[{idx}] ({path})")
        if not path.is_file():
            raise FileNotFoundError(f"{field}[{idx}]: {path}: image file not found")
        try:
            with Image.open(path) as img:
                img.load()
                pils.append(to_rgb(img))  # 16-bit grey by its real range, not clipped white
        except Exception as err:  # PIL raises many types for corrupt files
            raise ValueError(
                f"{field}[{idx}]: {path}: cannot read image ({type(err).__name__}: {err})"
            ) from err
    first = pils[0].size
    for idx, img in enumerate(pils):
        if img.size != first:
            raise ValueError(
                f"{labels[idx]}: size {img.size[0]}x{img.size[1]} differs from {labels[0]} {first[0]}x{first[1]}; "
                "all source images must have the same size"
            )
    return pils


def backbone_patch_size(directory: str | Path) -> int:
    """The patch size of a saved backbone, read from its ``config.json`` (no weights)."""
    from z3d.backbones.checkpoint import read_backbone_config
    from z3d.backbones.registry import get_spec

    arch, config = read_backbone_config(directory)
    try:
        return int(config.aggregator.image_encoder.patch_size)
    except AttributeError:
        with torch.device("meta"):
            return int(get_spec(arch).model_cls(config).patch_size)


# -- the pipeline -------------------------------------------------------------------------------


class Z3DPipeline:
    """Novel depth synthesis with a trained Z3D model.

    Args:
        model: the Z3D model (frozen backbone + denoiser + standardiser).
        preprocess: how images are resized for the backbone.
        mixed_precision: ``auto`` runs the backbone and denoiser in bf16 autocast where the
            device has fast bf16 (:func:`z3d.utils.runtime.bf16_supported`); ``no`` keeps fp32.
            The DPT head always decodes in fp32.
        metadata: free-form provenance saved with the pipeline (e.g. the training config).
    """

    def __init__(
        self,
        model: Z3DModel,
        *,
        preprocess: PreprocessConfig | None = None,
        mixed_precision: Precision = "auto",
        metadata: dict[str, Any] | None = None,
    ) -> None:
        if mixed_precision not in ("auto", "no", "bf16"):
            raise ValueError(f"mixed_precision: {mixed_precision!r} is not one of ('auto', 'no', 'bf16')")
        self.model = model.eval()
        self.preprocess = preprocess or PreprocessConfig()
        if self.preprocess.target_size % model.backbone.patch_size:
            raise ValueError(
                f"preprocess.target_size {self.preprocess.target_size} is not a multiple of the "
                f"backbone's patch size {model.backbone.patch_size}"
            )
        self.mixed_precision = mixed_precision
        self.metadata = dict(metadata or {})

    @property
    def device(self) -> torch.device:
        return self.model.standardizer.mean.device

    @property
    def target_group_size(self) -> int:
        """Targets denoised jointly: the trained ``num_targets`` (metadata), else ``DEFAULT_TARGET_GROUP``."""
        data = ((self.metadata.get("training") or {}).get("config") or {}).get("data") or {}
        value = data.get("num_targets") if isinstance(data, dict) else None
        return (
            value
            if isinstance(value, int) and not isinstance(value, bool) and value >= 1
            else DEFAULT_TARGET_GROUP
        )

    # -- persistence ---------------------------------------------------------------------------
    @classmethod
    def from_pretrained(
        cls,
        directory: str | Path,
        *,
        device: torch.device | str = "cpu",
        mixed_precision: Precision = "auto",
        backbone: nn.Module | None = None,
    ) -> Z3DPipeline:
        """Load a pipeline (all weights loaded strictly).

        Args:
            directory: a directory written by :meth:`save_pretrained`, a member of a model
                bundle (:mod:`z3d.zoo`, sharing the bundle's backbone), or the name of a
                bundled model: ``"toy"`` (the embedded default's Z3D, stage 2).
            device: where the model goes.
            mixed_precision: see :class:`Z3DPipeline`.
            backbone: an already loaded copy of the pipeline's 3DFM to share (its config
                must match; the pipeline's own backbone weights are then not read).
        """
        from z3d.zoo import resolve_pipeline

        directory, backbone_dir = resolve_pipeline(directory)
        config, preprocess, metadata = read_pipeline_config(directory, backbone_dir=backbone_dir)
        if backbone is None:
            backbone = load_pretrained(backbone_dir, device="cpu")
        with torch.random.fork_rng(devices=[]):  # the throwaway random init leaves global RNG alone
            model = Z3DModel(config, backbone)
        load_z3d_weights(model, directory / WEIGHTS_NAME)
        return cls(
            model.to(device), preprocess=preprocess, mixed_precision=mixed_precision, metadata=metadata
        )

    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``config.json``, ``model.safetensors`` and ``backbone/`` atomically."""
        from safetensors.torch import save_file

        directory = Path(directory)
        payload = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "z3d": config_to_dict(self.model.config),
            "preprocess": config_to_dict(self.preprocess),
            "metadata": self.metadata,
        }
        with atomic_dir(directory) as tmp:
            save_file(z3d_state_dict(self.model), str(tmp / WEIGHTS_NAME), metadata={"format": FORMAT})
            (tmp / CONFIG_NAME).write_text(json.dumps(payload, indent=2) + "\n")
            save_backbone(self.model.backbone, tmp / BACKBONE_DIR, arch=self.model.config.backbone_arch)
        return directory

    # -- inputs --------------------------------------------------------------------------------
    def _load_images(
        self, images: Sequence[ImageInput] | torch.Tensor
    ) -> tuple[torch.Tensor, tuple[int, int]]:
        """Preprocessed sources ``[S, 3, H', W']`` and their original ``(W, H)``."""
        patch = self.model.backbone.patch_size
        if isinstance(images, torch.Tensor):
            if images.ndim != 4 or images.shape[1] != 3:
                raise ValueError(f"images: expected a [S, 3, H, W] tensor, got shape {tuple(images.shape)}")
            if images.shape[-1] % patch or images.shape[-2] % patch:
                raise ValueError(
                    f"images: tensor input is used as is; H, W {tuple(images.shape[-2:])} must be "
                    f"multiples of the patch size {patch} (or pass file paths / PIL images)"
                )
            validate_finite(images, field="images")
            return images.float(), (int(images.shape[-1]), int(images.shape[-2]))
        pils = read_source_images(images)
        sizes = [p.size for p in pils]
        pre = self.preprocess
        tensor = preprocess_images(pils, mode=pre.mode, target_size=pre.target_size, patch_size=patch)
        return tensor, sizes[0]

    def _target_intrinsics(
        self,
        targets_K: torch.Tensor,
        sizes: list[tuple[int, int]],
        out_size: tuple[int, int],
        *,
        is_tensor_input: bool,
    ) -> torch.Tensor:
        """Every target's K on the output grid; raises when a target would land on another grid."""
        if is_tensor_input:
            for idx, size in enumerate(sizes):
                if (size[1], size[0]) != out_size:
                    raise ValueError(
                        f"targets_image_size[{idx}]: {size[0]}x{size[1]} must equal the tensor images' "
                        f"{out_size[1]}x{out_size[0]} (tensor input is not resized)"
                    )
            return targets_K.clone()
        pre, patch = self.preprocess, self.model.backbone.patch_size
        out = []
        for idx, size in enumerate(sizes):
            K, grid = preprocess_intrinsics(
                targets_K[idx], size, mode=pre.mode, target_size=pre.target_size, patch_size=patch
            )
            if grid != out_size:
                raise ValueError(
                    f"targets_image_size[{idx}]: a {size[0]}x{size[1]} target preprocesses to "
                    f"{grid[1]}x{grid[0]}, the sources to {out_size[1]}x{out_size[0]}; targets need the "
                    "sources' aspect ratio"
                )
            out.append(K)
        return torch.stack(out)  # [S_tgt, 3, 3]

    # -- scale (DECISIONS §5) -------------------------------------------------------------------
    @staticmethod
    def _resolve_scale(
        *,
        metric_scale: float | None,
        source_depth: torch.Tensor | None,
        source_cam_from_world: torch.Tensor | None,
        pred_cam_from_world: torch.Tensor,
        median_3dfm: float,
    ) -> tuple[float, ScaleSource]:
        """Caller units per 3DFM unit, and which input decided it."""
        if metric_scale is not None:
            return metric_scale / median_3dfm, "metric_scale"
        if source_depth is not None:
            d0 = source_depth[0]
            values = d0[torch.isfinite(d0) & (d0 > 0)]
            if values.numel() == 0:
                raise ValueError("source_depth[0]: no valid (finite, > 0) depth to set the scale")
            return float(values.median()) / median_3dfm, "source_depth"
        if source_cam_from_world is not None and source_cam_from_world.shape[0] >= 2:
            user = camera_centers(source_cam_from_world.double())  # [S_src, 3]
            pred = camera_centers(pred_cam_from_world.double())
            try:
                s, _R, _t = similarity_fit(user, pred)  # pred ≈ s R user + t
            except ValueError:
                s = None  # coincident centres (pure rotation): the fit has no scale
            if s is not None and float(s) > 0:
                return 1.0 / float(s), "source_poses"
        return 1.0, "3dfm"

    # -- the call ----------------------------------------------------------------------------
    def _autocast(self):
        device = self.device
        use_bf16 = self.mixed_precision == "bf16" or (
            self.mixed_precision == "auto" and bf16_supported(device)
        )
        return torch.autocast(device.type, dtype=torch.bfloat16) if use_bf16 else nullcontext()

    @torch.no_grad()
    def __call__(
        self,
        images: Sequence[ImageInput] | torch.Tensor,
        *,
        targets_cam_from_world: torch.Tensor,
        targets_K: torch.Tensor,
        targets_image_size: Sequence[tuple[int, int]] | tuple[int, int] | None = None,
        source_cam_from_world: torch.Tensor | None = None,
        source_depth: torch.Tensor | None = None,
        metric_scale: float | None = None,
        num_steps: int = 50,
        num_samples: int = 1,
        seed: int = 0,
        solver: Solver = "euler",
        target_names: Sequence[str] | None = None,
        progress: ProgressFn | None = None,
        fov_tolerance: float | None = FOV_TOLERANCE,
        point_estimate: Z3DPointEstimate | None = None,
        return_error_inputs: bool = False,
    ) -> Z3DPrediction:
        """Synthesise depth at every target camera.

        Targets are denoised in consecutive chunks of :attr:`target_group_size` (input
        order), each chunk in one joint pass: a target's depth depends only on the poses of
        its chunk, and the noise of target ``i`` only on ``(seed, i)``. Translations beyond
        ``MAX_RELATIVE_TRANSLATION`` source-0 median depths, a target field of view a
        ``pose12`` model cannot honour, and non-finite outputs are errors naming the target.

        Args:
            images: source images (paths or PIL; source 0 first), all of one size; or a
                ``[S_src, 3, H, W]`` tensor in [0, 1] already at the backbone's resolution.
            targets_cam_from_world: target poses (OpenCV, world -> camera). With
                ``source_cam_from_world`` they are in that world; without it they are in
                source 0's camera frame (source 0 = identity) and the 3DFM's units unless a
                ``metric_scale`` / ``source_depth`` is given.
            targets_K: target intrinsics in pixels of ``targets_image_size``.
            targets_image_size: ``(W, H)`` per target (or one for all); default: the sources'.
            source_cam_from_world: optional poses of every source view, same world as the targets.
            source_depth: optional metric depth of the sources (only source 0's median is used).
            metric_scale: optional median z-depth of source 0 in the caller's units.
            num_steps: solver steps (denoiser evaluations: :func:`z3d.diffusion.sampling.solver_nfe`).
            num_samples: independent samples; > 1 also gives the per-pixel std.
            seed: the noise seed (samples are reproducible per seed and device).
            solver: the ODE solver, a name of :data:`z3d.diffusion.sampling.SOLVERS`
                (``euler``, ``heun``, ``unipc``).
            target_names: names used in error messages (default ``targets_cam_from_world[i]``).
            progress: called with ``(targets done, targets)`` after each chunk.
            fov_tolerance: largest relative difference between a target's field of view and
                the sources' (the 3DFM's estimate) when the model's camera conditioning is
                ``pose12`` (it ignores target intrinsics); None skips the check.
            point_estimate: what ``depth`` is (``"samples"`` | ``"conditional_mean"``);
                default the model's ``Z3DConfig.point_estimate``.
            return_error_inputs: also return :class:`ErrorInputs` (the conditional mean's,
                first noise, unmirrored pass), for training an error head.

        Returns:
            A :class:`Z3DPrediction`.

        Shapes:
            targets_cam_from_world [S_tgt, 4, 4], targets_K [S_tgt, 3, 3],
            source_cam_from_world [S_src, 4, 4], source_depth [S_src, H, W].
        """
        tgt_pose, tgt_K, src_pose, src_depth = _validate_call(
            targets_cam_from_world, targets_K, source_cam_from_world, source_depth, metric_scale,
            num_steps=num_steps, num_samples=num_samples, solver=solver,
        )  # fmt: skip
        point_estimate = check_point_estimate(
            self.model.config.point_estimate if point_estimate is None else point_estimate
        )
        if return_error_inputs and point_estimate != "conditional_mean":
            raise ValueError(
                f"return_error_inputs: needs point_estimate 'conditional_mean' (got {point_estimate!r})"
            )
        src_images, orig_size = self._load_images(images)
        num_src = src_images.shape[0]
        if num_src > self.model.config.dit.max_views:
            raise ValueError(
                f"images: {num_src} source views; the model takes at most {self.model.config.dit.max_views} "
                "(DiTConfig.max_views)"
            )
        if src_pose is not None and src_pose.shape[0] != num_src:
            raise ValueError(f"source_cam_from_world: {src_pose.shape[0]} poses for {num_src} source images")
        sizes = _expand_sizes(targets_image_size, orig_size, tgt_pose.shape[0])
        out_size = (int(src_images.shape[-2]), int(src_images.shape[-1]))
        K_out = self._target_intrinsics(
            tgt_K, sizes, out_size, is_tensor_input=isinstance(images, torch.Tensor)
        )  # [S_tgt, 3, 3]
        names = [f"targets_cam_from_world[{i}]" for i in range(tgt_pose.shape[0])]
        if target_names is not None:
            names = [f"{label} ({name!r})" for label, name in zip(names, target_names)]
        pred = self._run(
            src_images, tgt_pose, K_out, src_pose, src_depth, metric_scale,
            num_steps=num_steps, num_samples=num_samples, seed=seed, solver=solver, names=names,
            progress=progress, fov_tolerance=fov_tolerance, point_estimate=point_estimate,
            return_error_inputs=return_error_inputs,
        )  # fmt: skip
        if not self.model.config.mirror_average:
            return pred
        # The same call on the mirrored world (images flipped, cameras mirrored), its point
        # estimate flipped back and averaged in. The conditional mean is the first estimate, so
        # its mirrored pass needs one sample of one step.
        cm = point_estimate == "conditional_mean"
        width = int(src_images.shape[-1])
        with timed("z3d/mirror"):
            mirrored = self._run(
                src_images.flip(-1), mirror_cam_from_world(tgt_pose), mirror_intrinsics(K_out, width),
                None if src_pose is None else mirror_cam_from_world(src_pose),
                None if src_depth is None else src_depth.flip(-1), metric_scale,
                num_steps=1 if cm else num_steps, num_samples=1 if cm else num_samples, seed=seed,
                solver=solver, names=names, fov_tolerance=fov_tolerance, point_estimate=point_estimate,
            )  # fmt: skip
        error = None
        if pred.depth_error is not None and mirrored.depth_error is not None:
            error = 0.5 * (pred.depth_error + mirrored.depth_error.flip(-1))
        refined = pred.refined
        if refined is not None and mirrored.refined is not None:
            refined = refined | mirrored.refined
        return replace(
            pred, depth=0.5 * (pred.depth + mirrored.depth.flip(-1)), depth_error=error, refined=refined
        )

    @torch.no_grad()
    def _pixel_head(
        self,
        name: str,
        tokens: list[torch.Tensor],
        pixels: torch.Tensor,
        depth: torch.Tensor,
        *,
        grid: tuple[int, int],
    ) -> torch.Tensor:
        """A chunk's conditional means ``depth`` times ``exp`` of a pixel head's map: the error head's
        expected |error| ``b · d̂`` (``name="error_head"``) or the refiner's corrected depth
        ``d̂ · exp(δ)`` (``name="refiner"``).

        Shapes:
            tokens 1 or 2 x [N, s, P, C] (standardised), pixels [N, s, 3, H, W], depth [N, s, H, W]
            (the caller's units) -> [N, s, H, W].
        """
        head, device = getattr(self.model, name), self.device
        with timed(f"z3d/{name}"):
            used = [t.to(device) for t in tokens[: head.config.num_token_inputs]]
            if name == "refiner":
                log_map = head(used, pixels.to(device), depth.to(device), grid=grid)  # δ [N, s, H, W]
            else:
                log_map = head(used, pixels.to(device), grid=grid)  # log b [N, s, H, W]
        return log_map.float().cpu().exp() * depth

    def _run(
        self,
        src_images: torch.Tensor,
        tgt_pose: torch.Tensor,
        K_out: torch.Tensor,
        src_pose: torch.Tensor | None,
        src_depth: torch.Tensor | None,
        metric_scale: float | None,
        *,
        num_steps: int,
        num_samples: int,
        seed: int,
        solver: Solver,
        names: list[str],
        progress: ProgressFn | None = None,
        fov_tolerance: float | None = FOV_TOLERANCE,
        point_estimate: Z3DPointEstimate = "samples",
        return_error_inputs: bool = False,
    ) -> Z3DPrediction:
        from z3d.diffusion.sampling import sample_tokens

        model, device = self.model, self.device
        backbone = model.backbone
        with timed("z3d/3dfm_encode"), self._autocast():
            tokens = backbone.encode(src_images[None].to(device))
        with timed("z3d/3dfm_heads"):
            taps = [t.float() for t in tokens.patch_taps()]  # L x [1, S_src, P, C]
            grid = tokens.grid
            cams = backbone.predict_cameras(tokens)
            src_pred = backbone.decode_depth(taps, grid=grid)  # depth in the 3DFM's units
        d0 = src_pred.depth[0, 0]
        median_3dfm = float(d0[torch.isfinite(d0) & (d0 > 0)].median())
        scale, scale_source = self._resolve_scale(
            metric_scale=metric_scale,
            source_depth=src_depth,
            source_cam_from_world=src_pose,
            pred_cam_from_world=cams.cam_from_world[0].cpu(),
            median_3dfm=median_3dfm,
        )
        src0 = src_pose[0] if src_pose is not None else torch.eye(4, dtype=torch.float64)
        pose_scale = torch.tensor([scale * median_3dfm], dtype=torch.float64)  # source 0's median depth
        pose12 = relative_pose12(src0[None], tgt_pose[None], pose_scale)[0]  # [S_tgt, 12]
        _check_translations(pose12, names)
        src_K = cams.K[0].float().cpu().clone()
        src_K[:, :2, 2] -= 0.5  # VGGT's principal point (W/2, H/2) -> integer pixel centres
        conditioning = model.config.dit.camera_conditioning
        if conditioning == "pose12" and fov_tolerance is not None:
            size = (int(src_images.shape[-2]), int(src_images.shape[-1]))
            _check_field_of_view(K_out, src_K, size, names, tolerance=fov_tolerance)
        # Noise is drawn on the CPU so that a seed gives the same samples on every device; one
        # stream in target-major order [S_tgt, N, P, C], so target i's noise depends on (seed, i).
        S_tgt, P, C = tgt_pose.shape[0], grid[0] * grid[1], model.config.dit.in_dim
        gen = torch.Generator().manual_seed(seed)
        reps = [t.expand(num_samples, *t.shape[1:]) for t in taps]  # L x [N, S_src, P, C]
        src_cams = cams.cam_from_world[0].float().cpu().clone()
        src_cams[:, :3, 3] *= scale
        cameras = dict(
            cam_from_world_src=(src_pose if src_pose is not None else src_cams.double())[None],
            K_src=src_K[None], cam_from_world_tgt=tgt_pose[None], K_tgt=K_out[None].float(),
            pose_scale=pose_scale,
        )  # fmt: skip
        rendered = None  # L x [1, S_tgt, P, C]: the rendered targets' tokens ("rays_render")
        if conditioning == "rays_render":
            with timed("z3d/render_targets"):
                rendered = render_target_taps(
                    backbone, src_images[None].to(device), src_pred.depth.float().cpu(), **cameras
                )  # fmt: skip
        tgt_geo, src_geo = model.camera_geometry(
            **cameras, grid=grid, source_depth=src_pred.depth.float().cpu(), source_taps=[t.cpu() for t in taps],
            render_tokens=None if rendered is None else rendered[backbone.target_tap],
        )  # fmt: skip  # [1, S_tgt, P, G_tgt], [1, S_src, P, G_src] (None for pose12)
        src_geo = None if src_geo is None else src_geo.to(device).expand(num_samples, *src_geo.shape[1:])
        src_depth_3dfm = src_pred.depth.float().cpu()  # [1, S_src, H, W]
        reprojected = reprojected_depth(
            src_depth_3dfm / median_3dfm, cameras["K_src"], cameras["cam_from_world_src"], cameras["K_tgt"],
            cameras["cam_from_world_tgt"], translation_scale=1.0 / pose_scale,
        )[0] * float(pose_scale[0])  # fmt: skip  # [S_tgt, H, W], the caller's units
        group, depth_chunks, conf_chunks, mean_chunks = self.target_group_size, [], [], []
        with_mean = point_estimate == "conditional_mean"
        error_head = model.error_head if with_mean else None
        refiner = model.refiner if with_mean else None
        # the pixel heads' inputs (the refiner's and the error head's are the same)
        wants_heads = with_mean and (error_head is not None or refiner is not None or return_error_inputs)
        error_chunks, input_chunks, refined_chunks = [], [], []
        rendered_std = (
            model.standardized_on_cpu(rendered[backbone.target_tap])[0]
            if wants_heads and rendered is not None
            else None
        )  # [S_tgt, P, C]

        def decode(tokens: torch.Tensor, rendered_taps: list[torch.Tensor] | None):
            """Standardised tokens ``[N, s, P, C]`` -> the frozen head's depth and confidence."""
            return model.decode(
                model.standardizer.denormalize(tokens.float()), grid=grid, sources=reps,
                rendered_taps=rendered_taps,
            )  # fmt: skip

        for start in range(0, S_tgt, group):
            stop = min(start + group, S_tgt)
            noise = torch.randn(stop - start, num_samples, P, C, generator=gen).transpose(
                0, 1
            )  # [N, s, P, C]
            with timed("z3d/sampling"), self._autocast():
                sampled = sample_tokens(
                    model.denoiser,
                    sources=reps,
                    pose12=pose12[start:stop].to(device)[None].expand(num_samples, -1, -1),
                    grid=grid,
                    config=model.config.flow,
                    noise=noise.contiguous().to(device),
                    num_steps=num_steps,
                    solver=solver,
                    target_geometry=(
                        None
                        if tgt_geo is None
                        else tgt_geo[:, start:stop].to(device).expand(num_samples, -1, -1, -1)
                    ),
                    source_geometry=src_geo,
                    return_first_estimate=with_mean,
                )
            x0, x0_mean = sampled if with_mean else (sampled, None)  # [N, s, P, C] each
            rendered_chunk = None if rendered is None else [t[:, start:stop] for t in rendered]
            with timed("z3d/dpt_decode"):
                decoded = decode(x0, rendered_chunk)
                depth_chunks.append(decoded.depth.float().cpu() * scale)  # [N, s, H, W]
                conf_chunks.append(decoded.conf.float().cpu())
                if with_mean:
                    decoded_mean = decode(x0_mean, rendered_chunk)
                    mean_chunks.append(decoded_mean.depth.float().cpu() * scale)
            if wants_heads:
                tokens = [x0_mean.float().cpu()]  # [N, s, P, C]
                if rendered_std is not None:
                    tokens.append(rendered_std[start:stop].expand_as(tokens[0]))
                pixels = error_pixel_inputs(
                    mean_chunks[-1], decoded_mean.conf.float().cpu(), reprojected[start:stop]
                )  # [N, s, 3, H, W]
                if return_error_inputs:
                    input_chunks.append(([t[0] for t in tokens], pixels[0], mean_chunks[-1][0]))
                if refiner is not None:
                    mean_chunks[-1] = self._pixel_head("refiner", tokens, pixels, mean_chunks[-1], grid=grid)
                    refined_chunks.append(refiner.corrects(pixels).cpu())  # [N, s]
                if error_head is not None:
                    error_chunks.append(
                        self._pixel_head("error_head", tokens, pixels, mean_chunks[-1], grid=grid)
                    )
            finite = torch.isfinite(depth_chunks[-1]).flatten(2).all(dim=2).all(dim=0)  # [s]
            if with_mean:
                finite &= torch.isfinite(mean_chunks[-1]).flatten(2).all(dim=2).all(dim=0)
            for offset in range(stop - start):
                if not bool(finite[offset]):
                    raise ValueError(
                        f"{names[start + offset]}: the model produced non-finite depth for this target "
                        "(check its pose and intrinsics)"
                    )
            if progress is not None:
                progress(stop, S_tgt)
        samples = torch.cat(depth_chunks, dim=1)  # [N, S_tgt, H, W]
        conf = torch.cat(conf_chunks, dim=1)  # [N, S_tgt, H, W]
        tolerance = model.config.seen_tolerance

        def snap(depth: torch.Tensor) -> torch.Tensor:  # [N, S_tgt, H, W]
            return depth if tolerance is None else keep_seen_depth(depth, reprojected, tolerance)

        samples = snap(samples)
        means = snap(torch.cat(mean_chunks, dim=1)) if with_mean else samples  # [N, S_tgt, H, W]
        error_inputs = None
        if return_error_inputs:
            error_inputs = ErrorInputs(
                tokens=[torch.cat(parts, dim=0) for parts in zip(*(c[0] for c in input_chunks))],
                pixels=torch.cat([c[1] for c in input_chunks]),
                depth=torch.cat([c[2] for c in input_chunks]),
            )  # fmt: skip
        return Z3DPrediction(
            depth=means.mean(dim=0),
            depth_std=samples.std(dim=0, correction=0) if num_samples > 1 else None,
            depth_samples=samples,
            depth_conf=conf.mean(dim=0),
            targets_K=K_out.float(),
            targets_cam_from_world=tgt_pose.float(),
            source_depth=src_depth_3dfm[0] * scale,
            source_depth_conf=src_pred.conf[0].float().cpu(),
            source_cam_from_world=src_cams,
            source_K=src_K,
            scale=float(scale),
            scale_source=scale_source,
            image_size=(int(samples.shape[-2]), int(samples.shape[-1])),
            reprojected_depth=reprojected,
            depth_error=torch.cat(error_chunks, dim=1).mean(dim=0) if error_chunks else None,
            refined=torch.cat(refined_chunks, dim=1).any(dim=0) if refined_chunks else None,
            error_inputs=error_inputs,
        )


def _check_translations(pose12: torch.Tensor, names: list[str]) -> None:
    """Refuse a target whose distance to source 0 is far beyond the scene's scale.

    Shapes:
        pose12 [S_tgt, 12] (translations already divided by source 0's median depth).
    """
    distance = pose12.double().reshape(-1, 3, 4)[:, :, 3].norm(dim=-1)  # [S_tgt]
    for idx, value in enumerate(distance.tolist()):
        if not value <= MAX_RELATIVE_TRANSLATION:  # also catches NaN / inf
            raise ValueError(
                f"{names[idx]}: translation is {value:.3g} times source 0's median depth from source 0 "
                f"(limit {MAX_RELATIVE_TRANSLATION:g}); check the pose's units and the scale"
            )


def _field_of_view(K: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Horizontal and vertical field of view in radians ``[..., 2]`` of ``K`` on an ``(H, W)`` grid."""
    H, W = size
    fx, fy = K[..., 0, 0].double(), K[..., 1, 1].double()
    return torch.stack([2 * torch.atan(W / (2 * fx)), 2 * torch.atan(H / (2 * fy))], dim=-1)


def _check_field_of_view(
    targets_K: torch.Tensor,
    source_K: torch.Tensor,
    size: tuple[int, int],
    names: list[str],
    *,
    tolerance: float = FOV_TOLERANCE,
) -> None:
    """A ``pose12`` model ignores target intrinsics: refuse a target FoV it would not honour.

    Shapes:
        targets_K [S_tgt, 3, 3], source_K [S_src, 3, 3] (both on the output grid ``size``).
    """
    import math

    reference = _field_of_view(source_K, size).mean(dim=0)  # [2]
    for idx, fov in enumerate(_field_of_view(targets_K, size)):
        rel = ((fov - reference).abs() / reference).max()
        if not float(rel) <= tolerance:
            got, want = (math.degrees(v) for v in (float(fov[0]), float(reference[0])))
            raise ValueError(
                f"{names[idx].replace('cam_from_world', 'K')}: field of view {got:.1f} deg differs from the sources' "
                f"{want:.1f} deg (the 3DFM's estimate) by more than {tolerance:.0%}; this model's "
                "camera conditioning (pose12) ignores target intrinsics, so it would predict depth for the "
                "sources' field of view"
            )


def _as_tensor(x: Any, field: str) -> torch.Tensor:
    try:
        return torch.as_tensor(x, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{field}: not a numeric array ({err})") from err


def _validate_call(
    targets_cam_from_world: Any,
    targets_K: Any,
    source_cam_from_world: Any,
    source_depth: Any,
    metric_scale: float | None,
    *,
    num_steps: int,
    num_samples: int,
    solver: str,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Check every non-image input; returns them as float64 tensors (depth float32)."""
    tgt_pose = _as_tensor(targets_cam_from_world, "targets_cam_from_world")
    tgt_K = _as_tensor(targets_K, "targets_K")
    if tgt_pose.ndim != 3 or tuple(tgt_pose.shape[1:]) != (4, 4) or tgt_pose.shape[0] < 1:
        raise ValueError(f"targets_cam_from_world: expected [S_tgt, 4, 4], got {tuple(tgt_pose.shape)}")
    if tuple(tgt_K.shape) != (tgt_pose.shape[0], 3, 3):
        raise ValueError(
            f"targets_K: expected [{tgt_pose.shape[0]}, 3, 3] (one per target pose), got {tuple(tgt_K.shape)}"
        )
    validate_cam_from_world(tgt_pose, field="targets_cam_from_world")
    validate_intrinsics(tgt_K, field="targets_K")
    src_pose = None
    if source_cam_from_world is not None:
        src_pose = _as_tensor(source_cam_from_world, "source_cam_from_world")
        if src_pose.ndim != 3 or tuple(src_pose.shape[1:]) != (4, 4):
            raise ValueError(f"source_cam_from_world: expected [S_src, 4, 4], got {tuple(src_pose.shape)}")
        validate_cam_from_world(src_pose, field="source_cam_from_world")
    src_depth = None
    if source_depth is not None:
        src_depth = torch.as_tensor(source_depth, dtype=torch.float32)
        if src_depth.ndim != 3:
            raise ValueError(f"source_depth: expected [S_src, H, W], got {tuple(src_depth.shape)}")
    if metric_scale is not None and not (float(metric_scale) > 0 and float(metric_scale) < float("inf")):
        raise ValueError(f"metric_scale: must be a finite positive number, got {metric_scale}")
    if num_steps < 1 or num_samples < 1:
        raise ValueError(f"num_steps, num_samples: must be >= 1, got {num_steps}, {num_samples}")
    get_solver(solver)  # an unknown name fails before any model work
    return tgt_pose, tgt_K, src_pose, src_depth


def _expand_sizes(
    sizes: Sequence[tuple[int, int]] | tuple[int, int] | None, default: tuple[int, int], count: int
) -> list[tuple[int, int]]:
    if sizes is None:
        return [default] * count
    if len(sizes) == 2 and all(isinstance(v, int) for v in sizes):
        return [(int(sizes[0]), int(sizes[1]))] * count  # type: ignore[arg-type]
    out = [(int(w), int(h)) for w, h in sizes]  # type: ignore[misc]
    if len(out) != count:
        raise ValueError(f"targets_image_size: {len(out)} sizes for {count} targets")
    for idx, (w, h) in enumerate(out):
        if w < 1 or h < 1:
            raise ValueError(f"targets_image_size[{idx}]: width and height must be >= 1, got {w}x{h}")
    return out
