"""Load ManiSkill trajectory files and cut them into (observation, C-step action chunk) pairs.

Reads both the files `structrl demos` writes and ManiSkill's own state-observation trajectory
files (`traj_<i>/obs`, `traj_<i>/actions`). Chunks that run past an episode's end are padded by
repeating the last action, and a mask marks the padded positions so losses can ignore them.

Demos that record cameras (`structrl demos --cameras ...`) also hold each camera's frames
(`traj_<i>/obs_images/<camera>`, uint8 [L+1, H, W, 3]) and name the cameras, the image size and
the task's instruction in `trajectory.json`; a pair then carries the frames of its step and its
task's instruction as the prompt, the (state, images by camera, prompt, action chunk) sample a
VLA trains on. `ChunkBatch.concatenate` joins several tasks' pairs (multi-task SFT), each task
normalised with its own statistics and its state zero-padded to the widest task's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from structrl.data.io import sha256_file
from structrl.data.normalize import NormStats, pad_state

IMAGES_GROUP = "obs_images"  # traj_<i>/obs_images/<camera>


class DemoFileError(ValueError):
    """A demonstration file or directory is missing, corrupt or truncated."""


@dataclass
class Trajectory:
    obs: np.ndarray  # [L+1, S] (or [L, S]; only the first L are used)
    actions: np.ndarray  # [L, D]
    success: np.ndarray | None = None
    images: dict[str, np.ndarray] | None = None  # camera -> uint8 [L+1, H, W, 3] (or [L, ...])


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

    @property
    def cameras(self) -> tuple[str, ...]:
        """The cameras whose frames the demos record, in their recorded order (() : none)."""
        return tuple(self.meta.get("env_info", {}).get("cameras", ()))

    @property
    def image_size(self) -> int | None:
        """The side of the recorded square frames (None: no frames)."""
        return self.meta.get("env_info", {}).get("image_size") if self.cameras else None

    @property
    def instruction(self) -> str | None:
        """The task instruction the demos were recorded with (`structrl.envs.instructions`)."""
        return self.meta.get("env_info", {}).get("instruction")

    @property
    def has_images(self) -> bool:
        """Whether every trajectory carries the frames of every recorded camera."""
        return bool(self.cameras) and all(t.images is not None for t in self.trajectories)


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


def load_demos(path: str | Path, *, max_trajectories: int | None = None, images: bool = True) -> DemoSet:
    """Load a demo directory (verified against its manifest) or a ManiSkill .h5 file; with
    `images` (the default), the frames of the cameras the demos record are read too (the frames
    are decompressed into memory: a state policy passes images=False)."""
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
    cameras = tuple(meta.get("env_info", {}).get("cameras", ()))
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
                frames = _read_frames(g, cameras, len(actions), f"{h5_path}:{k}") if images and cameras else None
                trajs.append(Trajectory(obs=obs, actions=actions, success=success, images=frames))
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


def _read_frames(group, cameras: tuple[str, ...], steps: int, where: str) -> dict[str, np.ndarray]:
    """Every recorded camera's frames of one trajectory, uint8 [>= steps, H, W, 3]."""
    recorded = sorted(group[IMAGES_GROUP]) if IMAGES_GROUP in group else []
    if sorted(cameras) != recorded:
        raise DemoFileError(f"{where}/{IMAGES_GROUP} holds cameras {recorded}, trajectory.json names {list(cameras)}")
    frames = {}
    for camera in cameras:
        x = group[f"{IMAGES_GROUP}/{camera}"]
        if x.dtype != np.uint8 or x.ndim != 4 or x.shape[-1] != 3 or len(x) < steps:
            raise DemoFileError(f"{where}/{IMAGES_GROUP}/{camera} must be uint8 [>= {steps}, H, W, 3], "
                                f"got {x.dtype} {list(x.shape)}")  # fmt: skip
        frames[camera] = np.asarray(x)
    return frames


@dataclass
class ChunkBatch:
    obs: np.ndarray  # [N, S] normalised
    chunks: np.ndarray  # [N, C, D] normalised actions
    pad_mask: np.ndarray  # [N, C] True where the position is padding past the episode end
    images: dict[str, np.ndarray] | None = None  # camera -> uint8 [N, H, W, 3], the frames of each pair's step
    prompts: np.ndarray | None = None  # [N] str: the instruction of each pair's task

    def __len__(self) -> int:
        return len(self.obs)

    @classmethod
    def concatenate(cls, batches: list[ChunkBatch]) -> ChunkBatch:
        """The pairs of several batches (of several tasks) in one; their states must have one
        width (`make_chunk_batch(state_dim=...)` pads them), their chunks one shape, and all or
        none carry images (of the same cameras) and prompts."""
        if not batches:
            raise ValueError("no chunk batches to concatenate")
        first = batches[0]
        for b in batches[1:]:
            if b.obs.shape[1:] != first.obs.shape[1:] or b.chunks.shape[1:] != first.chunks.shape[1:]:
                raise ValueError(f"chunk batches of different widths: states {b.obs.shape[1:]} / "
                                 f"{first.obs.shape[1:]}, chunks {b.chunks.shape[1:]} / "
                                 f"{first.chunks.shape[1:]}")  # fmt: skip
            if (b.images is None) != (first.images is None) or (b.images and set(b.images) != set(first.images)):
                raise ValueError("chunk batches with different cameras cannot be concatenated")
            if (b.prompts is None) != (first.prompts is None):
                raise ValueError("chunk batches with and without prompts cannot be concatenated")
        images = None
        if first.images is not None:
            images = {c: np.concatenate([b.images[c] for b in batches]) for c in first.images}
        return cls(
            obs=np.concatenate([b.obs for b in batches]),
            chunks=np.concatenate([b.chunks for b in batches]),
            pad_mask=np.concatenate([b.pad_mask for b in batches]),
            images=images,
            prompts=None if first.prompts is None else np.concatenate([b.prompts for b in batches]),
        )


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


def make_chunk_batch(demos: DemoSet, chunk_size: int, *, state_dim: int | None = None) -> ChunkBatch:
    """Every pair of `demos`, normalised with `demos.stats`; with the frames of each pair's step
    when the demos carry images, and their instruction as each pair's prompt when they name one.
    `state_dim` (>= the demos' width) zero-pads the normalised state, for multi-task SFT."""
    obs, chunks, mask = chunk_pairs(demos.trajectories, chunk_size)
    if obs.shape[-1] != demos.stats.obs_dim or chunks.shape[-1] != demos.stats.action_dim:
        raise DemoFileError("demonstration shapes do not match their normalisation statistics")
    images = None
    if demos.has_images:
        images = {c: np.concatenate([t.images[c][: len(t.actions)] for t in demos.trajectories])
                  for c in demos.cameras}  # fmt: skip
    prompts = None if demos.instruction is None else np.full(len(obs), demos.instruction)
    state = demos.stats.normalize_obs(obs)
    return ChunkBatch(
        obs=state if state_dim is None else pad_state(state, state_dim),
        chunks=demos.stats.normalize_action(chunks),
        pad_mask=mask,
        images=images,
        prompts=prompts,
    )
