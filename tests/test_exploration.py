"""Exploration schemes: last-step replay, consistency variants, in-chain baselines, T = 1."""

from __future__ import annotations

import math

import pytest
import torch
from torch.distributions import Normal

from structrl.envs.groups import action_groups
from structrl.exploration import (
    CONSISTENCY_VARIANTS,
    ActionSpaceConfig,
    ActionSpaceScheme,
    consistency_variant,
    flow_sde_moments,
    make_scheme,
    method_names,
)
from structrl.flow import euler_sample, flow_times
from structrl.models import FlowModelConfig, Observation, TransformerFlow
from structrl.rng import RowGenerators, randn


def tiny_model(seed=0, chunk=5):
    torch.manual_seed(seed)
    g = action_groups("pd_ee_delta_pose")
    return TransformerFlow(
        FlowModelConfig(state_dim=6, action_dim=7, chunk_size=chunk, width=32, depth=2, heads=2, groups=g.to_dict())
    )


def ctx_for(model, b=8, seed=0):
    return model.encode(Observation(state=torch.randn(b, 6, generator=torch.Generator().manual_seed(seed))))


@pytest.mark.parametrize("name", method_names())
@pytest.mark.parametrize("steps", [1, 2, 4])
def test_replayed_log_prob_equals_rollout_log_prob(name, steps):
    model = tiny_model()
    scheme = make_scheme(name, model, denoise_steps=steps)
    with torch.no_grad():
        ctx = ctx_for(model)
        s = scheme.sample(model, ctx, torch.Generator().manual_seed(3))
        ev = scheme.evaluate(model, ctx, s)
    assert s.action.shape == (8, 5, 7) and s.log_prob.shape == (8,)
    assert torch.isfinite(s.log_prob).all()
    torch.testing.assert_close(ev.log_prob, s.log_prob, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("name", ["structrl", "gaussian"])
def test_action_space_chunk_is_clean_plus_noise(name):
    model = tiny_model()
    scheme = make_scheme(name, model, denoise_steps=4)
    with torch.no_grad():
        ctx = ctx_for(model)
        s = scheme.sample(model, ctx, torch.Generator().manual_seed(0))
        ode = euler_sample(model, ctx, 4, generator=torch.Generator().manual_seed(0))
        det = scheme.sample(model, ctx, torch.Generator().manual_seed(0), explore=False)
    torch.testing.assert_close(s.clean, ode.x0)  # the decoder stays a deterministic ODE
    torch.testing.assert_close(s.latent, ode.states[3])  # last-step replay stores x_{t_1}
    torch.testing.assert_close(det.action, ode.x0)
    assert (s.action - s.clean).abs().mean() > 0.05  # noise of scale ~0.2 was added


@pytest.mark.parametrize("n", [1, 2, 3])
def test_last_step_replay_gradients(n):
    model = tiny_model()
    scheme = ActionSpaceScheme(model, ActionSpaceConfig(denoise_steps=4, replay_depth=n))
    with torch.no_grad():
        s = scheme.sample(model, ctx_for(model), torch.Generator().manual_seed(0))
    latent = s.latent.clone().requires_grad_(True)
    s.latent = latent
    lp = scheme.log_prob(model, ctx_for(model), s)
    lp.sum().backward()
    assert latent.grad is None  # the stored state is a constant of the replay
    decoder = [p for name, p in model.named_parameters() if name.startswith(("blocks", "action_out", "action_in"))]
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in decoder)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in scheme.noise.parameters())


def test_replay_runs_only_the_last_n_steps():
    model = tiny_model()
    calls = []
    original = model.velocity

    def counting(x, t, ctx):
        calls.append(float(t.reshape(-1)[0]))
        return original(x, t, ctx)

    model.velocity = counting
    for n in (1, 2, 4):
        scheme = ActionSpaceScheme(model, ActionSpaceConfig(denoise_steps=4, replay_depth=n))
        with torch.no_grad():
            s = scheme.sample(model, ctx_for(model), torch.Generator().manual_seed(0))
        calls.clear()
        scheme.log_prob(model, ctx_for(model), s)
        assert calls == flow_times(4)[4 - n : 4]


def test_t1_stores_x1():
    model = tiny_model()
    scheme = make_scheme("structrl", model, denoise_steps=1)
    with torch.no_grad():
        s = scheme.sample(model, ctx_for(model), torch.Generator().manual_seed(5))
    x1 = torch.randn(8, 5, 7, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(s.latent, x1)
    assert (s.latent_index == 0).all()
    with torch.no_grad():
        v, _ = model.velocity(x1, torch.ones(8), ctx_for(model))
    torch.testing.assert_close(s.clean, x1 - v)


def test_consistency_variants():
    model = tiny_model()
    ctx = ctx_for(model)
    diffs = {}
    for name in CONSISTENCY_VARIANTS:
        scheme = ActionSpaceScheme(model, consistency_variant(name, denoise_steps=4))
        with torch.no_grad():
            gaps = []
            for seed in range(6):
                s = scheme.sample(model, ctx, torch.Generator().manual_seed(seed))
                gaps.append((scheme.log_prob(model, ctx, s) - s.log_prob).abs().max().item())
        diffs[name] = max(gaps)
    # consistent settings replay exactly what the rollout executed; mismatched ones do not
    assert diffs["last_last"] < 1e-3 and diffs["2ndlast_2ndlast"] < 1e-3
    assert diffs["2ndlast_last"] > 1e-2 and diffs["random_last"] > 1e-2
    with pytest.raises(ValueError, match="unknown consistency variant"):
        consistency_variant("first_first")


def test_random_depth_groups_mixed_batches():
    model = tiny_model()
    scheme = ActionSpaceScheme(model, ActionSpaceConfig(denoise_steps=4, random_depth=True, train_replay="euler"))
    ctx = ctx_for(model, b=4)
    with torch.no_grad():
        parts = [scheme.sample(model, ctx, torch.Generator().manual_seed(s)) for s in range(8)]
    depths = {int(p.latent_index[0]) for p in parts}
    assert len(depths) > 1
    cat = lambda f: torch.cat([getattr(p, f) for p in parts])  # noqa: E731
    from structrl.exploration import Sampled

    mixed = Sampled(action=cat("action"), clean=cat("clean"), latent=cat("latent"), latent_index=cat("latent_index"),
                    log_prob=cat("log_prob"), sigma=cat("sigma"))  # fmt: skip
    with torch.no_grad():
        lp = scheme.log_prob(model, ctx.repeat(8, 1, 1), mixed)
    torch.testing.assert_close(lp, mixed.log_prob, rtol=1e-5, atol=1e-4)


def test_per_group_puts_each_groups_rows_back_in_order():
    from structrl.exploration.base import per_group

    keys = torch.tensor([2, 0, 2, 1, 0])
    x = torch.arange(5.0)[:, None] * torch.ones(5, 3)

    def fn(key, rows):  # a row's output: its own value times its key, and the group's size
        part = x if rows is None else x[rows]
        return part * key, torch.full((len(part),), float(len(part)))

    scaled, size = per_group(keys, fn)
    torch.testing.assert_close(scaled, x * keys[:, None].float())  # the slow reference: row by row
    torch.testing.assert_close(size, torch.tensor([2.0, 2, 2, 1, 2]))
    whole = per_group(torch.full((5,), 3), lambda key, rows: (x if rows is None else x[rows],))
    assert whole[0] is x  # one group: the batch as it is, no copy


def reference_sde(x, v, t, t_next, a):
    """FACTS.md's Flow-SDE transition written out independently."""
    delta = t - t_next
    tp = t_next if t == 1.0 else t
    sigma_t = a * math.sqrt(t / (1 - tp))
    x0 = x - v * t
    x1 = x + v * (1 - t)
    mean = x0 * (1 - (t - delta)) + x1 * (t - delta - sigma_t**2 * delta / (2 * t))
    return mean, math.sqrt(delta) * sigma_t


@pytest.mark.parametrize("steps", [1, 3, 4, 10])
def test_flow_sde_moments_match_the_formula(steps):
    g = torch.Generator().manual_seed(steps)
    times = flow_times(steps)
    for k in range(steps):
        x, v = (
            torch.randn(2, 5, 7, generator=g, dtype=torch.float64),
            torch.randn(2, 5, 7, generator=g, dtype=torch.float64),
        )
        t, tn = times[k], times[k + 1]
        mean, std = flow_sde_moments(x, v, t, t - tn, tn, 0.5)
        ref_mean, ref_std = reference_sde(x, v, t, tn, 0.5)
        torch.testing.assert_close(mean, ref_mean)
        assert std == pytest.approx(ref_std)
        # with the noise term removed the mean is the Euler step x - delta v
        ode, _ = flow_sde_moments(x, v, t, t - tn, tn, 1e-12)
        torch.testing.assert_close(ode, x - (t - tn) * v)
    # at t = 1 the next time is used in the denominator
    assert flow_sde_moments(torch.zeros(1), torch.zeros(1), 1.0, 0.25, 0.75, 0.5)[1] == pytest.approx(
        math.sqrt(0.25) * 0.5 * math.sqrt(1 / 0.25)
    )


def test_flow_sde_log_prob_is_the_one_step_gaussian():
    model = tiny_model()
    scheme = make_scheme("flow_sde", model, denoise_steps=4)
    ctx = ctx_for(model)
    with torch.no_grad():
        s = scheme.sample(model, ctx, torch.Generator().manual_seed(2))
        k = int(s.latent_index[0])
        t, tn = flow_times(4)[k], flow_times(4)[k + 1]
        v, _ = model.velocity(s.latent, torch.full((8,), t), ctx)
    mean, std = reference_sde(s.latent.double(), v.double(), t, tn, 0.5)
    ref = Normal(mean, std).log_prob(s.target.double()).sum(dim=(1, 2))
    torch.testing.assert_close(s.log_prob.double(), ref, rtol=1e-5, atol=1e-3)
    # the chain continues deterministically after the stochastic step
    x = s.target
    with torch.no_grad():
        for j in range(k + 1, 4):
            tt = flow_times(4)[j]
            x = x - 0.25 * model.velocity(x, torch.full((8,), tt), ctx)[0]
    torch.testing.assert_close(x, s.action)


def test_flow_sde_never_last():
    model = tiny_model()
    scheme = make_scheme("flow_sde", model, denoise_steps=3, never_last=True)
    with torch.no_grad():
        ks = {
            int(scheme.sample(model, ctx_for(model), torch.Generator().manual_seed(i)).latent_index[0])
            for i in range(40)
        }
    assert ks == {0, 1}


def test_flow_noise_joint_log_prob_matches_a_slow_loop():
    model = tiny_model()
    scheme = make_scheme("flow_noise", model, denoise_steps=3)
    ctx = ctx_for(model, b=2)
    with torch.no_grad():
        s = scheme.sample(model, ctx, torch.Generator().manual_seed(0))
        ref = Normal(0.0, 1.0).log_prob(s.chain[:, 0]).sum(dim=(1, 2))
        for k, t in enumerate(flow_times(3)[:-1]):
            v, h = model.velocity(s.chain[:, k], torch.full((2,), t), ctx)
            std = scheme.std(h)
            assert ((std >= 0.08 - 1e-6) & (std <= 0.16 + 1e-6)).all()
            ref = ref + Normal(s.chain[:, k] - v / 3, std).log_prob(s.chain[:, k + 1]).sum(dim=(1, 2))
    torch.testing.assert_close(s.log_prob, ref, rtol=1e-5, atol=1e-3)


def test_flow_sde_structured_uses_ar1_noise():
    """The executed noise of the stochastic step, (target - mean) / sigma with the mean from FACTS.md's
    transition, is AR(1) along the chunk with the structured law's rho per group: its lag-1
    correlation is rho, and whitening it with rho leaves uncorrelated unit-variance innovations.
    Plain Flow-SDE, measured the same way, has no lag-1 correlation."""
    from structrl.noise import StructuredNoiseConfig

    chunk, steps, rows, draws = 16, 4, 512, 8
    model = tiny_model(chunk=chunk)
    groups = action_groups("pd_ee_delta_pose").to_dict()  # pos, rot, grip: the config's rho order
    rho_of = dict(zip(groups, StructuredNoiseConfig().rho, strict=True))
    times = flow_times(steps)

    def standardised_noise(name):
        scheme = make_scheme(name, model, denoise_steps=steps)
        out = []
        with torch.no_grad():
            ctx = ctx_for(model, b=rows)
            for i in range(draws):
                s = scheme.sample(model, ctx, torch.Generator().manual_seed(i))
                k = int(s.latent_index[0])
                v, _ = model.velocity(s.latent, torch.full((rows,), times[k]), ctx)
                mean, _ = reference_sde(s.latent.double(), v.double(), times[k], times[k + 1], 0.5)
                out.append((s.target.double() - mean) / s.sigma.double())
        return torch.cat(out)  # [draws * rows, C, D]

    def lag_corr(z, lag):  # the noise has mean 0: products about 0, pooled over the group's dims
        a, b = z[:, :-lag], z[:, lag:]
        return float((a * b).mean() / (a.square().mean() * b.square().mean()).sqrt())

    z = standardised_noise("flow_sde_structured")
    plain = standardised_noise("flow_sde")
    for name, dims in groups.items():
        rho = rho_of[name]
        n_pairs = z.shape[0] * (chunk - 2) * len(dims)
        tol = 5 / math.sqrt(n_pairs)  # >= 5 standard errors of a lag correlation estimate
        zg = z[:, :, dims]
        assert lag_corr(zg, 1) == pytest.approx(rho, abs=tol), name
        innovations = torch.cat([zg[:, :1], (zg[:, 1:] - rho * zg[:, :-1]) / math.sqrt(1 - rho * rho)], dim=1)
        assert float(innovations.square().mean()) == pytest.approx(1.0, abs=5 * math.sqrt(2 / innovations.numel()))
        assert abs(lag_corr(innovations, 1)) < tol and abs(lag_corr(innovations, 2)) < tol, name
        assert abs(lag_corr(plain[:, :, dims], 1)) < tol, name


def test_unknown_method():
    with pytest.raises(ValueError, match="unknown method 'ppo'"):
        make_scheme("ppo", tiny_model(), denoise_steps=4)


@pytest.mark.parametrize("name", method_names())
@pytest.mark.parametrize("explore", [True, False])
def test_per_row_generators_give_each_block_its_solo_draws(name, explore):
    """A batch drawn with RowGenerators equals each block sampled alone with its generator."""
    model = tiny_model()
    scheme = make_scheme(name, model, denoise_steps=3)
    ctx = ctx_for(model, b=6)
    rows, seeds = [1, 3, 2], [11, 12, 13]
    if not scheme.row_separable(explore=explore):
        with pytest.raises(ValueError, match="row-separable"):
            gens = RowGenerators([torch.Generator().manual_seed(s) for s in seeds], rows)
            scheme.sample(model, ctx, gens, explore=explore)
        return
    with torch.no_grad():
        batched = scheme.sample(model, ctx, RowGenerators([torch.Generator().manual_seed(s) for s in seeds], rows),
                                explore=explore)  # fmt: skip
        start = 0
        for r, seed in zip(rows, seeds, strict=True):
            solo = scheme.sample(model, ctx[start : start + r], torch.Generator().manual_seed(seed), explore=explore)
            for field in ("action", "clean", "latent", "log_prob"):
                torch.testing.assert_close(getattr(batched, field)[start : start + r], getattr(solo, field),
                                           rtol=1e-5, atol=1e-5)  # fmt: skip
            start += r


def test_row_generators_check_their_rows():
    with pytest.raises(ValueError, match="row blocks"):
        RowGenerators([torch.Generator()], [1, 2])
    with pytest.raises(ValueError, match="draw of 4 rows"):
        randn((4, 2), RowGenerators([torch.Generator()], [3]))


def test_the_library_default_sigma_is_z_scored_actions_and_a_checkpoint_gets_its_own(tiny_checkpoint, tmp_path):
    """Every library default base noise level is the one constant for z-scored actions; an agent
    built from a checkpoint with no exploration named takes `default_sigma` of its action statistics
    (0.05 in controller units), and one that saved an exploration keeps it."""
    import inspect

    import numpy as np

    from structrl.agent import Agent, ExplorationSpec
    from structrl.data.normalize import NormStats
    from structrl.exploration import SIGMA_CONTROLLER_UNITS, SIGMA_NORMALISED, default_sigma
    from structrl.noise import GaussianNoise, StructuredNoiseConfig

    assert (SIGMA_NORMALISED, SIGMA_CONTROLLER_UNITS) == (0.2, 0.05)
    defaults = (ExplorationSpec().sigma, StructuredNoiseConfig().sigma_base, ActionSpaceConfig().gaussian_sigma,
                inspect.signature(make_scheme).parameters["sigma"].default,
                inspect.signature(GaussianNoise).parameters["sigma"].default)  # fmt: skip
    assert defaults == (SIGMA_NORMALISED,) * 5
    zscored = NormStats(np.zeros(6), np.ones(6), np.full(7, 0.1), np.full(7, 0.5))
    units = NormStats(np.zeros(6), np.ones(6), np.zeros(7), np.ones(7))
    assert (default_sigma(zscored), default_sigma(units), default_sigma(None)) == (0.2, 0.05, 0.05)
    for stats, sigma in ((units, 0.05), (zscored, 0.2)):
        agent = Agent.from_checkpoint(tiny_checkpoint("PushCube-v1", state_dim=6, stats=stats, name="defaults"))
        assert agent.exploration == ExplorationSpec("structrl", sigma)
        assert agent.scheme.config.structured.sigma_base == sigma
    gaussian = Agent.from_checkpoint(tiny_checkpoint("PushCube-v1", state_dim=6, stats=units, name="defaults"),
                                     ExplorationSpec("gaussian", 0.3))  # fmt: skip
    assert Agent.from_checkpoint(gaussian.save(tmp_path / "gaussian", step=1)).exploration.sigma == 0.3
