"""The PPO update on chunk-transition segments (no IO, no Ray).

`PPOLearner.update(segments)` stacks N segments (`structrl.segment.SegmentBatch`), computes GAE
with the current critic (bootstrapping truncated episodes from their final observation), then
runs epochs of minibatch updates of the decoder (through the exploration scheme's replayed
log-prob), the value head and the noise parameters, each with its own learning rate and its own
gradient clip. `train_state()` / `load_train_state()` carry the optimiser, the minibatch
generator and the return moments through a checkpoint, so a restored learner takes the same
next step to the bit.

Every forward encodes the segments' own observations: the state, and for a VLA the frames by
camera and the prompt (`SegmentBatch.observation`), so the log-prob replay and the value head
read the prefix the policy acted on. The optimiser holds the trainable parameters only: with a
VLA's frozen VLM (its default) the gradients reach the action expert and the projections around
it, and the prefix is computed without a graph.

Prefix cache: with the VLM frozen (`model.context_frozen`) the prefix of a stored observation
(SigLIP and the VLM's KV cache, `model.encode_prefix`) is the same in every epoch, so the values
pass that GAE needs keeps each chunk row's prefix, and every minibatch of every epoch reads its
rows from there, completed by the trainable part (`model.finish_context`: pi0's value features
through the current expert). Each row is encoded once per update instead of once per epoch; the
numbers are today's up to float rounding (the prefix is computed in batches of `value_batch`
rows instead of the minibatch's). The cache holds `model.prefix_bytes_per_row()` per row (30.1 MB
for openpi's pi0 with three 224 px cameras in float32, 35.7 MB for pi0.5; half with bf16), so
an update whose rows need more than `PPOConfig.prefix_cache_bytes` encodes each minibatch again.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from structrl.agent import Agent
from structrl.algos.ppo import PPOLossConfig, RunningMoments, gae, ppo_loss
from structrl.exploration import Sampled
from structrl.models.base import Observation
from structrl.noise import RegularizerWeights, noise_regularizer
from structrl.segment import Segment, SegmentBatch
from structrl.stats import chunk_noise_stats
from structrl.train_state import GENERATOR, optimizer_tensors, restore_optimizer, snapshot


@dataclass(frozen=True)
class PPOConfig:
    # per chunk step: 0.95 over C = 5 is ~0.99 per env step. With 0.99 per chunk and rollouts
    # bootstrapped at the time limit, a PushCube critic kept growing (V 9 -> 164 in 60 updates
    # while episode returns stayed ~16) and the success curve was unstable (docs/RESULTS.md)
    gamma: float = 0.95

    lam: float = 0.95
    clip: float = 0.2
    # None: an unclipped value loss. Clipping V to old +- 0.2 lets a fresh critic move 0.2 per
    # update, so with returns of tens of units its advantages stay close to raw returns
    value_clip: float | None = None
    normalize_returns: bool = True  # the critic regresses returns scaled by their running moments
    value_coef: float = 0.5
    epochs: int = 4
    minibatch: int = 128
    # the action-space log-prob is sharp at small sigma (d log p / d x0 ~ 1 / sigma^2): small
    # actor steps, as in the paper's tables (5e-6 to 2e-5)
    actor_lr: float = 5e-6

    value_lr: float = 3e-4
    noise_lr: float = 1e-4
    max_grad_norm: float = 1.0
    critic_warmup_updates: int = 2  # the first updates fit only the fresh value head
    # GAE again at the start of every epoch after the first, with the value head as the previous
    # epochs left it (Andrychowicz et al. 2021, "What matters in on-policy RL", recommend it):
    # each pass bootstraps from a critic one epoch newer. The returns' moments, the old values of
    # the value clip and the reported advantage and return means stay the first pass's. Off by
    # default: on the main job's seed 4 it ended 4 points lower (docs/RESULTS.md, "The main job")
    recompute_advantages: bool = False
    target_kl: float | None = 0.05  # stop an update's epochs early past this approx KL
    regularizer: RegularizerWeights = field(default_factory=RegularizerWeights)
    use_regularizer: bool = True
    # rows per no-grad value forward (GAE's values): a VLA's prefix cache per row is large, so
    # lower it for a big model; it changes no result beyond float rounding
    value_batch: int = 1024
    # the frozen-VLM prefix cache of one update at most (bytes on the learner's device; 0: none):
    # 4 GiB holds about 140 rows of openpi's pi0 in float32 (30.1 MB each), 285 with bf16; past it
    # every minibatch encodes its prefix again
    prefix_cache_bytes: int = 4 << 30

    def __post_init__(self) -> None:
        for name in ("actor_lr", "value_lr", "noise_lr"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"PPOConfig.{name} must be >= 0")
        if self.epochs < 1 or self.minibatch < 1 or self.value_batch < 1:
            raise ValueError("PPOConfig.epochs, minibatch and value_batch must be >= 1")
        if self.prefix_cache_bytes < 0:
            raise ValueError("PPOConfig.prefix_cache_bytes must be >= 0")


class PPOLearner:
    def __init__(self, agent: Agent, config: PPOConfig, *, device: str | torch.device = "cpu", seed: int = 0) -> None:
        self.agent = agent.to(device)
        self.config = config
        self.device = torch.device(device)
        self.loss_config = PPOLossConfig(clip=config.clip, value_clip=config.value_clip, value_coef=config.value_coef)
        trainable = [p for p in agent.model.parameters() if p.requires_grad]  # a VLA's frozen VLM: none of it
        self.optimizer = torch.optim.Adam(
            [
                {"params": trainable, "lr": config.actor_lr, "name": "actor"},
                {"params": list(agent.value.parameters()), "lr": config.value_lr, "name": "value"},
                {"params": list(agent.scheme.parameters()), "lr": config.noise_lr, "name": "noise"},
            ],
            eps=1e-6,
            fused=True,  # one kernel over all tensors: 3x faster steps than the per-tensor loop on a CPU
        )
        self.generator = torch.Generator().manual_seed(seed)
        self.updates = 0
        self.returns = RunningMoments()

    def _scale(self) -> tuple[float, float]:
        """(shift, scale) between the value head's output and returns."""
        if not self.config.normalize_returns or self.returns.count == 0:
            return 0.0, 1.0
        return self.returns.mean, self.returns.std

    def _values(self, obs: Observation | torch.Tensor) -> torch.Tensor:
        """V(o) [B] in return units, on the learner's device, in forwards of `value_batch` rows
        (a tensor is a batch of states)."""
        return self._values_and_prefixes(obs)[0]

    def _values_and_prefixes(
        self, obs: Observation | torch.Tensor, *, keep: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, Any]:
        """(`_values(obs)`, the prefix cache: `encode_prefix` of the rows where `keep` [B] is True,
        in order; None without `keep`)."""
        obs = Observation(state=obs) if isinstance(obs, torch.Tensor) else obs
        model = self.agent.model
        shift, scale = self._scale()
        rows, step = obs.batch_size, self.config.value_batch
        parts, cache, filled = [], None, 0
        with torch.no_grad():
            for start in range(0, rows, step):
                part = obs.rows(slice(start, start + step)).to(self.device)
                if keep is None:
                    ctx = model.encode(part)
                else:
                    prefix = model.encode_prefix(part)
                    ctx = model.finish_context(prefix)
                    kept = prefix[keep[start : start + step].to(self.device)]
                    if cache is None:  # filled in place: no second copy of the cache while it is built
                        cache = kept.new_rows(int(keep.sum()))
                    cache[filled : filled + kept.shape[0]] = kept
                    filled += kept.shape[0]
                parts.append(self.agent.value(model.pooled(ctx)))
        values = torch.cat(parts) if parts else torch.zeros(0, device=self.device)
        return values * scale + shift, cache

    def _cache_rows(self, rows: int) -> bool:
        """Whether this update keeps the prefixes of its `rows` chunk rows (see the module docstring)."""
        model = self.agent.model
        per_row = model.prefix_bytes_per_row() if model.context_frozen else None
        return per_row is not None and rows * per_row <= self.config.prefix_cache_bytes

    def _clip_gradients(self) -> dict[str, torch.Tensor]:
        """Clip each parameter group's gradient on its own: one global norm lets the critic's
        large regression gradients shrink the actor's step to nothing."""
        norms = {}
        for group in self.optimizer.param_groups:
            norms[group["name"]] = torch.nn.utils.clip_grad_norm_(group["params"], self.config.max_grad_norm)
        return norms

    def update(self, segments: list[Segment]) -> dict[str, float]:
        """One PPO update on N segments of T chunks each; returns averaged diagnostics."""
        cfg = self.config
        batch = SegmentBatch.stack(segments, device=self.device)
        n, t1, _ = batch.obs.shape  # [N, T+1, S]
        t_len = t1 - 1
        every = torch.arange(n * t1)
        model = self.agent.model
        # the prefix cache keeps rows n*(T+1) + t for t < T: chunk row n*T + t, in order
        keep = every % t1 < t_len if self._cache_rows(n * t_len) else None
        values, cache = self._values_and_prefixes(batch.observation(every // t1, every % t1), keep=keep)
        values = values.view(n, t1).cpu()
        # only a truncated episode bootstraps from its final observation (gae)
        truncated = batch.truncated.flatten().nonzero().flatten()
        encoded = n * t1 + len(truncated)  # observation rows through the prefix in this update
        rewards = batch.reward
        adv, ret = self._gae(batch, values, truncated)
        if cfg.normalize_returns:
            self.returns.update(ret)
        shift, scale = self._scale()  # the critic's targets and old values in its own units
        sampled = batch.sampled
        flat_adv = adv.flatten().to(self.device)
        flat_ret = ((ret.flatten() - shift) / scale).to(self.device)
        old_values = ((values[:, :-1].flatten() - shift) / scale).to(self.device)
        total = n * t_len
        actor_on = self.updates >= cfg.critic_warmup_updates
        sums: dict[str, float] = {}
        count = 0
        stop = False
        for epoch in range(cfg.epochs):
            if epoch > 0 and cfg.recompute_advantages:
                fresh, rows_encoded = self._current_values(batch, cache)
                encoded += rows_encoded + len(truncated)
                fresh_adv, fresh_ret = self._gae(batch, fresh, truncated)
                flat_adv = fresh_adv.flatten().to(self.device)
                flat_ret = ((fresh_ret.flatten() - shift) / scale).to(self.device)
            perm = torch.randperm(total, generator=self.generator)
            for start in range(0, total, cfg.minibatch):
                rows = perm[start : start + cfg.minibatch]  # chunk n*T + t: segment n, chunk start t
                idx = rows.to(self.device)
                if cache is None:
                    ctx = model.encode(batch.observation(rows // t_len, rows % t_len).to(self.device))
                    encoded += len(rows)
                else:
                    ctx = model.finish_context(cache[idx])
                ev = self.agent.scheme.evaluate(model, ctx, sampled.index(idx))
                v = self.agent.value(model.pooled(ctx))
                out = ppo_loss(ev.log_prob, sampled.log_prob[idx], flat_adv[idx], v, old_values[idx], flat_ret[idx],
                               self.loss_config, entropy=ev.entropy)  # fmt: skip
                loss = out["loss"] if actor_on else self.loss_config.value_coef * out["loss_value"]
                sigma = getattr(self.agent.scheme, "config", None)
                if actor_on and cfg.use_regularizer and getattr(sigma, "noise", None) == "structured":
                    reg = noise_regularizer(ev.sigma, sigma.structured.sigma_base, cfg.regularizer)
                    loss = loss + reg["loss"]
                    out = {**out, **{k: v for k, v in reg.items() if k != "loss"}}
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                norms = self._clip_gradients()
                self.optimizer.step()
                out.update({f"grad_norm_{k}": v for k, v in norms.items()})
                out["sigma_mean"] = ev.sigma.mean()
                for k, val in out.items():
                    sums[k] = sums.get(k, 0.0) + float(val.detach())
                count += 1
                if actor_on and cfg.target_kl is not None and float(out["approx_kl"]) > cfg.target_kl:
                    stop = True
                    break
            if stop:
                break
        self.updates += 1
        stats = {k: v / count for k, v in sums.items()}
        stats.update(
            minibatches=count, transitions=total, actor_updated=float(actor_on), early_stop=float(stop),
            advantage_mean=float(adv.mean()), return_mean=float(ret.mean()), reward_mean=float(rewards.mean()),
            value_mean=float(values.mean()), return_scale=scale, prefix_cached=float(cache is not None),
            prefix_rows_encoded=encoded,
        )  # fmt: skip
        stats.update(self.sigma_by_group(sampled))
        groups = self.agent.model.action_groups
        stats.update(chunk_noise_stats(sampled.action.numpy(), sampled.clean.numpy(),
                                       {g: list(groups.indices(g)) for g in ("pos", "rot", "grip")}))  # fmt: skip
        return stats

    def _gae(
        self, batch: SegmentBatch, values: torch.Tensor, truncated: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(advantages, returns) [N, T] on the CPU from V [N, T + 1] in return units; the final
        observations of the `truncated` chunk rows are valued with the current head."""
        n, t_len = batch.reward.shape
        final_values = torch.zeros(n * t_len)
        final_values[truncated] = self._values(batch.final_observation(truncated)).cpu()
        cfg = self.config
        return gae(batch.reward, values, batch.done, gamma=cfg.gamma, lam=cfg.lam, truncated=batch.truncated,
                   bootstrap=final_values.view(n, t_len))  # fmt: skip

    def _current_values(self, batch: SegmentBatch, cache: Any) -> tuple[torch.Tensor, int]:
        """(V [N, T + 1] of the segments' observations with the value head as it is now, on the
        CPU; the observation rows encoded for it): from the prefix cache where the update keeps
        one (its chunk rows; the observation after each segment is encoded), else every row."""
        n, t1, _ = batch.obs.shape
        t_len = t1 - 1
        if cache is None:
            every = torch.arange(n * t1)
            return self._values(batch.observation(every // t1, every % t1)).view(n, t1).cpu(), n * t1
        model, step = self.agent.model, self.config.value_batch
        shift, scale = self._scale()
        parts = []
        with torch.no_grad():
            for start in range(0, n * t_len, step):
                rows = torch.arange(start, min(start + step, n * t_len), device=self.device)
                parts.append(self.agent.value(model.pooled(model.finish_context(cache[rows]))))
        chunk_rows = (torch.cat(parts) * scale + shift).view(n, t_len).cpu()
        after = self._values(batch.observation(torch.arange(n), torch.full((n,), t_len))).view(n, 1).cpu()
        return torch.cat([chunk_rows, after], dim=1), n

    def sigma_by_group(self, sampled: Sampled) -> dict[str, float]:
        """Mean rollout noise scale per action group (what the structured head chose)."""
        groups = self.agent.model.action_groups
        out = {}
        for name in ("pos", "rot", "grip"):
            dims = list(groups.indices(name))
            if dims:
                out[f"sigma_{name}"] = float(sampled.sigma[..., dims].mean())
        return out

    # -- state for checkpoints -------------------------------------------------------------
    def train_state(self) -> tuple[dict[str, torch.Tensor], dict]:
        """(tensors, JSON scalars) to resume this learner from: optimiser, generator, counters."""
        tensors, opt_scalars = optimizer_tensors(self.optimizer, "opt/")
        tensors[GENERATOR] = self.generator.get_state()
        return snapshot(tensors), {"optimizer": opt_scalars, "updates": self.updates, "returns": self.returns.state()}

    def load_train_state(self, tensors: dict[str, torch.Tensor], scalars: dict) -> None:
        restore_optimizer(self.optimizer, tensors, scalars["optimizer"], "opt/")
        self.generator.set_state(tensors[GENERATOR])
        self.updates = int(scalars.get("updates", 0))
        self.returns = RunningMoments(**scalars.get("returns", {}))


__all__ = ["PPOConfig", "PPOLearner"]
