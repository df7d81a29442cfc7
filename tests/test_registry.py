"""The model registry (families, checkpoints through it) and the exploration-method registry (a
method is one entry, and a PPO update runs with one registered here)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from structrl.agent import Agent, ExplorationSpec
from structrl.checkpoint import CheckpointError, PolicyConfig, load_checkpoint, save_checkpoint
from structrl.data.normalize import NormStats
from structrl.envs.groups import action_groups
from structrl.exploration import METHODS, ActionSpaceScheme, Method, action_space_methods, make_scheme, register_method
from structrl.models import (
    FAMILIES,
    FlowModelConfig,
    ModelFamily,
    Observation,
    TransformerFlow,
    build_model,
    family_of,
)
from structrl.policy import FlowPolicy
from structrl.registry import Registry

S, C, D = 9, 5, 7
GROUPS = action_groups("pd_ee_delta_pose")
CONFIG = {"state_dim": S, "action_dim": D, "chunk_size": C, "width": 32, "depth": 1, "heads": 2,
          "groups": GROUPS.to_dict()}  # fmt: skip
POLICY = PolicyConfig("PushCube-v1", "pd_ee_delta_pose")


def _stats(seed: int = 0) -> NormStats:
    rng = np.random.default_rng(seed)
    return NormStats(rng.normal(size=S), rng.uniform(0.5, 2, S), rng.normal(size=D) * 0.1, rng.uniform(0.5, 2, D))


def _obs(n: int = 3, seed: int = 1) -> dict[str, np.ndarray]:
    return {"state": np.random.default_rng(seed).normal(size=(n, S)).astype(np.float32)}


class WideFlow(TransformerFlow):
    """A second family for the registry tests: the small decoder's code under another class."""


@pytest.fixture
def wide_family():
    FAMILIES.register("wide_flow", ModelFamily(config=FlowModelConfig, model=WideFlow))
    yield "wide_flow"
    FAMILIES.unregister("wide_flow")


# ---------------------------------------------------------------------------- model registry
def test_build_model_by_family_name_from_a_json_config():
    torch.manual_seed(0)
    model = build_model("transformer_flow", CONFIG)
    assert type(model) is TransformerFlow and model.config == FlowModelConfig(**CONFIG)
    assert family_of(model) == "transformer_flow" and model.image_size is None
    with pytest.raises(ValueError, match="not a transformer_flow model config"):
        build_model("transformer_flow", {**CONFIG, "layers": 3})


def test_a_checkpoint_records_its_family_and_loads_through_the_registry(tmp_path, wide_family):
    torch.manual_seed(0)
    model = build_model(wide_family, CONFIG)
    path = save_checkpoint(tmp_path / "ckpt", model=model, policy=POLICY, stats=_stats(), step=3)
    assert json.loads((path / "config.json").read_text())["family"] == "wide_flow"
    ckpt = load_checkpoint(path)
    assert ckpt.family == "wide_flow" and ckpt.model_config == FlowModelConfig(**CONFIG)
    loaded = ckpt.build_model()
    assert type(loaded) is WideFlow
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in model.state_dict().items())
    policy = FlowPolicy.from_checkpoint(path)
    assert type(policy.model) is WideFlow
    gen = lambda: torch.Generator().manual_seed(4)  # noqa: E731
    # the same weights under the default family act the same: the family names the code, not the math
    twin = FlowPolicy(model=build_model("transformer_flow", CONFIG), stats=ckpt.stats, config=ckpt.policy)
    twin.model.load_state_dict(model.state_dict())
    np.testing.assert_array_equal(policy.act(_obs(), generator=gen()), twin.act(_obs(), generator=gen()))


def test_an_unknown_family_is_refused_in_one_line_naming_the_known_ones(tmp_path):
    path = save_checkpoint(tmp_path / "ckpt", model=build_model("transformer_flow", CONFIG), policy=POLICY,
                           stats=_stats(), step=0)  # fmt: skip
    config = json.loads((path / "config.json").read_text())
    (path / "config.json").write_text(json.dumps({**config, "family": "gr00t"}))
    with pytest.raises(ValueError, match=r"unknown model family 'gr00t'.*known: transformer_flow") as err:
        load_checkpoint(path)
    assert isinstance(err.value, CheckpointError) and "\n" not in str(err.value)
    with pytest.raises(ValueError, match="unknown model family 'gr00t'"):
        build_model("gr00t", CONFIG)

    class Unregistered(TransformerFlow):
        pass

    with pytest.raises(ValueError, match="not the model class of a registered family"):
        family_of(Unregistered(FlowModelConfig(**CONFIG)))


def test_an_agent_checkpoint_keeps_its_heads_beside_the_model(tmp_path):
    torch.manual_seed(0)
    agent = Agent(build_model("transformer_flow", CONFIG), _stats(), POLICY, ExplorationSpec("structrl", 0.1))
    with torch.no_grad():
        for p in agent.parameters():
            p.add_(0.01 * torch.randn_like(p))  # away from the fresh heads' initial values
    path = agent.save(tmp_path / "agent", step=1)
    ckpt = load_checkpoint(path)
    assert set(ckpt.weights) == set(agent.model.state_dict())  # the model file holds the model only
    assert ckpt.extra_weights and all(k.startswith(("scheme.", "value.")) for k in ckpt.extra_weights)
    again = Agent.from_checkpoint(path)
    assert all(torch.equal(v, again.tensors()[k]) for k, v in agent.tensors().items())
    fresh = Agent.from_checkpoint(path, ExplorationSpec("gaussian", 0.1))  # another method: fresh heads
    assert not torch.equal(fresh.value.net[0].weight, agent.value.net[0].weight)
    FlowPolicy.from_checkpoint(path)  # the model alone, strictly


def test_a_format1_checkpoint_reads_as_the_small_decoder_with_its_heads(tmp_path):
    """Format 1 had no family and kept an agent's heads in model.safetensors, under an
    exploration dict keyed "scheme"."""
    torch.manual_seed(0)
    agent = Agent(build_model("transformer_flow", CONFIG), _stats(), POLICY, ExplorationSpec("structrl", 0.1))
    path = tmp_path / "old"
    path.mkdir()
    tensors = {k.removeprefix("model."): v.contiguous() for k, v in agent.tensors().items()}
    save_file(tensors, str(path / "model.safetensors"))
    config = {"format": 1, "model": CONFIG, "policy": POLICY.__dict__, "step": 7,
              "extra": {"exploration": {"scheme": "structrl", "sigma": 0.1, "overrides": []}}}  # fmt: skip
    (path / "config.json").write_text(json.dumps(config))
    agent.stats.save(path / "stats.json")
    ckpt = load_checkpoint(path)
    assert ckpt.family == "transformer_flow" and ckpt.step == 7
    assert set(ckpt.weights) == set(agent.model.state_dict())
    again = Agent.from_checkpoint(path)
    assert again.exploration == ExplorationSpec("structrl", 0.1)
    assert all(torch.equal(v, again.tensors()[k]) for k, v in agent.tensors().items())


# ---------------------------------------------------------------------------- method registry
def test_the_registry_names_what_it_knows():
    reg = Registry("colour", {"red": 1})
    with pytest.raises(ValueError, match=r"unknown colour 'rde' \(did you mean 'red'\?\); known: red"):
        reg["rde"]
    with pytest.raises(ValueError, match="already registered"):
        reg.register("red", 2)
    assert reg.register("blue", 3) == 3 and reg.names() == ("red", "blue") and reg.unregister("blue") == 3
    assert action_space_methods() == ("structrl", "gaussian", "structrl_rho_low")
    with pytest.raises(ValueError, match="noise law"):
        Method(ActionSpaceScheme, "laplace")


@pytest.fixture
def throwaway_method():
    """A method that exists only in this test: StructRL's chain and law at other AR(1) coefficients."""
    name = "structrl_rho_mid"
    register_method(name, Method(ActionSpaceScheme, "structured", rho=(0.5, 0.4, 0.3)))
    yield name
    METHODS.unregister(name)


def test_a_registered_method_builds_its_scheme(throwaway_method):
    torch.manual_seed(0)
    model = build_model("transformer_flow", CONFIG)
    scheme = make_scheme(throwaway_method, model, denoise_steps=4, sigma=0.3)
    assert isinstance(scheme, ActionSpaceScheme) and scheme.config.structured.sigma_base == 0.3
    want = torch.tensor([0.5, 0.5, 0.5, 0.4, 0.4, 0.4, 0.3])
    torch.testing.assert_close(scheme.noise.rho(), want, rtol=1e-3, atol=1e-4)
    assert throwaway_method in action_space_methods()


def test_a_ppo_update_runs_with_a_method_registered_through_the_registry(throwaway_method):
    from structrl.learners.ppo import PPOConfig, PPOLearner
    from structrl.segment import Segment

    torch.manual_seed(0)
    agent = Agent(build_model("transformer_flow", CONFIG), _stats(), POLICY, ExplorationSpec(throwaway_method, 0.1))
    rng = np.random.default_rng(0)
    t = 6
    segments = []
    for i in range(4):
        obs = rng.normal(size=(t + 1, S)).astype(np.float32)  # normalised states, as a worker stores them
        with torch.no_grad():
            ctx = agent.model.encode(Observation(state=torch.from_numpy(obs[:t])))
            sampled = agent.scheme.sample(agent.model, ctx, torch.Generator().manual_seed(i))
        segments.append(Segment(obs=obs, final_obs=np.zeros((t, S), np.float32),
                                reward=rng.normal(size=t).astype(np.float32), done=np.zeros(t, bool),
                                truncated=np.zeros(t, bool), success=np.zeros(t, bool), sampled=sampled))  # fmt: skip
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    learner = PPOLearner(agent, PPOConfig(critic_warmup_updates=0, epochs=2, minibatch=8, actor_lr=1e-4), seed=0)
    stats = learner.update(segments)
    assert stats["minibatches"] > 0 and np.isfinite(stats["loss"]) and stats["actor_updated"] == 1.0
    assert "reg_budget" in stats  # the structured law's regulariser ran
    moved = lambda prefix: any(not torch.equal(before[k], v) for k, v in agent.state_dict().items()  # noqa: E731
                               if k.startswith(prefix))  # fmt: skip
    assert moved("model.") and moved("scheme.noise.net") and moved("value.")
