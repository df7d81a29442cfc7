"""Normalisation statistics for observations and actions: z-scores with a std floor, or for a
state read on [-1, 1] (pi0.5's prompt bins) its 1st and 99th percentiles taken to -1 and 1, both
kept as one (mean, std) pair per dimension."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

STD_FLOOR = 1e-2
# Normalised observations are clipped: a state far outside the demonstrations (dimensions the
# demos barely vary get the std floor) would otherwise feed the networks values in the hundreds.
OBS_CLIP = 10.0
STATE_QUANTILES = (0.01, 0.99)


def quantile_stats(x: np.ndarray, quantiles: tuple[float, float] = STATE_QUANTILES) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) [D] with (x - mean) / std taking each dimension's `quantiles` of `x` [N, D] to
    -1 and 1: openpi's and LeRobot's quantile normalisation `2 (x - q01) / (q99 - q01) - 1` as a
    (mean, std) pair, mean = (q01 + q99) / 2, std = (q99 - q01) / 2. The quantiles are numpy's
    (linear interpolation over every row; the peers estimate them from a 5000-bin histogram). A
    dimension whose quantiles are closer than 2 x STD_FLOOR gets the std floor, centred on them:
    the peers' width of ~1e-6 there would throw a barely moving dimension from end bin to end bin."""
    x = np.asarray(x, np.float64).reshape(-1, np.shape(x)[-1])
    lo, hi = np.quantile(x, quantiles, axis=0)
    return (lo + hi) / 2, np.maximum((hi - lo) / 2, STD_FLOOR)


@dataclass(frozen=True)
class NormStats:
    """Per-dimension mean/std of the state observation and of the action."""

    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_mean: np.ndarray
    act_std: np.ndarray

    def __post_init__(self) -> None:
        for name in ("obs_mean", "obs_std", "act_mean", "act_std"):
            v = np.asarray(getattr(self, name), np.float32)
            if v.ndim != 1 or not np.isfinite(v).all():
                raise ValueError(f"NormStats.{name} must be a finite 1-D array")
            object.__setattr__(self, name, v)
        if self.obs_mean.shape != self.obs_std.shape or self.act_mean.shape != self.act_std.shape:
            raise ValueError("NormStats mean and std shapes differ")
        if (self.obs_std <= 0).any() or (self.act_std <= 0).any():
            raise ValueError("NormStats std must be positive")

    @classmethod
    def fit(cls, obs: np.ndarray, actions: np.ndarray) -> NormStats:
        obs = np.asarray(obs, np.float64).reshape(-1, obs.shape[-1])
        actions = np.asarray(actions, np.float64).reshape(-1, actions.shape[-1])
        return cls(
            obs_mean=obs.mean(0),
            obs_std=np.maximum(obs.std(0), STD_FLOOR),
            act_mean=actions.mean(0),
            act_std=np.maximum(actions.std(0), STD_FLOOR),
        )

    def with_action_norm(self, mode: str) -> NormStats:
        """"zscore" keeps the fitted action statistics; "none" leaves actions in the controller's
        own units (ManiSkill normalises them to [-1, 1]), so noise scales mean the same thing on
        every task, as in the paper's normalised VLA action spaces."""
        if mode == "zscore":
            return self
        if mode == "none":
            d = self.action_dim
            return NormStats(self.obs_mean, self.obs_std, np.zeros(d, np.float32), np.ones(d, np.float32))
        raise ValueError(f"action normalisation must be 'none' or 'zscore', got {mode!r}")

    @property
    def actions_normalised(self) -> bool:
        """Whether the policy's actions are z-scored (anything but the identity statistics of
        controller units): a noise scale is then in units of each dimension's demo spread."""
        return bool((self.act_mean != 0).any() or (self.act_std != 1).any())

    @property
    def obs_dim(self) -> int:
        return self.obs_mean.shape[0]

    @property
    def action_dim(self) -> int:
        return self.act_mean.shape[0]

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        return np.clip((obs - self.obs_mean) / self.obs_std, -OBS_CLIP, OBS_CLIP).astype(np.float32)

    def normalize_action(self, action: np.ndarray) -> np.ndarray:
        return ((action - self.act_mean) / self.act_std).astype(np.float32)

    def unnormalize_action(self, action: np.ndarray) -> np.ndarray:
        return (action * self.act_std + self.act_mean).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in ("obs_mean", "obs_std", "act_mean", "act_std")}

    @classmethod
    def from_dict(cls, d: dict) -> NormStats:
        missing = {"obs_mean", "obs_std", "act_mean", "act_std"} - set(d)
        if missing:
            raise ValueError(f"normalisation statistics lack {sorted(missing)}")
        return cls(**{k: np.asarray(d[k], np.float32) for k in ("obs_mean", "obs_std", "act_mean", "act_std")})

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict()))

    @classmethod
    def load(cls, path: str | Path) -> NormStats:
        return cls.from_dict(json.loads(Path(path).read_text()))


def pad_state(state: np.ndarray, width: int) -> np.ndarray:
    """A normalised state [..., S] zero-padded to [..., width] (zero: the mean of the absent dims).
    How a task's state enters a model trained on several tasks at its widest task's width."""
    pad = width - state.shape[-1]
    if pad < 0:
        raise ValueError(f"a state of {state.shape[-1]} dims does not fit a width of {width}")
    return np.pad(state, [(0, 0)] * (state.ndim - 1) + [(0, pad)]) if pad else state
