"""Scene generation end to end: determinism, fallback furniture, scene files, attribution, CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from z3d.data.scene import list_scenes, read_scene
from z3d.world.attribution import (
    ATTRIBUTION_FILE,
    AttributionRecord,
    records_from_meta,
    render_markdown,
    write_attribution_file,
)
from z3d.world.generate import (
    WorldConfig,
    furniture_library,
    generate_dataset,
    generate_scene,
    is_monastery_scene,
    scene_rng,
    uses_fallback,
)
from z3d.world.monastery import monastery_path


def test_same_seed_same_arrays(tiny_config: WorldConfig) -> None:
    a = generate_scene(tiny_config, 0)
    b = generate_scene(tiny_config, 0)
    for field in ("images", "depth", "ldi", "instance", "K", "cam_from_world"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert a.meta == b.meta
    c = generate_scene(replace(tiny_config, seed=tiny_config.seed + 1), 0)
    assert not np.array_equal(a.depth, c.depth)


def test_split_and_index_change_the_scene() -> None:
    draws = {(s, i): scene_rng(0, s, i).random() for s in ("train", "test", "ood") for i in range(3)}
    assert len(set(draws.values())) == len(draws)


def test_fallback_scene_contents(tiny_config: WorldConfig) -> None:
    assert uses_fallback(tiny_config)
    scene = generate_scene(tiny_config, 1)
    N, L = tiny_config.num_views, tiny_config.render.ldi_layers
    assert scene.images.shape == (N, 32, 32, 3) and scene.ldi.shape == (N, L, 32, 32)
    assert scene.meta["furniture_source"] == "procedural" and scene.meta["kind"] == "room"
    assert scene.units == "m" and scene.is_metric
    # A closed room: every pixel sees a surface; LDI layers are ordered; layer 0 is the depth.
    assert (scene.depth > 0).all()
    np.testing.assert_array_equal(scene.ldi[:, 0], scene.depth)
    both = (scene.ldi[:, 1:] > 0) & (scene.ldi[:, :-1] > 0)
    assert np.all(scene.ldi[:, 1:][both] >= scene.ldi[:, :-1][both])
    # Depth stays inside the room's diagonal.
    room = scene.meta["room"]
    assert scene.depth.max() < np.hypot(np.hypot(room["width_m"], room["depth_m"]), room["height_m"])
    ids = {entry["id"]: entry for entry in scene.meta["instances"]}
    seen = set(np.unique(scene.instance)) - {-1}
    assert seen <= set(ids) and any(
        ids[i]["kind"] != "floor" and not ids[i]["kind"].startswith("wall") for i in seen
    )
    assert scene.meta["trajectory"].count("orbit") + scene.meta["trajectory"].count("far") == N
    np.testing.assert_allclose(scene.K[:, :2, 2], 15.5)


def test_env_var_forces_fallback(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("Z3D_FURNITURE_DIR", "")
    assert uses_fallback(WorldConfig(furniture_root="auto"))


def test_end_to_end_writes_readable_scenes(tiny_config: WorldConfig, tmp_path: Path) -> None:
    done = []
    summaries = generate_dataset(tiny_config, tmp_path, num_scenes=2, workers=1, on_done=done.append)
    assert [s.name for s in summaries] == ["train_s3_00000", "train_s3_00001"] and len(done) == 2
    dirs = list_scenes(tmp_path, "train")
    assert len(dirs) == 2
    for scene_dir in dirs:
        scene = read_scene(scene_dir)
        assert scene.ldi.shape == (4, 4, 32, 32) and scene.instance.dtype == np.int32
        assert scene.valid.all()
    assert (tmp_path / ATTRIBUTION_FILE).read_text().startswith("# Attribution")
    # Generating again replaces scenes atomically with identical content.
    before = np.load(dirs[0] / "depth.npy")
    generate_dataset(tiny_config, tmp_path, num_scenes=1, workers=1)
    np.testing.assert_array_equal(np.load(dirs[0] / "depth.npy"), before)


def test_parallel_workers_match_serial(tiny_config: WorldConfig, tmp_path: Path) -> None:
    """Spawned worker processes produce exactly what the serial path produces."""
    config = replace(tiny_config, num_views=2, width=16, height=16)
    generate_dataset(config, tmp_path / "par", num_scenes=2, workers=2)
    serial = generate_scene(config, 1)
    parallel = read_scene(tmp_path / "par" / "train" / serial.name)
    np.testing.assert_array_equal(np.asarray(parallel.images), serial.images)
    np.testing.assert_array_equal(np.asarray(parallel.ldi), serial.ldi)


def test_attribution_records_and_markdown(tmp_path: Path) -> None:
    cc_by = AttributionRecord(
        name="Sofa | big",
        creator="Jane",
        licence="Creative Commons Attribution 3.0",
        collection="Scopia",
        item_id="s#1",
    )
    cc0 = AttributionRecord(
        name="Cup", creator="Bob", licence="Public domain", collection="BlendSwap-CC-0", item_id="b#2"
    )
    assert cc_by.needs_attribution and not cc0.needs_attribution
    meta = {"attribution": [cc_by.to_json(), cc0.to_json(), {"broken": True}]}
    assert records_from_meta(meta) == [cc_by, cc0]
    text = render_markdown([cc_by, cc0, cc_by])
    assert (
        text.count("Jane") == 1
        and "Sofa \\| big" in text
        and "## Scopia" in text
        and "## BlendSwap-CC-0" in text
    )
    scene_dir = tmp_path / "train" / "x"
    scene_dir.mkdir(parents=True)
    (scene_dir / "scene.json").write_text(json.dumps({"meta": meta}))
    assert "Jane" in write_attribution_file(tmp_path).read_text()


def test_real_furniture_scene(furniture_root: Path, tmp_path: Path) -> None:
    """With the Debian package: a train room uses Sweet Home 3D models and credits them."""
    config = WorldConfig(
        split="train", seed=1, num_views=2, width=24, height=24, furniture_root=str(furniture_root)
    )
    scene = generate_scene(config, 0)
    assert scene.meta["furniture_source"] == "sweethome3d"
    assert set(scene.meta["collections"]) == {"Scopia", "BlendSwap-CC-0", "BlendSwap-CC-BY"}
    records = records_from_meta(scene.meta)
    assert records and all(r.collection in scene.meta["collections"] for r in records)
    ood = furniture_library(replace(config, split="ood"))
    assert ood.collections == ("KatorLegaz",) and {it.collection for it in ood.items} == {"KatorLegaz"}
    # An explicit collection list (the demo scenes: public-domain models only) overrides the split's.
    cc0 = replace(config, split="test", collections=("BlendSwap-CC-0",))
    assert furniture_library(cc0).collections == ("BlendSwap-CC-0",)
    records = records_from_meta(generate_scene(cc0, 0).meta)
    assert records and {r.licence for r in records} == {"Public domain"}


def test_monastery_only_when_installed(monkeypatch: pytest.MonkeyPatch, tiny_config: WorldConfig) -> None:
    ood = replace(tiny_config, split="ood", monastery_every=2)
    monkeypatch.setattr("z3d.world.generate.monastery_path", lambda: None)
    assert not any(is_monastery_scene(ood, i) for i in range(4))
    monkeypatch.setattr("z3d.world.generate.monastery_path", lambda: Path("/x.obj"))
    assert [is_monastery_scene(ood, i) for i in range(4)] == [False, True, False, True]
    assert not is_monastery_scene(tiny_config, 1), "only the ood split has the monastery"


@pytest.mark.skipif(monastery_path() is None, reason="pybullet_data is not installed")
def test_monastery_scene(tiny_config: WorldConfig) -> None:
    config = replace(tiny_config, split="ood", num_views=2, width=16, height=16, monastery_every=1)
    scene = generate_scene(config, 0)
    assert scene.meta["kind"] == "monastery" and records_from_meta(scene.meta)[0].licence == "zlib"
    assert (scene.depth > 0).mean() > 0.3  # the ground and buildings (the sky has no depth)


def test_cli_generate(tmp_path: Path) -> None:
    from z3d.cli.world import app

    result = CliRunner().invoke(
        app,
        ["generate", "--out", str(tmp_path), "--scenes", "1", "--views", "2", "--width", "20", "--height", "12",
         "--split", "test", "--workers", "1", "--ldi-layers", "2", "--no-furniture"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    scene = read_scene(list_scenes(tmp_path, "test")[0])
    assert scene.images.shape == (2, 12, 20, 3) and scene.ldi.shape == (2, 2, 12, 20)
    bad = CliRunner().invoke(app, ["generate", "--out", str(tmp_path), "--split", "val"])
    assert bad.exit_code != 0 and "split" in bad.output


def test_contact_sheet(tiny_config: WorldConfig, tmp_path: Path) -> None:
    from PIL import Image

    from z3d.world import contact_sheet

    scene = generate_scene(tiny_config, 0)
    path = contact_sheet([scene], tmp_path / "sheet.png", views_per_scene=2, scale=1)
    image = np.asarray(Image.open(path))
    # Two rows of RGB, depth, LDI 2-4 and instances (6 panels of 32 px plus padding).
    assert image.shape[1] == 6 * (32 + 4) + 4 and image.shape[0] > 2 * 32
    with pytest.raises(ValueError, match="no scenes"):
        contact_sheet([], tmp_path / "empty.png")


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"split": "val"}, "split"),
        ({"seed": -1}, "seed"),
        ({"num_views": 0}, "num_views"),
        ({"width": 4}, "width"),
    ],
)
def test_config_raises(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        WorldConfig(**kwargs)
