"""Sequence mining: thresholds, determinism, storage in scene.json, and the ``z3d data`` CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from z3d.cli.data import app
from z3d.data.mining import MiningConfig, mine_scene, mine_sequences, sample_sequence, sequence_score
from z3d.data.overlap import box_room_scene
from z3d.data.scene import read_scene, update_scene, write_scene


def _random_overlap(num_views: int, seed: int) -> np.ndarray:
    """A symmetric co-visibility-like matrix that decays with view distance along a walk."""
    rng = np.random.default_rng(seed)
    idx = np.arange(num_views)
    C = np.exp(-np.abs(idx[:, None] - idx[None, :]) / 4.0) * rng.uniform(0.7, 1.0, (num_views, num_views))
    C = np.minimum(C, C.T).astype(np.float32)
    np.fill_diagonal(C, 1.0)
    return C


def test_thresholds_respected() -> None:
    C = _random_overlap(40, seed=0)
    cfg = MiningConfig(settings=((1, 1), (2, 4), (3, 2)), sequences_per_anchor=2)
    mined = mine_sequences(C, config=cfg)
    assert set(mined) == {f"{s}:{b}" for s in ("1to1", "2to4", "3to2") for b in ("high", "low")}
    bands = {name: (lo, hi) for name, lo, hi in cfg.buckets}
    for key, seqs in mined.items():
        setting, bucket = key.split(":")
        k, m = (int(v) for v in setting.split("to"))
        lo, hi = bands[bucket]
        assert seqs, key
        for seq in seqs:
            assert len(seq) == k + m and len(set(seq)) == k + m
            sources, targets = seq[:k], seq[k:]
            best = C[np.ix_(sources, targets)].max(axis=0)
            assert np.all((best >= lo) & (best < hi)), (key, seq)
            for s in sources[1:]:
                assert cfg.source_range[0] <= C[sources[0], s] < cfg.source_range[1]
            assert lo <= sequence_score(C, seq, k) < hi
        assert len({tuple(s) for s in seqs}) == len(seqs)  # no duplicates


def test_deterministic_and_seeded() -> None:
    C = _random_overlap(30, seed=1)
    a = mine_sequences(C, config=MiningConfig(seed=3))
    b = mine_sequences(C, config=MiningConfig(seed=3))
    c = mine_sequences(C, config=MiningConfig(seed=4))
    assert a == b and a != c
    # Restricting candidates restricts every index.
    cand = np.arange(0, 30, 2)
    sub = mine_sequences(C, config=MiningConfig(seed=3), candidates=cand)
    assert all(v in set(cand) for seqs in sub.values() for seq in seqs for v in seq)


def test_sample_sequence_impossible_and_config_errors() -> None:
    C = _random_overlap(6, seed=2)
    rng = np.random.default_rng(0)
    assert sample_sequence(C, 0, 1, 8, target_range=(0.1, 0.95), source_range=(0.3, 0.95), rng=rng) is None
    assert sample_sequence(C, 0, 1, 1, target_range=(0.99, 1.0), source_range=(0.3, 0.95), rng=rng) is None
    with pytest.raises(ValueError, match="buckets"):
        MiningConfig(buckets=(("high", 0.9, 0.5),))
    with pytest.raises(ValueError, match="settings"):
        MiningConfig(settings=((0, 1),))


def test_mine_scene_writes_scene_json(tmp_path: Path) -> None:
    scene_dir = write_scene(box_room_scene("room_000", num_views=10, seed=1), tmp_path)
    update_scene(scene_dir, sequences={"3to1": [[0, 1, 2, 3]], "1to1": [[0, 9]]})
    counts = mine_scene(scene_dir, mining_config=MiningConfig(seed=7))
    scene = read_scene(scene_dir)
    assert scene.overlap is not None and scene.overlap.shape == (10, 10)
    assert scene.sequences["3to1"] == [[0, 1, 2, 3]]  # other settings are kept
    assert "1to1" not in scene.sequences  # a mined setting replaces its old keys
    assert {k: len(v) for k, v in scene.sequences.items() if k != "3to1"} == counts
    assert counts["1to1:high"] > 0
    assert scene.meta["mining"]["seed"] == 7 and scene.meta["overlap"]["num_views_used"] == 10
    # Same config: the overlap file is reused, the mining is reproducible.
    mtime = (scene_dir / "overlap.npy").stat().st_mtime_ns
    assert mine_scene(scene_dir, mining_config=MiningConfig(seed=7)) == counts
    assert (scene_dir / "overlap.npy").stat().st_mtime_ns == mtime
    assert read_scene(scene_dir).sequences == scene.sequences


def test_cli_mine_and_convert(tmp_path: Path) -> None:
    for idx in range(2):
        write_scene(box_room_scene(f"room_{idx:03d}", num_views=6, seed=idx), tmp_path)
    runner = CliRunner()
    result = runner.invoke(app, ["mine", "--root", str(tmp_path), "--settings", "1to1,1to2", "--seed", "1"])
    assert result.exit_code == 0, result.output
    assert "mined 2 scenes" in result.output and "1to2:high" in result.output
    assert "1to2:low" in read_scene(tmp_path / "train" / "room_001").sequences
    bad = runner.invoke(app, ["mine", "--root", str(tmp_path), "--settings", "1to1:high"])
    assert bad.exit_code != 0
    empty = runner.invoke(app, ["mine", "--root", str(tmp_path / "nothing")])
    assert empty.exit_code == 1
    unknown = runner.invoke(
        app, ["convert", "no_such_dataset", "--src", str(tmp_path), "--out", str(tmp_path / "o")]
    )
    assert unknown.exit_code != 0
    assert "no_such_dataset" in unknown.output
