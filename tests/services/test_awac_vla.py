"""AWAC with a tiny pi0 / pi0.5 end to end on real parts: `structrl serve` (a real uvicorn, following the
run's weights) and `structrl awac` (`services.cli.main`) on one real Redis, a robot stand-in
acting through `PolicyClient` with two cameras and a prompt and posting its chunks with their
frames. The learner's versions train the action expert and leave the frozen VLM bit-identical,
and the server acts with them."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import torch
from test_inference_vla import CAMERAS, PROMPT, SIDE, C, S, served
from vla_checkpoints import D, tiny_vla_checkpoint

from services.cli import main
from services.store import ReplayBuffer, WeightStore
from structrl.checkpoint import load_checkpoint
from structrl.client import ChunkTransition, PolicyClient, transitions_batch
from structrl.frozen_base import FROZEN_BASE
from structrl.transitions import image_field, unpack_prompts

RUN, N = "vla-awac", 8


def _robot(redis_url: str, sft: str, out: dict, learner_done: threading.Event) -> None:
    """`structrl serve --checkpoint SFT --run RUN` (the checkpoint holds the frozen VLM the run's
    versions leave out) and a robot on it: once the server acts with the learner's first version
    (T = 1, so the stored latent is x1), act N chunks with random frames and post them with their
    frames and prompt (every fourth a human's); once the learner is done, act with its last version."""
    rng = np.random.default_rng(0)
    frames = lambda: {c: rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8) for c in CAMERAS}  # noqa: E731
    try:
        with served(redis_url, sft, run=RUN, replay=RUN, poll_s=0.1) as url, PolicyClient(url, timeout=30) as client:
            deadline = time.monotonic() + 60
            while client.policy()["version"] < 1:
                if time.monotonic() > deadline:
                    raise TimeoutError("the server did not take the learner's first version")
                time.sleep(0.05)
            out["policy"] = client.policy()
            rows = []
            state, images = rng.normal(size=S).astype(np.float32), frames()
            for k in range(N):
                a = client.act(state, images=images, prompt=PROMPT, seed=k)
                next_state, next_images = rng.normal(size=S).astype(np.float32), frames()
                rewards = np.zeros(C, np.float32)
                rewards[-1] = float(a.action[0, 0] > 0)
                rows.append(ChunkTransition(
                    obs=state, next_obs=next_state, action=a.action, rewards=rewards, steps=C, done=False,
                    truncated=k == N - 1, latent=a.latent, latent_index=int(a.latent_index),
                    policy_version=a.policy_version, transition_id=f"{RUN}/{k}", intervention=k % 4 == 0,
                    images=images, next_images=next_images, prompt=PROMPT,
                ))  # fmt: skip
                state, images = next_state, next_images
            out["rows"] = rows
            out["reply"] = client.send_transitions(transitions_batch(rows))
            learner_done.wait(120)
            deadline = time.monotonic() + 30  # the server follows the learner's newest version
            while client.policy()["version"] < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            out["after"] = client.act(rows[0].obs, images=rows[0].images, prompt=PROMPT, seed=1)
    except Exception as e:  # reported by the test
        out["error"] = e


@pytest.mark.parametrize("family", ["pi0", "pi05"])
def test_structrl_awac_trains_a_tiny_vla_from_transitions_posted_with_images(family, tmp_path, redis_url,
                                                                             redis_client, capsys):  # fmt: skip
    sft = str(tiny_vla_checkpoint(tmp_path / "sft", family=family, state_dim=S, cameras=CAMERAS))
    robot: dict = {}
    learner_done = threading.Event()
    thread = threading.Thread(target=_robot, args=(redis_url, sft, robot, learner_done), daemon=True)
    thread.start()
    try:
        main(["awac", "--checkpoint", sft, "--run", RUN, "--redis-url", redis_url, "--out-dir", str(tmp_path / "runs"),
              "--replay-capacity", "100", "--min-transitions", str(N), "--batch-size", "4", "--utd", "100",
              "--critic-warmup", "2", "--publish-every", "2", "--max-updates", "4", "--metrics-port", "None",
              "--log-every", "0", "--duration-s", "120"])  # fmt: skip
    finally:
        learner_done.set()
        thread.join(60)
    assert "error" not in robot, robot.get("error")
    summary = json.loads(next(x for x in capsys.readouterr().out.splitlines() if x.startswith('{"run"')))
    # version 1 at the start, version 2 after the second actor update
    assert summary | {"checkpoint": None} == {"run": RUN, "critic_updates": 4, "actor_updates": 2, "version": 2,
                                              "checkpoint": None, "online": N, "demo": 2}  # fmt: skip
    # the server, started from the checkpoint (T = 3), acted with the learner's first version (T = 1)
    # and then with its last
    assert load_checkpoint(sft).policy.denoise_steps == 3
    policy = robot["policy"]
    assert policy["version"] == 1 and policy["denoise_steps"] == 1 and policy["cameras"] == list(CAMERAS)
    assert all(r.policy_version == 1 and r.latent_index == 0 for r in robot["rows"])
    assert robot["reply"]["accepted"] == N and robot["reply"]["demo_accepted"] == 2
    assert robot["after"].policy_version == 2 and robot["after"].action.shape == (C, D)
    # the rows the learner drew: each camera's frames and the prompt, as posted
    stored = ReplayBuffer(redis_client, f"{RUN}-online", capacity=100).rows([3])
    np.testing.assert_array_equal(stored[image_field("hand", next_obs=True)][0], robot["rows"][3].next_images["hand"])
    assert unpack_prompts(stored["prompt"], stored["prompt_len"]) == [PROMPT]
    # the published version carries the trainable share over the frozen VLM's identity; the learner's
    # checkpoint holds every tensor: the expert moved, the frozen VLM is the SFT checkpoint's to the bit
    start = load_checkpoint(sft).weights
    version, tensors, config = WeightStore(redis_client, RUN).load()
    assert version == 2 and config["family"] == family and config["policy"]["denoise_steps"] == 1
    assert FROZEN_BASE in config and not any(k.startswith("model.paligemma.") for k in tensors)
    trained = load_checkpoint(summary["checkpoint"])
    assert trained.step == 4 and trained.policy.denoise_steps == 1
    vlm = [k for k in start if k.startswith("paligemma.")]
    assert vlm and all(torch.equal(start[k], trained.weights[k]) for k in vlm)
    conditioning = "state_proj.weight" if family == "pi0" else "time_mlp_in.weight"
    for name in ("action_out_proj.weight", "action_in_proj.weight", conditioning,
                 "expert.layers.0.self_attn.q_proj.weight"):  # fmt: skip
        assert not torch.equal(start[name], trained.weights[name]), name
        assert torch.equal(trained.weights[name], tensors[f"model.{name}"]), name


def test_structrl_awac_refuses_the_small_decoder_on_the_rgb_image_in_one_line(tmp_path, redis_url, capsys):
    from structrl.checkpoint import PolicyConfig, save_checkpoint
    from structrl.data.normalize import NormStats
    from structrl.envs.groups import action_groups
    from structrl.models.state_flow import FlowModelConfig, TransformerFlow

    cfg = FlowModelConfig(state_dim=S, action_dim=D, width=32, depth=1, heads=2, use_rgb=True, image_size=16,
                          groups=action_groups("pd_ee_delta_pose").to_dict())  # fmt: skip
    stats = NormStats(np.zeros(S), np.ones(S), np.zeros(D), np.ones(D))
    path = save_checkpoint(tmp_path / "rgb", model=TransformerFlow(cfg), stats=stats, step=0,
                           policy=PolicyConfig("PushCube-v1", "pd_ee_delta_pose", obs_mode="rgb"))  # fmt: skip
    with pytest.raises(SystemExit) as exited:
        main(["awac", "--checkpoint", str(path), "--run", "rgb-awac", "--redis-url", redis_url, "--out-dir",
              str(tmp_path / "runs"), "--metrics-port", "None"])  # fmt: skip
    assert exited.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "this policy reads the small decoder's rgb image" in err[0], err


def test_the_engine_serves_a_t1_version_of_its_checkpoint_and_refuses_another_policy(tmp_path):
    """A server started from a checkpoint (T = 3) takes the AWAC learner's versions of it (T = 1:
    the denoising steps are how a version decodes) and reports their steps; a version whose policy
    differs otherwise is refused."""
    import dataclasses

    from services.inference.engine import PolicyEngine, WeightMismatchError
    from structrl.agent import Agent, ExplorationSpec
    from structrl.learners.awac import t1_agent

    sft = str(tiny_vla_checkpoint(tmp_path / "sft", state_dim=S, cameras=CAMERAS))
    engine = PolicyEngine(Agent.from_checkpoint(sft), version=0)
    assert engine.spec.denoise_steps == 3
    learner = t1_agent(sft, ExplorationSpec("structrl", 0.1))
    tensors, config = learner.versioned()  # the trainable share over the checkpoint's frozen VLM
    assert engine.install(1, tensors, config)
    assert engine.spec.denoise_steps == engine.describe()["denoise_steps"] == 1 and engine.version == 1
    other = {**config, "policy": dataclasses.asdict(dataclasses.replace(learner.policy, control_mode="pd_joint_pos"))}
    with pytest.raises(WeightMismatchError, match="another architecture or policy config"):
        engine.install(2, tensors, other)
    assert engine.version == 1
