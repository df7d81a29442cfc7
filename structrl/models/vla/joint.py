"""Joint attention of the PaliGemma language model and the action expert, layer by layer.

The two Gemma stacks share attention: at layer l the expert's queries attend over the keys and
values of the prefix (computed by the VLM's layer l) and of the suffix (computed by the expert's
layer l). The prefix never attends to the suffix, so its keys and values do not depend on it:
`prefix_forward` computes them once per observation (the KV cache) and `suffix_forward` reuses
them for every denoising step. The weights are transformers' Gemma modules (`GemmaDecoderLayer`:
`self_attn.{q,k,v,o}_proj`, `mlp`, `input_layernorm`, `post_attention_layernorm`); the loops that
run them are here, because transformers' own forward has no attention across two stacks and
grows its cache in place.

pi0.5's expert conditions its norms on the flow time (`AdaRMSNorm`: RMS-normalise, then
`* (1 + scale) + shift`, and the residual branch it feeds is multiplied by `gate`; scale, shift
and gate from one linear map of the time embedding), as in openpi's PyTorch port.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn
from torch.nn import functional as F
from torch.utils.checkpoint import checkpoint


class AdaRMSNorm(nn.Module):
    """RMSNorm modulated by a condition [B or 1, cond_dim]: returns (normed, gate)."""

    def __init__(self, dim: int, cond_dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.dense = nn.Linear(cond_dim, 3 * dim)
        nn.init.zeros_(self.dense.weight)  # starts as a plain RMSNorm up to the bias

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        xf = x.float()
        normed = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        scale, shift, gate = self.dense(cond)[:, None].chunk(3, dim=-1)
        return (normed * (1 + scale.float()) + shift.float()).to(x.dtype), gate.to(x.dtype)


def _norm(norm: nn.Module, x: torch.Tensor, cond: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    if isinstance(norm, AdaRMSNorm):
        if cond is None:
            raise ValueError("an adaRMS norm needs its condition (the time embedding)")
        return norm(x, cond)
    return norm(x), None


def _residual(x: torch.Tensor, y: torch.Tensor, gate: torch.Tensor | None) -> torch.Tensor:
    return x + y if gate is None else x + y * gate


def rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotary embedding of x [B, H, N, hd] with cos/sin [B, N, hd] (Gemma's half-split layout)."""
    half = x.shape[-1] // 2
    rotated = torch.cat([-x[..., half:], x[..., :half]], dim=-1)
    return x * cos[:, None] + rotated * sin[:, None]


def _project(layer: nn.Module, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor):
    """Queries [B, H, N, hd] and keys, values [B, KV, N, hd] of one layer, rotated."""
    attn = layer.self_attn
    b, n, _ = x.shape
    shape = (b, n, -1, attn.head_dim)
    q = attn.q_proj(x).view(shape).transpose(1, 2)
    k = attn.k_proj(x).view(shape).transpose(1, 2)
    v = attn.v_proj(x).view(shape).transpose(1, 2)
    return rotate(q, cos, sin), rotate(k, cos, sin), v


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Softmax attention [B, Nq, H * hd]; mask [B, Nq, Nk] is True where a query sees a key.
    KV heads are shared by groups of query heads; the scale is head_dim^-1/2 (Gemma's)."""
    groups = q.shape[1] // k.shape[1]
    if groups > 1:
        k, v = k.repeat_interleave(groups, dim=1), v.repeat_interleave(groups, dim=1)
    out = F.scaled_dot_product_attention(q, k.to(q.dtype), v.to(q.dtype), attn_mask=mask[:, None])
    b, h, n, d = out.shape
    return out.transpose(1, 2).reshape(b, n, h * d)


def _maybe_checkpoint(fn: Callable, *args, enabled: bool):
    if enabled:
        return checkpoint(fn, *args, use_reentrant=False)
    return fn(*args)


def _block(layer: nn.Module, h, q, k, v, mask, gate, cond):
    """The rest of a decoder layer once its attention inputs exist: o_proj, (gated) residual, MLP."""
    attn = attend(q, k, v, mask)
    h = _residual(h, layer.self_attn.o_proj(attn), gate)
    x, gate = _norm(layer.post_attention_layernorm, h, cond)
    return _residual(h, layer.mlp(x), gate)


def prefix_forward(
    language_model: nn.Module, embeds: torch.Tensor, pad: torch.Tensor, *, gradient_checkpointing: bool = False
) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
    """Run the VLM's Gemma over the prefix (bidirectional among its real tokens).

    embeds [B, P, W], pad [B, P] True at real tokens. Returns the final-norm hidden [B, P, W] and
    per-layer rotated keys and values [B, KV, P, hd] (the cache the suffix reads).
    """
    positions = (pad.long().cumsum(dim=1) - 1).clamp_min(0)
    cos, sin = language_model.rotary_emb(embeds, positions)
    mask = pad[:, None, :].expand(-1, pad.shape[1], -1)  # every token sees every real token
    keys, values = [], []
    h = embeds

    def layer_fn(layer, h):
        x, _ = _norm(layer.input_layernorm, h, None)
        q, k, v = _project(layer, x, cos, sin)
        return _block(layer, h, q, k, v, mask, None, None), k, v

    for layer in language_model.layers:
        h, k, v = _maybe_checkpoint(layer_fn, layer, h, enabled=gradient_checkpointing)
        keys.append(k)
        values.append(v)
    return language_model.norm(h), keys, values


def suffix_forward(
    expert: nn.Module,
    rotary: nn.Module,
    keys: list[torch.Tensor],
    values: list[torch.Tensor],
    embeds: torch.Tensor,
    positions: torch.Tensor,
    mask: torch.Tensor,
    cond: torch.Tensor | None = None,
    *,
    gradient_checkpointing: bool = False,
) -> torch.Tensor:
    """Run the action expert over the suffix, attending to the cached prefix at every layer.

    embeds [B, S, We]; positions [B, S] (rotary positions after the prefix's real tokens);
    mask [B, S, P + S] over (prefix, suffix) keys; cond [B or 1, We] the adaRMS condition (pi0.5).
    Returns the expert's final-norm hidden [B, S, We].
    """
    cos, sin = rotary(embeds, positions)
    h = embeds

    def layer_fn(layer, h, k_prefix, v_prefix):
        x, gate = _norm(layer.input_layernorm, h, cond)
        q, k, v = _project(layer, x, cos, sin)
        k = torch.cat([k_prefix.to(k.dtype), k], dim=2)
        v = torch.cat([v_prefix.to(v.dtype), v], dim=2)
        return _block(layer, h, q, k, v, mask, gate, cond)

    for layer, k_prefix, v_prefix in zip(expert.layers, keys, values, strict=True):
        h = _maybe_checkpoint(layer_fn, layer, h, k_prefix, v_prefix, enabled=gradient_checkpointing)
    return _norm(expert.norm, h, cond)[0]
