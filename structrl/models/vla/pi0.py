"""pi0 / pi0.5 behind the flow-model contract (model families "pi0" and "pi05").

- `encode(obs)`: the prefix, every camera's SigLIP tokens (projected to the VLM width) then the
  prompt's token embeddings (pi0.5: the task's state dims, unpadded, discretised into the prompt), through the
  PaliGemma Gemma once; returns a `PrefixContext` (per-layer keys and values, the prefix mask,
  pi0's padded state, and the features a value head reads).
- `velocity(x_t, t, ctx)`: the action expert over the suffix, attending to the cached prefix at
  every layer (`joint.suffix_forward`). pi0's suffix is [state token; C action tokens], the
  action tokens mixing the noisy action with a sinusoidal time embedding (`action_time_mlp_*`);
  pi0.5's is the C action tokens alone, the time entering through the expert's adaRMS norms
  (`time_mlp_*`). Masks: the prefix is bidirectional; the state token sees the prefix and
  itself; the action tokens see the prefix, the state and each other.
  Returns (v, h) with h the expert's final-norm hidden at the C action positions.

Time convention: openpi and LeRobot interpolate x_t = t * noise + (1 - t) * action, regress the
velocity noise - action and integrate t = 1 -> 0 by x <- x - (1/T) v; that is `structrl.flow`'s
convention exactly, so nothing is flipped at this boundary.

Actions: the expert works in the checkpoint's `padded_action_dim` (32); `velocity` pads x_t with
zeros after the task's `action_dim` and returns only the task's dimensions of v (the padded
dimensions are held at their clean value 0, never integrated). The state is zero-padded to
`max_state_dim` likewise.

Value features (`pooled`): pi0.5 reads the prefix (the mean of the VLM's final hidden over the
real prefix tokens, width vlm.width); pi0 reads the action expert's output at the state token,
which attends only to the prefix and itself, so it is a function of the observation alone
(width expert.width). An AWAC critic reads the pooled prefix for both (`critic_features`).

transformers is imported when a model is built, not with this module: the model registry lists
these families without loading it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from structrl.models.base import FlowModel, Observation
from structrl.models.vla.config import Pi0Config
from structrl.models.vla.joint import AdaRMSNorm, prefix_forward, suffix_forward
from structrl.models.vla.prompt import make_tokenizer, tokenize_prompts

TIME_MIN_PERIOD = 4e-3  # openpi's sinusoidal time embedding: periods from 4e-3 to 4
TIME_MAX_PERIOD = 4.0


@dataclass
class PrefixContext:
    """What `encode` returns: the prefix KV cache of one batch of observations.

    keys / values: per layer [B, KV, P, head_dim], rotated; pad [B, P] True at real prefix
    tokens; state [B, max_state_dim] (pi0's state token input; None for pi0.5); features
    [B, context_dim] (`Pi0Flow.pooled`); prefix_features [B, vlm.width], the mean of the VLM's
    final hidden over the real prefix tokens (`Pi0Flow.critic_features`; pi0.5's `features`).
    Samplers treat it as a batch: `shape[0]`, `device`, `ctx[rows]` and
    `repeat_interleave(n, dim=0)` act on the rows of every tensor.
    """

    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    pad: torch.Tensor
    state: torch.Tensor | None
    features: torch.Tensor
    prefix_features: torch.Tensor

    @property
    def shape(self) -> torch.Size:
        return torch.Size([self.pad.shape[0]])

    @property
    def device(self) -> torch.device:
        return self.pad.device

    def map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> PrefixContext:
        return PrefixContext(
            keys=[fn(k) for k in self.keys],
            values=[fn(v) for v in self.values],
            pad=fn(self.pad),
            state=None if self.state is None else fn(self.state),
            features=fn(self.features),
            prefix_features=fn(self.prefix_features),
        )

    def __getitem__(self, rows) -> PrefixContext:
        return self.map(lambda x: x[rows])

    def _tensors(self) -> list[torch.Tensor]:
        state = [] if self.state is None else [self.state]
        return [*self.keys, *self.values, self.pad, *state, self.features, self.prefix_features]

    def __setitem__(self, rows, other: PrefixContext) -> None:
        """Write `other`'s rows into rows `rows` of every tensor (to fill a cache made by `new_rows`)."""
        mine, theirs = self._tensors(), other._tensors()
        if len(mine) != len(theirs):
            raise ValueError("a prefix context takes rows of a context of the same layout")
        for dst, src in zip(mine, theirs, strict=True):
            dst[rows] = src

    def new_rows(self, rows: int) -> PrefixContext:
        """An uninitialised context of `rows` rows, each tensor shaped and typed like this one's."""
        return self.map(lambda x: x.new_empty((rows, *x.shape[1:])))

    @property
    def nbytes(self) -> int:
        return sum(x.nbytes for x in self._tensors())

    def repeat_interleave(self, repeats: int, dim: int = 0) -> PrefixContext:
        if dim != 0:
            raise ValueError("a prefix context repeats along its batch dimension (dim=0) only")
        return self.map(lambda x: x.repeat_interleave(repeats, dim=0))

    def detach(self) -> PrefixContext:
        return self.map(torch.Tensor.detach)

    def to(self, device: torch.device | str) -> PrefixContext:
        return self.map(lambda x: x.to(device))


def time_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """openpi's sine-cosine embedding of t [B]: [sin(2 pi t / p), cos(2 pi t / p)] over `dim / 2`
    periods p spaced geometrically in [4e-3, 4] (computed in float64, returned in float32)."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = TIME_MIN_PERIOD * (TIME_MAX_PERIOD / TIME_MIN_PERIOD) ** fraction
    angle = (2 * math.pi / period)[None] * t.to(torch.float64)[:, None]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1).float()


def preprocess_images(rgb: torch.Tensor, size: int, *, name: str = "image") -> torch.Tensor:
    """uint8 [B, H, W, 3] -> float [B, 3, size, size] in [-1, 1]: resized keeping the aspect
    ratio and padded with black (openpi's resize-with-pad), skipped when already size x size."""
    if rgb.dtype != torch.uint8:
        raise ValueError(f"obs.images[{name!r}] must be uint8, got {rgb.dtype}")
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise ValueError(f"obs.images[{name!r}] must be [B, H, W, 3], got {list(rgb.shape)}")
    x = rgb.permute(0, 3, 1, 2).float() / 255.0
    h, w = x.shape[-2:]
    if (h, w) != (size, size):
        scale = size / max(h, w)
        nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
        x = F.interpolate(x, size=(nh, nw), mode="bilinear", align_corners=False, antialias=True).clamp(0, 1)
        top, left = (size - nh) // 2, (size - nw) // 2
        x = F.pad(x, (left, size - nw - left, top, size - nh - top), value=0.0)
    return x * 2.0 - 1.0


class ExpertStack(nn.Module):
    """The action expert's Gemma layers and final norm (no token embedding: its inputs are the
    suffix projections). With `adarms` every norm is an `AdaRMSNorm` on the time condition."""

    def __init__(self, gemma_config, *, adarms: bool) -> None:
        super().__init__()
        from transformers.models.gemma.modeling_gemma import GemmaDecoderLayer, GemmaRMSNorm

        width, eps = gemma_config.hidden_size, gemma_config.rms_norm_eps
        self.layers = nn.ModuleList(GemmaDecoderLayer(gemma_config, i) for i in range(gemma_config.num_hidden_layers))
        self.norm = AdaRMSNorm(width, width, eps) if adarms else GemmaRMSNorm(width, eps)
        if adarms:
            for layer in self.layers:
                layer.input_layernorm = AdaRMSNorm(width, width, eps)
                layer.post_attention_layernorm = AdaRMSNorm(width, width, eps)


def _gemma_config(spec, *, vocab_size: int, config: Pi0Config):
    from transformers import GemmaConfig

    return GemmaConfig(
        vocab_size=vocab_size, hidden_size=spec.width, intermediate_size=spec.mlp_dim, num_hidden_layers=spec.depth,
        num_attention_heads=spec.heads, num_key_value_heads=spec.kv_heads, head_dim=spec.head_dim,
        hidden_act="gelu_pytorch_tanh", rms_norm_eps=config.rms_eps,
        rope_parameters={"rope_type": "default", "rope_theta": config.rope_theta},
        max_position_embeddings=max(8192, config.prefix_len + config.chunk_size + 1),
        pad_token_id=None, bos_token_id=None, eos_token_id=None,  # the prompt tokenizer's ids are its own
    )  # fmt: skip


def _paligemma(config: Pi0Config) -> nn.Module:
    from transformers import PaliGemmaConfig, SiglipVisionConfig
    from transformers.models.paligemma.modeling_paligemma import PaliGemmaModel

    v = config.vision
    vision = SiglipVisionConfig(
        hidden_size=v.width, intermediate_size=v.mlp_dim, num_hidden_layers=v.depth, num_attention_heads=v.heads,
        image_size=v.image_size, patch_size=v.patch_size, vision_use_head=False,
    )  # fmt: skip
    text = _gemma_config(config.vlm, vocab_size=config.vocab_size, config=config)
    return PaliGemmaModel(PaliGemmaConfig(vision_config=vision, text_config=text, projection_dim=config.vlm.width))


class Pi0Flow(FlowModel):
    """pi0 (and, as `Pi05Flow`, pi0.5) from a `Pi0Config`: PaliGemma prefix + Gemma action expert."""

    PI05 = False
    STATE_NORM = "zscore"  # how SFT normalises the state (`structrl.sft.state_norm_of`): state_proj reads it

    def __init__(self, config: Pi0Config) -> None:
        super().__init__()
        if config.pi05 != self.PI05:
            raise ValueError(f"{type(self).__name__} needs Pi0Config.pi05={self.PI05} (family {config.family!r} "
                             f"builds {'Pi05Flow' if config.pi05 else 'Pi0Flow'})")  # fmt: skip
        self.config = config
        self.chunk_size = config.chunk_size
        self.action_dim = config.action_dim
        self.action_groups = config.action_groups
        self.hidden_dim = config.expert.width
        self.context_dim = config.vlm.width if config.pi05 else config.expert.width
        self.image_size = config.vision.image_size
        self.state_dim = config.state_dim
        self.cameras = config.cameras
        self.tokenizer = make_tokenizer(config.tokenizer)
        if self.tokenizer.vocab_size > config.vocab_size:
            raise ValueError(f"Pi0Config.tokenizer has {self.tokenizer.vocab_size} ids, over vocab_size "
                             f"{config.vocab_size}")  # fmt: skip
        w, pa = config.expert.width, config.padded_action_dim
        self.paligemma = _paligemma(config)
        self.expert = ExpertStack(_gemma_config(config.expert, vocab_size=1, config=config), adarms=config.pi05)
        self.action_in_proj = nn.Linear(pa, w)
        self.action_out_proj = nn.Linear(w, pa)
        if config.pi05:
            self.time_mlp_in = nn.Linear(w, w)
            self.time_mlp_out = nn.Linear(w, w)
        else:
            self.state_proj = nn.Linear(config.max_state_dim, w)
            self.action_time_mlp_in = nn.Linear(2 * w, w)
            self.action_time_mlp_out = nn.Linear(w, w)
        # the suffix's own attention (True: row sees column); pi0's state token sees only itself
        s = config.chunk_size + (0 if config.pi05 else 1)
        suffix_mask = torch.ones(s, s, dtype=torch.bool)
        if not config.pi05:
            suffix_mask[0, 1:] = False
        self.register_buffer("_suffix_mask", suffix_mask, persistent=False)
        if config.freeze_vlm:
            self.paligemma.requires_grad_(requires_grad=False)
        if config.lora_rank > 0:
            from peft import LoraConfig, inject_adapter_in_model

            lora = LoraConfig(
                r=config.lora_rank, lora_alpha=config.lora_alpha, target_modules=list(config.lora_targets)
            )
            inject_adapter_in_model(lora, self.paligemma.language_model)

    # ------------------------------------------------------------------ helpers
    def _autocast(self):
        if not self.config.autocast_bf16:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.action_in_proj.weight.device.type, dtype=torch.bfloat16)

    @property
    def _checkpointing(self) -> bool:
        return self.config.gradient_checkpointing and self.training and torch.is_grad_enabled()

    def _images(self, obs: Observation) -> list[torch.Tensor]:
        images = obs.images
        if images is None and obs.rgb is not None and len(self.cameras) == 1:
            images = {self.cameras[0]: obs.rgb}
        if images is None:
            raise ValueError(f"obs.images is required: this model reads cameras {list(self.cameras)}")
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise ValueError(f"obs.images lacks camera(s) {missing}; the model reads {list(self.cameras)}")
        return [preprocess_images(images[c], self.image_size, name=c) for c in self.cameras]

    def _state(self, obs: Observation, batch: int) -> torch.Tensor:
        if obs.state is None:
            raise ValueError("obs.state is required by pi0 / pi0.5")
        if obs.state.shape != (batch, self.config.state_dim):
            raise ValueError(f"obs.state must be [B={batch}, {self.config.state_dim}], got {list(obs.state.shape)}")
        return F.pad(obs.state.float(), (0, self.config.max_state_dim - self.config.state_dim))

    def _prompts(self, obs: Observation, batch: int) -> Sequence[str]:
        if obs.prompt is None:
            raise ValueError("obs.prompt is required: pi0 / pi0.5 read a task instruction")
        prompts = [obs.prompt] * batch if isinstance(obs.prompt, str) else list(obs.prompt)
        if len(prompts) != batch:
            raise ValueError(f"obs.prompt has {len(prompts)} prompts for a batch of {batch}")
        return prompts

    def embed_prefix(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(prefix embeddings [B, P, W], real-token mask [B, P], padded state [B, max_state_dim])."""
        images = self._images(obs)
        b = images[0].shape[0]
        if any(x.shape[0] != b for x in images):
            raise ValueError("obs.images have different batch sizes")
        state = self._state(obs, b)
        pg = self.paligemma
        pixels = pg.vision_tower.embeddings.patch_embedding.weight.dtype  # float32, or bf16 weights
        embeds = [pg.multi_modal_projector(pg.vision_tower(pixel_values=x.to(pixels)).last_hidden_state)
                  for x in images]  # fmt: skip
        c = self.config
        # pi0.5 writes the task's state dims into the prompt, before padding (openpi's TokenizePrompt
        # runs before PadStatesAndActions; LeRobot's Pi05PrepareStateTokenizerProcessorStep likewise)
        states = state[:, : c.state_dim].detach().cpu().numpy() if c.pi05 else None
        tokens, token_mask = tokenize_prompts(self.tokenizer, self._prompts(obs, b), c.max_token_len, states=states,
                                              bins=c.state_bins, device=state.device)  # fmt: skip
        # pi0 scales its language embeddings by sqrt(width); written out here because transformers'
        # own embedding module applies that scale in some versions and not in others
        table = pg.language_model.embed_tokens.weight
        embeds.append((F.embedding(tokens, table) * math.sqrt(table.shape[1])).to(embeds[0].dtype))
        pad = torch.cat([torch.ones(e.shape[:2], dtype=torch.bool, device=state.device) for e in embeds[:-1]]
                        + [token_mask], dim=1)  # fmt: skip
        return torch.cat(embeds, dim=1), pad, state

    def _state_token(self, state: torch.Tensor) -> torch.Tensor:
        """pi0's state token [B, 1, W] from the padded state."""
        return self.state_proj(state.to(self.state_proj.weight.dtype))[:, None]

    def _suffix(self, tokens: torch.Tensor, ctx: PrefixContext, cond: torch.Tensor | None) -> torch.Tensor:
        """The expert's hidden [B, S, W] over suffix tokens [B, S, W] (the first S of the suffix)."""
        b, s, _ = tokens.shape
        positions = ctx.pad.sum(dim=1, keepdim=True) + torch.arange(s, device=tokens.device)
        mask = torch.cat([ctx.pad[:, None, :].expand(b, s, -1), self._suffix_mask[:s, :s].expand(b, s, s)], dim=2)
        rotary = self.paligemma.language_model.rotary_emb
        return suffix_forward(self.expert, rotary, ctx.keys, ctx.values, tokens, positions, mask, cond,
                              gradient_checkpointing=self._checkpointing)  # fmt: skip

    # ------------------------------------------------------------------ the contract
    def encode(self, obs: Observation) -> PrefixContext:
        return self.finish_context(self.encode_prefix(obs))

    def encode_prefix(self, obs: Observation) -> PrefixContext:
        """The VLM's part of `encode`: the prefix KV cache, the mask, pi0's padded state and the
        pooled prefix; pi0's `features`, which the action expert computes, are left [B, 0] for
        `finish_context`. With `context_frozen` it reads frozen weights only."""
        with self._autocast():
            embeds, pad, state = self.embed_prefix(obs)
            hidden, keys, values = prefix_forward(self.paligemma.language_model, embeds, pad,
                                                  gradient_checkpointing=self._checkpointing)  # fmt: skip
            real = pad[..., None].to(hidden.dtype)
            pooled_prefix = ((hidden * real).sum(1) / real.sum(1).clamp_min(1.0)).float()
        features = pooled_prefix if self.PI05 else pooled_prefix.new_zeros(pooled_prefix.shape[0], 0)
        return PrefixContext(keys=keys, values=values, pad=pad, state=None if self.PI05 else state,
                             features=features, prefix_features=pooled_prefix)  # fmt: skip

    def finish_context(self, ctx: PrefixContext) -> PrefixContext:
        """`encode_prefix`'s context completed by the action expert: pi0's value features, the
        expert's output at the state token (pi0.5's context is complete already)."""
        if self.PI05:
            return ctx
        with self._autocast():
            features = self._suffix(self._state_token(ctx.state), ctx, None)[:, 0].float()
        return dataclasses.replace(ctx, features=features)

    def prefix_bytes_per_row(self) -> int:
        """Bytes of one row of `encode_prefix`'s context, from the shapes: keys and values,
        2 x depth x kv_heads x P x head_dim elements (float32; bf16 under `autocast_bf16` or with
        bf16 weights), the mask (P bools), the pooled prefix (vlm.width float32) and pi0's padded
        state (max_state_dim float32) or pi0.5's features (vlm.width float32). At openpi's sizes
        with three 224 px cameras (P = 3 x 256 image tokens + the prompt budget): pi0 (P = 816)
        30,090,160 bytes in float32 (15,049,648 in bf16), pi0.5 (P = 968) 35,701,704 (17,859,528);
        the tiny presets with two 64 px cameras: pi0-tiny 12,720, pi05-tiny 25,184."""
        c, v = self.config, self.config.vlm
        bf16 = c.autocast_bf16 or self.paligemma.language_model.embed_tokens.weight.dtype == torch.bfloat16
        p = c.prefix_len
        cache = 2 * v.depth * v.kv_heads * p * v.head_dim * (2 if bf16 else 4)
        return cache + p + 4 * v.width + 4 * (v.width if self.PI05 else c.max_state_dim)

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, ctx: PrefixContext) -> tuple[torch.Tensor, torch.Tensor]:
        b, c, d = x_t.shape
        if d != self.action_dim or c > self.chunk_size:
            raise ValueError(f"x_t must be [B, C<={self.chunk_size}, {self.action_dim}], got {list(x_t.shape)}")
        t = t.reshape(1).expand(b) if t.ndim == 0 else t
        with self._autocast():
            padded = F.pad(x_t, (0, self.config.padded_action_dim - d))
            actions = self.action_in_proj(padded.to(self.action_in_proj.weight.dtype))
            temb = time_embedding(t, self.hidden_dim).to(actions.dtype)
            if self.PI05:
                cond = F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(temb))))
                tokens = actions
            else:
                cond = None
                mixed = torch.cat([actions, temb[:, None].expand_as(actions)], dim=-1)
                tokens = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(mixed)))
                tokens = torch.cat([self._state_token(ctx.state).to(tokens.dtype), tokens], dim=1)
            h = self._suffix(tokens, ctx, cond)[:, -c:]
            v = self.action_out_proj(h)[..., :d]
        return v.float(), h.float()

    def pooled(self, ctx: PrefixContext) -> torch.Tensor:
        return ctx.features

    @property
    def critic_dim(self) -> int:
        return self.config.vlm.width

    def critic_features(self, ctx: PrefixContext) -> torch.Tensor:
        """The pooled VLM prefix [B, vlm.width] (the paper's AWAC critic input, "the cached pooled
        PaliGemma feature"): a function of the observation and the VLM alone, so with the VLM frozen
        it stays fixed while the action expert trains (pi0's `pooled` reads the expert)."""
        return ctx.prefix_features

    @property
    def context_frozen(self) -> bool:
        """No trainable parameter reaches the prefix cache `velocity` reads: the VLM (and any LoRA
        adapter in it) is frozen."""
        return not any(p.requires_grad for p in self.vlm_parameters())

    def check_prompt(self, prompt: str, state: np.ndarray | None = None) -> None:
        """Raise ValueError, saying why, when `encode` could not tokenize `prompt` (a word outside
        the vocabulary, or over `max_token_len` tokens); pi0.5 needs the row's normalised state
        [state_dim], which its prompt holds. What a server checks before a request is batched."""
        c = self.config
        states = None
        if self.PI05:
            if state is None:
                raise ValueError("pi0.5 checks a prompt with its state row")
            states = np.asarray(state, np.float32).reshape(1, -1)[:, : c.state_dim]
        try:
            tokenize_prompts(self.tokenizer, [prompt], c.max_token_len, states=states, bins=c.state_bins)
        except ValueError as e:
            raise ValueError(str(e).replace("obs.prompt[0] ", "the prompt ")) from None

    # ------------------------------------------------------------------ parameters
    def expert_parameters(self) -> list[nn.Parameter]:
        """The action expert and the projections around it (what a frozen-VLM run trains)."""
        return [p for n, p in self.named_parameters() if not n.startswith("paligemma.")]

    def vlm_parameters(self) -> list[nn.Parameter]:
        return list(self.paligemma.parameters())


class Pi05Flow(Pi0Flow):
    """pi0.5: the state in the prompt, the time through the expert's adaRMS norms (family "pi05")."""

    PI05 = True
    # the state enters the prompt as 256 bins over [-1, 1], so SFT takes each dimension's q01 / q99
    # onto [-1, 1] (`structrl.data.normalize.quantile_stats`), as openpi and LeRobot normalise
    # pi0.5's state; a z-score would put a good part of it in the end bins
    STATE_NORM = "quantiles"


def count_parameters(module: nn.Module) -> dict[str, int]:
    """Parameter counts of a `Pi0Flow`: vision, language model, expert (+ projections), total."""
    pg = module.paligemma
    vision = sum(p.numel() for p in pg.vision_tower.parameters()) + sum(
        p.numel() for p in pg.multi_modal_projector.parameters()
    )
    language = sum(p.numel() for p in pg.language_model.parameters())
    expert = sum(p.numel() for p in module.expert_parameters())
    return {"vision": vision, "language": language, "expert": expert, "total": vision + language + expert}
