"""Segment collection on real ManiSkill episodes: layout, episode boundaries, per-episode seeds."""

from __future__ import annotations

import numpy as np
import pytest

from services.rollout.segments import SAMPLED_PREFIX, SegmentCollector
from structrl.agent import Agent, ExplorationSpec
from structrl.envs import ChunkedEnv, EnvSpec
from structrl.envs.maniskill import episode_seeds

SPEC = EnvSpec(task="PushCube-v1", max_episode_steps=20)  # 4 chunks of 5 steps per episode


@pytest.fixture(scope="module")
def agent(sft_checkpoint):
    return Agent.from_checkpoint(sft_checkpoint, ExplorationSpec()).eval()


def test_segments_cross_episode_boundaries_with_the_next_episodes_seed(agent):
    collector = SegmentCollector(agent, ChunkedEnv(SPEC), worker_seed=11)
    [(seg, stats, steps)] = collector.collect_all(10)
    c = agent.model.chunk_size
    assert steps == 10 * c and seg["obs"].shape[0] == 11 and seg["reward"].shape == (10,)
    assert seg[SAMPLED_PREFIX + "action"].shape[:1] == (10,)
    ends = np.flatnonzero(seg["truncated"])
    assert ends.tolist() == [3, 7] and not seg["done"].any()  # time limits, not terminations
    assert len(stats.returns) == 2 and stats.lengths == [20, 20]
    np.testing.assert_allclose(stats.returns[0], seg["reward"][:4].sum(), rtol=1e-5)
    assert np.abs(seg["final_obs"][ends]).sum() > 0 and not seg["final_obs"][[0, 1, 2, 4]].any()
    # the chunk after an episode end starts from the reset of that worker's next episode seed
    for k, t in ((1, 4), (2, 8)):
        with ChunkedEnv(SPEC) as env:
            first = env.reset(episode_seeds(11, k))["state"]
        np.testing.assert_allclose(seg["obs"][t], agent.stats.normalize_obs(first)[0], rtol=1e-5, atol=1e-6)
    assert collector.episode == 2


def test_collection_repeats_for_a_seed_and_differs_across_seeds(agent):
    def rewards(seed):
        return SegmentCollector(agent, ChunkedEnv(SPEC), worker_seed=seed).collect(4)[0]["reward"]

    np.testing.assert_array_equal(rewards(5), rewards(5))
    assert not np.array_equal(rewards(5), rewards(6))
