"""Where a process puts its tensors: "auto" is the GPU when torch sees one, else the CPU; and
whether this CPU does bf16 arithmetic in hardware."""

from __future__ import annotations

import platform
from pathlib import Path

import torch

# /proc/cpuinfo flags of bf16 arithmetic: x86's AVX512-BF16 and AMX-BF16, Arm's BF16 extension
NATIVE_BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16", "bf16"})


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """`name` as a torch.device; "auto" picks cuda when available, else cpu."""
    if isinstance(name, str) and name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def cpu_has_native_bf16(cpuinfo: str | None = None) -> bool | None:
    """Whether the CPU multiplies bf16 in hardware (a flag of NATIVE_BF16_FLAGS in /proc/cpuinfo,
    or `cpuinfo`'s text); None where that cannot be read (not Linux). Without it oneDNN emulates
    bf16 products in float32 and casts, which is slower than float32 itself (the AWAC critic's
    update: 3.2 against 29 updates/s on an AVX2 EPYC, docs/RESULTS.md, "Replay")."""
    if cpuinfo is None:
        path = Path("/proc/cpuinfo")
        if platform.system() != "Linux" or not path.exists():
            return None
        cpuinfo = path.read_text()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):  # x86, Arm
            return bool(NATIVE_BF16_FLAGS & set(value.split()))
    return None


__all__ = ["cpu_has_native_bf16", "resolve_device"]
