"""Mining source/target view tuples from a co-visibility matrix (DATA_EVAL §4.2 step 6).

A ``k -> m`` sequence is ``k`` source views (the first, the *anchor*, is the reference camera)
followed by ``m`` target views. Sources overlap the anchor within ``source_range`` (enough to
share a scene, not near duplicates). A target's *score* is its best co-visibility with any
source; each bucket keeps targets whose score lies in ``[lo, hi)``. The paper trains on strong
overlap and names low overlap as its limitation, so sequences are mined per bucket and stored
under ``"{k}to{m}:{bucket}"`` keys (``"2to4:high"``, ``"2to4:low"``).

Every draw uses its own generator seeded by ``(seed, k, m, bucket, anchor, repeat)``, so the
result does not depend on iteration order and is reproducible.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from z3d.data.overlap import OverlapConfig, scene_overlap, subsample_views
from z3d.data.scene import OVERLAP_FILE, parse_sequence_key, read_scene, update_scene


@dataclass(frozen=True, kw_only=True)
class MiningConfig:
    """Which sequences to mine and with which overlap thresholds.

    Attributes:
        settings: ``(num_sources, num_targets)`` pairs to mine.
        buckets: ``(name, lo, hi)``: targets whose best co-visibility with a source is in
            ``[lo, hi)``; ``hi`` < 1 also rejects near-duplicates of a source.
        source_range: ``[lo, hi)`` co-visibility of every further source with the anchor.
        sequences_per_anchor: draws per anchor view, setting and bucket (duplicates dropped).
        seed: base seed of all draws.
    """

    settings: tuple[tuple[int, int], ...] = ((1, 1), (2, 4))
    buckets: tuple[tuple[str, float, float], ...] = (("high", 0.5, 0.95), ("low", 0.1, 0.5))
    source_range: tuple[float, float] = (0.3, 0.95)
    sequences_per_anchor: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        for k, m in self.settings:
            if k < 1 or m < 1:
                raise ValueError(f"settings: need at least one source and one target, got {k}to{m}")
        for name, lo, hi in (*self.buckets, ("source_range", *self.source_range)):
            if not 0.0 <= lo < hi <= 1.0:
                raise ValueError(f"buckets: {name!r} needs 0 <= lo < hi <= 1, got [{lo}, {hi})")
        if self.sequences_per_anchor < 1:
            raise ValueError(f"sequences_per_anchor: must be >= 1, got {self.sequences_per_anchor}")


def _in_range(values: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    return (values >= bounds[0]) & (values < bounds[1])


def sample_sequence(
    overlap: np.ndarray,
    anchor: int,
    num_sources: int,
    num_targets: int,
    *,
    target_range: tuple[float, float],
    source_range: tuple[float, float],
    rng: np.random.Generator,
    candidates: np.ndarray | None = None,
) -> list[int] | None:
    """Draw one ``num_sources -> num_targets`` tuple anchored at ``anchor``.

    Args:
        overlap: symmetric co-visibility matrix.
        anchor: the first source (reference camera).
        num_sources: ``k``; further sources are drawn among views whose co-visibility with the
            anchor is in ``source_range``.
        num_targets: ``m``; targets are drawn without replacement among the non-source views
            whose best co-visibility with a source is in ``target_range``.
        target_range: ``[lo, hi)``.
        source_range: ``[lo, hi)``.
        rng: the generator of this draw.
        candidates: view indices allowed at all (default: every view).

    Returns:
        ``[s_0, ..., s_{k-1}, t_0, ..., t_{m-1}]``, or None when too few views qualify.

    Shapes:
        overlap [N, N].
    """
    N = overlap.shape[0]
    allowed = np.zeros(N, dtype=bool)
    allowed[np.arange(N) if candidates is None else candidates] = True
    allowed[anchor] = False
    sources = [anchor]
    for _ in range(num_sources - 1):
        ok = allowed & _in_range(overlap[anchor], source_range)
        # Each further source must not be a near duplicate of one already chosen.
        ok &= (overlap[sources] < source_range[1]).all(axis=0)
        pool = np.flatnonzero(ok)
        if pool.size == 0:
            return None
        pick = int(rng.choice(pool))
        sources.append(pick)
        allowed[pick] = False
    score = overlap[sources].max(axis=0)  # [N] best co-visibility with any source
    pool = np.flatnonzero(allowed & _in_range(score, target_range))
    if pool.size < num_targets:
        return None
    targets = rng.choice(pool, size=num_targets, replace=False)
    return sources + [int(t) for t in targets]


def sequence_score(overlap: np.ndarray, sequence: list[int], num_sources: int) -> float:
    """The weakest target's best co-visibility with a source: ``min_t max_s C[s, t]``."""
    sources, targets = sequence[:num_sources], sequence[num_sources:]
    return float(overlap[np.ix_(sources, targets)].max(axis=0).min())


def mine_sequences(
    overlap: np.ndarray, *, config: MiningConfig | None = None, candidates: np.ndarray | None = None
) -> dict[str, list[list[int]]]:
    """Mine every setting and bucket of ``config`` from one scene's co-visibility matrix.

    Args:
        overlap: symmetric co-visibility, diagonal 1.
        config: settings, thresholds and seed.
        candidates: views allowed as anchors, sources and targets (e.g. the evenly subsampled
            views the matrix was computed on); default all.

    Returns:
        ``{"{k}to{m}:{bucket}": [sequence, ...]}`` with one key per setting and bucket (lists may
        be empty), sequences in anchor order.

    Shapes:
        overlap [N, N].
    """
    cfg = config or MiningConfig()
    overlap = np.asarray(overlap, dtype=np.float32)
    anchors = np.arange(overlap.shape[0]) if candidates is None else np.asarray(candidates)
    mined: dict[str, list[list[int]]] = {}
    for k, m in cfg.settings:
        for bucket_idx, (bucket, lo, hi) in enumerate(cfg.buckets):
            seen: set[tuple[int, ...]] = set()
            found: list[list[int]] = []
            for anchor in anchors:
                for repeat in range(cfg.sequences_per_anchor):
                    rng = np.random.default_rng((cfg.seed, k, m, bucket_idx, int(anchor), repeat))
                    seq = sample_sequence(
                        overlap, int(anchor), k, m,
                        target_range=(lo, hi), source_range=cfg.source_range, rng=rng, candidates=anchors,
                    )  # fmt: skip
                    if seq is not None and tuple(seq) not in seen:
                        seen.add(tuple(seq))
                        found.append(seq)
            mined[f"{k}to{m}:{bucket}"] = found
    return mined


def sequence_bucket(key: str) -> str | None:
    """The bucket tag of a sequence key (``"2to4:low"`` -> ``"low"``; None when untagged)."""
    return parse_sequence_key(key)[2]


def mine_scene(
    scene_dir: Path,
    *,
    overlap_config: OverlapConfig | None = None,
    mining_config: MiningConfig | None = None,
    recompute_overlap: bool = False,
    device: str | None = None,
) -> dict[str, int]:
    """Compute (or reuse) a scene's ``overlap.npy``, mine its sequences and store both atomically.

    Mined keys replace earlier ones of the same setting; sequences under other keys (e.g. ones
    an adapter shipped) are kept. The parameters used are recorded in ``meta["overlap"]`` and
    ``meta["mining"]``.

    Returns:
        The number of sequences per mined key.
    """
    ocfg = overlap_config or OverlapConfig()
    mcfg = mining_config or MiningConfig()
    # The stored overlap is read only when it is to be reused: --recompute (or another config)
    # never touches it, and a declared but deleted overlap.npy is simply rebuilt.
    scene = read_scene(scene_dir, mmap=True, load_ldi=False, load_overlap=False)
    view_idx = subsample_views(scene.num_views, ocfg.max_views)
    stored = scene.meta.get("overlap", {})
    same_cfg = stored.get("config") == asdict(ocfg)
    overlap = None
    if not recompute_overlap and same_cfg and (Path(scene_dir) / OVERLAP_FILE).is_file():
        overlap = read_scene(scene_dir, mmap=True, load_ldi=False).overlap
    new_overlap = None
    if overlap is None:
        overlap, view_idx = scene_overlap(
            scene.depth, scene.K, scene.cam_from_world, config=ocfg, device=device
        )
        new_overlap = overlap
    mined = mine_sequences(overlap, config=mcfg, candidates=view_idx)
    mined_settings = {f"{k}to{m}" for k, m in mcfg.settings}
    kept = {
        key: seqs for key, seqs in (scene.sequences or {}).items() if key.split(":")[0] not in mined_settings
    }
    meta = {
        "overlap": {"config": asdict(ocfg), "num_views_used": int(len(view_idx))},
        "mining": {**asdict(mcfg), "settings": [list(s) for s in mcfg.settings],
                   "buckets": [list(b) for b in mcfg.buckets], "source_range": list(mcfg.source_range)},
    }  # fmt: skip
    update_scene(scene_dir, overlap=new_overlap, sequences={**kept, **mined}, meta=meta)
    return {key: len(seqs) for key, seqs in mined.items()}
