"""Action-space noise against independent references (torch.distributions, closed forms, hand sums)."""

from __future__ import annotations

import math

import pytest
import torch
from torch.distributions import MultivariateNormal, Normal

from structrl.envs.groups import action_groups
from structrl.noise import (
    GaussianLaw,
    GaussianNoise,
    RegularizerWeights,
    StructuredLaw,
    StructuredNoiseConfig,
    StructuredNoiseHead,
    ar1_filter,
    ar1_sample,
    ar1_whiten,
    gaussian_entropy,
    gaussian_log_prob,
    noise_regularizer,
    structured_entropy,
    structured_log_prob,
)


def reference_covariance(sigma_b: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """diag(sigma) R diag(sigma) over vec(Delta) with R_ij = rho_d^|i-j| within dimension d."""
    c, d = sigma_b.shape
    cov = torch.zeros(c * d, c * d, dtype=torch.float64)
    for i in range(c):
        for j in range(c):
            for k in range(d):
                cov[i * d + k, j * d + k] = sigma_b[i, k] * sigma_b[j, k] * rho[k] ** abs(i - j)
    return cov


@pytest.mark.parametrize("seed", range(6))
def test_structured_log_prob_equals_multivariate_normal(seed):
    g = torch.Generator().manual_seed(seed)
    b, c, d = (int(x) for x in torch.randint(1, 7, (3,), generator=g))
    sigma = torch.rand(b, c, d, generator=g, dtype=torch.float64) * 0.5 + 0.05
    rho = torch.rand(d, generator=g, dtype=torch.float64) * 0.99
    delta = torch.randn(b, c, d, generator=g, dtype=torch.float64) * 0.3
    ours = structured_log_prob(delta, sigma, rho)
    for i in range(b):
        ref = MultivariateNormal(torch.zeros(c * d, dtype=torch.float64), reference_covariance(sigma[i], rho))
        assert ours[i].item() == pytest.approx(ref.log_prob(delta[i].reshape(-1)).item(), rel=1e-9, abs=1e-9)
        h_ref = ref.entropy().item()
        assert structured_entropy(sigma[i : i + 1], rho).item() == pytest.approx(h_ref, rel=1e-9, abs=1e-9)


def test_structured_log_prob_float32_tolerance():
    g = torch.Generator().manual_seed(0)
    sigma = torch.rand(4, 5, 7, generator=g) * 0.3 + 0.05
    rho = torch.tensor([0.8, 0.8, 0.8, 0.6, 0.6, 0.6, 0.7])
    delta = torch.randn(4, 5, 7, generator=g) * 0.1
    ref = structured_log_prob(delta.double(), sigma.double(), rho.double())
    torch.testing.assert_close(structured_log_prob(delta, sigma, rho).double(), ref, rtol=1e-5, atol=1e-4)


def test_rho_zero_reduces_to_gaussian():
    g = torch.Generator().manual_seed(1)
    sigma = torch.rand(3, 4, 2, generator=g, dtype=torch.float64) + 0.1
    delta = torch.randn(3, 4, 2, generator=g, dtype=torch.float64)
    ref = Normal(torch.zeros_like(sigma), sigma).log_prob(delta).sum(dim=(1, 2))
    torch.testing.assert_close(structured_log_prob(delta, sigma, torch.zeros(2, dtype=torch.float64)), ref)
    torch.testing.assert_close(gaussian_log_prob(delta, sigma), ref)
    ref_scalar = Normal(0.0, 0.3).log_prob(delta).sum(dim=(1, 2))
    torch.testing.assert_close(gaussian_log_prob(delta, 0.3), ref_scalar)


@pytest.mark.parametrize("rho", [0.0, 0.3, 0.8, 0.95])
def test_ar1_sample_statistics(rho):
    n, c = 40_000, 6
    sigma = torch.full((n, c, 2), 0.5, dtype=torch.float64)
    eps = ar1_sample(sigma, torch.tensor([rho, rho], dtype=torch.float64), torch.Generator().manual_seed(7)) / 0.5
    # Lag-1 sample correlation over all adjacent pairs (n * (c-1) * 2 of them, but pairs in one
    # sequence are dependent: use only n independent pairs' count for the tolerance).
    x, y = eps[:, :-1].reshape(-1), eps[:, 1:].reshape(-1)
    corr = (x * y).mean() / torch.sqrt((x * x).mean() * (y * y).mean())
    se_corr = (1 - rho**2) / math.sqrt(2 * n)  # standard error from n independent pairs per dim
    assert abs(corr.item() - rho) < 6 * se_corr + 1e-3
    var = eps.var(dim=0)  # [C, D]: unit marginal variance at every chunk position
    se_var = math.sqrt(2 / n)
    assert (var - 1).abs().max().item() < 6 * se_var


def test_ar1_filter_and_whiten_are_inverse():
    z = torch.randn(3, 5, 4, dtype=torch.float64)
    rho = torch.tensor([0.0, 0.5, 0.9, 0.3], dtype=torch.float64)
    torch.testing.assert_close(ar1_whiten(ar1_filter(z, rho), rho), z)


def test_regularizer_hand_computed():
    # B=1, C=2, D=2: sigma = [[1, 1], [1, 3]].
    sigma = torch.tensor([[[1.0, 1.0], [1.0, 3.0]]], dtype=torch.float64)
    # entropy: row 1 p = (1/2, 1/2): H = log 2; row 2 p = (1/4, 3/4): H = -(1/4 log 1/4 + 3/4 log 3/4)
    h2 = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    ent = math.log(2) - (math.log(2) + h2) / 2
    # budget: ||sigma||_F = sqrt(12); target 0.5 * sqrt(4) = 1
    budget = (math.sqrt(12) - 1.0) ** 2
    # smooth: ||(0, 2)||^2 = 4
    w = RegularizerWeights(entropy=2.0, budget=3.0, smooth=5.0)
    out = noise_regularizer(sigma, 0.5, w)
    assert out["reg_entropy"].item() == pytest.approx(2.0 * ent)
    assert out["reg_budget"].item() == pytest.approx(3.0 * budget)
    assert out["reg_smooth"].item() == pytest.approx(5.0 * 4)
    assert out["loss"].item() == pytest.approx(2.0 * ent + 3.0 * budget + 20.0)


def test_uniform_sigma_at_budget_has_zero_regularizer():
    out = noise_regularizer(torch.full((3, 5, 7), 0.2), 0.2)
    assert out["loss"].abs().item() < 1e-6


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: structured_log_prob(torch.zeros(1, 2, 3), torch.ones(1, 2, 3), torch.tensor([0.5, 1.0, 0.2])), "rho"),
        (lambda: structured_log_prob(torch.zeros(1, 2, 3), torch.ones(1, 2, 3), torch.tensor([-0.1, 0.0, 0.2])), "rho"),
        (lambda: structured_log_prob(torch.zeros(1, 2, 3), torch.zeros(1, 2, 3), torch.zeros(3)), "sigma"),
        (lambda: structured_log_prob(torch.zeros(1, 2, 3), torch.ones(1, 2, 4), torch.zeros(3)), "sigma shape"),
        (lambda: structured_log_prob(torch.zeros(1, 2, 3), torch.ones(1, 2, 3), torch.zeros(2)), "rho must have shape"),
        (lambda: structured_log_prob(torch.full((1, 2, 3), math.nan), torch.ones(1, 2, 3), torch.zeros(3)), "delta"),
        (lambda: ar1_sample(-torch.ones(1, 2, 3), torch.zeros(3)), "sigma"),
        (lambda: ar1_sample(torch.ones(1, 2, 3), torch.full((3,), math.nan)), "rho"),
        (lambda: gaussian_log_prob(torch.zeros(1, 2, 3), 0.0), "sigma"),
        (lambda: gaussian_log_prob(torch.zeros(1, 2, 3), torch.ones(4)), "sigma shape"),
        (lambda: gaussian_log_prob(torch.zeros(2, 3), 1.0), "delta must be"),
    ],
)
def test_bad_input_raises_naming_the_argument(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_noise_head_starts_at_sigma_base_and_respects_group_bounds():
    groups = action_groups("pd_ee_delta_pose")
    for bound_fn in ("sigmoid", "clip"):
        head = StructuredNoiseHead(16, groups, StructuredNoiseConfig(sigma_base=0.2, bound_fn=bound_fn))
        sigma, rho = head(torch.randn(4, 5, 16))
        torch.testing.assert_close(sigma, torch.full_like(sigma, 0.2))
        torch.testing.assert_close(rho, torch.tensor([0.8, 0.8, 0.8, 0.6, 0.6, 0.6, 0.7]))
        with torch.no_grad():
            head.net[-1].bias.fill_(100.0)
        sigma_hi, _ = head(torch.randn(4, 5, 16))
        torch.testing.assert_close(sigma_hi[0, 0], 0.2 * torch.tensor([2.0, 2, 2, 1.5, 1.5, 1.5, 3.0]))
        with torch.no_grad():
            head.net[-1].bias.fill_(-100.0)
        torch.testing.assert_close(head(torch.randn(1, 1, 16))[0][0, 0], torch.full((7,), 0.2 * 0.1))


def test_learnable_rho_stays_in_range_and_gets_gradients():
    groups = action_groups("pd_ee_delta_pose")
    head = StructuredNoiseHead(8, groups, StructuredNoiseConfig(learn_rho=True))
    sigma, rho = head(torch.randn(2, 5, 8))
    structured_log_prob(torch.randn(2, 5, 7) * 0.1, sigma, rho).sum().backward()
    assert head.rho_logit.grad is not None and head.rho_logit.grad.abs().sum() > 0
    assert ((rho >= 0) & (rho < 1)).all()


def test_gaussian_noise_module():
    fixed = GaussianNoise(7, 0.3)
    assert list(fixed.parameters()) == []
    torch.testing.assert_close(fixed(torch.zeros(2, 5, 3)), torch.full((2, 5, 7), 0.3))
    assert len(list(GaussianNoise(7, 0.3, learnable=True).parameters())) == 1


def test_gaussian_entropy_equals_the_normal_distributions():
    sigma = torch.rand(3, 5, 7, generator=torch.Generator().manual_seed(2), dtype=torch.float64) + 0.05
    ref = Normal(torch.zeros_like(sigma), sigma).entropy().sum(dim=(1, 2))
    torch.testing.assert_close(gaussian_entropy(sigma), ref)


def test_the_laws_draw_and_score_like_their_references():
    """Each law's log_prob and entropy against torch.distributions, and its draw against the
    pure function with the same generator (so a scheme's draws do not depend on which law it calls)."""
    g = torch.Generator().manual_seed(4)
    sigma = torch.rand(2, 4, 3, generator=g, dtype=torch.float64) * 0.5 + 0.05
    rho = torch.tensor([0.9, 0.3, 0.0], dtype=torch.float64)
    delta = torch.randn(2, 4, 3, generator=g, dtype=torch.float64) * 0.2
    gauss, struct = GaussianLaw(sigma), StructuredLaw(sigma, rho)
    torch.testing.assert_close(gauss.log_prob(delta), Normal(0.0, sigma).log_prob(delta).sum(dim=(1, 2)))
    torch.testing.assert_close(gauss.entropy(), Normal(0.0, sigma).entropy().sum(dim=(1, 2)))
    for i in range(2):
        mvn = MultivariateNormal(torch.zeros(12, dtype=torch.float64), reference_covariance(sigma[i], rho))
        assert struct.log_prob(delta)[i].item() == pytest.approx(mvn.log_prob(delta[i].reshape(-1)).item(), rel=1e-9)
        assert struct.entropy()[i].item() == pytest.approx(mvn.entropy().item(), rel=1e-9)
    seeded = lambda: torch.Generator().manual_seed(9)  # noqa: E731
    zeta = torch.randn(2, 4, 3, generator=seeded(), dtype=sigma.dtype)
    torch.testing.assert_close(gauss.draw(seeded()), sigma * zeta)
    torch.testing.assert_close(struct.draw(seeded()), ar1_sample(sigma, rho, seeded()))
    assert struct.rho is rho and gauss.rho is None


def test_the_heads_give_the_laws_of_their_parameters():
    groups = action_groups("pd_ee_delta_pose")
    head = StructuredNoiseHead(16, groups, StructuredNoiseConfig(sigma_base=0.2))
    h = torch.randn(3, 5, 16)
    sigma, rho = head(h)
    law = head.law(h)
    torch.testing.assert_close(law.sigma, sigma)
    torch.testing.assert_close(law.rho, rho)
    torch.testing.assert_close(head.law(h, scale=0.5).sigma, sigma / 0.2 * 0.5)  # in-chain: the step's own std
    gauss = GaussianNoise(7, 0.3).law(h)
    assert isinstance(gauss, GaussianLaw)
    torch.testing.assert_close(gauss.sigma, torch.full((3, 5, 7), 0.3))
