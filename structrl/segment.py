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
Episodes continue across segments: `done`/`truncated` mark where one ended.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from structrl.exploration import Sampled

# names of the arrays on the wire
SAMPLED_PREFIX = "sampled."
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
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> Segment:
        """The segment `to_arrays` wrote; SegmentError when a field is missing or unknown."""
        known = {*_TRANSITIONS, *_EPISODES, "env_steps", "weight_latency"}
        missing = sorted(known - set(arrays))
        unknown = sorted(k for k in arrays if k not in known and not k.startswith(SAMPLED_PREFIX))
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
        return cls(
            **{name: arrays[name] for name in _TRANSITIONS}, sampled=sampled, episodes=episodes,
            env_steps=int(arrays["env_steps"]), weight_latency=tuple(float(x) for x in arrays["weight_latency"]),
        )  # fmt: skip


@dataclass(frozen=True, eq=False)
class SegmentBatch:
    """N segments of T chunks stacked for one update: transitions [N, T(+1), ...] on the CPU,
    the exploration record flattened to [N*T, ...] (row n*T + t is chunk t of segment n) on
    the learner's device."""

    obs: torch.Tensor  # [N, T+1, S] float32
    final_obs: torch.Tensor  # [N, T, S]
    reward: torch.Tensor  # [N, T] float32
    done: torch.Tensor  # [N, T] bool
    truncated: torch.Tensor  # [N, T] bool
    sampled: Sampled  # [N*T, ...]

    @classmethod
    def stack(cls, segments: Sequence[Segment], *, device: str | torch.device = "cpu") -> SegmentBatch:
        if not segments:
            raise SegmentError("cannot stack an empty list of segments")
        lengths = {s.chunks for s in segments}
        if len(lengths) > 1:
            raise SegmentError(f"segments of different lengths cannot be stacked: {sorted(lengths)} chunks")

        def stack(name: str) -> torch.Tensor:
            return torch.from_numpy(np.stack([getattr(s, name) for s in segments]))

        fields = segments[0].sampled.tensors()
        sampled = Sampled(**{f: torch.stack([getattr(s.sampled, f) for s in segments]).flatten(0, 1).to(device)
                             for f in fields})  # fmt: skip
        return cls(obs=stack("obs").float(), final_obs=stack("final_obs"), reward=stack("reward").float(),
                   done=stack("done"), truncated=stack("truncated"), sampled=sampled)  # fmt: skip


__all__ = ["SAMPLED_PREFIX", "EpisodeStats", "Segment", "SegmentBatch", "SegmentError"]
