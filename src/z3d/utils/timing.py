"""Wall-clock time per named stage, collected only while a caller asks for it.

The demo wants to say where its minute goes (model load, 3DFM encode, sampling, decode,
metrics, figures) without threading a timer object through the runner, every method and
the pipeline. Code marks a stage with :func:`timed`; nothing is recorded unless a caller
opened :func:`collect_times` around it (a ``ContextVar``, so it is per thread / task and
costs one lookup when off).

    with collect_times() as times:
        run_demo(...)
    times.seconds  # {"z3d/sample": 12.3, "metrics": 4.5, ...}
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field

__all__ = ["StageTimes", "collect_times", "timed"]


@dataclass
class StageTimes:
    """Accumulated seconds and call counts per stage name."""

    seconds: dict[str, float] = field(default_factory=dict)
    calls: dict[str, int] = field(default_factory=dict)

    def add(self, stage: str, seconds: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + seconds
        self.calls[stage] = self.calls.get(stage, 0) + 1


_ACTIVE: ContextVar[StageTimes | None] = ContextVar("z3d_stage_times", default=None)


@contextmanager
def collect_times() -> Iterator[StageTimes]:
    """Record every :func:`timed` stage run inside the block (nested stages count in both)."""
    times = StageTimes()
    token = _ACTIVE.set(times)
    try:
        yield times
    finally:
        _ACTIVE.reset(token)


@contextmanager
def timed(stage: str) -> Iterator[None]:
    """Add the block's wall-clock time to ``stage`` when a collector is open; else a no-op."""
    times = _ACTIVE.get()
    if times is None:
        yield
        return
    start = time.perf_counter()
    try:
        yield
    finally:
        times.add(stage, time.perf_counter() - start)
