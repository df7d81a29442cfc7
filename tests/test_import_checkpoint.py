"""`import-checkpoint`: a tiny pi0 / pi0.5 written in openpi's and in LeRobot's layout (the peers'
tensor names from the table in tests/vla_checkpoints.py, their config and normalisation files)
imports into a model with the source's outputs, from the library and from the command line (its
sizes read from the tensors); the sizes read from the tensors of openpi's variants are the
variants'; the peers' normalisations are reproduced; bad input is one error line and nothing is
written."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
import tyro
from safetensors.torch import save_file
from vla_checkpoints import TINY_HEADS, TINY_IMPORT, peer_tensors, peer_vla_checkpoint, write_tokenizer

from services.cli import main
from services.import_checkpoint import ImportCheckpointConfig
from structrl.checkpoint import load_checkpoint
from structrl.models import Observation, build_model
from structrl.models.vla import WordTokenizer, vla_preset, word_vocabulary
from structrl.models.vla.config import GEMMA_2B, GEMMA_300M, SIGLIP_SO400M, TINY_EXPERT, TINY_VISION, TINY_VLM
from structrl.models.vla.importer import GEMMA_VARIANTS, ImportOptions, import_checkpoint
from structrl.models.vla.sizes import EXPERT_PREFIX, VLM_PREFIX, gemma_spec, vision_spec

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


def test_an_older_checkpoint_whose_recorded_tokenizer_is_gone_loads_its_copy(tmp_path):
    """A checkpoint written when the config named its tokenizer.json by an absolute path: once that
    file is gone, load_checkpoint (eval, train, serve, sft) reads the copy in tokenizer/; with no
    copy, or a copy of another file, it is one error line naming the path."""
    from structrl.checkpoint import CheckpointError

    _, peer, _ = write_peer(tmp_path, "lerobot", "pi0")
    out = import_checkpoint("lerobot", peer, tmp_path / "ours", options=TINY)
    config = json.loads((out / "config.json").read_text())
    gone = tmp_path / "was" / "paligemma" / "tokenizer.json"
    config["model"]["tokenizer"]["path"] = str(gone)
    (out / "config.json").write_text(json.dumps(config))
    ckpt = load_checkpoint(out)
    assert ckpt.model_config.tokenizer["path"] == str((out / "tokenizer" / "tokenizer.json").resolve())
    assert ckpt.build_model().tokenizer.encode(INSTRUCTIONS[0]) == WordTokenizer(
        word_vocabulary(INSTRUCTIONS, pi05=False)).encode(INSTRUCTIONS[0])  # fmt: skip
    gone.parent.mkdir(parents=True)  # while the recorded file is there, it is the one read
    shutil.copyfile(out / "tokenizer" / "tokenizer.json", gone)
    assert load_checkpoint(out).model_config.tokenizer["path"] == str(gone)
    gone.unlink()
    (out / "tokenizer" / "tokenizer.json").write_text("{}")
    with pytest.raises(CheckpointError, match=rf"its tokenizer {gone} is not a file, and its copy .* is not the "
                                              r"file it recorded \(sha256\)$"):  # fmt: skip
        load_checkpoint(out)
    (out / "tokenizer" / "tokenizer.json").unlink()
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(out)
    assert str(err.value) == (f"checkpoint {out}: its tokenizer {gone} is not a file, and it carries no copy "
                              f"({out / 'tokenizer' / 'tokenizer.json'})")  # fmt: skip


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


# ---------------------------------------------------------------------------- sizes from the tensors
@pytest.mark.parametrize(("vlm", "expert"), [("gemma_2b", "gemma_300m"), ("dummy", "dummy")])
def test_the_sizes_read_from_the_tensors_are_openpis_variants(vlm, expert):
    """openpi's variants (gemma.get_config) and SigLIP So400m/14, built on the meta device: the
    sizes read back from their tensors' shapes and the head counts are the variants' own, and the
    tower's heads are So400m's without being given."""
    vlm_spec, expert_spec = GEMMA_VARIANTS[vlm], GEMMA_VARIANTS[expert]
    config = vla_preset("pi05", action_dim=D, state_dim=S, vlm=vlm_spec, expert=expert_spec, vocab_size=300,
                        tokenizer=WordTokenizer(["push"]).spec())  # fmt: skip
    with torch.device("meta"):
        shapes = {k: v.shape for k, v in build_model("pi05", config).state_dict().items()}
    assert gemma_spec(shapes, VLM_PREFIX, heads=vlm_spec.heads) == vlm_spec
    assert gemma_spec(shapes, EXPERT_PREFIX, heads=expert_spec.heads) == expert_spec
    assert vision_spec(shapes, heads=None) == SIGLIP_SO400M
    assert (GEMMA_VARIANTS["gemma_2b"], GEMMA_VARIANTS["gemma_300m"]) == (GEMMA_2B, GEMMA_300M)


@pytest.mark.parametrize(("layout", "family"), [("openpi", "pi0"), ("lerobot", "pi05")])
def test_the_command_imports_a_tiny_checkpoint_with_its_sizes_from_the_tensors(tmp_path, capsys, layout, family):
    """`structrl import-checkpoint` as the README gives it, on a tiny checkpoint whose config.json names
    variants no peer defines: the sizes come from the tensors and --heads / --vision-heads, and the
    import holds the source's weights bit for bit."""
    cameras = ("base_0_rgb", "left_wrist_0_rgb") if layout == "openpi" else LEROBOT_CAMERAS
    model = peer_vla_checkpoint(tmp_path / "peer", layout, family=family, cameras=cameras, state_dim=S)
    (tmp_path / "paligemma").mkdir()  # --tokenizer: a tokenizer.json (openpi here) or a directory holding one
    tokenizer = shutil.move(tmp_path / "peer" / "tokenizer.json", tmp_path / "paligemma" / "tokenizer.json")
    args = ["import-checkpoint", "--from", layout, str(tmp_path / "peer"), "--out", str(tmp_path / "ours"),
            "--tokenizer", str(tokenizer if layout == "openpi" else tmp_path / "paligemma"),
            "--heads", str(TINY_HEADS["heads"]),
            "--vision-heads", str(TINY_HEADS["vision_heads"]), "--task", "PushCube-v1"]  # fmt: skip
    if layout == "openpi":  # openpi's files carry neither the token budget nor the cameras' names
        args += ["--max-token-len", str(model.config.max_token_len), "--cameras", *cameras]
    main(args)
    assert f"to {tmp_path / 'ours'}" in capsys.readouterr().out
    ckpt = load_checkpoint(tmp_path / "ours")
    got, want = ckpt.model_config, model.config
    assert (ckpt.family, ckpt.policy.task) == (family, "PushCube-v1")
    assert (got.vision, got.vlm, got.expert) == (TINY_VISION, TINY_VLM, TINY_EXPERT)
    assert (got.vocab_size, got.cameras, got.chunk_size, got.max_token_len) == (
        want.vocab_size, want.cameras, want.chunk_size, want.max_token_len)  # fmt: skip
    own = model.state_dict()
    for name, t in ckpt.build_model().state_dict().items():
        torch.testing.assert_close(t, own[name], rtol=0, atol=0, msg=name)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], r"the vision tower is not SigLIP So400m/14: .* give --vision-heads; .*paligemma_variant 'tiny_vlm' is not "
             r"a known variant \(known: dummy, gemma_2b, .*\), so its sizes come from the tensors: the tensors give "
             r"width 64, depth 2, MLP 128, query width 32 .* give --heads \(query heads per layer"),
        (["--heads", "3", "--vision-heads", "2"], r"3 heads do not divide the tensors' sizes"),
        (["--heads", "2"], r"the vision tower is not SigLIP So400m/14: the tensors give width 32, depth 2, MLP 64, "
                           r"patch 16, image 64 px but not the number of heads: give --vision-heads"),
        (["--heads", "2", "--vision-heads", "3"], r"3 vision heads do not divide the tower's width 32"),
    ],
)  # fmt: skip
def test_sizes_the_tensors_do_not_give_are_asked_for_in_one_line(tmp_path, capsys, args, message):
    peer_vla_checkpoint(tmp_path / "peer", "lerobot", family="pi0", cameras=LEROBOT_CAMERAS)
    with pytest.raises(SystemExit) as exit_:
        main(["import-checkpoint", "--from", "lerobot", str(tmp_path / "peer"), "--out", str(tmp_path / "ours"),
              *args])  # fmt: skip
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and re.search(message, err), err
    _nothing_written(tmp_path)


def test_read_sizes_still_check_every_tensor(tmp_path):
    """Sizes read from the first layer build the model every tensor is checked against: the last
    layer of one stack gone, or a later layer of another shape, is named; a missing tensor the sizes
    are read from is named too."""
    model = peer_vla_checkpoint(tmp_path / "peer", "openpi", family="pi0", cameras=OPENPI_CAMERAS[:1])
    expert = "paligemma_with_expert.gemma_expert.model.layers."
    vlm = "paligemma_with_expert.paligemma.model.language_model.layers."
    tensors = {k: v for k, v in peer_tensors(model, "openpi").items() if not k.startswith(expert + "1.")}
    tensors[vlm + "1.mlp.up_proj.weight"] = torch.zeros(3, TINY_VLM.width)
    save_file(tensors, str(tmp_path / "peer" / "model.safetensors"))
    options = replace(TINY_IMPORT, overrides={"max_token_len": model.config.max_token_len})
    with pytest.raises(ValueError) as err:
        import_checkpoint("openpi", tmp_path / "peer", tmp_path / "ours", options=options)
    assert "\n" not in str(err.value)
    assert f"missing ['{expert}1.input_layernorm.weight', " in str(err.value)
    assert f"{vlm}1.mlp.up_proj.weight [3, {TINY_VLM.width}] vs ours [{TINY_VLM.mlp_dim}, " in str(err.value)
    del tensors[expert + "0.self_attn.q_proj.weight"]
    save_file(tensors, str(tmp_path / "peer" / "model.safetensors"))
    with pytest.raises(ValueError, match=rf"from the tensors: {expert}0.self_attn.q_proj.weight is missing$"):
        import_checkpoint("openpi", tmp_path / "peer", tmp_path / "ours", options=options)
    _nothing_written(tmp_path)


def test_lerobots_image_resolution_must_be_the_towers(tmp_path):
    peer_vla_checkpoint(tmp_path / "peer", "lerobot", family="pi05", cameras=LEROBOT_CAMERAS)
    config = json.loads((tmp_path / "peer" / "config.json").read_text())
    (tmp_path / "peer" / "config.json").write_text(json.dumps({**config, "image_resolution": [224, 224]}))
    with pytest.raises(ValueError, match=r"image_resolution is 224 px, the vision tower's position embedding is for "
                                         r"64 px"):  # fmt: skip
        import_checkpoint("lerobot", tmp_path / "peer", tmp_path / "ours", options=TINY_IMPORT)
    _nothing_written(tmp_path)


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
