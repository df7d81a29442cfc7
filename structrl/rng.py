"""Random draws for a batch, from one torch.Generator or from one generator per block of rows.

A server batches requests from many clients into one forward pass, yet a client that sends a
seed must get the chunk it would get alone. `RowGenerators` gives each request's rows their own
generator; `randn` then draws block i from generator i with the block's own shape, so every
block sees exactly the draws of a solo call with that generator. Draws that are not per row
(one integer for the whole batch, such as Flow-SDE's stochastic step) cannot be split this way:
`randint` refuses them, and schemes that need them say so with `row_separable = False`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


class RowGenerators:
    """Generators for consecutive blocks of rows: block i has `rows[i]` rows and `generators[i]`."""

    def __init__(self, generators: Sequence[torch.Generator], rows: Sequence[int]) -> None:
        if len(generators) != len(rows):
            raise ValueError(f"{len(generators)} generators for {len(rows)} row blocks")
        if any(r < 1 for r in rows):
            raise ValueError(f"every row block needs at least one row, got {list(rows)}")
        self.generators = list(generators)
        self.rows = list(rows)

    @property
    def batch_size(self) -> int:
        return sum(self.rows)


Generator = torch.Generator | RowGenerators | None


def randn(shape: Sequence[int], generator: Generator, *, dtype=None, device=None) -> torch.Tensor:
    """Standard normal draws of `shape` ([B, ...] when `generator` is a RowGenerators)."""
    if generator is None:
        return torch.randn(tuple(shape), dtype=dtype, device=device)
    if not isinstance(generator, RowGenerators):  # drawn where the generator lives (a CPU one for a GPU model)
        return torch.randn(tuple(shape), generator=generator, dtype=dtype, device=generator.device).to(device)
    if shape[0] != generator.batch_size:
        raise ValueError(f"a draw of {shape[0]} rows from generators for {generator.batch_size} rows")
    blocks = [
        torch.randn((r, *shape[1:]), generator=g, dtype=dtype, device=g.device)
        for g, r in zip(generator.generators, generator.rows, strict=True)
    ]
    return torch.cat(blocks).to(device)


def randint(low: int, high: int, generator: Generator) -> int:
    """One integer in [low, high) for the whole batch."""
    if isinstance(generator, RowGenerators):
        raise ValueError("a batch-wide draw cannot come from per-row generators (this scheme is not row-separable)")
    return int(torch.randint(low, high, (1,), generator=generator))
