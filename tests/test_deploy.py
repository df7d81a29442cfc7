"""The deployment files: docker-compose.yml validates, and Prometheus scrapes what the stack runs."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _compose(*files: str, token: str | None = "t0ken") -> subprocess.CompletedProcess:
    binary = shutil.which("docker-compose")
    assert binary, "docker-compose is missing: scripts/setup.sh installs Debian's package"
    args = [binary, *(x for f in files for x in ("-f", str(ROOT / f))), "config"]
    env = {k: v for k, v in os.environ.items() if k != "RAY_AUTH_TOKEN"}
    if token is not None:
        env["RAY_AUTH_TOKEN"] = token
    return subprocess.run(args, capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)


def test_docker_compose_files_validate_and_name_the_stack_services():
    out = _compose("docker-compose.yml")
    assert out.returncode == 0, out.stderr
    services = yaml.safe_load(out.stdout)["services"]
    assert {"redis", "ray-head", "ray-worker", "learner", "inference", "prometheus"} <= set(services)
    assert "serve" in services["inference"]["command"]
    for name in ("ray-head", "ray-worker", "learner"):  # one Ray token for every node and the driver
        assert services[name]["environment"]["RAY_AUTH_TOKEN"] == "t0ken", name
    missing = _compose("docker-compose.yml", token=None)
    assert missing.returncode != 0 and "RAY_AUTH_TOKEN" in missing.stderr
    gpu = _compose("docker-compose.yml", "deploy/docker-compose.gpu.yml")
    assert gpu.returncode == 0, gpu.stderr
    devices = yaml.safe_load(gpu.stdout)["services"]["inference"]["deploy"]["resources"]["reservations"]["devices"]
    assert devices[0]["capabilities"] == ["gpu"]


def test_prometheus_scrapes_the_inference_server_and_the_training_run():
    cfg = yaml.safe_load((ROOT / "deploy/prometheus.yml").read_text())
    jobs = {job["job_name"]: job for job in cfg["scrape_configs"]}
    assert jobs["structrl-inference"]["static_configs"][0]["targets"] == ["inference:8000"]
    (path,) = jobs["structrl-train"]["file_sd_configs"][0]["files"]
    assert path.endswith("/prometheus_targets.json") and "*" not in path.rsplit("/", 1)[0]


def _exported(registry) -> set[str]:
    from prometheus_client import generate_latest
    from prometheus_client.parser import text_string_to_metric_families

    return {s.name for fam in text_string_to_metric_families(generate_latest(registry).decode()) for s in fam.samples}


def test_grafana_dashboards_use_the_provisioned_datasource_and_only_exported_metrics():
    import json
    import re

    from services.metrics import AWACMetrics, InferenceMetrics, LearnerMetrics, RolloutMetrics

    ds = yaml.safe_load((ROOT / "deploy/grafana/provisioning/datasources/prometheus.yml").read_text())["datasources"][0]
    provider = yaml.safe_load((ROOT / "deploy/grafana/provisioning/dashboards/structrl.yml").read_text())
    assert provider["providers"][0]["options"]["path"] == "/var/lib/grafana/dashboards"
    rollout = RolloutMetrics.create("worker-0")
    rollout.env_steps.inc()  # labelled series appear once used
    inference = InferenceMetrics.create()
    inference.requests.labels("/act", "200").inc()
    inference.latency.labels("/act").observe(0.01)
    inference.transitions_accepted.labels("online").inc()
    inference.transitions_rejected.labels("invalid").inc()
    awac = AWACMetrics.create()
    awac.replay_size.labels("online").set(1)
    awac.replay_inserts.labels("online").set(1)
    exported = set().union(*(_exported(m.registry) for m in (rollout, inference, awac, LearnerMetrics.create())))
    dashboards = sorted((ROOT / "deploy/grafana/dashboards").glob("*.json"))
    assert {p.stem for p in dashboards} == {"inference", "replay", "awac", "ppo"}
    uids = set()
    for path in dashboards:
        dash = json.loads(path.read_text())
        uids.add(dash["uid"])
        for panel in dash["panels"]:
            assert panel["datasource"]["uid"] == ds["uid"], (path.name, panel["title"])
            for target in panel["targets"]:
                for name in re.findall(r"structrl_[a-z0-9_]+", target["expr"]):
                    assert name in exported, f"{path.name} / {panel['title']}: {name} is not exported by any service"
    assert len(uids) == len(dashboards)
