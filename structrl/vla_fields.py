"""What a VLA's observation carries besides the state, as it travels between processes: camera
names and the prompt's UTF-8 bytes.

Written once for the rollout segment (`structrl.segment`: `images/<camera>`, `prompt` as uint8
[L]) and the replay row (`structrl.transitions`: `obs_images/<camera>`, `prompt` zero-padded to a
fixed width; `services.store.images` reads the camera back out of a field name). Plain Python: the
robot-side client's modules may import it.
"""

from __future__ import annotations

import re

# a camera's name in a field name: letters, digits, _ . - (a leading letter or digit), at most 64
CAMERA_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def prompt_utf8(prompt: str) -> bytes:
    """The prompt's UTF-8 bytes; ValueError ("not encodable as UTF-8 (...)") when it has none
    (a lone surrogate)."""
    try:
        return prompt.encode("utf-8")
    except UnicodeEncodeError as e:
        raise ValueError(f"not encodable as UTF-8 ({e.reason} at character {e.start})") from None


def prompt_text(raw: bytes) -> str:
    """The prompt of its UTF-8 bytes; ValueError ("not UTF-8 (... at byte i)") for other bytes."""
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"not UTF-8 ({e.reason} at byte {e.start})") from None


__all__ = ["CAMERA_NAME", "prompt_text", "prompt_utf8"]
