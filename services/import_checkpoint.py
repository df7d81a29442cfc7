"""`structrl import-checkpoint --from {openpi,lerobot} PATH --out DIR`: a peer's pi0 / pi0.5
checkpoint as ours (the library side, and where the tensor names come from, is
`structrl.models.vla.importer`).

Nothing downloads: the hub libraries are switched to offline mode before anything is read, the
tokenizer is a local tokenizer.json (the checkpoint's, or `--tokenizer PATH`), and the sizes come
from the peer's variant names or, for a name outside openpi's table, from the tensors' shapes with
`--heads` (and `--vision-heads` for a vision tower other than SigLIP So400m/14). Bad input (a
missing file, a checkpoint of another family, a tensor missing, unexpected or of another shape)
is a ValueError, which the CLI reports as one line with exit status 2; nothing is written then.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from structrl.models.vla.importer import ImportOptions, import_checkpoint

OFFLINE = {"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}


@dataclass(frozen=True)
class ImportCheckpointConfig:
    """Which peer checkpoint to import and where to write ours.

    `cameras`: camera names in prefix order (default: openpi's base_0_rgb, left_wrist_0_rgb,
    right_wrist_0_rgb; LeRobot's image features); `chunk_size` / `max_token_len`: override what the
    peer's config says (openpi training checkpoints carry no config: 50 and 48 / 200 then);
    `action_dim` / `state_dim`: the task's widths (default: the normalisation statistics');
    `heads`: the query heads of both Gemma stacks, needed when config.json names a variant that
    openpi does not define (the shapes give the widths, depths, MLP sizes, vocabulary and heads x
    head_dim, not the heads); `vision_heads`: the same for a vision tower that is not SigLIP
    So400m/14; `task` / `control_mode`: recorded in the checkpoint's policy config.
    """

    source: Annotated[Literal["openpi", "lerobot"], tyro.conf.arg(name="from")]
    path: tyro.conf.Positional[Path]
    out: Path
    tokenizer: Path | None = None
    family: Literal["pi0", "pi05"] | None = None
    cameras: tuple[str, ...] | None = None
    asset_id: str | None = None
    chunk_size: int | None = None
    max_token_len: int | None = None
    action_dim: int | None = None
    state_dim: int | None = None
    heads: int | None = None
    vision_heads: int | None = None
    task: str = "unspecified"
    control_mode: str = "unspecified"
    dtype: Literal["keep", "float32", "bfloat16"] = "keep"

    def __post_init__(self) -> None:
        for name in ("chunk_size", "max_token_len", "action_dim", "state_dim", "heads", "vision_heads"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
        if self.cameras is not None and not self.cameras:
            raise ValueError("--cameras needs at least one name")

    @property
    def overrides(self) -> dict[str, int]:
        names = ("chunk_size", "max_token_len", "action_dim", "state_dim")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}


def run_import_checkpoint(cfg: ImportCheckpointConfig) -> Path:
    """Import a pi0 / pi0.5 checkpoint written by openpi (PyTorch) or LeRobot; prints the path."""
    os.environ.update(OFFLINE)  # a stray hub lookup fails at once instead of downloading
    options = ImportOptions(family=cfg.family, tokenizer=cfg.tokenizer, cameras=cfg.cameras, asset_id=cfg.asset_id,
                            overrides=cfg.overrides, heads=cfg.heads, vision_heads=cfg.vision_heads)  # fmt: skip
    out = import_checkpoint(cfg.source, cfg.path, cfg.out, options=options, task=cfg.task,
                            control_mode=cfg.control_mode, dtype=cfg.dtype)  # fmt: skip
    print(f"imported {cfg.source} checkpoint {cfg.path} to {out}")
    return out
