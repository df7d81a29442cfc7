"""`structrl awac` on one task of a multi-task checkpoint, and its default noise level: the
task's policy and statistics are what the learner adapts and publishes and what a server following
the run serves; with no --sigma the level is `default_sigma` of that task's action statistics (a
resumed run keeps its own); an unknown task is one line, exit status 2, and nothing written."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from test_inference import served

from services.inference.config import ServeConfig
from services.inference.engine import PolicyEngine, WeightMismatchError
from services.inference.server import _initial_agent
from services.learner.awac import AWACLearnerConfig, AWACService
from services.store import WeightStore
from structrl.checkpoint import PolicyConfig, load_checkpoint, save_checkpoint
from structrl.client import PolicyClient
from structrl.data.normalize import NormStats
from structrl.envs.groups import action_groups
from structrl.learners.awac import AWACUpdateConfig
from structrl.models.state_flow import FlowModelConfig, TransformerFlow

S, C, D = 10, 5, 7
UNITS = NormStats(np.zeros(S), np.ones(S), np.zeros(D), np.ones(D))  # controller units
ZSCORED = NormStats(np.full(S, 0.5), np.full(S, 2.0), np.full(D, 0.1), np.full(D, 0.3))


@pytest.fixture(scope="module")
def two_tasks(tmp_path_factory) -> str:
    """A checkpoint of two tasks as multi-task SFT records them (`extra["tasks"]`, each task's
    statistics; the policy is the first task's): PushCube-v1 in controller units, PickCube-v1 z-scored."""
    torch.manual_seed(0)
    cfg = FlowModelConfig(state_dim=S, action_dim=D, chunk_size=C, width=32, depth=1, heads=2,
                          groups=action_groups("pd_ee_delta_pose").to_dict())  # fmt: skip
    tasks = {"PushCube-v1": {"stats": UNITS.to_dict()}, "PickCube-v1": {"stats": ZSCORED.to_dict()}}
    path = tmp_path_factory.mktemp("two") / "sft"
    return str(save_checkpoint(path, model=TransformerFlow(cfg), stats=UNITS, step=0, extra={"tasks": tasks},
                               policy=PolicyConfig("PushCube-v1", "pd_ee_delta_pose")))  # fmt: skip


def _service(redis_client, tmp_path, run: str, checkpoint: str, **kw) -> AWACService:
    cfg = AWACLearnerConfig(checkpoint=checkpoint, run_dir=str(tmp_path / run), awac=AWACUpdateConfig(critic_hidden=32),
                            metrics_port=None, **kw)  # fmt: skip
    return AWACService(cfg, client=redis_client, run_id=run, replay=run, capacity=100)


def test_awac_adapts_the_named_task_and_a_server_serves_that_task(two_tasks, tmp_path, redis_url, redis_client):
    first = _service(redis_client, tmp_path, "first", two_tasks)
    pick = _service(redis_client, tmp_path, "pick", two_tasks, task="PickCube-v1")
    for service, task, stats, sigma in ((first, "PushCube-v1", UNITS, 0.05), (pick, "PickCube-v1", ZSCORED, 0.2)):
        agent = service.learner.agent
        assert (agent.policy.task, agent.policy.denoise_steps, agent.exploration.sigma) == (task, 1, sigma)
        assert agent.stats.to_dict() == stats.to_dict()
        _, _, config = WeightStore(redis_client, service.scaffold.run_id).load()
        assert config["policy"]["task"] == task and config["stats"] == stats.to_dict()
        assert config["exploration"] == {"method": "structrl", "sigma": sigma, "overrides": []}
        # `structrl serve --run` serves the version the learner published: the task, its
        # statistics, and the noise level the learner chose
        with served(redis_url, run=service.scaffold.run_id) as url:
            info = PolicyClient(url).policy()
        assert (info["task"], info["version"], info["exploration"]["sigma"]) == (task, 1, sigma)
        np.testing.assert_allclose(info["action_std"], stats.act_std)
    # a server started from the checkpoint takes the task's versions when it serves that task
    _, tensors, config = WeightStore(redis_client, "pick").load()
    base, _ = _initial_agent(ServeConfig(checkpoint=two_tasks, task="PickCube-v1"), None)
    engine = PolicyEngine(base, version=0)
    assert engine.install(1, tensors, config)
    assert engine.describe()["task"] == "PickCube-v1" and engine.describe()["exploration"]["sigma"] == 0.2
    other, _ = _initial_agent(ServeConfig(checkpoint=two_tasks), None)  # the first task
    with pytest.raises(WeightMismatchError, match=r"policy .*PickCube-v1.* vs .*PushCube-v1"):
        PolicyEngine(other, version=0).install(1, tensors, config)


def test_a_resumed_awac_run_keeps_its_noise_level_and_an_explicit_sigma_wins(two_tasks, tmp_path, redis_client):
    service = _service(redis_client, tmp_path, "r", two_tasks, sigma=0.3)
    assert service.learner.agent.exploration.sigma == 0.3
    service.save()
    resumed = _service(redis_client, tmp_path, "r", two_tasks)  # no sigma: the run's own, not 0.05
    assert resumed.resumed_from is not None and resumed.learner.agent.exploration.sigma == 0.3
    assert load_checkpoint(resumed.resumed_from).extra["exploration"]["sigma"] == 0.3
    other = _service(redis_client, tmp_path, "other", two_tasks, sigma=0.07, task="PickCube-v1")
    assert other.learner.agent.exploration.sigma == 0.07


def test_awac_refuses_a_task_the_checkpoint_was_not_trained_on_in_one_line(two_tasks, tmp_path, redis_url,
                                                                          redis_client):  # fmt: skip
    out = tmp_path / "runs"
    r = subprocess.run([sys.executable, "-m", "services.cli", "awac", "--checkpoint", two_tasks, "--task",
                        "StackCube-v1", "--run", "bad", "--redis-url", redis_url, "--out-dir", str(out)],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2, r.stderr
    [line] = r.stderr.splitlines()
    assert line.startswith("structrl awac: error: checkpoint ") and line.endswith(
        "was trained on PushCube-v1, PickCube-v1, not StackCube-v1"
    ), r.stderr
    assert not out.exists() and redis_client.keys("*") == []
    # refused by the config, before Redis is reached: the same line without a Redis
    r = subprocess.run([sys.executable, "-m", "services.cli", "awac", "--checkpoint", two_tasks, "--task",
                        "StackCube-v1", "--redis-url", "redis://127.0.0.1:1/0", "--out-dir", str(out)],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2 and r.stderr.splitlines() == [line] and not out.exists()
