"""`structrl serve`: the inference server's composition root.

Serves a checkpoint (`--checkpoint PATH`) or follows a training run's weight store
(`--run RUN_ID`, swapping each new version in between batches); with both, it starts from the
checkpoint and follows the run. Transitions go to the replay buffers `<replay>-online` and
`<replay>-demo` in Redis ($REDIS_URL or --redis-url; without either, a local redis-server
with an append-only file under runs/serve/redis). The same port serves openpi's websocket
protocol at / (`services.inference.websocket`). A bearer token is required on every endpoint
but /healthz and /readyz when STRUCTRL_API_TOKEN is set (an environment variable, so the token
never shows in a process listing); the websocket handshake takes it as `Api-Key` or `Bearer`.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

from fastapi import FastAPI

from services.inference.app import AppConfig, create_app
from services.inference.engine import PolicyEngine
from services.inference.follower import Health, WeightFollower
from services.inference.ingest import TransitionSink
from services.metrics import InferenceMetrics
from services.process import init_process, stop_on_signals
from services.store import ReplayBuffer, WeightStore, connect, local_redis_server
from services.store.keys import check_name
from structrl.checkpoint import is_checkpoint
from structrl.device import resolve_device

log = logging.getLogger("structrl.inference")
TOKEN_ENV = "STRUCTRL_API_TOKEN"


@dataclass(frozen=True)
class ServeConfig:
    """Serve a flow policy over HTTP (POST /act, POST /transitions, GET /v1/policy, /metrics) and openpi's
    websocket protocol at / on the same port."""

    checkpoint: str | None = None  # an SFT or agent checkpoint directory
    run: str | None = None  # follow this training run's weights (its run id)
    host: str = "127.0.0.1"
    port: int = 8000
    redis_url: str | None = None  # default: $REDIS_URL, else a local redis-server
    replay: str | None = None  # replay buffer prefix; default: the run id, else "serve"
    replay_capacity: int = 200_000
    method: str | None = None  # exploration preset for a checkpoint (default: the checkpoint's own)
    sigma: float | None = None  # with method: its base noise level
    max_batch_rows: int = 64
    max_wait_ms: float = 0.0
    max_body_bytes: int = 16 << 20
    max_transitions: int = 4096
    device: str = "auto"  # auto: cuda when available
    torch_threads: int = 1  # a small policy runs fastest on one thread; raise it for big models
    seed: int = 0  # the server's own noise stream (requests without a seed)
    gil_switch_ms: float = 0.5  # Python's GIL switch interval for this process (default 5 ms)
    poll_s: float = 1.0  # weight-store polling interval (pub/sub notifies sooner)
    wait_for_weights_s: float = 600.0  # --run without --checkpoint: wait this long for version 1
    out_dir: str = "runs/serve"
    log_level: str = "info"

    def __post_init__(self) -> None:
        if self.checkpoint is None and self.run is None:
            raise ValueError("give --checkpoint PATH, --run RUN_ID, or both")
        if self.checkpoint is not None and not is_checkpoint(self.checkpoint):
            raise ValueError(f"checkpoint not found: {self.checkpoint} (expected a directory with config.json)")
        if self.run is not None:
            check_name("--run", self.run)
        if self.replay is not None:
            check_name("--replay", self.replay)
        if self.sigma is not None and self.method is None:
            raise ValueError("--sigma needs --method")
        if not 1 <= self.port <= 65535 and self.port != 0:
            raise ValueError(f"--port must be in [1, 65535], got {self.port}")
        if self.replay_capacity < 1 or self.torch_threads < 1 or self.poll_s <= 0:
            raise ValueError("replay_capacity and torch_threads must be >= 1 and poll_s > 0")
        AppConfig(self.max_batch_rows, self.max_wait_ms, self.max_body_bytes, self.max_transitions)

    @property
    def replay_prefix(self) -> str:
        return self.replay or self.run or "serve"


def _initial_agent(cfg: ServeConfig, store: WeightStore | None):
    from services.presets import method
    from structrl.agent import Agent

    if cfg.checkpoint is not None:
        exploration = method(cfg.method, cfg.sigma) if cfg.method else None
        return Agent.from_checkpoint(cfg.checkpoint, exploration), 0
    assert store is not None
    deadline = time.monotonic() + cfg.wait_for_weights_s
    while store.latest_version() is None:
        if time.monotonic() > deadline:
            raise ValueError(f"run {cfg.run!r} published no weights within {cfg.wait_for_weights_s:.0f} s")
        log.info("waiting for run %s to publish weights", cfg.run)
        store.wait_for_newer(0, min(cfg.poll_s * 5, max(deadline - time.monotonic(), 0.1)))
    version, tensors, config = store.load()
    agent = Agent.from_config(config)
    agent.load_tensors(tensors)
    return agent, version


def build_app(cfg: ServeConfig, *, redis_url: str, api_token: str | None = None) -> FastAPI:
    """The app with its engine, replay sink and (for --run) weight follower; nothing started yet."""
    init_process(torch_threads=cfg.torch_threads)
    # The event loop and the model thread share the GIL; with Python's default 5 ms switch
    # interval a request waiting to be read or answered can sit behind a forward for that long.
    sys.setswitchinterval(cfg.gil_switch_ms / 1000)
    client = connect(redis_url)
    store = WeightStore(client, cfg.run) if cfg.run is not None else None
    agent, version = _initial_agent(cfg, store)
    device = str(resolve_device(cfg.device))
    engine = PolicyEngine(agent, version=version, device=device, seed=cfg.seed, threads=cfg.torch_threads)
    metrics = InferenceMetrics.create()
    health = Health()
    prefix = cfg.replay_prefix
    sink = TransitionSink(
        ReplayBuffer(client, f"{prefix}-online", capacity=cfg.replay_capacity),
        ReplayBuffer(client, f"{prefix}-demo", capacity=cfg.replay_capacity),
    )
    follower = None
    if store is not None:
        follower = WeightFollower(
            store, engine.install, lambda: engine.version, health, poll_s=cfg.poll_s,
            on_swap=lambda v: (metrics.weight_swaps.inc(), metrics.policy_version.set(v)),
            on_error=lambda e: metrics.weight_errors.inc(),
        )  # fmt: skip
    app_cfg = AppConfig(cfg.max_batch_rows, cfg.max_wait_ms, cfg.max_body_bytes, cfg.max_transitions, api_token)
    return create_app(engine, config=app_cfg, metrics=metrics, health=health, sink=sink, weights=store,
                      follower=follower)  # fmt: skip


def serve(cfg: ServeConfig) -> None:
    """Run the server until SIGTERM or SIGINT, which stop it gracefully (uvicorn finishes the
    requests in flight), then its local redis-server (SHUTDOWN: the append-only file is flushed),
    and raise `Stopped`."""
    import uvicorn

    logging.basicConfig(level=cfg.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    token = os.environ.get(TOKEN_ENV) or None
    # uvicorn catches both signals while it serves, shuts down, puts the handlers it found back and
    # raises the signal again: with ours in place that raises Stopped (uvicorn.run returns on it),
    # and the ExitStack unwinds (with Python's default SIGTERM action the process would end first).
    with stop_on_signals() as stop, ExitStack() as stack:
        url = cfg.redis_url or os.environ.get("REDIS_URL")
        if url is None:
            data = Path(cfg.out_dir) / "redis"
            url = stack.enter_context(local_redis_server(data_dir=data, persistent=True))
            log.info("started a local redis-server at %s (data in %s)", url, data)
        app = build_app(cfg, redis_url=url, api_token=token)
        log.info("serving on http://%s:%d (auth %s)", cfg.host, cfg.port, "on" if token else "off")
        # A websocket frame over max_body_bytes gets a text error and the connection stays open;
        # only one past twice that is cut off by the websocket layer (close 1009).
        uvicorn.run(app, host=cfg.host, port=cfg.port, log_level=cfg.log_level, access_log=False,
                    ws_max_size=2 * cfg.max_body_bytes)  # fmt: skip
        stop.check()
