"""Tiny pi0 / pi0.5 checkpoints for the tests of image-and-language observations (random weights,
the task instructions' word vocabulary, `structrl.envs.instructions`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from structrl.checkpoint import PolicyConfig, save_checkpoint
from structrl.data.normalize import NormStats
from structrl.envs.groups import action_groups
from structrl.envs.instructions import TASK_INSTRUCTIONS
from structrl.models import build_model
from structrl.models.vla import WordTokenizer, vla_preset, word_vocabulary

D = 7


def tiny_vla_checkpoint(
    path: Path, *, family: str = "pi0", state_dim: int, cameras: tuple[str, ...] = ("base",),
    stats: NormStats | None = None, seed: int = 0,
) -> Path:  # fmt: skip
    """A `{family}-tiny` checkpoint (64x64 images) for PushCube-v1's shapes; its parameters are
    perturbed so that zero-initialised pieces (the adaRMS maps) take part too."""
    words = word_vocabulary(TASK_INSTRUCTIONS.values(), pi05=family == "pi05")
    config = vla_preset(f"{family}-tiny", action_dim=D, state_dim=state_dim, cameras=cameras,
                        groups=action_groups("pd_ee_delta_pose").to_dict(),
                        tokenizer=WordTokenizer(words).spec())  # fmt: skip
    torch.manual_seed(seed)
    model = build_model(family, config)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    if stats is None:
        stats = NormStats(np.zeros(state_dim), np.ones(state_dim), np.zeros(D), np.ones(D))
    policy = PolicyConfig(task="PushCube-v1", control_mode="pd_ee_delta_pose", denoise_steps=3, obs_mode="rgb")
    return save_checkpoint(path, model=model, policy=policy, stats=stats, step=0)
