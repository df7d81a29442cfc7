"""Observations with images and language through the library's act path: real ManiSkill sensor
cameras (rendered through lavapipe), the task instruction table, and `FlowPolicy` / `Agent` acting
with images and a prompt on a tiny pi0 / pi0.5 checkpoint."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from vla_checkpoints import D, tiny_vla_checkpoint

from structrl.acting import model_input
from structrl.agent import Agent
from structrl.data.normalize import NormStats
from structrl.envs import TASK_HORIZONS, TASK_INSTRUCTIONS, ChunkedEnv, EnvSpec, instruction
from structrl.flow import euler_sample
from structrl.policy import FlowPolicy

S = 25  # PushCube-v1's rgb-mode state (proprio + task state)


@pytest.fixture(scope="module")
def push_obs():
    """Two observations of a real PushCube-v1 env in rgb mode: at reset and after a chunk."""
    with ChunkedEnv(EnvSpec(task="PushCube-v1", obs_mode="rgb", image_size=64)) as env:
        first = env.reset(3)
        after = env.step_chunk(np.zeros((1, 5, D), np.float32)).obs
    return first, after


def test_every_supported_task_has_one_instruction():
    assert set(TASK_INSTRUCTIONS) == set(TASK_HORIZONS)
    assert all(s and s == s.strip() for s in TASK_INSTRUCTIONS.values())
    assert EnvSpec(task="PickCube-v1").instruction == instruction("PickCube-v1") == TASK_INSTRUCTIONS["PickCube-v1"]
    with pytest.raises(ValueError, match="no instruction for task"):
        instruction("OpenDoor-v9")


def test_bad_camera_specs_name_what_is_wrong():
    with pytest.raises(ValueError, match="cameras must be distinct names"):
        EnvSpec(obs_mode="rgb", cameras=("wrist",))
    with pytest.raises(ValueError, match="cameras must be distinct names"):
        EnvSpec(obs_mode="rgb", cameras=())


def test_an_rgb_observation_has_the_base_camera_the_state_and_the_instruction(push_obs):
    obs, after = push_obs
    assert set(obs) == {"state", "images", "rgb", "prompt"}
    assert obs["state"].shape == (1, S) and obs["state"].dtype == np.float32
    assert list(obs["images"]) == ["base"]
    base = obs["images"]["base"]
    assert base.shape == (1, 64, 64, 3) and base.dtype == np.uint8
    assert base.max() > 0 and base.std() > 5  # a real rendered scene, not a blank frame
    np.testing.assert_array_equal(obs["rgb"], base)  # the small decoder's one image: the first camera
    assert obs["prompt"].tolist() == [TASK_INSTRUCTIONS["PushCube-v1"]]
    assert after["images"]["base"].shape == (1, 64, 64, 3) and not np.array_equal(after["images"]["base"], base)


def test_the_hand_camera_comes_from_the_wrist_camera_robot():
    with ChunkedEnv(EnvSpec(task="PickCube-v1", obs_mode="rgb", image_size=32, cameras=("base", "hand"))) as env:
        obs = env.reset(0)
    assert list(obs["images"]) == ["base", "hand"]
    base, hand = obs["images"]["base"], obs["images"]["hand"]
    assert base.shape == hand.shape == (1, 32, 32, 3) and base.dtype == hand.dtype == np.uint8
    assert hand.max() > 0 and not np.array_equal(base, hand)


@pytest.fixture(scope="module")
def pi0_checkpoint(tmp_path_factory):
    rng = np.random.default_rng(0)
    stats = NormStats(rng.normal(size=S), rng.uniform(0.5, 2, S), rng.normal(size=D) * 0.1, rng.uniform(0.5, 2, D))
    return tiny_vla_checkpoint(tmp_path_factory.mktemp("pi0") / "ckpt", state_dim=S, stats=stats)


def test_model_input_carries_images_and_prompt(push_obs):
    obs, _ = push_obs
    stats = NormStats(np.zeros(S), np.full(S, 2.0), np.zeros(D), np.ones(D))
    x = model_input(stats, obs, "cpu")
    assert x.images["base"].dtype == torch.uint8 and x.images["base"].shape == (1, 64, 64, 3)
    assert x.prompt == [TASK_INSTRUCTIONS["PushCube-v1"]]
    np.testing.assert_allclose(x.state.numpy(), obs["state"] / 2.0, rtol=1e-6)
    assert model_input(stats, {**obs, "prompt": "push"}, "cpu").prompt == "push"
    with pytest.raises(ValueError, match=r"obs\.prompt must hold strings"):
        model_input(stats, {**obs, "prompt": [3]}, "cpu")


def test_flow_policy_acts_on_a_real_image_observation_and_reads_images_and_prompt(pi0_checkpoint, push_obs):
    obs, after = push_obs
    policy = FlowPolicy.from_checkpoint(pi0_checkpoint)

    def chunk(o, seed=0):
        return policy.act(o, generator=torch.Generator().manual_seed(seed))

    a = chunk(obs)
    assert a.shape == (1, 5, D) and np.isfinite(a).all()
    # the act path is encode -> Euler ODE -> unnormalise, on the normalised state, images and prompt
    with torch.no_grad():
        x0 = euler_sample(policy.model, policy.model.encode(policy.observation(obs)), 3,
                          generator=torch.Generator().manual_seed(0)).x0  # fmt: skip
    np.testing.assert_allclose(a, policy.stats.unnormalize_action(x0.numpy()), atol=1e-5)
    np.testing.assert_array_equal(chunk(obs), a)
    # the images and the prompt both reach the model
    assert not np.allclose(chunk({**obs, "images": after["images"]}), a, atol=1e-4)
    assert not np.allclose(chunk({**obs, "prompt": np.array([TASK_INSTRUCTIONS["StackCube-v1"]])}), a, atol=1e-4)
    # a 32x32 frame is resized by the family's one preprocessing function: the same as 64x64 scaled
    small = {**obs, "images": {"base": obs["images"]["base"][:, ::2, ::2]}}
    assert chunk(small).shape == (1, 5, D)
    with pytest.raises(ValueError, match=r"obs\.prompt is required"):
        policy.act({k: v for k, v in obs.items() if k != "prompt"})


@pytest.mark.parametrize("family", ["pi0", "pi05"])
def test_agent_acts_with_images_and_prompt_per_row(family, tmp_path, push_obs):
    obs, after = push_obs
    agent = Agent.from_checkpoint(tiny_vla_checkpoint(tmp_path / family, family=family, state_dim=S)).eval()
    batch = {"state": np.concatenate([obs["state"], after["state"]]),
             "images": {"base": np.concatenate([obs["images"]["base"], after["images"]["base"]])},
             "prompt": [TASK_INSTRUCTIONS["PushCube-v1"], TASK_INSTRUCTIONS["PickCube-v1"]]}  # fmt: skip
    chunk, sampled = agent.act(batch, generator=torch.Generator().manual_seed(4))
    assert chunk.shape == (2, 5, D) and np.isfinite(chunk).all() and sampled.log_prob.shape == (2,)
    # row 0 alone, from the same seed with explore=False, is the clean chunk of a batch of one
    clean1, _ = agent.act({"state": batch["state"][:1], "images": {"base": batch["images"]["base"][:1]},
                           "prompt": batch["prompt"][:1]}, generator=torch.Generator().manual_seed(4),
                          explore=False)  # fmt: skip
    clean2, _ = agent.act({**batch, "state": batch["state"][:1], "images": {"base": batch["images"]["base"][:1]},
                           "prompt": batch["prompt"][0]}, generator=torch.Generator().manual_seed(4),
                          explore=False)  # fmt: skip
    np.testing.assert_allclose(clean1, clean2, atol=1e-6)
