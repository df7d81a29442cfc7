"""Chunk-level GAE and the PPO loss against slow reference loops and hand computations."""

from __future__ import annotations

import pytest
import torch

from structrl.algos import PPOLossConfig, gae, ppo_loss


def slow_gae(rewards, values, dones, truncated, bootstrap, gamma, lam):
    n, t_len = rewards.shape
    adv = torch.zeros(n, t_len, dtype=torch.float64)
    for i in range(n):
        running = 0.0
        for t in reversed(range(t_len)):
            if dones[i, t]:
                next_v, carry = 0.0, 0.0
            elif truncated[i, t]:
                next_v, carry = bootstrap[i, t].item(), 0.0
            else:
                next_v, carry = values[i, t + 1].item(), 1.0
            delta = rewards[i, t].item() + gamma * next_v - values[i, t].item()
            running = delta + gamma * lam * carry * running
            adv[i, t] = running
    return adv


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize(("gamma", "lam"), [(0.99, 0.95), (0.9, 1.0), (1.0, 0.0)])
def test_gae_matches_a_slow_loop(seed, gamma, lam):
    g = torch.Generator().manual_seed(seed)
    n, t = 4, 9
    rewards = torch.randn(n, t, generator=g, dtype=torch.float64)
    values = torch.randn(n, t + 1, generator=g, dtype=torch.float64)
    dones = torch.rand(n, t, generator=g) < 0.15
    truncated = (torch.rand(n, t, generator=g) < 0.15) & ~dones
    bootstrap = torch.randn(n, t, generator=g, dtype=torch.float64)
    adv, ret = gae(rewards, values, dones, gamma=gamma, lam=lam, truncated=truncated, bootstrap=bootstrap)
    ref = slow_gae(rewards, values, dones, truncated, bootstrap, gamma, lam)
    torch.testing.assert_close(adv, ref)
    torch.testing.assert_close(ret, ref + values[:, :-1])


def test_gae_hand_computed():
    # T = 2, no dones: delta_1 = 1 + 0.5*3 - 2 = 0.5; delta_0 = 0 + 0.5*2 - 1 = 0;
    # A_1 = 0.5; A_0 = 0 + 0.5 * 0.5 * 0.5 = 0.125
    adv, ret = gae(torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0, 2.0, 3.0]]), torch.zeros(1, 2), gamma=0.5, lam=0.5)
    torch.testing.assert_close(adv, torch.tensor([[0.125, 0.5]]))
    torch.testing.assert_close(ret, torch.tensor([[1.125, 2.5]]))


def slow_ppo(logp, old, adv, v, old_v, ret, clip, vclip, vcoef):
    pol, val = 0.0, 0.0
    n = len(logp)
    for i in range(n):
        r = torch.exp(logp[i] - old[i]).item()
        pol += -min(r * adv[i].item(), max(min(r, 1 + clip), 1 - clip) * adv[i].item())
        vc = old_v[i].item() + max(min(v[i].item() - old_v[i].item(), vclip), -vclip)
        val += 0.5 * max((v[i].item() - ret[i].item()) ** 2, (vc - ret[i].item()) ** 2)
    return pol / n, val / n, pol / n + vcoef * val / n


def test_ppo_loss_matches_a_slow_loop():
    g = torch.Generator().manual_seed(0)
    b = 64
    old = torch.randn(b, generator=g, dtype=torch.float64)
    logp = old + 0.3 * torch.randn(b, generator=g, dtype=torch.float64)
    adv = torch.randn(b, generator=g, dtype=torch.float64)
    v, old_v, ret = (torch.randn(b, generator=g, dtype=torch.float64) for _ in range(3))
    cfg = PPOLossConfig(clip=0.2, value_clip=0.2, value_coef=0.5, normalize_advantages=False)
    out = ppo_loss(logp, old, adv, v, old_v, ret, cfg)
    pol, val, tot = slow_ppo(logp, old, adv, v, old_v, ret, 0.2, 0.2, 0.5)
    assert out["loss_policy"].item() == pytest.approx(pol)
    assert out["loss_value"].item() == pytest.approx(val)
    assert out["loss"].item() == pytest.approx(tot)
    ratio = torch.exp(logp - old)
    assert out["clip_fraction"].item() == pytest.approx(((ratio - 1).abs() > 0.2).double().mean().item())


def slow_normalise(adv):
    """(A - mean) / (std + 1e-8) with the sample (n - 1) standard deviation, one element at a time."""
    xs = [a.item() for a in adv]
    mean = sum(xs) / len(xs)
    std = (sum((x - mean) ** 2 for x in xs) / (len(xs) - 1)) ** 0.5
    return torch.tensor([(x - mean) / (std + 1e-8) for x in xs], dtype=torch.float64)


def _loss_inputs(seed, b=64):
    g = torch.Generator().manual_seed(seed)
    old = torch.randn(b, generator=g, dtype=torch.float64)
    logp = old + 0.3 * torch.randn(b, generator=g, dtype=torch.float64)
    adv = 3.0 + 5.0 * torch.randn(b, generator=g, dtype=torch.float64)  # mean 3, std 5: far from normalised
    v, old_v, ret = (torch.randn(b, generator=g, dtype=torch.float64) for _ in range(3))
    return logp, old, adv, v, old_v, ret


@pytest.mark.parametrize("seed", range(3))
def test_ppo_loss_with_normalised_advantages_matches_a_slow_loop(seed):
    logp, old, adv, v, old_v, ret = _loss_inputs(seed)
    logp.requires_grad_(True)
    cfg = PPOLossConfig(clip=0.2, value_clip=0.2, value_coef=0.5, normalize_advantages=True)
    out = ppo_loss(logp, old, adv, v, old_v, ret, cfg)
    norm = slow_normalise(adv)
    pol, val, tot = slow_ppo(logp.detach(), old, norm, v, old_v, ret, 0.2, 0.2, 0.5)
    assert out["loss_policy"].item() == pytest.approx(pol)
    assert out["loss_value"].item() == pytest.approx(val)
    assert out["loss"].item() == pytest.approx(tot)
    # the raw advantages give another surrogate: normalisation is what the loss above depends on
    assert slow_ppo(logp.detach(), old, adv, v, old_v, ret, 0.2, 0.2, 0.5)[0] != pytest.approx(pol)
    # closed-form gradient of the surrogate in log pi: -r A_hat / B where the unclipped term is the
    # minimum, 0 where the clipped (constant) term is
    out["loss_policy"].backward()
    r = torch.exp(logp.detach() - old)
    clipped = ((norm > 0) & (r > 1.2)) | ((norm < 0) & (r < 0.8))
    ref_grad = torch.where(clipped, torch.zeros_like(r), -r * norm / len(r))
    torch.testing.assert_close(logp.grad, ref_grad)
    # a single chunk has no spread to normalise by: its advantage is used as it is
    one = ppo_loss(logp[:1].detach(), old[:1], adv[:1], v[:1], old_v[:1], ret[:1], cfg)
    assert one["loss_policy"].item() == pytest.approx(slow_ppo(logp[:1].detach(), old[:1], adv[:1], v[:1],
                                                               old_v[:1], ret[:1], 0.2, 0.2, 0.5)[0])  # fmt: skip


def test_ppo_loss_entropy_term_matches_a_slow_loop():
    logp, old, adv, v, old_v, ret = _loss_inputs(7)
    g = torch.Generator().manual_seed(8)
    entropy = (2.0 + torch.randn(len(logp), generator=g, dtype=torch.float64)).requires_grad_(True)
    cfg = PPOLossConfig(clip=0.2, value_clip=None, value_coef=0.5, entropy_coef=0.01, normalize_advantages=False)
    out = ppo_loss(logp, old, adv, v, old_v, ret, cfg, entropy=entropy)
    pol, val, _ = slow_ppo(logp, old, adv, v, old_v, ret, 0.2, float("inf"), 0.5)  # no value clip
    mean_entropy = sum(e.item() for e in entropy) / len(entropy)
    assert out["loss_entropy"].item() == pytest.approx(-mean_entropy)
    assert out["entropy"].item() == pytest.approx(mean_entropy)
    assert out["loss"].item() == pytest.approx(pol + 0.5 * val - 0.01 * mean_entropy)
    # a bonus: descending the loss raises every sample's entropy, each by coef / B
    out["loss"].backward()
    torch.testing.assert_close(entropy.grad, torch.full_like(entropy, -0.01 / len(entropy)))
    # without entropies the term is 0 and the loss is the rest
    plain = ppo_loss(logp, old, adv, v, old_v, ret, cfg)
    assert plain["loss_entropy"].item() == 0 and plain["loss"].item() == pytest.approx(pol + 0.5 * val)


def test_ppo_loss_at_the_rollout_policy():
    # ratio 1: the surrogate is -mean(normalised advantage) = 0, KL 0, nothing clipped
    lp = torch.randn(10)
    out = ppo_loss(lp, lp.clone(), torch.randn(10), torch.zeros(10), torch.zeros(10), torch.zeros(10), PPOLossConfig())
    assert abs(out["loss_policy"].item()) < 1e-6
    assert out["approx_kl"].item() == 0 and out["clip_fraction"].item() == 0


def test_gae_shape_check():
    with pytest.raises(ValueError, match="values must be"):
        gae(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2, 3), gamma=0.9, lam=0.9)
