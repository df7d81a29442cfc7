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


COMPOSE_SECRETS = ("RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_FILE", "STRUCTRL_API_TOKEN", "STRUCTRL_API_TOKEN_FILE")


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
    token_file, ray_token_file = project / "deploy/secrets/api_token", project / "deploy/secrets/ray_auth_token"
    assert set(COMPOSE_SECRETS) <= set(env) and token_file.read_text() == env["STRUCTRL_API_TOKEN"]
    assert ray_token_file.read_text() == env["RAY_AUTH_TOKEN"]
    assert len(env["RAY_AUTH_TOKEN"]) == 64 and env["RAY_AUTH_TOKEN"] != env["STRUCTRL_API_TOKEN"]
    assert (project / ".env").stat().st_mode & 0o077 == 0  # the owner's only

    out = _compose(project, "docker-compose.yml")
    assert out.returncode == 0, out.stderr
    cfg = yaml.safe_load(out.stdout)
    services = cfg["services"]
    for name in ("ray-head", "ray-worker", "learner"):
        assert services[name]["environment"]["RAY_AUTH_TOKEN"] == env["RAY_AUTH_TOKEN"], name
    assert services["inference"]["environment"]["STRUCTRL_API_TOKEN"] == env["STRUCTRL_API_TOKEN"]
    secrets = {Path(cfg["secrets"][x["source"]]["file"]): x["source"] for x in services["prometheus"]["secrets"]}
    assert set(secrets) == {token_file, ray_token_file}
    prom = {j["job_name"]: j for j in yaml.safe_load((ROOT / "deploy/prometheus.yml").read_text())["scrape_configs"]}
    assert prom["structrl-inference"]["authorization"]["credentials_file"] == f"/run/secrets/{secrets[token_file]}"
    assert prom["ray"]["authorization"]["credentials_file"] == f"/run/secrets/{secrets[ray_token_file]}"
    # Ray's metrics agents on a fixed port on every node; the head's /tmp/ray (its discovery file) in Prometheus
    for name in ("ray-head", "ray-worker"):
        assert "--metrics-export-port=8080" in services[name]["command"], name
    ray_tmp = [v for v in services["ray-head"]["volumes"] if v.endswith(":/tmp/ray") or v.endswith(":/tmp/ray:rw")]
    (volume,) = [v.split(":")[0] for v in ray_tmp]
    assert f"{volume}:/tmp/ray:ro" in services["prometheus"]["volumes"]
    assert prom["ray"]["file_sd_configs"][0]["files"][0].startswith("/tmp/ray/")

    before = {p: p.read_bytes() for p in (project / ".env", token_file, ray_token_file)}
    _secrets_command(project)
    assert {p: p.read_bytes() for p in before} == before  # never overwritten

    paths = [".env", "deploy/secrets/api_token", "deploy/secrets/ray_auth_token"]
    ignored = subprocess.run(["git", "check-ignore", *paths], cwd=ROOT, capture_output=True, text=True)
    assert ignored.stdout.split() == paths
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


def test_prometheus_scrapes_the_inference_server_and_reads_rays_discovery_file(tmp_path):
    """The real Prometheus binary, run on deploy/prometheus.yml with the inference target pointed at
    a real metrics endpoint on loopback (the compose network's `inference:8000`) and its token file
    at a local path, scrapes it with the token: the target is up and its series arrive with their
    values. The Ray job reads Ray's discovery file from the head's /tmp/ray with the Ray token;
    tests/services/test_ray_metrics.py runs that job against a real Ray."""
    import socket
    import time

    import httpx

    from services.metrics import RAY_METRIC_RELABEL, InferenceMetrics, serve

    cfg = yaml.safe_load((ROOT / "deploy/prometheus.yml").read_text())
    jobs = {job["job_name"]: job for job in cfg["scrape_configs"]}
    assert set(jobs) == {"structrl-inference", "ray"}
    assert jobs["structrl-inference"]["static_configs"][0]["targets"] == ["inference:8000"]
    assert jobs["ray"]["file_sd_configs"][0]["files"] == ["/tmp/ray/prom_metrics_service_discovery.json"]
    assert jobs["ray"]["authorization"]["credentials_file"] == "/run/secrets/ray_auth_token"
    assert jobs["ray"]["metric_relabel_configs"] == RAY_METRIC_RELABEL

    inference = InferenceMetrics.create()
    inference.requests.labels("/act", "200").inc(3)
    port = serve(inference.registry)

    # the deploy file with its address and token file made local and its intervals shortened
    cfg["global"] = {**cfg["global"], "scrape_interval": "1s", "evaluation_interval": "1s"}
    jobs["structrl-inference"]["static_configs"][0]["targets"] = [f"127.0.0.1:{port}"]
    (tmp_path / "api_token").write_text("t0ken")  # what compose mounts as the secret
    jobs["structrl-inference"]["authorization"]["credentials_file"] = str(tmp_path / "api_token")
    cfg["scrape_configs"] = [jobs["structrl-inference"]]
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
        up: set[str] = set()
        while time.monotonic() < deadline:
            assert proc.poll() is None, (tmp_path / "prometheus.log").read_text()
            try:
                # Prometheus answers 503 in plain text until its TSDB has started
                ready = httpx.get(f"{url}/-/ready", timeout=5).status_code == 200
                targets = _prometheus_api(url, "targets")["activeTargets"] if ready else []
            except httpx.TransportError:  # not listening yet
                targets = []
            up = {t["labels"]["instance"] for t in targets if t["health"] == "up"}
            if up == {f"127.0.0.1:{port}"}:
                break
            time.sleep(0.5)
        else:
            raise AssertionError(f"targets up after 60 s: {up}\n{(tmp_path / 'prometheus.log').read_text()}")
        result = _prometheus_api(url, "query", query='structrl_inference_requests_total{endpoint="/act",status="200"}')
        assert [float(r["value"][1]) for r in result["result"]] == [3]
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
    for metric in vars(awac).values():  # every labelled series as the service records it: per buffer / reason
        if getattr(metric, "_labelnames", ()):
            metric.labels(*("online",) * len(metric._labelnames)).set(1)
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


def test_the_ray_relabel_restores_our_names_from_both_exporter_spellings():
    """Ray's OpenTelemetry exporter writes `ray_structrl_x` (with the dimensionless unit, `_1`, in
    older exporters); Prometheus anchors the regex at both ends, as re.fullmatch does."""
    import re

    from services.metrics import RAY_METRIC_RELABEL

    (rule,) = RAY_METRIC_RELABEL
    expected = {
        "ray_structrl_learner_updates_total": "structrl_learner_updates_total",
        "ray_structrl_learner_updates_1_total": "structrl_learner_updates_total",
        "ray_structrl_learner_loss": "structrl_learner_loss",
        "ray_structrl_learner_loss_1": "structrl_learner_loss",
        "ray_structrl_rollout_segment_seconds_bucket": "structrl_rollout_segment_seconds_bucket",
        "ray_structrl_rollout_segment_seconds_1_count": "structrl_rollout_segment_seconds_count",
    }
    replacement = rule["replacement"].replace("${1}", r"\1").replace("${2}", r"\2")
    for name, want in expected.items():
        match = re.fullmatch(rule["regex"], name)
        assert match and match.expand(replacement) == want, name
    assert re.fullmatch(rule["regex"], "ray_node_cpu_count") is None
