"""The Euler ODE of a flow policy (paper Eq. 1) and the flow-matching loss.

Conventions: t runs from 1 (noise x1 ~ N(0, I)) to 0 (clean chunk) in T steps of delta = 1/T,
    x_{t - delta} = x_t - delta * v(x_t, t, o).
Training interpolates x_t = t * x1 + (1 - t) * x0, whose velocity is d x_t / d t = x1 - x0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from structrl.models.base import FlowModel
from structrl.rng import Generator, randn


@dataclass
class FlowTrace:
    """The result of integrating the ODE.

    states[k] is the chunk after k Euler steps: states[0] = x1, states[T] = x0 (clean) for the
    full ODE (a partial integration starts and stops at other states). times[k] is the flow time
    of states[k] (1 - k / T). hidden is the decoder's hidden from the last velocity evaluation
    (the one producing states[-1]), [B, C, d_h].
    """

    states: list[torch.Tensor]
    times: list[float]
    hidden: torch.Tensor

    @property
    def x0(self) -> torch.Tensor:
        return self.states[-1]

    @property
    def steps(self) -> int:
        return len(self.states) - 1


def flow_times(steps: int) -> list[float]:
    """[1, 1 - 1/T, ..., 1/T, 0]: the flow time of each Euler state."""
    if steps < 1:
        raise ValueError(f"the number of denoising steps must be >= 1, got {steps}")
    return [1.0 - k / steps for k in range(steps + 1)]


def euler_step(
    model: FlowModel, x_t: torch.Tensor, t: float, delta: float, ctx: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One Euler step from time t: (x_{t-delta}, v, h)."""
    v, h = model.velocity(x_t, torch.tensor(t, dtype=x_t.dtype, device=x_t.device), ctx)
    return x_t - delta * v, v, h


def euler_integrate(
    model: FlowModel,
    ctx: torch.Tensor,
    x_start: torch.Tensor,
    steps: int,
    *,
    start_step: int = 0,
    stop_step: int | None = None,
) -> FlowTrace:
    """Integrate from Euler state `start_step` (x_start at time 1 - start_step/T) to state
    `stop_step` (None: T, i.e. down to t = 0).

    With start_step = 0 this is the full ODE from x1; with start_step = T - n it replays the
    last n steps from a stored state x_{t_n} (last-step replay); a stop_step < T ends early, at
    a state where a sampler injects noise or jumps. `states[-1]` is then x at `stop_step`.
    """
    times = flow_times(steps)
    stop = steps if stop_step is None else stop_step
    if not 0 <= start_step < stop <= steps:
        raise ValueError(f"need 0 <= start_step < stop_step <= {steps}, got {start_step} and {stop}")
    delta = 1.0 / steps
    x = x_start
    states = [x]
    h = None
    for k in range(start_step, stop):
        x, _, h = euler_step(model, x, times[k], delta, ctx)
        states.append(x)
    assert h is not None
    return FlowTrace(states=states, times=times[start_step : stop + 1], hidden=h)


def sample_noise(
    batch: int,
    chunk_size: int,
    action_dim: int,
    *,
    generator: Generator = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """x1 ~ N(0, I) of shape [B, C, D]."""
    return randn((batch, chunk_size, action_dim), generator, device=device)


def euler_sample(
    model: FlowModel,
    ctx: torch.Tensor,
    steps: int,
    *,
    x1: torch.Tensor | None = None,
    generator: Generator = None,
) -> FlowTrace:
    """The deterministic ODE from x1 (drawn when not given) to the clean chunk."""
    if x1 is None:
        x1 = sample_noise(ctx.shape[0], model.chunk_size, model.action_dim, generator=generator, device=ctx.device)
    return euler_integrate(model, ctx, x1, steps)


def flow_matching_loss(
    model: FlowModel,
    ctx: torch.Tensor,
    x0: torch.Tensor,
    *,
    x1: torch.Tensor,
    t: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-sample conditional flow-matching loss [B].

    loss_b = mean over valid (c, d) of (v(x_t, t) - (x1 - x0))^2, x_t = t x1 + (1 - t) x0.
    `mask` [B, C] is True at padded chunk positions, which are excluded.
    """
    tb = t.view(-1, 1, 1)
    x_t = tb * x1 + (1.0 - tb) * x0
    v, _ = model.velocity(x_t, t, ctx)
    err = (v - (x1 - x0)).pow(2).mean(dim=-1)  # [B, C]
    if mask is None:
        return err.mean(dim=-1)
    valid = (~mask).float()
    return (err * valid).sum(-1) / valid.sum(-1).clamp_min(1.0)


def sample_flow_time(batch: int, *, generator: torch.Generator | None = None, device="cpu") -> torch.Tensor:
    """Training times t ~ U(0, 1), kept away from exactly 0 so x_t is never the clean chunk."""
    return torch.rand(batch, generator=generator, device=device) * 0.999 + 0.001
