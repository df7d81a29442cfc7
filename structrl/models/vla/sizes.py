"""The sizes of a pi0 / pi0.5 read from its tensors, for a checkpoint whose variant the peers' tables
do not name (a model trained at other sizes, the tests' tiny checkpoints).

The shapes give every size but the head counts: a Gemma layer's `q_proj` has heads x head_dim rows
and `k_proj` kv_heads x head_dim, a SigLIP layer's projections are width x width whatever its
heads. So a Gemma stack needs its query heads from the caller (head_dim and kv_heads then follow
and must divide), and a vision tower that is not SigLIP So400m/14 (16 heads) its heads. Every name
here is ours (`paligemma.vision_tower.*`, `paligemma.language_model.*`, `expert.*`); the importer
maps the peer's names first. The sizes found build the model that every tensor is then checked
against, so a tensor of another shape than its stack's first layer is still named as a mismatch.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence

from structrl.models.vla.config import SIGLIP_SO400M, GemmaSpec, VisionSpec

VLM_PREFIX, EXPERT_PREFIX, VISION_PREFIX = "paligemma.language_model.", "expert.", "paligemma.vision_tower."
Shapes = Mapping[str, Sequence[int]]
Namer = Callable[[str], str]  # our tensor name -> the one an error message names (the peer's)


class SizeError(ValueError):
    """A size the tensors do not give or that does not divide; `missing`: the tensors that were needed."""

    def __init__(self, message: str, missing: Sequence[str] = ()) -> None:
        super().__init__(message)
        self.missing = tuple(missing)


def _shape(shapes: Shapes, name: str, ndim: int, name_of: Namer) -> tuple[int, ...]:
    if name not in shapes:
        raise SizeError(f"{name_of(name)} is missing", missing=(name,))
    shape = tuple(int(s) for s in shapes[name])
    if len(shape) != ndim:
        raise SizeError(f"{name_of(name)} has shape {list(shape)}, expected {ndim} dims")
    return shape


def depth(shapes: Shapes, layers: str) -> int:
    """1 + the highest layer index under `layers` ("expert.layers."); 0 when there is none. A layer
    missing below the highest is not counted out here: the model built has it, so its tensors are
    named as missing."""
    pattern = re.compile(re.escape(layers) + r"(\d+)\.")
    found = [int(m.group(1)) for m in map(pattern.match, shapes) if m]
    return max(found) + 1 if found else 0


def gemma_sizes(shapes: Shapes, prefix: str, *, name_of: Namer = str) -> dict[str, int]:
    """What the tensors of the Gemma stack under `prefix` give: width, depth, mlp_dim and the query
    and key widths (heads x head_dim, kv_heads x head_dim) of its first layer."""
    layer = f"{prefix}layers.0."
    mlp, width = _shape(shapes, layer + "mlp.gate_proj.weight", 2, name_of)
    q, q_in = _shape(shapes, layer + "self_attn.q_proj.weight", 2, name_of)
    k, k_in = _shape(shapes, layer + "self_attn.k_proj.weight", 2, name_of)
    if q_in != width or k_in != width:
        raise SizeError(f"{name_of(layer + 'self_attn.q_proj.weight')} / k_proj read {q_in} / {k_in} features, "
                        f"the MLP {width}")  # fmt: skip
    return {"width": width, "depth": depth(shapes, prefix + "layers."), "mlp_dim": mlp, "q_width": q, "kv_width": k}


def gemma_spec(shapes: Shapes, prefix: str, *, heads: int | None, name_of: Namer = str) -> GemmaSpec:
    """The Gemma stack under `prefix` (`VLM_PREFIX` or `EXPERT_PREFIX`) with `heads` query heads."""
    found = gemma_sizes(shapes, prefix, name_of=name_of)
    seen = (f"width {found['width']}, depth {found['depth']}, MLP {found['mlp_dim']}, query width "
            f"{found['q_width']} (heads x head_dim), key width {found['kv_width']} (kv_heads x head_dim)")  # fmt: skip
    if heads is None:
        raise SizeError(f"the tensors give {seen} but not the number of heads")
    head_dim, rest = divmod(found["q_width"], heads)
    if rest or found["kv_width"] % head_dim:
        raise SizeError(f"{heads} heads do not divide the tensors' sizes ({seen})")
    return GemmaSpec(width=found["width"], depth=found["depth"], mlp_dim=found["mlp_dim"], heads=heads,
                     kv_heads=found["kv_width"] // head_dim, head_dim=head_dim)  # fmt: skip


def vision_spec(
    shapes: Shapes, *, heads: int | None, known: VisionSpec = SIGLIP_SO400M, name_of: Namer = str
) -> VisionSpec:
    """The SigLIP tower: width and patch from the patch embedding, the image size from the position
    embedding's rows ((side / patch)^2), depth and MLP from the layers; its heads are `known`'s when
    every other size is (So400m/14 at any image size), else `heads`."""
    width, channels, patch, patch_w = _shape(shapes, VISION_PREFIX + "embeddings.patch_embedding.weight", 4, name_of)
    tokens, pos_width = _shape(shapes, VISION_PREFIX + "embeddings.position_embedding.weight", 2, name_of)
    mlp, mlp_in = _shape(shapes, VISION_PREFIX + "encoder.layers.0.mlp.fc1.weight", 2, name_of)
    side = math.isqrt(tokens)
    if channels != 3 or patch != patch_w or pos_width != width or mlp_in != width or side * side != tokens:
        raise SizeError(f"the vision tower's tensors do not make a SigLIP tower: patch embedding "
                        f"{[width, channels, patch, patch_w]}, position embedding {[tokens, pos_width]}, "
                        f"layer 0's fc1 {[mlp, mlp_in]}")  # fmt: skip
    sizes = {"width": width, "depth": depth(shapes, VISION_PREFIX + "encoder.layers."), "mlp_dim": mlp,
             "patch_size": patch, "image_size": side * patch}  # fmt: skip
    if all(getattr(known, k) == v for k, v in sizes.items() if k != "image_size"):
        return VisionSpec(**sizes, heads=known.heads)
    if heads is None:
        raise SizeError(f"the vision tower is not SigLIP So400m/14: the tensors give width {width}, depth "
                        f"{sizes['depth']}, MLP {mlp}, patch {patch}, image {side * patch} px but not the number "
                        "of heads")  # fmt: skip
    if width % heads:
        raise SizeError(f"{heads} vision heads do not divide the tower's width {width}")
    return VisionSpec(**sizes, heads=heads)
