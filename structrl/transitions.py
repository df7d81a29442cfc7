"""A chunk transition's observation as the replay stores it: the fields besides the state that a
VLA's `encode` reads (its cameras' frames and its prompt), written by the inference server's
/transitions and read back by the AWAC learner.

Fields of one transition (a row of the replay, `services.store.replay`):
  obs_images/<camera>, next_obs_images/<camera>   uint8 [H, W, 3] at the policy's image size,
                        one per camera the policy reads (the replay encodes them with its
                        `ImageCodec`, PNG unless the buffer names another)
  prompt                uint8 [PROMPT_BYTES]: the task instruction's UTF-8 bytes, zero-padded
  prompt_len            int32: how many of those bytes are the prompt
One prompt per transition: o_t and o_{t+C} are observations of one task. The prompt is stored as
text, not as token ids, so a row does not depend on a tokenizer (pi0.5's tokens also depend on
the state, which differs between o_t and o_{t+C}); the learner's `encode` tokenizes it as it does
at acting time. A row has a fixed width, so the prompt's bytes are bounded by `PROMPT_BYTES`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from structrl.vla_fields import prompt_text, prompt_utf8

OBS_IMAGES = "obs_images/"
NEXT_OBS_IMAGES = "next_obs_images/"
PROMPT = "prompt"
PROMPT_LEN = "prompt_len"
PROMPT_BYTES = 1024  # a prompt's UTF-8 bytes in a replay row (an ASCII prompt of 1000 characters fits)


def image_field(camera: str, *, next_obs: bool = False) -> str:
    """The replay field of a camera's frame of o_t (`obs_images/<camera>`) or o_{t+C}."""
    return (NEXT_OBS_IMAGES if next_obs else OBS_IMAGES) + camera


def prompt_bytes(prompt: str) -> bytes:
    """The prompt's UTF-8 bytes; ValueError, saying why, when they cannot be stored in a row."""
    raw = prompt_utf8(prompt)
    if len(raw) > PROMPT_BYTES:
        raise ValueError(f"{len(raw)} bytes of UTF-8; a replay row stores at most {PROMPT_BYTES}")
    return raw


def pack_prompts(prompts: Sequence[str]) -> dict[str, np.ndarray]:
    """{PROMPT: uint8 [N, PROMPT_BYTES], PROMPT_LEN: int32 [N]} for N prompts (`prompt_bytes` each)."""
    out = np.zeros((len(prompts), PROMPT_BYTES), np.uint8)
    lengths = np.zeros(len(prompts), np.int32)
    for i, p in enumerate(prompts):
        raw = prompt_bytes(p)
        out[i, : len(raw)] = np.frombuffer(raw, np.uint8)
        lengths[i] = len(raw)
    return {PROMPT: out, PROMPT_LEN: lengths}


def unpack_prompts(packed: np.ndarray, lengths: np.ndarray) -> list[str]:
    """The prompts of `pack_prompts`' arrays (rows [N, PROMPT_BYTES], lengths [N]); ValueError for
    lengths outside the row or bytes that are not UTF-8."""
    if packed.ndim != 2 or lengths.shape != packed.shape[:1]:
        raise ValueError(f"prompt rows {list(packed.shape)} and lengths {list(lengths.shape)} do not match")
    if ((lengths < 0) | (lengths > packed.shape[1])).any():
        raise ValueError(f"prompt lengths must lie in [0, {packed.shape[1]}]")
    cache: dict[bytes, str] = {}  # a minibatch holds a few distinct prompts
    out = []
    for row, n in zip(packed, lengths.tolist(), strict=True):
        raw = row[:n].tobytes()
        if raw not in cache:
            try:
                cache[raw] = prompt_text(raw)
            except ValueError as e:
                raise ValueError(f"a stored prompt is {e}") from None
        out.append(cache[raw])
    return out


__all__ = [
    "NEXT_OBS_IMAGES", "OBS_IMAGES", "PROMPT", "PROMPT_BYTES", "PROMPT_LEN", "image_field", "pack_prompts",
    "prompt_bytes", "unpack_prompts",
]  # fmt: skip
