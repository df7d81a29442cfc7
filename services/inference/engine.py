"""The model side of the inference server: one batched forward for many requests, and weight swaps.

`PolicyEngine.act` runs in the server's single model thread. It groups a batch's requests by
their explore flag (one forward each) and draws every request's randomness from its own
generator (`structrl.rng.RowGenerators`), so a request with a seed gets exactly the chunk it
would get alone, however it was batched. For schemes whose draws are not per row (Flow-SDE's
stochastic step) a seeded request runs as its own forward. A forward is the library's act path
(`structrl.acting.act`), the one `Agent.act` runs.

Weights swap between batches: `install` loads new tensors into a spare agent while the active
one keeps serving, then exchanges the two under the lock a batch holds for its whole forward,
so no batch ever mixes versions and every result carries the version that produced it.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass

import numpy as np
import torch

from services.inference.schema import ActRequest, PolicySpec
from structrl.acting import act
from structrl.agent import Agent
from structrl.checkpoint import portable_model
from structrl.data.normalize import pad_state
from structrl.models.registry import DEFAULT_FAMILY
from structrl.rng import RowGenerators


@dataclass
class BatchShare:
    """One request's share of a batched forward: arrays with the request's rows ([B, ...])."""

    action: np.ndarray  # [B, C, D] executed chunk in env units (unclipped)
    clean_action: np.ndarray  # [B, C, D] the noise-free chunk in env units
    policy_arrays: dict[str, np.ndarray]  # Sampled tensors in the policy's action space
    version: int
    batch_rows: int  # rows in the forward pass that produced this result
    model_s: float


class WeightMismatchError(ValueError):
    """New weights whose architecture differs from the served policy's."""


def _architecture(config: dict) -> tuple:
    """(model family, model config, policy config but its Euler steps) of an agent config
    (`Agent.config_dict`): what a weight version must share with the served policy. The number of
    denoising steps is how a version decodes, not what its tensors are: AWAC's versions of a
    checkpoint decode with T = 1, and a server started from that checkpoint (the frozen base of a
    VLA's versions) serves them."""
    policy = config.get("policy")
    if isinstance(policy, dict):
        policy = {k: v for k, v in policy.items() if k != "denoise_steps"}
    model = config.get("model")
    return config.get("family", DEFAULT_FAMILY), portable_model(model) if isinstance(model, dict) else model, policy


def policy_spec(agent: Agent) -> PolicySpec:
    """The request shapes of `agent`'s policy. A model with named `cameras` (a VLA) reads
    observation.images and a prompt, which `check_prompt` (the model's, on the normalised
    state) validates before batching."""
    model, stats = agent.model, agent.stats
    cameras = tuple(getattr(model, "cameras", ()))
    model_check = getattr(model, "check_prompt", None)

    def check_prompt(prompt: str, state: np.ndarray) -> None:
        # the state as encode sees it: normalised, and zero-padded to a multi-task model's width
        row = stats.normalize_obs(state[None].astype(np.float32))
        model_check(prompt, pad_state(row, max(model.state_dim or 0, stats.obs_dim))[0])

    return PolicySpec(
        obs_dim=stats.obs_dim,
        chunk_size=model.chunk_size,
        action_dim=model.action_dim,
        use_rgb=model.image_size is not None,
        image_size=model.image_size,
        denoise_steps=agent.policy.denoise_steps,
        cameras=cameras,
        prompt_required=model_check is not None,
        state_in_prompt=bool(getattr(getattr(model, "config", None), "pi05", False)),
        check_prompt=None if model_check is None else check_prompt,
    )


def _by_image_shape(requests: list[ActRequest], group: list[int]) -> list[list[int]]:
    """`group` split into runs of requests whose images have the same shapes (one model call each:
    the model's preprocessing resizes a batch of one shape); [] for an empty group."""
    out: dict[tuple, list[int]] = {}
    for i in group:
        images = requests[i].images or {}
        out.setdefault(tuple((c, x.shape[1:]) for c, x in images.items()), []).append(i)
    return list(out.values())


class PolicyEngine:
    def __init__(
        self, agent: Agent, *, version: int, device: str = "cpu", seed: int = 0, threads: int = 1,
        keep_versions: int = 1000,
    ) -> None:  # fmt: skip
        self.device = torch.device(device)
        self.threads = threads
        self._active = agent.to(self.device).eval()
        self._spare: Agent | None = None
        self._config = agent.config_dict()
        self.version = version
        self.spec = policy_spec(agent)
        self._lock = threading.Lock()
        self._seeds = np.random.default_rng(seed)
        self.model_calls = 0
        # Versions this server produced chunks with (newest last): transitions may cite them.
        self._served: OrderedDict[int, None] = OrderedDict({version: None})
        self._keep = keep_versions

    def init_thread(self) -> None:
        """Run once in the model thread: OpenMP's thread count is a per-thread setting, so one
        set in the main thread does not reach the thread that runs the model."""
        torch.set_num_threads(self.threads)

    # -- metadata ---------------------------------------------------------------------------
    def describe(self) -> dict:
        agent = self._active
        return {
            "version": self.version,
            "task": agent.policy.task,
            "control_mode": agent.policy.control_mode,
            "obs_mode": agent.policy.obs_mode,
            "obs_dim": self.spec.obs_dim,
            "chunk_size": self.spec.chunk_size,
            "action_dim": self.spec.action_dim,
            "denoise_steps": self.spec.denoise_steps,
            "use_rgb": self.spec.use_rgb,
            "image_size": self.spec.image_size,
            # the observation's image fields: a VLA's named cameras (observation.images.<name>), or
            # the small decoder's one "rgb"
            "cameras": list(self.spec.cameras) or (["rgb"] if self.spec.use_rgb else []),
            "prompt_required": self.spec.prompt_required,
            "groups": agent.model.action_groups.to_dict(),
            "exploration": agent.exploration.to_dict(),
            # the policy's action space: policy = (env - mean) / std; latents live there
            "action_mean": agent.stats.act_mean.tolist(),
            "action_std": agent.stats.act_std.tolist(),
            "device": str(self.device),
        }

    def served(self, version: int) -> bool:
        return version in self._served

    # -- weights ----------------------------------------------------------------------------
    def install(self, version: int, tensors: dict[str, torch.Tensor], config: dict) -> bool:
        """Serve `version` from the next batch on; False (nothing changes) if it is not newer."""
        if version <= self.version:
            return False
        theirs, ours = _architecture(config), _architecture(self._config)
        if theirs != ours:
            # a multi-task checkpoint's versions are one task's policy: the server serves that task (--task)
            what = f"model {theirs[:2]} vs {ours[:2]}" if theirs[:2] != ours[:2] else f"policy {theirs[2]} vs {ours[2]}"
            raise WeightMismatchError(
                f"version {version} has another architecture or policy config than the served one ({what})"
            )
        spare = self._spare
        if (
            spare is None
            or config.get("exploration") != spare.exploration.to_dict()
            or (
                config.get("stats") != spare.stats.to_dict()  # normalisation is config, not tensors
            )
            or config.get("policy") != asdict(spare.policy)  # and so are the denoising steps
        ):
            # the served model's own config: the same model, with its tokenizer where this server has it
            spare = Agent.from_config({**config, "model": self._config["model"]}).to(self.device).eval()
        # the active agent keeps serving meanwhile; a version over a frozen base takes that part
        # from it (the checkpoint the server started from), after checking its identity
        spare.load_versioned(tensors, config, base=self._active, source=f"version {version}")
        spec = policy_spec(spare)  # the same shapes; the denoising steps may differ
        with self._lock:
            self._spare, self._active = self._active, spare
            self._config = config
            self.spec = spec
            self.version = version
            self._served[version] = None
            while len(self._served) > self._keep:
                self._served.popitem(last=False)
        return True

    # -- acting -----------------------------------------------------------------------------
    def _generator(self, seed: int | None) -> torch.Generator:
        g = torch.Generator(device="cpu")
        return g.manual_seed(int(self._seeds.integers(2**62)) if seed is None else seed)

    @torch.inference_mode()  # no autograd bookkeeping at all: ~10% faster than no_grad at batch 1
    def act(self, requests: list[ActRequest]) -> list[BatchShare]:
        """Results in request order. Runs one forward per explore flag (plus one per seeded
        request when the scheme's draws are not per row)."""
        results: list[BatchShare | None] = [None] * len(requests)
        with self._lock:
            agent, version = self._active, self.version
            for explore in (True, False):
                idx = [i for i, r in enumerate(requests) if r.explore == explore]
                if not idx:
                    continue
                if agent.scheme.row_separable(explore=explore):
                    groups = [idx]
                else:  # unseeded requests share one generator; each seeded one runs alone
                    groups = [[i for i in idx if requests[i].seed is None]]
                    groups += [[i] for i in idx if requests[i].seed is not None]
                for group in groups:
                    for rows in _by_image_shape(requests, group):  # named cameras may arrive at any size
                        self._forward(agent, version, requests, rows, explore=explore, results=results)
        return results  # type: ignore[return-value]

    def _forward(self, agent: Agent, version: int, requests, group: list[int], *, explore: bool, results) -> None:
        t0 = time.perf_counter()
        reqs = [requests[i] for i in group]
        rows = [r.rows for r in reqs]
        state = np.concatenate([r.state for r in reqs])
        rgb = np.concatenate([r.rgb for r in reqs]) if reqs[0].rgb is not None else None
        if agent.scheme.row_separable(explore=explore):
            generator = RowGenerators([self._generator(r.seed) for r in reqs], rows)
        else:
            generator = self._generator(reqs[0].seed if len(reqs) == 1 else None)
        obs = {"state": state} if rgb is None else {"state": state, "rgb": rgb}
        if reqs[0].images is not None:
            obs["images"] = {c: np.concatenate([r.images[c] for r in reqs]) for c in reqs[0].images}
        if reqs[0].prompt is not None:
            obs["prompt"] = [p for r in reqs for p in r.prompt]
        acted = act(agent.model, agent.stats, agent.scheme, obs, generator=generator, explore=explore,
                    device=self.device)  # fmt: skip
        arrays = {k: v.cpu().numpy() for k, v in acted.sampled.tensors().items()}
        action, clean = acted.action, acted.clean
        self.model_calls += 1
        dt = time.perf_counter() - t0
        start = 0
        for i, r in zip(group, reqs, strict=True):
            sl = slice(start, start + r.rows)
            results[i] = BatchShare(
                action=action[sl], clean_action=clean[sl], policy_arrays={k: v[sl] for k, v in arrays.items()},
                version=version, batch_rows=len(state), model_s=dt,
            )  # fmt: skip
            start += r.rows
