"""A multi-task pi0.5 SFT checkpoint in the services: `structrl serve --task` and `structrl train
--task` take one of its tasks with that task's statistics, and refuse a task it was not trained
on in one line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from vla_demos import synthetic_image_demos

from services.inference.config import ServeConfig
from services.inference.engine import policy_spec
from services.inference.server import _initial_agent
from structrl.envs import TASK_INSTRUCTIONS
from structrl.sft import SFTConfig, train_sft

STRUCTRL = Path(sys.executable).parent / "structrl"


@pytest.fixture(scope="module")
def multi_task_checkpoint(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("multi")
    push = synthetic_image_demos(root / "push", task="PushCube-v1", state_dim=25, seed=1)
    pick = synthetic_image_demos(root / "pick", task="PickCube-v1", state_dim=29, seed=2)
    cfg = SFTConfig(demos=(str(push), str(pick)), out_dir=str(root / "sft"), policy="pi05-tiny", image_size=16,
                    steps=1, batch_size=4, warmup_steps=1)  # fmt: skip
    return train_sft(cfg)


def test_serve_task_picks_the_task_and_its_statistics(multi_task_checkpoint):
    first, _ = _initial_agent(ServeConfig(checkpoint=str(multi_task_checkpoint)), None)
    pick, _ = _initial_agent(ServeConfig(checkpoint=str(multi_task_checkpoint), task="PickCube-v1"), None)
    assert first.policy.task == "PushCube-v1" and first.stats.obs_dim == 25
    assert pick.policy.task == "PickCube-v1" and pick.stats.obs_dim == 29
    assert pick.model.state_dim == first.model.state_dim == 29
    # pi0.5 counts the state's tokens in the prompt: the check sees the padded width encode sees
    spec = policy_spec(first)
    spec.check_prompt(TASK_INSTRUCTIONS["PushCube-v1"], np.zeros(25, np.float32))
    out = first.act({"state": np.zeros((1, 25), np.float32), "prompt": TASK_INSTRUCTIONS["PushCube-v1"],
                     "images": {"base": np.zeros((1, 16, 16, 3), np.uint8)}}, explore=False)  # fmt: skip
    assert out[0].shape == (1, 5, 7)
    with pytest.raises(ValueError, match="trained on PushCube-v1, PickCube-v1, not StackCube-v1"):
        _initial_agent(ServeConfig(checkpoint=str(multi_task_checkpoint), task="StackCube-v1"), None)
    with pytest.raises(ValueError, match="it needs --checkpoint"):
        ServeConfig(run="r", task="PickCube-v1")


def test_train_takes_a_task_of_a_multi_task_checkpoint_and_refuses_another_in_one_line(multi_task_checkpoint, tmp_path):
    from services.train import TrainConfig, Trainer

    trainer = Trainer(TrainConfig(checkpoint=str(multi_task_checkpoint), task="PickCube-v1", out_dir=str(tmp_path)))
    assert trainer.task == "PickCube-v1" and trainer.run_id == "structrl-PickCube-v1-s0"
    r = subprocess.run([str(STRUCTRL), "train", "--checkpoint", str(multi_task_checkpoint), "--task", "StackCube-v1",
                        "--out-dir", str(tmp_path / "runs")], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "COLUMNS": "200"})  # fmt: skip
    assert r.returncode == 2
    [line] = r.stderr.splitlines()
    assert line.startswith("structrl train: error: checkpoint ") and line.endswith(
        "was trained on PushCube-v1, PickCube-v1, not StackCube-v1"
    ), r.stderr
    assert not (tmp_path / "runs").exists()
