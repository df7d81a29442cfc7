"""The learner's sampling rate against the robot's inserts, bounded as Reverb's rate limiters do.

Reverb's `SampleToInsertRatio(samples_per_insert, min_size_to_sample, error_buffer)` blocks the
sampler when it runs ahead of the inserts and the inserter when it runs behind. A robot must
never wait for a learner, so here only sampling blocks. A draw of `batch` rows is allowed when
the replay holds at least `min_size` transitions (online + demo) and

    samples + batch <= samples_per_insert * max(inserts, min_size)

with `samples` the rows the learner drew so far and `inserts` the online transitions ever
inserted. Demonstrations are there before learning starts: they count for the minimum size,
and the first `min_size` transitions may be drawn against at the full ratio even when they are
all demos. A slow robot therefore holds the learner at `samples_per_insert` draws of each of its
transitions instead of letting it overfit a small buffer. A learner resumed from a checkpoint
carries its `samples`, so a restart does not hand it a fresh budget. With
samples_per_insert = utd x batch the bound is the update-to-data ratio (critic updates per
online transition).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class RateLimit:
    min_size: int  # transitions stored (online + demo) before the first draw
    samples_per_insert: float  # most rows drawn per online transition inserted

    def __post_init__(self) -> None:
        if self.min_size < 1 or not self.samples_per_insert > 0 or not math.isfinite(self.samples_per_insert):
            raise ValueError(f"need min_size >= 1 and a finite samples_per_insert > 0, got {self}")


@dataclass(frozen=True)
class RateState:
    """The limiter's view at one moment, and the draws it allows."""

    stored: int  # transitions held (online + demo)
    inserts: int  # online transitions ever inserted
    samples: int  # rows drawn so far
    due: int  # draws of `batch` rows allowed now
    reason: str | None  # why none is allowed: "min_size" or "ratio"; None when some are

    @property
    def blocked(self) -> bool:
        return self.due == 0

    @property
    def samples_per_insert(self) -> float:
        """The ratio reached so far (rows drawn per online insert; 0 before any insert)."""
        return self.samples / self.inserts if self.inserts else 0.0


class RateLimiter:
    """Draws of `batch` rows under a `RateLimit` (see the module docstring)."""

    def __init__(self, limit: RateLimit, *, batch: int) -> None:
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        self.limit = limit
        self.batch = batch

    def state(self, *, stored: int, inserts: int, samples: int) -> RateState:
        if stored < self.limit.min_size:
            return RateState(stored, inserts, samples, 0, "min_size")
        budget = self.limit.samples_per_insert * max(inserts, self.limit.min_size)
        due = max(0, math.floor((budget - samples) / self.batch))
        return RateState(stored, inserts, samples, due, None if due else "ratio")


__all__ = ["RateLimit", "RateLimiter", "RateState"]
