"""Redis key naming shared by the stores: one namespace, validated name parts.

Every key starts with `structrl:` so one Redis can serve other applications, followed by a
fixed word naming the store family, so no user-chosen name can collide with another family:
  structrl:run:<run_id>:weights:...     WeightStore
  structrl:run:<run_id>:rollouts:...    RolloutQueue
  structrl:replay:<name>:...            ReplayBuffer
  structrl:registry:...                 RunRegistry
User-supplied parts (run id, buffer name) are checked against a small alphabet so that they
never contain the `:` separator or glob characters.
"""

from __future__ import annotations

import re

NAMESPACE = "structrl"
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def check_name(kind: str, value: str) -> str:
    """Return `value` if it is a valid key part (letters, digits, `.`, `_`, `-`; at most 128)."""
    if not isinstance(value, str) or not _NAME.fullmatch(value):
        raise ValueError(
            f"{kind} must be 1-128 characters of letters, digits, '.', '_' or '-' "
            f"(starting with a letter or digit), got {value!r}"
        )
    return value


def key(*parts: str | int) -> str:
    """Join parts under the namespace: key("replay", "demo", "inserts") -> "structrl:replay:demo:inserts"."""
    return ":".join((NAMESPACE, *(str(p) for p in parts)))


def run_key(run_id: str, *parts: str | int) -> str:
    """A key owned by one run: run_key("r1", "weights", "latest") -> "structrl:run:r1:weights:latest"."""
    return key("run", check_name("run_id", run_id), *parts)
