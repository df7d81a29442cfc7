"""The whole robot-learning stack, natively: stack up; robot-sim with interventions through the API;
the AWAC learner updates; the server swaps versions; Prometheus scrapes everything and every
dashboard panel's PromQL answers; kill -9 the learner and stop Redis without losing an
acknowledged transition; stack down leaves nothing behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from services.awac_run import AWACOptions
from services.stack import StackUpConfig, _alive, down, restart, status, up
from services.store import ReplayBuffer, WeightStore, connect

ROOT = Path(__file__).resolve().parents[2]
PICKCUBE_STATE = 42  # PickCube-v1 state observation size (checked in the test below)


@pytest.fixture(scope="module")
def pick_checkpoint(tiny_checkpoint) -> str:
    """An untrained PickCube-v1 policy (the corrector provides the successes)."""
    return tiny_checkpoint("PickCube-v1", state_dim=PICKCUBE_STATE, name="stack")


def _wait(predicate, what: str, timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(0.25)


def _robot_sim(url: str, out: Path, *, episodes: int, seed: int, hz: float) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "robot-sim", "--url", url, "--episodes", str(episodes),
         "--seed", str(seed), "--control-hz", str(hz), "--intervention-rate", "0.5", "--max-episode-steps", "40",
         "--run-name", f"sim{seed}", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip


def _query(prom: str, expr: str) -> list:
    r = httpx.get(f"{prom}/api/v1/query", params={"query": expr}, timeout=10).json()
    assert r["status"] == "success", (expr, r)
    return r["data"]["result"]


def _panel_queries(name: str) -> list[str]:
    dash = json.loads((ROOT / "deploy/grafana/dashboards" / f"{name}.json").read_text())
    return [t["expr"] for p in dash["panels"] for t in p["targets"]]


def test_pickcube_state_size_matches_the_fixture():
    from structrl.envs.maniskill import ChunkedEnv, EnvSpec

    with ChunkedEnv(EnvSpec(task="PickCube-v1")) as env:
        assert env.reset(0)["state"].shape[-1] == PICKCUBE_STATE


def test_the_stack_learns_from_robot_sim_survives_faults_and_stops_clean(pick_checkpoint, tmp_path):
    d = tmp_path / "stack"
    learner = AWACOptions(critic_warmup=5, batch_size=16, publish_every=2, checkpoint_every=5, utd=2.0, actor_lr=1e-4)
    state = up(StackUpConfig(checkpoint=pick_checkpoint, run="robot", dir=str(d), learner=learner,
                             scrape_interval_s=1.0))  # fmt: skip
    try:
        learner_cmd = state["commands"]["learner"]
        assert learner_cmd[learner_cmd.index("--actor-lr") + 1] == "0.0001" and "--critic-lr" not in learner_cmd
        url, prom = state["inference_url"], state["prometheus_url"]
        client = connect(state["redis_url"])
        online = ReplayBuffer(client, "robot-online", capacity=200_000)
        demo = ReplayBuffer(client, "robot-demo", capacity=200_000)
        weights = WeightStore(client, "robot")

        # robot-sim drives episodes through the API with a corrector taking over
        sim = _robot_sim(url, tmp_path / "sim0.json", episodes=3, seed=0, hz=0)
        assert sim.wait(300) == 0, sim.stdout.read()
        first = json.loads((tmp_path / "sim0.json").read_text())
        assert first["intervened_chunks"] > 0 and first["acknowledged"] == online.inserts() > 0
        assert demo.size() >= first["intervened_chunks"]
        # the learner updates and publishes; the server swaps to the new versions
        _wait(lambda: (weights.latest_version() or 0) >= 3, "the learner never published past version 2")
        _wait(lambda: httpx.get(f"{url}/v1/policy").json()["version"] >= 3, "the server never swapped")

        # Prometheus scrapes every target, and every dashboard panel's query answers
        _wait(lambda: len(_query(prom, "up == 1")) == 2, "Prometheus does not see both targets up")
        time.sleep(3.0)  # rate() needs two scrapes after the last change
        for name in ("inference", "replay", "awac"):
            for expr in _panel_queries(name):
                assert _query(prom, expr), f"{name}: {expr} returned nothing"

        # kill -9 the learner: every acknowledged transition stays, and training resumes
        before = online.inserts()
        os.kill(status(str(d))["pids"]["learner"], signal.SIGKILL)
        time.sleep(0.5)  # the killed learner may have published up to the moment it died
        version_before = weights.latest_version()
        restart(str(d), "learner")
        _wait(lambda: (weights.latest_version() or 0) > version_before, "the restarted learner did not publish")
        # the learner logs its start after its first publish and its metrics endpoint
        learner_log = d / "logs" / "learner.log"
        _wait(lambda: "resumed from /" in learner_log.read_text(), "the restarted learner did not log its resume")
        log = learner_log.read_text()
        assert log.count("(resumed from None)") == 1 and "resumed from /" in log, log[-2000:]
        assert online.inserts() == before

        # stop Redis for a few seconds while robot-sim runs: both recover, nothing acknowledged is lost
        sim = _robot_sim(url, tmp_path / "sim1.json", episodes=6, seed=10, hz=20)  # ~12 s of control
        _wait(lambda: online.inserts() > before, "robot-sim never posted")  # it is mid-run now
        os.kill(status(str(d))["pids"]["redis"], signal.SIGTERM)  # a clean stop flushes the append-only file
        _wait(lambda: httpx.get(f"{url}/readyz").json()["status"] == "degraded", "readyz never said degraded", 30)
        time.sleep(3.0)
        restart(str(d), "redis")
        assert sim.wait(300) == 0, sim.stdout.read()
        second = json.loads((tmp_path / "sim1.json").read_text())
        assert second["post_retries"] > 0, second  # the outage really hit robot-sim's posts
        assert second["episodes"] == 6
        client = connect(state["redis_url"])
        online = ReplayBuffer(client, "robot-online", capacity=200_000)
        assert online.inserts() == before + second["acknowledged"]
        _wait(lambda: httpx.get(f"{url}/readyz").json()["status"] == "ready", "the server did not recover", 30)
    finally:
        pids = dict(status(str(d)).get("pids", {}))
        down(str(d))
    assert pids and not any(_alive(p) for p in pids.values())
    assert not (d / "stack.json").exists()


def test_stack_up_refuses_a_task_its_checkpoint_was_not_trained_on(pick_checkpoint, tmp_path):
    with pytest.raises(ValueError, match="PushCube-v1"):
        StackUpConfig(checkpoint=pick_checkpoint, task="PushCube-v1", dir=str(tmp_path / "stack"), prometheus=False)
    assert not (tmp_path / "stack").exists()
    assert StackUpConfig(checkpoint=pick_checkpoint, task="PickCube-v1", prometheus=False).task == "PickCube-v1"
