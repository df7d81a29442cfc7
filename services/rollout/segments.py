"""Collect chunk-transition segments from a ChunkedEnv with an Agent (no IO, no Ray).

A segment is T consecutive chunk steps of one worker, as numpy arrays:
  obs [T+1, S]       normalised state at each chunk start, plus the one after the last chunk
  reward, done, truncated, success [T]
  final_obs [T, S]   the normalised observation that ended an episode (bootstrap on truncation)
  sampled.<field>    the exploration record (action, latent, log_prob, ...) per chunk
Episodes continue across segments; the collector keeps the env between calls.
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


class SegmentCollector:
    def __init__(self, agent: Agent, env: ChunkedEnv, *, worker_seed: int) -> None:
        self.agent = agent
        self.env = env
        self.worker_seed = worker_seed
        self.generator = torch.Generator().manual_seed(worker_seed)
        self.episode = 0
        self._obs = env.reset(episode_seeds(worker_seed, 0))
        self._ep_return = 0.0
        self._ep_len = 0
        self._ep_success = False

    def collect(self, chunks: int) -> tuple[dict[str, np.ndarray], EpisodeStats, int]:
        """(segment arrays, finished-episode statistics, env steps executed)."""
        stats = EpisodeStats()
        norm = self.agent.stats.normalize_obs
        obs_list, rewards, dones, truncs, succs, finals = [], [], [], [], [], []
        sampled_parts: dict[str, list[np.ndarray]] = {}
        env_steps = 0
        for _ in range(chunks):
            obs_list.append(norm(self._obs["state"][0]))
            chunk, sampled = self.agent.act(self._obs, generator=self.generator)
            for name, t in sampled.tensors().items():
                sampled_parts.setdefault(name, []).append(t[0].cpu().numpy())
            res = self.env.step_chunk(chunk[0])
            steps = int(res.steps[0])
            env_steps += steps
            self._ep_return += float(res.reward[0])
            self._ep_len += steps
            self._ep_success |= bool(res.success_once[0])
            rewards.append(float(res.reward[0]))
            dones.append(bool(res.terminated[0]))
            truncs.append(bool(res.truncated[0]) and not bool(res.terminated[0]))
            succs.append(bool(res.success_once[0]))
            if res.done[0]:
                finals.append(norm(res.obs["state"][0]))
                stats.returns.append(self._ep_return)
                stats.successes.append(self._ep_success)
                stats.lengths.append(self._ep_len)
                self.episode += 1
                self._obs = self.env.reset(episode_seeds(self.worker_seed, self.episode))
                self._ep_return, self._ep_len, self._ep_success = 0.0, 0, False
            else:
                finals.append(np.zeros_like(obs_list[-1]))
                self._obs = res.obs
        obs_list.append(norm(self._obs["state"][0]))
        seg = {
            "obs": np.stack(obs_list).astype(np.float32),
            "final_obs": np.stack(finals).astype(np.float32),
            "reward": np.asarray(rewards, np.float32),
            "done": np.asarray(dones, bool),
            "truncated": np.asarray(truncs, bool),
            "success": np.asarray(succs, bool),
        }
        for name, parts in sampled_parts.items():
            seg[SAMPLED_PREFIX + name] = np.stack(parts)
        return seg, stats, env_steps
