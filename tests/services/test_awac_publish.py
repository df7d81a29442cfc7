"""The AWAC learner's weight versions: at start, after a commit whose reply is lost, in an outage.

A loopback TCP proxy sits between the learner's client and a real redis-server and forwards
bytes both ways. Armed, it forwards the weight store's commit (the EVALSHA that writes
`weights:latest`), reads Redis's reply to it, drops the reply and closes the client's
connection: the version is committed and the learner sees only a dropped connection. In an
outage it drops every connection and refuses new ones until the outage ends.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from urllib.parse import urlparse

import numpy as np
import pytest
import torch

from services.learner.awac import AWACLearnerConfig, AWACService
from services.store import ReplayBuffer, WeightStore, connect
from structrl.agent import ExplorationSpec
from structrl.learners.awac import AWACUpdateConfig, t1_agent

S, C, D = 10, 5, 7


class CommitReplyCutter:
    """A TCP proxy on a free 127.0.0.1 port in front of `upstream` (host, port). While armed,
    the reply to the next weight-store commit is dropped together with the client's connection
    (a NOSCRIPT reply, the script not yet cached by Redis, is passed on: the commit did not run).
    While `outage` is set, no connection gets through."""

    MARKERS = (b"EVALSHA", b":weights:latest")

    def __init__(self, upstream: tuple[str, int]) -> None:
        self.upstream = upstream
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.armed = threading.Event()
        self.outage = threading.Event()
        self.cuts = 0
        self._links: list[_Link] = []
        self._closed = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._closed:
            try:
                down, _ = self.listener.accept()
            except OSError:
                return
            if self.outage.is_set():
                _Link(down).close()
                continue
            link = _Link(down, socket.create_connection(self.upstream))
            self._links.append(link)
            threading.Thread(target=self._to_redis, args=(link,), daemon=True).start()
            threading.Thread(target=self._to_client, args=(link,), daemon=True).start()

    def _to_redis(self, link: _Link) -> None:
        with contextlib.suppress(OSError):
            while data := link.down.recv(65536):
                link.command += data  # a command split across reads is still recognised
                at = link.command.find(self.MARKERS[0])
                if self.armed.is_set() and at >= 0 and self.MARKERS[1] in link.command[at:]:
                    link.commit_sent = True  # before the command's last bytes go out
                link.up.sendall(data)
        link.close()

    def _to_client(self, link: _Link) -> None:
        with contextlib.suppress(OSError):
            while data := link.up.recv(65536):
                # a reply ends the command it answers (the client sends the next one after it)
                link.command = b""
                if link.commit_sent:
                    link.commit_sent = False
                    if not data.startswith(b"-NOSCRIPT"):  # the commit ran: its reply is lost
                        self.armed.clear()
                        self.cuts += 1
                        break
                link.down.sendall(data)
        link.close()

    def start_outage(self) -> None:
        self.outage.set()
        for link in self._links:
            link.close()

    def close(self) -> None:
        self._closed = True
        self.listener.close()


class _Link:
    """One client connection through the proxy and its own connection to Redis."""

    def __init__(self, down: socket.socket, up: socket.socket | None = None) -> None:
        self.down, self.up = down, up
        self.command = b""  # bytes the client sent since Redis last replied
        self.commit_sent = False  # the commit went to Redis; the next reply answers it

    def close(self) -> None:
        for s in (self.down, self.up):
            if s is None:
                continue
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()


@pytest.fixture
def proxy(redis_url, redis_client):
    parts = urlparse(redis_url)
    cutter = CommitReplyCutter((parts.hostname, parts.port))
    try:
        yield cutter
    finally:
        cutter.close()


@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint) -> str:
    return tiny_checkpoint("PickCube-v1", state_dim=S, action_dim=D, chunk_size=C, name="awac")


def _transitions(rng, n: int) -> dict[str, np.ndarray]:
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return {
        "obs_state": f32(n, S), "next_obs_state": f32(n, S), "action": 0.3 * f32(n, C, D), "rewards": f32(n, C),
        "steps": np.full(n, C, np.int32), "done": rng.random(n) < 0.1, "truncated": np.zeros(n, bool),
        "intervention": np.zeros(n, bool), "latent": f32(n, C, D), "latent_index": np.zeros(n, np.int64),
        "has_latent": np.ones(n, bool), "policy_version": np.ones(n, np.int64),
    }  # fmt: skip


def test_awac_publishes_on_after_a_commit_whose_reply_was_lost(checkpoint, tmp_path, redis_client, proxy):
    rng = np.random.default_rng(0)
    ReplayBuffer(redis_client, "cut-online", capacity=1000).add(_transitions(rng, 64))
    cfg = AWACLearnerConfig(checkpoint=checkpoint, run_dir=str(tmp_path), batch_size=32, critic_warmup=2,
                            publish_every=3, checkpoint_every=1000, min_transitions=16,
                            awac=AWACUpdateConfig(critic_hidden=32), keep_versions=None, metrics_port=None)  # fmt: skip
    through_proxy = connect(f"redis://127.0.0.1:{proxy.port}/0")
    service = AWACService(cfg, client=through_proxy, run_id="cut", replay="cut", capacity=1000)
    assert service.version == 1  # its starting weights, published before the proxy is armed
    proxy.armed.set()
    # 2 critic-only updates, then actor updates 1..9: publishes after actor updates 3, 6 and 9;
    # the reply to the first of them (version 2) is lost with the connection
    assert service.run(max_updates=11) == 11
    assert proxy.cuts == 1 and not proxy.armed.is_set()
    counted = service.metrics.registry.get_sample_value("structrl_awac_redis_retries_total")
    assert service.redis.retries >= 1 and counted == service.redis.retries
    store = WeightStore(redis_client, "cut")
    assert service.version == 4 and store.versions() == [1, 2, 3, 4] and store.latest_version() == 4
    # the retried publish recognised its own commit: version 2 is the weights after actor update 3,
    # stored once; and the newest version is the learner's current weights
    _, latest, _ = store.load(4)
    assert all(torch.equal(latest[k], v) for k, v in service.learner.agent.tensors().items())
    assert len({store.info(v).sha256 for v in (1, 2, 3, 4)}) == 4
    through_proxy.close()


def test_awac_waits_out_a_redis_outage_operation_by_operation(checkpoint, tmp_path, redis_client, proxy):
    """Redis unreachable for 1.5 s while the learner runs: each operation waits and retries, the
    run goes on where it was, and every scheduled version is published once."""
    ReplayBuffer(redis_client, "out-online", capacity=1000).add(_transitions(np.random.default_rng(1), 64))
    cfg = AWACLearnerConfig(checkpoint=checkpoint, run_dir=str(tmp_path), batch_size=32, critic_warmup=0,
                            publish_every=2, checkpoint_every=1000, min_transitions=16,
                            awac=AWACUpdateConfig(critic_hidden=32), keep_versions=None, metrics_port=None)  # fmt: skip
    through_proxy = connect(f"redis://127.0.0.1:{proxy.port}/0")
    service = AWACService(cfg, client=through_proxy, run_id="out", replay="out", capacity=1000)
    service.run(max_updates=2)
    assert service.version == 2
    proxy.start_outage()
    threading.Timer(1.5, proxy.outage.clear).start()
    t0 = time.monotonic()
    assert service.run(max_updates=4) == 4
    assert time.monotonic() - t0 >= 1.5 and service.redis.waited_s >= 1.0 and service.redis.retries >= 1
    assert service.learner.critic_updates == 6 and service.version == 4
    assert WeightStore(redis_client, "out").versions() == [1, 2, 3, 4]
    through_proxy.close()


def test_a_starting_awac_learner_publishes_its_own_weights_after_a_gone_learners_versions(
    checkpoint, tmp_path, redis_client
):
    """A store holding versions of a learner this one cannot resume (no checkpoint here): the
    new learner's weights follow them, so the server acts with the learner's weights."""
    other = t1_agent(checkpoint, ExplorationSpec("structrl", 0.1))
    torch.nn.init.normal_(next(other.model.parameters()))
    store = WeightStore(redis_client, "gone")
    store.publish(other.tensors(), config=other.config_dict(), version=5)
    cfg = AWACLearnerConfig(checkpoint=checkpoint, run_dir=str(tmp_path), awac=AWACUpdateConfig(critic_hidden=32),
                            metrics_port=None)  # fmt: skip
    service = AWACService(cfg, client=redis_client, run_id="gone", replay="gone", capacity=100)
    assert service.resumed_from is None and service.version == 6 and store.latest_version() == 6
    _, published, _ = store.load()
    assert all(torch.equal(published[k], v) for k, v in service.learner.agent.tensors().items())
