"""bf16_supported: what precision="auto" picks, per CPU feature set (flags mocked)."""

from __future__ import annotations

import pytest
import torch

from z3d.utils import runtime

AVX2_ZEN3 = "fpu sse2 avx avx2 fma bmi2 sha_ni"  # no AVX-512, no AMX: bf16 is emulated
AVX512_NO_BF16 = AVX2_ZEN3 + " avx512f avx512bw avx512vl avx512_vnni"
AVX512_BF16 = AVX512_NO_BF16 + " avx512_bf16"
SAPPHIRE_RAPIDS = AVX512_BF16 + " amx_bf16 amx_tile amx_int8"


@pytest.fixture
def cpuinfo(tmp_path, monkeypatch):
    """Point the flag reader at a fake ``/proc/cpuinfo`` with the given flags line."""

    def write(flags: str | None) -> None:
        path = tmp_path / "cpuinfo"
        text = "processor\t: 0\nmodel name\t: Test CPU\n"
        if flags is not None:
            text += f"flags\t\t: {flags}\n"
        path.write_text(text)
        real = runtime.Path

        def fake_path(arg, *rest):
            return path if str(arg) == "/proc/cpuinfo" else real(arg, *rest)

        monkeypatch.setattr(runtime, "Path", fake_path)
        runtime._read_cpu_flags.cache_clear()

    yield write
    runtime._read_cpu_flags.cache_clear()


@pytest.mark.parametrize(
    ("flags", "fast"),
    [(AVX2_ZEN3, False), (AVX512_NO_BF16, False), (AVX512_BF16, True), (SAPPHIRE_RAPIDS, True), ("", False),
     (None, False)],
)  # fmt: skip
def test_auto_picks_bf16_only_with_native_bf16(cpuinfo, flags, fast):
    cpuinfo(flags)
    assert runtime.bf16_supported("cpu") is fast
    assert ("avx2" in runtime.cpu_flags()) == (flags is not None and "avx2" in flags)


def test_unreadable_cpuinfo_means_fp32(monkeypatch):
    def missing(*args):
        raise OSError("no /proc")

    monkeypatch.setattr(runtime.Path, "read_text", missing)
    runtime._read_cpu_flags.cache_clear()
    try:
        assert runtime.cpu_flags() == frozenset() and not runtime.bf16_supported("cpu")
    finally:
        runtime._read_cpu_flags.cache_clear()


def test_pipeline_auto_precision_follows_the_flags(cpuinfo):
    from z3d.backbones.vggt import VGGT, vggt_toy_config
    from z3d.diffusion.dit import dit_tiny
    from z3d.model import Z3DConfig, Z3DModel
    from z3d.pipeline import PreprocessConfig, Z3DPipeline

    backbone = VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=56))
    model = Z3DModel(Z3DConfig(backbone_arch="vggt_toy", dit=dit_tiny(64, depth=1, num_heads=2)), backbone)
    pipe = Z3DPipeline(model, preprocess=PreprocessConfig(target_size=56), mixed_precision="auto")
    cpuinfo(AVX2_ZEN3)
    with pipe._autocast():
        assert not torch.is_autocast_enabled("cpu")  # AVX2: auto stays in fp32
    cpuinfo(SAPPHIRE_RAPIDS)
    with pipe._autocast():
        assert torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16
    forced = Z3DPipeline(model, preprocess=PreprocessConfig(target_size=56), mixed_precision="bf16")
    cpuinfo(AVX2_ZEN3)
    with forced._autocast():
        assert torch.is_autocast_enabled("cpu")  # an explicit "bf16" is obeyed
