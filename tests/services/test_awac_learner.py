"""The AWAC learner: updates on real replay data from Redis, exact resume, the T = 1 contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.learner.awac import AWACLearnerConfig, AWACService
from services.store import ReplayBuffer, WeightStore
from structrl.agent import Agent, ExplorationSpec
from structrl.learners.awac import AWACLearner, AWACUpdateConfig, t1_agent

S, C, D = 10, 5, 7


@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint) -> str:
    return tiny_checkpoint("PickCube-v1", state_dim=S, action_dim=D, chunk_size=C, name="awac")


def _transitions(rng, n: int) -> dict[str, np.ndarray]:
    """Replay rows as the inference server stores them; reward 1 where the first action is positive."""
    action = rng.normal(scale=0.3, size=(n, C, D)).astype(np.float32)
    rewards = np.zeros((n, C), np.float32)
    rewards[:, 0] = (action[:, 0, 0] > 0).astype(np.float32)
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return {
        "obs_state": f32(n, S), "next_obs_state": f32(n, S), "action": action, "rewards": rewards,
        "steps": np.full(n, C, np.int32), "done": rng.random(n) < 0.1, "truncated": np.zeros(n, bool),
        "intervention": rng.random(n) < 0.3, "latent": f32(n, C, D), "latent_index": np.zeros(n, np.int64),
        "has_latent": np.ones(n, bool), "policy_version": np.ones(n, np.int64),
    }  # fmt: skip


UPDATE = AWACUpdateConfig(critic_hidden=64)


def _cfg(tmp_path, checkpoint, **kw) -> AWACLearnerConfig:
    base = dict(checkpoint=checkpoint, run_dir=str(tmp_path), batch_size=64, critic_warmup=5, publish_every=5,
                checkpoint_every=10, min_transitions=16, awac=UPDATE, metrics_port=None)  # fmt: skip
    return AWACLearnerConfig(**{**base, **kw})


def test_awac_needs_t1_decoding(checkpoint, tmp_path):
    with pytest.raises(ValueError, match="T = 1"):
        AWACLearner(Agent.from_checkpoint(checkpoint), UPDATE)
    assert t1_agent(checkpoint, ExplorationSpec("structrl", 0.1)).policy.denoise_steps == 1


def test_the_critic_fits_and_the_actor_moves_toward_high_advantage_chunks(checkpoint, tmp_path):
    """The replay holds the policy's own T = 1 chunks (decoded from their stored x1, plus its noise);
    a chunk is rewarded when its first action is above the batch median. After the critic has
    fitted, actor updates raise the log-prob of the rewarded (high-advantage) chunks against the
    others. The control is a learner from the same weights on the same chunks with the rewards
    swapped: with the weights of AWAC the two move apart, with uniform weights they would not."""
    from structrl.exploration import Sampled
    from structrl.models.base import Observation

    f32 = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
    batch = _transitions(np.random.default_rng(0), 256)
    policy = t1_agent(checkpoint, ExplorationSpec("structrl", 0.1))
    obs = Observation(state=f32(policy.stats.normalize_obs(batch["obs_state"])))
    with torch.no_grad():
        own = policy.scheme.sample(policy.model, policy.model.encode(obs), torch.Generator().manual_seed(0))
    batch["action"] = policy.stats.unnormalize_action(own.action.numpy())
    batch["latent"] = own.latent.numpy()
    first_action = batch["action"][:, 0, 0]
    rewarded = torch.as_tensor(first_action > np.median(first_action))
    batch["rewards"] = np.zeros_like(batch["rewards"])
    batch["rewards"][:, 0] = rewarded.numpy()
    swapped = {**batch, "rewards": np.zeros_like(batch["rewards"])}
    swapped["rewards"][:, 0] = ~rewarded.numpy()

    def gap(agent) -> float:
        """mean log pi(stored chunk | obs, x1) of the rewarded chunks minus that of the others."""
        action = f32(agent.stats.normalize_action(batch["action"]))
        n = action.shape[0]
        stored = Sampled(action=action, clean=action, latent=f32(batch["latent"]),
                         latent_index=torch.zeros(n, dtype=torch.long), log_prob=torch.zeros(n),
                         sigma=torch.zeros_like(action))  # fmt: skip
        with torch.no_grad():
            lp = agent.scheme.log_prob(agent.model, agent.model.encode(obs), stored)
        return float(lp[rewarded].mean() - lp[~rewarded].mean())

    starts, moved = {}, {}
    for name, data in (("rewarded", batch), ("swapped", swapped)):
        torch.manual_seed(0)  # both learners start from the same weights
        learner = AWACLearner(t1_agent(checkpoint, ExplorationSpec("structrl", 0.1)), UPDATE)
        before = {k: v.clone() for k, v in learner.agent.model.state_dict().items()}
        first = learner.update(data, actor=False)
        for _ in range(150):
            last = learner.update(data, actor=False)
        assert last["loss_q"] < 0.5 * first["loss_q"]
        assert all(torch.equal(before[k], v) for k, v in learner.agent.model.state_dict().items())  # critic only
        starts[name] = gap(learner.agent)
        for _ in range(50):
            out = learner.update(data, actor=True)
            assert np.isfinite(out["loss_actor"]) and out["weight_max"] <= np.exp(3.0) + 1e-4
        moved[name] = gap(learner.agent) - starts[name]
    assert starts["rewarded"] == starts["swapped"]
    # uniform weights move both by the same +0.005 nats; AWAC's by about +0.13 and -0.10
    assert moved["rewarded"] > 0.04 and moved["swapped"] < -0.04, moved


def test_training_state_round_trips_to_bit_identical_updates(checkpoint, tmp_path):
    rng = np.random.default_rng(1)
    batches = [_transitions(rng, 64) for _ in range(3)]
    a = AWACLearner(t1_agent(checkpoint, ExplorationSpec("structrl", 0.1)), UPDATE)
    for b in batches[:2]:
        a.update(b, actor=True)
    tensors, scalars = a.train_state()
    b_learner = AWACLearner(t1_agent(checkpoint, ExplorationSpec("structrl", 0.1)), UPDATE)
    b_learner.agent.load_tensors(a.agent.tensors())
    b_learner.load_train_state(tensors, scalars)
    out_a, out_b = a.update(batches[2], actor=True), b_learner.update(batches[2], actor=True)
    assert out_a == out_b
    for (k, va), vb in zip(a.agent.state_dict().items(), b_learner.agent.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k


def test_the_service_follows_the_utd_ratio_publishes_and_resumes_after_a_restart(checkpoint, tmp_path, redis_client):
    rng = np.random.default_rng(2)
    online = ReplayBuffer(redis_client, "r-online", capacity=1000)
    demo = ReplayBuffer(redis_client, "r-demo", capacity=1000)
    cfg = _cfg(tmp_path, checkpoint, utd=0.5, keep_versions=2)
    service = AWACService(cfg, client=redis_client, run_id="r", replay="r", capacity=1000)
    assert service.version == 1 and service.due_updates() == 0  # nothing to learn from yet
    rows = _transitions(rng, 40)
    online.add(rows)
    demo.add({k: v[:8] for k, v in rows.items()})
    assert service.due_updates() == 20  # utd 0.5 x 40 online transitions
    assert service.run(max_updates=20) == 20 and service.due_updates() == 0
    assert service.learner.critic_updates == 20 and service.learner.actor_updates == 15  # warm-up of 5
    assert service.version == 1 + 3  # publish_every 5 actor updates
    assert WeightStore(redis_client, "r").latest_version() == 4
    assert WeightStore(redis_client, "r").versions() == [3, 4]  # keep_versions=2: older ones deleted
    # a new process: resumes from the checkpoint at update 20, continues the versions
    again = AWACService(cfg, client=redis_client, run_id="r", replay="r", capacity=1000)
    assert again.resumed_from is not None and again.learner.critic_updates == 20
    assert again.version == 5  # it publishes its resumed weights as the next version
    for (k, va), vb in zip(service.learner.agent.state_dict().items(), again.learner.agent.state_dict().values(),
                           strict=True):  # fmt: skip
        assert torch.equal(va, vb), k
    online.add(_transitions(rng, 10))
    assert again.due_updates() == 5


def test_a_prefetching_service_makes_the_same_updates_as_a_serial_one(checkpoint, tmp_path, redis_client):
    rng = np.random.default_rng(3)
    rows = _transitions(rng, 96)
    ReplayBuffer(redis_client, "q-online", capacity=500).add(rows)
    ReplayBuffer(redis_client, "q-demo", capacity=500).add({k: v[:16] for k, v in rows.items()})
    learners = []
    for prefetch in (False, True):
        cfg = _cfg(tmp_path / f"prefetch-{prefetch}", checkpoint, prefetch=prefetch)
        torch.manual_seed(0)  # the same critic to start from
        service = AWACService(cfg, client=redis_client, run_id=f"q{int(prefetch)}", replay="q", capacity=500)
        assert service.run(max_updates=8) == 8
        learners.append(service.learner)
        if service.prefetch is not None:
            service.prefetch.close()
    for (k, va), vb in zip(learners[0].critic.state_dict().items(), learners[1].critic.state_dict().values(),
                           strict=True):  # fmt: skip
        assert torch.equal(va, vb), k
    for (k, va), vb in zip(learners[0].agent.state_dict().items(), learners[1].agent.state_dict().values(),
                           strict=True):  # fmt: skip
        assert torch.equal(va, vb), k
