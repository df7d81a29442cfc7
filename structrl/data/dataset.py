"""Load ManiSkill trajectory files and cut them into (observation, C-step action chunk) pairs.

Reads both the files `structrl demos` writes and ManiSkill's own state-observation trajectory
files (`traj_<i>/obs`, `traj_<i>/actions`). Chunks that run past an episode's end are padded by
repeating the last action, and a mask marks the padded positions so losses can ignore them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from structrl.data.io import sha256_file
from structrl.data.normalize import NormStats


class DemoFileError(ValueError):
    """A demonstration file or directory is missing, corrupt or truncated."""


@dataclass
class Trajectory:
    obs: np.ndarray  # [L+1, S] (or [L, S]; only the first L are used)
    actions: np.ndarray  # [L, D]
    success: np.ndarray | None = None


@dataclass
class DemoSet:
    trajectories: list[Trajectory]
    stats: NormStats
    meta: dict

    @property
    def task(self) -> str | None:
        return self.meta.get("env_info", {}).get("env_id")

    @property
    def control_mode(self) -> str | None:
        return self.meta.get("env_info", {}).get("env_kwargs", {}).get("control_mode")

    @property
    def num_steps(self) -> int:
        return sum(len(t.actions) for t in self.trajectories)


def _resolve(path: Path) -> tuple[Path, Path | None]:
    """(h5 file, directory holding our manifest or None)."""
    if path.is_dir():
        h5 = path / "trajectory.h5"
        if not (path / "manifest.json").exists():
            raise DemoFileError(f"{path} has no manifest.json: an interrupted or foreign demo directory")
        return h5, path
    if path.suffix != ".h5":
        raise DemoFileError(f"{path}: expected a demo directory or a ManiSkill .h5 trajectory file")
    return path, None


def load_demos(path: str | Path, *, max_trajectories: int | None = None) -> DemoSet:
    """Load a demo directory (verified against its manifest) or a ManiSkill .h5 file."""
    import h5py

    path = Path(path)
    if not path.exists():
        raise DemoFileError(f"demonstrations not found: {path}")
    h5_path, directory = _resolve(path)
    if directory is not None:
        manifest = json.loads((directory / "manifest.json").read_text())
        for name, digest in manifest.get("sha256", {}).items():
            f = directory / name
            if not f.exists():
                raise DemoFileError(f"{f} is missing")
            if sha256_file(f) != digest:
                raise DemoFileError(f"{f} does not match its manifest checksum (corrupt or truncated)")
    json_path = h5_path.with_suffix(".json")
    meta = json.loads(json_path.read_text()) if json_path.exists() else {}
    try:
        with h5py.File(h5_path, "r") as f:
            keys = sorted((k for k in f if k.startswith("traj_")), key=lambda k: int(k.split("_")[1]))
            if max_trajectories is not None:
                keys = keys[:max_trajectories]
            trajs = []
            for k in keys:
                g = f[k]
                if "obs" not in g or "actions" not in g:
                    raise DemoFileError(f"{h5_path}:{k} lacks obs or actions")
                if isinstance(g["obs"], h5py.Group):
                    raise DemoFileError(
                        f"{h5_path}:{k}/obs is a dict observation; replay the file with -o state first"
                    )
                obs, actions = np.asarray(g["obs"], np.float32), np.asarray(g["actions"], np.float32)
                if len(obs) < len(actions) or actions.ndim != 2 or obs.ndim != 2:
                    raise DemoFileError(f"{h5_path}:{k} has inconsistent shapes {obs.shape} / {actions.shape}")
                success = np.asarray(g["success"], bool) if "success" in g else None
                trajs.append(Trajectory(obs=obs, actions=actions, success=success))
    except OSError as e:
        raise DemoFileError(f"{h5_path} cannot be read as HDF5 ({e}): corrupt or truncated") from None
    if not trajs:
        raise DemoFileError(f"{h5_path} holds no trajectories")
    stats_path = h5_path.parent / "stats.json"
    if directory is not None and stats_path.exists():
        stats = NormStats.load(stats_path)
    else:
        stats = NormStats.fit(np.concatenate([t.obs[: len(t.actions)] for t in trajs]),
                              np.concatenate([t.actions for t in trajs]))
    return DemoSet(trajectories=trajs, stats=stats, meta=meta)


@dataclass
class ChunkBatch:
    obs: np.ndarray  # [N, S] normalised
    chunks: np.ndarray  # [N, C, D] normalised actions
    pad_mask: np.ndarray  # [N, C] True where the position is padding past the episode end


def chunk_pairs(trajectories: list[Trajectory], chunk_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (obs_t, actions[t:t+C]) pair; past the end, the last action repeats (masked)."""
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    obs, chunks, masks = [], [], []
    offsets = np.arange(chunk_size)
    for traj in trajectories:
        n = len(traj.actions)
        idx = np.arange(n)[:, None] + offsets[None]  # [n, C]
        masks.append(idx >= n)
        chunks.append(traj.actions[np.minimum(idx, n - 1)])
        obs.append(traj.obs[:n])
    return np.concatenate(obs), np.concatenate(chunks), np.concatenate(masks)


def make_chunk_batch(demos: DemoSet, chunk_size: int) -> ChunkBatch:
    obs, chunks, mask = chunk_pairs(demos.trajectories, chunk_size)
    if obs.shape[-1] != demos.stats.obs_dim or chunks.shape[-1] != demos.stats.action_dim:
        raise DemoFileError("demonstration shapes do not match their normalisation statistics")
    return ChunkBatch(
        obs=demos.stats.normalize_obs(obs),
        chunks=demos.stats.normalize_action(chunks),
        pad_mask=mask,
    )
