"""A run's exploration overrides: ablation (c)'s consistency variants and (d)'s number of
denoising steps reach the scheme, the agent's policy and its checkpoint."""

import dataclasses

import pytest

from services.presets import method
from services.train import TrainConfig
from structrl.agent import Agent, ExplorationSpec
from structrl.checkpoint import load_checkpoint
from structrl.exploration import CONSISTENCY_VARIANTS


@pytest.mark.parametrize("variant", sorted(CONSISTENCY_VARIANTS))
def test_a_consistency_variant_configures_the_action_space_scheme(tiny_checkpoint, variant):
    ckpt = tiny_checkpoint("PushCube-v1", state_dim=25)
    agent = Agent.from_checkpoint(ckpt, method("structrl", 0.1, consistency=variant))
    cfg = agent.scheme.config
    for key, value in CONSISTENCY_VARIANTS[variant].items():
        assert getattr(cfg, key) == value
    assert cfg.structured.sigma_base == 0.1


def test_denoise_steps_replace_the_checkpoints_and_are_saved(tiny_checkpoint, tmp_path):
    ckpt = tiny_checkpoint("PushCube-v1", state_dim=25)
    assert load_checkpoint(ckpt).policy.denoise_steps == 4
    spec = method("gaussian", 0.05, denoise_steps=2)
    agent = Agent.from_checkpoint(ckpt, spec)
    assert agent.policy.denoise_steps == 2 and agent.scheme.denoise_steps == 2
    saved = load_checkpoint(agent.save(tmp_path / "a", step=1))
    assert saved.policy.denoise_steps == 2
    assert ExplorationSpec.from_dict(saved.extra["exploration"]) == spec
    again = Agent.from_checkpoint(saved, spec)  # resumes with every tensor of the saved agent
    assert again.policy.denoise_steps == 2
    # without the override, the spec's dict is the one older checkpoints carry
    assert "denoise_steps" not in method("gaussian").to_dict()


def test_bad_overrides_are_refused_naming_them(tiny_checkpoint):
    ckpt = tiny_checkpoint("PushCube-v1", state_dim=25)
    with pytest.raises(ValueError, match="unknown consistency variant 'last'"):
        TrainConfig(checkpoint=ckpt, consistency="last")
    with pytest.raises(ValueError, match="for action-space methods"):
        TrainConfig(checkpoint=ckpt, method="flow_sde", consistency="random_last")
    with pytest.raises(ValueError, match="denoise_steps must be >= 1"):
        TrainConfig(checkpoint=ckpt, denoise_steps=0)
    assert dataclasses.replace(TrainConfig(checkpoint=ckpt), consistency="2ndlast_last").consistency == "2ndlast_last"


def test_the_default_sigma_follows_the_checkpoints_action_space(tiny_checkpoint):
    """No --sigma: 0.2 in units of the demos' spread when actions are z-scored, 0.05 in controller
    units (identity statistics), and the run's Trainer resolves it from its checkpoint."""
    import numpy as np

    from services.presets import SIGMA_CONTROLLER_UNITS, SIGMA_NORMALISED
    from services.train import Trainer
    from structrl.data.normalize import NormStats

    zscored = NormStats(np.zeros(25), np.ones(25), np.full(7, 0.1), np.full(7, 0.05))
    units = NormStats(np.zeros(25), np.ones(25), np.zeros(7), np.ones(7))
    assert zscored.actions_normalised and not units.actions_normalised
    assert (SIGMA_NORMALISED, SIGMA_CONTROLLER_UNITS) == (0.2, 0.05)
    assert method("structrl", stats=zscored).sigma == 0.2 and method("structrl", stats=units).sigma == 0.05
    assert method("gaussian").sigma == 0.05 and method("gaussian", 0.3, stats=zscored).sigma == 0.3
    for stats, sigma in ((zscored, 0.2), (None, 0.05)):
        ckpt = tiny_checkpoint("PushCube-v1", state_dim=25, stats=stats, name=f"sigma{sigma}")
        assert Trainer(TrainConfig(checkpoint=ckpt, method="structrl")).exploration.sigma == sigma
