"""`import-checkpoint`: a tiny pi0 / pi0.5 written in openpi's and in LeRobot's layout (the peers'
tensor names from the table in tests/vla_checkpoints.py, their config and normalisation files)
imports into a model with the source's outputs; the peers' normalisations are reproduced; bad
input is one error line and nothing is written."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
import tyro
from safetensors.torch import save_file
from vla_checkpoints import peer_tensors, write_tokenizer

from services.import_checkpoint import ImportCheckpointConfig
from structrl.checkpoint import load_checkpoint
from structrl.models import Observation, build_model
from structrl.models.vla import WordTokenizer, vla_preset, word_vocabulary
from structrl.models.vla.config import TINY_EXPERT, TINY_VISION, TINY_VLM
from structrl.models.vla.importer import ImportOptions, import_checkpoint

S, C, D, WIDTH = 9, 5, 7, 12  # state, chunk, action dims; the checkpoint's padded width
INSTRUCTIONS = ("push the cube to the goal", "pick up the red cube and lift it")
OPENPI_CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
LEROBOT_CAMERAS = ("base", "hand")
TINY = ImportOptions(variants={"gemma_2b": TINY_VLM, "gemma_300m": TINY_EXPERT}, vision=TINY_VISION)


def source_model(family: str, layout: str):
    words = word_vocabulary(INSTRUCTIONS, pi05=family == "pi05")
    cameras = OPENPI_CAMERAS if layout == "openpi" else LEROBOT_CAMERAS
    config = vla_preset(f"{family}-tiny", action_dim=D, state_dim=S, chunk_size=C, cameras=cameras,
                        padded_action_dim=WIDTH, max_state_dim=WIDTH, vocab_size=len(words) + 4,
                        tokenizer=WordTokenizer(words).spec())  # fmt: skip
    torch.manual_seed(0)
    model = build_model(family, config)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)  # zero-initialised pieces take part too
    return model.eval(), words


def raw_stats(seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = {}
    for key, dim in (("state", S), ("action", D)):
        mean, lo = rng.normal(size=dim), rng.normal(size=dim) - 1.5
        out[key] = {"mean": mean, "std": rng.uniform(0.5, 2, dim), "q01": lo, "q99": lo + rng.uniform(1, 3, dim),
                    "min": lo - 1, "max": lo + 4}  # fmt: skip
    return out


def write_openpi(model, family: str, path, stats) -> None:
    path.mkdir(parents=True)
    save_file(peer_tensors(model, "openpi"), str(path / "model.safetensors"))
    (path / "config.json").write_text(json.dumps({"action_dim": WIDTH, "action_horizon": C, "precision": "float32",
                                                  "paligemma_variant": "gemma_2b",
                                                  "action_expert_variant": "gemma_300m"}))  # fmt: skip
    norm = {"state": stats["state"], "actions": stats["action"]}
    norm = {k: {s: v[s].tolist() for s in ("mean", "std", "q01", "q99")} for k, v in norm.items()}
    (path / "assets" / "pushcube").mkdir(parents=True)
    (path / "assets" / "pushcube" / "norm_stats.json").write_text(json.dumps({"norm_stats": norm}))


def write_lerobot(model, family: str, path, stats, mode: str) -> None:
    path.mkdir(parents=True)
    save_file(peer_tensors(model, "lerobot"), str(path / "model.safetensors"))
    images = {f"observation.images.{c}": {"type": "VISUAL", "shape": [3, 64, 64]} for c in LEROBOT_CAMERAS}
    config = {"type": family, "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m",
              "chunk_size": C, "n_action_steps": C, "max_state_dim": WIDTH, "max_action_dim": WIDTH,
              "tokenizer_max_length": model.config.max_token_len, "image_resolution": [64, 64],
              "num_inference_steps": 4,
              "input_features": {**images, "observation.state": {"type": "STATE", "shape": [S]}},
              "output_features": {"action": {"type": "ACTION", "shape": [D]}},
              "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": mode, "ACTION": mode}}  # fmt: skip
    (path / "config.json").write_text(json.dumps(config))
    state_file = "policy_preprocessor_step_5_normalizer_processor.safetensors"
    tensors = {f"{'observation.state' if k == 'state' else 'action'}.{s}": torch.tensor(v, dtype=torch.float32)
               for k, d in stats.items() for s, v in d.items()}  # fmt: skip
    save_file(tensors, str(path / state_file))
    steps = [{"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
             {"registry_name": "normalizer_processor", "state_file": state_file,
              "config": {"eps": 1e-8, "norm_map": {"VISUAL": "IDENTITY", "STATE": mode, "ACTION": mode}}}]  # fmt: skip
    (path / "policy_preprocessor.json").write_text(json.dumps({"name": "policy_preprocessor", "steps": steps}))


def write_peer(tmp_path, layout: str, family: str, mode: str = "MEAN_STD"):
    model, words = source_model(family, layout)
    stats = raw_stats()
    peer = tmp_path / f"{layout}-{family}"
    (write_openpi(model, family, peer, stats) if layout == "openpi" else
     write_lerobot(model, family, peer, stats, mode))  # fmt: skip
    write_tokenizer(words, peer)
    return model, peer, stats


def obs_for(cameras, b: int = 3) -> Observation:
    g = torch.Generator().manual_seed(1)
    images = {c: torch.randint(0, 256, (b, 64, 64, 3), generator=g, dtype=torch.uint8) for c in cameras}
    return Observation(state=torch.randn(b, S, generator=g) * 0.5, images=images,
                       prompt=[INSTRUCTIONS[i % 2] for i in range(b)])  # fmt: skip


# ---------------------------------------------------------------------------- round trips
def test_a_checkpoint_carries_its_tokenizer_and_loads_after_a_move(tmp_path):
    """The config names the checkpoint's own tokenizer.json by a relative path, so the folder can be
    copied or moved as one; a checkpoint saved from it carries its own copy again."""
    import shutil
    from pathlib import Path

    from structrl.checkpoint import save_checkpoint

    _, peer, _ = write_peer(tmp_path, "lerobot", "pi05")
    out = import_checkpoint("lerobot", peer, tmp_path / "ours", options=TINY)
    assert json.loads((out / "config.json").read_text())["model"]["tokenizer"]["path"] == "tokenizer/tokenizer.json"
    moved = Path(shutil.move(out, tmp_path / "elsewhere" / "pi05"))
    ckpt = load_checkpoint(moved)
    assert ckpt.model_config.tokenizer["path"] == str((moved / "tokenizer" / "tokenizer.json").resolve())
    built = ckpt.build_model()
    expected = built.tokenizer.encode(INSTRUCTIONS[0])
    again = save_checkpoint(tmp_path / "again", model=built, policy=ckpt.policy, stats=ckpt.stats, step=1)
    shutil.rmtree(moved)  # the copy does not point back at its source
    rebuilt = load_checkpoint(again).build_model()
    assert (again / "tokenizer" / "tokenizer.json").read_bytes() == (peer / "tokenizer.json").read_bytes()
    assert rebuilt.tokenizer.encode(INSTRUCTIONS[0]) == expected and len(expected) > 1


@pytest.mark.parametrize("layout", ["openpi", "lerobot"])
@pytest.mark.parametrize("family", ["pi0", "pi05"])
def test_a_peer_checkpoint_imports_to_a_model_with_the_source_outputs(tmp_path, layout, family):
    model, peer, _ = write_peer(tmp_path, layout, family)
    # openpi's files carry no token budget (openpi's default is 48 / 200): the run gives the source's
    options = replace(TINY, overrides={"max_token_len": model.config.max_token_len}) if layout == "openpi" else TINY
    out = import_checkpoint(layout, peer, tmp_path / "ours", options=options, task="PushCube-v1",
                            control_mode="pd_ee_delta_pose")  # fmt: skip
    ckpt = load_checkpoint(out)
    assert ckpt.family == family and ckpt.policy.task == "PushCube-v1"
    assert ckpt.policy.denoise_steps == (10 if layout == "openpi" else 4)
    cfg = ckpt.model_config
    assert cfg.chunk_size == C and cfg.padded_action_dim == WIDTH and (cfg.action_dim, cfg.state_dim) == (D, S)
    assert cfg.cameras == model.config.cameras and cfg.max_token_len == model.config.max_token_len
    assert cfg.tokenizer["path"] == str((out / "tokenizer" / "tokenizer.json").resolve())
    imported = ckpt.build_model().eval()
    own = model.state_dict()
    assert imported.state_dict().keys() == own.keys()
    for name, t in imported.state_dict().items():
        torch.testing.assert_close(t, own[name], rtol=0, atol=0, msg=name)
    obs = obs_for(model.config.cameras)
    x_t = torch.randn(3, C, D)
    with torch.no_grad():
        ctx, ctx_ref = imported.encode(obs), model.encode(obs)
        torch.testing.assert_close(ctx.pad, ctx_ref.pad)  # the same prompt token ids from tokenizer.json
        torch.testing.assert_close(ctx.features, ctx_ref.features)
        v, h = imported.velocity(x_t, torch.tensor([0.9, 0.5, 0.1]), ctx)
        v_ref, h_ref = model.velocity(x_t, torch.tensor([0.9, 0.5, 0.1]), ctx_ref)
    torch.testing.assert_close(v, v_ref)
    torch.testing.assert_close(h, h_ref)
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left behind


def test_the_extra_vision_level_and_the_cli_flags(tmp_path):
    """openpi's names with LeRobot's flat vision tower read too; the flags parse as documented."""
    model, peer, _ = write_peer(tmp_path, "openpi", "pi0")
    tensors = {
        k.replace("vision_tower.vision_model.", "vision_tower."): v for k, v in peer_tensors(model, "openpi").items()
    }
    save_file(tensors, str(peer / "model.safetensors"))
    out = import_checkpoint("openpi", peer, tmp_path / "ours", options=TINY)
    assert load_checkpoint(out).family == "pi0"
    cfg = tyro.cli(ImportCheckpointConfig, args=["--from", "lerobot", "ckpt/dir", "--out", "x", "--cameras", "a", "b",
                                                 "--chunk-size", "10"])  # fmt: skip
    assert (cfg.source, str(cfg.path), cfg.cameras, cfg.overrides) == ("lerobot", "ckpt/dir", ("a", "b"),
                                                                       {"chunk_size": 10})  # fmt: skip


# ---------------------------------------------------------------------------- normalisation
def _peer_normalise(x, stats, mode, *, openpi):
    """The peers' formulas (openpi transforms.Normalize, LeRobot NormalizerProcessorStep)."""
    if mode == "MEAN_STD":
        return (x - stats["mean"]) / (stats["std"] + (1e-6 if openpi else 1e-8))
    lo, hi = (stats["q01"], stats["q99"]) if mode == "QUANTILES" else (stats["min"], stats["max"])
    if openpi:
        return (x - lo) / (hi - lo + 1e-6) * 2.0 - 1.0
    return 2.0 * (x - lo) / (hi - lo) - 1.0


def _peer_unnormalise(y, stats, mode):  # LeRobot's inverse
    if mode == "MEAN_STD":
        return y * stats["std"] + stats["mean"]
    lo, hi = (stats["q01"], stats["q99"]) if mode == "QUANTILES" else (stats["min"], stats["max"])
    return (y + 1.0) / 2.0 * (hi - lo) + lo


@pytest.mark.parametrize(
    ("layout", "family", "mode"),
    [("openpi", "pi0", "MEAN_STD"), ("openpi", "pi05", "QUANTILES"), ("lerobot", "pi0", "MEAN_STD"),
     ("lerobot", "pi05", "QUANTILES"), ("lerobot", "pi0", "MIN_MAX")],
)  # fmt: skip
def test_the_peers_normalisation_is_reproduced(tmp_path, layout, family, mode):
    _, peer, stats = write_peer(tmp_path, layout, family, mode)
    ours = load_checkpoint(import_checkpoint(layout, peer, tmp_path / "ours", options=TINY)).stats
    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, S))
    openpi = layout == "openpi"
    np.testing.assert_allclose(ours.normalize_obs(x), _peer_normalise(x, stats["state"], mode, openpi=openpi),
                               rtol=1e-5, atol=1e-5)  # fmt: skip
    a = rng.normal(size=(50, D))
    np.testing.assert_allclose(ours.normalize_action(a), _peer_normalise(a, stats["action"], mode, openpi=openpi),
                               rtol=1e-5, atol=1e-5)  # fmt: skip
    if layout == "lerobot":
        y = rng.uniform(-1, 1, size=(50, D))
        np.testing.assert_allclose(ours.unnormalize_action(y), _peer_unnormalise(y, stats["action"], mode),
                                   rtol=1e-5, atol=1e-5)  # fmt: skip


# ---------------------------------------------------------------------------- bad input
def _nothing_written(tmp_path):
    assert not (tmp_path / "ours").exists()
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("layout", ["openpi", "lerobot"])
def test_a_missing_and_an_unexpected_tensor_are_named_in_one_line(tmp_path, layout):
    model, peer, _ = write_peer(tmp_path, layout, "pi0")
    p = "model." if layout == "lerobot" else ""
    tensors = peer_tensors(model, layout)
    gone = p + "paligemma_with_expert.gemma_expert.model.layers.1.mlp.up_proj.weight"
    del tensors[gone]
    tensors[p + "paligemma_with_expert.gemma_expert.model.layers.1.mlp.extra.weight"] = torch.zeros(2)
    tensors[p + "action_out_proj.bias"] = torch.zeros(WIDTH + 1)
    save_file(tensors, str(peer / "model.safetensors"))
    with pytest.raises(ValueError) as err:
        import_checkpoint(layout, peer, tmp_path / "ours", options=TINY)
    message = str(err.value)
    assert "\n" not in message
    assert f"missing ['{gone}']" in message
    assert f"unexpected ['{p}paligemma_with_expert.gemma_expert.model.layers.1.mlp.extra.weight']" in message
    assert f"shape mismatch {p}action_out_proj.bias [{WIDTH + 1}] vs ours [{WIDTH}]" in message
    _nothing_written(tmp_path)


@pytest.mark.parametrize(
    ("layout", "change", "message"),
    [
        ("lerobot", lambda peer: (peer / "config.json").write_text(json.dumps({"type": "act"})),
         r"policy type 'act' is not pi0 or pi05"),
        ("openpi", lambda peer: (peer / "model.safetensors").unlink(), r"model.safetensors not found"),
        ("openpi", lambda peer: (peer / "tokenizer.json").unlink(), r"no tokenizer.json in .*pass --tokenizer DIR"),
        ("openpi", lambda peer: save_file({"layer.weight": torch.zeros(2)}, str(peer / "model.safetensors")),
         r"is not a pi0 or pi0.5 checkpoint: it has neither state_proj"),
        ("lerobot", lambda peer: (peer / "policy_preprocessor.json").unlink(), r"has no policy_preprocessor.json"),
        ("openpi", lambda peer: (peer / "config.json").write_text(json.dumps({"paligemma_variant": "gemma_7b"})),
         r"paligemma_variant 'gemma_7b' is not a known variant"),
    ],
)  # fmt: skip
def test_bad_input_is_one_error_line_and_nothing_is_written(tmp_path, layout, change, message):
    _, peer, _ = write_peer(tmp_path, layout, "pi0")
    change(peer)
    with pytest.raises(ValueError, match=message) as err:
        import_checkpoint(layout, peer, tmp_path / "ours", options=TINY)
    assert "\n" not in str(err.value)
    _nothing_written(tmp_path)


def test_a_checkpoint_of_another_family_is_refused(tmp_path):
    _, peer, _ = write_peer(tmp_path, "openpi", "pi05")
    options = ImportOptions(family="pi0", variants=TINY.variants, vision=TINY.vision)
    with pytest.raises(ValueError, match=r"is a pi05 checkpoint, not pi0"):
        import_checkpoint("openpi", peer, tmp_path / "ours", options=options)
    _nothing_written(tmp_path)


def test_an_existing_output_is_not_overwritten(tmp_path):
    _, peer, _ = write_peer(tmp_path, "openpi", "pi0")
    (tmp_path / "ours").mkdir()
    (tmp_path / "ours" / "keep.txt").write_text("x")
    with pytest.raises(ValueError, match=r"exists and is not an empty directory"):
        import_checkpoint("openpi", peer, tmp_path / "ours", options=TINY)
    assert [p.name for p in (tmp_path / "ours").iterdir()] == ["keep.txt"]
