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
