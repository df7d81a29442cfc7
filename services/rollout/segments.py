"""Collect chunk-transition segments from a ChunkedEnv with an Agent (no IO, no Ray).

A segment is T consecutive chunk steps of one sub-env, as numpy arrays:
  obs [T+1, S]       normalised state at each chunk start, plus the one after the last chunk
  reward, done, truncated, success [T]
  final_obs [T, S]   the normalised observation that ended an episode (bootstrap on truncation)
  sampled.<field>    the exploration record (action, latent, log_prob, ...) per chunk
Episodes continue across segments; the collector keeps the env between calls. A worker with N
GPU-vectorised sub-envs produces N segments per call, batched through one policy forward.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from structrl.agent import Agent
from structrl.envs.maniskill import ChunkedEnv, episode_seeds

SAMPLED_PREFIX = "sampled."


@dataclass
class EpisodeStats:
    returns: list[float] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)


def with_episode_stats(seg: dict[str, np.ndarray], stats: EpisodeStats, env_steps: int) -> dict[str, np.ndarray]:
    """`seg` with what the learner reads beside the transitions: the env steps it took and the
    episodes that ended in it (returns, successes, lengths). Returns `seg`, filled in place."""
    seg["env_steps"] = np.asarray(env_steps, np.int64)
    seg["ep_return"] = np.asarray(stats.returns, np.float32)
    seg["ep_success"] = np.asarray(stats.successes, bool)
    seg["ep_length"] = np.asarray(stats.lengths, np.int64)
    return seg


class SegmentCollector:
    """Segments from every sub-env of a ChunkedEnv: one ManiSkill CPU env, or N GPU-vectorised
    ones acting as one batch. A sub-env whose episode ends is reset alone, with its own seed
    (`episode_seeds(worker_seed, k, N)[i]` for its k-th episode), while the others go on."""

    def __init__(self, agent: Agent, env: ChunkedEnv, *, worker_seed: int) -> None:
        self.agent = agent
        self.env = env
        self.num_envs = env.spec.num_envs
        self.worker_seed = worker_seed
        self.generator = torch.Generator().manual_seed(worker_seed)
        n = self.num_envs
        self.episodes = np.zeros(n, np.int64)  # finished episodes per sub-env
        self._obs = env.reset(episode_seeds(worker_seed, 0, n))
        self._ep_return = np.zeros(n, np.float64)
        self._ep_len = np.zeros(n, np.int64)
        self._ep_success = np.zeros(n, bool)

    @property
    def episode(self) -> int:
        """Episodes finished by all sub-envs together."""
        return int(self.episodes.sum())

    def _seed(self, i: int) -> int:
        return episode_seeds(self.worker_seed, int(self.episodes[i]), self.num_envs)[i]

    def collect(self, chunks: int) -> tuple[dict[str, np.ndarray], EpisodeStats, int]:
        """One env's segment: (segment arrays, finished-episode statistics, env steps executed)."""
        if self.num_envs != 1:
            raise ValueError(f"collect() is for one env; this collector steps {self.num_envs}: use collect_all()")
        return self.collect_all(chunks)[0]

    def collect_all(self, chunks: int) -> list[tuple[dict[str, np.ndarray], EpisodeStats, int]]:
        """Per sub-env: its segment, the episodes it finished and the env steps it executed."""
        stats = [EpisodeStats() for _ in range(self.num_envs)]
        norm = self.agent.stats.normalize_obs
        n = self.num_envs
        obs_list, rewards, dones, truncs, succs, finals = [], [], [], [], [], []
        sampled_parts: dict[str, list[np.ndarray]] = {}
        env_steps = np.zeros(self.num_envs, np.int64)
        for _ in range(chunks):
            obs_list.append(norm(self._obs["state"]))
            chunk, sampled = self.agent.act(self._obs, generator=self.generator)
            for name, t in sampled.tensors().items():
                sampled_parts.setdefault(name, []).append(t.cpu().numpy())
            res = self.env.step_chunk(chunk)
            env_steps += res.steps
            self._ep_return += res.reward
            self._ep_len += res.steps
            self._ep_success |= res.success_once
            rewards.append(res.reward.astype(np.float32))
            dones.append(res.terminated.copy())
            truncs.append(res.truncated & ~res.terminated)
            succs.append(res.success_once.copy())
            final = np.zeros_like(obs_list[-1])
            ended = np.flatnonzero(res.done)
            next_obs = res.obs
            if ended.size:
                final[ended] = norm(res.obs["state"][ended])
                for i in ended:
                    stats[i].returns.append(float(self._ep_return[i]))
                    stats[i].successes.append(bool(self._ep_success[i]))
                    stats[i].lengths.append(int(self._ep_len[i]))
                    self.episodes[i] += 1
                next_obs = self.env.reset_envs(ended.tolist(), [self._seed(i) for i in ended])
                self._ep_return[ended], self._ep_len[ended], self._ep_success[ended] = 0.0, 0, False
            finals.append(final)
            self._obs = next_obs
        obs_list.append(norm(self._obs["state"]))
        obs = np.stack(obs_list, axis=1).astype(np.float32)  # [N, T+1, S]
        columns = {
            "final_obs": np.stack(finals, axis=1).astype(np.float32),
            "reward": np.stack(rewards, axis=1),
            "done": np.stack(dones, axis=1),
            "truncated": np.stack(truncs, axis=1),
            "success": np.stack(succs, axis=1),
            **{SAMPLED_PREFIX + k: np.stack(v, axis=1) for k, v in sampled_parts.items()},
        }
        segs = [{"obs": obs[i], **{k: v[i] for k, v in columns.items()}} for i in range(n)]
        return [(segs[i], stats[i], int(env_steps[i])) for i in range(n)]
