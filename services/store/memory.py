"""Redis's memory budget: sizes written as Redis writes them, and what a server uses and refused.

Every Redis the commands start runs with `maxmemory` and `maxmemory-policy noeviction`: the
replay buffers and the weight store must never lose keys to eviction, so a write past the
budget is refused with an `OOM` error instead (the replay refuses one that would cross it,
see services/store/replay.py). Redis counts those refusals in `INFO errorstats` as
`errorstat_OOM`, whoever made them, and `redis_memory` reads them with the budget.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import redis

EVICTION_POLICY = "noeviction"
DEFAULT_MAXMEMORY = "2gb"
_UNITS = {"": 1, "b": 1, "k": 1000, "kb": 1024, "m": 1000**2, "mb": 1024**2, "g": 1000**3, "gb": 1024**3}
_SIZE = re.compile(r"(\d+)\s*([a-z]*)")


def parse_bytes(text: str | int) -> int:
    """A size as redis.conf writes it ("2gb", "512mb", "100000") in bytes; ValueError otherwise."""
    if isinstance(text, int) and not isinstance(text, bool):
        value = text
    else:
        m = _SIZE.fullmatch(str(text).strip().lower())
        if m is None or m.group(2) not in _UNITS:
            raise ValueError(f"a memory size is a number with an optional unit (kb, mb, gb), got {text!r}")
        value = int(m.group(1)) * _UNITS[m.group(2)]
    if value < 1:
        raise ValueError(f"a memory budget must be at least one byte, got {text!r}")
    return value


@dataclass(frozen=True)
class RedisMemory:
    used_bytes: int
    max_bytes: int  # 0: no budget
    policy: str
    oom_refusals: int  # writes Redis refused for the budget since it started (errorstat_OOM)


def redis_memory(client: redis.Redis) -> RedisMemory:
    """The server's memory use, budget, eviction policy and refused writes (two INFO sections)."""
    info = client.info("memory")
    errors = client.info("errorstats")
    refusals = errors.get("errorstat_OOM", {})
    return RedisMemory(int(info["used_memory"]), int(info.get("maxmemory", 0)), str(info.get("maxmemory_policy", "")),
                       int(refusals.get("count", 0)) if isinstance(refusals, dict) else 0)  # fmt: skip


__all__ = ["DEFAULT_MAXMEMORY", "EVICTION_POLICY", "RedisMemory", "parse_bytes", "redis_memory"]
