"""Where a process puts its tensors: "auto" is the GPU when torch sees one, else the CPU."""

from __future__ import annotations

import torch


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """`name` as a torch.device; "auto" picks cuda when available, else cpu."""
    if isinstance(name, str) and name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


__all__ = ["resolve_device"]
