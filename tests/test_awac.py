"""AWAC math against slow loops and closed forms (paper App. E)."""

from __future__ import annotations

import pytest
import torch

from structrl.algos.awac import (
    AWACConfig,
    ChunkCritic,
    actor_loss,
    awac_weights,
    chunk_return,
    critic_losses,
    expectile_loss,
    make_target,
    polyak_update,
    q_target,
)


def test_chunk_return_and_target_match_a_loop():
    g = torch.Generator().manual_seed(0)
    rewards = torch.randn(64, 5, generator=g, dtype=torch.float64)
    steps = torch.randint(1, 6, (64,), generator=g)
    terminal = torch.rand(64, generator=g) < 0.3
    v_next = torch.randn(64, generator=g, dtype=torch.float64)
    gamma = 0.9
    want_r, want_y = [], []
    for b in range(64):
        r = sum(gamma**j * float(rewards[b, j]) for j in range(int(steps[b])))
        want_r.append(r)
        want_y.append(r + (0.0 if terminal[b] else gamma ** int(steps[b]) * float(v_next[b])))
    torch.testing.assert_close(chunk_return(rewards, steps, gamma), torch.tensor(want_r, dtype=torch.float64))
    torch.testing.assert_close(
        q_target(rewards, steps, terminal, v_next, gamma), torch.tensor(want_y, dtype=torch.float64)
    )
    # a full chunk bootstraps with gamma^C, as the paper writes it
    full = q_target(rewards[:1], torch.tensor([5]), torch.tensor([False]), v_next[:1], gamma)
    assert float(full) == pytest.approx(
        float(chunk_return(rewards[:1], torch.tensor([5]), gamma)) + gamma**5 * float(v_next[0])
    )


def test_expectile_loss_is_asymmetric_and_its_minimiser_is_the_expectile():
    diff = torch.tensor([-2.0, -0.5, 0.5, 2.0])
    torch.testing.assert_close(expectile_loss(diff, 0.7), torch.tensor([0.3 * 4, 0.3 * 0.25, 0.7 * 0.25, 0.7 * 4]))
    torch.testing.assert_close(expectile_loss(diff, 0.5), 0.5 * diff**2)
    q = torch.randn(2000, generator=torch.Generator().manual_seed(1), dtype=torch.float64) ** 2  # skewed
    # reference: the tau-expectile solves tau E[(q - v)+] = (1 - tau) E[(v - q)+], found by bisection
    lo, hi = float(q.min()), float(q.max())
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        f = 0.7 * (q - mid).clamp(min=0).mean() - 0.3 * (mid - q).clamp(min=0).mean()
        lo, hi = (mid, hi) if f > 0 else (lo, mid)
    v = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([v], max_iter=200, tolerance_grad=1e-12, tolerance_change=1e-14)

    def closure():
        opt.zero_grad()
        loss = expectile_loss(q - v, 0.7).mean()
        loss.backward()
        return loss

    opt.step(closure)
    assert float(v.detach()) == pytest.approx(0.5 * (lo + hi), abs=1e-6)
    assert float(v.detach()) > float(q.mean())  # tau > 0.5 lies above the mean


def test_weights_clip_and_carry_no_gradient_and_the_actor_gradient_is_minus_w_over_b():
    adv = torch.tensor([-10.0, -0.5, 0.0, 0.25, 10.0], requires_grad=True)
    w = awac_weights(adv, beta=0.5, clip=3.0)
    torch.testing.assert_close(w, torch.exp(torch.tensor([-3.0, -1.0, 0.0, 0.5, 3.0])))
    assert not w.requires_grad
    log_prob = torch.randn(5, requires_grad=True)
    terms = actor_loss(log_prob, adv, AWACConfig())
    terms.loss.backward()
    torch.testing.assert_close(log_prob.grad, -w / 5)
    assert adv.grad is None


def test_critic_losses_regress_both_q_to_y_and_v_to_the_expectile():
    g = torch.Generator().manual_seed(2)
    q1, q2, v, qt, y = (torch.randn(32, generator=g, requires_grad=i < 3) for i in range(5))
    terms = critic_losses(q1, q2, v, qt, y, AWACConfig(expectile=0.7))
    torch.testing.assert_close(terms.loss_q, 0.5 * ((q1 - y) ** 2 + (q2 - y) ** 2).mean())
    torch.testing.assert_close(terms.loss_v, expectile_loss(qt - v, 0.7).mean())
    (terms.loss_q + terms.loss_v).backward()
    torch.testing.assert_close(q1.grad, (q1 - y).detach() / 32)


def test_the_chunk_critic_reads_the_chunk_in_order_and_targets_track_by_polyak():
    torch.manual_seed(0)
    critic = ChunkCritic(feature_dim=8, state_dim=4, action_dim=3, hidden=32, gru=16)
    f, s = torch.randn(6, 8), torch.randn(6, 4)
    chunk = torch.randn(6, 5, 3)
    q1, q2 = critic.q(f, s, chunk)
    assert q1.shape == q2.shape == critic.v(f, s).shape == (6,)
    assert not torch.allclose(q1, q2)  # two independent heads
    assert not torch.allclose(critic.q(f, s, chunk.flip(1))[0], q1)  # order matters
    target = make_target(critic)
    assert all(not p.requires_grad for p in target.parameters())
    before = [p.clone() for p in target.parameters()]
    with torch.no_grad():
        for p in critic.parameters():
            p.add_(1.0)
    polyak_update(target, critic, 0.1)
    for b, t, c in zip(before, target.parameters(), critic.parameters(), strict=True):
        torch.testing.assert_close(t, 0.9 * b + 0.1 * c)


def test_the_learners_critic_path_equals_q_and_v_in_values_and_gradients():
    """`embed` + `value_of` + `twin_q` (one trunk pass, both heads in one product) against `v` and `q`."""
    torch.manual_seed(1)
    critic = ChunkCritic(feature_dim=8, state_dim=4, action_dim=3, hidden=32, gru=16)
    f, s, chunk = torch.randn(6, 8), torch.randn(6, 4), torch.randn(6, 5, 3)
    params = list(critic.parameters())
    q1, q2 = critic.q(f, s, chunk)
    v = critic.v(f, s)
    want = torch.autograd.grad((q1 * 1.5 - q2 + 0.3 * v).sum(), params)
    emb = critic.embed(torch.cat([f, s], dim=-1))
    q = critic.twin_q(emb, chunk)
    v_fast = critic.value_of(emb)
    assert q.shape == (6, 2)
    torch.testing.assert_close(q[:, 0], q1)
    torch.testing.assert_close(q[:, 1], q2)
    torch.testing.assert_close(v_fast, v)
    got = torch.autograd.grad((q[:, 0] * 1.5 - q[:, 1] + 0.3 * v_fast).sum(), params)
    for (name, _), a, b in zip(critic.named_parameters(), got, want, strict=True):
        torch.testing.assert_close(a, b, msg=lambda m, name=name: f"{name}: {m}")


def test_polyak_update_needs_matching_modules():
    with pytest.raises(ValueError, match="parameters"):
        polyak_update(ChunkCritic(8, 4, 3, hidden=8, gru=4), torch.nn.Linear(2, 2), 0.1)


def test_under_bf16_autocast_the_critic_runs_in_bf16_and_returns_float32_values_near_float32():
    """The learner's critic path under `torch.autocast(bfloat16)` (AWACUpdateConfig.critic_precision):
    V and Q come out float32 (the output layers run in float32), near the float32 path's values,
    and every parameter's gradient is float32 and points the float32 gradient's way."""
    torch.manual_seed(2)
    critic = ChunkCritic(feature_dim=64, state_dim=12, action_dim=7, hidden=256, gru=128)
    with torch.no_grad():
        critic.value.bias.fill_(30.0)  # values of the size returns reach: bf16 would round them to 0.125
    inputs, chunk = torch.randn(256, 76), 0.5 * torch.randn(256, 5, 7)
    params = list(critic.parameters())

    def forward():
        emb = critic.embed(inputs)
        q, v = critic.twin_q(emb, chunk), critic.value_of(emb)
        return q, v, torch.autograd.grad((q[:, 0] - 0.5 * q[:, 1] + v).pow(2).mean(), params)

    q32, v32, g32 = forward()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        q16, v16, g16 = forward()
    assert q16.dtype == v16.dtype == torch.float32
    assert not torch.equal(q16, q32) and not torch.equal(v16, v32)  # it did compute in bf16
    torch.testing.assert_close(v16, v32, rtol=0, atol=0.05)
    torch.testing.assert_close(q16, q32, rtol=0, atol=0.05)
    for (name, p), a, b in zip(critic.named_parameters(), g16, g32, strict=True):
        assert a.dtype == p.dtype == torch.float32, name
        rel = float((a - b).norm() / b.norm())
        cos = float(torch.nn.functional.cosine_similarity(a.flatten(), b.flatten(), dim=0))
        assert rel < 0.05 and cos > 0.998, (name, rel, cos)
