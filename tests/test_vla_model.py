"""pi0 / pi0.5 (structrl.models.vla) on the tiny presets: the KV-cached path against an uncached
joint forward written out here, replay log-probs through the exploration schemes, what trains,
the registry and the checkpoint round trip, and bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from structrl.checkpoint import PolicyConfig, load_checkpoint, save_checkpoint
from structrl.data.normalize import NormStats
from structrl.envs.groups import action_groups
from structrl.exploration import make_scheme
from structrl.flow import euler_sample, flow_matching_loss
from structrl.models import Observation, build_model, family_of
from structrl.models.vla import Pi0Config, Pi0Flow, Pi05Flow, WordTokenizer, vla_preset, word_vocabulary
from structrl.models.vla.prompt import discretize_state, prompt_ids

S, C, D = 9, 5, 7
CAMERAS = ("base", "hand")
INSTRUCTIONS = ("push the cube to the goal", "pick up the red cube and lift it")
FAMILIES = ("pi0", "pi05")


def _config(family: str, **overrides) -> Pi0Config:
    words = word_vocabulary(INSTRUCTIONS, pi05=family == "pi05")
    kw = dict(action_dim=D, state_dim=S, chunk_size=C, cameras=CAMERAS, max_state_dim=12,
              groups=action_groups("pd_ee_delta_pose").to_dict(), tokenizer=WordTokenizer(words).spec())  # fmt: skip
    return vla_preset(f"{family}-tiny", **{**kw, **overrides})


def _model(family: str, seed: int = 0, **overrides) -> Pi0Flow:
    """A tiny model whose every parameter is perturbed: zero-initialised pieces (norm weights, the
    adaRMS maps) then take part in the comparison too."""
    torch.manual_seed(seed)
    model = build_model(family, _config(family, **overrides))
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return model.eval()


def _obs(b: int = 3, seed: int = 1) -> Observation:
    g = torch.Generator().manual_seed(seed)
    images = {c: torch.randint(0, 256, (b, 64, 64, 3), generator=g, dtype=torch.uint8) for c in CAMERAS}
    prompts = [INSTRUCTIONS[i % 2] for i in range(b)]  # different lengths: padded prompt tokens
    return Observation(state=torch.randn(b, S, generator=g) * 0.5, images=images, prompt=prompts)


# ---------------------------------------------------------------------------- the reference
def _rms(x, weight, eps=1e-6):
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps) * (1 + weight)


def _ada_rms(x, dense, cond, eps=1e-6):
    scale, shift, gate = dense(cond)[:, None].chunk(3, dim=-1)
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps) * (1 + scale) + shift, gate


def _rope(x, pos, theta=10_000.0):
    hd = x.shape[-1]
    inv = 1.0 / theta ** (torch.arange(0, hd, 2, dtype=torch.float32) / hd)
    ang = pos[..., None].float() * inv  # [B, N, hd/2]
    cos, sin = torch.cat([ang.cos(), ang.cos()], -1)[:, None], torch.cat([ang.sin(), ang.sin()], -1)[:, None]
    x1, x2 = x[..., : hd // 2], x[..., hd // 2 :]
    return x * cos + torch.cat([-x2, x1], -1) * sin


def _mlp(mlp, x):
    return mlp.down_proj(F.gelu(mlp.gate_proj(x), approximate="tanh") * mlp.up_proj(x))


def _sinusoid(t, dim):
    periods = 4e-3 * (4.0 / 4e-3) ** np.linspace(0.0, 1.0, dim // 2)
    ang = 2 * np.pi * t.double().numpy()[:, None] / periods[None]
    return torch.from_numpy(np.concatenate([np.sin(ang), np.cos(ang)], -1)).float()


def reference_velocity(model: Pi0Flow, obs: Observation, x_t: torch.Tensor, t: torch.Tensor):
    """One uncached forward over [prefix; suffix] with big_vision's block mask: token i sees token
    j iff j is real and cumsum(ar)[j] <= cumsum(ar)[i], ar = 0 over the prefix, then pi0: 1 at the
    state token and at the first action token (pi0.5: at the first action token), 0 after."""
    cfg, pi05 = model.config, model.config.pi05
    prefix, pad, state = model.embed_prefix(obs)
    b, p, _ = prefix.shape
    a = model.action_in_proj(F.pad(x_t, (0, cfg.padded_action_dim - D)))
    temb = _sinusoid(t, cfg.expert.width)
    if pi05:
        cond = F.silu(model.time_mlp_out(F.silu(model.time_mlp_in(temb))))
        suffix, ar_suffix = a, [1] + [0] * (C - 1)
    else:
        cond = None
        mixed = model.action_time_mlp_out(
            F.silu(model.action_time_mlp_in(torch.cat([a, temb[:, None].expand_as(a)], -1)))
        )
        suffix, ar_suffix = torch.cat([model.state_proj(state)[:, None], mixed], 1), [1, 1] + [0] * (C - 1)
    s = suffix.shape[1]
    real = torch.cat([pad, torch.ones(b, s, dtype=torch.bool)], 1)
    cum = torch.tensor([0] * p + ar_suffix).cumsum(0)
    allowed = (cum[None, :] <= cum[:, None])[None] & real[:, None, :]  # [B, N, N]
    pos = real.long().cumsum(1) - 1
    hp, hs = prefix, suffix
    vlm, expert = model.paligemma.language_model.layers, model.expert.layers
    hd, heads = cfg.vlm.head_dim, cfg.vlm.heads
    for vl, el in zip(vlm, expert, strict=True):
        xp = _rms(hp, vl.input_layernorm.weight)
        xs, g1 = _ada_rms(hs, el.input_layernorm.dense, cond) if pi05 else (_rms(hs, el.input_layernorm.weight), 1)
        joint = {name: torch.cat([getattr(vl.self_attn, name)(xp), getattr(el.self_attn, name)(xs)], 1)
                 for name in ("q_proj", "k_proj", "v_proj")}  # fmt: skip
        q = joint["q_proj"].view(b, p + s, heads, hd).transpose(1, 2)
        k = joint["k_proj"].view(b, p + s, -1, hd).transpose(1, 2)
        v = joint["v_proj"].view(b, p + s, -1, hd).transpose(1, 2)
        q, k = _rope(q, pos), _rope(k, pos)
        k, v = k.expand(-1, heads, -1, -1), v.expand(-1, heads, -1, -1)  # one KV head
        scores = (q @ k.transpose(-1, -2)) / math.sqrt(hd)
        att = scores.masked_fill(~allowed[:, None], float("-inf")).softmax(-1) @ v
        att = att.transpose(1, 2).reshape(b, p + s, heads * hd)
        hp = hp + vl.self_attn.o_proj(att[:, :p])
        hs = hs + el.self_attn.o_proj(att[:, p:]) * g1
        hp = hp + _mlp(vl.mlp, _rms(hp, vl.post_attention_layernorm.weight))
        if pi05:
            x, g2 = _ada_rms(hs, el.post_attention_layernorm.dense, cond)
            hs = hs + _mlp(el.mlp, x) * g2
        else:
            hs = hs + _mlp(el.mlp, _rms(hs, el.post_attention_layernorm.weight))
    h = _ada_rms(hs, model.expert.norm.dense, cond)[0] if pi05 else _rms(hs, model.expert.norm.weight)
    h = h[:, -C:]
    return model.action_out_proj(h)[..., :D], h


@pytest.mark.parametrize("family", FAMILIES)
def test_the_cached_path_equals_the_uncached_joint_forward(family):
    model = _model(family)
    obs = _obs()
    assert not obs_pad_is_full(model, obs), "the test needs padded prompt tokens"
    x_t, t = torch.randn(3, C, D), torch.tensor([0.9, 0.5, 0.1])
    with torch.no_grad():
        ctx = model.encode(obs)
        v_ref, h_ref = reference_velocity(model, obs, x_t, t)
        for _ in range(2):  # the cache is read, never grown: a second step sees the same prefix
            v, h = model.velocity(x_t, t, ctx)
            torch.testing.assert_close(v, v_ref, atol=2e-5, rtol=1e-4)
            torch.testing.assert_close(h, h_ref, atol=2e-5, rtol=1e-4)
        # one 0-d time for the batch (the samplers' form) is the same as that time per row
        v0, _ = model.velocity(x_t, torch.tensor(0.5), ctx)
        torch.testing.assert_close(v0, model.velocity(x_t, torch.full((3,), 0.5), ctx)[0])
        # rows of a context are the contexts of those rows
        rows = torch.tensor([2, 0])
        torch.testing.assert_close(model.velocity(x_t[rows], t[rows], ctx[rows])[0], v[rows])


def obs_pad_is_full(model: Pi0Flow, obs: Observation) -> bool:
    return bool(model.embed_prefix(obs)[1].all())


@pytest.mark.parametrize("family", FAMILIES)
def test_the_prompt_and_the_images_reach_the_actions(family):
    model = _model(family)
    obs = _obs()
    x_t, t = torch.randn(3, C, D), torch.tensor(0.7)
    with torch.no_grad():
        v = model.velocity(x_t, t, model.encode(obs))[0]
        other = Observation(state=obs.state, images=obs.images, prompt=[INSTRUCTIONS[1]] * 3)
        v_prompt = model.velocity(x_t, t, model.encode(other))[0]
        flipped = Observation(state=obs.state, images={c: im.flip(1) for c, im in obs.images.items()},
                              prompt=obs.prompt)  # fmt: skip
        v_image = model.velocity(x_t, t, model.encode(flipped))[0]
    assert torch.allclose(v[1], v_prompt[1]) and not torch.allclose(v[0], v_prompt[0], atol=1e-4)
    assert not torch.allclose(v, v_image, atol=1e-4)


def reference_pooled_prefix(model: Pi0Flow, obs: Observation) -> torch.Tensor:
    """The VLM alone over the prefix, bidirectional among its real tokens (the prefix rows of the
    joint forward above, which never see the suffix), its final norm, then a loop that averages
    each row's real tokens."""
    cfg = model.config
    hp, pad, _ = model.embed_prefix(obs)
    b, p, _ = hp.shape
    allowed = pad[:, None, :].expand(b, p, p)
    pos = pad.long().cumsum(1) - 1
    lm = model.paligemma.language_model
    hd, heads = cfg.vlm.head_dim, cfg.vlm.heads
    for vl in lm.layers:
        x = _rms(hp, vl.input_layernorm.weight)
        q = vl.self_attn.q_proj(x).view(b, p, heads, hd).transpose(1, 2)
        k = vl.self_attn.k_proj(x).view(b, p, -1, hd).transpose(1, 2)
        v = vl.self_attn.v_proj(x).view(b, p, -1, hd).transpose(1, 2)
        q, k = _rope(q, pos), _rope(k, pos)
        k, v = k.expand(-1, heads, -1, -1), v.expand(-1, heads, -1, -1)  # one KV head
        scores = (q @ k.transpose(-1, -2)) / math.sqrt(hd)
        att = scores.masked_fill(~allowed[:, None], float("-inf")).softmax(-1) @ v
        hp = hp + vl.self_attn.o_proj(att.transpose(1, 2).reshape(b, p, heads * hd))
        hp = hp + _mlp(vl.mlp, _rms(hp, vl.post_attention_layernorm.weight))
    hidden = _rms(hp, lm.norm.weight)
    rows = []
    for i in range(b):
        real = [hidden[i, j] for j in range(p) if pad[i, j]]
        rows.append(sum(real) / len(real))
    return torch.stack(rows)


@pytest.mark.parametrize("family", FAMILIES)
def test_the_critic_features_are_the_mean_vlm_hidden_over_the_real_prefix_tokens(family):
    model = _model(family)
    obs = _obs()
    assert not obs_pad_is_full(model, obs), "the test needs padded prompt tokens"
    with torch.no_grad():
        ctx = model.encode(obs)
        got = model.critic_features(ctx)
        torch.testing.assert_close(got, reference_pooled_prefix(model, obs), atol=2e-5, rtol=1e-4)
        assert got.shape == (3, model.critic_dim) and model.critic_dim == model.config.vlm.width
        if family == "pi05":  # its value features are the same pooled prefix
            torch.testing.assert_close(model.pooled(ctx), got, rtol=0, atol=0)
        # a function of the VLM alone: another action expert gives the same features
        for p in model.expert_parameters():
            p.add_(torch.randn_like(p))
        ctx2 = model.encode(obs)
        torch.testing.assert_close(model.critic_features(ctx2), got, rtol=0, atol=0)
        if family == "pi0":  # whose value features read the expert
            assert not torch.allclose(model.pooled(ctx2), model.pooled(ctx))
        torch.testing.assert_close(model.critic_features(ctx[torch.tensor([2, 0])]), got[[2, 0]])
    # the prefix cache is frozen with the VLM, LoRA adapters in it make it trainable
    assert model.context_frozen
    assert not _model(family, freeze_vlm=False).context_frozen
    assert not _model(family, lora_rank=2).context_frozen


# ---------------------------------------------------------------------------- exploration
@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("method", ["structrl", "gaussian", "flow_sde"])
def test_the_replay_log_prob_equals_the_rollout_log_prob(family, method):
    model = _model(family)
    scheme = make_scheme(method, model, denoise_steps=3, sigma=0.1)
    obs = _obs()
    with torch.no_grad():
        sampled = scheme.sample(model, model.encode(obs), torch.Generator().manual_seed(3))
    log_prob = scheme.log_prob(model, model.encode(obs), sampled)  # a fresh encode, with gradients
    torch.testing.assert_close(log_prob, sampled.log_prob, atol=1e-4, rtol=1e-5)
    assert sampled.action.shape == (3, C, D) and torch.isfinite(log_prob).all()
    log_prob.sum().backward()
    assert model.action_out_proj.weight.grad is not None


def test_explore_false_is_the_euler_ode_from_the_same_x1():
    model = _model("pi0")
    scheme = make_scheme("structrl", model, denoise_steps=4, sigma=0.1)
    with torch.no_grad():
        ctx = model.encode(_obs())
        clean = scheme.sample(model, ctx, torch.Generator().manual_seed(5), explore=False).action
        ode = euler_sample(model, ctx, 4, generator=torch.Generator().manual_seed(5)).x0
    torch.testing.assert_close(clean, ode)


# ---------------------------------------------------------------------------- what trains
def _sft_loss(model: Pi0Flow) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    obs = _obs()
    x0, x1 = torch.randn(3, C, D, generator=g), torch.randn(3, C, D, generator=g)
    return flow_matching_loss(model, model.encode(obs), x0, x1=x1, t=torch.tensor([0.2, 0.5, 0.9])).mean()


@pytest.mark.parametrize("family", FAMILIES)
def test_gradients_reach_the_expert_and_not_a_frozen_vlm(family):
    model = _model(family).train()
    _sft_loss(model).backward()
    assert all(p.grad is None for p in model.vlm_parameters())
    assert all(not p.requires_grad for p in model.vlm_parameters())
    expert = dict(model.named_parameters())
    for name in (
        "expert.layers.0.self_attn.q_proj.weight",
        "expert.layers.1.mlp.down_proj.weight",
        "action_in_proj.weight",
    ):
        assert expert[name].grad is not None and expert[name].grad.abs().sum() > 0, name

    unfrozen = _model(family, freeze_vlm=False).train()
    _sft_loss(unfrozen).backward()
    vision = unfrozen.paligemma.vision_tower.embeddings.patch_embedding.weight
    language = unfrozen.paligemma.language_model.layers[0].self_attn.k_proj.weight
    assert vision.grad is not None and vision.grad.abs().sum() > 0
    assert language.grad is not None and language.grad.abs().sum() > 0


def test_lora_trains_adapters_on_the_frozen_language_model():
    model = _model("pi0", lora_rank=2).train()
    lora = [p for n, p in model.named_parameters() if "lora_" in n]
    base = [p for n, p in model.paligemma.named_parameters() if "lora_" not in n]
    assert lora and all(p.requires_grad for p in lora) and not any(p.requires_grad for p in base)
    _sft_loss(model).backward()
    # every layer's keys and values reach the actions (the last layer's queries, output and MLP
    # feed only the prefix's own final hidden, which pi0's actions do not read)
    grads = {n: p.grad for n, p in model.named_parameters() if "lora_B" in n}
    for layer in range(model.config.vlm.depth):
        for proj in ("k_proj", "v_proj"):
            g = grads[f"paligemma.language_model.layers.{layer}.self_attn.{proj}.lora_B.default.weight"]
            assert g is not None and g.abs().sum() > 0
    # lora_B starts at zero, so the adapters change nothing before training
    plain = _model("pi0").eval()
    model.eval()
    with torch.no_grad():
        for p in lora:
            p.zero_()
        x_t = torch.randn(3, C, D)
        plain.load_state_dict(
            {k.replace(".base_layer", ""): v for k, v in model.state_dict().items() if "lora_" not in k}
        )
        torch.testing.assert_close(model.velocity(x_t, torch.tensor(0.3), model.encode(_obs()))[0],
                                   plain.velocity(x_t, torch.tensor(0.3), plain.encode(_obs()))[0])  # fmt: skip


@pytest.mark.parametrize("family", FAMILIES)
def test_gradient_checkpointing_gives_the_same_gradients(family):
    grads = []
    for checkpointing in (False, True):
        model = _model(family, freeze_vlm=False, gradient_checkpointing=checkpointing).train()
        _sft_loss(model).backward()
        grads.append({n: p.grad for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    for name, g in grads[0].items():
        torch.testing.assert_close(grads[1][name], g, atol=1e-6, rtol=1e-5, msg=name)


def test_bf16_autocast_runs_close_to_float32():
    model = _model("pi05")
    fast = _model("pi05", autocast_bf16=True)
    x_t = torch.randn(3, C, D)
    with torch.no_grad():
        v = model.velocity(x_t, torch.tensor(0.4), model.encode(_obs()))[0]
        v16, h16 = fast.velocity(x_t, torch.tensor(0.4), fast.encode(_obs()))
    assert v16.dtype == torch.float32 and h16.dtype == torch.float32
    assert (v16 - v).abs().max() < 0.05 * v.abs().max()


@pytest.mark.parametrize("family", FAMILIES)
def test_bf16_weights_run(family):
    model = _model(family).to(torch.bfloat16)
    with torch.no_grad():
        ctx = model.encode(_obs())
        v, h = model.velocity(torch.randn(3, C, D), torch.tensor(0.4), ctx)
    assert v.dtype == torch.float32 and torch.isfinite(v).all() and torch.isfinite(h).all()
    assert ctx.features.dtype == torch.float32 and ctx.keys[0].dtype == torch.bfloat16


# ---------------------------------------------------------------------------- registry, checkpoints
def test_build_by_family_name_and_a_json_round_trip_of_the_config():
    for family, cls in (("pi0", Pi0Flow), ("pi05", Pi05Flow)):
        config = _config(family)
        assert Pi0Config(**json.loads(json.dumps(config.to_dict()))) == config
        model = build_model(family, config.to_dict())
        assert type(model) is cls and family_of(model) == family and model.image_size == 64
        assert model.hidden_dim == config.expert.width
        assert model.context_dim == (config.vlm.width if family == "pi05" else config.expert.width)
    with pytest.raises(ValueError, match=r"Pi05Flow needs Pi0Config.pi05=True"):
        build_model("pi05", _config("pi0").to_dict())
    with pytest.raises(ValueError, match="not a pi0 model config"):
        build_model("pi0", {**_config("pi0").to_dict(), "layers": 3})
    with pytest.raises(ValueError, match=r"expert.depth \(3\) must equal vlm.depth"):
        _config("pi0", expert={**_config("pi0").to_dict()["expert"], "depth": 3})


@pytest.mark.parametrize("family", FAMILIES)
def test_a_checkpoint_round_trip_through_the_registry(tmp_path, family):
    model = _model(family)
    rng = np.random.default_rng(0)
    stats = NormStats(rng.normal(size=S), rng.uniform(0.5, 2, S), rng.normal(size=D), rng.uniform(0.5, 2, D))
    path = save_checkpoint(tmp_path / "ckpt", model=model, policy=PolicyConfig("PushCube-v1", "pd_ee_delta_pose"),
                           stats=stats, step=2)  # fmt: skip
    ckpt = load_checkpoint(path)
    assert ckpt.family == family and ckpt.model_config == model.config
    loaded = ckpt.build_model().eval()
    x_t = torch.randn(3, C, D)
    with torch.no_grad():
        torch.testing.assert_close(loaded.velocity(x_t, torch.tensor(0.6), loaded.encode(_obs()))[0],
                                   model.velocity(x_t, torch.tensor(0.6), model.encode(_obs()))[0])  # fmt: skip


# ---------------------------------------------------------------------------- input
def test_prompt_formats_and_state_bins():
    x = np.random.default_rng(0).uniform(-1, 1, 1000)
    x = np.concatenate([x, [-1.0, 1.0 - 1e-9, 0.0]])
    np.testing.assert_array_equal(discretize_state(x), np.digitize(x, np.linspace(-1, 1, 257)[:-1]) - 1)
    assert discretize_state(np.array([-3.0, 1.0, 5.0])).tolist() == [0, 255, 255]
    tok = WordTokenizer(word_vocabulary(INSTRUCTIONS, pi05=True))
    ids = prompt_ids(tok, " push_the cube\n", np.array([-1.0, 0.0]))
    words = ["task", ":", "push", "the", "cube", ",", "state", ":", "0", "128", ";", "\n", "action", ":"]
    assert ids == [1, *[tok.encode(w)[0] if w != "\n" else 2 for w in words]]
    assert prompt_ids(tok, "push the cube") == [1, *tok.encode("push the cube"), 2]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda o: o.images.pop("hand"), r"obs.images lacks camera\(s\) \['hand'\]"),
        (lambda o: o.images.update(base=o.images["base"].float()), r"obs.images\['base'\] must be uint8"),
        (lambda o: o.images.update(base=o.images["base"][..., :2]), r"obs.images\['base'\] must be \[B, H, W, 3\]"),
        (lambda o: setattr(o, "prompt", None), "obs.prompt is required"),
        (lambda o: setattr(o, "prompt", "push the blue cube"), "prompt word 'blue' is not in the tokenizer"),
        (
            lambda o: setattr(o, "prompt", "push the cube " * 20),
            r"obs.prompt\[0\] is \d+ tokens, over the model's budget",
        ),
        (lambda o: setattr(o, "state", o.state[:, :4]), r"obs.state must be \[B=3, 9\]"),
    ],
)
def test_bad_input_is_an_error_naming_the_field(change, message):
    model = _model("pi0")
    obs = _obs()
    change(obs)
    with pytest.raises(ValueError, match=message):
        model.encode(obs)


def test_images_of_another_size_are_resized_with_padding():
    model = _model("pi0")
    obs = _obs()
    big = {c: F.interpolate(im.permute(0, 3, 1, 2).float(), size=(96, 128)).permute(0, 2, 3, 1).to(torch.uint8)
           for c, im in obs.images.items()}  # fmt: skip
    with torch.no_grad():
        ctx = model.encode(Observation(state=obs.state, images=big, prompt=obs.prompt))
    assert ctx.pad.shape == (3, 2 * 16 + model.config.max_token_len)
