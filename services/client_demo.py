"""`structrl client-demo`: drive ManiSkill episodes through a running inference server.

The env is built from the server's /v1/policy (task, control mode); every chunk comes from
POST /act with a per-chunk seed drawn from the episode's seed, so the same episodes run with
the policy in-process (`structrl.evaluation.per_chunk_seeds`) see the same noise and reach the
same outcome. With --transitions every episode's chunk transitions are posted to /transitions
(ids derived from the episode seed and chunk index, so rerunning the demo ingests nothing twice).

SIGTERM or SIGINT (Ctrl-C) stops it at once with exit status 0: the episode in progress is
dropped (none of its transitions posted) and no report is written, since a report covers every
seed it names.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from services.process import stop_on_signals
from structrl.client import ActResult, ChunkTransition, PolicyClient, transitions_batch


@dataclass(frozen=True)
class ClientDemoConfig:
    """Drive ManiSkill episodes through a running inference server (POST /act), optionally posting
    their transitions (POST /transitions)."""

    url: str = "http://127.0.0.1:8000"
    episodes: int = 10
    seed: int = 100_000  # episode seeds are seed, seed+1, ...
    explore: bool = False  # the server's exploration noise (default: the noise-free chunk)
    transitions: bool = False  # post every chunk transition to /transitions
    max_episode_steps: int | None = None
    timeout: float = 10.0
    wire: str = "msgpack"
    out: str | None = None  # JSON report path

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.wire not in ("msgpack", "json"):
            raise ValueError(f"--wire must be msgpack or json, got {self.wire!r}")


class _Recorder:
    """Collects one episode's chunk transitions; ids are given once the episode's seed is known."""

    def __init__(self) -> None:
        self.rows: list[ChunkTransition] = []
        self.last: ActResult | None = None

    def add(self, obs: dict, chunk: np.ndarray, res) -> None:
        assert self.last is not None
        self.rows.append(ChunkTransition(
            obs=obs["state"][0], next_obs=res.obs["state"][0], action=chunk[0], rewards=res.rewards[0],
            steps=int(res.steps[0]), done=bool(res.terminated[0]), truncated=bool(res.truncated[0]),
            latent=self.last.latent, latent_index=int(self.last.latent_index),
            policy_version=self.last.policy_version, transition_id="",
        ))  # fmt: skip

    def batch(self, episode_seed: int) -> dict:
        ids = [f"client-demo/seed{episode_seed}/chunk{k}" for k in range(len(self.rows))]
        return transitions_batch([replace(r, transition_id=i) for r, i in zip(self.rows, ids, strict=True)])


def run_client_demo(cfg: ClientDemoConfig) -> dict:
    with stop_on_signals():
        return _run(cfg)


def _run(cfg: ClientDemoConfig) -> dict:
    from structrl.envs.maniskill import EnvSpec
    from structrl.evaluation import evaluate, per_chunk_seeds

    client = PolicyClient(cfg.url, token=os.environ.get("STRUCTRL_API_TOKEN"), timeout=cfg.timeout, wire=cfg.wire)
    info = client.policy()
    spec = EnvSpec(task=info["task"], control_mode=info["control_mode"], max_episode_steps=cfg.max_episode_steps,
                   backend="cpu")  # fmt: skip
    recorder = _Recorder()
    ingested = {"accepted": 0, "duplicates": 0}
    seeds = [cfg.seed + i for i in range(cfg.episodes)]

    def act(obs: dict, seed: int) -> np.ndarray:
        recorder.last = client.act(obs["state"][0], explore=cfg.explore, seed=seed)
        return recorder.last.action[None]

    def on_episode(result) -> None:
        if cfg.transitions and recorder.rows:
            reply = client.send_transitions(recorder.batch(result.seed))
            ingested["accepted"] += reply["accepted"]
            ingested["duplicates"] += reply["duplicates"]
        recorder.rows = []
        print(f"episode seed {result.seed}: success {result.success_at_end}, {result.steps} steps", flush=True)

    try:
        report = evaluate(per_chunk_seeds(act), spec, seeds, on_episode=on_episode,
                          on_chunk=recorder.add if cfg.transitions else None)  # fmt: skip
    finally:
        client.close()
    result = {**report.to_dict(), "server": cfg.url, "policy_version": info["version"], "transitions": ingested}
    if cfg.out:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.out).write_text(json.dumps(result, indent=2))
    print(f"{spec.task} through {cfg.url}: success at end {report.success_at_end:.1%} over {report.num_episodes} "
          f"episodes" + (f"; transitions accepted {ingested['accepted']}" if cfg.transitions else ""))  # fmt: skip
    return result
