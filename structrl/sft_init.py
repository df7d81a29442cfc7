"""SFT that starts from an existing pi0 / pi0.5 checkpoint (`structrl sft --init-from CKPT`).

The checkpoint is one `structrl import-checkpoint` wrote (openpi or LeRobot weights) or one of
our own (an SFT or a PPO run's). The model is built from the checkpoint's family and model
config and loaded with its weights strictly; `model_config_from` says how the checkpoint's
config meets the demos':

- from the checkpoint (what its weights are, or were trained with): every size, the padded
  action and state widths (`padded_action_dim`, `max_state_dim`: 32 in openpi's), the image
  size (the vision tower's position embedding), the token budget, the vocabulary and the
  tokenizer (the checkpoint's own: a real checkpoint's tokenizer.json, a tiny preset's word
  list), LoRA and precision options; the chunk size must agree (`--chunk-size`, if given, and
  the demos' pairs are cut at it), and so must the cameras, by name or through `--camera-map
  DEMO=CHECKPOINT` (every camera of the checkpoint must get one of the demos': our prefix has no
  image masks, so a camera to leave out is left out at import, `import-checkpoint --cameras`);
- from the demos (the task): `action_dim`, `state_dim` (each at most the padded width) and the
  action groups of their control mode, the normalisation statistics (each task's own, as openpi
  recomputes norm stats for a new dataset; the checkpoint's are not used), the camera names
  (the trained model reads the demos' names, in the checkpoint's prefix order, so eval and
  rollouts render them), the instructions (each must encode with the checkpoint's tokenizer,
  within its budget);
- from the run: `freeze_vlm = not --train-vlm`; the denoising steps T (`--denoise-steps`, else
  the checkpoint's: T is not part of the weights).
Every disagreement is a ValueError naming the field, raised before anything is written.

A PPO checkpoint's value and noise heads (extra.safetensors) are not carried over: the SFT
checkpoint is a policy, and PPO starts new heads from it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from structrl.checkpoint import Checkpoint, find_latest, load_checkpoint, resolve_checkpoint
from structrl.models.vla import Pi0Config

if TYPE_CHECKING:
    import torch

    from structrl.sft import SFTConfig, SFTData

VLA_FAMILIES = ("pi0", "pi05")


@dataclass
class InitCheckpoint:
    """The checkpoint SFT starts from, and how the demos' cameras meet its cameras."""

    ckpt: Checkpoint  # its config, policy and statistics: `load_init` reads no tensors
    flag: str  # "--init-from <path>", as errors name it

    @property
    def family(self) -> str:
        return self.ckpt.family

    @property
    def config(self) -> Pi0Config:
        return self.ckpt.model_config

    def read_weights(self) -> dict[str, torch.Tensor]:
        """The checkpoint's model tensors, read from its file now. A run that resumes never calls
        this (its own checkpoint overwrites every weight), and one that starts from them holds
        them only while they are copied into the model (about 12 GB at openpi's size)."""
        return load_checkpoint(self.ckpt.path).weights

    def record(self, camera_map: dict[str, str]) -> dict:
        """What the SFT checkpoint records of where it started (`extra.init_from`; camera_map:
        {demo camera: checkpoint camera})."""
        return {"path": str(self.ckpt.path), "family": self.family, "step": self.ckpt.step,
                "camera_map": camera_map, "imported": self.ckpt.extra.get("imported")}  # fmt: skip


def parse_camera_map(pairs: tuple[str, ...]) -> dict[str, str]:
    """`("base=base_0_rgb", ...)` -> {demo camera: checkpoint camera}; ValueError naming a bad pair."""
    out: dict[str, str] = {}
    for pair in pairs:
        demo, sep, theirs = pair.partition("=")
        if not sep or not demo or not theirs or "=" in theirs:
            raise ValueError(f"SFTConfig.camera_map: {pair!r} is not DEMO_CAMERA=CHECKPOINT_CAMERA")
        if demo in out:
            raise ValueError(f"SFTConfig.camera_map: the demo camera {demo!r} is mapped twice")
        out[demo] = theirs
    if len(set(out.values())) != len(out):
        raise ValueError(f"SFTConfig.camera_map: two demo cameras map to one checkpoint camera ({pairs})")
    return out


def load_init(cfg: SFTConfig) -> InitCheckpoint | None:
    """The checkpoint `cfg.init_from` names (a checkpoint directory, a `latest` pointer, or a run's
    checkpoints directory holding one), which must be a pi0 / pi0.5; None without --init-from."""
    if cfg.init_from is None:
        return None
    path = resolve_checkpoint(cfg.init_from)
    if path.is_dir() and not (path / "config.json").is_file():
        path = find_latest(path) or path  # a run's checkpoints/ directory
    ckpt = load_checkpoint(path, tensors=False)
    flag = f"--init-from {cfg.init_from}"
    if ckpt.family not in VLA_FAMILIES:
        raise ValueError(f"{flag} is a {ckpt.family} checkpoint; --init-from starts a pi0 / pi0.5 "
                         f"({', '.join(VLA_FAMILIES)}) from its weights")  # fmt: skip
    return InitCheckpoint(ckpt=ckpt, flag=flag)


def camera_names(init: InitCheckpoint, demo_cameras: tuple[str, ...], camera_map: dict[str, str]) -> dict[str, str]:
    """{checkpoint camera: demo camera} for every camera of the checkpoint (in its prefix order)."""
    unknown = sorted(set(camera_map) - set(demo_cameras))
    if unknown:
        raise ValueError(f"SFTConfig.camera_map maps {unknown}, which the demos do not record (they record "
                         f"{list(demo_cameras)})")  # fmt: skip
    theirs = {camera_map.get(c, c): c for c in demo_cameras}  # checkpoint name -> demo name
    own = init.config.cameras
    missing = [c for c in own if c not in theirs]
    unmatched = [d for t, d in theirs.items() if t not in own]
    if missing or unmatched:
        hint = " ".join(f"{d}={t}" for d, t in zip(unmatched, missing, strict=False))
        mapped = f" (mapped: {list(theirs)})" if camera_map else ""
        raise ValueError(f"SFTConfig.camera_map: {init.flag} reads cameras {list(own)}, the demos record "
                         f"{list(demo_cameras)}{mapped}; map each with --camera-map DEMO=CHECKPOINT"
                         f"{f' (e.g. {hint})' if hint else ''}, or leave a checkpoint camera out at import "
                         "(structrl import-checkpoint --cameras)")  # fmt: skip
    return {t: theirs[t] for t in own}


def model_config_from(cfg: SFTConfig, data: SFTData, init: InitCheckpoint, groups: dict) -> Pi0Config:
    """The checkpoint's config for the demos (see the module docstring): its sizes, widths, image
    size, chunk and tokenizer; the demos' dims, action groups and camera names; the run's freeze."""
    base = init.config
    if cfg.chunk_size is not None and cfg.chunk_size != base.chunk_size:
        raise ValueError(f"SFTConfig.chunk_size: {init.flag} has chunk_size {base.chunk_size}, not {cfg.chunk_size} "
                         "(leave --chunk-size out, or import the checkpoint with --chunk-size)")  # fmt: skip
    size = base.vision.image_size
    if cfg.image_size is not None and cfg.image_size != size:
        raise ValueError(f"SFTConfig.image_size: {init.flag} reads {size} px images (its vision tower's size), not "
                         f"{cfg.image_size}")  # fmt: skip
    if data.image_size != size:
        raise ValueError(f"SFTConfig.demos: {init.flag} reads {size} px images, the demos are {data.image_size} px: "
                         f"record them with --image-size {size}")  # fmt: skip
    for name, dim, width_name in (("action_dim", data.action_dim, "padded_action_dim"),
                                  ("state_dim", data.state_dim, "max_state_dim")):  # fmt: skip
        if dim > getattr(base, width_name):
            raise ValueError(f"SFTConfig.demos: the demos' {name} {dim} is over {init.flag}'s {width_name} "
                             f"{getattr(base, width_name)}")  # fmt: skip
    cameras = camera_names(init, data.cameras, parse_camera_map(cfg.camera_map))
    return replace(base, action_dim=data.action_dim, state_dim=data.state_dim, groups=groups,
                   cameras=tuple(cameras.values()), freeze_vlm=not cfg.train_vlm)  # fmt: skip
