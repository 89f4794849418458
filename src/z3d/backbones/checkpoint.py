"""Loading and saving backbone weights.

* Upstream checkpoints: a plain ``model.pt`` state dict (read with ``weights_only=True``) or
  a ``model.safetensors``; optional key remapping; prefixes z3d does not build (VGGT's
  ``track_head.``) are dropped *explicitly* and reported.
* z3d's own format: a directory with ``config.json`` (architecture name + config) and
  ``model.safetensors``, always loaded strictly and written atomically.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from z3d.utils.config import config_from_dict, config_to_dict
from z3d.utils.io import CONFIG_NAME, WEIGHTS_NAME, atomic_dir, read_json_object

log = logging.getLogger(__name__)


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not match the model (names the file)."""


@dataclass(frozen=True)
class LoadReport:
    """What a load did: how many tensors, and which upstream keys were dropped on purpose."""

    source: str
    num_tensors: int
    dropped: tuple[str, ...] = field(default_factory=tuple)


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a state dict from ``.safetensors`` or ``.pt``/``.pth`` (``weights_only=True``).

    A ``.pt`` holding ``{"model": state_dict}`` or ``{"state_dict": ...}`` is unwrapped.

    Raises:
        FileNotFoundError: the file does not exist.
        CheckpointError: the file is corrupt, or holds something other than tensors.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint file not found")
    suffix = path.suffix.lower()
    try:
        if suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        elif suffix in (".pt", ".pth", ".bin"):
            state = torch.load(str(path), map_location="cpu", weights_only=True)
        else:
            raise CheckpointError(
                f"{path}: unknown checkpoint type {suffix!r} (expected .safetensors or .pt)"
            )
    except CheckpointError:
        raise
    except Exception as err:  # corrupt or truncated files raise many different types
        raise CheckpointError(f"{path}: cannot read checkpoint ({type(err).__name__}: {err})") from err
    if isinstance(state, Mapping):
        for wrapper in ("model", "state_dict"):
            if wrapper in state and isinstance(state[wrapper], Mapping):
                state = state[wrapper]
                break
    if not isinstance(state, Mapping):
        raise CheckpointError(f"{path}: expected a state dict, found {type(state).__name__}")
    bad = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(
            f"{path}: entries that are not tensors: {bad[:5]}{' ...' if len(bad) > 5 else ''}"
        )
    return dict(state)


def _summarise(keys: list[str], limit: int = 8) -> str:
    shown = ", ".join(keys[:limit])
    return f"{shown}{f', ... (+{len(keys) - limit} more)' if len(keys) > limit else ''}"


def load_state_dict_into(
    model: nn.Module,
    state: Mapping[str, torch.Tensor],
    *,
    source: str,
    drop_prefixes: tuple[str, ...] = (),
    remap: Callable[[dict[str, torch.Tensor]], dict[str, torch.Tensor]] | None = None,
) -> LoadReport:
    """Load ``state`` into ``model`` strictly, after remapping and dropping known prefixes.

    Works for models built on the meta device (tensors are assigned, not copied).

    Raises:
        CheckpointError: naming the missing, unexpected and mis-shaped keys and the source.
    """
    state = dict(state)
    if remap is not None:
        state = remap(state)
    dropped = tuple(sorted(k for k in state if k.startswith(drop_prefixes))) if drop_prefixes else ()
    for k in dropped:
        del state[k]
    if dropped:
        prefixes = sorted({p for p in drop_prefixes if any(k.startswith(p) for k in dropped)})
        log.info("%s: dropped %d tensors under %s (not built by z3d)", source, len(dropped), prefixes)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    mis_shaped = sorted(
        f"{k} (checkpoint {tuple(state[k].shape)}, model {tuple(expected[k].shape)})"
        for k in set(expected) & set(state)
        if tuple(state[k].shape) != tuple(expected[k].shape)
    )
    if missing or unexpected or mis_shaped:
        parts = []
        if missing:
            parts.append(f"missing keys ({len(missing)}): {_summarise(missing)}")
        if unexpected:
            parts.append(f"unexpected keys ({len(unexpected)}): {_summarise(unexpected)}")
        if mis_shaped:
            parts.append(f"shape mismatches ({len(mis_shaped)}): {_summarise(mis_shaped)}")
        raise CheckpointError(f"{source}: checkpoint does not match the model: " + "; ".join(parts))
    is_meta = any(p.is_meta for p in model.parameters())
    converted = {}
    for k, v in state.items():
        target = expected[k]
        if v.dtype != target.dtype and target.is_floating_point():
            v = v.to(target.dtype)  # e.g. fp16 weights into an fp32 model
        converted[k] = v
    model.load_state_dict(converted, strict=True, assign=is_meta)
    return LoadReport(source=source, num_tensors=len(converted), dropped=dropped)


# -- z3d's own format ----------------------------------------------------------------------
def save_pretrained(
    model: nn.Module, directory: str | Path, *, arch: str, dtype: torch.dtype | None = None
) -> Path:
    """Write ``config.json`` + ``model.safetensors`` for a registered backbone, atomically."""
    from safetensors.torch import save_file

    from z3d.backbones.registry import get_spec

    spec = get_spec(arch)
    config = getattr(model, "config", None)
    if not isinstance(config, spec.config_cls):
        raise ValueError(
            f"save_pretrained: model.config is not a {spec.config_cls.__name__} for arch {arch!r}"
        )
    state = {
        k: (v.to(dtype) if dtype is not None and v.is_floating_point() else v)
        for k, v in model.state_dict().items()
    }
    state = {k: v.detach().contiguous().cpu() for k, v in state.items()}
    directory = Path(directory)
    with atomic_dir(directory) as tmp:
        save_file(state, str(tmp / WEIGHTS_NAME), metadata={"arch": arch, "format": "z3d"})
        payload = {"arch": arch, "class": spec.config_cls.__name__, "config": config_to_dict(config)}
        (tmp / CONFIG_NAME).write_text(json.dumps(payload, indent=2) + "\n")
    return directory


def read_backbone_config(directory: str | Path):
    """Read ``config.json`` of a z3d backbone directory: returns ``(arch, config)``."""
    from z3d.backbones.registry import get_spec

    path = Path(directory) / CONFIG_NAME
    payload = read_json_object(path, error=CheckpointError)
    for key in ("arch", "config"):
        if key not in payload:
            raise CheckpointError(f"{path}: missing field {key!r}")
    spec = get_spec(payload["arch"])
    return payload["arch"], config_from_dict(spec.config_cls, payload["config"], where=f"{path}:config")


def load_pretrained(directory: str | Path, *, device: torch.device | str = "cpu") -> nn.Module:
    """Build and strictly load a backbone saved by :func:`save_pretrained`."""
    from z3d.backbones.registry import get_spec

    directory = Path(directory)
    arch, config = read_backbone_config(directory)
    spec = get_spec(arch)
    with torch.device("meta"):
        model = spec.model_cls(config)
    state = read_state_dict(directory / WEIGHTS_NAME)
    load_state_dict_into(model, state, source=str(directory / WEIGHTS_NAME))
    return model.to(device).eval()


def load_backbone(
    path: str | Path, *, arch: str | None = None, device: torch.device | str = "cpu"
) -> nn.Module:
    """Load a backbone from a z3d directory or an upstream checkpoint file.

    Args:
        path: a z3d directory (``config.json`` + ``model.safetensors``), or an upstream
            ``model.pt`` / ``model.safetensors`` of architecture ``arch``.
        arch: registered architecture of an upstream file (e.g. ``"vggt_1b"``).
        device: where the weights end up.
    """
    from z3d.backbones.registry import get_spec

    path = Path(path)
    if path.is_dir():
        if (path / CONFIG_NAME).is_file():
            try:
                return load_pretrained(path, device=device)
            except CheckpointError:
                if arch is None:
                    raise
        candidates = [path / n for n in ("model.safetensors", "model.pt")]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise FileNotFoundError(
                f"{path}: no config.json+model.safetensors, model.safetensors or model.pt inside"
            )
        path = found
    if arch is None:
        raise ValueError(f"{path}: an upstream checkpoint needs --arch (one of the registered backbones)")
    spec = get_spec(arch)
    with torch.device("meta"):
        model = spec.model_cls(spec.preset())
    report = load_state_dict_into(
        model, read_state_dict(path), source=str(path), drop_prefixes=spec.drop_prefixes, remap=spec.remap
    )
    if report.dropped:
        log.warning(
            "%s: left out %d tensors z3d does not build (%s...)", path, len(report.dropped), report.dropped[0]
        )
    return model.to(device).eval()


def convert_checkpoint(src: str | Path, out: str | Path, *, arch: str) -> Path:
    """Turn an upstream checkpoint into a z3d directory (``config.json`` + ``model.safetensors``)."""
    model = load_backbone(src, arch=arch)
    return save_pretrained(model, out, arch=arch)
