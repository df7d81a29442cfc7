"""A private redis-server for one machine (dev, CI, `structrl train` without REDIS_URL).

`local_redis_server()` starts `redis-server` bound to 127.0.0.1 only, waits until it answers
PING, yields its URL and always stops it on exit. By default nothing is written to disk
(RDB snapshots and AOF off); `persistent=True` keeps an append-only file in `data_dir` so
replay buffers and weights survive a restart of the server. The server has a memory budget
(`maxmemory`, 2 GB unless given) with the `noeviction` policy: a write past it is refused with
an OOM error, and nothing stored is ever evicted (services/store/memory.py).
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import redis

from services.store.memory import DEFAULT_MAXMEMORY, EVICTION_POLICY, parse_bytes


class RedisServerError(RuntimeError):
    """redis-server is missing, failed to start, or did not answer in time."""


def connect(url: str) -> redis.Redis:
    """A client for `url` returning raw bytes (decode_responses=False): the stores hold binary values."""
    return redis.Redis.from_url(url, decode_responses=False)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(port: int, data_dir: Path, *, persistent: bool, maxmemory: int) -> str:
    lines = [
        "bind 127.0.0.1",
        "protected-mode yes",
        f"port {port}",
        "daemonize no",
        f'dir "{data_dir}"',
        "loglevel warning",
        'logfile ""',
        f"maxmemory {maxmemory}",
        f"maxmemory-policy {EVICTION_POLICY}",
    ]
    if persistent:
        lines += ["appendonly yes", "appendfsync everysec"]
    else:
        lines += ['save ""', "appendonly no"]
    return "\n".join(lines) + "\n"


def _wait_ready(proc: subprocess.Popen, url: str, log: Path, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    client = redis.Redis.from_url(url, socket_connect_timeout=0.5, socket_timeout=0.5)
    try:
        while True:
            if proc.poll() is not None:
                tail = log.read_text(errors="replace")[-2000:]
                raise RedisServerError(f"redis-server exited with code {proc.returncode}:\n{tail}")
            try:
                if client.ping():
                    return
            except redis.ConnectionError:
                pass
            if time.monotonic() > deadline:
                raise RedisServerError(f"redis-server did not answer PING at {url} within {timeout:.0f} s")
            time.sleep(0.02)
    finally:
        client.close()


def _start(args: list[str], log_file) -> subprocess.Popen:
    """Start redis-server with SIGINT blocked: Ctrl-C signals the terminal's whole process group,
    and the server must outlive that moment so its owner can finish with it (a last write, a run's
    status) before stopping it with SHUTDOWN. SIGTERM still stops it cleanly."""
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})  # a child inherits the mask
    try:
        return subprocess.Popen(args, stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)


def _stop(proc: subprocess.Popen, url: str, *, persistent: bool) -> None:
    if proc.poll() is None:
        # SHUTDOWN lets Redis flush the AOF when persistent; NOSAVE skips any snapshot otherwise.
        client = redis.Redis.from_url(url, socket_connect_timeout=1.0, socket_timeout=5.0)
        try:
            client.shutdown(nosave=not persistent)
        except redis.RedisError:
            proc.terminate()  # SIGTERM also makes Redis shut down cleanly (and fsync the AOF)
        finally:
            client.close()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def local_redis_server(
    *,
    port: int | None = None,
    data_dir: Path | None = None,
    persistent: bool = False,
    maxmemory: str | int = DEFAULT_MAXMEMORY,
    startup_timeout: float = 10.0,
) -> Iterator[str]:
    """Run redis-server on 127.0.0.1 for the duration of the block; yield `redis://127.0.0.1:PORT/0`.

    port: None picks a free port (retrying if another process takes it first).
    data_dir: where the AOF lives; required when `persistent`, otherwise a temporary directory.
    maxmemory: the memory budget ("2gb", "512mb" or bytes), enforced with `noeviction`.
    """
    budget = parse_bytes(maxmemory)
    binary = shutil.which("redis-server")
    if binary is None:
        raise RedisServerError(
            "redis-server is not installed or not on PATH (e.g. `apt-get install redis-server`), "
            "or pass the URL of a running Redis instead"
        )
    if persistent and data_dir is None:
        raise ValueError("persistent=True needs a data_dir to keep the append-only file in")
    with tempfile.TemporaryDirectory(prefix="structrl-redis-") as scratch:
        scratch_dir = Path(scratch)
        work_dir = Path(data_dir) if data_dir is not None else scratch_dir
        work_dir.mkdir(parents=True, exist_ok=True)
        log = scratch_dir / "redis.log"
        # A free port can be taken between free_port() and bind(): retry with a new one.
        attempts = 1 if port is not None else 5
        for attempt in range(attempts):
            chosen = port if port is not None else free_port()
            url = f"redis://127.0.0.1:{chosen}/0"
            conf = scratch_dir / "redis.conf"
            conf.write_text(_config(chosen, work_dir.resolve(), persistent=persistent, maxmemory=budget))
            with open(log, "wb") as log_file:
                proc = _start([binary, str(conf)], log_file)
            try:
                _wait_ready(proc, url, log, startup_timeout)
                break
            except RedisServerError:
                _stop(proc, url, persistent=persistent)
                if attempt == attempts - 1:
                    raise
            except BaseException:  # e.g. Ctrl-C while waiting: never leave the server behind
                _stop(proc, url, persistent=persistent)
                raise
        try:
            yield url
        finally:
            _stop(proc, url, persistent=persistent)
