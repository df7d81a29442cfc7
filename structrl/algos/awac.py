"""AWAC with an expectile value over whole action chunks (paper Sec. 5.4 and App. E).

One transition is one executed chunk (o_t, a_t, r_t [C], d_t, o_{t+C}, x_1). With k <= C steps
executed (fewer when the episode ended inside the chunk):
  chunk return   R_t = sum_{j<k} gamma^j r_{t,j}
  Q target       y_t = R_t + (1 - terminal_t) gamma^k V'(o_{t+C})   (gamma^C for a full chunk)
  replay value   q_t = min_i Q'_i(o_t, a_t)
  V              fit to the tau = 0.7 expectile of q_t:  |tau - 1(q_t < V)| (q_t - V)^2
  advantage      A_t = q_t - V(o_t)
  weight         w_t = exp(clip(A_t / beta, -3, 3)),  beta = 0.5
  actor          L = -E[w_t log pi(a_t | o_t, x_1)]   (the weight is a constant)
A truncated chunk (time limit) bootstraps; only termination stops it. The critic reads cached
observation features (the flow model's pooled context, no gradient), the raw state, and the
whole chunk through a GRU over its C positions. Under the caller's autocast (bf16) the critic's
matrix products and its GRU run in that dtype, its outputs V and Q in float32.

Losses are pure functions returning named terms and diagnostics; the caller steps optimisers.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from structrl.algos.chunk_gru import gru_final_hidden


@dataclass(frozen=True)
class AWACConfig:
    gamma: float = 0.99
    expectile: float = 0.7
    beta: float = 0.5
    weight_clip: float = 3.0  # clip on A / beta before the exponential
    tau_target: float = 0.005  # Polyak rate of the target networks

    def __post_init__(self) -> None:
        if not 0 < self.gamma <= 1 or not 0 < self.expectile < 1 or self.beta <= 0 or self.weight_clip <= 0:
            raise ValueError("need 0 < gamma <= 1, 0 < expectile < 1, beta > 0, weight_clip > 0")
        if not 0 < self.tau_target <= 1:
            raise ValueError(f"tau_target must be in (0, 1], got {self.tau_target}")


# ---------------------------------------------------------------------------- pure functions
def chunk_return(rewards: torch.Tensor, steps: torch.Tensor, gamma: float) -> torch.Tensor:
    """R [B] = sum_{j < steps} gamma^j rewards[:, j] for rewards [B, C] and steps [B]."""
    c = rewards.shape[1]
    j = torch.arange(c, device=rewards.device)
    mask = (j[None] < steps[:, None]).to(rewards.dtype)
    return (rewards * mask * gamma ** j.to(rewards.dtype)[None]).sum(dim=1)


def q_target(
    rewards: torch.Tensor, steps: torch.Tensor, terminal: torch.Tensor, v_next: torch.Tensor, gamma: float
) -> torch.Tensor:
    """y [B] = R + (1 - terminal) gamma^steps V'(o_{t+C})."""
    discount = gamma ** steps.to(rewards.dtype)
    return chunk_return(rewards, steps, gamma) + (1 - terminal.to(rewards.dtype)) * discount * v_next


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """Per-sample |tau - 1(diff < 0)| diff^2 with diff = target - prediction."""
    weight = torch.where(diff < 0, 1 - expectile, expectile)
    return weight * diff.pow(2)


def awac_weights(advantage: torch.Tensor, beta: float, clip: float) -> torch.Tensor:
    """exp(clip(A / beta, -clip, clip)); no gradient flows through the weight."""
    return torch.exp(torch.clamp(advantage.detach() / beta, -clip, clip))


@dataclass
class CriticTerms:
    loss_q: torch.Tensor
    loss_v: torch.Tensor
    diagnostics: dict[str, torch.Tensor]


def critic_losses(
    q1: torch.Tensor, q2: torch.Tensor, v: torch.Tensor, q_target_min: torch.Tensor, y: torch.Tensor, cfg: AWACConfig
) -> CriticTerms:
    """Twin-Q regression to y (targets detached) and the expectile fit of V to min target Q."""
    y, q_target_min = y.detach(), q_target_min.detach()
    loss_q = 0.5 * ((q1 - y).pow(2) + (q2 - y).pow(2)).mean()
    loss_v = expectile_loss(q_target_min - v, cfg.expectile).mean()
    return CriticTerms(loss_q, loss_v, {"q_mean": q1.detach().mean(), "v_mean": v.detach().mean(),
                                        "target_mean": y.mean()})  # fmt: skip


@dataclass
class ActorTerms:
    loss: torch.Tensor
    diagnostics: dict[str, torch.Tensor]


def actor_loss(log_prob: torch.Tensor, advantage: torch.Tensor, cfg: AWACConfig) -> ActorTerms:
    """-mean(w * log pi) with w = awac_weights(advantage)."""
    w = awac_weights(advantage, cfg.beta, cfg.weight_clip)
    loss = -(w * log_prob).mean()
    return ActorTerms(loss, {"weight_mean": w.mean(), "weight_max": w.max(), "advantage_mean": advantage.mean(),
                             "log_prob_mean": log_prob.detach().mean()})  # fmt: skip


# ---------------------------------------------------------------------------- the critic
class ChunkCritic(nn.Module):
    """V(o) and twin Q(o, a) over cached features, the state, and a GRU over the chunk."""

    def __init__(self, feature_dim: int, state_dim: int, action_dim: int, *, hidden: int = 256, gru: int = 128):
        super().__init__()
        self.trunk = nn.Sequential(
            nn.Linear(feature_dim + state_dim, hidden), nn.LayerNorm(hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(),
        )  # fmt: skip
        self.value = nn.Linear(hidden, 1)
        self.chunk_encoder = nn.GRU(action_dim, gru, batch_first=True)
        self.q_heads = nn.ModuleList(
            nn.Sequential(nn.Linear(hidden + gru, hidden), nn.SiLU(), nn.Linear(hidden, 1)) for _ in range(2)
        )

    def state_embedding(self, features: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.trunk(torch.cat([features, state], dim=-1))

    def v(self, features: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.value(self.state_embedding(features, state)).squeeze(-1)

    def q(self, features: torch.Tensor, state: torch.Tensor, chunk: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(Q1, Q2) [B] for chunks [B, C, D]; the GRU reads the chunk in execution order."""
        s = self.state_embedding(features, state)
        _, h = self.chunk_encoder(chunk)
        x = torch.cat([s, h[-1]], dim=-1)
        return self.q_heads[0](x).squeeze(-1), self.q_heads[1](x).squeeze(-1)

    # The learner's path: the same values as `v` and `q`, with each piece computed once, the
    # twin heads in one matrix product and the chunk encoder through `gru_final_hidden` (the same
    # parameters as `nn.GRU`'s, so checkpoints are unchanged); tests/test_awac.py holds the two
    # paths equal, tests/test_chunk_gru.py this one to two separately built Q networks.
    def embed(self, inputs: torch.Tensor) -> torch.Tensor:
        """The state embedding [N, hidden] of inputs [N, feature_dim + state_dim] (features, then state)."""
        return self.trunk(inputs)

    def value_of(self, embedding: torch.Tensor) -> torch.Tensor:
        """V [N] from `embed`'s output, in float32 under an autocast too."""
        return _output_layer(embedding, self.value.weight, self.value.bias).squeeze(-1)

    def twin_q(self, embedding: torch.Tensor, chunk: torch.Tensor) -> torch.Tensor:
        """[B, 2]: (Q1, Q2) from `embed`'s output and chunks [B, C, D], both heads in one product;
        the chunk encoder's weights run through `gru_final_hidden` (its backward by hand), in the
        autocast dtype where one is on; the Q values are float32 either way."""
        enc = self.chunk_encoder
        weights = (enc.weight_ih_l0, enc.weight_hh_l0, enc.bias_ih_l0, enc.bias_hh_l0)
        device = chunk.device.type
        if torch.is_autocast_enabled(device):
            # autocast does not reach into an autograd Function's backward: the recurrence gets its
            # inputs in the autocast dtype and runs (forward and backward) in it; the casts are
            # autograd nodes, so the float32 weights receive float32 gradients
            dtype = torch.get_autocast_dtype(device)
            with torch.autocast(device, enabled=False):
                h = gru_final_hidden(chunk.to(dtype), *(w.to(dtype) for w in weights))
        else:
            h = gru_final_hidden(chunk, *weights)
        x = torch.cat([embedding.to(h.dtype), h], dim=-1)
        (l1, _, o1), (l2, _, o2) = self.q_heads
        hidden = F.silu(F.linear(x, torch.cat([l1.weight, l2.weight]), torch.cat([l1.bias, l2.bias])))
        # the two output rows act on their own head's half: a [2, 2 hidden] block-diagonal map
        return _output_layer(hidden, torch.block_diag(o1.weight, o2.weight), torch.cat([o1.bias, o2.bias]))


def _output_layer(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """An output layer in its weights' dtype (float32) whatever the autocast: the critic's values
    are regression targets and advantages, which bf16's 8-bit mantissa would round (a Q of 60 to
    steps of 0.25)."""
    with torch.autocast(x.device.type, enabled=False):
        return F.linear(x.to(weight.dtype), weight, bias)


def make_target(module: nn.Module) -> nn.Module:
    target = copy.deepcopy(module)
    for p in target.parameters():
        p.requires_grad_(requires_grad=False)
    return target


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau source, parameter by parameter (one foreach call)."""
    targets, sources = list(target.parameters()), list(source.parameters())
    if len(targets) != len(sources):
        raise ValueError(f"target has {len(targets)} parameters, source {len(sources)}")
    torch._foreach_lerp_(targets, sources, tau)
