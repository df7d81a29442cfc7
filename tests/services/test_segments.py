"""Segment collection on real ManiSkill episodes: layout, episode boundaries, per-episode seeds,
and the segment's round trip through the rollout queue's wire format."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from services.store import pack_arrays, unpack_arrays
from structrl.agent import Agent, ExplorationSpec
from structrl.envs import ChunkedEnv, EnvSpec
from structrl.envs.maniskill import episode_seeds
from structrl.rollout import SegmentCollector
from structrl.segment import Segment, SegmentBatch, SegmentError

SPEC = EnvSpec(task="PushCube-v1", max_episode_steps=20)  # 4 chunks of 5 steps per episode


@pytest.fixture(scope="module")
def agent(sft_checkpoint):
    return Agent.from_checkpoint(sft_checkpoint, ExplorationSpec()).eval()


def test_segments_cross_episode_boundaries_with_the_next_episodes_seed(agent):
    collector = SegmentCollector(agent, ChunkedEnv(SPEC), worker_seed=11)
    [seg] = collector.collect_all(10)
    stats, steps = seg.episodes, seg.env_steps
    c = agent.model.chunk_size
    assert steps == 10 * c and seg.obs.shape[0] == 11 and seg.reward.shape == (10,)
    assert seg.sampled.action.shape[:1] == (10,)
    ends = np.flatnonzero(seg.truncated)
    assert ends.tolist() == [3, 7] and not seg.done.any()  # time limits, not terminations
    assert len(stats.returns) == 2 and stats.lengths == [20, 20]
    np.testing.assert_allclose(stats.returns[0], seg.reward[:4].sum(), rtol=1e-5)
    assert np.abs(seg.final_obs[ends]).sum() > 0 and not seg.final_obs[[0, 1, 2, 4]].any()
    # the chunk after an episode end starts from the reset of that worker's next episode seed
    for k, t in ((1, 4), (2, 8)):
        with ChunkedEnv(SPEC) as env:
            first = env.reset(episode_seeds(11, k))["state"]
        np.testing.assert_allclose(seg.obs[t], agent.stats.normalize_obs(first)[0], rtol=1e-5, atol=1e-6)
    assert collector.episode == 2


def test_collection_repeats_for_a_seed_and_differs_across_seeds(agent):
    def rewards(seed):
        return SegmentCollector(agent, ChunkedEnv(SPEC), worker_seed=seed).collect(4).reward

    np.testing.assert_array_equal(rewards(5), rewards(5))
    assert not np.array_equal(rewards(5), rewards(6))


def test_a_segment_comes_back_from_the_rollout_queue_wire_format_field_for_field(agent):
    collector = SegmentCollector(agent, ChunkedEnv(SPEC), worker_seed=2)
    seg = dataclasses.replace(collector.collect(6), weight_latency=(0.25, 0.5))
    arrays, _ = unpack_arrays(pack_arrays(seg.to_arrays()))  # what the queue stores: msgpack, raw buffers
    back = Segment.from_arrays(arrays)
    for name in ("obs", "final_obs", "reward", "done", "truncated", "success"):
        got, want = getattr(back, name), getattr(seg, name)
        assert got.dtype == want.dtype and np.array_equal(got, want), name
    assert seg.sampled.tensors().keys() == back.sampled.tensors().keys()
    for name, t in seg.sampled.tensors().items():
        assert torch.equal(back.sampled.tensors()[name], t), name
    assert back.env_steps == seg.env_steps == 6 * agent.model.chunk_size and back.weight_latency == (0.25, 0.5)
    assert back.episodes.lengths == seg.episodes.lengths == [20]  # one episode ended in 6 chunks of 5 steps
    np.testing.assert_allclose(back.episodes.returns, seg.episodes.returns, rtol=1e-6)  # float32 on the wire
    with pytest.raises(SegmentError, match="missing fields"):
        Segment.from_arrays({k: v for k, v in arrays.items() if k != "final_obs"})
    with pytest.raises(SegmentError, match="nonsense"):
        Segment.from_arrays({**arrays, "sampled.nonsense": arrays["reward"]})


def test_a_batch_stacks_segments_in_order_and_flattens_the_record_row_by_row(agent):
    collector = SegmentCollector(agent, ChunkedEnv(SPEC), worker_seed=4)
    segments = [collector.collect(3) for _ in range(2)]
    batch = SegmentBatch.stack(segments)
    assert batch.obs.shape == (2, 4, agent.stats.obs_dim) and batch.reward.shape == (2, 3)
    for n, seg in enumerate(segments):
        assert np.array_equal(batch.obs[n].numpy(), seg.obs) and np.array_equal(batch.done[n].numpy(), seg.done)
        for t in range(3):  # row n*T + t of the flat record is chunk t of segment n
            assert torch.equal(batch.sampled.action[n * 3 + t], seg.sampled.action[t])
            assert torch.equal(batch.sampled.log_prob[n * 3 + t], seg.sampled.log_prob[t])
    with pytest.raises(SegmentError, match="different lengths"):
        SegmentBatch.stack([segments[0], collector.collect(2)])
