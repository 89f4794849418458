"""VGGT: full-size keys/shapes on the meta device, the backbone interface, bad inputs."""

from __future__ import annotations

import json

import pytest
import torch

from conftest import SHARED_REFERENCE
from z3d.backbones.base import TokenBackbone, fill_taps
from z3d.backbones.vggt import VGGT, VGGTConfig, vggt_1b, vggt_toy_config
from z3d.utils.config import config_from_dict, config_to_dict


def _tiny_config() -> VGGTConfig:
    return vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=56)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return VGGT(_tiny_config()).eval()


def test_vggt_1b_meta_keys_and_shapes():
    path = SHARED_REFERENCE / "vggt1b_state_dict_shapes.json"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    official = json.loads(path.read_text())
    model = vggt_1b(device="meta")
    assert all(p.is_meta for p in model.parameters())  # nothing allocated
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    expected = {k: v for k, v in official.items() if not k.startswith("track_head.")}
    assert len(official) - len(expected) == 394  # the track head, which z3d leaves out
    assert sorted(set(ours) ^ set(expected)) == []
    assert {k: v for k, v in ours.items() if v != expected[k]} == {}
    assert sum(p.numel() for p in model.parameters()) == 1_190_596_120


def test_protocol_and_derived_taps(tiny):
    assert isinstance(tiny, TokenBackbone)
    cfg = tiny.config
    assert tiny.tap_layers == cfg.out_indices and len(cfg.out_indices) == 4
    assert tiny.tap_layers[tiny.target_tap] == cfg.out_indices[2]
    assert tiny.token_dim == 2 * cfg.aggregator.embed_dim
    assert vggt_1b(device="meta").tap_layers == (4, 11, 17, 23)


@pytest.mark.parametrize("B,S,H,W", [(1, 1, 28, 28), (2, 3, 28, 42), (1, 2, 42, 28)])
def test_shapes(tiny, B, S, H, W):
    images = torch.rand(B, S, 3, H, W)
    with torch.no_grad():
        out = tiny(images)
    h, w = H // 14, W // 14
    assert out.depth.shape == (B, S, H, W) and out.depth_conf.shape == (B, S, H, W)
    assert out.world_points.shape == (B, S, H, W, 3) and out.world_points_conf.shape == (B, S, H, W)
    assert out.pose_enc.shape == (B, S, 9) and len(out.pose_enc_list) == 4
    assert out.tokens.grid == (h, w) and out.tokens.image_size == (H, W)
    assert all(t.shape == (B, S, 5 + h * w, tiny.token_dim) for t in out.tokens.taps)
    assert out.tokens.special_tokens.shape == (B, S, 5, tiny.token_dim)
    assert (out.depth > 0).all() and (out.depth_conf >= 1).all()


def test_decode_depth_matches_forward(tiny):
    images = torch.rand(1, 2, 3, 28, 42)
    with torch.no_grad():
        out = tiny(images)
        pred = tiny.decode_depth(out.tokens.patch_taps(), grid=out.tokens.grid)
        cams = tiny.predict_cameras(out.tokens)
    torch.testing.assert_close(pred.depth, out.depth)
    torch.testing.assert_close(cams.pose_enc, out.pose_enc)
    assert cams.cam_from_world.shape == (1, 2, 4, 4) and cams.K.shape == (1, 2, 3, 3)


def test_fill_taps_modes():
    a, b = torch.randn(1, 2, 4, 8), torch.randn(1, 2, 4, 8)
    src = [torch.randn(1, 3, 4, 8) for _ in range(4)]
    rep = fill_taps({2: a}, num_taps=4, fill="replicate")
    assert all(t is a for t in rep)
    rep2 = fill_taps({0: a, 3: b}, num_taps=4, fill="replicate")
    assert rep2[1] is a and rep2[2] is b  # nearest; position 2 is closer to 3
    zeros = fill_taps({2: a}, num_taps=4, fill="zeros")
    assert zeros[2] is a and all(torch.count_nonzero(zeros[k]) == 0 for k in (0, 1, 3))
    mean = fill_taps({2: a}, num_taps=4, fill="source_mean", source_taps=src)
    torch.testing.assert_close(mean[0][0, 1], src[0].mean(dim=1)[0])
    with pytest.raises(ValueError, match="source_taps"):
        fill_taps({2: a}, num_taps=4, fill="source_mean")
    with pytest.raises(ValueError, match="outside"):
        fill_taps({4: a}, num_taps=4, fill="zeros")
    with pytest.raises(ValueError, match="empty"):
        fill_taps({}, num_taps=4, fill="zeros")


def test_raises_on_bad_images(tiny):
    with pytest.raises(ValueError, match="images"):
        tiny(torch.rand(3, 28, 28))  # rank 3
    with pytest.raises(ValueError, match="multiples of the patch size"):
        tiny(torch.rand(1, 1, 3, 30, 28))
    with pytest.raises(ValueError, match="images"):
        tiny(torch.rand(1, 1, 4, 28, 28))  # 4 channels


def test_raises_on_bad_config():
    base = _tiny_config()
    with pytest.raises(ValueError, match="out_indices"):
        VGGTConfig(
            aggregator=base.aggregator,
            out_indices=(0, 1, 2, 9),
            depth_head=base.depth_head,
            point_head=base.point_head,
            camera_head=base.camera_head,
        )
    with pytest.raises(ValueError, match="target_tap"):
        VGGTConfig(
            aggregator=base.aggregator,
            out_indices=base.out_indices,
            target_tap=4,
            depth_head=base.depth_head,
            point_head=base.point_head,
            camera_head=base.camera_head,
        )


def test_config_roundtrip(tiny):
    cfg = tiny.config
    again = config_from_dict(VGGTConfig, json.loads(json.dumps(config_to_dict(cfg))))
    assert again == cfg
    with pytest.raises(ValueError, match="unknown key"):
        config_from_dict(VGGTConfig, {**config_to_dict(cfg), "depth_layers": 3})
    rebuilt = VGGT(again).eval()
    rebuilt.load_state_dict(tiny.state_dict(), strict=True)
    images = torch.rand(1, 2, 3, 28, 28)
    with torch.no_grad():
        torch.testing.assert_close(rebuilt(images).depth, tiny(images).depth)
