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
