"""`AWACLearner.update` against a straightforward implementation of the same losses.

The learner computes each piece once (one encoder call for o_t and o_{t+C}, one trunk pass for
V and both Q heads, the target's trunk over both observations in one product, the twin heads
in one matrix product, one foreach Polyak step). `reference_update` is the plain form: every
value through `ChunkCritic.q` / `ChunkCritic.v`, the features of each observation on their
own, a Polyak loop parameter by parameter. From the same weights and generator, both must give
the same losses, diagnostics, parameters, targets and optimiser states to float tolerance.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from structrl.agent import ExplorationSpec
from structrl.algos.awac import critic_losses, q_target
from structrl.learners.awac import AWACLearner, AWACUpdateConfig, t1_agent
from structrl.models.base import Observation

S, C, D = 12, 5, 7
UPDATE = AWACUpdateConfig(critic_hidden=48)


def reference_update(learner: AWACLearner, batch: dict[str, np.ndarray], *, actor: bool) -> dict[str, float]:
    """One critic (+ actor) update written out term by term."""
    b = learner._tensors(batch)  # the same tensors and generator draws
    cfg = learner.cfg.loss
    model = learner.agent.model
    with torch.no_grad():
        feat = model.pooled(model.encode(Observation(state=b["state"])))
        feat_next = model.pooled(model.encode(Observation(state=b["next_state"])))
        v_next = learner.target.v(feat_next, b["next_state"])
        y = q_target(b["rewards"], b["steps"], b["terminal"], v_next, cfg.gamma)
        tq1, tq2 = learner.target.q(feat, b["state"], b["action"])
        q_min = torch.minimum(tq1, tq2)
    q1, q2 = learner.critic.q(feat, b["state"], b["action"])
    v = learner.critic.v(feat, b["state"])
    terms = critic_losses(q1, q2, v, q_min, y, cfg)
    learner.critic_opt.zero_grad(set_to_none=True)
    (terms.loss_q + terms.loss_v).backward()
    norm = torch.nn.utils.clip_grad_norm_(list(learner.critic.parameters()), learner.cfg.grad_clip, foreach=False)
    learner.critic_opt.step()
    with torch.no_grad():
        for t, s in zip(learner.target.parameters(), learner.critic.parameters(), strict=True):
            t.mul_(1 - cfg.tau_target).add_(cfg.tau_target * s)
    learner.critic_updates += 1
    out = {"loss_q": float(terms.loss_q.detach()), "loss_v": float(terms.loss_v.detach()),
           "critic_grad_norm": float(norm), **{k: float(x) for k, x in terms.diagnostics.items()}}  # fmt: skip
    if actor:
        out.update(learner._actor_step(b, q_min - v.detach()))  # the actor step is shared
    return out


def _batch(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return {"obs_state": f32(n, S), "next_obs_state": f32(n, S), "action": 0.3 * f32(n, C, D),
            "rewards": (rng.random((n, C)) < 0.2).astype(np.float32), "steps": rng.integers(1, C + 1, n),
            "done": rng.random(n) < 0.2, "latent": f32(n, C, D), "has_latent": rng.random(n) < 0.8}  # fmt: skip


@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint) -> str:
    return tiny_checkpoint("PickCube-v1", state_dim=S, action_dim=D, chunk_size=C, name="awac-update")


def _learner(checkpoint: str) -> AWACLearner:
    torch.manual_seed(3)  # the critic's initial weights
    return AWACLearner(t1_agent(checkpoint, ExplorationSpec("structrl", 0.1)), UPDATE, seed=5)


def _close(a: torch.Tensor, b: torch.Tensor, name: str) -> None:
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=lambda m: f"{name}: {m}")


def test_the_update_equals_the_reference_losses_step_by_step(checkpoint):
    fast, ref = _learner(checkpoint), _learner(checkpoint)
    for name, x in fast.critic.state_dict().items():  # the same start
        torch.testing.assert_close(x, ref.critic.state_dict()[name], rtol=0, atol=0)
    rng = np.random.default_rng(0)
    for step in range(6):
        batch = _batch(rng, 64)
        actor = step >= 3
        got = fast.update(batch, actor=actor)
        want = reference_update(ref, batch, actor=actor)
        assert got.keys() == want.keys()
        for k in want:
            assert got[k] == pytest.approx(want[k], rel=1e-4, abs=1e-5), (step, k)
    assert (fast.critic_updates, fast.actor_updates) == (ref.critic_updates, ref.actor_updates) == (6, 3)
    for module in ("critic", "target"):
        want = getattr(ref, module).state_dict()
        for name, x in getattr(fast, module).state_dict().items():
            _close(x, want[name], f"{module}.{name}")
    for name, x in fast.agent.model.state_dict().items():
        _close(x, ref.agent.model.state_dict()[name], f"model.{name}")
    for opt in ("critic_opt", "actor_opt"):
        want = getattr(ref, opt).state_dict()["state"]
        for i, st in getattr(fast, opt).state_dict()["state"].items():
            for k in ("exp_avg", "exp_avg_sq"):
                _close(st[k], want[i][k], f"{opt}[{i}].{k}")
    assert torch.equal(fast.generator.get_state(), ref.generator.get_state())
