"""What every service process sets once, at its start: torch's intra-op thread count.

Called first thing by each composition root (`structrl serve`, `structrl awac`) and by each Ray
actor's constructor (rollout worker, PPO learner, evaluator: Ray starts each in a process of
its own), never by library code, which leaves the process's settings alone. The inference
engine's model thread also sets its own count: torch keeps that count per thread.
"""

from __future__ import annotations

import torch


def init_process(*, torch_threads: int) -> None:
    """Use `torch_threads` threads for torch's CPU kernels in this process (1 for the small policy:
    several processes share the cores)."""
    if torch_threads < 1:
        raise ValueError(f"torch_threads must be >= 1, got {torch_threads}")
    torch.set_num_threads(torch_threads)


__all__ = ["init_process"]
