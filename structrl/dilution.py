"""The structured-noise dilution study (paper Sec. 3, App. B, Tables A2/A3).

On an SFT checkpoint, inject perturbations with a prescribed structure either in-chain (into
the state x_{t_k}, before the remaining denoising steps) or in action space (after the last
step), and measure the structure of the executed action over M Monte-Carlo samples x K
observations:
  - rho_out: lag-1 autocorrelation along the chunk axis of the executed action's deviation from
    its per-observation mean over the M samples, pooled per group (estimator "fluctuation", the
    default: the correlation of the action distribution the policy explores with at o);
    estimator "sequence" instead averages the sample ACF of each length-C sequence centred on
    its own mean, which is biased towards -1/C for short chunks;
  - sigma_out: the standard deviation of the executed action around its per-observation mean
    ("fluctuation") or pooled over everything ("sequence"), per group.
The temporal sweep injects AR(1) noise with rho_inj at scale sigma_base on every dimension; the
magnitude sweep injects independent noise with per-group scales sigma_base * R.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from structrl.envs.groups import GROUP_NAMES, ActionGroups
from structrl.flow import euler_integrate, sample_noise
from structrl.models.base import FlowModel, Observation
from structrl.noise import ar1_sample

DEFAULT_RATIOS = {
    "approach": (1.0, 0.5, 0.05),
    "pregrasp": (0.05, 0.1, 1.0),
    "carry": (0.5, 0.5, 0.1),
}


@dataclass(frozen=True)
class DilutionConfig:
    num_samples: int = 256  # M Monte-Carlo perturbation samples per observation
    num_obs: int = 16  # K observations
    sigmas: tuple[float, ...] = (0.2, 0.5)
    rhos: tuple[float, ...] = (0.0, 0.3, 0.7, 0.95)
    ratios: dict[str, tuple[float, float, float]] = field(default_factory=lambda: dict(DEFAULT_RATIOS))
    inchain_step: int | None = None  # Euler index k of the in-chain injection; None: T // 2
    estimator: str = "fluctuation"  # or "sequence", see the module docstring
    seed: int = 0

    def __post_init__(self) -> None:
        if self.num_samples < 2 or self.num_obs < 1:
            raise ValueError("need num_samples >= 2 and num_obs >= 1")
        if any(not 0 <= r < 1 for r in self.rhos):
            raise ValueError(f"rhos must lie in [0, 1), got {self.rhos}")
        if any(not s > 0 for s in self.sigmas):
            raise ValueError(f"sigmas must be positive, got {self.sigmas}")
        if self.estimator not in ("fluctuation", "sequence"):
            raise ValueError(f"estimator must be 'fluctuation' or 'sequence', got {self.estimator!r}")


def lag1_autocorrelation(actions: np.ndarray, dims: tuple[int, ...]) -> float:
    """Mean sample lag-1 ACF along axis 1 of actions [N, C, D] over sequences in `dims`.

    Sequences with (numerically) zero variance have no defined ACF and are skipped; NaN when
    none is left.
    """
    if not dims:
        return float("nan")
    x = actions[:, :, list(dims)].astype(np.float64)
    x = x - x.mean(axis=1, keepdims=True)
    den = (x * x).sum(axis=1)  # [N, |dims|]
    num = (x[:, 1:] * x[:, :-1]).sum(axis=1)
    ok = den > 1e-12
    return float((num[ok] / den[ok]).mean()) if ok.any() else float("nan")


def fluctuation_stats(actions: np.ndarray, dims: tuple[int, ...]) -> tuple[float, float]:
    """(lag-1 correlation, std) of deviations from the per-observation mean.

    actions [K, M, C, D]: M samples for each of K observations.
    """
    if not dims:
        return float("nan"), float("nan")
    x = actions[..., list(dims)].astype(np.float64)
    dev = x - x.mean(axis=1, keepdims=True)
    m = x.shape[1]
    std = float(np.sqrt((dev * dev).mean() * m / (m - 1)))
    a, b = dev[:, :, :-1], dev[:, :, 1:]
    den = np.sqrt((a * a).sum() * (b * b).sum())
    rho = float((a * b).sum() / den) if den > 1e-24 else float("nan")
    return rho, std


def group_stats(actions: np.ndarray, groups: ActionGroups, estimator: str = "fluctuation") -> dict:
    """{"rho": {group: value}, "sigma": {group: value}} for actions [K, M, C, D]."""
    if estimator == "sequence":
        flat = actions.reshape(-1, *actions.shape[2:])
        rho = {g: lag1_autocorrelation(flat, groups.indices(g)) for g in GROUP_NAMES}
        sigma = {g: float(flat[..., list(groups.indices(g))].std()) if groups.indices(g) else float("nan")
                 for g in GROUP_NAMES}  # fmt: skip
        return {"rho": rho, "sigma": sigma}
    stats = {g: fluctuation_stats(actions, groups.indices(g)) for g in GROUP_NAMES}
    return {"rho": {g: v[0] for g, v in stats.items()}, "sigma": {g: v[1] for g, v in stats.items()}}


@torch.no_grad()
def rollout_chunks(
    model: FlowModel,
    ctx: torch.Tensor,
    steps: int,
    *,
    site: str,
    sigma: torch.Tensor | None,
    rho: torch.Tensor | None,
    inchain_step: int,
    generator: torch.Generator,
) -> torch.Tensor:
    """Executed chunks [B, C, D] with a perturbation at `site` ("none", "action" or "chain"):
    in-chain, it is added to the state before Euler step `inchain_step`."""
    x = sample_noise(ctx.shape[0], model.chunk_size, model.action_dim, generator=generator, device=ctx.device)
    start = 0
    if site == "chain":
        if inchain_step > 0:
            x = euler_integrate(model, ctx, x, steps, stop_step=inchain_step).states[-1]
        x = x + ar1_sample(sigma, rho, generator)
        start = inchain_step
    x = euler_integrate(model, ctx, x, steps, start_step=start).x0
    if site == "action":
        x = x + ar1_sample(sigma, rho, generator)
    return x


def run_dilution(model: FlowModel, obs: Observation, steps: int, cfg: DilutionConfig) -> dict:
    """All conditions of Tables A2/A3 for K observations `obs` (normalised model inputs)."""
    groups = model.action_groups
    m, k = cfg.num_samples, obs.batch_size
    inchain = cfg.inchain_step if cfg.inchain_step is not None else steps // 2
    if not 0 <= inchain < steps:
        raise ValueError(f"inchain_step must be in [0, {steps}), got {inchain}")
    ctx = model.encode(obs).repeat_interleave(m, dim=0)  # [K*M, ...]
    gen = torch.Generator().manual_seed(cfg.seed)
    n, c, d = ctx.shape[0], model.chunk_size, model.action_dim
    group_of = torch.tensor(groups.group_of())

    def measure(site, sigma_d=None, rho_d=None):
        sigma = None if sigma_d is None else sigma_d.expand(n, c, d).contiguous()
        chunks = rollout_chunks(model, ctx, steps, site=site, sigma=sigma, rho=rho_d, inchain_step=inchain,
                                generator=gen)  # fmt: skip
        return group_stats(chunks.cpu().numpy().reshape(k, m, c, d), groups, cfg.estimator)

    baseline = measure("none")
    results: dict = {"steps": steps, "inchain_step": inchain, "num_samples": m, "num_obs": k,
                     "estimator": cfg.estimator, "sft": baseline, "sigma": {}}  # fmt: skip
    for s in cfg.sigmas:
        block: dict = {"temporal": {}, "magnitude": {}}
        for site in ("action", "chain"):
            block["temporal"][site] = {
                str(r): measure(site, torch.full((d,), s), torch.full((d,), r))["rho"] for r in cfg.rhos
            }
            block["magnitude"][site] = {
                name: measure(site, s * torch.tensor(ratio)[group_of], torch.zeros(d))["sigma"]
                for name, ratio in cfg.ratios.items()
            }
        block["range"] = {
            "temporal": {site: _range(block["temporal"][site]) for site in ("action", "chain")},
            "magnitude": {site: _range(block["magnitude"][site]) for site in ("action", "chain")},
        }
        results["sigma"][str(s)] = block
    results["config"] = asdict(cfg)
    return results


def _range(rows: dict[str, dict[str, float]]) -> dict[str, float]:
    return {g: float(np.nanmax([r[g] for r in rows.values()]) - np.nanmin([r[g] for r in rows.values()]))
            if not all(np.isnan(r[g]) for r in rows.values()) else float("nan") for g in GROUP_NAMES}  # fmt: skip


def format_tables(results: dict) -> str:
    """Tables in the layout of the paper's A2/A3, one per base sigma."""

    def row(label, a, b):
        cells = " ".join(f"{a[g]:7.3f}" for g in GROUP_NAMES) + " |" + " ".join(f"{b[g]:7.3f}" for g in GROUP_NAMES)
        return f"{label:<34s}{cells}"

    head = f"{'':<34s}{'action-space output':^24s} |{'in-chain output':^24s}\n{'':<34s}" + (
        " ".join(f"{g:>7s}" for g in GROUP_NAMES) + " |" + " ".join(f"{g:>7s}" for g in GROUP_NAMES)
    )
    out = []
    sft = results["sft"]
    for s, block in results["sigma"].items():
        lines = [f"base sigma = {s} (T = {results['steps']}, in-chain injection before step "
                 f"{results['inchain_step']}, M = {results['num_samples']}, K = {results['num_obs']})", head,
                 "(a) lag-1 autocorrelation rho_out",
                 row("SFT baseline (no injection)", sft["rho"], sft["rho"])]  # fmt: skip
        for r in block["temporal"]["action"]:
            lines.append(
                row(f"rho_inj = {float(r):.2f}", block["temporal"]["action"][r], block["temporal"]["chain"][r])
            )
        lines.append(row("output range (max - min)", block["range"]["temporal"]["action"],
                         block["range"]["temporal"]["chain"]))  # fmt: skip
        lines.append(f"(b) per-group std sigma_out (target sigma_inj = {s} * R)")
        lines.append(row("SFT baseline (no injection)", sft["sigma"], sft["sigma"]))
        for name in block["magnitude"]["action"]:
            lines.append(row(f"R_{name}", block["magnitude"]["action"][name], block["magnitude"]["chain"][name]))
        lines.append(row("output range (max - min)", block["range"]["magnitude"]["action"],
                         block["range"]["magnitude"]["chain"]))  # fmt: skip
        out.append("\n".join(lines))
    return "\n\n".join(out)


def plot(results: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sigmas = list(results["sigma"])
    fig, axes = plt.subplots(2, len(sigmas), figsize=(5.5 * len(sigmas), 8), squeeze=False)
    colors = dict(zip(GROUP_NAMES, ("tab:blue", "tab:orange", "tab:green"), strict=True))
    for j, s in enumerate(sigmas):
        block = results["sigma"][s]
        ax = axes[0, j]
        rhos = [float(r) for r in block["temporal"]["action"]]
        for g in GROUP_NAMES:
            for site, style in (("action", "-o"), ("chain", "--s")):
                ys = [block["temporal"][site][r][g] for r in block["temporal"][site]]
                ax.plot(
                    rhos,
                    ys,
                    style,
                    color=colors[g],
                    label=f"{g} ({'action-space' if site == 'action' else 'in-chain'})",
                )
            ax.axhline(results["sft"]["rho"][g], color=colors[g], lw=0.8, alpha=0.5)
        ax.plot([0, 1], [0, 1], ":", color="gray", lw=0.8)
        ax.set(title=f"lag-1 autocorrelation, sigma = {s}", xlabel="rho_inj", ylabel="rho_out")
        ax.legend(fontsize=7)
        ax = axes[1, j]
        names = list(block["magnitude"]["action"])
        width = 0.12
        for i, g in enumerate(GROUP_NAMES):
            for q, site in enumerate(("action", "chain")):
                xs = np.arange(len(names)) + (2 * i + q - 2.5) * width
                ys = [block["magnitude"][site][n][g] for n in names]
                ax.bar(xs, ys, width, color=colors[g], alpha=1.0 if site == "action" else 0.45,
                       label=f"{g} ({'action-space' if site == 'action' else 'in-chain'})")  # fmt: skip
        ax.set_xticks(np.arange(len(names)), [f"R_{n}" for n in names])
        ax.set(title=f"per-group std, sigma = {s}", ylabel="sigma_out")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def collect_observations(policy, spec, num_obs: int, *, seed: int = 0) -> dict[str, np.ndarray]:
    """K observations along the SFT policy's own trajectories: observation i is taken after
    i % 4 chunks of the deterministic policy from reset seed `seed + i`."""
    from structrl.envs.maniskill import ChunkedEnv

    states = []
    with ChunkedEnv(spec) as env:
        for i in range(num_obs):
            obs = env.reset(seed + i)
            gen = torch.Generator().manual_seed(seed + i)
            for _ in range(i % 4):
                res = env.step_chunk(policy.act(obs, generator=gen))
                if res.done[0]:
                    break
                obs = res.obs
            states.append(obs["state"])
    return {"state": np.concatenate(states)}
