"""VGGT: aggregator + camera / depth / point heads, key-compatible with the official checkpoint.

``VGGT`` only composes the aggregator and heads (as the official model does). Which
aggregator layers feed the DPT heads is ``VGGTConfig.out_indices`` (validated here, read by
everyone else); which of those taps Z3D diffuses is ``target_tap`` (DECISIONS §1).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import nn

from z3d.backbones.aggregator import Aggregator, AggregatorConfig
from z3d.backbones.base import (
    BackboneTokens,
    CameraPrediction,
    DepthPrediction,
    TokenLayout,
    build_model,
    camera_prediction,
    check_taps_and_heads,
    scaled_vggt_taps,
)
from z3d.backbones.image_encoder import DinoV2Config
from z3d.heads.camera import CameraHead, CameraHeadConfig
from z3d.heads.dpt import DPTHead, DPTHeadConfig
from z3d.utils.shapes import check_shapes


def _default_point_head() -> DPTHeadConfig:
    return DPTHeadConfig(output_dim=4, activation="inv_log")


@dataclass(frozen=True, kw_only=True)
class VGGTConfig:
    """The whole VGGT model (defaults: VGGT-1B).

    Attributes:
        aggregator: the alternating-attention trunk (DINOv2 included).
        out_indices: the aggregator layers the DPT heads read (the "taps").
        target_tap: position in ``out_indices`` of the tap Z3D diffuses (layer 17 for VGGT-1B).
        depth_head / point_head / camera_head: None leaves that head out.
    """

    aggregator: AggregatorConfig = AggregatorConfig()
    out_indices: tuple[int, ...] = (4, 11, 17, 23)
    target_tap: int = 2
    depth_head: DPTHeadConfig | None = DPTHeadConfig()
    point_head: DPTHeadConfig | None = field(default_factory=_default_point_head)
    camera_head: CameraHeadConfig | None = CameraHeadConfig()

    def __post_init__(self) -> None:
        check_taps_and_heads(
            "VGGTConfig",
            self.aggregator,
            self.out_indices,
            self.target_tap,
            dpt_heads={"depth_head": self.depth_head, "point_head": self.point_head},
            camera_head=self.camera_head,
        )


@dataclass(frozen=True)
class VGGTOutput:
    """Everything ``VGGT.forward`` predicts; heads left out give None.

    Shapes: pose_enc B S 9; pose_enc_list L B S 9; depth, depth_conf B S H W;
    world_points B S H W 3; world_points_conf B S H W.
    """

    tokens: BackboneTokens
    pose_enc: torch.Tensor | None
    pose_enc_list: tuple[torch.Tensor, ...] | None
    depth: torch.Tensor | None
    depth_conf: torch.Tensor | None
    world_points: torch.Tensor | None
    world_points_conf: torch.Tensor | None


class VGGTHeads:
    """The head passes VGGT and WorldMirror share (mixed into both, after :class:`TokenLayout`).

    The camera head reads the camera token of ``tokens.special_tokens`` and refines its pose
    encoding over iterations; every DPT head reads the patch tokens of all taps, in fp32.
    """

    def predict_cameras(self, tokens: BackboneTokens) -> CameraPrediction:
        """Cameras of every frame from the camera token (the camera head's last iteration)."""
        if self.camera_head is None:
            raise ValueError(
                f"{type(self).__name__}.predict_cameras: this model was built without a camera head"
            )
        pose_enc = self.camera_head(tokens.special_tokens[:, :, 0].float())[-1]  # [B, S, 9]
        return camera_prediction(pose_enc, tokens.image_size)

    def _head_outputs(self, tokens: BackboneTokens, **extra_heads: DPTHead | None) -> dict[str, Any]:
        """Every head's prediction, as the fields of the model's output (None for a head left out).

        ``pose_enc`` / ``pose_enc_list`` (the last and every camera iteration), ``depth`` /
        ``depth_conf``, ``world_points`` / ``world_points_conf``, and ``name`` / ``name_conf``
        for each of ``extra_heads``.
        """
        patch_taps = [t.float() for t in tokens.patch_taps()]  # heads run in fp32
        pose_enc_list = None
        if self.camera_head is not None:
            pose_enc_list = tuple(self.camera_head(tokens.special_tokens[:, :, 0].float()))
        fields: dict[str, Any] = {
            "pose_enc": pose_enc_list[-1] if pose_enc_list else None,
            "pose_enc_list": pose_enc_list,
        }
        heads = {"depth": self.depth_head, "world_points": self.point_head, **extra_heads}
        for name, head in heads.items():
            pred, conf = head(patch_taps, grid=tokens.grid) if head is not None else (None, None)
            fields[name], fields[f"{name}_conf"] = pred, conf
        if fields["depth"] is not None:
            fields["depth"] = fields["depth"][..., 0]
        return fields


class VGGT(VGGTHeads, TokenLayout, nn.Module):
    """VGGT (Wang et al. 2025), our implementation; implements :class:`TokenBackbone`.

    Args:
        config: the model configuration.
    """

    def __init__(self, config: VGGTConfig):
        super().__init__()
        self.config = config
        self.aggregator = Aggregator(config.aggregator)
        self.camera_head = CameraHead(config.camera_head) if config.camera_head else None
        self.depth_head = DPTHead(config.depth_head) if config.depth_head else None
        self.point_head = DPTHead(config.point_head) if config.point_head else None

    def encode(self, images: torch.Tensor, *, return_all_layers: bool = False) -> BackboneTokens:
        """Images ``[B, S, 3, H, W]`` in [0, 1] -> tokens at the DPT taps."""
        layers = self.aggregator(images)
        return self._backbone_tokens(
            images,
            tuple(layers[i] for i in self.tap_layers),
            special_from=layers[-1],
            all_layers=tuple(layers) if return_all_layers else None,
        )

    def decode_depth(self, patch_taps: Sequence[torch.Tensor], *, grid: tuple[int, int]) -> DepthPrediction:
        """Depth and confidence ``[B, S, H, W]`` from patch tokens at every tap (fp32 head)."""
        return self._decode_depth_with(self.depth_head, patch_taps, grid=grid, head_name="depth head")

    # -- full forward ------------------------------------------------------------------
    def forward(self, images: torch.Tensor) -> VGGTOutput:
        """Run every head on ``images`` (``[B, S, 3, H, W]`` or ``[S, 3, H, W]``, RGB in [0, 1])."""
        if images.dim() == 4:
            images = images.unsqueeze(0)
        check_shapes(images=(images, "B S 3 H W"))
        tokens = self.encode(images)
        return VGGTOutput(tokens=tokens, **self._head_outputs(tokens))


# -- presets -------------------------------------------------------------------------------
def vggt_1b_config() -> VGGTConfig:
    """VGGT-1B (1797 checkpoint keys; 1403 without the track head, which z3d leaves out)."""
    return VGGTConfig()


def vggt_1b(*, device: torch.device | str | None = None) -> VGGT:
    """The full-size VGGT-1B; under ``device="meta"`` it allocates nothing."""
    return build_model(VGGT, vggt_1b_config(), device=device)


def vggt_toy_config(
    *, embed_dim: int = 96, depth: int = 8, num_heads: int = 4, img_size: int = 112
) -> VGGTConfig:
    """A toy-world-sized VGGT: same code path as VGGT-1B, four DPT taps, 112² input."""
    taps = scaled_vggt_taps(depth)
    encoder = DinoV2Config(img_size=img_size, embed_dim=embed_dim, depth=2, num_heads=num_heads)
    agg = AggregatorConfig(embed_dim=embed_dim, depth=depth, num_heads=num_heads, image_encoder=encoder)
    dim = agg.token_dim
    oc = (embed_dim // 2, embed_dim, 2 * embed_dim, 2 * embed_dim)
    dpt = DPTHeadConfig(dim_in=dim, features=64, out_channels=oc)
    return VGGTConfig(
        aggregator=agg,
        out_indices=taps,
        depth_head=dpt,
        point_head=replace(dpt, output_dim=4, activation="inv_log"),
        camera_head=CameraHeadConfig(dim_in=dim, trunk_depth=2, num_heads=num_heads),
    )


PRESETS = {"vggt_1b": vggt_1b_config, "vggt_toy": vggt_toy_config}


def config_from_sidecar(sidecar: dict) -> VGGTConfig:
    """Build a :class:`VGGTConfig` from a reference sidecar's ``config`` (official kwargs).

    Args:
        sidecar: the ``config`` object of a ``shared/reference/*.json`` file.

    Raises:
        ValueError: when an official option z3d does not reproduce is set.
    """
    try:
        agg = sidecar["aggregator"]
        pe_key = next(k for k in sidecar if k.startswith("patch_embed"))
        pe = sidecar[pe_key]
        dh = sidecar["depth_head (DPTHead)"]
        ph = sidecar.get("point_head (DPTHead)")
        ch = sidecar.get("camera_head (CameraHead)")
    except (KeyError, StopIteration) as err:
        raise ValueError(f"reference config: missing field {err}") from err
    if agg.get("aa_order", ["frame", "global"]) != ["frame", "global"]:
        raise ValueError(f"reference config: aggregator.aa_order {agg['aa_order']} is not supported")
    encoder = DinoV2Config(
        img_size=pe["img_size"],
        patch_size=sidecar["patch_size"],
        embed_dim=pe["embed_dim"],
        depth=pe["depth"],
        num_heads=pe["num_heads"],
        mlp_ratio=float(pe["mlp_ratio"]),
        num_register_tokens=pe["num_register_tokens"],
        init_values=pe["init_values"],
        norm_eps=pe["layernorm_eps"],
        interpolate_antialias=pe["interpolate_antialias"],
        interpolate_offset=pe["interpolate_offset"],
    )
    aggregator = AggregatorConfig(
        embed_dim=agg["embed_dim"],
        depth=agg["depth"],
        num_heads=agg["num_heads"],
        mlp_ratio=agg["mlp_ratio"],
        num_register_tokens=agg["num_register_tokens"],
        qk_norm=agg["qk_norm"],
        rope_freq=agg["rope_freq"],
        init_values=agg["init_values"],
        norm_eps=agg["block_layernorm_eps"],
        aa_block_size=agg["aa_block_size"],
        image_encoder=encoder,
    )

    def dpt(d: dict) -> DPTHeadConfig:
        return DPTHeadConfig(
            dim_in=d["dim_in"],
            patch_size=d.get("patch_size", sidecar["patch_size"]),
            output_dim=d["output_dim"],
            activation=d["activation"],
            conf_activation=d["conf_activation"],
            features=d["features"],
            out_channels=tuple(d["out_channels"]),
            head_features_2=d.get("head_features_2", 32),
            pos_embed=d.get("pos_embed", True),
        )

    camera = None
    if ch is not None:
        camera = CameraHeadConfig(
            dim_in=ch["dim_in"],
            trunk_depth=ch["trunk_depth"],
            num_heads=ch["num_heads"],
            mlp_ratio=float(ch["mlp_ratio"]),
            init_values=ch["init_values"],
            num_iterations=ch["num_iterations"],
            trans_act=ch["trans_act"],
            quat_act=ch["quat_act"],
            fl_act=ch["fl_act"],
        )
    if ph is not None and ph["intermediate_layer_idx"] != dh["intermediate_layer_idx"]:
        raise ValueError(
            "reference config: depth and point heads read different layers; z3d shares one set of taps"
        )
    taps = tuple(dh["intermediate_layer_idx"])
    return VGGTConfig(
        aggregator=aggregator,
        out_indices=taps,
        target_tap=min(2, len(taps) - 1),
        depth_head=dpt(dh),
        point_head=dpt(ph) if ph is not None else None,
        camera_head=camera,
    )
