"""The PPO learner's update on real ManiSkill segments: critic scaling and per-group clipping."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from structrl.agent import Agent, ExplorationSpec
from structrl.algos.ppo import RunningMoments
from structrl.envs import ChunkedEnv, EnvSpec
from structrl.learners.ppo import PPOConfig, PPOLearner
from structrl.rollout import SegmentCollector


def test_running_moments_match_numpy_over_the_concatenated_stream():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 7.0, size=n) for n in (1, 5, 64, 3, 200)]
    m = RunningMoments()
    for b in batches:
        m.update(torch.from_numpy(b))
    flat = np.concatenate(batches)
    assert m.count == flat.size
    assert m.mean == pytest.approx(flat.mean(), rel=1e-12)
    assert m.var == pytest.approx(flat.var(), rel=1e-10)
    again = RunningMoments(**m.state())
    assert (again.mean, again.var, again.count) == (m.mean, m.var, m.count)


@pytest.fixture(scope="module")
def segments(sft_checkpoint):
    agent = Agent.from_checkpoint(sft_checkpoint, ExplorationSpec())
    collector = SegmentCollector(agent, ChunkedEnv(EnvSpec(task="PushCube-v1", max_episode_steps=20)), worker_seed=3)
    return [collector.collect(8) for _ in range(2)]


def _learner(ckpt, **kw) -> PPOLearner:
    torch.manual_seed(0)
    cfg = PPOConfig(**{"epochs": 1, "minibatch": 64, **kw})
    return PPOLearner(Agent.from_checkpoint(ckpt, ExplorationSpec()), cfg, seed=0)


def _scaled(segments, k):
    return [dataclasses.replace(s, reward=s.reward * k) for s in segments]


def test_the_actor_step_does_not_depend_on_the_reward_scale(sft_checkpoint, segments):
    """With V = 0 the advantages scale with the rewards and are normalised per minibatch, so the
    policy gradient is the same for rewards x1 and x1000; the critic's gradient is not. With one
    global clip norm the large critic gradient would shrink the actor's step; clipping per
    parameter group keeps it (plain SGD, so the step is the clipped gradient)."""
    steps = []
    for k in (1.0, 1000.0):
        learner = _learner(sft_checkpoint, critic_warmup_updates=0, normalize_returns=False, max_grad_norm=0.5)
        torch.nn.init.zeros_(learner.agent.value.net[-1].weight)
        torch.nn.init.zeros_(learner.agent.value.net[-1].bias)
        learner.optimizer = torch.optim.SGD(
            [{k_: v for k_, v in g.items() if k_ in ("params", "lr", "name")} for g in learner.optimizer.param_groups]
        )
        before = [p.detach().clone() for p in learner.agent.model.parameters()]
        stats = learner.update(_scaled(segments, k))
        steps.append(
            torch.cat(
                [(p.detach() - b).flatten() for p, b in zip(learner.agent.model.parameters(), before, strict=True)]
            )
        )
        if k > 1:
            assert stats["grad_norm_value"] > 10 * stats["grad_norm_actor"]
    assert steps[0].abs().max() > 0
    torch.testing.assert_close(steps[0], steps[1], rtol=1e-4, atol=1e-9)


def test_the_critic_regresses_returns_in_units_of_their_running_moments(sft_checkpoint, segments):
    """Returns of hundreds of units: the critic's targets are rescaled, so a few critic-only
    updates bring V near the returns; its output in return units is what GAE uses."""
    learner = _learner(sft_checkpoint, critic_warmup_updates=100, value_lr=1e-3)
    big = _scaled(segments, 300.0)
    first = learner.update(big)
    assert learner.returns.count == 2 * 8
    assert first["return_scale"] == pytest.approx(learner.returns.std)
    before = [p.detach().clone() for p in learner.agent.model.parameters()]
    for _ in range(30):
        stats = learner.update(big)
    assert all(torch.equal(p, b) for p, b in zip(learner.agent.model.parameters(), before, strict=True))  # critic only
    obs = torch.from_numpy(np.stack([s.obs[:-1] for s in big])).flatten(0, 1)
    values = learner._values(obs)
    ret_std = learner.returns.std
    assert stats["loss_value"] < 0.5 * first["loss_value"]
    assert float(values.std()) > 0.1 * ret_std  # V tracks the returns' spread, not a constant near 0
    state = learner.train_state()[1]["returns"]
    assert state["count"] == learner.returns.count


def test_a_learner_restored_from_its_train_state_takes_the_same_next_step(sft_checkpoint, segments):
    """Optimizer moments, step counts (the fused Adam keeps them as tensors), the minibatch
    generator and the return moments all round-trip through train_state: the restored learner's
    next update equals the original's to the bit."""
    kw = dict(critic_warmup_updates=0, epochs=2, minibatch=8)
    a = _learner(sft_checkpoint, **kw)
    a.update(segments)
    tensors, scalars = a.train_state()
    b = _learner(sft_checkpoint, **kw)
    b.agent.load_tensors(a.agent.tensors())
    b.load_train_state(tensors, scalars)  # a snapshot, not the live state (train_state copies)
    a.update(segments)
    b.update(segments)
    for (name, pa), pb in zip(a.agent.named_parameters(), b.agent.parameters(), strict=True):
        assert torch.equal(pa, pb), name


def test_a_train_state_saved_by_an_unfused_adam_resumes_into_the_fused_one(sft_checkpoint, segments):
    """Checkpoints written before the learner used the fused Adam keep working, and stay fused."""
    kw = dict(critic_warmup_updates=0, epochs=1, minibatch=8)
    old = _learner(sft_checkpoint, **kw)
    groups = [{k: v for k, v in g.items() if k != "fused"} for g in old.optimizer.param_groups]
    old.optimizer = torch.optim.Adam(groups, eps=1e-6, fused=False)  # the per-tensor loop
    old.update(segments)
    tensors, scalars = old.train_state()
    new = _learner(sft_checkpoint, **kw)
    new.agent.load_tensors(old.agent.tensors())
    new.load_train_state(tensors, scalars)
    assert all(g["fused"] for g in new.optimizer.param_groups) and not old.optimizer.param_groups[0]["fused"]
    start = [p.detach().clone() for p in old.agent.parameters()]
    old.update(segments)
    new.update(segments)
    # the same Adam step from the same moments, up to the two implementations' float rounding
    for (name, pa), pb, p0 in zip(old.agent.named_parameters(), new.agent.parameters(), start, strict=True):
        # (a step is known to the resolution of the weight it moves: float32 spacing at |p0|, x2)
        step_a, step_b = pa.detach() - p0, pb.detach() - p0
        ulp = torch.finfo(p0.dtype).eps * p0.abs()
        assert ((step_a - step_b).abs() <= 1e-3 * step_a.abs() + 2 * ulp + 1e-12).all(), name


def test_an_update_reports_what_the_exploration_did_to_the_executed_chunks(sft_checkpoint, segments):
    """The update's statistics carry the executed noise's lag-1 autocorrelation per group and the
    jerk, computed from the segments' executed and noise-free chunks (structrl.stats reference)."""
    from structrl.segment import SegmentBatch
    from structrl.stats import chunk_noise_stats

    stats = _learner(sft_checkpoint).update(segments)
    sampled = SegmentBatch.stack(segments).sampled
    ref = chunk_noise_stats(sampled.action.numpy(), sampled.clean.numpy(), {"pos": [0, 1, 2], "rot": [3, 4, 5],
                                                                            "grip": [6]})  # fmt: skip
    for key in ("noise_lag1_pos", "noise_lag1_rot", "noise_lag1_grip", "jerk_executed", "jerk_clean"):
        assert np.isfinite(stats[key]) and stats[key] == pytest.approx(ref[key]), key
    assert stats["jerk_executed"] > stats["jerk_clean"]  # the noise roughens the executed chunk
