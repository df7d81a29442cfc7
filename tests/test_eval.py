"""Evaluation on real ManiSkill episodes, the CLI end to end, and bad input at the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from structrl.envs import EnvSpec
from structrl.evaluation import evaluate


def test_eval_counts_success_from_replayed_demos(pushcube_demos):
    """An open-loop policy that replays demo 0 succeeds on demo 0's seed and is scored so."""
    from structrl.data import load_demos

    meta = json.loads((pushcube_demos / "trajectory.json").read_text())
    demo = load_demos(pushcube_demos).trajectories[0]
    seed = meta["episodes"][0]["reset_kwargs"]["seed"]
    t = {"i": 0}

    def replay(obs, gen):
        chunk = demo.actions[t["i"] : t["i"] + 5]
        t["i"] += 5
        if len(chunk) < 5:
            chunk = np.concatenate([chunk, np.zeros((5 - len(chunk), 7), np.float32)])
        return chunk[None]

    report = evaluate(replay, EnvSpec(task="PushCube-v1"), [seed])
    assert report.success_once == 1.0 and report.episodes[0].steps <= len(demo.actions) + 5

    idle = evaluate(
        lambda obs, gen: np.zeros((1, 5, 7), np.float32), EnvSpec(task="PushCube-v1", max_episode_steps=20), [0, 1]
    )
    assert idle.success_once == 0.0 and idle.env_steps == 40 and idle.num_episodes == 2


def _cli(*args, check=True):
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, check=check)


def test_cli_sft_then_eval_writes_a_report_and_video(tmp_path, pushcube_demos):
    """The report's figures are the aggregates of the episodes it lists, and those episodes are the
    checkpoint's deterministic policy on the fixed seeds: evaluated again in-process, they repeat."""
    out = tmp_path / "run"
    _cli(
        "sft",
        "--demos",
        str(pushcube_demos),
        "--out-dir",
        str(out),
        "--steps",
        "4",
        "--batch-size",
        "8",
        "--model.width",
        "32",
        "--model.depth",
        "1",
        "--model.heads",
        "2",
    )
    report_path = tmp_path / "eval.json"
    r = _cli(
        "eval",
        "--checkpoint",
        str(out / "checkpoints" / "latest"),
        "--episodes",
        "2",
        "--max-episode-steps",
        "10",
        "--videos",
        "1",
        "--out",
        str(report_path),
    )
    report = json.loads(report_path.read_text())
    episodes = report["episodes"]
    assert report["num_episodes"] == 2 and report["env_steps"] == 20
    assert [e["seed"] for e in episodes] == [100_000, 100_001]  # the CLI's default fixed seeds
    assert report["env_steps"] == sum(e["steps"] for e in episodes)
    assert report["success_at_end"] == np.mean([e["success_at_end"] for e in episodes])
    assert report["success_once"] == np.mean([e["success_once"] for e in episodes])
    assert report["mean_reward"] == pytest.approx(np.mean([e["reward"] for e in episodes]))
    assert report["mean_length"] == np.mean([e["steps"] for e in episodes])
    assert f"success at end {report['success_at_end']:.1%}, success once {report['success_once']:.1%}" in r.stdout

    from structrl.policy import FlowPolicy

    policy = FlowPolicy.from_checkpoint(out / "checkpoints" / "latest")
    again = evaluate(
        lambda obs, gen: policy.act(obs, generator=gen),
        EnvSpec(task="PushCube-v1", control_mode=policy.config.control_mode, max_episode_steps=10, backend="cpu"),
        [e["seed"] for e in episodes],
    )
    for e, a in zip(episodes, again.episodes, strict=True):
        assert (a.seed, a.steps, a.success_at_end, a.success_once) == (
            e["seed"],
            e["steps"],
            e["success_at_end"],
            e["success_once"],
        )
        assert a.reward == pytest.approx(e["reward"], rel=1e-4, abs=1e-6)
    # The rewards tell the two seeds apart: the check above compares episodes, not constants.
    assert episodes[0]["reward"] != episodes[1]["reward"]
    assert len(report["videos"]) == 1 and (tmp_path / "videos").exists()
    import imageio.v2 as imageio

    frames = imageio.mimread(report["videos"][0])
    assert len(frames) >= 3 and np.asarray(frames[0]).std() > 0  # really rendered


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["demos", "--task", "NoSuch-v1"], "unknown task id 'NoSuch-v1'"),
        (["demos", "--control-mode", "pd_joint_vel"], "control mode 'pd_joint_vel' has no declared action groups"),
        (["sft", "--demos", "/nonexistent/demos"], "demonstrations not found"),
        (["eval", "--checkpoint", "/nonexistent/ckpt"], "checkpoint not found"),
        (["evl"], "Unrecognized options: evl"),
    ],
)
def test_cli_bad_input_is_named_before_work_starts(args, message, tmp_path):
    r = _cli(*args, check=False)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr


@pytest.mark.parametrize(("method", "rho_pos"), [("gaussian", 0.0), ("structrl", 0.8)])
def test_eval_explore_runs_the_exploring_policy_with_its_noise(tiny_checkpoint, method, rho_pos):
    """`eval --explore M --sigma S` acts as the rollout workers do: the noise-free chunk plus the
    method's noise, at scale S (identity statistics: env units are the policy's), AR(1) along the
    chunk for structrl; without --explore it is the deterministic policy."""
    import torch

    from services.cli import EvalConfig, eval_act
    from services.presets import method as preset
    from structrl.agent import Agent
    from structrl.checkpoint import load_checkpoint
    from structrl.policy import FlowPolicy

    path = tiny_checkpoint("PushCube-v1", state_dim=9, chunk_size=5)
    ckpt = load_checkpoint(path)
    policy = FlowPolicy.from_checkpoint(ckpt)
    obs = {"state": np.random.default_rng(0).normal(size=(4000, 9)).astype(np.float32)}
    sigma = 0.3
    det_act, none = eval_act(EvalConfig(checkpoint=path), ckpt, policy)
    det = det_act(obs, torch.Generator().manual_seed(1))
    assert none is None
    assert np.array_equal(det, policy.act(obs, generator=torch.Generator().manual_seed(1)))
    noisy, exploration = eval_act(EvalConfig(checkpoint=path, explore=method, sigma=sigma), ckpt, policy)
    assert (exploration.method, exploration.sigma) == (method, sigma)
    executed = noisy(obs, torch.Generator().manual_seed(1))
    _, sampled = Agent.from_checkpoint(ckpt, preset(method, sigma)).act(obs, generator=torch.Generator().manual_seed(1))
    noise = executed - sampled.clean.numpy()  # the executed chunk less its own noise-free chunk
    assert abs(noise.std() / sigma - 1) < 0.03 and abs(noise.mean()) < 0.01
    pos = noise[..., :3]
    lag1 = (pos[:, 1:] * pos[:, :-1]).mean() / (pos**2).mean()
    assert abs(lag1 - rho_pos) < 0.05
    with pytest.raises(ValueError, match="--sigma is the base noise level of --explore"):
        EvalConfig(checkpoint=path, sigma=0.1)
