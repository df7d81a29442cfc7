"""Bytes of one published weight version of a VLA agent with its VLM frozen: every tensor (what a
version carried before frozen bases) against the trainable share a version carries now
(`Agent.versioned`), and the cost of hashing the frozen base once (sha256 on this machine).

- the tiny presets (`pi0-tiny`, `pi05-tiny`, two 64 px cameras): built, and the version blob
  packed as the weight store packs it (`pack_tensors`: safetensors bytes);
- openpi's sizes (`pi0`, `pi05`, three 224 px cameras, task widths 7 / 8): built on the meta device
  (no memory, no weights), bytes from the shapes (float32), the safetensors header left out;
- the per-row prefix cache of the PPO learner (`Pi0Flow.prefix_bytes_per_row`) for each.

Usage: OMP_NUM_THREADS=1 python bench/version_bytes.py [--hash-mb 512]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time

import numpy as np
import torch

from services.store.serialize import pack_tensors
from structrl.agent import Agent, ExplorationSpec
from structrl.checkpoint import PolicyConfig
from structrl.data.normalize import NormStats
from structrl.envs.groups import action_groups
from structrl.models import build_model
from structrl.models.vla import WordTokenizer, vla_preset, word_vocabulary
from structrl.models.vla.config import preset_family

STATE_DIM, ACTION_DIM = 8, 7


def _agent(preset: str, cameras: tuple[str, ...]) -> Agent:
    family = preset_family(preset)
    words = word_vocabulary(["push the cube to the goal"], pi05=family == "pi05")
    # a word tokenizer: the full presets keep PaliGemma's vocabulary (the embedding's rows)
    config = vla_preset(preset, action_dim=ACTION_DIM, state_dim=STATE_DIM, cameras=cameras,
                        groups=action_groups("pd_ee_delta_pose").to_dict(),
                        tokenizer=WordTokenizer(words).spec())  # fmt: skip
    stats = NormStats(np.zeros(STATE_DIM), np.ones(STATE_DIM), np.zeros(ACTION_DIM), np.ones(ACTION_DIM))
    policy = PolicyConfig(task="PushCube-v1", control_mode="pd_ee_delta_pose", obs_mode="rgb")
    return Agent(build_model(family, config), stats, policy, ExplorationSpec())


def _shares(agent: Agent) -> dict[str, int]:
    frozen = set(agent.frozen_names())
    out = {"frozen_tensors": len(frozen), "frozen_bytes": 0, "shipped_tensors": 0, "shipped_bytes": 0}
    for name, t in agent.state_dict().items():
        kind = "frozen" if name in frozen else "shipped"
        out[f"{kind}_bytes"] += t.numel() * t.element_size()
        out["shipped_tensors"] += kind == "shipped"
    out["all_bytes"] = out["frozen_bytes"] + out["shipped_bytes"]
    out["prefix_cache_bytes_per_row"] = agent.model.prefix_bytes_per_row()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hash-mb", type=int, default=512, help="bytes to hash for the sha256 rate")
    args = p.parse_args()
    report: dict[str, dict] = {}
    for preset in ("pi0-tiny", "pi05-tiny"):
        agent = _agent(preset, ("base", "hand"))
        shipped, _ = agent.versioned()
        report[preset] = {**_shares(agent), "version_blob_bytes": len(pack_tensors(shipped)),
                          "full_blob_bytes": len(pack_tensors(agent.tensors()))}  # fmt: skip
    for preset in ("pi0", "pi05"):
        with torch.device("meta"):
            agent = _agent(preset, ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"))
        report[preset] = _shares(agent)
    data = np.random.default_rng(0).integers(0, 255, args.hash_mb << 20, dtype=np.uint8)
    t0 = time.perf_counter()
    hashlib.sha256(data.data).hexdigest()
    report["sha256_mb_per_s"] = {"rate": round(args.hash_mb / (time.perf_counter() - t0))}
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
