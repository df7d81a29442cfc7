"""Evaluate a policy on fixed seeds: success at the episode's end and success at any step.

Videos hold one frame per control step, written at the task's control frequency (ManiSkill's
`control_freq`, `sim_freq / sim_steps_per_control`), so they play in real time; each frame is
marked with its chunk and its step in the chunk, a bar on the first step of every chunk (the
chunk boundary) and a green border while the task reports success. Frames are rendered only
while a video is being recorded.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from structrl.envs.maniskill import ChunkedEnv, ChunkResult, EnvSpec

# Frame marks (RGB): the bar on a chunk's first step, the border while the task reports success.
CHUNK_BOUNDARY_RGB = (255, 140, 0)
SUCCESS_RGB = (0, 200, 60)
MARK_PX = 6  # bar height and border width, in pixels of the rendered frame
GRID_MAX_WIDTH = 1536  # tiles of the grid video shrink so that the grid stays this wide at most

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
    videos: list[str] = field(default_factory=list)  # one MP4 per recorded episode, in seed order
    grid_video: str | None = None  # the recorded episodes side by side in one MP4
    video_fps: float | None = None  # the task's control frequency, the videos' frame rate

    def to_dict(self) -> dict:
        return asdict(self)


def run_episode(
    env: ChunkedEnv,
    act: ActFn,
    seed: int,
    *,
    video: EpisodeVideo | None = None,
    on_chunk: ChunkFn | None = None,
) -> tuple[EpisodeResult, float]:
    """One episode from reset(seed) to termination or truncation; returns (result, policy seconds).

    With `video`, `env` must be a `RenderingEnv`: every control step's frame goes into the video.
    """
    if video is not None and not isinstance(env, RenderingEnv):
        raise TypeError("recording a video needs a RenderingEnv, which renders every control step")
    obs = env.reset(seed)
    gen = torch.Generator().manual_seed(seed)
    success_once = False
    success = False
    steps = 0
    reward = 0.0
    policy_s = 0.0
    if video is not None:
        env.video = video
    try:
        while True:
            t0 = time.perf_counter()
            chunk = act(obs, gen)
            policy_s += time.perf_counter() - t0
            if video is not None:
                video.start_chunk(np.shape(chunk)[-2])
            res = env.step_chunk(chunk)
            if on_chunk is not None:
                on_chunk(obs, chunk, res)
            obs = res.obs
            steps += int(res.steps[0])
            reward += float(res.reward[0])
            success = bool(res.success[0])
            success_once |= bool(res.success_once[0])
            if res.done[0]:
                break
    finally:
        if video is not None:
            env.video = None
            video.close()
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
    through the env's render camera (Vulkan / lavapipe on a CPU machine), one MP4 per episode
    and, for more than one, a grid of them (`<task>_grid.mp4`)."""
    render = video_dir is not None and num_videos > 0
    results: list[EpisodeResult] = []
    videos: list[str] = []
    fps: float | None = None
    policy_s = 0.0
    start = time.perf_counter()
    with RenderingEnv(spec) if render else ChunkedEnv(spec) as env:
        if render:
            fps = control_freq(env)
        for i, seed in enumerate(seeds):
            video = None
            if render and i < num_videos:
                video = EpisodeVideo(Path(video_dir) / f"{spec.task}_seed{seed}.mp4", fps=fps)
            res, p = run_episode(env, act, seed, video=video, on_chunk=on_chunk)
            policy_s += p
            results.append(res)
            if video is not None and video.frames:
                videos.append(str(video.path))
            if on_episode is not None:
                on_episode(res)
    grid = None
    if len(videos) > 1:
        grid = str(write_grid([Path(v) for v in videos], Path(video_dir) / f"{spec.task}_grid.mp4", fps=fps))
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
        grid_video=grid,
        video_fps=fps if videos else None,
    )


def control_freq(env: ChunkedEnv) -> float:
    """Control steps per simulated second: ManiSkill's sim_freq / sim_steps_per_control."""
    return float(env.sim.control_freq)


class RenderingEnv(ChunkedEnv):
    """A ChunkedEnv (created with rendering) that hands every control step's frame to `video`.

    `step` and `step_chunk` execute every action through `_advance` (which leaves the policy's
    observation out), so overriding it sees each control step of a chunk, the last one before an
    early stop included, and nothing else.
    """

    def __init__(self, spec: EnvSpec) -> None:
        super().__init__(spec, render=True)
        self.video: EpisodeVideo | None = None

    def _advance(self, action: np.ndarray):
        out = super()._advance(action)
        if self.video is not None:
            self.video.add(self.render(), success=bool(out[3][0]))
        return out


class EpisodeVideo:
    """One episode's MP4, written as its frames arrive (an episode is never held in memory)."""

    def __init__(self, path: Path, *, fps: float) -> None:
        self.path = path
        self.fps = fps
        self.frames = 0
        self._writer = None
        self._chunk = -1
        self._chunk_len = 0
        self._in_chunk = 0

    def start_chunk(self, length: int) -> None:
        """The next frames are the steps of a new chunk of `length` actions."""
        self._chunk += 1
        self._chunk_len = length
        self._in_chunk = 0

    def add(self, frame: np.ndarray, *, success: bool) -> None:
        """The frame [H, W, 3] after one control step, and whether the task reports success there."""
        if self._writer is None:
            import imageio.v2 as imageio

            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = imageio.get_writer(self.path, fps=self.fps)
        label = f"chunk {self._chunk}  step {self._in_chunk + 1}/{self._chunk_len}  t={self.frames}"
        if success:
            label += "  success"
        self._writer.append_data(mark_frame(frame, chunk_start=self._in_chunk == 0, success=success, label=label))
        self.frames += 1
        self._in_chunk += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def mark_frame(frame: np.ndarray, *, chunk_start: bool, success: bool, label: str) -> np.ndarray:
    """A copy of `frame` [H, W, 3] uint8 with the marks: a bar along the top on a chunk's first
    step, a border while the task reports success, and `label` along the bottom."""
    from PIL import Image, ImageDraw, ImageFont

    out = np.array(frame, dtype=np.uint8, copy=True)
    h, w = out.shape[:2]
    if success:
        out[:MARK_PX], out[-MARK_PX:] = SUCCESS_RGB, SUCCESS_RGB
        out[:, :MARK_PX], out[:, -MARK_PX:] = SUCCESS_RGB, SUCCESS_RGB
    if chunk_start:
        out[:MARK_PX, MARK_PX : w - MARK_PX] = CHUNK_BOUNDARY_RGB
    image = Image.fromarray(out)
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default(size=max(10, h // 28))
    left, top, right, bottom = draw.textbbox((0, 0), label, font=font)
    x, y = MARK_PX + 4, h - MARK_PX - 4 - (bottom - top)
    draw.rectangle((x - 2, y - 2, x + right - left + 2, y + bottom - top + 2), fill=(0, 0, 0))
    draw.text((x - left, y - top), label, fill=(255, 255, 255), font=font)
    return np.asarray(image)


def write_grid(paths: list[Path], out: Path, *, fps: float) -> Path:
    """The videos at `paths` tiled row by row into one MP4 as long as the longest; an episode that
    has ended holds its last frame. Read back frame by frame, so no episode is held in memory."""
    import imageio.v2 as imageio
    from PIL import Image

    cols = int(np.ceil(np.sqrt(len(paths))))
    rows = int(np.ceil(len(paths) / cols))
    readers = [imageio.get_reader(p) for p in paths]
    last: list[np.ndarray | None] = [None] * len(paths)
    writer = None
    try:
        while True:
            live = False
            for i, r in enumerate(readers):
                try:
                    last[i] = r.get_next_data()
                    live = True
                except (IndexError, StopIteration):
                    pass
            if not live:
                break
            h, w = next(f for f in last if f is not None).shape[:2]
            tw = min(w, GRID_MAX_WIDTH // cols) // 16 * 16  # H.264 wants sizes in 16-pixel blocks
            th = round(h * tw / w) // 16 * 16
            grid = np.zeros((rows * th, cols * tw, 3), np.uint8)
            for i, f in enumerate(last):
                if f is None:
                    continue
                tile = f if (f.shape[0], f.shape[1]) == (th, tw) else np.asarray(Image.fromarray(f).resize((tw, th)))
                r, c = divmod(i, cols)
                grid[r * th : (r + 1) * th, c * tw : (c + 1) * tw] = tile
            if writer is None:
                writer = imageio.get_writer(out, fps=fps)
            writer.append_data(grid)
    finally:
        for r in readers:
            r.close()
        if writer is not None:
            writer.close()
    return out
