"""Z3DPipeline: shapes, persistence, determinism, scale resolution (DECISIONS §5), K rescaling, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from z3d.backbones.preprocess import preprocess_images
from z3d.backbones.vggt import VGGT, vggt_toy_config
from z3d.data.overlap import look_at
from z3d.diffusion.dit import dit_tiny
from z3d.model import Z3DConfig, Z3DModel
from z3d.pipeline import PreprocessConfig, Z3DPipeline, preprocess_intrinsics, preprocessed_size


class _RandomFovPipeline(Z3DPipeline):
    """A random backbone's field-of-view estimate is noise: these tests skip the FoV check."""

    def __call__(self, *args, **kwargs):
        return super().__call__(*args, **{"fov_tolerance": None, **kwargs})


def tiny_pipeline(seed: int = 0, *, camera_conditioning: str = "pose12") -> Z3DPipeline:
    """A random tiny Z3D whose denoiser is perturbed off its zero init (so poses matter)."""
    import dataclasses

    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    backbone = VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=56))
    dit = dataclasses.replace(dit_tiny(64, depth=1, num_heads=2), camera_conditioning=camera_conditioning)
    model = Z3DModel(Z3DConfig(backbone_arch="vggt_toy", dit=dit), backbone)
    with torch.no_grad():
        for p in model.denoiser.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=gen))
    return _RandomFovPipeline(model, preprocess=PreprocessConfig(target_size=56), mixed_precision="no")


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def pipe() -> Z3DPipeline:
    return tiny_pipeline()


@pytest.fixture(scope="module")
def image_paths(tmp_path_factory) -> list:
    d = tmp_path_factory.mktemp("images")
    rng = np.random.default_rng(0)
    paths = []
    for i in range(2):
        path = d / f"src{i}.png"
        Image.fromarray(rng.integers(0, 255, (42, 56, 3), dtype=np.uint8)).save(path)
        paths.append(path)
    return paths


def _cameras(num: int, *, scale: float = 1.0, offset: float = 0.0) -> torch.Tensor:
    """``num`` cameras on an arc looking at the origin; translations in units of ``scale``."""
    poses = []
    for i in range(num):
        a = 0.4 * i + offset
        eye = np.array([np.cos(a), np.sin(a), 0.3]) * 2.0
        poses.append(look_at(eye, np.zeros(3)))
    T = torch.from_numpy(np.stack(poses))
    T[:, :3, 3] *= scale
    return T


def _K(num: int, W: int = 56, H: int = 42) -> torch.Tensor:
    K = torch.tensor(
        [[40.0, 0.0, (W - 1) / 2], [0.0, 40.0, (H - 1) / 2], [0.0, 0.0, 1.0]], dtype=torch.float64
    )
    return K.expand(num, 3, 3).clone()


def _pixel_head_call() -> tuple[torch.Tensor, dict, dict]:
    """One source image, its camera and two square targets, and the conditional mean's options:
    the call the pixel heads' tests make."""
    images = torch.rand(1, 3, 56, 56, generator=torch.Generator().manual_seed(1))
    cams, K = _cameras(3), _K(2, W=56, H=56)
    call = dict(targets_cam_from_world=cams[1:], targets_K=K, source_cam_from_world=cams[:1])
    return images, call, dict(num_steps=2, seed=4, metric_scale=2.0, point_estimate="conditional_mean")


def test_smoke(pipe, image_paths):
    pred = pipe(image_paths[:1], targets_cam_from_world=_cameras(1), targets_K=_K(1), num_steps=2)
    assert pred.depth.shape == (1, 42, 56) and torch.isfinite(pred.depth).all() and (pred.depth > 0).all()


@pytest.mark.parametrize(("num_src", "num_tgt", "num_samples"), [(1, 1, 1), (2, 4, 3), (2, 3, 2)])
def test_shapes(pipe, image_paths, num_src, num_tgt, num_samples):
    pred = pipe(
        image_paths[:num_src],
        targets_cam_from_world=_cameras(num_tgt, offset=1.0),
        targets_K=_K(num_tgt),
        num_steps=2,
        num_samples=num_samples,
    )
    H, W = pred.image_size
    assert (H, W) == (42, 56)  # 56x42 sources: width 56, height round(42 / 14) * 14
    assert pred.depth.shape == pred.depth_conf.shape == (num_tgt, H, W)
    assert pred.depth_samples.shape == (num_samples, num_tgt, H, W)
    assert pred.targets_K.shape == (num_tgt, 3, 3) and pred.targets_cam_from_world.shape == (num_tgt, 4, 4)
    assert pred.source_depth.shape == pred.source_depth_conf.shape == (num_src, H, W)
    assert pred.source_cam_from_world.shape == (num_src, 4, 4) and pred.source_K.shape == (num_src, 3, 3)
    torch.testing.assert_close(pred.depth, pred.depth_samples.mean(dim=0))
    if num_samples == 1:
        assert pred.depth_std is None
    else:
        torch.testing.assert_close(pred.depth_std, pred.depth_samples.std(dim=0, correction=0))
        assert float(pred.depth_std.mean()) > 0  # independent samples differ
    assert pred.scale_source == "3dfm" and pred.scale == 1.0


def test_seed_determinism(pipe, image_paths):
    kw = dict(targets_cam_from_world=_cameras(2), targets_K=_K(2), num_steps=3)
    a, b = pipe(image_paths, seed=3, **kw), pipe(image_paths, seed=3, **kw)
    c = pipe(image_paths, seed=4, **kw)
    torch.testing.assert_close(a.depth, b.depth, rtol=0, atol=0)
    assert not torch.allclose(a.depth, c.depth)


def test_config_roundtrip(pipe, image_paths, tmp_path):
    pipe.save_pretrained(tmp_path / "pipe")
    assert sorted(p.name for p in (tmp_path / "pipe").iterdir()) == [
        "backbone",
        "config.json",
        "model.safetensors",
    ]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary leftovers
    loaded = type(pipe).from_pretrained(tmp_path / "pipe", mixed_precision="no")
    assert loaded.model.config == pipe.model.config and loaded.preprocess == pipe.preprocess
    kw = dict(targets_cam_from_world=_cameras(2), targets_K=_K(2), num_steps=2, num_samples=2)
    torch.testing.assert_close(loaded(image_paths, **kw).depth, pipe(image_paths, **kw).depth, rtol=0, atol=0)


def test_scale_order(pipe, image_paths):
    src = _cameras(2, offset=-0.5)
    kw = dict(targets_cam_from_world=_cameras(1), targets_K=_K(1), num_steps=1)
    depth = torch.full((2, 42, 56), 3.0)
    assert pipe(
        image_paths, metric_scale=2.0, source_depth=depth, source_cam_from_world=src, **kw
    ).scale_source == ("metric_scale")
    assert (
        pipe(image_paths, source_depth=depth, source_cam_from_world=src, **kw).scale_source == "source_depth"
    )
    assert pipe(image_paths, source_cam_from_world=src, **kw).scale_source == "source_poses"
    assert pipe(image_paths[:1], source_cam_from_world=src[:1], **kw).scale_source == "3dfm"  # 1 pose: no fit


def test_source_depth_sets_units(pipe, image_paths):
    source_depth = torch.rand(2, 30, 40) * 4 + 1  # any resolution: only source 0's median is used
    pred = pipe(
        image_paths,
        targets_cam_from_world=_cameras(1),
        targets_K=_K(1),
        source_depth=source_depth,
        num_steps=1,
    )
    torch.testing.assert_close(pred.source_depth[0].flatten().median(), source_depth[0].flatten().median())


@pytest.mark.parametrize("mode", ["metric_scale", "source_poses"])
def test_depth_in_user_units(pipe, image_paths, mode):
    """The same scene in units k times smaller gives depth exactly k times larger (same pose12)."""
    k = 2.5
    out = []
    for unit in (1.0, k):
        kw = dict(targets_cam_from_world=_cameras(2, scale=unit, offset=0.7), targets_K=_K(2), num_steps=3)
        if mode == "metric_scale":
            kw.update(metric_scale=1.7 * unit, source_cam_from_world=_cameras(2, scale=unit, offset=-0.4))
        else:
            kw.update(source_cam_from_world=_cameras(2, scale=unit, offset=-0.4))
        pred = pipe(image_paths, **kw)
        assert pred.scale_source == mode
        out.append(pred)
    torch.testing.assert_close(out[1].depth, k * out[0].depth, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(
        out[1].source_cam_from_world[:, :3, 3], k * out[0].source_cam_from_world[:, :3, 3]
    )


def test_pose_conditioning_matters(pipe, image_paths):
    kw = dict(targets_K=_K(1), num_steps=3, seed=1)
    a = pipe(image_paths[:1], targets_cam_from_world=_cameras(1, offset=0.2), **kw).depth
    b = pipe(image_paths[:1], targets_cam_from_world=_cameras(1, offset=1.2), **kw).depth
    assert not torch.allclose(a, b)


@pytest.mark.parametrize(
    ("size", "mode"), [((56, 42), "crop"), ((40, 90), "crop"), ((90, 40), "pad"), ((40, 90), "pad")]
)
def test_preprocess_intrinsics_follow_the_pixels(size, mode):
    """A bright pixel lands where the rescaled K says, and a centred K stays centred."""
    W, H = size
    u, v = 0.7 * (W - 1), 0.3 * (H - 1)
    img = np.full((H, W, 3), 255, dtype=np.uint8)  # white, as the padding: only the dot is dark
    img[round(v) - 1 : round(v) + 2, round(u) - 1 : round(u) + 2] = 0
    out = preprocess_images([Image.fromarray(img)], mode=mode, target_size=56, patch_size=14)[
        0, 0
    ]  # [H', W']
    K = torch.tensor([[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    K2, grid = preprocess_intrinsics(K, (W, H), mode=mode, target_size=56, patch_size=14)
    assert grid == tuple(out.shape) == preprocessed_size((W, H), mode=mode, target_size=56, patch_size=14)
    # Pixel (u, v) of the original maps through the same affine map as the principal point.
    sx, sy = K2[0, 0] / K[0, 0], K2[1, 1] / K[1, 1]
    u2, v2 = K2[0, 2] + (u - K[0, 2]) * sx, K2[1, 2] + (v - K[1, 2]) * sy
    weights = (0.95 - out).clamp_min(0.0)
    rows, cols = torch.meshgrid(torch.arange(out.shape[0]), torch.arange(out.shape[1]), indexing="ij")
    centre = ((weights * cols).sum() / weights.sum(), (weights * rows).sum() / weights.sum())
    assert abs(float(centre[0]) - float(u2)) < 0.6 and abs(float(centre[1]) - float(v2)) < 0.6
    if mode == "crop" and H * 56 / W <= 56:
        # no crop: a centred principal point stays centred up to the height rounding to 14 px
        assert abs(float(K2[0, 2]) - (grid[1] - 1) / 2) < 1e-9


def test_raises(pipe, image_paths, tmp_path):
    good = dict(targets_cam_from_world=_cameras(1), targets_K=_K(1), num_steps=1)
    bad_pose = _cameras(1)
    bad_pose[0, :3, :3] *= 1.5
    with pytest.raises(ValueError, match="targets_cam_from_world"):
        pipe(image_paths, **{**good, "targets_cam_from_world": bad_pose})
    nan_K = _K(1)
    nan_K[0, 0, 2] = float("nan")
    with pytest.raises(ValueError, match="targets_K"):
        pipe(image_paths, **{**good, "targets_K": nan_K})
    with pytest.raises(ValueError, match="targets_K"):
        pipe(image_paths, **{**good, "targets_K": _K(2)})
    with pytest.raises(ValueError, match="source_cam_from_world"):
        pipe(image_paths, **good, source_cam_from_world=_cameras(1))
    with pytest.raises(ValueError, match="metric_scale"):
        pipe(image_paths, **good, metric_scale=-1.0)
    other = tmp_path / "other.png"
    Image.new("RGB", (40, 40)).save(other)
    with pytest.raises(ValueError, match=r"images\[1\].*differs"):
        pipe([image_paths[0], other], **good)
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"not an image")
    with pytest.raises(ValueError, match=r"images\[0\].*broken.jpg"):
        pipe([broken], **good)
    with pytest.raises(ValueError, match=r"targets_image_size\[0\].*aspect"):
        pipe(image_paths, **good, targets_image_size=(56, 56))


@pytest.mark.parametrize("conditioning", ["pose12", "rays", "rays_prior", "rays_warp", "rays_render"])
def test_target_intrinsics_reach_the_depth_only_with_ray_conditionings(conditioning: str) -> None:
    """The paper's pose12 ignores a target's K; rays (and the prior, the warped tokens) carry it."""
    pipe = tiny_pipeline(camera_conditioning=conditioning)
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(2, 3, 56, 56, generator=gen)
    cams = _cameras(3)
    depths = []
    for fx in (30.0, 60.0):
        K = torch.tensor([[[fx, 0.0, 27.5], [0.0, fx, 27.5], [0.0, 0.0, 1.0]]], dtype=torch.float64)
        pred = pipe(images, targets_cam_from_world=cams[2:], targets_K=K, source_cam_from_world=cams[:2],
                    num_steps=2, seed=0, fov_tolerance=None)  # fmt: skip  # pose12 would refuse fx 60
        depths.append(pred.depth)
    differs = (depths[0] - depths[1]).abs().max() > 1e-6
    assert bool(differs) == (conditioning != "pose12")


def test_solver_is_passed_to_the_sampler(pipe, image_paths, monkeypatch):
    import z3d.diffusion.sampling as sampling

    kw = dict(targets_cam_from_world=_cameras(1), targets_K=_K(1), num_steps=2, seed=3)
    seen = []
    real = sampling.sample_flow

    def spy(*args, **kwargs):
        seen.append(kwargs["solver"])
        return real(*args, **kwargs)

    monkeypatch.setattr(sampling, "sample_flow", spy)
    euler = pipe(image_paths[:1], **kw)
    heun = pipe(image_paths[:1], **kw, solver="heun")
    assert seen == ["euler", "heun"]
    assert not torch.allclose(euler.depth, heun.depth)  # 2 Heun steps evaluate the model 3 times
    assert torch.allclose(pipe(image_paths[:1], **kw, solver="heun").depth, heun.depth)  # seeded
    with pytest.raises(ValueError, match="solver.*known: euler, heun, unipc"):
        pipe(image_paths[:1], **kw, solver="ddim")


def _untrained_render_pipeline(fill: str) -> Z3DPipeline:
    """rays_render predicting clean tokens as a correction: untrained, it returns the rendered token."""
    import dataclasses

    torch.manual_seed(0)
    backbone = VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=56))
    dit = dataclasses.replace(
        dit_tiny(64, depth=1, num_heads=2), camera_conditioning="rays_render", prediction="sample", warp_residual=True
    )  # fmt: skip
    model = Z3DModel(Z3DConfig(backbone_arch="vggt_toy", dit=dit, fill=fill), backbone)
    return _RandomFovPipeline(model, preprocess=PreprocessConfig(target_size=56), mixed_precision="no")


def test_rendered_fill_decodes_the_rendered_views_other_taps(monkeypatch) -> None:
    """fill="rendered": the head reads the renderings' other taps beside the model's (replicate: its own)."""
    import z3d.pipeline as pipeline_module

    captured = []
    real = pipeline_module.render_target_taps

    def spy(*args, **kwargs):
        captured.append(real(*args, **kwargs))
        return captured[-1]

    monkeypatch.setattr(pipeline_module, "render_target_taps", spy)
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(2, 3, 56, 56, generator=gen)
    cams = _cameras(4)
    kw = dict(
        targets_cam_from_world=cams[2:],
        targets_K=_K(2, 56, 56),
        source_cam_from_world=cams[:2],
        num_steps=2,
        seed=0,
    )
    decoded = {}
    for fill in ("rendered", "replicate"):
        pipe = _untrained_render_pipeline(fill)  # the same weights (seed 0)
        backbone = pipe.model.backbone
        real_decode = backbone.decode_depth

        def decode_spy(taps, *, grid, fill=fill, real_decode=real_decode):
            decoded[fill] = [t.clone() for t in taps]
            return real_decode(taps, grid=grid)

        monkeypatch.setattr(backbone, "decode_depth", decode_spy)
        pipe(images, **kw)
    rendered = captured[-1]  # L x [1, S_tgt, P, C]
    assert len(rendered) == 4 and rendered[0].shape[:2] == (1, 2)
    target_tap = backbone.target_tap
    output = decoded["rendered"][target_tap]  # the model's clean tokens (the same weights, seed, noise)
    torch.testing.assert_close(output, rendered[target_tap], rtol=0, atol=1e-2)  # untrained: ~ the rendering
    for k in range(4):  # rendered: the renderings' other taps; replicate: the output everywhere
        if k != target_tap:
            torch.testing.assert_close(decoded["rendered"][k], rendered[k], rtol=0, atol=1e-6)
        torch.testing.assert_close(decoded["replicate"][k], output, rtol=0, atol=1e-6)
    assert (rendered[0] - output).abs().max() > 1e-3  # so the 1e-6 checks tell the two fills apart


def test_rendered_fill_is_refused_where_nothing_is_rendered() -> None:
    with pytest.raises(ValueError, match="fill 'rendered' needs dit.camera_conditioning 'rays_render'"):
        Z3DModel(
            Z3DConfig(backbone_arch="vggt_toy", dit=dit_tiny(64, depth=1, num_heads=2), fill="rendered"),
            VGGT(vggt_toy_config(embed_dim=32, depth=4, num_heads=2, img_size=56)),
        )
    model = _untrained_render_pipeline("rendered").model
    with pytest.raises(ValueError, match="needs the rendered views' tokens of all 4 taps"):
        model.decode(torch.zeros(1, 1, 16, 32), grid=(4, 4))


def test_reprojected_depth_and_seen_tolerance(image_paths) -> None:
    """The prediction carries the sources' z-buffered depth; seen_tolerance snaps agreeing samples to it."""
    import dataclasses

    pipe = tiny_pipeline()
    cams = _cameras(3)
    kw = dict(targets_cam_from_world=cams[:1], targets_K=_K(1), source_cam_from_world=cams[:1], num_steps=2,
              num_samples=2, metric_scale=3.0)  # fmt: skip
    plain = pipe(image_paths[:1], **kw)  # the target is source 0
    r = plain.reprojected_depth
    # Source 0 lands on most of itself (the random 3DFM's own K differs from the target's) at its
    # own depth, in the caller's units.
    assert r.shape == plain.depth.shape and (r > 0).float().mean() > 0.6
    seen = r > 0
    ratio = float(r[seen].median() / plain.source_depth[0].median())
    assert abs(ratio - 1) < 0.05
    turned = (
        torch.diag(torch.tensor([-1.0, 1.0, -1.0, 1.0], dtype=torch.float64)) @ cams[:1]
    )  # 180° about its y
    away = pipe(image_paths[:1], **{**kw, "targets_cam_from_world": turned})  # nothing lands
    assert float(away.reprojected_depth.abs().max()) == 0.0
    tol = 0.5
    pipe.model.config = dataclasses.replace(pipe.model.config, seen_tolerance=tol)
    snapped = pipe(image_paths[:1], **kw)
    samples = plain.depth_samples
    agree = seen[None] & ((samples - r[None]).abs() <= tol * r[None])
    assert 0 < int(agree.sum()) < agree.numel()
    torch.testing.assert_close(snapped.depth_samples, torch.where(agree, r[None], samples))
    torch.testing.assert_close(snapped.reprojected_depth, r)


def test_keep_seen_depth_and_its_config() -> None:
    from z3d.model import keep_seen_depth

    samples = torch.tensor([[[[1.0, 2.0, 3.0, 4.0]]], [[[1.5, 2.0, 3.3, 9.0]]]])  # [N=2, S=1, H=1, W=4]
    reprojected = torch.tensor([[[1.05, 0.0, 3.0, 5.0]]])  # pixel 1: nothing landed
    out = keep_seen_depth(samples, reprojected, 0.1)
    expected = torch.tensor([[[[1.05, 2.0, 3.0, 4.0]]], [[[1.5, 2.0, 3.0, 9.0]]]])
    torch.testing.assert_close(out, expected)
    dit = dit_tiny(64, depth=1, num_heads=2)
    for bad in (0.0, -1.0, float("inf"), True):
        with pytest.raises(ValueError, match="seen_tolerance"):
            Z3DConfig(backbone_arch="vggt_toy", dit=dit, seen_tolerance=bad)
    assert Z3DConfig(backbone_arch="vggt_toy", dit=dit, seen_tolerance=0.1).seen_tolerance == 0.1


def test_conditional_mean_is_the_first_steps_estimate_with_the_samples_spread(pipe, image_paths) -> None:
    """point_estimate="conditional_mean": depth is the 1-step sample's; samples and std are the N-step ones."""
    cams = _cameras(3)
    kw = dict(targets_cam_from_world=cams[1:], targets_K=_K(2), source_cam_from_world=cams[:1], num_samples=3,
              seed=5)  # fmt: skip
    sampled = pipe(image_paths[:1], num_steps=4, **kw)
    one_step = pipe(image_paths[:1], num_steps=1, **kw)
    mean = pipe(image_paths[:1], num_steps=4, point_estimate="conditional_mean", **kw)
    torch.testing.assert_close(mean.depth, one_step.depth_samples.mean(dim=0))
    torch.testing.assert_close(mean.depth_samples, sampled.depth_samples)
    torch.testing.assert_close(mean.depth_std, sampled.depth_std)
    assert not torch.allclose(mean.depth, sampled.depth)  # the 4-step samples' mean is another map
    # The model's config sets the default; the call overrides it.
    import dataclasses

    config = pipe.model.config
    try:
        pipe.model.config = dataclasses.replace(config, point_estimate="conditional_mean")
        torch.testing.assert_close(pipe(image_paths[:1], num_steps=4, **kw).depth, mean.depth)
        torch.testing.assert_close(
            pipe(image_paths[:1], num_steps=4, point_estimate="samples", **kw).depth, sampled.depth
        )
    finally:
        pipe.model.config = config
    with pytest.raises(ValueError, match="point_estimate: unknown 'median'"):
        pipe(image_paths[:1], num_steps=1, point_estimate="median", **kw)
    with pytest.raises(ValueError, match="point_estimate"):
        Z3DConfig(backbone_arch="vggt_toy", dit=dit_tiny(64, depth=1, num_heads=2), point_estimate="median")


@pytest.mark.parametrize("point_estimate", ["samples", "conditional_mean"])
def test_mirror_average_is_the_mirrored_worlds_estimate_flipped_back_and_averaged(point_estimate) -> None:
    """mirror_average: depth = (call + flipped call on flipped images and mirrored cameras) / 2."""
    import dataclasses

    from z3d.geometry.cameras import mirror_cam_from_world, mirror_intrinsics

    pipe = tiny_pipeline(3, camera_conditioning="rays_render")
    images = torch.rand(1, 3, 56, 56, generator=torch.Generator().manual_seed(1))  # at the backbone's size
    cams, K = _cameras(3), _K(2, W=56, H=56)
    kw = dict(num_steps=3, num_samples=2, seed=4, metric_scale=2.0, point_estimate=point_estimate)
    plain = pipe(images, targets_cam_from_world=cams[1:], targets_K=K, source_cam_from_world=cams[:1], **kw)
    # The mirrored pass of the conditional mean is one sample of one step: its first estimate.
    mirror_kw = {**kw, "num_steps": 1, "num_samples": 1} if point_estimate == "conditional_mean" else kw
    mirrored = pipe(
        images.flip(-1), targets_cam_from_world=mirror_cam_from_world(cams[1:]),
        targets_K=mirror_intrinsics(K, 56), source_cam_from_world=mirror_cam_from_world(cams[:1]), **mirror_kw,
    )  # fmt: skip
    # The random model is not mirror-symmetric, so the average is a third map.
    assert not torch.allclose(mirrored.depth.flip(-1), plain.depth)
    config = pipe.model.config
    try:
        pipe.model.config = dataclasses.replace(config, mirror_average=True)
        both = pipe(images, targets_cam_from_world=cams[1:], targets_K=K, source_cam_from_world=cams[:1], **kw)  # fmt: skip
    finally:
        pipe.model.config = config
    torch.testing.assert_close(both.depth, 0.5 * (plain.depth + mirrored.depth.flip(-1)))
    torch.testing.assert_close(both.depth_samples, plain.depth_samples)  # the spread stays the call's
    torch.testing.assert_close(both.depth_std, plain.depth_std)
    with pytest.raises(ValueError, match="mirror_average"):
        Z3DConfig(backbone_arch="vggt_toy", dit=dit_tiny(64, depth=1, num_heads=2), mirror_average="yes")


@pytest.mark.parametrize("fill_inputs", [False, True])
def test_error_head_reports_the_expected_error_of_the_conditional_mean_and_round_trips(
    tmp_path, fill_inputs
) -> None:
    """depth_error = exp(head(error_inputs)) * depth; the depth is the head-less model's; saved and
    loaded strictly; with or without the nearest landed pixel's maps."""
    import dataclasses

    from z3d.heads.error import ErrorHeadConfig
    from z3d.probes.error_task import with_error_head

    plain = tiny_pipeline(5, camera_conditioning="rays_render")
    head = ErrorHeadConfig(token_dim=64, patch_size=14, hidden_dim=16, fill_inputs=fill_inputs)
    pipe = with_error_head(plain, head, seed=3)
    with torch.no_grad():
        for p in pipe.model.error_head.conv2.parameters():  # off its constant start
            p.normal_(generator=torch.Generator().manual_seed(2))
    images, call, kw = _pixel_head_call()
    pred = pipe(images, **call, **kw, return_error_inputs=True)
    ref = plain(images, **call, **kw)
    torch.testing.assert_close(pred.depth, ref.depth)  # the head never changes the depth
    assert ref.depth_error is None and ref.error_inputs is None
    inputs = pred.error_inputs
    assert len(inputs.tokens) == 2 and inputs.pixels.shape == (2, 3, 56, 56)
    torch.testing.assert_close(inputs.depth, pred.depth)
    log_b = pipe.model.error_head([t[None] for t in inputs.tokens], inputs.pixels[None], grid=(4, 4))[0]
    torch.testing.assert_close(pred.depth_error, log_b.exp() * pred.depth)
    assert float(pred.depth_error.std()) > 0
    assert pipe(images, **call, **{**kw, "point_estimate": "samples"}).depth_error is None
    with pytest.raises(ValueError, match="conditional_mean"):
        pipe(images, **call, **{**kw, "point_estimate": "samples"}, return_error_inputs=True)
    # mirror_average averages the two passes' expected errors as it averages their depths
    pipe.model.config = dataclasses.replace(pipe.model.config, mirror_average=True)
    both = pipe(images, **call, **kw)
    assert not torch.allclose(both.depth_error, pred.depth_error)
    pipe.save_pretrained(tmp_path / "with_head")
    loaded = type(pipe).from_pretrained(tmp_path / "with_head", mixed_precision="no")
    assert loaded.model.config.error_head == head
    torch.testing.assert_close(loaded(images, **call, **kw).depth_error, both.depth_error)
    with pytest.raises(ValueError, match="rendered view"):
        dataclasses.replace(
            pipe.model.config, dit=dataclasses.replace(pipe.model.config.dit, camera_conditioning="rays")
        )


def test_refiner_corrects_the_conditional_mean_before_the_error_head_and_round_trips(tmp_path) -> None:
    """depth = d̂ · exp(δ(error_inputs)); depth_error = b · that depth; the samples are the refiner-less model's."""
    import dataclasses

    from z3d.heads.error import ErrorHeadConfig
    from z3d.heads.refine import DepthRefiner, DepthRefinerConfig
    from z3d.probes.error_task import with_error_head

    plain = tiny_pipeline(5, camera_conditioning="rays_render")
    torch.manual_seed(0)
    refiner = DepthRefiner(
        DepthRefinerConfig(token_dim=64, patch_size=14, num_token_inputs=2, conv_channels=4)
    )
    with torch.no_grad():
        for p in refiner.conv_out.parameters():  # off its identity start
            p.normal_(std=0.05, generator=torch.Generator().manual_seed(2))
    head = ErrorHeadConfig(token_dim=64, patch_size=14, hidden_dim=16)
    pipe = with_error_head(plain, head, seed=3, refiner=refiner)
    images, call, kw = _pixel_head_call()
    pred = pipe(images, **call, **kw, return_error_inputs=True)
    ref = plain(images, **call, **kw)
    inputs = pred.error_inputs
    torch.testing.assert_close(inputs.depth, ref.depth)  # the inputs are the unrefined estimate's
    with torch.no_grad():
        delta = refiner(
            [t[None] for t in inputs.tokens], inputs.pixels[None], inputs.depth[None], grid=(4, 4)
        )[0]
        log_b = pipe.model.error_head([t[None] for t in inputs.tokens], inputs.pixels[None], grid=(4, 4))[0]
    assert float(delta.abs().max()) > 1e-3
    torch.testing.assert_close(pred.depth, ref.depth * delta.exp())
    torch.testing.assert_close(pred.depth_error, log_b.exp() * pred.depth)
    torch.testing.assert_close(
        pred.depth_samples, ref.depth_samples
    )  # the refiner reads the conditional mean only
    assert pred.refined is not None and pred.refined.tolist() == [True, True] and ref.refined is None
    samples = pipe(images, **call, **{**kw, "point_estimate": "samples"})
    torch.testing.assert_close(
        samples.depth, plain(images, **call, **{**kw, "point_estimate": "samples"}).depth
    )
    assert samples.refined is None  # the refiner reads the conditional mean only
    # gated so tightly that no view's sources agree: every view left as it is, and said so
    tight = DepthRefiner(dataclasses.replace(refiner.config, max_view_gap=1e-9))
    tight.load_state_dict(refiner.state_dict())
    gated = with_error_head(plain, head, seed=3, refiner=tight)(images, **call, **kw)
    assert gated.refined.tolist() == [False, False]
    torch.testing.assert_close(gated.depth, ref.depth)
    pipe.save_pretrained(tmp_path / "with_refiner")
    loaded = type(pipe).from_pretrained(tmp_path / "with_refiner", mixed_precision="no")
    assert loaded.model.config.refiner == refiner.config
    torch.testing.assert_close(loaded(images, **call, **kw).depth, pred.depth)
