"""`structrl stack up | down | status`: the services of docker-compose.yml as native processes.

For machines without Docker (this one, a robot's workstation, CI): a persistent redis-server,
the AWAC learner, the inference server following the learner's weights, and Prometheus
scraping both (Debian's `prometheus` binary). Every process runs in its own session with its
log under `<dir>/logs/`; ports are picked free on 127.0.0.1 and written with the pids to
`<dir>/stack.json`, which `down` reads to stop exactly these processes (SIGTERM, then SIGKILL
after a grace period) and checks that none is left.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro
import yaml

from services.store.keys import check_name
from services.store.local_redis import free_port
from structrl.checkpoint import is_checkpoint

ORDER = ("redis", "learner", "inference", "prometheus")  # started in this order, stopped in reverse


@dataclass(frozen=True)
class StackCmd:
    """Start (up), stop (down) or show (status) the native stack: redis, AWAC learner, inference, Prometheus."""

    action: tyro.conf.Positional[str]  # up | down | status | restart
    service: str | None = None  # restart: which one (redis, learner, inference, prometheus)
    checkpoint: str | None = None  # up: the SFT checkpoint the learner adapts
    run: str = "robot"
    dir: str = "runs/stack"
    method: str = "structrl"
    sigma: float = 0.1
    utd: float = 1.0
    critic_warmup: int = 200
    batch_size: int = 256
    publish_every: int = 25
    checkpoint_every: int = 500
    actor_lr: float | None = None  # None: the learner's default (`structrl awac --help`)
    critic_lr: float | None = None
    inference_port: int = 0  # 0: a free port
    prometheus: bool = True
    scrape_interval_s: float = 2.0
    timeout_s: float = 120.0  # up: wait this long for every service to answer

    def __post_init__(self) -> None:
        if self.action not in ("up", "down", "status", "restart"):
            raise ValueError(f"action must be up, down, status or restart, got {self.action!r}")
        if self.action == "restart" and self.service not in ORDER:
            raise ValueError(f"restart needs --service, one of {', '.join(ORDER)}")
        check_name("--run", self.run)
        if self.action == "up":
            if self.checkpoint is None or not is_checkpoint(self.checkpoint):
                raise ValueError(f"stack up needs --checkpoint pointing at a checkpoint, got {self.checkpoint}")
            if self.prometheus and shutil.which("prometheus") is None:
                raise ValueError("prometheus is not installed (scripts/setup.sh installs it), or pass --no-prometheus")


def _state_path(root: Path) -> Path:
    return root / "stack.json"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie (exited, not yet reaped by its parent) counts as gone
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _start_time(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (/proc), to tell a recorded pid from a reused one."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def _ours(state: dict, name: str) -> bool:
    """Whether the recorded pid of `name` is still the process the stack started."""
    pid = state.get("pids", {}).get(name)
    return pid is not None and _alive(pid) and _start_time(pid) == state.get("started", {}).get(name)


def _spawn(name: str, args: list[str], root: Path, state: dict) -> int:
    """Start one service in its own session; record its pid, command line and start time in `state`."""
    log = open(root / "logs" / f"{name}.log", "ab")  # noqa: SIM115 - handed to the child
    proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True, env=os.environ.copy())  # fmt: skip
    log.close()
    state.setdefault("pids", {})[name] = proc.pid
    state.setdefault("commands", {})[name] = args
    state.setdefault("started", {})[name] = _start_time(proc.pid)
    return proc.pid


def _wait(predicate, what: str, timeout: float, pids: dict[str, int]) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        dead = [n for n, p in pids.items() if not _alive(p)]
        if dead:
            raise RuntimeError(f"{', '.join(dead)} exited during start-up (see its log under logs/)")
        if time.monotonic() > deadline:
            raise RuntimeError(f"{what} did not come up within {timeout:.0f} s")
        time.sleep(0.2)


def _answers(url: str):
    """A predicate: whether `url` answers 200 now."""
    import httpx

    def check() -> bool:
        try:
            return httpx.get(url, timeout=1.0).status_code == 200
        except httpx.HTTPError:
            return False

    return check


def _prometheus_config(root: Path, run: str, inference: str, learner_targets: Path, interval_s: float) -> Path:
    interval = f"{max(1, round(interval_s * 1000))}ms"  # Prometheus durations take integers only
    token = os.environ.get("STRUCTRL_API_TOKEN")
    job = {"job_name": "structrl-inference", "static_configs": [{"targets": [inference], "labels": {"run": run}}]}
    if token:
        (root / "api_token").write_text(token)
        os.chmod(root / "api_token", 0o600)
        job["authorization"] = {"type": "Bearer", "credentials_file": str((root / "api_token").resolve())}
    cfg = {
        "global": {"scrape_interval": interval, "evaluation_interval": interval},
        "scrape_configs": [job, {"job_name": "structrl-awac",
                                 "file_sd_configs": [{"files": [str(learner_targets.resolve())],
                                                      "refresh_interval": interval}]}],
    }  # fmt: skip
    path = root / "prometheus.yml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def up(cmd: StackCmd) -> dict:

    from services.store import connect

    root = Path(cmd.dir)
    existing = status(cmd.dir)
    if existing.get("running"):
        raise ValueError(f"a stack is already running from {root} ({existing['running']}); `structrl stack down` first")
    (root / "logs").mkdir(parents=True, exist_ok=True)
    exe = [sys.executable, "-m", "services.cli"]
    redis_port, inf_port = free_port(), cmd.inference_port or free_port()
    redis_url = f"redis://127.0.0.1:{redis_port}/0"
    pids: dict[str, int] = {}
    state = {"dir": str(root.resolve()), "run": cmd.run, "redis_url": redis_url, "pids": pids, "commands": {},
             "started": {}, "inference_url": f"http://127.0.0.1:{inf_port}"}  # fmt: skip

    def save() -> None:
        _state_path(root).write_text(json.dumps(state, indent=2))

    try:
        (root / "redis").mkdir(exist_ok=True)
        redis_args = ["redis-server", "--bind", "127.0.0.1", "--port", str(redis_port), "--dir",
                      str((root / "redis").resolve()), "--appendonly", "yes", "--appendfsync", "everysec",
                      "--protected-mode", "yes"]  # fmt: skip
        _spawn("redis", redis_args, root, state)
        save()
        client = connect(redis_url)

        def redis_up() -> bool:
            try:
                return bool(client.ping())
            except Exception:
                return False

        _wait(redis_up, "redis-server", cmd.timeout_s, pids)
        learner_dir = root / "awac"
        learner_args = [
            *exe, "awac", "--checkpoint", cmd.checkpoint, "--run", cmd.run, "--out-dir", str(learner_dir),
            "--redis-url", redis_url, "--method", cmd.method, "--sigma", str(cmd.sigma), "--utd", str(cmd.utd),
            "--critic-warmup", str(cmd.critic_warmup), "--batch-size", str(cmd.batch_size),
            "--publish-every", str(cmd.publish_every), "--checkpoint-every", str(cmd.checkpoint_every),
        ]  # fmt: skip
        for flag, value in (("--actor-lr", cmd.actor_lr), ("--critic-lr", cmd.critic_lr)):
            if value is not None:
                learner_args += [flag, str(value)]
        _spawn("learner", learner_args, root, state)
        save()
        inference_args = [*exe, "serve", "--run", cmd.run, "--port", str(inf_port), "--redis-url", redis_url,
                          "--poll-s", "0.5"]  # fmt: skip
        _spawn("inference", inference_args, root, state)
        save()

        _wait(_answers(f"{state['inference_url']}/readyz"), "the inference server", cmd.timeout_s, pids)
        targets = learner_dir / cmd.run / "prometheus_targets.json"
        _wait(targets.exists, "the learner's metrics endpoint", cmd.timeout_s, pids)
        if cmd.prometheus:
            prom_port = free_port()
            cfg = _prometheus_config(root, cmd.run, f"127.0.0.1:{inf_port}", targets, cmd.scrape_interval_s)
            args = ["prometheus", f"--config.file={cfg.resolve()}",
                    f"--storage.tsdb.path={(root / 'prometheus').resolve()}",
                    f"--web.listen-address=127.0.0.1:{prom_port}"]  # fmt: skip
            _spawn("prometheus", args, root, state)
            state["prometheus_url"] = f"http://127.0.0.1:{prom_port}"
            save()
            _wait(_answers(f"{state['prometheus_url']}/-/ready"), "Prometheus", cmd.timeout_s, pids)
    except BaseException:
        down(cmd.dir)
        raise
    print(json.dumps(state, indent=2))
    return state


def status(directory: str) -> dict:
    path = _state_path(Path(directory))
    if not path.exists():
        return {"running": {}}
    state = json.loads(path.read_text())
    state["running"] = {n: p for n, p in state.get("pids", {}).items() if _ours(state, n)}
    return state


def down(directory: str, *, grace_s: float = 15.0) -> dict:
    """Stop every process of the stack in `directory`; returns what was stopped."""
    state = status(directory)
    pids: dict[str, int] = state.get("pids", {})
    for name in reversed(ORDER):
        pid = pids.get(name)
        if pid is not None and _ours(state, name):  # never signal a reused pid
            os.kill(pid, signal.SIGTERM)
            deadline = time.monotonic() + grace_s
            while _alive(pid) and time.monotonic() < deadline:
                time.sleep(0.1)
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    left = {n: p for n, p in pids.items() if _ours(state, n)}
    if left:
        raise RuntimeError(f"processes still running after stack down: {left}")
    if _state_path(Path(directory)).exists():
        _state_path(Path(directory)).unlink()
    return {"stopped": sorted(pids)}


def restart(directory: str, name: str, *, grace_s: float = 15.0) -> int:
    """Start one service of a running stack again with its recorded command (stopping it first
    if it still runs); returns the new pid."""
    root = Path(directory)
    state = status(directory)
    if name not in state.get("commands", {}):
        raise ValueError(f"no stack service {name!r} recorded in {_state_path(root)}")
    pid = state["pids"].get(name)
    if pid is not None and _ours(state, name):
        os.kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        while _alive(pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)
    _spawn(name, state["commands"][name], root, state)
    state.pop("running", None)
    _state_path(root).write_text(json.dumps(state, indent=2))
    return state["pids"][name]


def run_stack(cmd: StackCmd) -> dict:
    if cmd.action == "restart":
        pid = restart(cmd.dir, cmd.service)
        print(f"restarted {cmd.service}: pid {pid}")
        return {"restarted": cmd.service, "pid": pid}
    if cmd.action == "up":
        return up(cmd)
    if cmd.action == "down":
        out = down(cmd.dir)
        print(f"stopped: {', '.join(out['stopped']) or 'nothing was running'}")
        return out
    out = status(cmd.dir)
    print(json.dumps(out, indent=2))
    return out
