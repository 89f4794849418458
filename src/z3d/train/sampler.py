"""Deterministic, resumable data order shared by every process.

The global sample stream is a sequence of seeded permutations of the dataset (one per
epoch). Micro-step ``m`` of process ``i`` with per-device batch ``b`` on ``P`` processes
reads global positions ``m*b*P + i*b ... + b - 1``. So one process with batch ``b*P`` sees
exactly the samples that ``P`` processes with batch ``b`` see, and resuming at step ``k``
is just starting the stream at position ``k * b * P * accumulation``. Each item also
carries its global position, which the task uses to seed its own noise: no training
randomness depends on the process layout.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler


class StreamSampler(Sampler[tuple[int, int]]):
    """Yields ``(dataset_index, global_position)`` for one process's share of the stream.

    Args:
        num_items: dataset length.
        seed: order seed.
        batch_size: per-device micro-batch.
        num_processes: world size.
        process_index: this process.
        start_micro_step: first micro-step to yield (resume).
        num_micro_steps: how many micro-steps to yield.
    """

    def __init__(
        self,
        num_items: int,
        *,
        seed: int,
        batch_size: int,
        num_processes: int = 1,
        process_index: int = 0,
        start_micro_step: int = 0,
        num_micro_steps: int,
    ):
        if num_items <= 0:
            raise ValueError("StreamSampler: the dataset is empty")
        self.num_items, self.seed, self.batch_size = num_items, seed, batch_size
        self.num_processes, self.process_index = num_processes, process_index
        self.start, self.count = start_micro_step, num_micro_steps
        self._perm_cache: dict[int, np.ndarray] = {}

    def _perm(self, epoch: int) -> np.ndarray:
        if epoch not in self._perm_cache:
            self._perm_cache = {epoch: np.random.default_rng((self.seed, epoch)).permutation(self.num_items)}
        return self._perm_cache[epoch]

    def __len__(self) -> int:
        return self.count * self.batch_size

    def __iter__(self) -> Iterator[tuple[int, int]]:
        b, P = self.batch_size, self.num_processes
        for m in range(self.start, self.start + self.count):
            base = m * b * P + self.process_index * b
            for j in range(b):
                g = base + j
                yield int(self._perm(g // self.num_items)[g % self.num_items]), g


class PositionedDataset(Dataset):
    """Wraps a dataset so that ``ds[(index, position)]`` returns ``(item, position)``."""

    def __init__(self, dataset: Dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, key: tuple[int, int]):
        index, position = key
        return self.dataset[index], position


def sample_generator(seed: int, position: int, *, device: torch.device | str = "cpu") -> torch.Generator:
    """A torch generator for one sample's noise, from the run seed and its stream position."""
    gen = torch.Generator(device=device)
    gen.manual_seed((seed * 1_000_003 + position) % (2**63 - 1))
    return gen
