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
    assert report["num_episodes"] == 2 and report["env_steps"] == 20
    assert 0.0 <= report["success_at_end"] <= 1.0
    assert len(report["videos"]) == 1 and (tmp_path / "videos").exists()
    import imageio.v2 as imageio

    frames = imageio.mimread(report["videos"][0])
    assert len(frames) >= 3 and np.asarray(frames[0]).std() > 0  # really rendered
    assert "success at end" in r.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["demos", "--task", "NoSuch-v1"], "unknown task id 'NoSuch-v1'"),
        (["demos", "--control-mode", "pd_joint_vel"], "control mode 'pd_joint_vel' has no declared action groups"),
        (["sft", "--demos", "/nonexistent/demos"], "demonstrations not found"),
        (["eval", "--checkpoint", "/nonexistent/ckpt"], "checkpoint not found"),
        (["evl"], "unknown command 'evl' (did you mean 'eval'?)"),
    ],
)
def test_cli_bad_input_is_named_before_work_starts(args, message, tmp_path):
    r = _cli(*args, check=False)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr
