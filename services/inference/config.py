"""The inference server's configuration: `structrl serve`'s flags (ServeConfig) and the app's
limits (AppConfig). Kept apart from the server so that reading the flags imports no web framework."""

from __future__ import annotations

from dataclasses import dataclass

from services.store.keys import check_name
from structrl.checkpoint import is_checkpoint


@dataclass(frozen=True)
class AppConfig:
    max_batch_rows: int = 64  # observation rows per model call (and per /act request)
    max_wait_ms: float = 0.0  # extra wait for a batch to fill (0: only what queued meanwhile)
    max_body_bytes: int = 16 << 20
    max_transitions: int = 4096  # per /transitions request
    api_token: str | None = None  # required on every non-probe endpoint (Bearer; the websocket also takes Api-Key)

    def __post_init__(self) -> None:
        if self.max_batch_rows < 1 or self.max_wait_ms < 0 or self.max_body_bytes < 1 or self.max_transitions < 1:
            raise ValueError("max_batch_rows, max_body_bytes, max_transitions must be >= 1 and max_wait_ms >= 0")
        if self.api_token is not None and not self.api_token:
            raise ValueError("api_token must be non-empty when set")


@dataclass(frozen=True)
class ServeConfig:
    """Serve a flow policy over HTTP (POST /act, POST /transitions, GET /v1/policy, /metrics) and openpi's
    websocket protocol at / on the same port."""

    checkpoint: str | None = None  # an SFT or agent checkpoint directory
    task: str | None = None  # a multi-task checkpoint's task to serve, with its statistics (default: its first)
    run: str | None = None  # follow this training run's weights (its run id)
    host: str = "127.0.0.1"
    port: int = 8000
    redis_url: str | None = None  # default: $REDIS_URL, else a local redis-server
    replay: str | None = None  # replay buffer prefix; default: the run id, else "serve"
    replay_capacity: int = 200_000
    # exploration for a checkpoint; default: the one it saved (a trained agent), else structrl
    method: str | None = None
    # with method: its base noise level; default: the saved one for the saved method, else 0.2 for
    # z-scored actions and 0.05 in controller units (`services.presets.default_sigma`)
    sigma: float | None = None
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
        if self.task is not None and self.checkpoint is None:
            raise ValueError("--task picks one of a checkpoint's tasks; it needs --checkpoint")
        if self.sigma is not None and self.method is None:
            raise ValueError("--sigma needs --method")
        if self.sigma is not None and not self.sigma > 0:
            raise ValueError(f"--sigma must be > 0, got {self.sigma}")
        if not 1 <= self.port <= 65535 and self.port != 0:
            raise ValueError(f"--port must be in [1, 65535], got {self.port}")
        if self.replay_capacity < 1 or self.torch_threads < 1 or self.poll_s <= 0:
            raise ValueError("replay_capacity and torch_threads must be >= 1 and poll_s > 0")
        AppConfig(self.max_batch_rows, self.max_wait_ms, self.max_body_bytes, self.max_transitions)

    @property
    def replay_prefix(self) -> str:
        return self.replay or self.run or "serve"
