"""WorldMirror: upstream keys/shapes on the meta device, priors, the backbone interface, loading.

There are no numeric reference vectors for WorldMirror: these tests check key/shape
compatibility with the official checkpoint and internal consistency (notably that the
no-prior model *is* VGGT's aggregator with two zero extra special tokens).
"""

from __future__ import annotations

import json
import math

import pytest
import torch

from conftest import SHARED_REFERENCE
from z3d.backbones.aggregator import Aggregator, AggregatorConfig
from z3d.backbones.base import TokenBackbone, fill_taps
from z3d.backbones.checkpoint import CheckpointError, load_pretrained, load_state_dict_into, save_pretrained
from z3d.backbones.worldmirror import (
    WORLDMIRROR_DROP_PREFIXES,
    WorldMirror,
    WorldMirrorConfig,
    WorldMirrorPriors,
    normalize_depth_prior,
    pose_prior,
    worldmirror,
    worldmirror_remap,
    worldmirror_tiny_config,
)
from z3d.utils.config import config_from_dict, config_to_dict

# z3d name -> upstream name, transcribed from VGGT.md §10 (independent of the remap table).
_TO_UPSTREAM = [
    ("aggregator.camera_token", "visual_geometry_transformer.cam_token"),
    ("aggregator.register_token", "visual_geometry_transformer.reg_token"),
    ("aggregator.", "visual_geometry_transformer."),
    ("camera_head.trunk.", "cam_head.refine_net."),
    ("camera_head.trunk_norm.", "cam_head.out_norm."),
    ("camera_head.empty_pose_tokens", "cam_head.init_token"),
    ("camera_head.embed_pose.", "cam_head.param_embed."),
    ("camera_head.poseLN_modulation.", "cam_head.adapt_norm_gen."),
    ("camera_head.pose_branch.", "cam_head.param_predictor."),
    ("camera_head.", "cam_head."),
    ("point_head.", "pts_head."),
    ("normal_head.", "norm_head."),
]


def _to_upstream(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = {}
    for key, value in state.items():
        new = next((up + key[len(ours) :] for ours, up in _TO_UPSTREAM if key.startswith(ours)), key)
        out[new] = value
    return out


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    model = WorldMirror(worldmirror_tiny_config()).eval()
    with torch.no_grad():  # non-trivial special tokens, so that their placement matters
        model.aggregator.camera_token.normal_()
        model.aggregator.register_token.normal_()
    return model


def _priors(B: int, S: int, H: int = 28, W: int = 42) -> WorldMirrorPriors:
    g = torch.Generator().manual_seed(1)
    angles = torch.rand(B, S, 3, generator=g)
    from z3d.geometry.pose_encoding import quat_to_mat

    R = quat_to_mat(torch.cat([angles, torch.ones(B, S, 1)], dim=-1))  # [B, S, 3, 3]
    world_from_cam = torch.eye(4).repeat(B, S, 1, 1)
    world_from_cam[..., :3, :3] = R
    world_from_cam[..., :3, 3] = torch.randn(B, S, 3, generator=g) * 3
    K = torch.tensor([[40.0, 0, W / 2], [0, 38.0, H / 2], [0, 0, 1]]).repeat(B, S, 1, 1)
    depth = torch.rand(B, S, H // 2, W // 2, generator=g) * 4 + 0.5
    return WorldMirrorPriors(world_from_cam=world_from_cam, K=K, depth=depth)


def test_full_size_keys_and_shapes_match_upstream():
    path = SHARED_REFERENCE / "worldmirror_state_dict_shapes.json"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    official: dict[str, list[int]] = json.loads(path.read_text())
    model = worldmirror(device="meta")
    assert all(p.is_meta for p in model.parameters())  # nothing allocated
    dropped = {k for k in official if k.startswith(WORLDMIRROR_DROP_PREFIXES)}
    assert {k.split(".")[0] for k in dropped} == {"gs_head", "gs_renderer"} and len(dropped) == 67
    kept = {k: v for k, v in official.items() if k not in dropped}
    remapped = worldmirror_remap(kept)
    assert len(remapped) == len(kept) == 1477  # the remap is one-to-one
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    assert sorted(set(ours) ^ set(remapped)) == []
    assert {k: v for k, v in ours.items() if v != remapped[k]} == {}
    assert sum(p.numel() for p in model.parameters()) == sum(math.prod(v) for v in kept.values())
    # The real loading path: upstream names -> remap -> explicit drop -> strict load.
    upstream = {k: torch.empty(v, device="meta") for k, v in official.items()}
    report = load_state_dict_into(
        model, upstream, source=str(path), remap=worldmirror_remap, drop_prefixes=WORLDMIRROR_DROP_PREFIXES
    )
    assert set(report.dropped) == dropped and report.num_tensors == 1477


def test_remap_roundtrips_and_passes_z3d_names(tiny):
    ours = tiny.state_dict()
    assert worldmirror_remap(_to_upstream(ours)).keys() == ours.keys()
    assert worldmirror_remap(dict(ours)).keys() == ours.keys()  # idempotent on z3d names


def test_protocol_and_layout(tiny):
    assert isinstance(tiny, TokenBackbone)
    assert tiny.patch_start_idx == 7 and tiny.patch_size == 14
    assert tiny.tap_layers == tiny.config.out_indices and len(tiny.tap_layers) == 4
    assert tiny.token_dim == 2 * tiny.config.aggregator.embed_dim
    full = worldmirror(device="meta")
    assert full.tap_layers == (4, 11, 17, 23) and full.patch_start_idx == 7
    assert full.tap_layers[full.target_tap] == 17


@pytest.mark.parametrize("B,S", [(1, 1), (2, 3)])
def test_shapes(tiny, B, S):
    H, W = 28, 42
    with torch.no_grad():
        out = tiny(torch.rand(B, S, 3, H, W), priors=_priors(B, S))
    h, w = 2, 3
    assert out.depth.shape == (B, S, H, W) and out.depth_conf.shape == (B, S, H, W)
    assert out.world_points.shape == (B, S, H, W, 3) and out.world_points_conf.shape == (B, S, H, W)
    assert out.normals.shape == (B, S, H, W, 3) and out.normals_conf.shape == (B, S, H, W)
    assert out.pose_enc.shape == (B, S, 9) and len(out.pose_enc_list) == 4
    assert out.tokens.grid == (h, w) and out.tokens.image_size == (H, W)
    assert len(out.tokens.taps) == 4 and out.tokens.all_layers is None
    assert all(t.shape == (B, S, 7 + h * w, tiny.token_dim) for t in out.tokens.taps)
    assert out.tokens.special_tokens.shape == (B, S, 7, tiny.token_dim)
    assert (out.depth > 0).all() and (out.depth_conf >= 1).all()
    torch.testing.assert_close(out.normals.norm(dim=-1), torch.ones(B, S, H, W))


def test_interface_matches_forward(tiny):
    images = torch.rand(1, 2, 3, 28, 42)
    with torch.no_grad():
        out = tiny(images)
        pred = tiny.decode_depth(out.tokens.patch_taps(), grid=out.tokens.grid)
        cams = tiny.predict_cameras(out.tokens)
        every = tiny.encode(images, return_all_layers=True)
        subset = fill_taps(
            {tiny.target_tap: out.tokens.patch_taps()[tiny.target_tap]}, num_taps=4, fill="replicate"
        )
        single = tiny.decode_depth(subset, grid=out.tokens.grid)
    torch.testing.assert_close(pred.depth, out.depth)
    torch.testing.assert_close(cams.pose_enc, out.pose_enc)
    assert cams.cam_from_world.shape == (1, 2, 4, 4) and cams.K.shape == (1, 2, 3, 3)
    assert len(every.all_layers) == tiny.config.aggregator.depth
    for tap, layer in zip(out.tokens.taps, tiny.tap_layers):
        torch.testing.assert_close(every.all_layers[layer], tap, rtol=0, atol=0)
    assert single.depth.shape == (1, 2, 28, 42) and not torch.equal(single.depth, pred.depth)


def _vggt_aggregator_with_prior_registers(tiny: WorldMirror, extra: torch.Tensor) -> Aggregator:
    """VGGT's aggregator with 6 registers: WorldMirror's 4 and then ``extra`` [1, 2, 2, C]."""
    cfg = tiny.config.aggregator
    vggt = Aggregator(AggregatorConfig(**{**cfg.__dict__, "num_register_tokens": 6})).eval()
    state = {
        k: v for k, v in tiny.aggregator.state_dict().items() if not k.startswith(("pose_", "ray_", "depth_"))
    }
    state["register_token"] = torch.cat([state["register_token"], extra], dim=2)  # [1, 2, 6, C]
    vggt.load_state_dict(state, strict=True)
    return vggt


def test_no_priors_is_vggt_with_two_zero_special_tokens(tiny):
    images = torch.rand(2, 3, 3, 28, 42)
    C = tiny.config.aggregator.embed_dim
    vggt = _vggt_aggregator_with_prior_registers(tiny, torch.zeros(1, 2, 2, C))
    with torch.no_grad():
        ours = tiny.aggregator(images, layers=tiny.tap_layers)
        ref = vggt(images)
    for mine, layer in zip(ours, tiny.tap_layers):
        torch.testing.assert_close(mine, ref[layer], rtol=1e-6, atol=1e-6)


def test_pose_and_ray_priors_are_the_two_extra_tokens(tiny):
    B, S = 1, 2  # frame 0 and frame 1 map onto VGGT's first-frame / other-frame tokens
    images = torch.rand(B, S, 3, 28, 42)
    full = _priors(B, S)
    priors = WorldMirrorPriors(world_from_cam=full.world_from_cam, K=full.K)
    with torch.no_grad():
        pose, ray, depth = tiny.aggregator.prior_tokens(
            priors, B, S, 28, 42, like=torch.zeros(1, 1, tiny.config.aggregator.embed_dim)
        )
        extra = torch.cat([pose, ray], dim=1).reshape(1, S, 2, -1)  # [1, 2, 2, C]
        vggt = _vggt_aggregator_with_prior_registers(tiny, extra)
        ours = tiny.aggregator(images, priors=priors, layers=tiny.tap_layers)
        ref = vggt(images)
        plain = tiny.aggregator(images, layers=tiny.tap_layers)
    assert depth is None
    for mine, layer in zip(ours, tiny.tap_layers):
        torch.testing.assert_close(mine, ref[layer], rtol=1e-6, atol=1e-6)
    assert not torch.allclose(ours[-1], plain[-1])


def test_prior_normalisations_are_invariant(tiny):
    priors = _priors(2, 3)
    p7 = pose_prior(priors.world_from_cam)
    assert p7.shape == (2, 3, 7) and (p7[..., :3] >= 0).all() and (p7[..., :3] <= 1).all()
    span = p7[..., :3].amax(dim=1) - p7[..., :3].amin(dim=1)  # widest axis spans [0.1, 0.9]
    torch.testing.assert_close(span.amax(dim=-1), torch.full((2,), 0.8))
    moved = priors.world_from_cam.clone()
    moved[..., :3, 3] = moved[..., :3, 3] * 7.5 + torch.tensor([3.0, -2.0, 10.0])
    torch.testing.assert_close(pose_prior(moved), p7, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(pose_prior(priors.world_from_cam[:, :1])[..., :3], torch.full((2, 1, 3), 0.5))
    depth = priors.depth.clone()
    depth[0, 0, 0, :4] = 0.0  # invalid pixels
    normed = normalize_depth_prior(depth, (28, 42))
    assert normed.shape == (2, 3, 28, 42) and normed.min() >= 0 and normed.max() <= 1
    torch.testing.assert_close(normalize_depth_prior(depth * 12.0, (28, 42)), normed)
    assert normalize_depth_prior(torch.zeros(1, 1, 28, 42), (28, 42)).abs().max() == 0
    images = torch.rand(2, 3, 3, 28, 42)
    with torch.no_grad():
        a = tiny.aggregator(images, priors=WorldMirrorPriors(depth=priors.depth), layers=[0])[0]
        b = tiny.aggregator(images, priors=WorldMirrorPriors(depth=priors.depth * 3), layers=[0])[0]
        c = tiny.aggregator(images, layers=[0])[0]
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)


def test_strict_loading_of_upstream_names(tiny):
    upstream = _to_upstream(tiny.state_dict())
    upstream["gs_head.norm.weight"] = torch.zeros(64)
    upstream["gs_renderer.gs_head.2.bias"] = torch.zeros(12)
    fresh = WorldMirror(tiny.config).eval()
    report = load_state_dict_into(
        fresh,
        upstream,
        source="wm.safetensors",
        remap=worldmirror_remap,
        drop_prefixes=WORLDMIRROR_DROP_PREFIXES,
    )
    assert report.dropped == ("gs_head.norm.weight", "gs_renderer.gs_head.2.bias")
    images = torch.rand(1, 2, 3, 28, 42)
    with torch.no_grad():
        torch.testing.assert_close(fresh(images).depth, tiny(images).depth)
    del upstream["visual_geometry_transformer.cam_token"]
    upstream["visual_geometry_transformer.bogus.weight"] = torch.zeros(1)
    with pytest.raises(CheckpointError) as err:
        load_state_dict_into(
            fresh,
            upstream,
            source="wm.safetensors",
            remap=worldmirror_remap,
            drop_prefixes=WORLDMIRROR_DROP_PREFIXES,
        )
    msg = str(err.value)
    assert "wm.safetensors" in msg and "aggregator.camera_token" in msg and "aggregator.bogus.weight" in msg


def test_config_roundtrip(tiny, tmp_path):
    cfg = tiny.config
    assert config_from_dict(WorldMirrorConfig, json.loads(json.dumps(config_to_dict(cfg)))) == cfg
    loaded = load_pretrained(save_pretrained(tiny, tmp_path / "wm", arch="worldmirror"))
    assert loaded.config == cfg
    images = torch.rand(1, 2, 3, 28, 28)
    with torch.no_grad():
        torch.testing.assert_close(loaded(images).normals, tiny(images).normals)


def test_raises(tiny):
    with pytest.raises(ValueError, match="multiples of the patch size"):
        tiny(torch.rand(1, 1, 3, 30, 42))
    with pytest.raises(ValueError, match="images"):
        tiny(torch.rand(1, 1, 4, 28, 42))
    images = torch.rand(1, 2, 3, 28, 42)
    with pytest.raises(ValueError, match="non-empty"):
        tiny.aggregator(images, layers=[])
    with pytest.raises(ValueError, match="priors.K"):
        tiny(images, priors=WorldMirrorPriors(K=torch.eye(3).repeat(1, 3, 1, 1)))
    bad_pose = torch.eye(4).repeat(1, 2, 1, 1)
    bad_pose[0, 1, 0, 0] = 2.0  # not a rotation
    with pytest.raises(ValueError, match="priors.world_from_cam"):
        tiny(images, priors=WorldMirrorPriors(world_from_cam=bad_pose))
    cfg = worldmirror_tiny_config()
    with pytest.raises(ValueError, match="out_indices"):
        WorldMirrorConfig(**{**cfg.__dict__, "out_indices": (0, 1, 2, 9)})
    with pytest.raises(ValueError, match="normal_head"):
        WorldMirrorConfig(**{**cfg.__dict__, "normal_head": WorldMirrorConfig().normal_head})  # dim_in 2048
