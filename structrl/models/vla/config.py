"""Configuration of the pi0 / pi0.5 flow VLA (model families "pi0" and "pi05") and its presets.

Sizes of the real models (openpi `models/gemma.py` `get_config`, `models/pi0_config.py`; LeRobot
v0.6.1 `policies/pi0/configuration_pi0.py`):
- vision: SigLIP So400m/14 (width 1152, 27 layers, MLP 4304, 16 heads, 224 px -> 256 tokens);
- VLM: Gemma 2B (width 2048, 18 layers, MLP 16384, 8 heads, 1 KV head, head dim 256, vocab 257152);
- action expert: Gemma 300M (width 1024, 18 layers, MLP 4096, same heads and head dim);
- chunk 50, actions and state padded to 32 dims, prompt budget 48 tokens (pi0) / 200 (pi0.5).

The VLM and the expert attend jointly layer by layer, so they must agree on the depth, the
number of query and KV heads and the head dim (checked here).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from structrl.envs.groups import ActionGroups
from structrl.models.vla.prompt import make_tokenizer


@dataclass(frozen=True)
class GemmaSpec:
    """One Gemma decoder stack (the VLM's language model or the action expert)."""

    width: int
    depth: int
    mlp_dim: int
    heads: int
    kv_heads: int
    head_dim: int

    def __post_init__(self) -> None:
        for f in fields(self):
            if getattr(self, f.name) < 1:
                raise ValueError(f"GemmaSpec.{f.name} must be >= 1, got {getattr(self, f.name)}")
        if self.heads % self.kv_heads:
            raise ValueError(f"GemmaSpec.heads ({self.heads}) must be a multiple of kv_heads ({self.kv_heads})")


@dataclass(frozen=True)
class VisionSpec:
    """The SigLIP vision tower: a ViT over square images of `image_size` pixels."""

    width: int
    depth: int
    mlp_dim: int
    heads: int
    patch_size: int
    image_size: int

    def __post_init__(self) -> None:
        for f in fields(self):
            if getattr(self, f.name) < 1:
                raise ValueError(f"VisionSpec.{f.name} must be >= 1, got {getattr(self, f.name)}")
        if self.image_size % self.patch_size:
            raise ValueError(f"VisionSpec.image_size ({self.image_size}) must be a multiple of patch_size")
        if self.width % self.heads:
            raise ValueError(f"VisionSpec.width ({self.width}) must be divisible by heads ({self.heads})")

    @property
    def tokens(self) -> int:
        """Image tokens per camera."""
        return (self.image_size // self.patch_size) ** 2


SIGLIP_SO400M = VisionSpec(width=1152, depth=27, mlp_dim=4304, heads=16, patch_size=14, image_size=224)
GEMMA_2B = GemmaSpec(width=2048, depth=18, mlp_dim=16384, heads=8, kv_heads=1, head_dim=256)
GEMMA_300M = GemmaSpec(width=1024, depth=18, mlp_dim=4096, heads=8, kv_heads=1, head_dim=256)
PALIGEMMA_VOCAB = 257152

TINY_VISION = VisionSpec(width=32, depth=2, mlp_dim=64, heads=2, patch_size=16, image_size=64)
TINY_VLM = GemmaSpec(width=64, depth=2, mlp_dim=128, heads=2, kv_heads=1, head_dim=16)
TINY_EXPERT = GemmaSpec(width=32, depth=2, mlp_dim=64, heads=2, kv_heads=1, head_dim=16)

_SPECS = {"vision": VisionSpec, "vlm": GemmaSpec, "expert": GemmaSpec}


@dataclass(frozen=True)
class Pi0Config:
    """Architecture and training options of `Pi0Flow` (family "pi0") / `Pi05Flow` ("pi05").

    Task side: `action_dim` / `state_dim` are the task's; the model pads them to
    `padded_action_dim` / `max_state_dim` (the checkpoint's widths, 32 for openpi's) and unpads
    the velocity back to `action_dim`. `cameras` names the images `encode` reads, in prefix order.
    `tokenizer` is the prompt tokenizer's JSON spec (`structrl.models.vla.prompt.make_tokenizer`).

    Options: `freeze_vlm` (default) keeps the vision tower, projector and language model fixed and
    trains the action expert and the projections around it; `lora_rank` > 0 adds LoRA adapters
    (peft) to the language model's `lora_targets` (trainable even when the VLM is frozen);
    `autocast_bf16` runs encode and velocity under bf16 autocast; `gradient_checkpointing`
    recomputes each layer in the backward pass (training mode only).
    """

    action_dim: int
    state_dim: int
    pi05: bool = False
    chunk_size: int = 50
    cameras: tuple[str, ...] = ("base",)
    vision: VisionSpec = SIGLIP_SO400M
    vlm: GemmaSpec = GEMMA_2B
    expert: GemmaSpec = GEMMA_300M
    vocab_size: int = PALIGEMMA_VOCAB
    max_token_len: int = 48
    padded_action_dim: int = 32
    max_state_dim: int = 32
    state_bins: int = 256
    tokenizer: dict = field(default_factory=dict)
    groups: dict | None = None  # ActionGroups.to_dict(); None: all dims in "pos"
    rms_eps: float = 1e-6
    rope_theta: float = 10_000.0
    freeze_vlm: bool = True
    lora_rank: int = 0
    lora_alpha: float = 16.0
    lora_targets: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
    autocast_bf16: bool = False
    gradient_checkpointing: bool = False

    def __post_init__(self) -> None:
        # the JSON form (a checkpoint's config.json) has dicts and lists where these are objects and tuples
        for name, spec in _SPECS.items():
            value = getattr(self, name)
            if isinstance(value, dict):
                try:
                    object.__setattr__(self, name, spec(**value))
                except TypeError as e:
                    raise ValueError(f"Pi0Config.{name}: {e}") from None
        for name in ("cameras", "lora_targets"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        for name in ("action_dim", "state_dim", "chunk_size", "vocab_size", "max_token_len", "state_bins"):
            if getattr(self, name) < 1:
                raise ValueError(f"Pi0Config.{name} must be >= 1, got {getattr(self, name)}")
        if self.action_dim > self.padded_action_dim:
            raise ValueError(f"Pi0Config.action_dim ({self.action_dim}) exceeds padded_action_dim "
                             f"({self.padded_action_dim})")  # fmt: skip
        if self.state_dim > self.max_state_dim:
            raise ValueError(f"Pi0Config.state_dim ({self.state_dim}) exceeds max_state_dim ({self.max_state_dim})")
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"Pi0Config.cameras must be distinct names, at least one; got {self.cameras}")
        v, e = self.vlm, self.expert
        for name in ("depth", "heads", "kv_heads", "head_dim"):
            if getattr(v, name) != getattr(e, name):
                raise ValueError(f"Pi0Config.expert.{name} ({getattr(e, name)}) must equal vlm.{name} "
                                 f"({getattr(v, name)}): the two stacks attend jointly layer by layer")  # fmt: skip
        if v.head_dim % 2:
            raise ValueError("Pi0Config.vlm.head_dim must be even (rotary embedding)")
        if e.width % 2:
            raise ValueError("Pi0Config.expert.width must be even (sinusoidal time embedding)")
        if self.lora_rank < 0:
            raise ValueError(f"Pi0Config.lora_rank must be >= 0, got {self.lora_rank}")
        if self.action_groups.action_dim != self.action_dim:
            raise ValueError(f"Pi0Config.groups cover {self.action_groups.action_dim} dims, "
                             f"action_dim is {self.action_dim}")  # fmt: skip

    @property
    def action_groups(self) -> ActionGroups:
        if self.groups is None:
            return ActionGroups(pos=tuple(range(self.action_dim)), rot=(), grip=())
        return ActionGroups.from_dict(self.groups)

    @property
    def family(self) -> str:
        return "pi05" if self.pi05 else "pi0"

    @property
    def prefix_len(self) -> int:
        """Tokens in the prefix: every camera's image tokens, then the prompt's."""
        return len(self.cameras) * self.vision.tokens + self.max_token_len

    def to_dict(self) -> dict:
        out = asdict(self)
        for name in ("cameras", "lora_targets"):
            out[name] = list(out[name])
        return out


# The named configurations of `vla_preset`: "pi0" / "pi05" at the real sizes (random weights until
# a checkpoint is imported); "pi0-tiny" / "pi05-tiny", a few layers of small width over 64x64 images.
VLA_PRESETS: dict[str, dict[str, Any]] = {
    "pi0": {},
    "pi05": {"pi05": True, "max_token_len": 200},
    "pi0-tiny": {"chunk_size": 5, "vision": TINY_VISION, "vlm": TINY_VLM, "expert": TINY_EXPERT, "max_token_len": 16},
    "pi05-tiny": {"pi05": True, "chunk_size": 5, "vision": TINY_VISION, "vlm": TINY_VLM, "expert": TINY_EXPERT,
                  "max_token_len": 64},
}  # fmt: skip


def preset_family(name: str) -> str:
    """The model family ("pi0" or "pi05") of a named preset."""
    if name not in VLA_PRESETS:
        raise ValueError(f"unknown VLA preset {name!r}; known: {', '.join(VLA_PRESETS)}")
    return "pi05" if VLA_PRESETS[name].get("pi05", False) else "pi0"


def vla_preset(name: str, **overrides: Any) -> Pi0Config:
    """A named configuration (`VLA_PRESETS`) with `overrides` (fields of `Pi0Config`).

    "pi0" / "pi05": the real sizes (random weights until a checkpoint is imported);
    "pi0-tiny" / "pi05-tiny": a few layers of small width over 64x64 images, built in well under a
    second on a CPU (action_dim, state_dim and a tokenizer still come from the caller), with a
    vocabulary the size of the tokenizer's unless `vocab_size` is given.
    """
    preset_family(name)  # an unknown name is an error naming the known ones
    base = VLA_PRESETS[name]
    missing = [n for n in ("action_dim", "state_dim") if n not in overrides]
    if missing:
        raise ValueError(f"VLA preset {name!r} needs {', '.join(missing)}")
    if name.endswith("-tiny") and "vocab_size" not in overrides and overrides.get("tokenizer"):
        base = {**base, "vocab_size": make_tokenizer(overrides["tokenizer"]).vocab_size}
    return Pi0Config(**{**base, **overrides})
