"""VGGT-Ω: upstream keys/shapes on the meta device, axial RoPE, register attention, loading.

There are no numeric reference vectors for VGGT-Ω: these tests check key/shape
compatibility with the official checkpoint and internal consistency of each mechanism.
"""

from __future__ import annotations

import json
import math

import pytest
import torch

from conftest import SHARED_REFERENCE
from z3d.backbones.base import TokenBackbone
from z3d.backbones.checkpoint import CheckpointError, load_pretrained, load_state_dict_into, save_pretrained
from z3d.backbones.dinov3 import AxialRotaryEmbedding, DinoV3Config, TableRotary
from z3d.backbones.vggt_omega import (
    OMEGA_DROP_PREFIXES,
    OmegaAggregatorConfig,
    VGGTOmega,
    VGGTOmegaConfig,
    vggt_omega_1b,
    vggt_omega_tiny_config,
)
from z3d.heads.dpt import DPTHeadConfig
from z3d.utils.config import config_from_dict, config_to_dict

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    model = VGGTOmega(vggt_omega_tiny_config()).eval()
    with torch.no_grad():  # non-trivial special tokens and key biases, so that both matter
        model.aggregator.camera_token.normal_()
        model.aggregator.register_token.normal_()
        for name, p in model.named_parameters():
            if name.endswith("qkv.bias"):
                p.normal_()
    return model


def test_full_size_keys_and_shapes_match_upstream():
    path = SHARED_REFERENCE / "vggt_omega_state_dict_shapes.json"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    official: dict[str, list[int]] = json.loads(path.read_text())
    model = vggt_omega_1b(device="meta")
    assert all(p.is_meta for p in model.parameters())  # nothing allocated
    dropped = {k for k in official if k.startswith(OMEGA_DROP_PREFIXES)}
    assert {k.split(".")[0] for k in dropped} == {"text_alignment_head"} and len(dropped) == 71
    kept = {k: v for k, v in official.items() if k not in dropped}
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    assert len(ours) == 1411
    assert sorted(set(ours) ^ set(kept)) == []
    assert {k: v for k, v in ours.items() if v != kept[k]} == {}
    buffers = {k for k, _ in model.named_buffers()}
    assert sum(1 for k in buffers if k.endswith("qkv.bias_mask")) == 24 + 48 + 4
    assert {k for k in buffers if k.endswith("periods")} == {
        "aggregator.patch_embed.rope_embed.periods",
        "aggregator.rope_embed.periods",
    }
    params = dict(model.named_parameters())
    assert sum(p.numel() for p in params.values()) == sum(
        math.prod(v) for k, v in kept.items() if k in params
    )
    upstream = {k: torch.empty(v, device="meta") for k, v in official.items()}
    report = load_state_dict_into(model, upstream, source=str(path), drop_prefixes=OMEGA_DROP_PREFIXES)
    assert set(report.dropped) == dropped and report.num_tensors == 1411


def test_protocol_and_layout(tiny):
    assert isinstance(tiny, TokenBackbone)
    assert tiny.patch_start_idx == 17 and tiny.patch_size == 16
    assert tiny.tap_layers == tiny.config.out_indices and len(tiny.tap_layers) == 4
    assert tiny.token_dim == 2 * tiny.config.aggregator.embed_dim
    full = vggt_omega_1b(device="meta")
    assert full.tap_layers == (4, 11, 17, 23) and full.patch_start_idx == 17
    assert full.config.aggregator.register_attention_idx == (2, 6, 9, 14, 20)


@pytest.mark.parametrize("B,S", [(1, 1), (2, 3)])
def test_shapes(tiny, B, S):
    H, W = 32, 48
    with torch.no_grad():
        out = tiny(torch.rand(B, S, 3, H, W))
    h, w = 2, 3
    assert out.depth.shape == (B, S, H, W) and out.depth_conf.shape == (B, S, H, W)
    assert out.pose_enc.shape == (B, S, 9)
    assert out.tokens.grid == (h, w) and out.tokens.image_size == (H, W)
    assert all(t.shape == (B, S, 17 + h * w, tiny.token_dim) for t in out.tokens.taps)
    assert out.tokens.special_tokens.shape == (B, S, 17, tiny.token_dim)
    assert (out.depth > 0).all() and (out.depth_conf >= 1).all()
    assert (out.pose_enc[..., 7:] >= 0.01).all()  # FoV = relu + 0.01


def test_interface_matches_forward(tiny):
    images = torch.rand(1, 2, 3, 32, 48)
    with torch.no_grad():
        out = tiny(images)
        pred = tiny.decode_depth(out.tokens.patch_taps(), grid=out.tokens.grid)
        cams = tiny.predict_cameras(out.tokens)
        every = tiny.encode(images, return_all_layers=True)
    torch.testing.assert_close(pred.depth, out.depth)
    torch.testing.assert_close(cams.pose_enc, out.pose_enc)
    assert cams.cam_from_world.shape == (1, 2, 4, 4) and torch.isfinite(cams.K).all()
    assert len(every.all_layers) == tiny.config.aggregator.depth
    for tap, layer in zip(out.tokens.taps, tiny.tap_layers):
        torch.testing.assert_close(every.all_layers[layer], tap, rtol=0, atol=0)
    torch.testing.assert_close(every.all_layers[-1][:, :, :17], out.tokens.special_tokens, rtol=0, atol=0)


def test_axial_rope_layout():
    rope = AxialRotaryEmbedding(64)
    torch.testing.assert_close(rope.periods, 100.0 ** (torch.arange(16) / 16.0))
    coords = rope.grid_coords(2, 3)  # normalised by max(h, w) = 3
    torch.testing.assert_close(coords[:, 0], torch.tensor([-2 / 3, -2 / 3, -2 / 3, 0.0, 0.0, 0.0]))
    torch.testing.assert_close(coords[:, 1], torch.tensor([-2 / 3, 0.0, 2 / 3] * 2))
    table = rope.tables(2, 3, num_prefix=5)  # [2, 5 + 6, 64]
    assert table.shape == (2, 11, 64)
    assert torch.equal(table[0, :5], torch.ones(5, 64)) and torch.equal(table[1, :5], torch.zeros(5, 64))
    angles = torch.atan2(table[1, 5:], table[0, 5:])  # [6, 64]
    # Tokens 5+0 and 5+3 share a column: only the row dims (0-15 and 32-47) differ.
    differs = (angles[0] - angles[3]).abs() > 1e-6
    row_dims = torch.zeros(64, dtype=torch.bool)
    row_dims[0:16] = row_dims[32:48] = True
    assert torch.equal(differs, row_dims)
    expected = 2 * math.pi * (2 / 3) / rope.periods[1]  # token (row 0, col 2): col angle, period 1
    torch.testing.assert_close(angles[2, 17], expected)


def test_rotation_preserves_norms_and_relative_positions():
    rope, rotate = AxialRotaryEmbedding(16), TableRotary()
    table = rope.tables(4, 4, num_prefix=2)  # [2, 18, 16]
    x = torch.randn(1, 2, 18, 16)
    y = rotate(x, table)
    torch.testing.assert_close(y.norm(dim=-1), x.norm(dim=-1))
    assert torch.equal(y[:, :, :2], x[:, :, :2])  # prefix tokens are not rotated
    q, k = torch.randn(16), torch.randn(16)

    def score(iq: int, ik: int) -> torch.Tensor:  # token index on the 4x4 grid
        rq = rotate(q.expand(1, 1, 18, 16), table)[0, 0, 2 + iq]
        rk = rotate(k.expand(1, 1, 18, 16), table)[0, 0, 2 + ik]
        return rq @ rk

    # Shifting both tokens by one patch (right, or down) keeps their score: relative RoPE.
    torch.testing.assert_close(score(0, 5), score(1, 6))
    torch.testing.assert_close(score(0, 5), score(4, 9))
    assert not torch.allclose(score(0, 5), score(0, 6))


def test_register_attention_blocks_leave_patches_unchanged(tiny):
    agg = tiny.aggregator
    B, S, n = 1, 2, agg.config.patch_start_idx
    P = n + 6
    tokens = torch.randn(B * S, P, agg.config.embed_dim)
    other = tokens.clone()
    # Perturb frame 1's patches (randomly: a constant shift would vanish in the LayerNorm).
    other[1, n:] += torch.randn(P - n, agg.config.embed_dim)
    reg_idx = agg.config.register_attention_idx[0]
    full_idx = next(i for i in range(agg.config.depth) if i not in agg.config.register_attention_idx)
    with torch.no_grad():
        out = agg.inter_frame(reg_idx, tokens, B, S)
        assert torch.equal(out[:, n:], tokens[:, n:])
        assert not torch.allclose(out[:, :n], tokens[:, :n])
        assert torch.equal(agg.inter_frame(reg_idx, other, B, S)[0], out[0])  # patches never attend
        specials = tokens.clone()
        specials[1, :n] += torch.randn(n, agg.config.embed_dim)
        moved = agg.inter_frame(reg_idx, specials, B, S)
        assert not torch.allclose(moved[0, :n], out[0, :n])  # specials do attend across frames
        full = agg.inter_frame(full_idx, tokens, B, S)
        assert not torch.allclose(agg.inter_frame(full_idx, other, B, S)[0], full[0])


def test_masked_key_bias_and_loaded_buffers(tiny):
    images = torch.rand(1, 2, 3, 32, 48)
    model = VGGTOmega(tiny.config).eval()
    model.load_state_dict(tiny.state_dict(), strict=True)
    masks = {k: v for k, v in model.state_dict().items() if k.endswith("bias_mask")}
    assert masks and all(torch.isfinite(m).all() for m in masks.values())
    mask = masks["aggregator.frame_blocks.0.attn.qkv.bias_mask"]
    C3 = mask.numel()
    assert torch.equal(mask, torch.cat([torch.ones(C3 // 3), torch.zeros(C3 // 3), torch.ones(C3 // 3)]))
    with torch.no_grad():
        ref = model(images).depth
        for name, p in model.named_parameters():
            if name.endswith("qkv.bias"):
                third = p.numel() // 3
                p[third : 2 * third] += 5.0  # key bias: masked out
        torch.testing.assert_close(model(images).depth, ref, rtol=0, atol=0)
        state = model.state_dict()
        state["aggregator.frame_blocks.0.attn.qkv.bias_mask"] = torch.ones(C3)  # the buffer is loaded
        load_state_dict_into(model, state, source="x")
        assert model.aggregator.frame_blocks[0].attn.qkv.bias_mask.sum() == C3
        assert not torch.allclose(model(images).depth, ref)


def test_dense_head_has_omega_keys_only(tiny):
    keys = {k for k in tiny.state_dict() if k.startswith("dense_head.")}
    assert not any("output_conv" in k for k in keys)
    assert {"dense_head.proj.weight", "dense_head.proj_conf.weight"} <= keys
    assert tiny.dense_head.proj.weight.shape[0] == 16 and tiny.dense_head.upsample_factor == 4
    assert tiny.config.dense_head.residual_skip_relu is False


def test_strict_loading_and_named_mismatch(tiny):
    state = dict(tiny.state_dict())
    state["text_alignment_head.language_token"] = torch.zeros(1, 1, 64)
    fresh = VGGTOmega(tiny.config).eval()
    report = load_state_dict_into(fresh, state, source="omega.pt", drop_prefixes=OMEGA_DROP_PREFIXES)
    assert report.dropped == ("text_alignment_head.language_token",)
    images = torch.rand(1, 2, 3, 32, 48)
    with torch.no_grad():
        torch.testing.assert_close(fresh(images).depth, tiny(images).depth)
    del state["aggregator.rope_embed.periods"]
    state["dense_head.output_conv1.weight"] = torch.zeros(8, 16, 3, 3)
    with pytest.raises(CheckpointError) as err:
        load_state_dict_into(fresh, state, source="omega.pt", drop_prefixes=OMEGA_DROP_PREFIXES)
    msg = str(err.value)
    assert (
        "omega.pt" in msg
        and "aggregator.rope_embed.periods" in msg
        and "dense_head.output_conv1.weight" in msg
    )


def test_config_roundtrip(tiny, tmp_path):
    cfg = tiny.config
    assert config_from_dict(VGGTOmegaConfig, json.loads(json.dumps(config_to_dict(cfg)))) == cfg
    loaded = load_pretrained(save_pretrained(tiny, tmp_path / "omega", arch="vggt_omega"))
    assert loaded.config == cfg
    images = torch.rand(1, 2, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(loaded(images).depth, tiny(images).depth)


def test_raises(tiny):
    with pytest.raises(ValueError, match="multiples of the patch size 16"):
        tiny(torch.rand(1, 1, 3, 28, 42))
    with pytest.raises(ValueError, match="images"):
        tiny(torch.rand(1, 1, 3, 32))
    with pytest.raises(ValueError, match="non-empty"):
        tiny.aggregator(torch.rand(1, 1, 3, 32, 32), layers=[7])
    agg = tiny.config.aggregator
    with pytest.raises(ValueError, match="register_attention_idx"):
        OmegaAggregatorConfig(**{**agg.__dict__, "register_attention_idx": (1, 9)})
    with pytest.raises(ValueError, match="divisible by 4"):
        DinoV3Config(embed_dim=24, num_heads=4)
    with pytest.raises(ValueError, match="dense_head"):
        head = DPTHeadConfig(dim_in=tiny.token_dim, out_channels=(8, 16, 32, 32))  # patch 14
        VGGTOmegaConfig(**{**tiny.config.__dict__, "dense_head": head})
    with pytest.raises(ValueError, match="table"):
        TableRotary()(torch.randn(1, 1, 5, 16), torch.zeros(2, 4, 16))
