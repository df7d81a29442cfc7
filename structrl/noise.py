"""Action-space noise: the Gaussian baseline (paper Eq. 6) and StructRL's structured noise.

Pure functions first (paper equations), then the two noise laws as objects (`GaussianLaw`,
`StructuredLaw`: draw, log_prob, entropy over one batch's parameters), then small modules that
produce those parameters from the decoder's hidden (`GaussianNoise`, `StructuredNoiseHead`).

Structured noise (Eq. 10-14): per action dimension d an AR(1) sequence along the chunk axis,
    eps_1 ~ N(0, 1),  eps_{c+1} = rho_d eps_c + sqrt(1 - rho_d^2) zeta_c,
scaled elementwise, Delta_{c,d} = sigma_{c,d} eps_{c,d}. Its density is a multivariate normal
with covariance diag(sigma) R diag(sigma), R_ij = rho^|i-j|, independently per dimension.

Every function validates its inputs: a non-positive sigma, rho outside [0, 1), NaN/Inf or
mismatched shapes raise ValueError naming the argument (never a silent NaN log-prob).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from structrl.envs.groups import GROUP_NAMES, ActionGroups
from structrl.rng import Generator, randn

LOG_2PI = math.log(2 * math.pi)

# Base noise levels in the policy's action space. SIGMA_NORMALISED is for z-scored actions (units
# of each dimension's demo spread; `structrl sft`'s default) and is the library's default where a
# config here names none; a policy in controller units wants SIGMA_CONTROLLER_UNITS. Code that has
# the policy's statistics picks between the two with `structrl.exploration.default_sigma`.
SIGMA_NORMALISED = 0.2
SIGMA_CONTROLLER_UNITS = 0.05


# ---------------------------------------------------------------------------- validation
def _finite(name: str, x: torch.Tensor) -> None:
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or Inf")


def _check_sigma(sigma: torch.Tensor) -> None:
    _finite("sigma", sigma)
    if (sigma <= 0).any():
        raise ValueError("sigma must be positive everywhere")


def _check_rho(rho: torch.Tensor, d: int) -> None:
    if rho.ndim != 1 or rho.shape[0] != d:
        raise ValueError(f"rho must have shape [D={d}], got {list(rho.shape)}")
    _finite("rho", rho)
    if (rho < 0).any() or (rho >= 1).any():
        raise ValueError("rho must lie in [0, 1)")


def _check_chunk(name: str, x: torch.Tensor) -> None:
    if x.ndim != 3:
        raise ValueError(f"{name} must be [B, C, D], got {list(x.shape)}")


# ---------------------------------------------------------------------------- pure functions
def ar1_sample(sigma: torch.Tensor, rho: torch.Tensor, generator: Generator = None) -> torch.Tensor:
    """Delta [B, C, D] = sigma * eps with eps AR(1) along C (coefficient rho [D], unit variance)."""
    _check_chunk("sigma", sigma)
    _check_sigma(sigma)
    rho = torch.as_tensor(rho, dtype=sigma.dtype, device=sigma.device)
    _check_rho(rho, sigma.shape[-1])
    zeta = randn(sigma.shape, generator, dtype=sigma.dtype, device=sigma.device)
    eps = ar1_filter(zeta, rho)
    return sigma * eps


def ar1_filter(zeta: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """Map i.i.d. N(0, 1) innovations [B, C, D] to a unit-variance AR(1) sequence along C."""
    scale = torch.sqrt(1 - rho * rho)
    eps = [zeta[:, 0]]
    for c in range(1, zeta.shape[1]):
        eps.append(rho * eps[-1] + scale * zeta[:, c])
    return torch.stack(eps, dim=1)


def ar1_whiten(eps: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """Inverse of `ar1_filter`: the innovations [B, C, D] of an AR(1) sequence."""
    first = eps[:, :1]
    rest = (eps[:, 1:] - rho * eps[:, :-1]) / torch.sqrt(1 - rho * rho)
    return torch.cat([first, rest], dim=1)


def structured_log_prob(delta: torch.Tensor, sigma: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """log p(Delta) [B] under the structured distribution (paper Eq. 14, App. C).

    sum_d [log N(eps_1; 0, 1) + sum_c log N(eps_{c+1}; rho eps_c, 1 - rho^2)] - sum_{c,d} log sigma,
    with eps = Delta / sigma.
    """
    _check_chunk("delta", delta)
    if sigma.shape != delta.shape:
        raise ValueError(f"sigma shape {list(sigma.shape)} does not match delta shape {list(delta.shape)}")
    _finite("delta", delta)
    _check_sigma(sigma)
    rho = torch.as_tensor(rho, dtype=delta.dtype, device=delta.device)
    _check_rho(rho, delta.shape[-1])
    eps = delta / sigma
    var = 1 - rho * rho  # [D]
    first = -0.5 * (eps[:, 0] ** 2 + LOG_2PI)  # [B, D]
    resid = eps[:, 1:] - rho * eps[:, :-1]  # [B, C-1, D]
    rest = -0.5 * (resid**2 / var + torch.log(var) + LOG_2PI)
    return first.sum(-1) + rest.sum(dim=(1, 2)) - torch.log(sigma).sum(dim=(1, 2))


def gaussian_log_prob(delta: torch.Tensor, sigma: float | torch.Tensor) -> torch.Tensor:
    """log p(Delta) [B] for i.i.d. N(0, sigma^2) entries (paper Eq. 6); sigma broadcastable."""
    _check_chunk("delta", delta)
    _finite("delta", delta)
    sigma = torch.as_tensor(sigma, dtype=delta.dtype, device=delta.device)
    try:
        sigma = torch.broadcast_to(sigma, delta.shape)
    except RuntimeError:
        raise ValueError(f"sigma shape {list(sigma.shape)} does not broadcast to delta {list(delta.shape)}") from None
    _check_sigma(sigma)
    z = delta / sigma
    return (-0.5 * (z * z + LOG_2PI) - torch.log(sigma)).sum(dim=(1, 2))


def structured_entropy(sigma: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """Differential entropy [B] of the structured distribution (closed form).

    H = CD/2 log(2 pi e) + sum log sigma + (C - 1)/2 sum_d log(1 - rho_d^2).
    """
    _check_chunk("sigma", sigma)
    _check_sigma(sigma)
    _, c, d = sigma.shape
    rho = torch.as_tensor(rho, dtype=sigma.dtype, device=sigma.device)
    _check_rho(rho, d)
    return (
        0.5 * c * d * (LOG_2PI + 1) + torch.log(sigma).sum(dim=(1, 2)) + 0.5 * (c - 1) * torch.log(1 - rho * rho).sum()
    )


def gaussian_entropy(sigma: torch.Tensor) -> torch.Tensor:
    """Differential entropy [B] of i.i.d. N(0, sigma^2) entries: sum (log(2 pi e) / 2 + log sigma)."""
    _check_chunk("sigma", sigma)
    _check_sigma(sigma)
    return (0.5 * (math.log(2 * math.pi) + 1) + torch.log(sigma)).sum(dim=(1, 2))


# ---------------------------------------------------------------------------- laws
@dataclass(frozen=True)
class GaussianLaw:
    """i.i.d. N(0, sigma^2) noise on every entry of a chunk (paper Eq. 6)."""

    sigma: torch.Tensor  # [B, C, D]
    rho: None = None

    def draw(self, generator: Generator = None) -> torch.Tensor:
        """Delta [B, C, D]: one standard normal per entry from `generator`, scaled by sigma."""
        return self.sigma * randn(self.sigma.shape, generator, dtype=self.sigma.dtype, device=self.sigma.device)

    def log_prob(self, delta: torch.Tensor) -> torch.Tensor:
        return gaussian_log_prob(delta, self.sigma)

    def entropy(self) -> torch.Tensor:
        return gaussian_entropy(self.sigma)


@dataclass(frozen=True)
class StructuredLaw:
    """StructRL's noise: AR(1) along the chunk with coefficient rho [D], scaled by sigma (Eq. 10-14)."""

    sigma: torch.Tensor  # [B, C, D]
    rho: torch.Tensor  # [D]

    def draw(self, generator: Generator = None) -> torch.Tensor:
        return ar1_sample(self.sigma, self.rho, generator)

    def log_prob(self, delta: torch.Tensor) -> torch.Tensor:
        return structured_log_prob(delta, self.sigma, self.rho)

    def entropy(self) -> torch.Tensor:
        return structured_entropy(self.sigma, self.rho)


# The density of one noise draw: draw(generator), log_prob(delta) [B], entropy() [B].
NoiseLaw = GaussianLaw | StructuredLaw


@dataclass(frozen=True)
class RegularizerWeights:
    """Weights of App. D's three terms."""

    entropy: float = 0.01
    budget: float = 0.1
    smooth: float = 0.01


def noise_regularizer(
    sigma: torch.Tensor, sigma_base: float, weights: RegularizerWeights = RegularizerWeights()
) -> dict[str, torch.Tensor]:
    """App. D: lambda_ent (log D - H(sigma_bar)) + lambda_b (||sigma||_F - sigma_base sqrt(CD))^2
    + lambda_s sum_c ||sigma_{c+1} - sigma_c||^2, each averaged over the batch (H also over C).

    Returns the weighted terms and their sum under "loss".
    """
    _check_chunk("sigma", sigma)
    _check_sigma(sigma)
    _, c, d = sigma.shape
    p = sigma / sigma.sum(dim=-1, keepdim=True)
    entropy = -(p * torch.log(p)).sum(-1).mean()
    ent = weights.entropy * (math.log(d) - entropy)
    budget = weights.budget * ((sigma.flatten(1).norm(dim=-1) - sigma_base * math.sqrt(c * d)) ** 2).mean()
    smooth = weights.smooth * (sigma[:, 1:] - sigma[:, :-1]).pow(2).sum(dim=(1, 2)).mean()
    return {"reg_entropy": ent, "reg_budget": budget, "reg_smooth": smooth, "loss": ent + budget + smooth}


# ---------------------------------------------------------------------------- modules
RHO_MAX = 0.99


def per_dim(groups: ActionGroups, values: dict[str, float]) -> torch.Tensor:
    """Expand a per-group value to a [D] tensor."""
    out = torch.empty(groups.action_dim)
    for name in GROUP_NAMES:
        for d in groups.indices(name):
            out[d] = float(values[name])
    return out


def _logit(p: torch.Tensor) -> torch.Tensor:
    return torch.log(p) - torch.log1p(-p)


@dataclass(frozen=True)
class StructuredNoiseConfig:
    """The structured law's head; rho and bounds per (pos, rot, grip) default to paper App. G."""

    sigma_base: float = SIGMA_NORMALISED  # z-scored actions' default (see SIGMA_NORMALISED)
    rho: tuple[float, float, float] = (0.8, 0.6, 0.7)  # pos, rot, grip
    bounds: tuple[tuple[float, float], ...] = ((0.1, 2.0), (0.1, 1.5), (0.1, 3.0))
    learn_rho: bool = False
    learn_scale: bool = True  # False: fixed sigma = sigma_base (multiplier 1)
    head_hidden: int = 64
    bound_fn: str = "sigmoid"  # "sigmoid" (smooth, gradients everywhere) or "clip" (paper Eq. 10 literally)
    detach_hidden: bool = True  # the noise head reads h without changing the decoder through it

    def __post_init__(self) -> None:
        if not self.sigma_base > 0:
            raise ValueError(f"sigma_base must be > 0, got {self.sigma_base}")
        if len(self.rho) != 3 or any(not 0 <= r < 1 for r in self.rho):
            raise ValueError(f"rho must be three values in [0, 1) for (pos, rot, grip), got {self.rho}")
        if len(self.bounds) != 3 or any(not 0 < lo < 1 < hi for lo, hi in self.bounds):
            raise ValueError(f"bounds must be three (lo, hi) pairs with 0 < lo < 1 < hi, got {self.bounds}")
        if self.bound_fn not in ("sigmoid", "clip"):
            raise ValueError(f"bound_fn must be 'sigmoid' or 'clip', got {self.bound_fn!r}")


class StructuredNoiseHead(nn.Module):
    """sigma = sigma_base * bounded(f_phi(h)) per group bounds (Eq. 10); rho per group (Eq. 11).

    Initialised so that the multiplier is 1 everywhere (sigma = sigma_base at the start).
    """

    def __init__(self, hidden_dim: int, groups: ActionGroups, config: StructuredNoiseConfig) -> None:
        super().__init__()
        self.config = config
        self.groups = groups
        d = groups.action_dim
        lo = per_dim(groups, {g: b[0] for g, b in zip(GROUP_NAMES, config.bounds, strict=True)})
        hi = per_dim(groups, {g: b[1] for g, b in zip(GROUP_NAMES, config.bounds, strict=True)})
        self.register_buffer("lower", lo)
        self.register_buffer("upper", hi)
        self.net = nn.Sequential(nn.Linear(hidden_dim, config.head_hidden), nn.SiLU(), nn.Linear(config.head_hidden, d))
        nn.init.zeros_(self.net[-1].weight)
        with torch.no_grad():
            if config.bound_fn == "sigmoid":
                self.net[-1].bias.copy_(_logit((1 - lo) / (hi - lo)))
            else:
                self.net[-1].bias.fill_(1.0)
        rho0 = per_dim(groups, dict(zip(GROUP_NAMES, config.rho, strict=True)))
        rho_param = _logit((rho0 / RHO_MAX).clamp(1e-4, 1 - 1e-4))
        if config.learn_rho:
            self.rho_logit = nn.Parameter(rho_param)
        else:
            self.register_buffer("rho_logit", rho_param)

    def multiplier(self, h: torch.Tensor) -> torch.Tensor:
        if not self.config.learn_scale:
            return torch.ones(*h.shape[:2], self.groups.action_dim, dtype=h.dtype, device=h.device)
        raw = self.net(h.detach() if self.config.detach_hidden else h)
        if self.config.bound_fn == "sigmoid":
            return self.lower + (self.upper - self.lower) * torch.sigmoid(raw)
        return torch.maximum(torch.minimum(raw, self.upper), self.lower)

    def rho(self) -> torch.Tensor:
        return RHO_MAX * torch.sigmoid(self.rho_logit)

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(sigma [B, C, D], rho [D]) for decoder hiddens h [B, C, d_h]."""
        return self.config.sigma_base * self.multiplier(h), self.rho()

    def law(self, h: torch.Tensor, *, scale: float | None = None) -> StructuredLaw:
        """The law for hiddens h [B, C, d_h]: sigma = scale * multiplier(h) (scale: sigma_base
        when None; in-chain, the step's own std), rho per dimension."""
        base = self.config.sigma_base if scale is None else scale
        return StructuredLaw(base * self.multiplier(h), self.rho())


class GaussianNoise(nn.Module):
    """The action-space Gaussian baseline: sigma fixed, or learnable (one log-sigma per dim)."""

    def __init__(self, action_dim: int, sigma: float = SIGMA_NORMALISED, *, learnable: bool = False) -> None:
        super().__init__()
        if not sigma > 0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        log_sigma = torch.full((action_dim,), math.log(sigma))
        if learnable:
            self.log_sigma = nn.Parameter(log_sigma)
        else:
            self.register_buffer("log_sigma", log_sigma)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return torch.exp(self.log_sigma).expand(*h.shape[:2], -1)

    def law(self, h: torch.Tensor) -> GaussianLaw:
        """The law for a batch of hiddens h [B, C, d_h] (only their shape is read)."""
        return GaussianLaw(self(h))
