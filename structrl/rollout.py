"""Collect `Segment`s from a ChunkedEnv with an Agent (no IO, no Ray).

A segment is T consecutive chunk steps of one sub-env (`structrl.segment`). Episodes continue
across segments; the collector keeps the env between calls. A worker with N GPU-vectorised
sub-envs gets N segments per call, batched through one policy forward. The state is stored as
the model reads it (`acting.model_state`); a policy with named cameras (a VLA) also gets its
cameras' frames and the env's prompt into each segment, so the learner can encode the same
observations the policy acted on.
"""

from __future__ import annotations

import numpy as np
import torch

from structrl.acting import model_state
from structrl.agent import Agent
from structrl.envs.maniskill import ChunkedEnv, episode_seeds
from structrl.exploration import Sampled
from structrl.segment import EpisodeStats, Segment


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
        self.cameras = tuple(getattr(agent.model, "cameras", ()))  # what a VLA's encode reads besides the state
        if self.cameras:
            missing = [c for c in self.cameras if c not in self._obs.get("images", {})]
            if missing or "prompt" not in self._obs:
                raise ValueError(f"the policy reads cameras {list(self.cameras)} and a prompt; the env observes "
                                 f"{sorted(self._obs.get('images', {}))} (build it with the policy's observation: "
                                 "Agent.observe_in)")  # fmt: skip
        self._ep_return = np.zeros(n, np.float64)
        self._ep_len = np.zeros(n, np.int64)
        self._ep_success = np.zeros(n, bool)

    @property
    def episode(self) -> int:
        """Episodes finished by all sub-envs together."""
        return int(self.episodes.sum())

    def _seed(self, i: int) -> int:
        return episode_seeds(self.worker_seed, int(self.episodes[i]), self.num_envs)[i]

    def collect(self, chunks: int) -> Segment:
        """The next segment of `chunks` chunk steps of a one-env collector."""
        if self.num_envs != 1:
            raise ValueError(f"collect() is for one env; this collector steps {self.num_envs}: use collect_all()")
        return self.collect_all(chunks)[0]

    def collect_all(self, chunks: int) -> list[Segment]:
        """The next segment of `chunks` chunk steps of every sub-env, in sub-env order."""
        n = self.num_envs
        stats = [EpisodeStats() for _ in range(n)]

        def norm(state: np.ndarray) -> np.ndarray:
            return model_state(self.agent.stats, state, state_dim=self.agent.model.state_dim)

        obs_list, rewards, dones, truncs, succs, finals = [], [], [], [], [], []
        frames: dict[str, list[np.ndarray]] = {c: [] for c in self.cameras}  # [N, H, W, 3] per chunk start
        final_frames = {c: [[] for _ in range(n)] for c in self.cameras}  # per sub-env, per ended chunk
        prompts = [str(p) for p in self._obs["prompt"]] if self.cameras else [None] * n
        sampled_parts: dict[str, list[np.ndarray]] = {}
        env_steps = np.zeros(n, np.int64)
        for _ in range(chunks):
            obs_list.append(norm(self._obs["state"]))
            for c in self.cameras:  # a copy: the env may hand out views of its own buffers
                frames[c].append(np.array(self._obs["images"][c], np.uint8))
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
                    for c in self.cameras:
                        final_frames[c][i].append(np.array(res.obs["images"][c][i], np.uint8))
                    stats[i].returns.append(float(self._ep_return[i]))
                    stats[i].successes.append(bool(self._ep_success[i]))
                    stats[i].lengths.append(int(self._ep_len[i]))
                    self.episodes[i] += 1
                next_obs = self.env.reset_envs(ended.tolist(), [self._seed(i) for i in ended])
                self._ep_return[ended], self._ep_len[ended], self._ep_success[ended] = 0.0, 0, False
            finals.append(final)
            self._obs = next_obs
        obs_list.append(norm(self._obs["state"]))
        for c in self.cameras:
            frames[c].append(np.array(self._obs["images"][c], np.uint8))
        obs = np.stack(obs_list, axis=1).astype(np.float32)  # [N, T+1, S]
        final_obs = np.stack(finals, axis=1).astype(np.float32)
        reward, done = np.stack(rewards, axis=1), np.stack(dones, axis=1)
        truncated, success = np.stack(truncs, axis=1), np.stack(succs, axis=1)
        sampled_all = {k: np.stack(v, axis=1) for k, v in sampled_parts.items()}  # [N, T, ...]
        images = {c: np.stack(f, axis=1) for c, f in frames.items()}  # [N, T+1, H, W, 3]
        segments = []
        for i in range(n):
            sampled = Sampled(**{k: torch.from_numpy(v[i]) for k, v in sampled_all.items()})
            final_images = {c: np.stack(f[i]) if f[i] else np.zeros((0, *images[c].shape[2:]), np.uint8)
                            for c, f in final_frames.items()}  # fmt: skip
            segments.append(Segment(obs=obs[i], final_obs=final_obs[i], reward=reward[i], done=done[i],
                                    truncated=truncated[i], success=success[i], sampled=sampled, episodes=stats[i],
                                    env_steps=int(env_steps[i]), images={c: x[i] for c, x in images.items()},
                                    final_images=final_images, prompt=prompts[i]))  # fmt: skip
        return segments


__all__ = ["SegmentCollector"]
