"""`AWACLearner.update` against a straightforward implementation of the same losses.

The learner computes each piece once (one encoder call for o_t and o_{t+C}, one trunk pass for
V and both Q heads, the target's trunk over both observations in one product, the twin heads
in one matrix product, one foreach Polyak step; for a VLA with a frozen VLM, o_t's prefix cache
encoded once for the critic and the actor). `reference_update` is the plain form: every value
through `ChunkCritic.q` / `ChunkCritic.v`, the features of each observation on their own, a
Polyak loop parameter by parameter, and the actor's context encoded again with gradients. From
the same weights and generator, both must give the same losses, diagnostics, parameters,
targets and optimiser states to float tolerance.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from vla_checkpoints import tiny_vla_checkpoint

from structrl.agent import ExplorationSpec
from structrl.algos.awac import critic_losses, q_target
from structrl.envs.instructions import TASK_INSTRUCTIONS
from structrl.learners.awac import AWACLearner, AWACUpdateConfig, t1_agent
from structrl.models.base import Observation
from structrl.transitions import (
    PROMPT,
    PROMPT_BYTES,
    PROMPT_LEN,
    image_field,
    pack_prompts,
    prompt_bytes,
    unpack_prompts,
)

S, C, D = 12, 5, 7
UPDATE = AWACUpdateConfig(critic_hidden=48)


def reference_update(learner: AWACLearner, batch: dict[str, np.ndarray], *, actor: bool) -> dict[str, float]:
    """One critic (+ actor) update written out term by term."""
    b = learner._tensors(batch)  # the same tensors and generator draws
    cfg = learner.cfg.loss
    model = learner.agent.model
    obs = b.get("obs", Observation(state=b["state"]))  # a VLA's frames and prompt, else the state
    next_obs = b.get("next_obs", Observation(state=b["next_state"]))
    with torch.no_grad():
        feat = model.critic_features(model.encode(obs))
        feat_next = model.critic_features(model.encode(next_obs))
        v_next = learner.target.v(feat_next, b["next_state"])
        y = q_target(b["rewards"], b["steps"], b["terminal"], v_next, cfg.gamma)
        tq1, tq2 = learner.target.q(feat, b["state"], b["action"])
        q_min = torch.minimum(tq1, tq2)
    q1, q2 = learner.critic.q(feat, b["state"], b["action"])
    v = learner.critic.v(feat, b["state"])
    terms = critic_losses(q1, q2, v, q_min, y, cfg)
    learner.critic_opt.zero_grad(set_to_none=True)
    (terms.loss_q + terms.loss_v).backward()
    norm = torch.nn.utils.clip_grad_norm_(list(learner.critic.parameters()), learner.cfg.grad_clip, foreach=False)
    learner.critic_opt.step()
    with torch.no_grad():
        for t, s in zip(learner.target.parameters(), learner.critic.parameters(), strict=True):
            t.mul_(1 - cfg.tau_target).add_(cfg.tau_target * s)
    learner.critic_updates += 1
    out = {"loss_q": float(terms.loss_q.detach()), "loss_v": float(terms.loss_v.detach()),
           "critic_grad_norm": float(norm), **{k: float(x) for k, x in terms.diagnostics.items()}}  # fmt: skip
    if actor:  # the actor step is shared; without a context it encodes o_t again, with gradients
        out.update(learner._actor_step(b, q_min - v.detach()))
    return out


def _batch(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return {"obs_state": f32(n, S), "next_obs_state": f32(n, S), "action": 0.3 * f32(n, C, D),
            "rewards": (rng.random((n, C)) < 0.2).astype(np.float32), "steps": rng.integers(1, C + 1, n),
            "done": rng.random(n) < 0.2, "latent": f32(n, C, D), "has_latent": rng.random(n) < 0.8}  # fmt: skip


@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint) -> str:
    return tiny_checkpoint("PickCube-v1", state_dim=S, action_dim=D, chunk_size=C, name="awac-update")


def _learner(checkpoint: str) -> AWACLearner:
    torch.manual_seed(3)  # the critic's initial weights
    return AWACLearner(t1_agent(checkpoint, ExplorationSpec("structrl", 0.1)), UPDATE, seed=5)


def _close(a: torch.Tensor, b: torch.Tensor, name: str) -> None:
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=lambda m: f"{name}: {m}")


def _run_both(fast: AWACLearner, ref: AWACLearner, batches, *, warmup: int) -> None:
    """The same minibatches through the learner and the reference: the same diagnostics each step,
    then the same critics, targets, models, optimiser states and generators."""
    for name, x in fast.critic.state_dict().items():  # the same start
        torch.testing.assert_close(x, ref.critic.state_dict()[name], rtol=0, atol=0)
    for step, batch in enumerate(batches):
        actor = step >= warmup
        got = fast.update(batch, actor=actor)
        want = reference_update(ref, batch, actor=actor)
        assert got.keys() == want.keys()
        for k in want:
            assert got[k] == pytest.approx(want[k], rel=1e-4, abs=1e-5), (step, k)
    want_counts = (len(batches), len(batches) - warmup)
    assert (fast.critic_updates, fast.actor_updates) == (ref.critic_updates, ref.actor_updates) == want_counts
    for module in ("critic", "target"):
        want = getattr(ref, module).state_dict()
        for name, x in getattr(fast, module).state_dict().items():
            _close(x, want[name], f"{module}.{name}")
    for name, x in fast.agent.model.state_dict().items():
        _close(x, ref.agent.model.state_dict()[name], f"model.{name}")
    for opt in ("critic_opt", "actor_opt"):
        want = getattr(ref, opt).state_dict()["state"]
        for i, st in getattr(fast, opt).state_dict()["state"].items():
            for k in ("exp_avg", "exp_avg_sq"):
                _close(st[k], want[i][k], f"{opt}[{i}].{k}")
    assert torch.equal(fast.generator.get_state(), ref.generator.get_state())


def test_the_update_equals_the_reference_losses_step_by_step(checkpoint):
    rng = np.random.default_rng(0)
    _run_both(_learner(checkpoint), _learner(checkpoint), [_batch(rng, 64) for _ in range(6)], warmup=3)


# ---------------------------------------------------------------------------- a VLA
VLA_S, CAMERAS = 9, ("base", "hand")


def _vla_batch(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """Replay rows of a VLA (`structrl.transitions`): both cameras' frames of o_t and o_{t+C} and
    one prompt per transition (two tasks' instructions)."""
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    frames = lambda: rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)  # noqa: E731
    prompts = [TASK_INSTRUCTIONS["PushCube-v1" if i % 3 else "PickCube-v1"] for i in range(n)]
    return {"obs_state": f32(n, VLA_S), "next_obs_state": f32(n, VLA_S), "action": 0.3 * f32(n, C, D),
            "rewards": (rng.random((n, C)) < 0.2).astype(np.float32), "steps": rng.integers(1, C + 1, n),
            "done": rng.random(n) < 0.2, "latent": f32(n, C, D), "has_latent": rng.random(n) < 0.8,
            **{image_field(c, next_obs=nxt): frames() for c in CAMERAS for nxt in (False, True)},
            **pack_prompts(prompts)}  # fmt: skip


@pytest.fixture(scope="module")
def vla_checkpoints(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("awac-vla")
    return {(family, frozen): str(tiny_vla_checkpoint(root / f"{family}-{frozen}", family=family, state_dim=VLA_S,
                                                       cameras=CAMERAS, freeze_vlm=frozen))
            for family, frozen in (("pi0", True), ("pi05", True), ("pi0", False))}  # fmt: skip


def _vla_learner(path: str) -> AWACLearner:
    torch.manual_seed(3)
    return AWACLearner(t1_agent(path, ExplorationSpec("structrl", 0.1)), AWACUpdateConfig(critic_hidden=32), seed=5)


@pytest.mark.parametrize(("family", "frozen"), [("pi0", True), ("pi05", True), ("pi0", False)])
def test_a_vla_update_equals_the_reference_and_trains_the_expert_and_not_a_frozen_vlm(family, frozen, vla_checkpoints):
    """The prefix cache encoded once for critic and actor (frozen VLM) gives what encoding the
    actor's observations again with gradients gives; an unfrozen VLM is encoded again and trains."""
    fast, ref = _vla_learner(vla_checkpoints[family, frozen]), _vla_learner(vla_checkpoints[family, frozen])
    model = fast.agent.model
    assert model.context_frozen == frozen and fast.critic.trunk[0].in_features == model.config.vlm.width + VLA_S
    held = {id(p) for g in fast.actor_opt.param_groups for p in g["params"]}
    assert {id(p) for p in model.expert_parameters()} <= held
    assert (not held & {id(p) for p in model.vlm_parameters()}) == frozen
    before = {k: v.clone() for k, v in model.state_dict().items()}
    rng = np.random.default_rng(1)
    _run_both(fast, ref, [_vla_batch(rng, 6) for _ in range(3)], warmup=1)
    after = model.state_dict()
    vlm = [k for k in before if k.startswith("paligemma.")]
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert vlm and (not moved & set(vlm)) == frozen
    assert all(p.grad is None for p in model.vlm_parameters()) == frozen
    expert = "state_proj.weight" if family == "pi0" else "time_mlp_in.weight"
    for name in ("action_out_proj.weight", "action_in_proj.weight", "expert.layers.0.mlp.down_proj.weight", expert):
        assert name in moved, name


def _counting_encodes(learner: AWACLearner) -> list[int]:
    """The batch size of every prefix encode (`encode_prefix`, which `encode` calls) the learner's
    model makes from now on."""
    model, calls = learner.agent.model, []
    encode_prefix = model.encode_prefix
    model.encode_prefix = lambda obs: (calls.append(obs.batch_size), encode_prefix(obs))[1]
    return calls


@pytest.mark.parametrize("family", ["pi0", "pi05"])
def test_cached_pooled_features_give_the_uncached_updates_and_skip_encoding_drawn_transitions(family,
                                                                                              vla_checkpoints):
    """Minibatches drawn with repeats from 10 transitions: with the frozen VLM's pooled features
    cached by transition, the updates equal those that encode every observation, o_{t+C} is
    encoded once per transition, and a critic-only update whose o_t's are cached encodes nothing."""
    pool = _vla_batch(np.random.default_rng(4), 10)
    rng = np.random.default_rng(5)
    picks = [rng.choice(10, 6) for _ in range(6)]
    batches = [{k: v[i] for k, v in pool.items()} for i in picks]
    cached = _vla_learner(vla_checkpoints[family, True])
    torch.manual_seed(3)
    plain = AWACLearner(t1_agent(vla_checkpoints[family, True], ExplorationSpec("structrl", 0.1)),
                        AWACUpdateConfig(critic_hidden=32, feature_cache_bytes=0), seed=5)  # fmt: skip
    assert cached.feature_cache is not None and len(cached.feature_cache) == 0 and plain.feature_cache is None
    calls = _counting_encodes(cached)
    warmup = 3
    for step, batch in enumerate(batches):
        actor = step >= warmup
        got, want = cached.update(batch, actor=actor), plain.update(batch, actor=actor)
        for k in want:
            assert got[k] == pytest.approx(want[k], rel=1e-4, abs=1e-5), (step, k)
    for module in ("critic", "target"):
        for name, x in getattr(cached, module).state_dict().items():
            _close(x, getattr(plain, module).state_dict()[name], f"{module}.{name}")
    for name, x in cached.agent.model.state_dict().items():
        _close(x, plain.agent.model.state_dict()[name], f"model.{name}")
    # the encodes: o_t in full at every actor step; otherwise only the rows not cached before the
    # step (a row twice in one minibatch is missed, and encoded, twice)
    seen: tuple[set, set] = (set(), set())  # cached o_t's, cached o_{t+C}'s
    want_calls, lookups, misses = [], 0, 0
    for step, i in enumerate(picks):
        rows = i.tolist()
        for which in (0, 1):
            if which == 0 and step >= warmup:
                want_calls.append(len(rows))
            else:
                fresh = [k for k in rows if k not in seen[which]]
                lookups, misses = lookups + len(rows), misses + len(fresh)
                if fresh:
                    want_calls.append(len(fresh))
            seen[which].update(rows)
    assert calls == want_calls and sum(calls) < 2 * 6 * len(batches)
    cache, width = cached.feature_cache, cached.agent.model.config.vlm.width
    assert len(cache) == len(seen[0]) + len(seen[1]) and cache.nbytes == cache.rows.shape[0] * width * 4
    assert (cache.hits, cache.misses) == (lookups - misses, misses) and cache.hits > 0


def test_transition_keys_follow_the_content_and_the_feature_cache_keeps_its_budget(vla_checkpoints):
    from structrl.learners.awac import FeatureCache, transition_keys

    pool = _vla_batch(np.random.default_rng(6), 6)
    keys = transition_keys(pool, CAMERAS)
    assert len(set(keys)) == 6 and all(0 <= k < 2**64 for k in keys)
    again = transition_keys({k: v[[3, 0]] for k, v in pool.items()}, CAMERAS)
    assert again == [keys[3], keys[0]]  # a row's key is its content's, wherever it sits
    for field in ("latent", "next_obs_images/hand", "prompt"):
        changed = {k: v.copy() for k, v in pool.items()}
        changed[field][2] = changed[field][2][::-1] if field == "prompt" else changed[field][2] + 1
        assert transition_keys(changed, CAMERAS)[2] != keys[2], field
    cache = FeatureCache(max_bytes=3 * 16, width=4)  # three [4] float32 rows
    cache.put([0, 1, 2, 3], 0, torch.arange(16.0).reshape(4, 4))  # 0 gives its row to 3
    assert len(cache) == 3 and cache.nbytes == 48
    assert cache.get([0], 0) == [None] and torch.equal(cache.get([1], 0)[0], torch.arange(4.0, 8))
    cache.put([9], 1, torch.ones(1, 4))  # 1 was used last: 2 goes
    assert [x is not None for x in cache.get([1, 2, 3], 0)] == [True, False, True]
    assert torch.equal(cache.get([9], 1)[0], torch.ones(4)) and cache.get([9], 0) == [None]
    cache.clear()
    assert len(cache) == 0 and cache.nbytes == 0
    assert _vla_learner(vla_checkpoints["pi0", False]).feature_cache is None  # its features train


def test_a_vla_minibatch_without_frames_or_prompt_is_an_error_naming_them(vla_checkpoints):
    learner = _vla_learner(vla_checkpoints["pi0", True])
    batch = _vla_batch(np.random.default_rng(2), 4)
    for missing in ("next_obs_images/hand", "prompt_len"):
        with pytest.raises(ValueError, match=re.escape(f"'{missing}'")):
            learner.update({k: v for k, v in batch.items() if k != missing}, actor=True)
    assert learner.critic_updates == 0


def test_prompts_round_trip_through_fixed_width_rows_and_bad_ones_are_named():
    prompts = ["push the cube", "", "é" * 512, TASK_INSTRUCTIONS["PickCube-v1"]]
    packed = pack_prompts(prompts)
    assert packed[PROMPT].shape == (4, PROMPT_BYTES) and packed[PROMPT].dtype == np.uint8
    assert packed[PROMPT_LEN].tolist() == [13, 0, 1024, len(prompts[3])]
    assert unpack_prompts(packed[PROMPT], packed[PROMPT_LEN]) == prompts
    with pytest.raises(ValueError, match="1026 bytes of UTF-8; a replay row stores at most 1024"):
        prompt_bytes("é" * 513)
    with pytest.raises(ValueError, match="not encodable as UTF-8"):
        prompt_bytes("push \ud800")
    bad = packed[PROMPT].copy()
    bad[0, 0] = 0xFF
    with pytest.raises(ValueError, match="not UTF-8"):
        unpack_prompts(bad, packed[PROMPT_LEN])
    with pytest.raises(ValueError, match="lengths must lie in"):
        unpack_prompts(packed[PROMPT], packed[PROMPT_LEN] + 1)


def test_a_bf16_critic_update_tracks_the_float32_reference_and_keeps_float32_state(checkpoint):
    """critic_precision="bfloat16": from the same weights and minibatches the learner's losses and
    diagnostics stay within 2 % of the float32 reference's step by step (the actor step, float32,
    included), while its parameters, targets and optimiser states stay float32."""
    cfg = AWACUpdateConfig(critic_hidden=48, critic_precision="bfloat16")
    torch.manual_seed(3)
    fast = AWACLearner(t1_agent(checkpoint, ExplorationSpec("structrl", 0.1)), cfg, seed=5)
    ref = _learner(checkpoint)
    rng = np.random.default_rng(1)
    differs = False
    for step in range(6):
        batch = _batch(rng, 64)
        got = fast.update(batch, actor=step >= 3)
        want = reference_update(ref, batch, actor=step >= 3)
        assert got.keys() == want.keys()
        for k in ("loss_q", "loss_v", "critic_grad_norm", "q_mean", "v_mean", "target_mean"):
            assert got[k] == pytest.approx(want[k], rel=0.02, abs=2e-3), (step, k)
        differs |= got["loss_q"] != want["loss_q"]
    assert differs  # the bf16 path is not the float32 one
    for module in (fast.critic, fast.target, fast.agent.model):
        assert all(p.dtype == torch.float32 for p in module.parameters())
    for st in fast.critic_opt.state_dict()["state"].values():
        assert st["exp_avg"].dtype == st["exp_avg_sq"].dtype == torch.float32


def test_an_unknown_critic_precision_is_refused_by_name():
    with pytest.raises(ValueError, match="critic_precision"):
        AWACUpdateConfig(critic_precision="float16")


@pytest.mark.parametrize("speedup", [0.12, 0.65, 1.8])
def test_a_bf16_critic_is_warned_about_where_bf16_products_are_measured_slower(checkpoint, monkeypatch, caplog,
                                                                             speedup):  # fmt: skip
    # emulated bf16 (AVX2) made the critic's update 8x slower than float32, and on an Intel Xeon
    # with avx512_bf16 but no AMX oneDNN's bf16 products still ran at 0.65x MKL's float32
    shapes = []
    monkeypatch.setattr("structrl.learners.awac.bf16_matmul_speedup", lambda *shape: shapes.append(shape) or speedup)
    with caplog.at_level("WARNING", logger="structrl.learners.awac"):
        AWACLearner(t1_agent(checkpoint, ExplorationSpec("structrl", 0.1)),
                    AWACUpdateConfig(critic_hidden=48, critic_precision="bfloat16"))  # fmt: skip
        AWACLearner(t1_agent(checkpoint, ExplorationSpec("structrl", 0.1)), AWACUpdateConfig(critic_hidden=48))
    assert shapes == [(256, 48 + 128, 2 * 48)]  # measured once, for the bf16 learner, at its Q heads' shape
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING" and "bf16 product" in r.getMessage()]
    assert len(warned) == (1 if speedup < 1 else 0)
    if warned:
        assert f"{speedup:.2f}x" in warned[0]


def test_the_bf16_speedup_is_a_ratio_of_two_real_products(monkeypatch):
    from structrl import device

    calls = []
    real_mm = torch.mm
    monkeypatch.setattr(device.torch, "mm", lambda x, y: calls.append(x.dtype) or real_mm(x, y))
    ratio = device.bf16_matmul_speedup(64, 32, 16, repeats=3)
    assert np.isfinite(ratio) and ratio > 0
    assert calls == [torch.float32] * 4 + [torch.bfloat16] * 4  # a warm-up and 3 timed, each dtype
    with pytest.raises(ValueError, match="repeats"):
        device.bf16_matmul_speedup(64, 32, 16, repeats=0)
