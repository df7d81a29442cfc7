"""The deployment files: docker-compose.yml validates, and Prometheus scrapes what the stack runs."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _compose(project: Path, *files: str) -> subprocess.CompletedProcess:
    """`docker-compose config` on a copy of the deploy files in `project`, with no token from this
    process's environment: only what `project/.env` holds."""
    binary = shutil.which("docker-compose")
    assert binary, "docker-compose is missing: scripts/setup.sh installs Debian's package"
    args = [binary, *(x for f in files for x in ("-f", str(project / f))), "config"]
    env = {k: v for k, v in os.environ.items() if k not in COMPOSE_SECRETS}
    return subprocess.run(args, capture_output=True, text=True, timeout=120, cwd=project, env=env)


COMPOSE_SECRETS = ("RAY_AUTH_TOKEN", "STRUCTRL_API_TOKEN", "STRUCTRL_API_TOKEN_FILE")


def _fresh_clone(tmp_path: Path) -> Path:
    """The files `docker compose up` reads, as a fresh clone has them (no .env, no token file)."""
    project = tmp_path / "clone"
    (project / "deploy").mkdir(parents=True)
    shutil.copy(ROOT / "docker-compose.yml", project)
    for name in ("docker-compose.gpu.yml", "prometheus.yml"):
        shutil.copy(ROOT / "deploy" / name, project / "deploy")
    return project


def _secrets_command(project: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(ROOT / "scripts/compose_secrets.sh"), str(project)], capture_output=True,
                          text=True, timeout=60, check=True)  # fmt: skip


def _dotenv(path: Path) -> dict[str, str]:
    return dict(line.split("=", 1) for line in path.read_text().splitlines() if line and not line.startswith("#"))


def test_compose_config_fails_before_the_secrets_command_and_passes_after(tmp_path):
    """From a fresh clone, compose stops with a message naming the secrets command; after it, the
    config validates with fresh tokens: one Ray token on every node and the driver, the API token in
    the server and, through the secret file, in Prometheus's scrape of /metrics. A second run keeps
    them; the files are ignored by git and left out of the image's build context."""
    project = _fresh_clone(tmp_path)
    missing = _compose(project, "docker-compose.yml")
    assert missing.returncode != 0 and "RAY_AUTH_TOKEN" in missing.stderr
    assert "bash scripts/compose_secrets.sh" in missing.stderr

    _secrets_command(project)
    env = _dotenv(project / ".env")
    token_file = project / "deploy/secrets/api_token"
    assert set(COMPOSE_SECRETS) <= set(env) and token_file.read_text() == env["STRUCTRL_API_TOKEN"]
    assert len(env["RAY_AUTH_TOKEN"]) == 64 and env["RAY_AUTH_TOKEN"] != env["STRUCTRL_API_TOKEN"]
    assert (project / ".env").stat().st_mode & 0o077 == 0  # the owner's only

    out = _compose(project, "docker-compose.yml")
    assert out.returncode == 0, out.stderr
    cfg = yaml.safe_load(out.stdout)
    services = cfg["services"]
    for name in ("ray-head", "ray-worker", "learner"):
        assert services[name]["environment"]["RAY_AUTH_TOKEN"] == env["RAY_AUTH_TOKEN"], name
    assert services["inference"]["environment"]["STRUCTRL_API_TOKEN"] == env["STRUCTRL_API_TOKEN"]
    (secret,) = services["prometheus"]["secrets"]
    assert Path(cfg["secrets"][secret["source"]]["file"]) == token_file
    prom = yaml.safe_load((ROOT / "deploy/prometheus.yml").read_text())
    (inference,) = (j for j in prom["scrape_configs"] if j["job_name"] == "structrl-inference")
    assert inference["authorization"]["credentials_file"] == f"/run/secrets/{secret['source']}"

    before = {p: p.read_bytes() for p in (project / ".env", token_file)}
    _secrets_command(project)
    assert {p: p.read_bytes() for p in before} == before  # never overwritten

    ignored = subprocess.run(["git", "check-ignore", ".env", "deploy/secrets/api_token"], cwd=ROOT,
                             capture_output=True, text=True)  # fmt: skip
    assert ignored.stdout.split() == [".env", "deploy/secrets/api_token"]
    dockerignore = (ROOT / ".dockerignore").read_text().splitlines()
    assert ".env" in dockerignore and "deploy/secrets/" in dockerignore


def test_docker_compose_files_validate_and_name_the_stack_services(tmp_path):
    project = _fresh_clone(tmp_path)
    _secrets_command(project)
    out = _compose(project, "docker-compose.yml")
    assert out.returncode == 0, out.stderr
    services = yaml.safe_load(out.stdout)["services"]
    assert {"redis", "ray-head", "ray-worker", "learner", "inference", "prometheus"} <= set(services)
    assert "serve" in services["inference"]["command"]
    gpu = _compose(project, "docker-compose.yml", "deploy/docker-compose.gpu.yml")
    assert gpu.returncode == 0, gpu.stderr
    devices = yaml.safe_load(gpu.stdout)["services"]["inference"]["deploy"]["resources"]["reservations"]["devices"]
    assert devices[0]["capabilities"] == ["gpu"]


def _prometheus_api(url: str, path: str, **params) -> dict:
    import httpx

    body = httpx.get(f"{url}/api/v1/{path}", params=params, timeout=5).json()
    assert body["status"] == "success", body
    return body["data"]


def test_prometheus_scrapes_the_inference_server_and_the_training_run(tmp_path):
    """The real Prometheus binary, run on deploy/prometheus.yml with its two targets pointed at real
    metrics endpoints on loopback (the compose network's `inference:8000`, the run directory's
    prometheus_targets.json in the layout `structrl train` writes), scrapes both: the targets are
    up and the series they export arrive with their values."""
    import json
    import socket
    import time

    import httpx

    from services.metrics import InferenceMetrics, LearnerMetrics, RolloutMetrics, serve

    cfg = yaml.safe_load((ROOT / "deploy/prometheus.yml").read_text())
    jobs = {job["job_name"]: job for job in cfg["scrape_configs"]}
    assert jobs["structrl-inference"]["static_configs"][0]["targets"] == ["inference:8000"]
    (path,) = jobs["structrl-train"]["file_sd_configs"][0]["files"]
    assert path.endswith("/prometheus_targets.json") and "*" not in path.rsplit("/", 1)[0]

    inference, learner, worker = InferenceMetrics.create(), LearnerMetrics.create(), RolloutMetrics.create("worker-0")
    inference.requests.labels("/act", "200").inc(3)
    learner.updates.inc(2)
    worker.env_steps.inc(160)
    ports = {name: serve(m.registry) for name, m in (("inference", inference), ("learner", learner),
                                                        ("worker-0", worker))}  # fmt: skip
    run_dir = tmp_path / "runs" / "structrl-PushCube-v1-s0"
    run_dir.mkdir(parents=True)
    sd = [{"targets": [f"127.0.0.1:{ports[name]}"], "labels": {"job": "structrl", "component": name,
                                                                "run": run_dir.name}}
          for name in ("learner", "worker-0")]  # fmt: skip
    (run_dir / "prometheus_targets.json").write_text(json.dumps(sd))

    # the deploy file with its addresses made local and its intervals shortened
    cfg["global"] = {**cfg["global"], "scrape_interval": "1s", "evaluation_interval": "1s"}
    jobs["structrl-inference"]["static_configs"][0]["targets"] = [f"127.0.0.1:{ports['inference']}"]
    (tmp_path / "api_token").write_text("t0ken")  # what compose mounts as the secret
    jobs["structrl-inference"]["authorization"]["credentials_file"] = str(tmp_path / "api_token")
    jobs["structrl-train"]["file_sd_configs"][0]["files"] = [str(run_dir / "prometheus_targets.json")]
    (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        prom_port = sock.getsockname()[1]
    binary = shutil.which("prometheus")
    assert binary, "prometheus is missing: scripts/setup.sh installs Debian's package"
    args = [binary, f"--config.file={tmp_path / 'prometheus.yml'}", f"--storage.tsdb.path={tmp_path / 'tsdb'}",
            f"--web.listen-address=127.0.0.1:{prom_port}"]  # fmt: skip
    url = f"http://127.0.0.1:{prom_port}"
    with open(tmp_path / "prometheus.log", "wb") as log:
        proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        up: dict[str, set[str]] = {}
        while time.monotonic() < deadline:
            assert proc.poll() is None, (tmp_path / "prometheus.log").read_text()
            try:
                targets = _prometheus_api(url, "targets")["activeTargets"]
            except httpx.TransportError:  # not listening yet
                targets = []
            up = {}
            for t in targets:
                if t["health"] == "up":
                    up.setdefault(t["scrapePool"], set()).add(t["labels"].get("component", t["labels"]["instance"]))
            if up == {"structrl-inference": {f"127.0.0.1:{ports['inference']}"},
                      "structrl-train": {"learner", "worker-0"}}:  # fmt: skip
                break
            time.sleep(0.5)
        else:
            raise AssertionError(f"targets up after 60 s: {up}\n{(tmp_path / 'prometheus.log').read_text()}")

        def series(query: str) -> dict[str, float]:
            result = _prometheus_api(url, "query", query=query)["result"]
            return {r["metric"].get("component", r["metric"]["job"]): float(r["value"][1]) for r in result}

        assert series('structrl_inference_requests_total{endpoint="/act",status="200"}') == {"structrl-inference": 3}
        assert series('structrl_learner_updates_total{job="structrl",run="structrl-PushCube-v1-s0"}') == {"learner": 2}
        assert series('structrl_rollout_env_steps_total{worker="worker-0"}') == {"worker-0": 160}
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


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
