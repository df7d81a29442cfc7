"""Where a process puts its tensors: "auto" is the GPU when torch sees one, else the CPU; and how
fast this CPU's bf16 matrix products run against float32's."""

from __future__ import annotations

import time

import torch


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """`name` as a torch.device; "auto" picks cuda when available, else cpu."""
    if isinstance(name, str) and name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def bf16_matmul_speedup(m: int, k: int, n: int, *, repeats: int = 5) -> float:
    """float32's time over bf16's for an [m, k] x [k, n] product on this CPU at the current torch
    thread count (the best of `repeats` after one warm-up each): > 1 where bf16 is faster.

    The CPU's flags do not settle it. Without bf16 instructions oneDNN emulates the products (the
    AWAC critic's update at 0.12x float32's on an AVX2 EPYC); with avx512_bf16 they ran at 5x
    float32's speed on an AMD Zen 5 core and at 0.65x on an Intel Xeon core without AMX, where
    oneDNN's bf16 kernel is slower than MKL's float32 one (docs/RESULTS.md, "Replay"). Costs a
    few milliseconds at the AWAC critic's widths."""
    if min(m, k, n, repeats) < 1:
        raise ValueError(f"need m, k, n, repeats >= 1, got {m}, {k}, {n}, {repeats}")
    gen = torch.Generator().manual_seed(0)
    a, b = torch.randn(m, k, generator=gen), torch.randn(k, n, generator=gen)

    def best(x: torch.Tensor, y: torch.Tensor) -> float:
        torch.mm(x, y)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            torch.mm(x, y)
            times.append(time.perf_counter() - t0)
        return min(times)

    return best(a, b) / best(a.bfloat16(), b.bfloat16())


__all__ = ["bf16_matmul_speedup", "resolve_device"]
