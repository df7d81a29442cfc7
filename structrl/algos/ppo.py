"""PPO at the chunk level: generalised advantage estimation and the clipped surrogate.

One RL step is one executed action chunk: its reward is the sum of the chunk's env rewards,
`done` is set if any step in it terminated (max-pooled), and gamma discounts per chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    dones: torch.Tensor,
    *,
    gamma: float,
    lam: float,
    truncated: torch.Tensor | None = None,
    bootstrap: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns [N, T] for N segments of T chunk steps.

    rewards, dones [N, T]; values [N, T + 1] (the last column is V of the observation after the
    segment). A terminated step (dones) does not bootstrap. A truncated step (time limit)
    bootstraps from `bootstrap` [N, T], the value of the final observation of the episode
    (the next column of `values` is then the next episode's first observation).
    """
    if values.shape[1] != rewards.shape[1] + 1:
        raise ValueError(f"values must be [N, T+1], got {list(values.shape)} for rewards {list(rewards.shape)}")
    n, t_len = rewards.shape
    adv = torch.zeros_like(rewards)
    last = torch.zeros(n, dtype=rewards.dtype, device=rewards.device)
    dones = dones.to(rewards.dtype)
    trunc = torch.zeros_like(dones) if truncated is None else truncated.to(rewards.dtype)
    boot = torch.zeros_like(rewards) if bootstrap is None else bootstrap
    for t in reversed(range(t_len)):
        ended = torch.clamp(dones[:, t] + trunc[:, t], max=1.0)
        next_value = values[:, t + 1] * (1 - ended) + boot[:, t] * trunc[:, t] * (1 - dones[:, t])
        delta = rewards[:, t] + gamma * next_value - values[:, t]
        last = delta + gamma * lam * (1 - ended) * last
        adv[:, t] = last
    return adv, adv + values[:, :-1]


class RunningMoments:
    """Running mean and variance of a stream of batches (Chan et al.'s pairwise update), used to
    keep the critic's regression targets near unit scale whatever the reward scale."""

    def __init__(self, mean: float = 0.0, var: float = 1.0, count: float = 0.0) -> None:
        self.mean, self.var, self.count = float(mean), float(var), float(count)

    def update(self, x: torch.Tensor) -> None:
        x = x.detach().double().flatten()
        n = x.numel()
        if n == 0:
            return
        b_mean, b_var = float(x.mean()), float(x.var(unbiased=False))
        if self.count == 0:
            self.mean, self.var, self.count = b_mean, b_var, float(n)
            return
        total = self.count + n
        delta = b_mean - self.mean
        m2 = self.var * self.count + b_var * n + delta * delta * self.count * n / total
        self.mean, self.var, self.count = self.mean + delta * n / total, m2 / total, total

    @property
    def std(self) -> float:
        return max(self.var, 1e-8) ** 0.5

    def state(self) -> dict[str, float]:
        return {"mean": self.mean, "var": self.var, "count": self.count}


@dataclass(frozen=True)
class PPOLossConfig:
    clip: float = 0.2
    value_clip: float | None = 0.2
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    normalize_advantages: bool = True

    def __post_init__(self) -> None:
        if not 0 < self.clip < 1:
            raise ValueError(f"clip must be in (0, 1), got {self.clip}")


def ppo_loss(
    log_prob: torch.Tensor,
    old_log_prob: torch.Tensor,
    advantages: torch.Tensor,
    values: torch.Tensor,
    old_values: torch.Tensor,
    returns: torch.Tensor,
    config: PPOLossConfig,
    *,
    entropy: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Clipped surrogate, (clipped) value loss and diagnostics; all inputs [B].

    Returns loss_policy, loss_value, loss_entropy, loss (their weighted sum) and detached
    diagnostics approx_kl, clip_fraction, ratio_mean, entropy.
    """
    adv = advantages
    if config.normalize_advantages and adv.numel() > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    log_ratio = log_prob - old_log_prob
    ratio = torch.exp(log_ratio)
    surr = torch.minimum(ratio * adv, torch.clamp(ratio, 1 - config.clip, 1 + config.clip) * adv)
    loss_policy = -surr.mean()
    v_err = (values - returns) ** 2
    if config.value_clip is not None:
        v_clipped = old_values + torch.clamp(values - old_values, -config.value_clip, config.value_clip)
        v_err = torch.maximum(v_err, (v_clipped - returns) ** 2)
    loss_value = 0.5 * v_err.mean()
    loss_entropy = -entropy.mean() if entropy is not None else torch.zeros((), device=log_prob.device)
    loss = loss_policy + config.value_coef * loss_value + config.entropy_coef * loss_entropy
    with torch.no_grad():
        out_diag = {
            # the low-variance estimator k3 = (r - 1) - log r (Schulman)
            "approx_kl": ((ratio - 1) - log_ratio).mean(),
            "clip_fraction": ((ratio - 1).abs() > config.clip).float().mean(),
            "ratio_mean": ratio.mean(),
            "entropy": entropy.mean() if entropy is not None else torch.zeros(()),
        }
    return {"loss": loss, "loss_policy": loss_policy, "loss_value": loss_value, "loss_entropy": loss_entropy,
            **out_diag}  # fmt: skip
