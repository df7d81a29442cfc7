"""Every long-running command stops cleanly on SIGTERM and on SIGINT.

Each test starts the real command as a subprocess on loopback, waits until it serves or trains,
records every process it started (its descendants, by parent pid), signals it and checks within a
bounded wait that it exited with status 0, that none of those processes is left, and that what it
wrote is complete: a Redis stopped through its shutdown path with its append-only file loadable
(`dump.rdb` is written only there: a killed Redis leaves none), checkpoints that load, a run marked
"stopped", reports with every executed chunk acknowledged.

SIGTERM goes to the command's pid, as systemd, `docker stop` and `structrl stack down` send it.
SIGINT goes to the command's whole process group, as Ctrl-C in a terminal does: children that
share the group see it too, and must not stop before the command has finished with them.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from services.process import Stopped, StopSignals, keep_signal_handlers, stop_on_signals
from services.store import ReplayBuffer, RunRegistry, WeightStore, connect, local_redis_server
from services.store.local_redis import free_port
from structrl.checkpoint import load_checkpoint
from structrl.client import ChunkTransition, PolicyClient, transitions_batch

ROOT = Path(__file__).resolve().parents[2]
S, C, D = 42, 5, 7  # PickCube-v1's state size (test_stack checks it), chunk size, action size
SIGNALS = ["SIGTERM", "SIGINT"]


# ---------------------------------------------------------------------------- processes
def _stat(pid: int) -> list[str] | None:
    """/proc/<pid>/stat after the command name: [state, ppid, ...]."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def _descendants(pid: int) -> dict[int, str]:
    """Every process below `pid` (children, their children, ...), pid -> start time (to tell a reused pid)."""
    children: dict[int, list[int]] = {}
    starts: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (st := _stat(int(entry.name))) is not None:
            children.setdefault(int(st[1]), []).append(int(entry.name))
            starts[int(entry.name)] = st[19]
    found, todo = {}, [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found[child] = starts[child]
            todo.append(child)
    return found


def _names(procs: dict[int, str]) -> list[str]:
    out = []
    for pid in procs:
        with contextlib.suppress(OSError):
            out.append(Path(f"/proc/{pid}/comm").read_text().strip())
    return out


def _left(procs: dict[int, str]) -> dict[int, str]:
    """The recorded processes still running (a zombie has exited; a new start time is another process)."""
    left = {}
    for pid, start in procs.items():
        st = _stat(pid)
        if st is not None and st[19] == start and st[0] != "Z":
            left[pid] = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:200]
    return left


class Command:
    """A `structrl` subcommand in a session of its own, its output in a log file."""

    def __init__(self, args: list[str], log: Path, *, cwd: Path = ROOT, env: dict | None = None) -> None:
        self.log = log
        base = {k: v for k, v in os.environ.items() if k not in ("REDIS_URL", "RAY_ADDRESS", "STRUCTRL_API_TOKEN")}
        base.update(OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
        with open(log, "wb") as out:
            self.proc = subprocess.Popen([sys.executable, "-m", "services.cli", *args], cwd=cwd, stdout=out,
                                         stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         env={**base, **(env or {})}, start_new_session=True)  # fmt: skip

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for(self, predicate: Callable[[], bool], what: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if self.proc.poll() is not None:
                pytest.fail(f"exited with {self.proc.returncode} before {what}:\n{self.output()[-3000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"{what} not within {timeout:.0f} s:\n{self.output()[-3000:]}")
            time.sleep(0.1)

    def signal(self, how: str) -> None:
        if how == "SIGTERM":
            os.kill(self.proc.pid, signal.SIGTERM)
        else:
            os.killpg(self.proc.pid, signal.SIGINT)  # the terminal's Ctrl-C

    def stop(self, how: str, *, timeout: float, started: Callable[[dict[int, str]], None] | None = None) -> str:
        """Signal it; assert it exits with 0 and leaves none of the processes it had started.
        `started` checks the recorded processes first (that the ones to stop are there)."""
        before = _descendants(self.proc.pid)
        if started is not None:
            started(before)
        self.signal(how)
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail(f"still running {timeout:.0f} s after {how}:\n{self.output()[-3000:]}")
        out = self.output()
        assert code == 0, f"exit status {code} after {how}:\n{out[-3000:]}"
        assert f"stopped by {how}" in out, out[-3000:]
        deadline = time.monotonic() + 30
        while _left(before) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _left(before), f"left running after {how}: {_left(before)}"
        return out

    def kill(self) -> None:
        """The whole session, for a failed test: nothing of it may outlive the test."""
        procs = {self.proc.pid: "", **_descendants(self.proc.pid)}
        for pid in procs:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        self.proc.wait(10)


@pytest.fixture
def commands() -> Iterator[list[Command]]:
    """Commands a test started; any still running at its end is killed with what it started."""
    started: list[Command] = []
    yield started
    for cmd in started:
        if cmd.proc.poll() is None:
            cmd.kill()


def _redis_stopped_cleanly(data_dir: Path) -> None:
    """Redis went through its shutdown (SHUTDOWN or SIGTERM): it writes dump.rdb only there."""
    assert (data_dir / "appendonlydir").is_dir(), list(data_dir.iterdir())
    assert (data_dir / "dump.rdb").is_file(), f"no dump.rdb in {data_dir}: Redis did not shut down, it was killed"


# ---------------------------------------------------------------------------- the mechanism
def test_a_signal_raises_stopped_carrying_it_and_the_handlers_before_come_back():
    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    for sig in (signal.SIGTERM, signal.SIGINT):
        with stop_on_signals() as stop, pytest.raises(Stopped) as raised:
            signal.raise_signal(sig)
            time.sleep(1)  # not reached: the handler raises at the next bytecode
        assert raised.value.signum == sig and stop.signum == sig and isinstance(raised.value, KeyboardInterrupt)
        assert {s: signal.getsignal(s) for s in before} == before
    with stop_on_signals() as outer, stop_on_signals() as inner:
        assert inner is outer  # one request per process: a nested command root shares it


def test_deferred_records_the_first_signal_and_a_second_stops_at_once():
    with stop_on_signals() as stop:
        with stop.deferred():
            signal.raise_signal(signal.SIGTERM)
            assert stop.requested and stop.name == "SIGTERM"  # recorded, the step goes on
            with pytest.raises(Stopped):
                signal.raise_signal(signal.SIGINT)
                time.sleep(1)
        signal.raise_signal(signal.SIGTERM)  # on the way out: ignored, the clean-up runs to its end
        with pytest.raises(Stopped) as raised:
            stop.check()
        assert raised.value.signum == signal.SIGTERM  # the request's own signal


def test_shielded_clean_up_is_not_cut_short_and_check_reports_the_stop_after():
    with stop_on_signals() as stop:
        with stop.shielded():
            signal.raise_signal(signal.SIGINT)
            signal.raise_signal(signal.SIGTERM)
            time.sleep(0.01)
        assert stop.signum == signal.SIGINT
        with pytest.raises(Stopped):
            stop.check()
    StopSignals().check()  # one that was never installed is never requested


def test_a_library_that_sets_its_own_sigterm_handler_leaves_ours_in_place():
    with stop_on_signals() as stop:
        with keep_signal_handlers():
            signal.signal(signal.SIGTERM, lambda *_: sys.exit(15))  # what ray.init does
        assert signal.getsignal(signal.SIGTERM) == stop.handle


# ---------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint) -> str:
    """An untrained PickCube-v1 policy: these tests need a policy to run, not a good one."""
    return tiny_checkpoint("PickCube-v1", state_dim=S, action_dim=D, chunk_size=C, name="signals")


def _ready(url: str) -> Callable[[], bool]:
    def check() -> bool:
        try:
            return httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200
        except httpx.HTTPError:
            return False

    return check


@pytest.fixture(scope="module")
def server(checkpoint, redis_url, tmp_path_factory) -> Iterator[str]:
    """`structrl serve` on the session's Redis (replay prefix "sig"), for the client commands."""
    log = tmp_path_factory.mktemp("server") / "serve.log"
    url = f"http://127.0.0.1:{free_port()}"
    cmd = Command(["serve", "--checkpoint", checkpoint, "--port", url.rsplit(":", 1)[1], "--redis-url", redis_url,
                   "--replay", "sig"], log)  # fmt: skip
    try:
        cmd.wait_for(_ready(url), "the server answered /readyz", 90)
        yield url
        cmd.signal("SIGTERM")
        cmd.proc.wait(30)
    finally:
        if cmd.proc.poll() is None:
            cmd.kill()


def _rows(n: int, prefix: str) -> list[ChunkTransition]:
    rng = np.random.default_rng(0)
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return [ChunkTransition(obs=f32(S), next_obs=f32(S), action=f32(C, D), rewards=np.zeros(C, np.float32), steps=C,
                            done=False, truncated=False, latent=f32(C, D), latent_index=0, policy_version=0,
                            transition_id=f"{prefix}/{i}") for i in range(n)]  # fmt: skip


# ---------------------------------------------------------------------------- serve
@pytest.mark.parametrize("how", SIGNALS)
def test_serve_stops_its_local_redis_server_with_the_transitions_it_took(how, checkpoint, tmp_path, commands):
    out = tmp_path / "serve"
    port = free_port()
    cmd = Command(["serve", "--checkpoint", checkpoint, "--port", str(port), "--out-dir", str(out)], tmp_path / "log")
    commands.append(cmd)
    url = f"http://127.0.0.1:{port}"
    cmd.wait_for(_ready(url), "the server answered /readyz", 90)
    with PolicyClient(url) as client:
        assert client.send_transitions(transitions_batch(_rows(12, how)))["accepted"] == 12

    def has_redis(procs: dict[int, str]) -> None:
        assert "redis-server" in _names(procs), _names(procs)

    cmd.stop(how, timeout=60, started=has_redis)
    assert "Application shutdown complete" in cmd.output()
    _redis_stopped_cleanly(out / "redis")
    with local_redis_server(data_dir=out / "redis", persistent=True) as reopened:  # the append-only file loads
        assert ReplayBuffer(connect(reopened), "serve-online", capacity=200_000).size() == 12


# ---------------------------------------------------------------------------- awac
def _replay_rows(n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return {"obs_state": f32(n, S), "next_obs_state": f32(n, S), "action": 0.3 * f32(n, C, D),
            "rewards": (rng.random((n, C)) < 0.2).astype(np.float32), "steps": np.full(n, C, np.int32),
            "done": rng.random(n) < 0.1, "truncated": np.zeros(n, bool), "intervention": np.zeros(n, bool),
            "latent": f32(n, C, D), "latent_index": np.zeros(n, np.int64), "has_latent": np.ones(n, bool),
            "policy_version": np.ones(n, np.int64)}  # fmt: skip


@pytest.mark.parametrize("how", SIGNALS)
def test_awac_finishes_its_update_checkpoints_and_exits(how, checkpoint, redis_url, tmp_path, commands):
    run = f"sig-awac-{how.lower()}"
    client = connect(redis_url)
    ReplayBuffer(client, f"{run}-online", capacity=1000).add(_replay_rows(64))
    # a UTD budget it cannot finish: it is mid-way through its updates when the signal comes; no
    # periodic checkpoint, so the one there is the one written on the way out
    cmd = Command(["awac", "--checkpoint", checkpoint, "--run", run, "--out-dir", str(tmp_path), "--redis-url",
                   redis_url, "--replay-capacity", "1000", "--utd", "1000", "--batch-size", "16", "--critic-warmup",
                   "2", "--publish-every", "2", "--checkpoint-every", "1000000"], tmp_path / "log")  # fmt: skip
    commands.append(cmd)
    weights = WeightStore(client, run)
    cmd.wait_for(lambda: (weights.latest_version() or 0) >= 3, "the learner published two updated versions", 120)
    out = cmd.stop(how, timeout=60)
    summary = json.loads(next(line for line in out.splitlines() if line.startswith('{"run"')))
    assert summary["critic_updates"] > 2 and summary["version"] >= 3
    ckpt = load_checkpoint(summary["checkpoint"])
    assert ckpt.step == summary["critic_updates"] and ckpt.extra["version"] == summary["version"]
    assert weights.latest_version() == summary["version"]


# ---------------------------------------------------------------------------- robot-sim, client-demo
@pytest.mark.parametrize("how", SIGNALS)
def test_robot_sim_posts_every_chunk_it_executed_and_exits(how, server, redis_url, tmp_path, commands):
    online = ReplayBuffer(connect(redis_url), "sig-online", capacity=200_000)
    before = online.inserts()
    report = tmp_path / "sim.json"
    cmd = Command(["robot-sim", "--url", server, "--episodes", "1000", "--control-hz", "50", "--intervention-rate",
                   "0", "--max-episode-steps", "40", "--send-every", "2", "--run-name", f"sim-{how}", "--out",
                   str(report)], tmp_path / "log")  # fmt: skip
    commands.append(cmd)
    cmd.wait_for(lambda: online.inserts() > before, "robot-sim posted transitions", 120)
    cmd.stop(how, timeout=30)
    result = json.loads(report.read_text())
    assert result["stopped_by"] == how
    # the chunk in flight was finished and everything executed reached the server: none is lost
    assert result["chunks"] == result["acknowledged"] == online.inserts() - before > 0


@pytest.mark.parametrize("how", SIGNALS)
def test_client_demo_stops_between_whole_episodes_without_a_partial_report(how, server, redis_url, tmp_path,
                                                                           commands):  # fmt: skip
    online = ReplayBuffer(connect(redis_url), "sig-online", capacity=200_000)
    before = online.inserts()
    report = tmp_path / "demo.json"
    cmd = Command(["client-demo", "--url", server, "--episodes", "1000", "--transitions", "--max-episode-steps",
                   "15", "--seed", str(500_000 + 1000 * SIGNALS.index(how)), "--out", str(report)],
                  tmp_path / "log")  # fmt: skip
    commands.append(cmd)
    cmd.wait_for(lambda: "episode seed" in cmd.output(), "client-demo finished an episode", 120)
    out = cmd.stop(how, timeout=30)
    assert not report.exists()  # a report covers every seed it names
    episodes = out.count("episode seed")
    posted = online.inserts() - before
    # 15 steps are 3 chunks of 5: only whole episodes were posted, at least those it printed
    assert posted % 3 == 0 and posted >= 3 * episodes > 0, (posted, episodes)


# ---------------------------------------------------------------------------- stack
@pytest.mark.parametrize("how", SIGNALS)
def test_stack_up_stopped_while_starting_stops_what_it_started(how, checkpoint, tmp_path, commands):
    d = tmp_path / "stack"
    cmd = Command(["stack", "up", "--checkpoint", checkpoint, "--run", "r", "--dir", str(d), "--no-prometheus"],
                  tmp_path / "log")  # fmt: skip
    commands.append(cmd)

    def spawned() -> bool:
        try:
            return "inference" in json.loads((d / "stack.json").read_text())["pids"]
        except (OSError, ValueError):
            return False

    cmd.wait_for(spawned, "stack up started the inference server", 60)

    def all_three(procs: dict[int, str]) -> None:
        names = _names(procs)
        assert "redis-server" in names and len(procs) >= 3, names

    cmd.stop(how, timeout=90, started=all_three)
    assert not (d / "stack.json").exists()
    _redis_stopped_cleanly(d / "redis")


def test_the_stack_outlives_stack_up_and_stack_down_stops_it_cleanly(checkpoint, tmp_path, commands):
    d = tmp_path / "stack"
    up = Command(["stack", "up", "--checkpoint", checkpoint, "--run", "r", "--dir", str(d), "--no-prometheus"],
                 tmp_path / "up.log")  # fmt: skip
    commands.append(up)
    assert up.proc.wait(180) == 0, up.output()[-3000:]
    state = json.loads((d / "stack.json").read_text())
    procs = {}
    for pid in state["pids"].values():
        procs[pid] = _stat(pid)[19]
        procs.update(_descendants(pid))
    assert set(_left(procs)) >= set(state["pids"].values()), "the stack did not outlive stack up"
    down = Command(["stack", "down", "--dir", str(d)], tmp_path / "down.log")
    commands.append(down)
    assert down.proc.wait(90) == 0, down.output()[-3000:]
    assert not _left(procs), _left(procs)
    _redis_stopped_cleanly(d / "redis")
    learner_log = (d / "logs" / "learner.log").read_text()
    summary = json.loads(next(line for line in learner_log.splitlines() if line.startswith('{"run"')))
    assert load_checkpoint(summary["checkpoint"]).extra["version"] == summary["version"]  # checkpointed on SIGTERM
    assert "Application shutdown complete" in (d / "logs" / "inference.log").read_text()


# ---------------------------------------------------------------------------- train, quickstart
def _run_record(data_dir: Path, run_id: str) -> tuple[dict, set[int]]:
    """The run's registry record and its pinned weight versions, from the Redis data it left."""
    with local_redis_server(data_dir=data_dir, persistent=True) as url:
        client = connect(url)
        return RunRegistry(client).get(run_id), WeightStore(client, run_id).pinned()


def _has_ray_and_redis(procs: dict[int, str]) -> None:
    names = _names(procs)
    assert "redis-server" in names and "raylet" in names and "gcs_server" in names, names


@pytest.mark.slow
@pytest.mark.parametrize("how", SIGNALS)
def test_train_stops_ray_and_redis_and_marks_the_run_stopped(how, checkpoint, tmp_path, commands):
    run_dir = tmp_path / "sig"
    cmd = Command(["train", "--checkpoint", checkpoint, "--run-id", "sig", "--out-dir", str(tmp_path),
                   "--workers", "1", "--segment-chunks", "4", "--segments-per-update", "1", "--max-episode-steps",
                   "20", "--eval-every", "1000", "--eval-episodes", "1", "--checkpoint-every", "1000",
                   "--no-tensorboard", "--ppo.epochs", "1", "--ppo.minibatch", "4"], tmp_path / "log")  # fmt: skip
    commands.append(cmd)
    history = run_dir / "history.jsonl"
    cmd.wait_for(lambda: history.exists() and history.read_text().count("\n") >= 1, "a training iteration", 240)
    cmd.stop(how, timeout=120, started=_has_ray_and_redis)
    summary = json.loads((run_dir / "summary.json").read_text())
    iterations = len(history.read_text().splitlines())
    assert summary["status"] == "stopped" and summary["iterations"] == iterations >= 1
    ckpt = load_checkpoint(summary["checkpoint"])  # the final checkpoint, after the last update
    assert ckpt.step == iterations and ckpt.extra["version"] == summary["version"]
    _redis_stopped_cleanly(run_dir / "redis")
    record, pinned = _run_record(run_dir / "redis", "sig")
    assert record["status"] == "stopped" and record["summary"]["iterations"] == iterations
    assert pinned == set()  # an evaluation dropped by the stop leaves no version pinned


@pytest.mark.slow
@pytest.mark.parametrize("how", SIGNALS)
def test_quickstart_stopped_during_training_stops_everything_it_started(how, tmp_path, commands):
    cmd = Command(["quickstart", "--demos", "1", "--sft-steps", "5", "--eval-episodes", "1", "--videos", "0",
                   "--workers", "1", "--train-env-steps", "100000000", "--model.width", "32", "--model.depth", "1",
                   "--model.heads", "2", "--out", "out"], tmp_path / "log", cwd=tmp_path)  # fmt: skip
    commands.append(cmd)
    run_dir = tmp_path / "out" / "train" / "structrl-PushCube-v1-s0"
    cmd.wait_for((run_dir / "prometheus_targets.json").exists, "the training stage's actors collecting", 300)
    cmd.stop(how, timeout=120, started=_has_ray_and_redis)
    _redis_stopped_cleanly(run_dir / "redis")
    record, _ = _run_record(run_dir / "redis", "structrl-PushCube-v1-s0")
    assert record["status"] == "stopped"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "stopped" and load_checkpoint(tmp_path / summary["checkpoint"]).step >= 0
    assert not (tmp_path / "out" / "plots").exists()  # the stages after training did not run
