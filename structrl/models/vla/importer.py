"""Import a pi0 / pi0.5 checkpoint written by openpi's PyTorch port or by LeRobot.

`import_checkpoint("openpi" | "lerobot", path, out, ...)` reads the peer's weights, config and
normalisation statistics and writes this project's checkpoint (`structrl.checkpoint`, family
"pi0" or "pi05") with the tokenizer copied beside it. Nothing is downloaded: the tokenizer is a
local `tokenizer.json` (the checkpoint's, or the one given), and the sizes come from a table of
the peers' variant names (`GEMMA_VARIANTS`) or, for a variant the table lacks, from the tensors'
shapes and the given head counts (`structrl.models.vla.sizes`); either way they build a model
that every tensor is checked against.

Where the layout comes from (the public sources, read for their facts; none of their code here):
- openpi, commit 15a9616 (2026-06-15): `src/openpi/models_pytorch/pi0_pytorch.py` (`PI0Pytorch`:
  `paligemma_with_expert`, `action_in_proj`, `action_out_proj`, pi0's `state_proj` and
  `action_time_mlp_{in,out}`, pi0.5's `time_mlp_{in,out}`), `gemma_pytorch.py`
  (`PaliGemmaWithExpertModel`: `paligemma` is transformers 4.53's
  `PaliGemmaForConditionalGeneration`, `gemma_expert` a `GemmaForCausalLM` whose `embed_tokens`
  is deleted), `transformers_replace/models/gemma/modeling_gemma.py` (an adaRMS norm has
  `dense.{weight,bias}` in place of `weight`), `examples/convert_jax_model_to_pytorch.py` (the
  tensor names it writes with `safetensors.torch.save_model`, its `config.json`: action_dim,
  action_horizon, paligemma_variant, action_expert_variant, precision; the copied `assets/`),
  `scripts/train_pytorch.py` (training checkpoints: model.safetensors and
  `assets/<asset_id>/norm_stats.json`; its optimizer.pt / metadata.pt are pickles, never read),
  `shared/normalize.py` (norm_stats.json: {"norm_stats": {"state" | "actions": {mean, std, q01,
  q99}}}), `transforms.py` (z-score `(x - mean) / (std + 1e-6)`; quantiles
  `(x - q01) / (q99 - q01 + 1e-6) * 2 - 1`, which `training/config.py` uses for every model but
  pi0) and `models/model.py` (the cameras `base_0_rgb`, `left_wrist_0_rgb`, `right_wrist_0_rgb`).
- LeRobot v0.6.1 (7e241bd): `policies/pi0/modeling_pi0.py` and `policies/pi05/modeling_pi05.py`
  (`PI0Policy.model` is the same module tree, so every name carries a `model.` prefix;
  `_fix_pytorch_state_dict_keys` restores the VLM's `embed_tokens` from `paligemma.lm_head`),
  `policies/pi_gemma.py` (norm names), `configuration_pi0.py` / `configuration_pi05.py` and
  `configs/policies.py` (config.json is the draccus encoding with a "type" key),
  `processor/pipeline.py` and `processor/normalize_processor.py` (`policy_preprocessor.json`
  lists its steps; the `normalizer_processor` step's `state_file` holds `<feature>.<stat>`
  tensors; modes MEAN_STD `(x - mean) / (std + eps)`, MIN_MAX and QUANTILES / QUANTILE10 onto
  [-1, 1], IDENTITY).
- Cross-check: transformers 5.27's own `conversion_mapping.py` entry "pi0" maps the same hub names
  and notes that the hub's files hold only `lm_head` where the embedding is tied.

Tensor names, peer -> ours (`_RULES`; LeRobot's with the `model.` prefix first):
  paligemma_with_expert.paligemma.model.vision_tower[.vision_model].*  -> paligemma.vision_tower.*
      (transformers 4.x writes the `vision_model` level, transformers 5 does not: both are read)
  paligemma_with_expert.paligemma.model.multi_modal_projector.*        -> paligemma.multi_modal_projector.*
  paligemma_with_expert.paligemma.model.language_model.*               -> paligemma.language_model.*
  paligemma_with_expert.gemma_expert.model.{layers,norm}.*             -> expert.{layers,norm}.*
  action_in_proj, action_out_proj, state_proj, action_time_mlp_*, time_mlp_*  -> the same names
Tensors the peer has and our model does not, handled on purpose:
- `paligemma_with_expert.paligemma.lm_head.weight`: PaliGemma ties it to the token embedding and
  `save_model` keeps only one of the two names (the hub's files keep `lm_head`). It becomes
  `paligemma.language_model.embed_tokens.weight` when that is absent and is dropped otherwise
  (pi0 generates no text: the LM head is never applied).
- `paligemma_with_expert.gemma_expert.lm_head.weight`: the expert's tied head, left behind when
  both peers delete its `embed_tokens`; the expert's output goes through `action_out_proj`, so it
  is dropped.
Any other tensor is unexpected, any of ours not found is missing: both lists, and every shape
that differs from our model's, go into one error line, and nothing is written.

Normalisation: every peer mode is an affine map, written as this project's (mean, std) pair so
that `(x - mean) / std` is the peer's normalised value: z-score (mean, std + eps); quantiles and
min-max onto [-1, 1] (lo + d / 2, d / 2) with d the peer's denominator; identity (0, 1).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file

from structrl.checkpoint import PolicyConfig, save_checkpoint
from structrl.data.io import sha256_file
from structrl.data.normalize import NormStats
from structrl.models.registry import build_model
from structrl.models.vla.config import GEMMA_2B, GEMMA_300M, SIGLIP_SO400M, GemmaSpec, Pi0Config, VisionSpec
from structrl.models.vla.prompt import JsonTokenizer
from structrl.models.vla.sizes import EXPERT_PREFIX, VLM_PREFIX, SizeError, gemma_spec, vision_spec

PEERS = ("openpi", "lerobot")
DTYPES = {"keep": None, "float32": torch.float32, "bfloat16": torch.bfloat16}
# openpi's `gemma.get_config` names (the "_lora" variants have the same tensors in the PyTorch port;
# LeRobot accepts gemma_2b and gemma_300m only)
GEMMA_VARIANTS: Mapping[str, GemmaSpec] = {
    "dummy": GemmaSpec(width=64, depth=4, mlp_dim=128, heads=8, kv_heads=1, head_dim=16),
    "gemma_2b": GEMMA_2B,
    "gemma_2b_lora": GEMMA_2B,
    "gemma_300m": GEMMA_300M,
    "gemma_300m_lora": GEMMA_300M,
}
OPENPI_CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
OPENPI_EPS = 1e-6  # openpi transforms.Normalize
LEROBOT_STATE, LEROBOT_ACTION, LEROBOT_IMAGES = "observation.state", "action", "observation.images."

_PG = "paligemma_with_expert.paligemma."
_EXPERT = "paligemma_with_expert.gemma_expert."
# (peer prefix, our prefix), the first match wins; the first rule of each target is the canonical
# peer name used when a tensor is missing
_RULES: tuple[tuple[str, str], ...] = (
    (_PG + "model.vision_tower.vision_model.", "paligemma.vision_tower."),
    (_PG + "model.vision_tower.", "paligemma.vision_tower."),
    (_PG + "model.multi_modal_projector.", "paligemma.multi_modal_projector."),
    (_PG + "model.language_model.", "paligemma.language_model."),
    (_EXPERT + "model.layers.", "expert.layers."),
    (_EXPERT + "model.norm.", "expert.norm."),
    *((f"{name}.", f"{name}.") for name in ("action_in_proj", "action_out_proj", "state_proj",
                                           "action_time_mlp_in", "action_time_mlp_out", "time_mlp_in",
                                           "time_mlp_out")),
)  # fmt: skip
_TIED_HEAD = _PG + "lm_head.weight"
_EMBED = "paligemma.language_model.embed_tokens.weight"
_UNUSED = (_EXPERT + "lm_head.weight",)


@dataclass(frozen=True)
class ImportOptions:
    """What the peer's files do not say, or what the user overrides.

    `family`: the family the user expects ("pi0" / "pi05"; None: the checkpoint's);
    `tokenizer`: a tokenizer.json file or a directory holding one (None: the checkpoint's own);
    `cameras`: camera names in prefix order (None: openpi's three, or LeRobot's image features);
    `asset_id`: which `assets/<id>/norm_stats.json` of an openpi checkpoint (None: the only one);
    `overrides`: `Pi0Config` fields set last (e.g. chunk_size, max_token_len, action_dim);
    `variants`: the sizes behind the peer's variant names (a name not in it: the sizes from the
    tensors, with `heads` query heads in both Gemma stacks, which the shapes do not give);
    `vision`: the vision tower's sizes (None: from the tensors, SigLIP So400m/14's heads when the
    other sizes are its, else `vision_heads`).
    """

    family: str | None = None
    tokenizer: Path | None = None
    cameras: tuple[str, ...] | None = None
    asset_id: str | None = None
    overrides: Mapping[str, Any] = field(default_factory=dict)
    variants: Mapping[str, GemmaSpec] = field(default_factory=lambda: dict(GEMMA_VARIANTS))
    vision: VisionSpec | None = None
    heads: int | None = None
    vision_heads: int | None = None

    def __post_init__(self) -> None:
        if self.family not in (None, "pi0", "pi05"):
            raise ValueError(f"family must be pi0 or pi05, got {self.family!r}")
        for name in ("heads", "vision_heads"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")


@dataclass
class PeerCheckpoint:
    """A peer's checkpoint read into our terms (the tensors still under the peer's names)."""

    family: str
    config: Pi0Config
    tensors: dict[str, torch.Tensor]
    prefix: str  # what every peer tensor name starts with ("model." for LeRobot)
    stats: NormStats
    denoise_steps: int
    tokenizer_file: Path


# ---------------------------------------------------------------------------- tensor names
def peer_name(ours: str, prefix: str = "") -> str:
    """The peer's (canonical) name of one of our tensors."""
    if ours == _EMBED:
        return prefix + _PG + "model.language_model.embed_tokens.weight"
    for peer, own in _RULES:
        if ours.startswith(own):
            return prefix + peer + ours[len(own) :]
    raise KeyError(ours)


def _our_name(peer: str) -> str | None:
    for prefix, own in _RULES:
        if peer.startswith(prefix):
            return own + peer[len(prefix) :]
    return None


def map_tensors(
    tensors: Mapping[str, torch.Tensor], expected: Mapping[str, torch.Size], *, prefix: str, source: str
) -> dict[str, torch.Tensor]:
    """The peer's tensors under our names; ValueError naming every missing, unexpected, duplicated
    or mis-shaped tensor in one line. `expected`: our model's names and shapes."""
    mapped: dict[str, torch.Tensor] = {}
    unexpected, duplicated, tied_head = [], [], None
    for name in sorted(tensors):
        if not name.startswith(prefix):
            unexpected.append(name)
            continue
        bare = name[len(prefix) :]
        if bare in _UNUSED:
            continue
        if bare == _TIED_HEAD:
            tied_head = tensors[name]
            continue
        ours = _our_name(bare)
        if ours is None or ours not in expected:
            unexpected.append(name)
        elif ours in mapped:
            duplicated.append(name)
        else:
            mapped[ours] = tensors[name]
    if _EMBED not in mapped and tied_head is not None:
        mapped[_EMBED] = tied_head
    missing = [peer_name(k, prefix) for k in sorted(set(expected) - set(mapped))]
    shapes = [f"{peer_name(k, prefix)} {list(v.shape)} vs ours {list(expected[k])}"
              for k, v in sorted(mapped.items()) if v.shape != expected[k]]  # fmt: skip
    parts = [f"{label} {names}" for label, names in (("missing", missing), ("unexpected", unexpected),
                                                     ("duplicated", duplicated)) if names]  # fmt: skip
    if shapes:
        parts.append("shape mismatch " + "; ".join(shapes))
    if parts:
        raise ValueError(f"{source} does not match our model: " + ", ".join(parts))
    return mapped


def family_of_tensors(names: set[str], prefix: str, source: str) -> str:
    """The family the tensors are: pi0 has a state token (`state_proj`), pi0.5 adaRMS time (`time_mlp_in`)."""
    pi0, pi05 = f"{prefix}state_proj.weight" in names, f"{prefix}time_mlp_in.weight" in names
    if pi0 == pi05:
        raise ValueError(f"{source} is not a pi0 or pi0.5 checkpoint: it has {'both' if pi0 else 'neither'} "
                         f"{prefix}state_proj (pi0) {'and' if pi0 else 'nor'} {prefix}time_mlp_in (pi0.5)")  # fmt: skip
    return "pi0" if pi0 else "pi05"


# ---------------------------------------------------------------------------- files
def _json(file: Path) -> dict:
    if not file.is_file():
        raise ValueError(f"{file} not found")
    try:
        data = json.loads(file.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{file} is not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{file} must hold a JSON object")
    return data


def _safetensors(file: Path) -> dict[str, torch.Tensor]:
    if not file.is_file():
        raise ValueError(f"{file} not found")
    try:
        return load_file(str(file))
    except Exception as e:  # safetensors raises its own error types for corrupt files
        raise ValueError(f"{file} cannot be read: {e}") from None


def find_tokenizer(given: Path | None, checkpoint: Path) -> Path:
    """The tokenizer.json to use: `given` (a file or a directory holding one) or the checkpoint's."""
    places = [given] if given is not None else [checkpoint, checkpoint / "tokenizer"]
    for place in places:
        file = place if place.is_file() else place / "tokenizer.json"
        if file.is_file():
            return file
    where = f"--tokenizer {given}" if given is not None else f"{checkpoint} (nor its tokenizer/)"
    sentencepiece = [p for place in places if place.is_dir() for p in place.glob("*.model")]
    hint = (f"; {sentencepiece[0].name} is a SentencePiece model, which is not read here: give the "
            "tokenizer.json of the same tokenizer") if sentencepiece else (
            ": pass --tokenizer DIR, a local copy of the PaliGemma tokenizer (nothing is downloaded)")  # fmt: skip
    raise ValueError(f"no tokenizer.json in {where}{hint}")


def our_shapes(tensors: Mapping[str, torch.Tensor], prefix: str) -> dict[str, torch.Size]:
    """The shapes of the peer's tensors that have one of our names, under it."""
    out = {}
    for name, t in tensors.items():
        ours = _our_name(name[len(prefix) :]) if name.startswith(prefix) else None
        if ours is not None:
            out[ours] = t.shape
    return out


def _sizes(options: ImportOptions, cfg: Mapping[str, Any], path: Path, shapes, prefix: str, *, resolution):
    """`Pi0Config`'s vision, vlm and expert: `_vision`'s and `_gemma`'s, every size that cannot be
    found named in one error."""
    out, errors = {}, []
    try:
        out["vision"] = _vision(options, shapes, prefix, resolution, path)
    except ValueError as e:
        errors.append(str(e))
    try:
        out.update(_gemma(options, cfg, path, shapes, prefix))
    except ValueError as e:
        errors.append(str(e))
    if errors:
        raise ValueError("; ".join(errors))
    return out


def _gemma(options: ImportOptions, cfg: Mapping[str, Any], path: Path, shapes, prefix: str) -> dict[str, GemmaSpec]:
    """The VLM's and the expert's sizes: a known variant name's (openpi's defaults when the config
    has none), or the tensors' with `options.heads` for a name the table lacks."""
    out, read = {}, []
    for ours, key, default, stack in (
        ("vlm", "paligemma_variant", "gemma_2b", VLM_PREFIX),
        ("expert", "action_expert_variant", "gemma_300m", EXPERT_PREFIX),
    ):
        name = cfg.get(key, default)
        if name in options.variants:
            out[ours] = options.variants[name]
            continue
        try:
            out[ours] = gemma_spec(shapes, stack, heads=options.heads, name_of=lambda n: peer_name(n, prefix))
        except SizeError as e:
            hint = ": give --heads (query heads per layer, the same in both stacks)" if options.heads is None else ""
            raise ValueError(f"{path}/config.json {key} {name!r} is not a known variant (known: "
                             f"{', '.join(sorted(options.variants))}), so its sizes come from the tensors: "
                             f"{e}{hint}") from None  # fmt: skip
        read.append(ours)
    # the stacks attend jointly, so they have one depth: a stack whose last layers are gone is read
    # at the other's depth, and its absent layers are then named as missing tensors
    deepest = max(spec.depth for spec in out.values())
    return {k: replace(v, depth=deepest) if k in read else v for k, v in out.items()}


def _vision(options: ImportOptions, shapes, prefix: str, resolution: int | None, path: Path) -> VisionSpec:
    """The vision tower: `options.vision` (at LeRobot's `image_resolution`), or the tensors'."""
    if options.vision is not None:
        return options.vision if resolution is None else replace(options.vision, image_size=resolution)
    try:
        spec = vision_spec(shapes, heads=options.vision_heads, name_of=lambda n: peer_name(n, prefix))
    except SizeError as e:
        if e.missing:  # So400m's: the strict check then names every tensor missing
            return SIGLIP_SO400M if resolution is None else replace(SIGLIP_SO400M, image_size=resolution)
        hint = ": give --vision-heads" if options.vision_heads is None else ""
        raise ValueError(f"{path}: {e}{hint}") from None
    if resolution is not None and spec.image_size != resolution:
        raise ValueError(f"{path}/config.json image_resolution is {resolution} px, the vision tower's position "
                         f"embedding is for {spec.image_size} px")  # fmt: skip
    return spec


def _vec(stats: Mapping[str, Any], key: str, dim: int, where: str) -> np.ndarray:
    if key not in stats:
        raise ValueError(f"{where} lacks {key!r}")
    v = np.asarray(stats[key], np.float64).reshape(-1)
    if v.shape[0] < dim:
        raise ValueError(f"{where}.{key} has {v.shape[0]} values, fewer than the {dim} dims it normalises")
    return v[:dim]  # openpi and LeRobot both read the leading dims when the stats are longer


def _to_mean_std(mode: str, stats: Mapping[str, Any], dim: int, where: str, *, eps: float, openpi: bool):
    """(mean, std) with (x - mean) / std equal to the peer's normalised x (see the module doc)."""
    if mode == "IDENTITY":
        return np.zeros(dim), np.ones(dim)
    if mode == "MEAN_STD":
        return _vec(stats, "mean", dim, where), _vec(stats, "std", dim, where) + eps
    bounds = {"QUANTILES": ("q01", "q99"), "QUANTILE10": ("q10", "q90"), "MIN_MAX": ("min", "max")}
    if mode not in bounds:
        raise ValueError(f"{where}: normalisation mode {mode!r} is not supported; known: "
                         f"IDENTITY, MEAN_STD, {', '.join(bounds)}")  # fmt: skip
    lo, hi = (_vec(stats, k, dim, where) for k in bounds[mode])
    # openpi adds eps to the width; LeRobot puts eps in place of a zero width
    width = hi - lo + eps if openpi else np.where(hi - lo == 0, eps, hi - lo)
    return lo + width / 2, width / 2


# ---------------------------------------------------------------------------- openpi
def read_openpi(path: Path, options: ImportOptions) -> PeerCheckpoint:
    source = f"openpi checkpoint {path}"
    tensors = _safetensors(path / "model.safetensors")
    family = family_of_tensors(set(tensors), "", source)
    # config.json is the converter's; a training checkpoint has none (openpi's defaults then)
    cfg = _json(path / "config.json") if (path / "config.json").exists() else {}
    in_proj = tensors.get("action_in_proj.weight")
    padded = int(cfg.get("action_dim", in_proj.shape[1] if in_proj is not None else 32))
    stats_file = _openpi_stats_file(path, options.asset_id)
    norm = _json(stats_file).get("norm_stats")
    if not isinstance(norm, dict) or not all(isinstance(norm.get(k), dict) for k in ("state", "actions")):
        raise ValueError(f"{stats_file} must hold norm_stats.state and norm_stats.actions")
    dims = {"state_dim": len(norm["state"].get("mean", ())), "action_dim": len(norm["actions"].get("mean", ()))}
    dims.update({k: int(v) for k, v in options.overrides.items() if k in dims})
    mode = "QUANTILES" if family == "pi05" else "MEAN_STD"
    obs = _to_mean_std(mode, norm["state"], dims["state_dim"], f"{stats_file}: norm_stats.state", eps=OPENPI_EPS,
                       openpi=True)  # fmt: skip
    act = _to_mean_std(mode, norm["actions"], dims["action_dim"], f"{stats_file}: norm_stats.actions",
                       eps=OPENPI_EPS, openpi=True)  # fmt: skip
    shapes = our_shapes(tensors, "")
    fields = {
        "pi05": family == "pi05",
        "chunk_size": int(cfg.get("action_horizon", 50)),
        "cameras": options.cameras or OPENPI_CAMERAS,
        **_sizes(options, cfg, path, shapes, "", resolution=None),
        "max_token_len": 200 if family == "pi05" else 48,  # openpi Pi0Config.__post_init__
        "padded_action_dim": padded,
        "max_state_dim": padded,  # openpi pads the state to the action width (PadStatesAndActions)
    }  # fmt: skip
    return _peer(family, fields, dims, tensors, "", NormStats(*obs, *act), 10, path, options)


def _openpi_stats_file(path: Path, asset_id: str | None) -> Path:
    if asset_id is not None:
        file = path / "assets" / asset_id / "norm_stats.json"
        if not file.is_file():
            raise ValueError(f"{file} not found (asset_id {asset_id!r})")
        return file
    found = sorted((path / "assets").glob("*/norm_stats.json"))
    if not found:
        raise ValueError(f"openpi checkpoint {path} has no assets/<asset_id>/norm_stats.json")
    if len(found) > 1:
        raise ValueError(f"openpi checkpoint {path} has norm stats for several assets "
                         f"({', '.join(f.parent.name for f in found)}): choose one with asset_id")  # fmt: skip
    return found[0]


# ---------------------------------------------------------------------------- LeRobot
def read_lerobot(path: Path, options: ImportOptions) -> PeerCheckpoint:
    source = f"LeRobot checkpoint {path}"
    cfg = _json(path / "config.json")
    kind = cfg.get("type")
    if kind not in ("pi0", "pi05"):
        raise ValueError(f"{path}/config.json: policy type {kind!r} is not pi0 or pi05")
    tensors = _safetensors(path / "model.safetensors")
    family = family_of_tensors(set(tensors), "model.", source)
    if family != kind:
        raise ValueError(f"{source}: config.json says {kind!r} but the weights are {family!r}")
    inputs, outputs = cfg.get("input_features") or {}, cfg.get("output_features") or {}
    try:
        dims = {"state_dim": int(inputs[LEROBOT_STATE]["shape"][-1]),
                "action_dim": int(outputs[LEROBOT_ACTION]["shape"][-1])}  # fmt: skip
    except (KeyError, IndexError, TypeError):
        raise ValueError(f"{path}/config.json needs input_features[{LEROBOT_STATE!r}] and "
                         f"output_features[{LEROBOT_ACTION!r}] with a shape") from None  # fmt: skip
    dims.update({k: int(v) for k, v in options.overrides.items() if k in dims})
    cameras = tuple(k[len(LEROBOT_IMAGES) :] for k, f in inputs.items()
                    if isinstance(f, dict) and f.get("type") == "VISUAL" and k.startswith(LEROBOT_IMAGES))  # fmt: skip
    resolution = cfg.get("image_resolution", [224, 224])
    if len(resolution) != 2 or resolution[0] != resolution[1]:
        raise ValueError(f"{path}/config.json image_resolution must be square, got {resolution}")
    stats = _lerobot_stats(path, dims)
    shapes = our_shapes(tensors, "model.")
    fields = {
        "pi05": family == "pi05",
        "chunk_size": int(cfg.get("chunk_size", 50)),
        "cameras": options.cameras or cameras,
        **_sizes(options, cfg, path, shapes, "model.", resolution=int(resolution[0])),
        "max_token_len": int(cfg.get("tokenizer_max_length", 200 if family == "pi05" else 48)),
        "padded_action_dim": int(cfg.get("max_action_dim", 32)),
        "max_state_dim": int(cfg.get("max_state_dim", 32)),
    }  # fmt: skip
    steps = int(cfg.get("num_inference_steps", 10))
    return _peer(family, fields, dims, tensors, "model.", stats, steps, path, options)


def _normalizer_step(path: Path, pipeline: str, registry_name: str) -> tuple[dict, dict[str, torch.Tensor]] | None:
    """(step config, state tensors) of a pipeline's step, None when the pipeline has none."""
    file = path / f"{pipeline}.json"
    if not file.is_file():
        return None
    for step in _json(file).get("steps", []):
        if isinstance(step, dict) and step.get("registry_name") == registry_name and step.get("state_file"):
            return step.get("config", {}), _safetensors(path / step["state_file"])
    return None


def _lerobot_stats(path: Path, dims: dict[str, int]) -> NormStats:
    found = _normalizer_step(path, "policy_preprocessor", "normalizer_processor")
    if found is None:
        raise ValueError(f"LeRobot checkpoint {path} has no policy_preprocessor.json with a normalizer_processor "
                         "step and its state file (the processor layout of LeRobot >= 0.4)")  # fmt: skip
    pairs = []
    for key, dim, feature_type in ((LEROBOT_STATE, dims["state_dim"], "STATE"),
                                   (LEROBOT_ACTION, dims["action_dim"], "ACTION")):  # fmt: skip
        config, tensors = found
        if key == LEROBOT_ACTION and not any(k.startswith(key + ".") for k in tensors):
            # the action statistics may live only in the postprocessor's unnormaliser
            config, tensors = _normalizer_step(path, "policy_postprocessor", "unnormalizer_processor") or found
        stats = {k[len(key) + 1 :]: v.float().numpy() for k, v in tensors.items() if k.startswith(key + ".")}
        mode = (config.get("norm_map") or {}).get(feature_type, "IDENTITY")
        pairs.append(_to_mean_std(mode, stats, dim, f"{path} normaliser stats {key!r}",
                                  eps=float(config.get("eps", 1e-8)), openpi=False))  # fmt: skip
    return NormStats(*pairs[0], *pairs[1])


# ---------------------------------------------------------------------------- both
def _peer(family, fields, dims, tensors, prefix, stats, steps, path, options: ImportOptions) -> PeerCheckpoint:
    if options.family is not None and options.family != family:
        raise ValueError(f"{path} is a {family} checkpoint, not {options.family}")
    tokenizer_file = find_tokenizer(options.tokenizer, path)
    embed = tensors.get(prefix + _PG + "model.language_model.embed_tokens.weight", tensors.get(prefix + _TIED_HEAD))
    if embed is None:
        raise ValueError(f"{path}/model.safetensors has no token embedding ({prefix}{_TIED_HEAD} or embed_tokens)")
    tokenizer = JsonTokenizer(str(tokenizer_file), sha256=sha256_file(tokenizer_file))
    values = {**fields, **dims, "vocab_size": int(embed.shape[0]), "tokenizer": tokenizer.spec(),
              **{k: v for k, v in options.overrides.items() if k not in dims}}  # fmt: skip
    try:
        config = Pi0Config(**values)
    except TypeError as e:
        raise ValueError(f"import overrides: {e}") from None
    if stats.obs_dim != config.state_dim or stats.action_dim != config.action_dim:
        raise ValueError(f"{path}: the normalisation stats cover state {stats.obs_dim} / action {stats.action_dim} "
                         f"dims, the model {config.state_dim} / {config.action_dim}")  # fmt: skip
    return PeerCheckpoint(family, config, tensors, prefix, stats, steps, tokenizer_file)


def read_peer(source: str, path: str | Path, options: ImportOptions | None = None) -> PeerCheckpoint:
    """A peer's checkpoint directory read into our config, stats and (peer-named) tensors."""
    path, options = Path(path), options or ImportOptions()
    if source not in PEERS:
        raise ValueError(f"--from must be one of {', '.join(PEERS)}, got {source!r}")
    if not path.is_dir():
        raise ValueError(f"checkpoint directory {path} not found")
    return (read_openpi if source == "openpi" else read_lerobot)(path, options)


def import_checkpoint(
    source: str,
    path: str | Path,
    out: str | Path,
    *,
    options: ImportOptions | None = None,
    task: str = "unspecified",
    control_mode: str = "unspecified",
    dtype: str = "keep",
) -> Path:
    """Write the peer checkpoint at `path` as our checkpoint `out` (with `out/tokenizer/tokenizer.json`).

    Everything is read and checked before anything is written; the directory appears whole or
    not at all. `dtype`: "keep" stores the peer's dtypes (openpi keeps norms and the patch
    embedding in float32 inside a bf16 model), "float32" / "bfloat16" cast every tensor.
    """
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"--out {out} exists and is not an empty directory")
    peer = read_peer(source, path, options)
    with torch.device("meta"):  # names and shapes only: no memory, no initialisation
        model = build_model(peer.family, peer.config)
    expected = {k: v.shape for k, v in model.state_dict().items()}
    weights = map_tensors(peer.tensors, expected, prefix=peer.prefix, source=f"{source} checkpoint {path}")
    if DTYPES[dtype] is not None:
        weights = {k: v.to(DTYPES[dtype]) for k, v in weights.items()}
    model.load_state_dict(weights, strict=True, assign=True)
    # save_checkpoint copies the tokenizer.json into the checkpoint and names the copy relative to it
    model.config = replace(peer.config, tokenizer={**peer.config.tokenizer, "path": str(peer.tokenizer_file)})
    policy = PolicyConfig(task=task, control_mode=control_mode, denoise_steps=peer.denoise_steps, obs_mode="rgb")
    stage = out.parent / f".{out.name}.import-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    try:
        save_checkpoint(stage, model=model, policy=policy, stats=peer.stats, step=0,
                        extra={"imported": {"from": source, "path": str(Path(path).resolve())}})  # fmt: skip
        if out.exists():
            out.rmdir()  # empty, checked above
        stage.rename(out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return out
