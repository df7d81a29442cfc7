"""`structrl quickstart` end to end at tiny sizes: demos, SFT, evaluation, PPO on local Ray and a
local redis-server, and the fine-tuned policy evaluated on the SFT policy's seeds; the same with a
tiny VLA on rendered cameras; its budgets and the policies it refuses; and `structrl eval
--explore` building the model once."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from structrl.checkpoint import load_checkpoint


def _cli(args: list[str], cwd: Path, *, timeout: int) -> subprocess.CompletedProcess:
    """`structrl ARGS` in a fresh process in `cwd`, with its own local Ray and redis-server."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    env.pop("REDIS_URL", None), env.pop("RAY_ADDRESS", None)
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout, check=False)  # fmt: skip


def test_quickstart_compares_the_sft_and_fine_tuned_policies_on_the_same_seeds(tmp_path):
    args = ["quickstart", "--demos", "1", "--sft-steps", "5", "--eval-episodes", "2", "--videos", "0", "--workers",
            "1", "--train-env-steps", "3000", "--model.width", "32", "--model.depth", "1", "--model.heads", "2",
            "--heldout-seed", "7000", "--seed", "3", "--out", "out"]  # fmt: skip
    r = _cli(args, tmp_path, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    out = tmp_path / "out"
    report = json.loads((out / "quickstart.json").read_text())
    sft, ppo = report["sft"], report["ppo"]
    assert [e["seed"] for e in sft["episodes"]] == [e["seed"] for e in ppo["episodes"]] == [7000, 7001]
    assert report["train"]["status"] == "finished" and report["train"]["env_steps"] >= 3000
    assert report["train"]["seed"] == 3
    # the demos of seed 3, and the fine-tuned checkpoint (not the SFT one) evaluated after training
    assert (tmp_path / "data" / "demos" / "PushCube-v1" / "pd_ee_delta_pose-n1-seed3" / "manifest.json").exists()
    assert "/train/" in ppo["checkpoint"] and ppo["checkpoint"] == report["train"]["checkpoint"]
    assert "on the same 2 held-out seeds (7000+): SFT" in r.stdout and report["comparison"] in r.stdout
    assert (out / "plots" / "learning_curve.png").stat().st_size > 0


@pytest.mark.slow
def test_quickstart_with_a_pi0_tiny_runs_every_stage_on_rendered_cameras(tmp_path):
    """`structrl quickstart --policy pi0-tiny` at tiny budgets: one demo with the base and hand
    cameras at the preset's 64 px, SFT of the VLA on it, its evaluation, two PPO updates from its
    checkpoint (one worker rendering both cameras) and the fine-tuned policy's evaluation on the
    same seeds. Slow: about 3 minutes on the shared 2-core machine, most of it creating rendered
    envs in fresh processes."""
    args = ["quickstart", "--policy", "pi0-tiny", "--demos", "1", "--sft-steps", "3", "--eval-episodes", "1",
            "--videos", "0", "--workers", "1", "--train-env-steps", "40", "--segment-chunks", "2",
            "--segments-per-update", "2", "--max-episode-steps", "10", "--heldout-seed", "7000",
            "--out", "out"]  # fmt: skip
    r = _cli(args, tmp_path, timeout=1500)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads((tmp_path / "out" / "quickstart.json").read_text())
    demos = tmp_path / "data" / "demos" / "PushCube-v1" / "pd_ee_delta_pose-rgb64-base+hand-n1-seed0"
    manifest = json.loads((demos / "manifest.json").read_text())
    assert manifest["num_demos"] == 1
    sft, ppo, train = report["sft"], report["ppo"], report["train"]
    for evaluation in (sft, ppo):  # each one episode of at most 10 steps on held-out seed 7000
        assert [e["seed"] for e in evaluation["episodes"]] == [7000] and evaluation["env_steps"] <= 10
    assert train["status"] == "finished" and train["iterations"] == 2 and train["env_steps"] == 40
    assert "/train/" in ppo["checkpoint"] and ppo["checkpoint"] == train["checkpoint"]
    start, tuned = (load_checkpoint(tmp_path / e["checkpoint"]) for e in (sft, ppo))  # paths relative to its cwd
    assert start.family == tuned.family == "pi0" and tuned.model_config.cameras == ("base", "hand")
    assert tuned.model_config.vision.image_size == 64
    assert "on the same 1 held-out seeds (7000+): SFT" in r.stdout and report["comparison"] in r.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--policy", "pi0-tiny", "--model.width", "32"], "--model.* sizes the small decoder (transformer_flow); "
                                                          "--policy pi0-tiny has its preset's sizes"),
        (["--policy", "pi0"], "--policy must be transformer_flow or one of pi0-tiny, pi05-tiny, got 'pi0'"),
    ],
)  # fmt: skip
def test_quickstart_refuses_a_bad_policy_in_one_line_before_any_work(args, message, tmp_path, capsys, monkeypatch):
    from services.cli import main

    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(["quickstart", *args, "--out", "out"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("structrl quickstart: error: ") and message in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []  # no demos, no run directory


def test_quickstart_budgets_left_out_are_the_policys(tmp_path):
    """The small decoder's sizes are the ones README reports; a VLA's are its own; a size given is kept."""
    from services.cli import SMALL_BUDGET, VLA_BUDGET, QuickstartConfig, _quickstart_train

    assert QuickstartConfig().budget == SMALL_BUDGET
    assert (SMALL_BUDGET.demos, SMALL_BUDGET.sft_steps, SMALL_BUDGET.eval_episodes, SMALL_BUDGET.train_env_steps) == (
        10, 2000, 50, 100_000)  # fmt: skip
    assert QuickstartConfig(policy="pi05-tiny").budget == VLA_BUDGET
    assert QuickstartConfig(policy="pi0-tiny", eval_episodes=3).budget.eval_episodes == 3
    small = _quickstart_train(QuickstartConfig(), tmp_path / "ckpt", tmp_path / "train")
    assert (small.segment_chunks, small.segments_per_update, small.eval_every, small.eval_episodes) == (None, 24, 5, 10)
    vla = _quickstart_train(QuickstartConfig(policy="pi0-tiny"), tmp_path / "ckpt", tmp_path / "train")
    assert (vla.total_env_steps, vla.segment_chunks, vla.segments_per_update) == (
        VLA_BUDGET.train_env_steps, VLA_BUDGET.segment_chunks, VLA_BUDGET.segments_per_update)  # fmt: skip


def test_eval_explore_at_another_t_builds_the_model_once_and_keeps_the_trained_noise_head(
    sft_checkpoint, tmp_path, monkeypatch
):
    """`structrl eval --explore M --denoise-steps T` (which the quickstart's evaluations share)
    builds the checkpoint's model once, for the deterministic policy and the exploring agent
    together (a VLA is in memory once), and the agent acts with the checkpoint's trained noise
    head under the new T: as an agent at the checkpoint's T, its tensors loaded into one at T, acts."""
    import dataclasses

    import numpy as np
    import torch

    from services.cli import EvalConfig, eval_act, main
    from services.presets import method
    from structrl.agent import Agent
    from structrl.models.state_flow import TransformerFlow
    from structrl.policy import FlowPolicy

    trained = Agent.from_checkpoint(sft_checkpoint, method("structrl", 0.3))
    torch.manual_seed(0)
    with torch.no_grad():  # a noise head unlike a fresh one
        for p in trained.scheme.parameters():
            p.add_(0.5 * torch.randn_like(p))
    path = str(trained.save(tmp_path / "agent", step=1))
    assert load_checkpoint(path).policy.denoise_steps == 4

    built = []
    init = TransformerFlow.__init__

    def counted(self, *args, **kwargs):
        built.append(type(self))
        init(self, *args, **kwargs)

    monkeypatch.setattr(TransformerFlow, "__init__", counted)
    out = tmp_path / "eval.json"
    main(["eval", "--checkpoint", path, "--explore", "structrl", "--denoise-steps", "2", "--episodes", "1",
          "--max-episode-steps", "5", "--out", str(out)])  # fmt: skip
    assert built == [TransformerFlow]
    report = json.loads(out.read_text())
    assert report["explore"] == {**trained.exploration.to_dict(), "denoise_steps": 2} and report["env_steps"] == 5

    ckpt = load_checkpoint(path)
    act, exploration = eval_act(EvalConfig(checkpoint=path, explore="structrl", denoise_steps=2), ckpt,
                                FlowPolicy.from_checkpoint(ckpt))  # fmt: skip
    assert exploration == dataclasses.replace(trained.exploration, denoise_steps=2)
    reference = Agent.from_checkpoint(ckpt, exploration)
    reference.load_tensors(Agent.from_checkpoint(ckpt).tensors())  # the trained head, from the agent at T = 4
    fresh = Agent.from_checkpoint(ckpt, exploration)  # T = 2 with a fresh head
    assert reference.scheme.denoise_steps == 2
    obs = {"state": np.random.default_rng(0).normal(size=(64, ckpt.model_config.state_dim)).astype(np.float32)}
    got = act(obs, torch.Generator().manual_seed(1))
    np.testing.assert_array_equal(got, reference.act(obs, generator=torch.Generator().manual_seed(1))[0])
    assert not np.allclose(got, fresh.act(obs, generator=torch.Generator().manual_seed(1))[0], atol=1e-3)
