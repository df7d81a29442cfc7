"""A learner's resumable state in a checkpoint, and saving a checkpoint as the run's newest.

Beside the weights a checkpoint may hold `train_state.safetensors` (tensors) and
`train_state.json` (JSON scalars): optimiser moments, module states (a critic and its target),
RNG states and counters. These helpers write and read the parts under name prefixes, so the
PPO and AWAC learners and SFT lay them out the same way:
  <prefix><key>      an optimiser's tensors (its scalars go in the JSON under a key of the
                     caller's choosing) or a module's state dict
  rng/generator      a torch.Generator's state
Nothing is pickled. `snapshot` copies tensors: a saved state must not share storage with the
live optimiser that goes on training.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from torch import nn

from structrl.checkpoint import checkpoint_name, load_optimizer_state, mark_latest, optimizer_state_to_files

GENERATOR = "rng/generator"


def with_prefix(tensors: Mapping[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """The tensors named `prefix...`, with the prefix removed."""
    return {k.removeprefix(prefix): v for k, v in tensors.items() if k.startswith(prefix)}


def optimizer_tensors(optimizer: torch.optim.Optimizer, prefix: str) -> tuple[dict[str, torch.Tensor], dict]:
    """(the optimiser's tensors under `prefix`, its JSON scalars)."""
    tensors, scalars = optimizer_state_to_files(optimizer)
    return {f"{prefix}{k}": v for k, v in tensors.items()}, scalars


def restore_optimizer(
    optimizer: torch.optim.Optimizer, tensors: Mapping[str, torch.Tensor], scalars: dict, prefix: str
) -> None:
    """Load what `optimizer_tensors(optimizer, prefix)` wrote (the running optimiser keeps its
    own fused/foreach flags, see `structrl.checkpoint.load_optimizer_state`)."""
    load_optimizer_state(optimizer, with_prefix(tensors, prefix), scalars)


def module_tensors(module: nn.Module, prefix: str) -> dict[str, torch.Tensor]:
    """The module's state dict under `prefix`, on the CPU."""
    return {f"{prefix}{k}": v.detach().cpu() for k, v in module.state_dict().items()}


def restore_module(module: nn.Module, tensors: Mapping[str, torch.Tensor], prefix: str) -> None:
    module.load_state_dict(with_prefix(tensors, prefix))


def snapshot(tensors: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Detached copies: the live optimiser state must not be shared with whoever loads this."""
    return {k: v.detach().clone() for k, v in tensors.items()}


def save_as_latest(checkpoint_dir: str | Path, step: int, write: Callable[[Path], Path]) -> Path:
    """`write(checkpoint_dir / step_<step>)` (it writes the checkpoint and returns its path), then
    point `checkpoint_dir/latest` at it, so a resume finds it only once it is complete."""
    path = write(Path(checkpoint_dir) / checkpoint_name(step))
    mark_latest(path)
    return path


__all__ = [
    "GENERATOR",
    "module_tensors",
    "optimizer_tensors",
    "restore_module",
    "restore_optimizer",
    "save_as_latest",
    "snapshot",
    "with_prefix",
]
