"""A small flow decoder: a transformer over the C chunk positions, conditioned on the
observation context tokens and on the flow time t (adaptive layer-norm modulation).

Model family "transformer_flow" of the model registry (`structrl.models.registry`)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

from structrl.envs.groups import ActionGroups
from structrl.models.base import FlowModel, Observation
from structrl.models.vision import ImageEncoder


@dataclass(frozen=True)
class FlowModelConfig:
    """Architecture of `TransformerFlow` (model family "transformer_flow"); saved with every checkpoint."""

    state_dim: int
    action_dim: int
    chunk_size: int = 5
    width: int = 128
    depth: int = 3
    heads: int = 4
    mlp_ratio: float = 2.0
    use_rgb: bool = False
    image_size: int = 64
    groups: dict | None = None  # ActionGroups.to_dict(); None: all dims in "pos"

    def __post_init__(self) -> None:
        for name in ("state_dim", "action_dim", "chunk_size", "width", "depth", "heads"):
            if getattr(self, name) < 1:
                raise ValueError(f"FlowModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.width % self.heads:
            raise ValueError(f"width ({self.width}) must be divisible by heads ({self.heads})")

    @property
    def action_groups(self) -> ActionGroups:
        if self.groups is None:
            return ActionGroups(pos=tuple(range(self.action_dim)), rot=(), grip=())
        return ActionGroups.from_dict(self.groups)

    def to_dict(self) -> dict:
        return asdict(self)


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Sinusoidal features of t in [0, 1] (scaled by 1000 as in diffusion models): [B, dim]."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = (t.to(torch.float32) * 1000.0)[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class _Block(nn.Module):
    """Pre-norm transformer block whose norms are modulated by the time embedding (adaLN).

    Attention is written with one fused qkv projection and `scaled_dot_product_attention`: at
    the batch sizes of acting (1-32) per-op overhead dominates, and this path has fewer ops than
    `nn.MultiheadAttention`.
    """

    def __init__(self, width: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, width))

    def forward(self, x: torch.Tensor, mod: torch.Tensor) -> torch.Tensor:
        """x [B, N, W]; mod [B or 1, 1, 6W]: this block's (1 + scale, shift, 1 + gate) x 2 from the
        time embedding (`TransformerFlow.velocity` adds the ones). Fused multiply-adds: at acting
        batch sizes each op's dispatch costs more than its arithmetic."""
        b, n, w = x.shape
        s1, b1, g1, s2, b2, g2 = mod.chunk(6, dim=-1)
        y = torch.addcmul(b1, F.layer_norm(x, (w,)), s1)
        q, k, v = self.qkv(y).view(b, n, 3, self.heads, w // self.heads).permute(2, 0, 3, 1, 4)
        att = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, w)
        x = torch.addcmul(x, g1, self.proj(att))
        y = torch.addcmul(b2, F.layer_norm(x, (w,)), s2)
        return torch.addcmul(x, g2, self.mlp(y))


class TransformerFlow(FlowModel):
    """Flow decoder over chunk positions. Sequence = [context tokens; C action tokens]."""

    def __init__(self, config: FlowModelConfig) -> None:
        super().__init__()
        self.config = config
        w = config.width
        self.chunk_size = config.chunk_size
        self.action_dim = config.action_dim
        self.hidden_dim = w
        self.context_dim = w
        self.image_size = config.image_size if config.use_rgb else None
        self.state_dim = config.state_dim
        self.action_groups = config.action_groups
        if self.action_groups.action_dim != config.action_dim:
            raise ValueError(f"action groups cover {self.action_groups.action_dim} dims, model has {config.action_dim}")
        self.state_proj = nn.Sequential(nn.Linear(config.state_dim, w), nn.GELU(), nn.Linear(w, w))
        self.image_encoder = ImageEncoder(w, config.image_size) if config.use_rgb else None
        self.action_in = nn.Linear(config.action_dim, w)
        self.pos_emb = nn.Parameter(torch.zeros(1, config.chunk_size, w))
        nn.init.normal_(self.pos_emb, std=0.02)
        self.time_mlp = nn.Sequential(nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w))
        self.blocks = nn.ModuleList(_Block(w, config.heads, config.mlp_ratio) for _ in range(config.depth))
        # adaLN modulation of every block from one projection of the time embedding (zero-init:
        # each block starts as a plain pre-norm block)
        self.modulation = nn.Linear(w, 6 * w * config.depth)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)
        # 1 at every block's scale and gate entries, 0 at its shifts: the blocks take 1 + scale
        ones = torch.tensor([1.0, 0.0, 1.0, 1.0, 0.0, 1.0]).repeat_interleave(w).repeat(config.depth)
        self.register_buffer("_mod_ones", ones, persistent=False)
        self.norm_out = nn.LayerNorm(w)
        self.action_out = nn.Linear(w, config.action_dim)

    def encode(self, obs: Observation) -> torch.Tensor:
        if obs.state is None:
            raise ValueError("TransformerFlow needs obs.state")
        tokens = [self.state_proj(obs.state.float())[:, None]]
        if self.image_encoder is not None:
            if obs.rgb is None:
                raise ValueError("this model was built with use_rgb=True and needs obs.rgb")
            tokens.append(self.image_encoder(obs.rgb)[:, None])
        return torch.cat(tokens, dim=1)

    def velocity(self, x_t: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = x_t.shape[1]
        # A 0-d t (one time for the whole batch, as in every sampler) is embedded once and its
        # modulation broadcast over the rows: the same values, without B copies of the
        # [W] -> [6 W depth] projection, which is ~10% of a batch's FLOPs.
        temb = self.time_mlp(timestep_embedding(t.reshape(1) if t.ndim == 0 else t, self.hidden_dim))
        mods = (self.modulation(temb) + self._mod_ones)[:, None].chunk(len(self.blocks), dim=-1)
        x = torch.cat([ctx, self.action_in(x_t) + self.pos_emb[:, :c]], dim=1)
        for block, mod in zip(self.blocks, mods, strict=True):
            x = block(x, mod)
        h = self.norm_out(x[:, -c:])
        return self.action_out(h), h

