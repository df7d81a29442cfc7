"""The on-policy unit of data: a `Segment` of T consecutive chunk steps of one env.

A rollout worker collects segments (`structrl.rollout.SegmentCollector`), sends each as
`Segment.to_arrays()` (named numpy arrays, packed as msgpack with raw buffers: never pickled),
and the learner reads them back with `Segment.from_arrays()` and stacks a batch of them
(`SegmentBatch.stack`) for one PPO update. Per segment:
  obs [T+1, S]          normalised state at each chunk start, plus the one after the last chunk
  final_obs [T, S]      the normalised observation that ended an episode (0 elsewhere): the
                        bootstrap state of a truncated episode
  reward, done, truncated, success [T]
  sampled               the exploration's record of each chunk (`Sampled`, [T, ...] tensors), so
                        the learner can score the chunks under the current policy
  episodes              the episodes that ended inside the segment (`EpisodeStats`)
  env_steps             env steps the segment took (a chunk cut short by an episode end counts
                        the steps it executed)
  weight_latency        publish-to-rollout latencies (s) the worker measured since its last segment
A VLA's segment also carries what its `encode` reads besides the state:
  images                {camera: uint8 [T+1, H, W, 3]}: each camera's frame at every chunk start,
                        plus the one after the last chunk (the frames beside `obs`)
  final_images          {camera: uint8 [E, H, W, 3]}: the frames of `final_obs` at the E chunks
                        that ended an episode (done | truncated), in chunk order (only those, so a
                        segment without an episode end carries none)
  prompt                the task instruction: one string, since a segment is one env of one task
On the wire (`to_arrays`) they are `images/<camera>`, `final_images/<camera>` and `prompt` (its
UTF-8 bytes as uint8 [L]); the rollout queue may store the frames as lossless image files.
Episodes continue across segments: `done`/`truncated` mark where one ended.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from structrl.exploration import Sampled
from structrl.models.base import Observation
from structrl.vla_fields import CAMERA_NAME, prompt_text, prompt_utf8

# names of the arrays on the wire
SAMPLED_PREFIX = "sampled."
IMAGES_PREFIX = "images/"
FINAL_IMAGES_PREFIX = "final_images/"
PROMPT = "prompt"
_TRANSITIONS = ("obs", "final_obs", "reward", "done", "truncated", "success")
_EPISODES = {"ep_return": np.float32, "ep_success": bool, "ep_length": np.int64}


class SegmentError(ValueError):
    """Arrays that are not a segment: a field missing, unknown or of the wrong length."""


@dataclass
class EpisodeStats:
    """The episodes that ended inside a segment: return, success (at any step) and length of each."""

    returns: list[float] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)


@dataclass(frozen=True, eq=False)
class Segment:
    """T chunk transitions of one env (see the module docstring for each field)."""

    obs: np.ndarray  # [T+1, S] float32
    final_obs: np.ndarray  # [T, S] float32
    reward: np.ndarray  # [T] float32
    done: np.ndarray  # [T] bool: the episode terminated after this chunk
    truncated: np.ndarray  # [T] bool: the episode hit its time limit after this chunk (not terminated)
    success: np.ndarray  # [T] bool: the task was solved at some step of this chunk
    sampled: Sampled  # [T, ...] CPU tensors
    episodes: EpisodeStats = field(default_factory=EpisodeStats)
    env_steps: int = 0
    weight_latency: tuple[float, ...] = ()
    images: Mapping[str, np.ndarray] = field(default_factory=dict)  # camera -> uint8 [T+1, H, W, 3]
    final_images: Mapping[str, np.ndarray] = field(default_factory=dict)  # camera -> uint8 [E, H, W, 3]
    prompt: str | None = None

    def __post_init__(self) -> None:
        t = self.chunks
        want = {"obs": (t + 1,), "final_obs": (t,), "done": (t,), "truncated": (t,), "success": (t,)}
        for name, lead in want.items():
            shape = np.shape(getattr(self, name))
            if shape[:1] != lead:
                raise SegmentError(f"segment field {name!r}: shape {list(shape)}, expected leading {list(lead)}")
        if np.shape(self.obs)[1:] != np.shape(self.final_obs)[1:]:
            raise SegmentError(f"obs {list(np.shape(self.obs))} and final_obs {list(np.shape(self.final_obs))} differ")
        for name, tensor in self.sampled.tensors().items():
            if tensor.shape[:1] != (t,):
                raise SegmentError(f"segment field sampled.{name}: shape {list(tensor.shape)}, expected leading [{t}]")
        self._check_images()
        if self.prompt is not None and not isinstance(self.prompt, str):
            raise SegmentError(f"segment field {PROMPT!r}: expected a string, got {type(self.prompt).__name__}")

    def _check_images(self) -> None:
        if set(self.final_images) != set(self.images):
            raise SegmentError(f"segment field final_images: cameras {sorted(self.final_images)}, but images has "
                               f"{sorted(self.images)}")  # fmt: skip
        ended = int(np.count_nonzero(np.asarray(self.done) | np.asarray(self.truncated)))
        for prefix, frames, lead in ((IMAGES_PREFIX, self.images, self.chunks + 1),
                                     (FINAL_IMAGES_PREFIX, self.final_images, ended)):  # fmt: skip
            for camera, x in frames.items():
                name = f"{prefix}{camera}"
                if not isinstance(camera, str) or not CAMERA_NAME.fullmatch(camera):
                    raise SegmentError(f"segment field {name!r}: not a camera name (letters, digits, _ . -)")
                shape, dtype = list(np.shape(x)), getattr(x, "dtype", None)
                if dtype != np.uint8 or len(shape) != 4 or shape[0] != lead or shape[-1] != 3:
                    raise SegmentError(f"segment field {name!r}: {dtype} {shape}, expected uint8 [{lead}, H, W, 3]")
                frame = list(np.shape(self.images[camera]))[1:]
                if shape[1:] != frame:
                    raise SegmentError(f"segment field {name!r}: frames {shape[1:]}, but {IMAGES_PREFIX}{camera} "
                                       f"has {frame}")  # fmt: skip

    @property
    def chunks(self) -> int:
        """T, the chunk steps in this segment."""
        return int(np.shape(self.reward)[0])

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Named numpy arrays for the wire (`Segment.from_arrays` reads them back)."""
        out = {name: np.asarray(getattr(self, name)) for name in _TRANSITIONS}
        out.update({SAMPLED_PREFIX + k: v.detach().cpu().numpy() for k, v in self.sampled.tensors().items()})
        ep = self.episodes
        for (name, dtype), values in zip(_EPISODES.items(), (ep.returns, ep.successes, ep.lengths), strict=True):
            out[name] = np.asarray(values, dtype)
        out["env_steps"] = np.asarray(self.env_steps, np.int64)
        out["weight_latency"] = np.asarray(self.weight_latency, np.float64)
        out.update({IMAGES_PREFIX + c: np.asarray(x) for c, x in self.images.items()})
        out.update({FINAL_IMAGES_PREFIX + c: np.asarray(x) for c, x in self.final_images.items()})
        if self.prompt is not None:
            out[PROMPT] = np.frombuffer(prompt_utf8(self.prompt), np.uint8)
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> Segment:
        """The segment `to_arrays` wrote; SegmentError when a field is missing or unknown."""
        known = {*_TRANSITIONS, *_EPISODES, "env_steps", "weight_latency"}
        missing = sorted(known - set(arrays))
        prefixes = (SAMPLED_PREFIX, IMAGES_PREFIX, FINAL_IMAGES_PREFIX)
        unknown = sorted(k for k in arrays if k not in known and k != PROMPT and not k.startswith(prefixes))
        if missing or unknown:
            raise SegmentError(f"not a segment: missing fields {missing}, unknown fields {unknown}")
        tensors = {k.removeprefix(SAMPLED_PREFIX): torch.from_numpy(np.asarray(v))
                   for k, v in arrays.items() if k.startswith(SAMPLED_PREFIX)}  # fmt: skip
        try:
            sampled = Sampled(**tensors)
        except TypeError as e:
            raise SegmentError(f"not a segment's exploration record ({sorted(tensors)}): {e}") from None
        episodes = EpisodeStats(
            returns=[float(x) for x in arrays["ep_return"]],
            successes=[bool(x) for x in arrays["ep_success"]],
            lengths=[int(x) for x in arrays["ep_length"]],
        )

        def frames(prefix: str) -> dict[str, np.ndarray]:
            return {k.removeprefix(prefix): np.asarray(v) for k, v in arrays.items() if k.startswith(prefix)}

        return cls(
            **{name: arrays[name] for name in _TRANSITIONS}, sampled=sampled, episodes=episodes,
            env_steps=int(arrays["env_steps"]), weight_latency=tuple(float(x) for x in arrays["weight_latency"]),
            images=frames(IMAGES_PREFIX), final_images=frames(FINAL_IMAGES_PREFIX), prompt=_prompt(arrays.get(PROMPT)),
        )  # fmt: skip


def _prompt(raw: np.ndarray | None) -> str | None:
    """The prompt of its wire form (UTF-8 bytes as uint8 [L])."""
    if raw is None:
        return None
    raw = np.asarray(raw)
    if raw.dtype != np.uint8 or raw.ndim != 1:
        raise SegmentError(
            f"segment field {PROMPT!r}: {raw.dtype} {list(raw.shape)}, expected UTF-8 bytes as uint8 [L]"
        )
    try:
        return prompt_text(raw.tobytes())
    except ValueError as e:
        raise SegmentError(f"segment field {PROMPT!r}: {e}") from None


@dataclass(frozen=True, eq=False)
class SegmentBatch:
    """N segments of T chunks stacked for one update: transitions [N, T(+1), ...] on the CPU,
    the exploration record flattened to [N*T, ...] (row n*T + t is chunk t of segment n) on
    the learner's device. A VLA's batch also holds the frames by camera and each segment's
    prompt; `observation` and `final_observation` give the model input at any rows."""

    obs: torch.Tensor  # [N, T+1, S] float32
    final_obs: torch.Tensor  # [N, T, S]
    reward: torch.Tensor  # [N, T] float32
    done: torch.Tensor  # [N, T] bool
    truncated: torch.Tensor  # [N, T] bool
    sampled: Sampled  # [N*T, ...]
    images: dict[str, torch.Tensor] = field(default_factory=dict)  # camera -> uint8 [N, T+1, H, W, 3]
    # camera -> uint8 [E, H, W, 3]: the final frames of the ended chunks (done | truncated), row-major over [N, T]
    final_images: dict[str, torch.Tensor] = field(default_factory=dict)
    prompts: tuple[str, ...] | None = None  # [N]

    @classmethod
    def stack(cls, segments: Sequence[Segment], *, device: str | torch.device = "cpu") -> SegmentBatch:
        if not segments:
            raise SegmentError("cannot stack an empty list of segments")
        lengths = {s.chunks for s in segments}
        if len(lengths) > 1:
            raise SegmentError(f"segments of different lengths cannot be stacked: {sorted(lengths)} chunks")
        cameras = {tuple(sorted(s.images)) for s in segments}
        if len(cameras) > 1:
            raise SegmentError(f"segments with different cameras cannot be stacked: {sorted(cameras)}")
        for camera in segments[0].images:
            shapes = {np.shape(s.images[camera])[1:] for s in segments}
            if len(shapes) > 1:
                raise SegmentError(f"segment field {IMAGES_PREFIX}{camera}: frames of different sizes "
                                   f"{sorted(map(list, shapes))} cannot be stacked")  # fmt: skip
        prompted = {s.prompt is not None for s in segments}
        if len(prompted) > 1:
            raise SegmentError(f"segment field {PROMPT!r}: some segments have a prompt and others none")

        def stack(name: str) -> torch.Tensor:
            return torch.from_numpy(np.stack([getattr(s, name) for s in segments]))

        fields = segments[0].sampled.tensors()
        sampled = Sampled(**{f: torch.stack([getattr(s.sampled, f) for s in segments]).flatten(0, 1).to(device)
                             for f in fields})  # fmt: skip
        images = {c: torch.from_numpy(np.stack([s.images[c] for s in segments])) for c in segments[0].images}
        final_images = {c: torch.from_numpy(np.concatenate([s.final_images[c] for s in segments]))
                        for c in segments[0].images}  # fmt: skip
        prompts = tuple(s.prompt for s in segments) if prompted == {True} else None
        return cls(obs=stack("obs").float(), final_obs=stack("final_obs"), reward=stack("reward").float(),
                   done=stack("done"), truncated=stack("truncated"), sampled=sampled, images=images,
                   final_images=final_images, prompts=prompts)  # fmt: skip

    def _prompts(self, segment: torch.Tensor) -> list[str] | None:
        return None if self.prompts is None else [self.prompts[i] for i in segment.tolist()]

    def observation(self, segment: torch.Tensor, step: torch.Tensor) -> Observation:
        """The model input (CPU) at observation `step` in [0, T] of `segment`, row by row ([K] each)."""
        return Observation(state=self.obs[segment, step], images={c: x[segment, step] for c, x in self.images.items()}
                           or None, prompt=self._prompts(segment))  # fmt: skip

    def final_observation(self, rows: torch.Tensor) -> Observation:
        """The model input (CPU) of the observation that ended the episode at chunk rows [K] (flat
        n*T + t, each an ended chunk: done or truncated)."""
        t_len = self.reward.shape[1]
        ended = (self.done | self.truncated).flatten()
        if not bool(ended[rows].all()):
            raise SegmentError("final_observation of a chunk that ended no episode")
        position = (torch.cumsum(ended.long(), 0) - 1)[rows]  # each row's place among the ended chunks
        return Observation(state=self.final_obs.flatten(0, 1)[rows],
                           images={c: x[position] for c, x in self.final_images.items()} or None,
                           prompt=self._prompts(rows // t_len))  # fmt: skip


__all__ = [
    "FINAL_IMAGES_PREFIX", "IMAGES_PREFIX", "PROMPT", "SAMPLED_PREFIX", "EpisodeStats", "Segment", "SegmentBatch",
    "SegmentError",
]  # fmt: skip
