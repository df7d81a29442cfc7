"""A frozen base: the tensors of an agent that training never changes, named by a content hash.

A VLA trained with its VLM frozen (the RL default) changes only its action expert, the
projections around it, the noise parameters and the value head. A weight version of such an
agent carries that trainable share and, in its config (`FROZEN_BASE`), the identity of the rest:
the sha256 of the frozen tensors (`tensors_digest`), their count and bytes. A reader keeps the
frozen part from the checkpoint it started from, hashes it once, and takes the version only when
the two hashes agree (`merge`); another base is refused, naming both hashes. An agent without
frozen parameters (the small decoder) has no base: its versions carry every tensor, as before.

Bytes per version in float32 (`bench/version_bytes.py`): at openpi's sizes the frozen part is
PaliGemma (SigLIP So400m + Gemma 2B, 2.92 G parameters, 11.69 GB), and a pi0 version carries
1.26 GB instead of 12.95 GB (pi0.5, whose expert norms are adaRMS maps: 1.72 GB of 13.42 GB);
pi0-tiny's carries 411,932 bytes instead of 846,052. The reader's hash of its frozen part is
computed once per process (sha256: about 17 s for 11.69 GB at the 0.7 GB/s of a shared 2-core VM).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass

import torch

FROZEN_BASE = "frozen_base"  # the key of a version config that names its frozen base


def tensors_digest(tensors: Mapping[str, torch.Tensor]) -> str:
    """sha256 over the tensors in name order: each one's name, dtype and shape (as JSON), then its
    bytes. Equal for bit-identical tensors on any device."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach()
        h.update(json.dumps([name, str(t.dtype), list(t.shape)]).encode())
        h.update(t.cpu().contiguous().reshape(-1).view(torch.uint8).numpy().data)
    return h.hexdigest()


@dataclass(frozen=True)
class FrozenBase:
    """The identity of a version's frozen tensors: their digest, count and bytes."""

    sha256: str
    tensors: int
    bytes: int

    @classmethod
    def of(cls, tensors: Mapping[str, torch.Tensor]) -> FrozenBase:
        return cls(sha256=tensors_digest(tensors), tensors=len(tensors),
                   bytes=sum(t.numel() * t.element_size() for t in tensors.values()))  # fmt: skip

    def to_dict(self) -> dict:
        return {"sha256": self.sha256, "tensors": self.tensors, "bytes": self.bytes}

    @classmethod
    def from_dict(cls, d: object) -> FrozenBase:
        if not isinstance(d, dict) or set(d) != {"sha256", "tensors", "bytes"}:
            raise ValueError(f"{FROZEN_BASE}: expected {{sha256, tensors, bytes}}, got {d!r}")
        if not isinstance(d["sha256"], str) or len(d["sha256"]) != 64:
            raise ValueError(f"{FROZEN_BASE}.sha256: expected 64 hex digits, got {d['sha256']!r}")
        for name in ("tensors", "bytes"):
            if not isinstance(d[name], int) or isinstance(d[name], bool) or d[name] < 1:
                raise ValueError(f"{FROZEN_BASE}.{name}: expected a positive int, got {d[name]!r}")
        return cls(sha256=d["sha256"], tensors=d["tensors"], bytes=d["bytes"])

    def describe(self) -> str:
        return f"sha256 {self.sha256[:12]}... ({self.tensors} tensors, {self.bytes} bytes)"


def merge(
    shipped: Mapping[str, torch.Tensor], own: Mapping[str, torch.Tensor], base: FrozenBase, *, have: FrozenBase,
    source: str,
) -> dict[str, torch.Tensor]:  # fmt: skip
    """The full tensors of a version that carries `shipped` over frozen `base`: `shipped` plus the
    reader's own tensors at every other name. `have` is the identity of those own tensors (the
    reader's `FrozenBase` over exactly the names `shipped` lacks); a base other than the version's
    is a ValueError naming both, and nothing is merged."""
    if have != base:
        raise ValueError(f"{source} was trained over another frozen base ({base.describe()}) than this "
                         f"process holds ({have.describe()}): start it from the checkpoint the run started "
                         "from")  # fmt: skip
    return {**{k: v for k, v in own.items() if k not in shipped}, **shipped}


__all__ = ["FROZEN_BASE", "FrozenBase", "merge", "tensors_digest"]
