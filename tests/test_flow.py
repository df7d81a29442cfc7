"""The Euler ODE and the flow-matching loss against closed forms and hand computations."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from structrl.envs.groups import ActionGroups
from structrl.flow import euler_integrate, euler_sample, flow_matching_loss, flow_times
from structrl.models import FlowModel, FlowModelConfig, Observation, TransformerFlow


class AnalyticField(FlowModel):
    """A velocity field given by a function of (x, t); ctx is ignored."""

    def __init__(self, fn, chunk_size=4, action_dim=3):
        super().__init__()
        self.fn = fn
        self.chunk_size, self.action_dim = chunk_size, action_dim
        self.hidden_dim = self.context_dim = 2
        self.action_groups = ActionGroups(pos=tuple(range(action_dim)), rot=(), grip=())

    def encode(self, obs):
        return torch.zeros(obs.batch_size, 1, 2)

    def velocity(self, x_t, t, ctx):
        return self.fn(x_t, t), torch.zeros(*x_t.shape[:2], 2)


def test_flow_times():
    assert flow_times(4) == [1.0, 0.75, 0.5, 0.25, 0.0]
    with pytest.raises(ValueError, match="denoising steps"):
        flow_times(0)


@pytest.mark.parametrize("steps", [1, 2, 5, 10])
def test_straight_line_field_is_integrated_exactly(steps):
    # v = (x - c) / t is the optimal-transport flow to the point c: x_t = c + t (x1 - c).
    # Euler is exact on straight lines, so every intermediate state is on the line.
    c = torch.tensor([0.3, -1.2, 2.0])
    model = AnalyticField(lambda x, t: (x - c) / t.view(-1, 1, 1))
    x1 = torch.randn(6, 4, 3, generator=torch.Generator().manual_seed(0))
    trace = euler_sample(model, model.encode(Observation(state=torch.zeros(6, 1))), steps, x1=x1)
    for x, t in zip(trace.states, trace.times, strict=True):
        torch.testing.assert_close(x, c + t * (x1 - c), rtol=1e-5, atol=1e-5)
    assert trace.steps == steps and len(trace.states) == steps + 1


def test_linear_field_matches_discrete_and_continuous_solutions():
    # v = a x: the backward Euler recursion gives x0 = x1 (1 - a/T)^T exactly, and the ODE
    # dx/dt = a x integrated from t=1 to 0 gives x1 exp(-a); the gap shrinks like 1/T.
    a = 0.7
    model = AnalyticField(lambda x, t: a * x)
    x1 = torch.randn(3, 4, 3, dtype=torch.float64)
    errors = []
    for steps in (2, 4, 8, 16, 32):
        x0 = euler_integrate(model, None, x1, steps).x0
        torch.testing.assert_close(x0, x1 * (1 - a / steps) ** steps)
        errors.append((x0 - x1 * math.exp(-a)).abs().max().item())
    ratios = [e0 / e1 for e0, e1 in itertools.pairwise(errors)]
    assert all(1.95 < r < 2.3 for r in ratios), ratios  # first-order convergence


def test_replay_from_a_stored_state_reproduces_the_tail():
    model = TransformerFlow(FlowModelConfig(state_dim=5, action_dim=3, chunk_size=4, width=32, depth=1, heads=2))
    ctx = model.encode(Observation(state=torch.randn(2, 5)))
    gen = torch.Generator().manual_seed(1)
    full = euler_sample(model, ctx, 5, generator=gen)
    for n in (1, 2, 5):
        tail = euler_integrate(model, ctx, full.states[5 - n], 5, start_step=5 - n)
        torch.testing.assert_close(tail.x0, full.x0)
        torch.testing.assert_close(tail.hidden, full.hidden)
    assert full.hidden.shape == (2, 4, 32)


def test_an_integration_stopped_early_is_the_prefix_of_the_full_one():
    model = TransformerFlow(FlowModelConfig(state_dim=5, action_dim=3, chunk_size=4, width=32, depth=1, heads=2))
    ctx = model.encode(Observation(state=torch.randn(2, 5)))
    full = euler_sample(model, ctx, 5, generator=torch.Generator().manual_seed(2))
    for start, stop in ((0, 1), (0, 3), (1, 4), (2, 5)):
        part = euler_integrate(model, ctx, full.states[start], 5, start_step=start, stop_step=stop)
        assert part.times == full.times[start : stop + 1] and len(part.states) == stop - start + 1
        for x, y in zip(part.states, full.states[start : stop + 1], strict=True):
            torch.testing.assert_close(x, y, rtol=0, atol=0)
    with pytest.raises(ValueError, match="start_step < stop_step"):
        euler_integrate(model, ctx, full.states[0], 5, start_step=2, stop_step=2)


def test_sampler_is_deterministic_given_x1():
    model = TransformerFlow(FlowModelConfig(state_dim=5, action_dim=3, chunk_size=4, width=32, depth=1, heads=2))
    ctx = model.encode(Observation(state=torch.randn(2, 5)))
    a = euler_sample(model, ctx, 4, generator=torch.Generator().manual_seed(3)).x0
    b = euler_sample(model, ctx, 4, generator=torch.Generator().manual_seed(3)).x0
    c = euler_sample(model, ctx, 4, generator=torch.Generator().manual_seed(4)).x0
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, c)


def test_flow_matching_loss_hand_computed():
    # v(x, t) = 2 x. One sample, C=2, D=1: x0 = [1, 3], x1 = [0, 1], t = 0.5.
    # x_t = 0.5 x1 + 0.5 x0 = [0.5, 2]; v = [1, 4]; target x1 - x0 = [-1, -2];
    # squared errors [4, 36]; mean = 20. With position 1 padded: 4.
    model = AnalyticField(lambda x, t: 2 * x, chunk_size=2, action_dim=1)
    x0 = torch.tensor([[[1.0], [3.0]]])
    x1 = torch.tensor([[[0.0], [1.0]]])
    t = torch.tensor([0.5])
    ctx = model.encode(Observation(state=torch.zeros(1, 1)))
    assert flow_matching_loss(model, ctx, x0, x1=x1, t=t).item() == pytest.approx(20.0)
    mask = torch.tensor([[False, True]])
    assert flow_matching_loss(model, ctx, x0, x1=x1, t=t, mask=mask).item() == pytest.approx(4.0)


def test_flow_matching_loss_is_zero_for_the_true_field():
    # For a single target x0 = c the conditional velocity x1 - x0 equals (x_t - c) / t.
    c = torch.tensor([0.5, -0.5])
    model = AnalyticField(lambda x, t: (x - c) / t.view(-1, 1, 1), chunk_size=3, action_dim=2)
    x1 = torch.randn(8, 3, 2)
    loss = flow_matching_loss(model, None, c.expand(8, 3, 2), x1=x1, t=torch.rand(8) * 0.9 + 0.1)
    assert loss.abs().max().item() < 1e-10


def test_transformer_velocity_with_one_shared_time_matches_a_time_per_row():
    # samplers pass a 0-d t, embedded once and broadcast; the reference is t repeated per row
    cfg = FlowModelConfig(state_dim=9, action_dim=7, chunk_size=5, width=32, depth=2, heads=2)
    model = TransformerFlow(cfg).eval()
    torch.nn.init.normal_(model.modulation.weight, std=0.1)  # zero-init would hide the time path
    g = torch.Generator().manual_seed(3)
    ctx = model.encode(Observation(state=torch.randn(6, 9, generator=g)))
    x = torch.randn(6, 5, 7, generator=g)
    for t in (1.0, 0.5, 0.25):
        v0, h0 = model.velocity(x, torch.tensor(t), ctx)
        v1, h1 = model.velocity(x, torch.full((6,), t), ctx)
        torch.testing.assert_close(v0, v1, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(h0, h1, rtol=1e-5, atol=1e-6)
    v_early, v_late = (model.velocity(x, torch.tensor(t), ctx)[0] for t in (1.0, 0.25))
    assert not torch.allclose(v_early, v_late)


def test_transformer_velocity_matches_a_plain_adaln_transformer():
    # reference: the textbook adaLN-modulated pre-norm block, written out op by op from the
    # model's own weights (no fused multiply-adds, modulation per row)
    cfg = FlowModelConfig(state_dim=9, action_dim=7, chunk_size=5, width=32, depth=2, heads=2)
    model = TransformerFlow(cfg).eval()
    torch.nn.init.normal_(model.modulation.weight, std=0.1)
    g = torch.Generator().manual_seed(4)
    ctx = model.encode(Observation(state=torch.randn(3, 9, generator=g)))
    x_t, t = torch.randn(3, 5, 7, generator=g), torch.tensor([0.9, 0.5, 0.1])

    def reference():
        from torch.nn import functional as F

        from structrl.models.state_flow import timestep_embedding

        w = cfg.width
        temb = model.time_mlp(timestep_embedding(t, w))
        x = torch.cat([ctx, model.action_in(x_t) + model.pos_emb], dim=1)
        for i, blk in enumerate(model.blocks):
            s1, b1, g1, s2, b2, g2 = model.modulation(temb)[:, None, 6 * w * i : 6 * w * (i + 1)].chunk(6, dim=-1)
            y = F.layer_norm(x, (w,)) * (1 + s1) + b1
            q, k, v = blk.qkv(y).chunk(3, dim=-1)
            heads = [slice(h * w // 2, (h + 1) * w // 2) for h in range(2)]
            att = torch.cat([torch.softmax(q[..., s] @ k[..., s].transpose(1, 2) / (w // 2) ** 0.5, -1) @ v[..., s]
                             for s in heads], dim=-1)  # fmt: skip
            x = x + (1 + g1) * blk.proj(att)
            x = x + (1 + g2) * blk.mlp(F.layer_norm(x, (w,)) * (1 + s2) + b2)
        h = model.norm_out(x[:, -5:])
        return model.action_out(h), h

    with torch.no_grad():
        v, h = model.velocity(x_t, t, ctx)
        v_ref, h_ref = reference()
    torch.testing.assert_close(v, v_ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(h, h_ref, rtol=1e-5, atol=1e-5)
