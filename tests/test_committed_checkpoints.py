"""The checkpoints committed under docs/data/checkpoints (the starting points that RESULTS' runs and
the README's commands name) load with today's code, strictly, and act."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from structrl.envs.instructions import instruction
from structrl.policy import FlowPolicy

COMMITTED = sorted(p for p in (Path(__file__).parents[1] / "docs" / "data" / "checkpoints").iterdir() if p.is_dir())


def test_there_are_committed_checkpoints():
    assert len(COMMITTED) >= 4, [p.name for p in COMMITTED]


@pytest.mark.parametrize("path", COMMITTED, ids=[p.name for p in COMMITTED])
def test_committed_checkpoint_loads_and_acts(path: Path):
    policy = FlowPolicy.from_checkpoint(path)
    rng = np.random.default_rng(0)
    obs: dict = {"state": rng.normal(size=(2, policy.stats.obs_dim)).astype(np.float32)}
    cameras = tuple(getattr(policy.model, "cameras", ()))
    if cameras:
        side = policy.model.image_size
        obs["images"] = {c: rng.integers(0, 256, size=(2, side, side, 3), dtype=np.uint8) for c in cameras}
        obs["prompt"] = instruction(policy.config.task)
    chunks = [policy.act(obs, generator=torch.Generator().manual_seed(1)) for _ in range(2)]
    assert chunks[0].shape == (2, policy.model.chunk_size, policy.stats.action_dim)
    assert np.isfinite(chunks[0]).all()
    np.testing.assert_array_equal(chunks[0], chunks[1])  # the ODE from the same noise: the same chunk
    assert not np.allclose(chunks[0][0], chunks[0][1])  # and it reads the observation
