"""The scripted corrector robot-sim's operator uses: it must solve the task it corrects."""

from __future__ import annotations

from structrl.envs.experts import PickCubeCorrector
from structrl.envs.maniskill import ChunkedEnv, EnvSpec


def test_the_pickcube_corrector_solves_pickcube_from_reset():
    corrector = PickCubeCorrector()
    wins = []
    with ChunkedEnv(EnvSpec(task="PickCube-v1", max_episode_steps=100, reward_mode="sparse")) as env:
        for seed in range(5):
            env.reset(seed)
            for _ in range(100):
                _, reward, terminated, truncated, success = env.step(corrector(env.sim)[None])
                if terminated[0] or truncated[0]:
                    break
            wins.append(bool(success[0]) and float(reward[0]) == 1.0)
    assert sum(wins) == 5, wins
