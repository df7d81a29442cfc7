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
from pathlib import Path

from fastapi import FastAPI

from services.inference.app import create_app
from services.inference.config import AppConfig, ServeConfig
from services.inference.engine import PolicyEngine
from services.inference.follower import Health, WeightFollower
from services.inference.ingest import TransitionSink
from services.metrics import InferenceMetrics
from services.process import init_process, stop_on_signals
from services.store import ReplayBuffer, WeightStore, connect, local_redis_server
from structrl.device import resolve_device

log = logging.getLogger("structrl.inference")
TOKEN_ENV = "STRUCTRL_API_TOKEN"


def _initial_agent(cfg: ServeConfig, store: WeightStore | None):
    from services.presets import checkpoint_exploration
    from structrl.agent import Agent
    from structrl.checkpoint import load_task_checkpoint
    from structrl.frozen_base import FROZEN_BASE, FrozenBase

    if cfg.checkpoint is not None:
        # the task's statistics set the default noise level; a trained agent keeps its saved exploration
        ckpt = load_task_checkpoint(cfg.checkpoint, cfg.task)
        exploration = checkpoint_exploration(ckpt, cfg.method, cfg.sigma)
        log.info("exploration %s", exploration.to_dict())
        return Agent.from_checkpoint(ckpt, exploration), 0
    assert store is not None
    deadline = time.monotonic() + cfg.wait_for_weights_s
    while store.latest_version() is None:
        if time.monotonic() > deadline:
            raise ValueError(f"run {cfg.run!r} published no weights within {cfg.wait_for_weights_s:.0f} s")
        log.info("waiting for run %s to publish weights", cfg.run)
        store.wait_for_newer(0, min(cfg.poll_s * 5, max(deadline - time.monotonic(), 0.1)))
    version, tensors, config = store.load()
    if FROZEN_BASE in config:
        base = FrozenBase.from_dict(config[FROZEN_BASE])
        raise ValueError(f"run {cfg.run!r} publishes the trainable tensors only, over a frozen base "
                         f"({base.describe()}): serve it with --checkpoint <the checkpoint the run started "
                         f"from> --run {cfg.run}")  # fmt: skip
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
