"""Tiny pi0 / pi0.5 checkpoints for the tests of image-and-language observations (random weights,
the task instructions' word vocabulary, `structrl.envs.instructions`): ours (`tiny_vla_checkpoint`)
and in a peer's layout, openpi's or LeRobot's (`peer_vla_checkpoint`, for `import-checkpoint`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from tokenizers import Regex, Tokenizer, models, normalizers, pre_tokenizers

from structrl.checkpoint import PolicyConfig, save_checkpoint
from structrl.data.normalize import NormStats
from structrl.envs.groups import action_groups
from structrl.envs.instructions import TASK_INSTRUCTIONS
from structrl.models import build_model
from structrl.models.vla import WordTokenizer, vla_preset, word_vocabulary
from structrl.models.vla.config import TINY_EXPERT, TINY_VISION, TINY_VLM
from structrl.models.vla.importer import ImportOptions

D = 7


def tiny_vla_checkpoint(
    path: Path, *, family: str = "pi0", state_dim: int, cameras: tuple[str, ...] = ("base",),
    stats: NormStats | None = None, seed: int = 0, **overrides,
) -> Path:  # fmt: skip
    """A `{family}-tiny` checkpoint (64x64 images) for PushCube-v1's shapes; its parameters are
    perturbed so that zero-initialised pieces (the adaRMS maps) take part too. `overrides`: other
    `Pi0Config` fields (e.g. freeze_vlm=False)."""
    words = word_vocabulary(TASK_INSTRUCTIONS.values(), pi05=family == "pi05")
    config = vla_preset(f"{family}-tiny", action_dim=D, state_dim=state_dim, cameras=cameras,
                        groups=action_groups("pd_ee_delta_pose").to_dict(),
                        tokenizer=WordTokenizer(words).spec(), **overrides)  # fmt: skip
    torch.manual_seed(seed)
    model = build_model(family, config)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    if stats is None:
        stats = NormStats(np.zeros(state_dim), np.ones(state_dim), np.zeros(D), np.ones(D))
    policy = PolicyConfig(task="PushCube-v1", control_mode="pd_ee_delta_pose", denoise_steps=3, obs_mode="rgb")
    return save_checkpoint(path, model=model, policy=policy, stats=stats, step=0)


# ---------------------------------------------------------------------------- the peers' layouts
# our name prefix -> the peer's, as openpi's convert_jax_model_to_pytorch.py writes them (LeRobot:
# the same behind "model."; its transformers 5 drops the vision tower's "vision_model." level)
PEER_PREFIXES = {
    "paligemma.vision_tower.": "paligemma_with_expert.paligemma.model.vision_tower.vision_model.",
    "paligemma.multi_modal_projector.": "paligemma_with_expert.paligemma.model.multi_modal_projector.",
    "paligemma.language_model.": "paligemma_with_expert.paligemma.model.language_model.",
    "expert.": "paligemma_with_expert.gemma_expert.model.",
}
# the variant names the tiny peer checkpoints' config.json give: names no peer defines, so the
# importer reads the sizes from the tensors and takes the head counts (`TINY_HEADS`) as given
TINY_VARIANTS = {"paligemma_variant": "tiny_vlm", "action_expert_variant": "tiny_expert"}
TINY_HEADS = {"heads": TINY_VLM.heads, "vision_heads": TINY_VISION.heads}
TINY_IMPORT = ImportOptions(**TINY_HEADS)
assert TINY_EXPERT.heads == TINY_VLM.heads  # one --heads for both stacks


def peer_tensors(model, layout: str) -> dict[str, torch.Tensor]:
    """`model`'s tensors under the peer's names, with PaliGemma's tied head and the expert's unused one."""
    out = {}
    for name, t in model.state_dict().items():
        for ours, peer in PEER_PREFIXES.items():
            if name.startswith(ours):
                peer = peer.replace("vision_tower.vision_model.", "vision_tower.") if layout == "lerobot" else peer
                name = peer + name[len(ours) :]
                break
        out[("model." if layout == "lerobot" else "") + name] = t.clone()
    p = "model." if layout == "lerobot" else ""
    embed = out[p + "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"]
    out[p + "paligemma_with_expert.paligemma.lm_head.weight"] = embed.clone()  # tied in PaliGemma
    out[p + "paligemma_with_expert.gemma_expert.lm_head.weight"] = torch.randn(embed.shape[0], model.hidden_dim)
    if layout == "lerobot":  # the hub's files keep only the head of the tied pair
        del out[p + "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"]
    return out


def write_tokenizer(words, path: Path) -> None:
    """A tokenizer.json giving WordTokenizer's ids (pad 0, bos 1, newline 2, then the words)."""
    vocab = {w: i for i, w in enumerate(("<pad>", "<bos>", "\n", *words, "<unk>"))}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.normalizer = normalizers.Lowercase()
    spaces, pieces = Regex(r"[^\S\n]+"), Regex(r"\w+|[^\w\s]|\n")  # newlines are tokens, other spaces split
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Split(spaces, behavior="removed"), pre_tokenizers.Split(pieces, behavior="isolated")]
    )
    path.mkdir(parents=True, exist_ok=True)
    tok.save(str(path / "tokenizer.json"))


def peer_vla_checkpoint(
    path: Path, layout: str, *, family: str = "pi0", cameras: tuple[str, ...], state_dim: int = 8, chunk_size: int = 5,
    padded: int = 32, instructions=tuple(TASK_INSTRUCTIONS.values()), seed: int = 0,
):  # fmt: skip
    """A tiny pi0 / pi0.5 written as openpi's converter or LeRobot writes one (its tensor names, its
    config and normalisation files, a tokenizer.json of `instructions`' words), 64 px images,
    actions and state padded to `padded` (openpi's 32); the checkpoint's own task has `state_dim`
    state dims and D action dims. Returns the source model."""
    words = word_vocabulary(instructions, pi05=family == "pi05")
    config = vla_preset(f"{family}-tiny", action_dim=D, state_dim=state_dim, chunk_size=chunk_size, cameras=cameras,
                        padded_action_dim=padded, max_state_dim=padded, vocab_size=len(words) + 4,
                        tokenizer=WordTokenizer(words).spec())  # fmt: skip
    torch.manual_seed(seed)
    model = build_model(family, config)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)  # zero-initialised pieces take part too
    rng = np.random.default_rng(seed)
    stats = {k: {"mean": rng.normal(size=d), "std": rng.uniform(0.5, 2, d), "q01": -1 - rng.uniform(size=d),
                 "q99": 1 + rng.uniform(size=d)} for k, d in (("state", state_dim), ("actions", D))}  # fmt: skip
    path.mkdir(parents=True)
    save_file(peer_tensors(model, layout), str(path / "model.safetensors"))
    if layout == "openpi":
        (path / "config.json").write_text(json.dumps({"action_dim": padded, "action_horizon": chunk_size,
                                                      **TINY_VARIANTS}))  # fmt: skip
        (path / "assets" / "robot").mkdir(parents=True)
        norm = {k: {s: v.tolist() for s, v in d.items()} for k, d in stats.items()}
        (path / "assets" / "robot" / "norm_stats.json").write_text(json.dumps({"norm_stats": norm}))
    else:
        images = {f"observation.images.{c}": {"type": "VISUAL", "shape": [3, 64, 64]} for c in cameras}
        (path / "config.json").write_text(json.dumps({
            "type": family, **TINY_VARIANTS, "chunk_size": chunk_size, "max_state_dim": padded,
            "max_action_dim": padded,
            "tokenizer_max_length": config.max_token_len, "image_resolution": [64, 64], "num_inference_steps": 4,
            "input_features": {**images, "observation.state": {"type": "STATE", "shape": [state_dim]}},
            "output_features": {"action": {"type": "ACTION", "shape": [D]}},
        }))  # fmt: skip
        state_file = "policy_preprocessor_step_5_normalizer_processor.safetensors"
        tensors = {f"{'observation.state' if k == 'state' else 'action'}.{s}": torch.tensor(v, dtype=torch.float32)
                   for k, d in stats.items() for s, v in d.items()}  # fmt: skip
        save_file(tensors, str(path / state_file))
        steps = [{"registry_name": "normalizer_processor", "state_file": state_file,
                  "config": {"eps": 1e-8, "norm_map": {"VISUAL": "IDENTITY", "STATE": "MEAN_STD",
                                                       "ACTION": "MEAN_STD"}}}]  # fmt: skip
        (path / "policy_preprocessor.json").write_text(json.dumps({"name": "policy_preprocessor", "steps": steps}))
    write_tokenizer(words, path)
    return model.eval()
