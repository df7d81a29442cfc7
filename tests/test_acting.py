"""The one act path (encode -> sample -> unnormalise) and the /act answer described once."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from structrl.acting import EulerODE, act, model_input
from structrl.agent import Agent, ExplorationSpec
from structrl.api import ActResult
from structrl.checkpoint import PolicyConfig
from structrl.data.normalize import NormStats
from structrl.envs.groups import action_groups
from structrl.exploration import method_names
from structrl.models import build_model
from structrl.policy import FlowPolicy
from structrl.wire import jsonable, packb, unpackb

S, C, D = 9, 5, 7


def _parts(seed: int = 0):
    torch.manual_seed(seed)
    groups = action_groups("pd_ee_delta_pose").to_dict()
    model = build_model("transformer_flow", {"state_dim": S, "action_dim": D, "chunk_size": C, "width": 32,
                                             "depth": 2, "heads": 2, "groups": groups})  # fmt: skip
    torch.nn.init.normal_(model.modulation.weight, std=0.1)  # a time path that matters
    rng = np.random.default_rng(seed)
    stats = NormStats(rng.normal(size=S), rng.uniform(0.5, 2, S), rng.normal(size=D) * 0.1, rng.uniform(0.5, 2, D))
    obs = {"state": rng.normal(size=(4, S)).astype(np.float32)}
    return model.eval(), stats, obs


@pytest.mark.parametrize("method", method_names())
def test_the_deterministic_policy_is_every_schemes_chunk_without_noise(method):
    """FlowPolicy (the Euler ODE) and an agent with explore=False act alike to the bit from one seed."""
    model, stats, obs = _parts()
    policy = FlowPolicy(model=model, stats=stats, config=PolicyConfig("PushCube-v1", "pd_ee_delta_pose"))
    agent = Agent(model, stats, policy.config, ExplorationSpec(method, 0.1)).eval()
    for seed in (0, 5):
        chunk = policy.act(obs, generator=torch.Generator().manual_seed(seed))
        clean, _ = agent.act(obs, generator=torch.Generator().manual_seed(seed), explore=False)
        np.testing.assert_array_equal(chunk, clean)
        # the reference: normalise, integrate the ODE by hand, unnormalise
        with torch.no_grad():
            ctx = model.encode(model_input(stats, obs, "cpu"))
            x = torch.randn(4, C, D, generator=torch.Generator().manual_seed(seed))
            for k in range(4):
                t = 1.0 - k / 4
                x = x - 0.25 * model.velocity(x, torch.tensor(t), ctx)[0]
        np.testing.assert_allclose(chunk, stats.unnormalize_action(x.numpy()), rtol=1e-6, atol=1e-6)


def test_act_unnormalises_the_executed_and_the_clean_chunk():
    model, stats, obs = _parts()
    agent = Agent(model, stats, PolicyConfig("PushCube-v1", "pd_ee_delta_pose"), ExplorationSpec("structrl", 0.2))
    with torch.no_grad():
        out = act(model, stats, agent.scheme, obs, generator=torch.Generator().manual_seed(1))
    np.testing.assert_allclose(out.action, out.sampled.action.numpy() * stats.act_std + stats.act_mean, rtol=1e-6)
    np.testing.assert_allclose(out.clean, out.sampled.clean.numpy() * stats.act_std + stats.act_mean, rtol=1e-6)
    assert not np.allclose(out.action, out.clean)  # explored: noise on top of the clean chunk
    with pytest.raises(ValueError, match="no noise"):
        act(model, stats, EulerODE(4), obs, explore=True)
    with pytest.raises(ValueError, match=f"obs.state has {S - 1} dims, the policy expects {S}"):
        model_input(stats, {"state": obs["state"][:, :-1]}, "cpu")


def _answer(*, batched: bool, in_chain: bool) -> ActResult:
    rng = np.random.default_rng(3)
    lead = (2,) if batched else ()
    chunk = lambda: rng.normal(size=(*lead, C, D)).astype(np.float32)  # noqa: E731
    return ActResult(
        action=chunk(), clean_action=chunk(), latent=chunk(),
        latent_index=np.array([3, 3]) if batched else 3,
        log_prob=np.array([-1.5, 2.0], np.float32) if batched else -1.5,
        policy_version=4, explore=True, seed=None if in_chain else 11, server_timing={"model_ms": 1.25},
        request_id="r-1" if in_chain else None, target=chunk() if in_chain else None,
        chain=rng.normal(size=(*lead, 5, C, D)).astype(np.float32) if in_chain else None,
    )  # fmt: skip


@pytest.mark.parametrize("batched", [False, True])
@pytest.mark.parametrize("in_chain", [False, True])
def test_the_act_answer_survives_msgpack_and_json(batched, in_chain):
    sent = _answer(batched=batched, in_chain=in_chain)
    payload = sent.to_payload()
    assert ("target" in payload) == ("chain" in payload) == ("request_id" in payload) == in_chain
    assert "seed" in payload  # null when the request had none, but always there
    for body in (unpackb(packb(payload)), json.loads(json.dumps(jsonable(payload)))):
        got = ActResult.from_payload(body)
        for name in ("action", "clean_action", "latent", "target", "chain"):
            want = getattr(sent, name)
            assert (getattr(got, name) is None) if want is None else np.array_equal(getattr(got, name), want)
        assert isinstance(got.latent_index, np.ndarray if batched else int)
        assert isinstance(got.log_prob, np.ndarray if batched else float)
        np.testing.assert_array_equal(got.latent_index, sent.latent_index)
        np.testing.assert_array_equal(got.log_prob, sent.log_prob)
        assert (got.policy_version, got.explore, got.seed, got.request_id, got.server_timing) == (
            sent.policy_version, sent.explore, sent.seed, sent.request_id, sent.server_timing)  # fmt: skip


def test_the_openapi_schema_is_the_answers_fields():
    schema = ActResult.openapi_schema(chunk_size=C, action_dim=D, denoise_steps=4)
    full = _answer(batched=False, in_chain=True).to_payload()
    assert set(schema["properties"]) == set(full)
    assert set(schema["required"]) == set(_answer(batched=False, in_chain=False).to_payload()) - {"request_id"}
    shapes = [alt["description"] for alt in schema["properties"]["chain"]["oneOf"]]
    assert shapes == [f"shape [5, {C}, {D}]", f"shape [N, 5, {C}, {D}]"]
