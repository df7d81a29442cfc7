"""Shared fixtures: real ManiSkill envs and a small set of real motion-planned demos."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def pushcube_demos(tmp_path_factory) -> Path:
    """Three real PushCube-v1 demos from ManiSkill's motion planner (a few seconds)."""
    from structrl.data.demos import DemoConfig, generate_demos

    out = tmp_path_factory.mktemp("demos") / "PushCube-v1"
    return generate_demos(DemoConfig(task="PushCube-v1", num_demos=3, seed=0), out)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A factory of untrained small-decoder checkpoints, for tests that need a policy to run, not a
    good one: `tiny_checkpoint("PickCube-v1", state_dim=42)` -> the checkpoint's path. Weights are
    seeded, so a given call writes the same checkpoint every time; `stats` defaults to identity."""
    import numpy as np
    import torch

    from structrl.checkpoint import PolicyConfig, save_checkpoint
    from structrl.data.normalize import NormStats
    from structrl.envs.groups import action_groups
    from structrl.models.state_flow import FlowModelConfig, TransformerFlow

    def make(task: str, *, state_dim: int, action_dim: int = 7, chunk_size: int = 5, width: int = 32,
             stats: NormStats | None = None, name: str = "sft") -> str:  # fmt: skip
        torch.manual_seed(0)
        cfg = FlowModelConfig(state_dim=state_dim, action_dim=action_dim, chunk_size=chunk_size, width=width, depth=1,
                              heads=2, groups=action_groups("pd_ee_delta_pose").to_dict())  # fmt: skip
        if stats is None:
            stats = NormStats(np.zeros(state_dim), np.ones(state_dim), np.zeros(action_dim), np.ones(action_dim))
        path = tmp_path_factory.mktemp(name) / "sft"
        return str(save_checkpoint(path, model=TransformerFlow(cfg), stats=stats,
                                   policy=PolicyConfig(task, "pd_ee_delta_pose"), step=0))  # fmt: skip

    return make
