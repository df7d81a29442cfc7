"""Evaluation videos: a frame per control step at the control frequency, chunk boundaries and
success marked on the frames, and the grid of the recorded episodes."""

from __future__ import annotations

import numpy as np

from structrl.envs import EnvSpec
from structrl.evaluation import CHUNK_BOUNDARY_RGB, MARK_PX, SUCCESS_RGB, evaluate

# PushCube-v1's SimConfig: sim_freq 100 Hz, 5 physics steps per control step.
PUSHCUBE_CONTROL_HZ = 20.0
CHUNK = 5


def _near(pixels: np.ndarray, rgb: tuple[int, int, int], tol: float = 40.0) -> bool:
    return bool(np.abs(pixels.reshape(-1, 3).mean(0) - np.asarray(rgb)).max() < tol)


def test_video_has_a_frame_per_control_step_at_the_control_frequency(tmp_path, pushcube_demos):
    """A demo replayed on its own seed (succeeds, ends early) and a still policy on the next seed
    (runs to the horizon): each video has as many frames as its episode has control steps, plays at
    the task's control frequency, marks every chunk's first step and the success; the grid is as long
    as the longer episode, the two side by side."""
    import json

    import imageio.v3 as iio

    from structrl.data import load_demos

    demo = load_demos(pushcube_demos).trajectories[0]
    seed = json.loads((pushcube_demos / "trajectory.json").read_text())["episodes"][0]["reset_kwargs"]["seed"]
    episode = {"i": 0, "t": 0}

    def act(obs, gen):
        if episode["i"] > 0:
            return np.zeros((1, CHUNK, 7), np.float32)
        chunk = demo.actions[episode["t"] : episode["t"] + CHUNK]
        episode["t"] += CHUNK
        if len(chunk) < CHUNK:
            chunk = np.concatenate([chunk, np.zeros((CHUNK - len(chunk), 7), np.float32)])
        return chunk[None]

    def on_episode(_):
        episode["i"] += 1

    horizon = len(demo.actions) + 2 * CHUNK + 1  # room for the replay to succeed; not a multiple of CHUNK
    spec = EnvSpec(task="PushCube-v1", backend="cpu", max_episode_steps=horizon)
    report = evaluate(act, spec, [seed, seed + 1], video_dir=tmp_path, num_videos=2, on_episode=on_episode)
    replayed, still = report.episodes
    assert replayed.success_at_end and replayed.steps < horizon  # ended at success, before the horizon
    assert still.steps == horizon and not still.success_once  # its last chunk cut short by the horizon
    assert report.video_fps == PUSHCUBE_CONTROL_HZ and len(report.videos) == 2

    for path, ep in zip(report.videos, report.episodes, strict=True):
        frames = iio.imread(path)
        assert len(frames) == ep.steps
        assert iio.immeta(path)["fps"] == PUSHCUBE_CONTROL_HZ
        bar = frames[:, :MARK_PX, 2 * MARK_PX : -2 * MARK_PX]  # the top rows, inside any success border
        starts = [t for t in range(ep.steps) if _near(bar[t], CHUNK_BOUNDARY_RGB)]
        assert starts == list(range(0, ep.steps, CHUNK))
    frames = iio.imread(report.videos[0])
    side = frames[:, MARK_PX * 2 : -MARK_PX * 2, :MARK_PX]  # the left border
    success_frames = [t for t in range(len(frames)) if _near(side[t], SUCCESS_RGB)]
    assert success_frames and success_frames[-1] == len(frames) - 1 and 0 not in success_frames

    grid = iio.imread(report.grid_video)
    single = iio.imread(report.videos[1])
    assert len(grid) == max(replayed.steps, still.steps)
    assert grid.shape[1:] == (single.shape[1], 2 * single.shape[2], 3)
    assert iio.immeta(report.grid_video)["fps"] == PUSHCUBE_CONTROL_HZ
