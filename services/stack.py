"""`structrl stack up | down | status | restart`: the services of docker-compose.yml as native processes.

For machines without Docker (a development machine, a robot's workstation, CI): a persistent redis-server,
the AWAC learner, the inference server following the learner's weights, and Prometheus
scraping both (Debian's `prometheus` binary). Every process runs in its own session with its
log under `<dir>/logs/`; ports are picked free on 127.0.0.1 and written with the pids and
command lines to `<dir>/stack.json`, which `down` reads to stop exactly these processes
(SIGTERM, then SIGKILL after a grace period) and checks that none is left, and `restart` reads
to start one service again as it was.

The stack outlives `stack up` by design (its processes are in sessions of their own, so neither
Ctrl-C nor a hangup of the terminal reaches them); `stack down` stops it. A SIGTERM or SIGINT
that reaches `stack up` before every service answers stops the ones it started, as a failure to
start does. On SIGTERM Redis flushes its append-only file, the learner checkpoints and the
inference server finishes the requests in flight.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, get_args

import tyro
import yaml

from services.awac_run import AWACOptions
from services.process import stop_on_signals
from services.store.keys import check_name
from services.store.local_redis import free_port
from services.store.memory import DEFAULT_MAXMEMORY, EVICTION_POLICY, parse_bytes
from structrl.checkpoint import is_checkpoint, load_checkpoint

Service = Literal["redis", "learner", "inference", "prometheus"]
ORDER: tuple[Service, ...] = get_args(Service)  # started in this order, stopped in reverse
DEFAULT_DIR = "runs/stack"


@dataclass(frozen=True)
class StackUpConfig:
    """Start the native stack: redis-server, the AWAC learner, the inference server following it, Prometheus."""

    checkpoint: str  # the SFT checkpoint the learner adapts
    run: str = "robot"
    task: str | None = None  # a multi-task checkpoint's task to adapt and serve (default: its first)
    dir: str = DEFAULT_DIR
    # the learner's options; their flags are the stack's own (--sigma, not --learner.sigma)
    learner: Annotated[AWACOptions, tyro.conf.arg(name="")] = field(default_factory=AWACOptions)
    inference_port: int = 0  # 0: a free port
    # Redis's memory budget ("2gb", "512mb"); past it writes are refused, nothing is evicted
    redis_maxmemory: str = DEFAULT_MAXMEMORY
    prometheus: bool = True
    scrape_interval_s: float = 2.0
    timeout_s: float = 120.0  # wait this long for every service to answer

    def __post_init__(self) -> None:
        check_name("--run", self.run)
        parse_bytes(self.redis_maxmemory)
        if not is_checkpoint(self.checkpoint):
            raise ValueError(f"stack up needs --checkpoint pointing at a checkpoint, got {self.checkpoint}")
        if self.task is not None:  # one the checkpoint was not trained on: refused before anything starts
            load_checkpoint(self.checkpoint, tensors=False).for_task(self.task)
        if self.prometheus and shutil.which("prometheus") is None:
            raise ValueError("prometheus is not installed (scripts/setup.sh installs it), or pass --no-prometheus")


@dataclass(frozen=True)
class StackConfig:
    """Which stack: the directory its `stack up` ran in."""

    dir: str = DEFAULT_DIR


@dataclass(frozen=True)
class StackRestartConfig:
    """Start one service of a running stack again with its recorded command (stopping it first if it still runs)."""

    service: Service
    dir: str = DEFAULT_DIR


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


def _stop(pid: int, grace_s: float) -> None:
    """SIGTERM (a service checkpoints or flushes on it), then SIGKILL after `grace_s`."""
    os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    if _alive(pid):
        os.kill(pid, signal.SIGKILL)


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


@stop_on_signals()
def up(cfg: StackUpConfig) -> dict:
    """Start every service (stopping the ones already started if one fails or a stop signal
    arrives first); returns the stack's state."""
    from services.store import connect

    root = Path(cfg.dir)
    existing = status(cfg.dir)
    if existing.get("running"):
        raise ValueError(f"a stack is already running from {root} ({existing['running']}); `structrl stack down` first")
    (root / "logs").mkdir(parents=True, exist_ok=True)
    exe = [sys.executable, "-m", "services.cli"]
    redis_port, inf_port = free_port(), cfg.inference_port or free_port()
    redis_url = f"redis://127.0.0.1:{redis_port}/0"
    pids: dict[str, int] = {}
    state = {"dir": str(root.resolve()), "run": cfg.run, "redis_url": redis_url, "pids": pids, "commands": {},
             "started": {}, "inference_url": f"http://127.0.0.1:{inf_port}"}  # fmt: skip

    def save() -> None:
        _state_path(root).write_text(json.dumps(state, indent=2))

    try:
        (root / "redis").mkdir(exist_ok=True)
        redis_args = ["redis-server", "--bind", "127.0.0.1", "--port", str(redis_port), "--dir",
                      str((root / "redis").resolve()), "--appendonly", "yes", "--appendfsync", "everysec",
                      "--protected-mode", "yes", "--maxmemory", str(parse_bytes(cfg.redis_maxmemory)),
                      "--maxmemory-policy", EVICTION_POLICY]  # fmt: skip
        _spawn("redis", redis_args, root, state)
        save()
        client = connect(redis_url)

        def redis_up() -> bool:
            try:
                return bool(client.ping())
            except Exception:
                return False

        _wait(redis_up, "redis-server", cfg.timeout_s, pids)
        learner_dir = root / "awac"
        task = ["--task", cfg.task] if cfg.task is not None else []
        learner_args = [*exe, "awac", "--checkpoint", cfg.checkpoint, "--run", cfg.run, "--out-dir", str(learner_dir),
                        "--redis-url", redis_url, *task, *cfg.learner.to_argv()]  # fmt: skip
        _spawn("learner", learner_args, root, state)
        save()
        # from the checkpoint (a VLA's versions leave out its frozen VLM, which the server keeps),
        # exploring as the learner does, then following the learner's versions
        explore = ["--method", cfg.learner.method]
        if cfg.learner.sigma is not None:
            explore += ["--sigma", str(cfg.learner.sigma)]
        inference_args = [*exe, "serve", "--checkpoint", cfg.checkpoint, *task, "--run", cfg.run, *explore, "--port",
                          str(inf_port), "--redis-url", redis_url, "--poll-s", "0.5"]  # fmt: skip
        _spawn("inference", inference_args, root, state)
        save()

        _wait(_answers(f"{state['inference_url']}/readyz"), "the inference server", cfg.timeout_s, pids)
        targets = learner_dir / cfg.run / "prometheus_targets.json"
        _wait(targets.exists, "the learner's metrics endpoint", cfg.timeout_s, pids)
        if cfg.prometheus:
            prom_port = free_port()
            prom_cfg = _prometheus_config(root, cfg.run, f"127.0.0.1:{inf_port}", targets, cfg.scrape_interval_s)
            args = ["prometheus", f"--config.file={prom_cfg.resolve()}",
                    f"--storage.tsdb.path={(root / 'prometheus').resolve()}",
                    f"--web.listen-address=127.0.0.1:{prom_port}"]  # fmt: skip
            _spawn("prometheus", args, root, state)
            state["prometheus_url"] = f"http://127.0.0.1:{prom_port}"
            save()
            _wait(_answers(f"{state['prometheus_url']}/-/ready"), "Prometheus", cfg.timeout_s, pids)
    except BaseException:
        down(cfg.dir)  # shielded: a signal now must not leave half the stack running
        raise
    return state


def status(directory: str) -> dict:
    """The stack's recorded state (urls, pids, command lines) with `running`: its processes still alive."""
    path = _state_path(Path(directory))
    if not path.exists():
        return {"running": {}}
    state = json.loads(path.read_text())
    state["running"] = {n: p for n, p in state.get("pids", {}).items() if _ours(state, n)}
    return state


def down(directory: str, *, grace_s: float = 15.0) -> dict:
    """Stop every process of the stack in `directory`; returns what was stopped. A signal on the way
    does not cut it short."""
    with stop_on_signals() as stop, stop.shielded():
        return _down(directory, grace_s)


def _down(directory: str, grace_s: float) -> dict:
    state = status(directory)
    pids: dict[str, int] = state.get("pids", {})
    for name in reversed(ORDER):
        pid = pids.get(name)
        if pid is not None and _ours(state, name):  # never signal a reused pid
            _stop(pid, grace_s)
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
        _stop(pid, grace_s)
    _spawn(name, state["commands"][name], root, state)
    state.pop("running", None)
    _state_path(root).write_text(json.dumps(state, indent=2))
    return state["pids"][name]
