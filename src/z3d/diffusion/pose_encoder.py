"""Pose encoder p_θ of Z3D (paper §3.2 "Pose Encoder"; DECISIONS §4–5).

Each target view's relative pose is a 12-d vector: the first three rows of
``cam_from_world[target] @ world_from_cam[source0]`` flattened row-major
(r11 r12 r13 t1 r21 ... t3), translations divided by the median depth of source 0
(:func:`z3d.geometry.cameras.pose_vector_12d`). It is Fourier-encoded, concatenated with
the raw values, and a 2-layer MLP maps it to the DiT width. The result is added to the
timestep embedding per target view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from z3d.utils.shapes import check_shapes


@dataclass(frozen=True, kw_only=True)
class PoseEncoderConfig:
    """Fourier features + MLP for the 12-d relative pose.

    Attributes:
        pose_dim: length of the pose vector (12: a row-major 3x4 ``[R | t]``).
        num_bands: number of log-spaced frequencies per input number.
        base_frequency: lowest angular frequency; band ``k`` uses ``base_frequency * 2**k``
            (NeRF-style octaves, so the lowest band sees a unit translation as half a period).
        include_input: concatenate the raw pose values with the Fourier features.
    """

    pose_dim: int = 12
    num_bands: int = 8
    base_frequency: float = math.pi
    include_input: bool = True

    def __post_init__(self) -> None:
        if self.pose_dim < 1:
            raise ValueError(f"PoseEncoderConfig.pose_dim must be >= 1, got {self.pose_dim}")
        if self.num_bands < 0:
            raise ValueError(f"PoseEncoderConfig.num_bands must be >= 0, got {self.num_bands}")
        if self.num_bands == 0 and not self.include_input:
            raise ValueError("PoseEncoderConfig: num_bands=0 with include_input=False encodes nothing")
        if not self.base_frequency > 0:
            raise ValueError(f"PoseEncoderConfig.base_frequency must be > 0, got {self.base_frequency}")

    @property
    def feature_dim(self) -> int:
        """Width of the Fourier feature vector fed to the MLP."""
        return self.pose_dim * (2 * self.num_bands + int(self.include_input))


def fourier_frequencies(config: PoseEncoderConfig) -> torch.Tensor:
    """The angular frequencies ``base_frequency * 2**k``, ``k = 0 .. num_bands-1``.

    Shapes:
        -> ``[num_bands]`` (float64).
    """
    return config.base_frequency * 2.0 ** torch.arange(config.num_bands, dtype=torch.float64)


def fourier_features(pose12: torch.Tensor, frequencies: torch.Tensor, *, include_input: bool) -> torch.Tensor:
    """Encode every number ``x`` as ``[x?, sin(f_0 x) .. sin(f_K x), cos(f_0 x) .. cos(f_K x)]``.

    The layout per input number is contiguous: for number ``i`` the features are
    ``[x_i] + [sin(f_k x_i) for k] + [cos(f_k x_i) for k]`` (raw value only when
    ``include_input``), and numbers follow each other in order.

    Args:
        pose12: pose vectors.
        frequencies: angular frequencies.
        include_input: prepend the raw value to each number's features.

    Returns:
        The features, ``pose12``'s dtype.

    Shapes:
        pose12 ``[..., 12]``, frequencies ``[K]`` -> ``[..., 12 * (2K + include_input)]``.
    """
    angles = pose12.unsqueeze(-1) * frequencies.to(pose12)  # (..., 12, K)
    parts = [pose12.unsqueeze(-1)] if include_input else []
    parts += [torch.sin(angles), torch.cos(angles)]
    features = torch.cat(parts, dim=-1)  # (..., 12, include_input + 2K)
    return features.flatten(-2)  # (..., 12 * (include_input + 2K))


class PoseEncoder(nn.Module):
    """Fourier features of the 12-d relative pose, then ``Linear -> SiLU -> Linear``.

    Args:
        config: the encoder's configuration.
        out_dim: output width, the DiT width ``D`` (derived from the DiT config).

    Shapes:
        pose12 ``[B, S, 12]`` -> ``[B, S, D]``.
    """

    def __init__(self, config: PoseEncoderConfig, *, out_dim: int) -> None:
        super().__init__()
        self.config = config
        # Fixed (non-learned) frequencies; a non-persistent buffer follows .to(device).
        self.register_buffer("frequencies", fourier_frequencies(config).float(), persistent=False)
        self.mlp = nn.Sequential(
            nn.Linear(config.feature_dim, out_dim),
            nn.SiLU(),
            nn.Linear(out_dim, out_dim),
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # The pose embedding plays the role of DiT's class embedding: N(0, 0.02) weights.
        for layer in self.mlp:
            if isinstance(layer, nn.Linear):
                nn.init.normal_(layer.weight, std=0.02)
                nn.init.zeros_(layer.bias)

    def forward(self, pose12: torch.Tensor) -> torch.Tensor:
        """Embed relative poses.

        Args:
            pose12: relative pose vectors (DECISIONS §4 layout, source-0 frame).

        Returns:
            Pose embeddings.

        Shapes:
            pose12 ``[B, S, 12]`` -> ``[B, S, D]``.
        """
        check_shapes(pose12=(pose12, f"B S {self.config.pose_dim}"))
        if not torch.is_floating_point(pose12):
            raise ValueError(f"pose12: expected a floating-point tensor, got {pose12.dtype}")
        features = fourier_features(pose12, self.frequencies, include_input=self.config.include_input)
        return self.mlp(features)
