"""Training on real parts: local Ray (2 CPUs), a real redis-server, real ManiSkill episodes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import pytest
import torch

from services.learner.ppo import PPOLearnerConfig, PPOLearnerService
from services.provenance import source_revision
from services.rollout.worker import restart_seed
from services.store import RolloutQueue, WeightStore, connect, local_redis_server
from services.store.local_redis import free_port
from services.train import TrainConfig, Trainer, train
from structrl.agent import Agent, ExplorationSpec
from structrl.backoff import Backoff
from structrl.envs import ChunkedEnv, EnvSpec
from structrl.learners.ppo import PPOConfig
from structrl.rollout import SegmentCollector


@pytest.fixture(scope="module")
def ray_local():
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="ERROR")
    yield
    ray.shutdown()


def _cfg(ckpt, out, redis_url, **kw):
    base = dict(checkpoint=ckpt, workers=2, segment_chunks=4, segments_per_update=2, total_env_steps=10**9,
                max_iterations=3, eval_every=2, eval_episodes=2, checkpoint_every=2, max_episode_steps=20,
                out_dir=str(out), redis_url=redis_url, tensorboard=True,
                ppo=PPOConfig(critic_warmup_updates=1, epochs=2, minibatch=8))  # fmt: skip
    base.update(kw)
    return TrainConfig(**base)


def test_a_few_iterations_update_weights_and_resume(tmp_path, sft_checkpoint, redis_url, ray_local):
    # keep_versions=1: every publish deletes the version before, so the evaluations of versions 0
    # and 2 (queued while the learner publishes on) only succeed because the trainer pins them
    cfg = _cfg(sft_checkpoint, tmp_path, redis_url, run_id="few", keep_versions=1)
    summary = train(cfg, log=lambda *_: None)
    run_dir = tmp_path / "few"
    assert summary["iterations"] == 3 and summary["version"] == 3
    history = [json.loads(x) for x in (run_dir / "history.jsonl").read_text().splitlines()]
    assert [h["version"] for h in history] == [1, 2, 3]
    assert sum(h["batch_env_steps"] for h in history) == summary["env_steps"] > 0
    assert (run_dir / "checkpoints" / "step_00000002").is_dir() and (run_dir / "checkpoints" / "latest").exists()
    assert list((run_dir / "tensorboard").iterdir())
    evals = [json.loads(x) for x in (run_dir / "evals.jsonl").read_text().splitlines()]
    assert [e["version"] for e in evals] == [0, 2, 3] and all(e["episodes"] == 2 for e in evals)
    targets = json.loads((run_dir / "prometheus_targets.json").read_text())
    assert {t["labels"]["component"] for t in targets} == {"learner", "worker-0", "worker-1"}

    store = WeightStore(connect(redis_url), "few")
    # 0 and 1 pruned; 2 may remain (pinned by its queued evaluation when 3 was published, so the
    # next publish deletes it); every pin released
    assert store.versions()[-1] == 3 and set(store.versions()) <= {2, 3} and store.pinned() == set()
    v0 = Agent.from_checkpoint(sft_checkpoint).tensors()  # version 0: the SFT weights
    _, v3, _ = store.load(3)
    moved = [k for k in v0 if k.startswith("model.") and not torch.equal(v0[k], v3[k])]
    assert moved, "PPO updates changed no decoder weight"

    from services.plot import plot_runs

    curves = plot_runs([run_dir], tmp_path / "curve.png")
    assert curves["few"]["seeds"] == 1 and (tmp_path / "curve.png").stat().st_size > 5000

    # resume: the learner continues from its checkpoint and the version in Redis
    resumed = train(_cfg(sft_checkpoint, tmp_path, redis_url, run_id="few", max_iterations=6), log=lambda *_: None)
    history = [json.loads(x) for x in (run_dir / "history.jsonl").read_text().splitlines()]
    assert [h["iteration"] for h in history] == [1, 2, 3, 4, 5, 6]
    # the resumed learner republishes its checkpoint as version 4 (evaluated at the start), then
    # iterations 4-6 publish 5-7; the last iteration's evaluation (7) is not queued twice
    evals = [json.loads(x) for x in (run_dir / "evals.jsonl").read_text().splitlines()]
    assert [e["version"] for e in evals] == [0, 2, 3, 4, 5, 7]
    assert resumed["version"] > summary["version"]
    assert resumed["env_steps"] == sum(h["batch_env_steps"] for h in history)
    # config.json names the source of both starts
    source = json.loads((run_dir / "config.json").read_text())["source"]
    assert len(source) == 2 and source[0]["commit"] == source[1]["commit"] == source_revision()["commit"]


# what an update's record holds that is not a function of the data: timings and the queue
# (workers of the next version may have pushed before the learner reads its depth)
_RACY = {"update_seconds", "queue_depth"}


def test_lockstep_collection_repeats_a_run_from_its_seed(tmp_path, sft_checkpoint, redis_url, ray_local):
    # lock step: every update takes one segment from each worker, all collected with the current
    # version, in worker order; two runs of one seed then make the same updates, weights and
    # evaluations, and a run of another seed does not
    def run(run_id: str, seed: int):
        cfg = _cfg(sft_checkpoint, tmp_path, redis_url, run_id=run_id, seed=seed, collection="lockstep",
                   max_iterations=3, eval_every=1, checkpoint_every=10, tensorboard=False)  # fmt: skip
        train(cfg, log=lambda *_: None)
        history = [json.loads(x) for x in (tmp_path / run_id / "history.jsonl").read_text().splitlines()]
        evals = [json.loads(x) for x in (tmp_path / run_id / "evals.jsonl").read_text().splitlines()]
        _, tensors, _ = WeightStore(connect(redis_url), run_id).load(3)
        return [{k: v for k, v in h.items() if k not in _RACY} for h in history], evals, tensors

    (h_a, e_a, w_a), (h_b, e_b, w_b), (h_c, _, w_c) = run("lock-a", 0), run("lock-b", 0), run("lock-c", 1)
    assert [h["version"] for h in h_a] == [1, 2, 3]
    assert all(h["staleness"] == 0 and h["stale_dropped"] == 0 for h in h_a + h_b)
    assert h_a == h_b  # losses, KL, returns, env steps and successes, to the last bit
    assert [e["version"] for e in e_a] == [0, 1, 2, 3] and e_a == e_b
    assert w_a.keys() == w_b.keys() and all(torch.equal(w_a[k], w_b[k]) for k in w_a)
    assert [h["episode_return"] for h in h_c] != [h["episode_return"] for h in h_a]
    assert any(not torch.equal(w_a[k], w_c[k]) for k in w_a if k.startswith("model."))


@pytest.mark.parametrize(("kw", "message"), [
    ({"collection": "sync"}, "collection must be one of ['async', 'lockstep'], got 'sync'"),
    ({"collection": "lockstep", "segments_per_update": 3},
     "needs segments_per_update (3) to be a multiple of workers (2)"),
])  # fmt: skip
def test_a_bad_collection_is_refused_by_name(tmp_path, sft_checkpoint, kw, message):
    with pytest.raises(ValueError) as e:
        _cfg(sft_checkpoint, tmp_path, None, **kw)
    assert message in str(e.value)


def test_a_dead_rollout_actor_is_restarted_and_training_goes_on(tmp_path, sft_checkpoint, redis_url, ray_local):
    trainer = Trainer(_cfg(sft_checkpoint, tmp_path, redis_url, run_id="faults"), log=lambda *_: None)
    try:
        trainer.start()
        import ray

        # an update may consume only the other worker's segments: iterate until worker-0 has pushed
        for _ in range(10):
            first = trainer.iterate()
            scraped = _scrape_all(tmp_path / "faults" / "prometheus_targets.json")
            if scraped["worker-0"]["structrl_rollout_env_steps_total"] > 0:
                break
        assert scraped["learner"]["structrl_learner_policy_version"] == first["version"]
        assert scraped["worker-0"]["structrl_rollout_env_steps_total"] > 0
        trainer.kill_worker(0)
        iterations = 0
        while trainer.run.restarts == 0 and iterations < 30:  # the other worker keeps training going
            trainer.iterate()
            iterations += 1
        assert trainer.run.restarts == 1
        restarted_at = trainer.iterate()["version"]
        for _ in range(3):
            last = trainer.iterate()
        assert last["version"] == first["version"] + iterations + 4
        # the restarted actor was constructed again (a new seed stream) and acts with new weights
        assert connect(redis_url).get("structrl:run:faults:worker:0:starts") == b"2"
        assert ray.get(trainer.run.workers[0].ping.remote())["version"] >= restarted_at
    finally:
        trainer.close()


def test_a_restarted_worker_takes_a_seed_stream_no_other_worker_starts_with():
    # train numbers workers' first streams run_seed * 1000 + index; a restart must not take
    # another run's (seed + 1000 * restarts was seed 1's worker 0 for seed 0's restarted worker 0)
    firsts = {s * 1000 + i for s in range(200) for i in range(8)}
    restarted = [restart_seed(s * 1000 + i, r) for s in range(5) for i in range(2) for r in range(1, 4)]
    assert restart_seed(1002, 0) == 1002
    assert len(set(restarted)) == len(restarted) and not firsts & set(restarted)
    assert all(0 <= x < 2**63 for x in restarted)


def test_a_redis_outage_pauses_the_run_and_it_goes_on_when_redis_is_back(tmp_path, sft_checkpoint, ray_local):
    port, data = free_port(), tmp_path / "redis"
    server = local_redis_server(port=port, data_dir=data, persistent=True)
    url = server.__enter__()
    trainer = Trainer(_cfg(sft_checkpoint, tmp_path, url, run_id="outage"), log=lambda *_: None)
    try:
        trainer.start()
        before = trainer.iterate()
        server.__exit__(None, None, None)  # Redis shuts down (flushing its append-only file)
        result: dict = {}
        update = threading.Thread(target=lambda: result.update(trainer.iterate()), daemon=True)
        update.start()
        update.join(timeout=5.0)
        assert update.is_alive() and not result  # paused: no update without Redis, and no error
        server = local_redis_server(port=port, data_dir=data, persistent=True)
        server.__enter__()
        update.join(timeout=120.0)
        assert result["version"] == before["version"] + 1
        after = trainer.iterate()
        assert after["version"] == before["version"] + 2 and trainer.run.restarts == 0  # no actor died
        assert WeightStore(connect(url), "outage").latest_version() == after["version"]
        scraped = _scrape_all(tmp_path / "outage" / "prometheus_targets.json")
        assert scraped["learner"]["structrl_learner_redis_retries_total"] > 0
        assert sum(scraped[w]["structrl_rollout_redis_retries_total"] for w in ("worker-0", "worker-1")) > 0
    finally:
        trainer.close()
        server.__exit__(None, None, None)


@pytest.mark.parametrize("via_env", [False, True])
def test_an_unreachable_redis_at_start_is_an_error_naming_it(tmp_path, sft_checkpoint, via_env):
    url = f"redis://127.0.0.1:{free_port()}/0"
    args = [sys.executable, "-m", "services.cli", "train", "--checkpoint", sft_checkpoint, "--out-dir", str(tmp_path)]
    env = {**os.environ, "REDIS_URL": url} if via_env else {k: v for k, v in os.environ.items() if k != "REDIS_URL"}
    cmd = args if via_env else [*args, "--redis-url", url]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr
    source = "REDIS_URL" if via_env else "--redis-url"
    assert f"structrl train: error: cannot reach Redis at {url} ({source})" in r.stderr
    assert "Traceback" not in r.stderr


def _scrape_all(targets_file) -> dict[str, dict[str, float]]:
    """GET every target's /metrics and parse it with Prometheus' own text parser."""
    import urllib.request

    from prometheus_client.parser import text_string_to_metric_families

    out = {}
    for t in json.loads(targets_file.read_text()):
        body = urllib.request.urlopen(f"http://{t['targets'][0]}/metrics", timeout=10).read().decode()
        out[t["labels"]["component"]] = {s.name: s.value for fam in text_string_to_metric_families(body)
                                         for s in fam.samples}  # fmt: skip
    return out


def test_stale_segments_are_dropped_and_counted(tmp_path, sft_checkpoint, redis_url):
    client = connect(redis_url)
    learner = PPOLearnerService(
        PPOLearnerConfig(checkpoint=sft_checkpoint, run_dir=str(tmp_path / "stale"), segments_per_update=2,
                      max_staleness=1, ppo=PPOConfig(critic_warmup_updates=0, epochs=1, minibatch=8),
                      metrics_port=None),
        redis_url=redis_url, run_id="stale",
    )  # fmt: skip
    agent = Agent.from_checkpoint(sft_checkpoint, ExplorationSpec())
    collector = SegmentCollector(agent, ChunkedEnv(EnvSpec(task="PushCube-v1", max_episode_steps=20)), worker_seed=0)
    queue = RolloutQueue(client, "stale", max_staleness=1)

    def push(version):
        queue.push(collector.collect(4).to_arrays(), version=version, worker_id="w")

    for _ in range(2):
        push(0)
    assert learner.step()["version"] == 1
    for _ in range(2):
        push(1)
    assert learner.step()["version"] == 2
    # version 0 is now beyond the bound (2 - 1 = 1): these two are dropped, the fresh ones used
    push(0)
    push(0)
    push(2)
    push(2)
    stats = learner.step()
    assert stats["stale_dropped"] == 2 and stats["staleness"] == 0.0 and stats["version"] == 3


def test_the_learner_waits_out_an_outage_longer_than_its_rollout_timeout(tmp_path, sft_checkpoint):
    """No rollouts for `timeout` seconds ends a run; seconds without Redis do not count."""
    port, data = free_port(), tmp_path / "redis"
    agent = Agent.from_checkpoint(sft_checkpoint, ExplorationSpec())
    collector = SegmentCollector(agent, ChunkedEnv(EnvSpec(task="PushCube-v1", max_episode_steps=20)), worker_seed=0)
    segments = [collector.collect(4).to_arrays() for _ in range(2)]
    with local_redis_server(port=port, data_dir=data, persistent=True) as url:
        learner = PPOLearnerService(
            PPOLearnerConfig(checkpoint=sft_checkpoint, run_dir=str(tmp_path / "run"), segments_per_update=2,
                          ppo=PPOConfig(critic_warmup_updates=0, epochs=1, minibatch=8), metrics_port=None),
            redis_url=url, run_id="wait",
        )  # fmt: skip
    done, back = threading.Event(), threading.Event()

    learner.redis.backoff = Backoff(first_s=0.05, max_s=0.2)  # back within 0.2 s of Redis

    def outage_then_rollouts():  # Redis is down for 3 s, the segments arrive 1.5 s after it is back
        time.sleep(3.0)
        with local_redis_server(port=port, data_dir=data, persistent=True) as again:
            queue = RolloutQueue(connect(again), "wait", max_staleness=1)
            time.sleep(1.5)
            for seg in segments:
                queue.push(seg, version=0, worker_id="w")
            back.set()
            done.wait(60.0)

    server = threading.Thread(target=outage_then_rollouts, daemon=True)
    server.start()
    try:
        # 4.5 s without rollouts, 1.5 s of them with Redis up: within a 2 s timeout
        stats = learner.step(timeout=2.0)
        assert back.is_set() and stats["version"] == 1 and learner.redis.waited_s >= 2.5
    finally:
        done.set()
        server.join(timeout=30.0)


def test_a_starting_learner_drops_the_segments_left_from_before_it(tmp_path, sft_checkpoint, redis_url):
    """A reused run id or a restarted learner finds segments of a gone learner in the queue,
    here of another length: they are dropped, not stacked with this learner's. It publishes its
    own weights over the gone learner's."""
    queue = RolloutQueue(connect(redis_url), "left", max_staleness=1)
    agent = Agent.from_checkpoint(sft_checkpoint, ExplorationSpec())
    collector = SegmentCollector(agent, ChunkedEnv(EnvSpec(task="PushCube-v1", max_episode_steps=20)), worker_seed=0)

    def push(chunks, version):
        queue.push(collector.collect(chunks).to_arrays(), version=version, worker_id="w")

    push(3, 5)
    other = Agent.from_checkpoint(sft_checkpoint, ExplorationSpec())
    torch.nn.init.normal_(next(other.model.parameters()))
    WeightStore(connect(redis_url), "left").publish(other.tensors(), config=other.config_dict(), version=5)
    learner = PPOLearnerService(
        PPOLearnerConfig(checkpoint=sft_checkpoint, run_dir=str(tmp_path / "left"), segments_per_update=2,
                      ppo=PPOConfig(critic_warmup_updates=0, epochs=1, minibatch=8), metrics_port=None),
        redis_url=redis_url, run_id="left",
    )  # fmt: skip
    assert queue.depth() == 0
    # and the store's newest version (another learner's weights, no checkpoint of them here) is
    # followed by this learner's own, so the workers act with them
    _, published, _ = WeightStore(connect(redis_url), "left").load()
    assert learner.version == 6 and all(torch.equal(published[k], v) for k, v in learner.agent.tensors().items())
    push(4, 6)
    push(4, 6)
    stats = learner.step(timeout=30.0)
    assert stats["version"] == 7 and stats["transitions"] == 8
