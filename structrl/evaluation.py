"""Evaluate a policy on fixed seeds: success at the episode's end and success at any step."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from structrl.envs.maniskill import ChunkedEnv, ChunkResult, EnvSpec

# A policy maps a numpy observation dict and a per-episode torch generator to a [1, C, D] chunk.
ActFn = Callable[[dict[str, np.ndarray], torch.Generator], np.ndarray]
# Called after every chunk with (observation before, executed chunk, the env's ChunkResult).
ChunkFn = Callable[[dict[str, np.ndarray], np.ndarray, ChunkResult], None]


def per_chunk_seeds(act: Callable[[dict[str, np.ndarray], int], np.ndarray]) -> ActFn:
    """An ActFn that hands `act` one integer seed per chunk, drawn from the episode's generator.

    A policy behind an API takes seeds, not generators: wrapping the in-process policy and the
    remote one the same way gives both the same noise, chunk by chunk.
    """
    return lambda obs, gen: act(obs, int(torch.randint(0, 2**62, (1,), generator=gen)))


@dataclass
class EpisodeResult:
    seed: int
    success_at_end: bool
    success_once: bool
    steps: int
    reward: float


@dataclass
class EvalReport:
    task: str
    num_episodes: int
    success_at_end: float
    success_once: float
    mean_reward: float
    mean_length: float
    env_steps: int
    seconds: float
    env_steps_per_second: float
    policy_seconds: float
    episodes: list[EpisodeResult] = field(default_factory=list)
    videos: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def run_episode(
    env: ChunkedEnv,
    act: ActFn,
    seed: int,
    *,
    frames: list[np.ndarray] | None = None,
    on_chunk: ChunkFn | None = None,
) -> tuple[EpisodeResult, float]:
    """One episode from reset(seed) to termination or truncation; returns (result, policy seconds)."""
    obs = env.reset(seed)
    gen = torch.Generator().manual_seed(seed)
    success_once = False
    success = False
    steps = 0
    reward = 0.0
    policy_s = 0.0
    if frames is not None:
        frames.append(env.render())
    while True:
        t0 = time.perf_counter()
        chunk = act(obs, gen)
        policy_s += time.perf_counter() - t0
        res = env.step_chunk(chunk)
        if on_chunk is not None:
            on_chunk(obs, chunk, res)
        obs = res.obs
        steps += int(res.steps[0])
        reward += float(res.reward[0])
        success = bool(res.success[0])
        success_once |= bool(res.success_once[0])
        if frames is not None:
            frames.append(env.render())
        if res.done[0]:
            break
    return EpisodeResult(seed, success, success_once, steps, reward), policy_s


def evaluate(
    act: ActFn,
    spec: EnvSpec,
    seeds: list[int],
    *,
    video_dir: str | Path | None = None,
    num_videos: int = 0,
    on_episode: Callable[[EpisodeResult], None] | None = None,
    on_chunk: ChunkFn | None = None,
) -> EvalReport:
    """Run one episode per seed. Videos of the first `num_videos` episodes are rendered
    through the env's render camera (Vulkan / lavapipe on a CPU machine)."""
    render = video_dir is not None and num_videos > 0
    results: list[EpisodeResult] = []
    videos: list[str] = []
    policy_s = 0.0
    start = time.perf_counter()
    with ChunkedEnv(spec, render=render) as env:
        for i, seed in enumerate(seeds):
            frames: list[np.ndarray] | None = [] if render and i < num_videos else None
            res, p = run_episode(env, act, seed, frames=frames, on_chunk=on_chunk)
            policy_s += p
            results.append(res)
            if frames:
                videos.append(str(_write_video(Path(video_dir), f"{spec.task}_seed{seed}.mp4", frames)))
            if on_episode is not None:
                on_episode(res)
    seconds = time.perf_counter() - start
    env_steps = sum(r.steps for r in results)
    return EvalReport(
        task=spec.task,
        num_episodes=len(results),
        success_at_end=float(np.mean([r.success_at_end for r in results])),
        success_once=float(np.mean([r.success_once for r in results])),
        mean_reward=float(np.mean([r.reward for r in results])),
        mean_length=float(np.mean([r.steps for r in results])),
        env_steps=env_steps,
        seconds=seconds,
        env_steps_per_second=env_steps / seconds,
        policy_seconds=policy_s,
        episodes=results,
        videos=videos,
    )


def _write_video(directory: Path, name: str, frames: list[np.ndarray]) -> Path:
    import imageio.v2 as imageio

    directory.mkdir(parents=True, exist_ok=True)
    path = directory / name
    imageio.mimsave(path, frames, fps=20)
    return path
