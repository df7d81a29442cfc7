"""Demo directories in the layout `structrl demos --cameras ...` writes, with synthetic contents:
for tests that need image demos of a chosen shape, or whose actions depend on the task alone,
faster than recording them (tests/test_vla_sft.py records real ones too)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from structrl.data.demos import DEMO_FILES, DemoConfig, Episode, write_episodes
from structrl.data.io import sha256_file


def synthetic_image_demos(
    path: Path, *, task: str = "PushCube-v1", cameras: tuple[str, ...] = ("base",), image_size: int = 16,
    state_dim: int = 25, action: float = 0.0, num: int = 2, length: int = 12, seed: int = 0,
) -> Path:  # fmt: skip
    """`num` episodes of `length` steps: random states and frames (drawn from `seed`, the same
    for every task at one seed), and every action `action` in each of the 7 dims plus a little
    noise, so a policy can tell tasks apart by their instruction only."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(num):
        frames = {c: rng.integers(0, 256, (length + 1, image_size, image_size, 3), dtype=np.uint8) for c in cameras}
        episodes.append(Episode(
            seed=i, obs=rng.normal(size=(length + 1, state_dim)).astype(np.float32),
            actions=(action + 0.01 * rng.normal(size=(length, 7))).astype(np.float32),
            rewards=np.zeros(length, np.float32), success=np.arange(length) == length - 1, images=frames,
        ))  # fmt: skip
    cfg = DemoConfig(task=task, num_demos=num, cameras=cameras, image_size=image_size)
    path.mkdir(parents=True)
    write_episodes(path, episodes, cfg)
    manifest = {"num_demos": num, "lengths": [length] * num,
                "sha256": {name: sha256_file(path / name) for name in DEMO_FILES}}  # fmt: skip
    (path / "manifest.json").write_text(json.dumps(manifest))
    return path
