"""One checkpoint format: safetensors weights + JSON config + normalisation statistics.

A checkpoint is a directory, written atomically:
  model.safetensors      the flow model's weights
  extra.safetensors      optional: tensors stored beside the model under their owner's names
                         (an RL agent's noise and value heads, see `structrl.agent`)
  config.json            {"format": 2, "family": <model family>, "model": <the family's config>,
                          "policy": {...}, "step": k, "extra": {...}}; an SFT checkpoint's
                          extra.tasks has each task's instruction and statistics (multi-task SFT)
  stats.json             NormStats
  train_state.safetensors + train_state.json   optional: optimiser tensors / scalars, RNG state
  tokenizer/tokenizer.json   a VLA whose prompt tokenizer is a tokenizer.json file: its copy, which
                         the config names by this relative path (the checkpoint moves as one folder;
                         an older checkpoint's config names the file it was written with by an
                         absolute path, and its copy here is read once that file is gone)
Nothing here is pickled: optimiser state is flattened into tensors and JSON scalars.

The model is built through the model registry (`structrl.models.registry`) from the family and
its config. Format 1 (no family field: the "transformer_flow" decoder) kept the extra tensors in
model.safetensors; they are read as the tensors that are not the model's own.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from structrl.data.io import atomic_dir, sha256_file
from structrl.data.normalize import NormStats
from structrl.models.base import FlowModel
from structrl.models.registry import DEFAULT_FAMILY, build_model, family_of, model_config

FORMAT_VERSION = 2
READABLE_FORMATS = (1, 2)
TOKENIZER_COPY = "tokenizer/tokenizer.json"  # relative to the checkpoint directory


def portable_model(model_dict: dict) -> dict:
    """A model config (`to_dict()`) without where its tokenizer.json lies: each checkpoint carries its
    own copy, so two configs of one model differ there (the file's sha256 stays in)."""
    if _tokenizer_file(model_dict) is None:
        return model_dict
    return {**model_dict, "tokenizer": {k: v for k, v in model_dict["tokenizer"].items() if k != "path"}}


def same_model(a: Any, b: Any) -> bool:
    """Whether two model configs describe the same model (equal but for their tokenizer copy's place)."""
    return type(a) is type(b) and portable_model(a.to_dict()) == portable_model(b.to_dict())


def _tokenizer_file(model_dict: dict) -> str | None:
    """The tokenizer.json a model config names, if its prompt tokenizer is one."""
    spec = model_dict.get("tokenizer") if isinstance(model_dict, dict) else None
    return spec.get("path") if isinstance(spec, dict) and spec.get("kind") == "tokenizer_json" else None


class CheckpointError(ValueError):
    """A checkpoint is missing, malformed, or does not match the model it is loaded into."""


@dataclass(frozen=True)
class PolicyConfig:
    """How the model is used as a policy: the task it was trained for and T."""

    task: str
    control_mode: str
    denoise_steps: int = 4
    obs_mode: str = "state"

    def __post_init__(self) -> None:
        if self.denoise_steps < 1:
            raise ValueError(f"denoise_steps must be >= 1, got {self.denoise_steps}")


@dataclass
class Checkpoint:
    family: str  # the model registry's name for the model's family
    model_config: Any  # that family's config
    policy: PolicyConfig
    stats: NormStats
    weights: dict[str, torch.Tensor]  # the model's own tensors
    step: int = 0
    extra: dict = field(default_factory=dict)
    extra_weights: dict[str, torch.Tensor] = field(default_factory=dict)  # stored beside the model
    path: Path | None = None

    @property
    def tasks(self) -> tuple[str, ...]:
        """The tasks the model was trained on (an SFT checkpoint's `extra["tasks"]`, else its policy's)."""
        return tuple(self.extra.get("tasks") or ()) or (self.policy.task,)

    def for_task(self, task: str) -> Checkpoint:
        """This checkpoint as the policy of one of its tasks: that task's `PolicyConfig.task` and its
        normalisation statistics (multi-task SFT normalises each task with its own)."""
        if task == self.policy.task:
            return self
        entry = (self.extra.get("tasks") or {}).get(task)
        if entry is None:
            raise CheckpointError(f"checkpoint {self.path} was trained on {', '.join(self.tasks)}, not {task}")
        stats = NormStats.from_dict(entry["stats"])
        return dataclasses.replace(self, policy=dataclasses.replace(self.policy, task=task), stats=stats)

    def build_model(self) -> FlowModel:
        """The flow model with its weights (through the model registry)."""
        model = build_model(self.family, self.model_config)
        load_weights_strict(model, self.weights, source=str(self.path))
        return model


def load_weights_strict(model: torch.nn.Module, weights: dict[str, torch.Tensor], *, source: str = "") -> None:
    """Load weights, naming every missing, unexpected or mis-shaped tensor on mismatch."""
    check_weights_strict(model.state_dict(), weights, source=source)
    model.load_state_dict(weights)


def check_weights_strict(own: dict[str, torch.Tensor], weights: dict[str, torch.Tensor], *, source: str = "") -> None:
    """CheckpointError naming every tensor of `weights` missing, unexpected or mis-shaped against `own`."""
    missing = sorted(set(own) - set(weights))
    unexpected = sorted(set(weights) - set(own))
    shapes = [
        f"{k}: checkpoint {list(weights[k].shape)} vs model {list(own[k].shape)}"
        for k in sorted(set(own) & set(weights))
        if weights[k].shape != own[k].shape
    ]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
        if shapes:
            parts.append("shape mismatch " + "; ".join(shapes[:5]))
        raise CheckpointError(f"checkpoint {source} does not match the model: " + ", ".join(parts))


def flatten_state(state: dict, prefix: str = "") -> tuple[dict[str, torch.Tensor], dict]:
    """Split a nested state dict into tensors (for safetensors) and JSON-able values."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict = {}
    for key, value in state.items():
        name = f"{prefix}{key}"
        if isinstance(value, torch.Tensor):
            tensors[name] = value.detach().cpu().contiguous()
        elif isinstance(value, dict):
            t, s = flatten_state(value, prefix=f"{name}/")
            tensors.update(t)
            scalars[str(key)] = s
        else:
            scalars[str(key)] = value
    return tensors, scalars


def unflatten_state(tensors: dict[str, torch.Tensor], scalars: dict, prefix: str = "") -> dict:
    out: dict = {}
    for key, value in scalars.items():
        out[key] = unflatten_state(tensors, value, prefix=f"{prefix}{key}/") if isinstance(value, dict) else value
    for name, t in tensors.items():
        if not name.startswith(prefix):
            continue
        rest = name[len(prefix) :]
        if "/" not in rest:
            out[rest] = t
    return out


def optimizer_state_to_files(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = optimizer.state_dict()
    tensors, scalars = flatten_state({"state": {str(k): v for k, v in sd["state"].items()}})
    scalars["param_groups"] = sd["param_groups"]
    return tensors, scalars


def optimizer_state_from_files(tensors: dict[str, torch.Tensor], scalars: dict) -> dict:
    state = unflatten_state(tensors, {"state": scalars.get("state", {})})["state"]
    return {"state": {int(k): v for k, v in state.items()}, "param_groups": scalars["param_groups"]}


def load_optimizer_state(optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], scalars: dict) -> None:
    """Restore `optimizer` from `optimizer_state_to_files` output. Its implementation flags
    (fused, foreach) stay the running optimizer's: they are the code's choice, not the run's, and
    a checkpoint saved by an unfused optimizer would otherwise switch the fused one off."""
    state = optimizer_state_from_files(tensors, scalars)
    pairs = zip(state["param_groups"], optimizer.param_groups, strict=True)
    state["param_groups"] = [{**saved, **{k: own[k] for k in ("fused", "foreach") if k in own}} for saved, own in pairs]
    optimizer.load_state_dict(state)


def save_checkpoint(
    path: str | Path,
    *,
    model: FlowModel,
    policy: PolicyConfig,
    stats: NormStats,
    step: int,
    extra: dict | None = None,
    train_tensors: dict[str, torch.Tensor] | None = None,
    train_scalars: dict | None = None,
    extra_weights: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Write a checkpoint directory atomically. `extra_weights` (e.g. a value or noise head) are
    stored in extra.safetensors under the caller's names and come back as `extra_weights`."""
    path = Path(path)
    family = family_of(model)
    weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    with atomic_dir(path) as tmp:
        save_file(weights, str(tmp / "model.safetensors"))
        if extra_weights:
            extras = {k: v.detach().cpu().contiguous() for k, v in extra_weights.items()}
            save_file(extras, str(tmp / "extra.safetensors"))
        model_dict = model.config.to_dict()
        source = _tokenizer_file(model_dict)
        if source is not None:  # the checkpoint carries its tokenizer, named relative to itself
            if not Path(source).is_file():
                raise CheckpointError(f"the model's tokenizer {source} is not a file; cannot save it with {path}")
            (tmp / TOKENIZER_COPY).parent.mkdir()
            shutil.copyfile(source, tmp / TOKENIZER_COPY)
            model_dict = {**model_dict, "tokenizer": {**model_dict["tokenizer"], "path": TOKENIZER_COPY}}
        config = {
            "format": FORMAT_VERSION,
            "family": family,
            "model": model_dict,
            "policy": asdict(policy),
            "step": int(step),
            "extra": extra or {},
        }
        (tmp / "config.json").write_text(json.dumps(config, indent=2))
        stats.save(tmp / "stats.json")
        if train_tensors is not None or train_scalars is not None:
            save_file(train_tensors or {}, str(tmp / "train_state.safetensors"))
            (tmp / "train_state.json").write_text(json.dumps(train_scalars or {}))
    return path


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint directory, following a `latest` pointer file to the one it names."""
    path = Path(path)
    if path.is_file() and path.name == "latest":
        path = path.parent / path.read_text().strip()
    return path


def is_checkpoint(path: str | Path) -> bool:
    """A directory with a checkpoint's config (or a `latest` pointer to one)."""
    return (resolve_checkpoint(path) / "config.json").is_file()


def load_checkpoint(path: str | Path, *, tensors: bool = True) -> Checkpoint:
    """The checkpoint at `path` (a directory or a `latest` pointer), checked. `tensors=False` reads
    its config, policy and statistics but not its tensors (`weights` and `extra_weights` are then
    empty): for a caller that may never need them, or needs them only for a moment."""
    path = resolve_checkpoint(path)
    if not path.is_dir():
        raise CheckpointError(f"checkpoint not found: {path}")
    for name in ("model.safetensors", "config.json", "stats.json"):
        if not (path / name).exists():
            raise CheckpointError(f"checkpoint {path} lacks {name}")
    try:
        config = json.loads((path / "config.json").read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path / 'config.json'} is not valid JSON: {e}") from None
    version = config.get("format")
    if version not in READABLE_FORMATS:
        raise CheckpointError(f"checkpoint {path} has format {version!r}, expected one of {READABLE_FORMATS}")
    family = config.get("family", DEFAULT_FAMILY)
    if _tokenizer_file(config.get("model")) is not None:
        spec = config["model"]["tokenizer"]
        config["model"] = {**config["model"], "tokenizer": {**spec, "path": _find_tokenizer(path, spec)}}
    try:
        cfg = model_config(family, config["model"])
        policy = PolicyConfig(**config["policy"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path} has an invalid config: {e}") from None
    weights, extra_weights = {}, {}
    if tensors:
        weights = _read_tensors(path / "model.safetensors")
        if (path / "extra.safetensors").exists():
            extra_weights = _read_tensors(path / "extra.safetensors")
    if version == 1 and tensors:
        weights, extra_weights = _split_format1(family, cfg, weights)
    return Checkpoint(
        family=family,
        model_config=cfg,
        policy=policy,
        stats=NormStats.load(path / "stats.json"),
        weights=weights,
        step=int(config.get("step", 0)),
        extra=config.get("extra", {}),
        extra_weights=extra_weights,
        path=path,
    )


def _find_tokenizer(path: Path, spec: dict) -> str:
    """The tokenizer.json file a checkpoint's config names, as an absolute path: its own copy (named
    relative to the checkpoint), or the absolute path an older checkpoint recorded, or, when that
    file is gone, the copy in `TOKENIZER_COPY` if it is the recorded file (its sha256)."""
    named = Path(spec["path"])
    if not named.is_absolute():
        own = path / named
        if not own.is_file():
            raise CheckpointError(f"checkpoint {path}: its tokenizer {own} is not a file")
        return str(own.resolve())
    if named.is_file():
        return str(named)
    copy = path / TOKENIZER_COPY
    if not copy.is_file():
        raise CheckpointError(f"checkpoint {path}: its tokenizer {named} is not a file, and it carries no copy "
                              f"({copy})")  # fmt: skip
    if spec.get("sha256") not in (None, sha256_file(copy)):
        raise CheckpointError(f"checkpoint {path}: its tokenizer {named} is not a file, and its copy {copy} is not "
                              "the file it recorded (sha256)")  # fmt: skip
    return str(copy.resolve())


def load_task_checkpoint(path: str | Path, task: str | None) -> Checkpoint:
    """`load_checkpoint(path)` as the policy of `task` (`Checkpoint.for_task`: a multi-task SFT
    checkpoint's task with its statistics); None: the checkpoint's own (first) task."""
    ckpt = load_checkpoint(path)
    return ckpt if task is None else ckpt.for_task(task)


def _read_tensors(file: Path) -> dict[str, torch.Tensor]:
    try:
        return load_file(str(file))
    except Exception as e:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(f"{file} cannot be read: {e}") from None


def _split_format1(family: str, config: Any, weights: dict) -> tuple[dict, dict]:
    """Format 1 stored extra tensors in model.safetensors: (the model's tensors, the others).
    The model is built on the meta device for its tensor names (no memory, no initialisation)."""
    with torch.device("meta"):
        own = set(build_model(family, config).state_dict())
    return {k: v for k, v in weights.items() if k in own}, {k: v for k, v in weights.items() if k not in own}


def load_train_state(path: str | Path) -> tuple[dict[str, torch.Tensor], dict] | None:
    path = Path(path)
    if not (path / "train_state.safetensors").exists():
        return None
    return load_file(str(path / "train_state.safetensors")), json.loads((path / "train_state.json").read_text())


def checkpoint_name(step: int) -> str:
    return f"step_{step:08d}"


def mark_latest(checkpoint_dir: Path) -> None:
    """Point <parent>/latest at a completed checkpoint (written after the checkpoint itself)."""
    latest = checkpoint_dir.parent / "latest"
    tmp = latest.with_name(".latest.tmp")
    tmp.write_text(checkpoint_dir.name)
    tmp.replace(latest)


def find_latest(checkpoints: str | Path) -> Path | None:
    checkpoints = Path(checkpoints)
    latest = checkpoints / "latest"
    if latest.exists():
        target = checkpoints / latest.read_text().strip()
        if target.is_dir():
            return target
    return None
