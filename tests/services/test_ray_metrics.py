"""Training metrics through Ray's pipeline: the rollout actors' and the learner's ray.util.metrics
series, exported by a local Ray's metrics agent on a fixed metrics-export port, reach the real
Prometheus through the service-discovery file the run records, scraped with deploy/prometheus.yml's
Ray job."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import yaml

from services.metrics import RAY_METRIC_RELABEL
from services.store.local_redis import free_port

ROOT = Path(__file__).resolve().parents[2]
ITERATIONS = 2

# The trainer in its own process (its own local Ray, with the metrics-export port given), held
# after its updates until stdin closes, so the test decides when the run ends.
TRAINER = f"""
import json, sys
from services.learner.ppo import PPOConfig
from services.train import TrainConfig, Trainer
cfg = TrainConfig(**json.loads(sys.argv[1]), ppo=PPOConfig(critic_warmup_updates=0, epochs=1, minibatch=8))
trainer = Trainer(cfg, log=lambda *_: None)
try:
    trainer.start()
    for _ in range({ITERATIONS}):
        trainer.iterate()
    print("iterated", flush=True)
    sys.stdin.read()
finally:
    trainer.close()
"""


def _api(url: str, path: str, **params) -> dict | list:
    import httpx

    body = httpx.get(f"{url}/api/v1/{path}", params=params, timeout=5).json()
    assert body["status"] == "success", body
    return body["data"]


def test_rollout_and_learner_series_reach_prometheus_through_rays_metrics_agent(tmp_path, sft_checkpoint):
    import httpx

    export_port = free_port()
    cfg = dict(checkpoint=sft_checkpoint, workers=2, segment_chunks=4, segments_per_update=2, total_env_steps=10**9,
               max_iterations=ITERATIONS, eval_every=100, eval_episodes=1, checkpoint_every=100, max_episode_steps=20,
               out_dir=str(tmp_path / "train"), run_id="ray-metrics", tensorboard=False,
               ray_metrics_export_port=export_port)  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("RAY_ADDRESS", None)
    env.pop("REDIS_URL", None)
    with open(tmp_path / "trainer.log", "wb") as log:
        trainer = subprocess.Popen([sys.executable, "-c", TRAINER, json.dumps(cfg)], cwd=ROOT, env=env,
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True)  # fmt: skip
    prom = None
    try:
        # blocks until the updates are done (or the trainer fails); actors' output may come first
        while (line := trainer.stdout.readline()) and line.strip() != "iterated":
            pass
        assert line.strip() == "iterated", (tmp_path / "trainer.log").read_text()[-4000:]
        run_dir = tmp_path / "train" / "ray-metrics"
        record = json.loads((run_dir / "ray_metrics.json").read_text())
        assert record["metrics_export_port"] == export_port
        sd = json.loads(Path(record["service_discovery_file"]).read_text())
        assert sd[0]["labels"] == {"job": "ray"} and any(t.endswith(f":{export_port}") for t in sd[0]["targets"])

        # deploy/prometheus.yml's Ray job, with the run's discovery file and token file
        deploy = yaml.safe_load((ROOT / "deploy/prometheus.yml").read_text())
        (job,) = (j for j in deploy["scrape_configs"] if j["job_name"] == "ray")
        assert job["metric_relabel_configs"] == RAY_METRIC_RELABEL
        job["file_sd_configs"][0]["files"] = [record["service_discovery_file"]]
        if record["auth_token_file"]:
            job["authorization"]["credentials_file"] = record["auth_token_file"]
        else:
            del job["authorization"]
        config = {"global": {"scrape_interval": "1s", "evaluation_interval": "1s"}, "scrape_configs": [job]}
        (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(config, sort_keys=False))
        binary = shutil.which("prometheus")
        assert binary, "prometheus is missing: scripts/setup.sh installs Debian's package"
        prom_port = free_port()
        url = f"http://127.0.0.1:{prom_port}"
        with open(tmp_path / "prometheus.log", "wb") as log:
            prom = subprocess.Popen([binary, f"--config.file={tmp_path / 'prometheus.yml'}",
                                     f"--storage.tsdb.path={tmp_path / 'tsdb'}",
                                     f"--web.listen-address=127.0.0.1:{prom_port}"],
                                    stdout=log, stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip

        # Ray's workers report to the agent every few seconds and Prometheus scrapes every second
        deadline = time.monotonic() + 120
        seen: dict = {}
        while time.monotonic() < deadline:
            assert prom.poll() is None, (tmp_path / "prometheus.log").read_text()
            assert trainer.poll() is None, (tmp_path / "trainer.log").read_text()[-4000:]
            try:
                # Prometheus answers 503 in plain text until its TSDB has started
                if httpx.get(f"{url}/-/ready", timeout=5).status_code != 200:
                    time.sleep(0.5)
                    continue
                updates = _api(url, "query", query='structrl_learner_updates_total{job="ray"}')["result"]
                steps = _api(url, "query", query='structrl_rollout_env_steps_total{job="ray"}')["result"]
                names = _api(url, "label/__name__/values")
            except httpx.TransportError:  # not listening yet
                time.sleep(0.5)
                continue
            seen = {
                "updates": [float(r["value"][1]) for r in updates],
                "workers": {r["metric"]["worker"]: float(r["value"][1]) for r in steps},
                "names": sorted(n for n in names if n.startswith("structrl_")),
            }
            # an update may take all its segments from one worker: at least one has reported
            if seen["updates"] == [ITERATIONS] and seen["workers"]:
                break
            time.sleep(0.5)
        else:
            targets = [(t["scrapeUrl"], t["health"], t["lastError"]) for t in _api(url, "targets")["activeTargets"]]
            ours = [n for n in names if "structrl" in n]
            raise AssertionError(f"series after 120 s: {seen}; targets {targets}; names {ours}")
        assert set(seen["workers"]) <= {"worker-0", "worker-1"} and all(v > 0 for v in seen["workers"].values())
        # the names the Grafana PPO dashboard reads, Ray's prefix and unit suffix undone
        for name in ("structrl_learner_policy_version", "structrl_rollout_queue_depth",
                     "structrl_learner_update_seconds_bucket", "structrl_rollout_segment_seconds_count"):  # fmt: skip
            assert name in seen["names"], seen["names"]
        assert not [n for n in names if n.startswith("ray_structrl_")]
    finally:
        if prom is not None:
            prom.terminate()
            prom.wait(30)
        trainer.stdin.close()
        try:
            trainer.wait(120)
        except subprocess.TimeoutExpired:
            trainer.kill()
            trainer.wait(10)


def test_a_counter_step_of_zero_is_recorded_and_not_sent_to_ray():
    """A segment that ended no episode adds 0 successes; Ray's Counter refuses 0, so such a step
    must not reach it (it crashed every rollout actor's collection loop)."""
    from prometheus_client import CollectorRegistry
    from prometheus_client import Counter as PromCounter
    from ray.util.metrics import Counter as RayCounter

    from services.metrics import _Recorded

    registry = CollectorRegistry()
    prom = PromCounter("structrl_test_zero_steps", "a test counter", ["worker"], registry=registry)
    tags = {"worker": "w0"}
    counter = _Recorded(prom.labels(**tags), RayCounter("structrl_test_zero_steps", tag_keys=("worker",)), tags)
    counter.inc(0)
    counter.inc(2)
    assert registry.get_sample_value("structrl_test_zero_steps_total", tags) == 2
