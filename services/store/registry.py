"""Run registry: which training runs exist, their config, status and summary metrics.

Layout (all under `structrl:registry:`):
  runs                 sorted set of run ids, scored by creation time
  run:<id>             hash: config (JSON), status, created, updated
  run:<id>:summary     hash: metric name -> JSON value (HSET merges, so updates never race)
"""

from __future__ import annotations

import json
import time

import redis

from services.store.keys import check_name, key

STATUSES = ("created", "running", "finished", "stopped", "failed")  # stopped: by SIGTERM or SIGINT

# KEYS: run hash, runs zset. ARGV: created time, config JSON. Returns 0 if the run exists.
_CREATE_LUA = """
if redis.call('EXISTS', KEYS[1]) == 1 then return 0 end
redis.call('HSET', KEYS[1], 'config', ARGV[2], 'status', 'created', 'created', ARGV[1], 'updated', ARGV[1])
redis.call('ZADD', KEYS[2], ARGV[1], ARGV[3])
return 1
"""

# KEYS: run hash, target hash. ARGV: updated time, field/value pairs. Returns 0 for an unknown run.
_UPDATE_LUA = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
redis.call('HSET', KEYS[2], unpack(ARGV, 2))
redis.call('HSET', KEYS[1], 'updated', ARGV[1])
return 1
"""


def _json(what: str, value: object) -> str:
    try:
        return json.dumps(value, sort_keys=True)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what} must be JSON-serialisable: {e}") from None


class RunRegistry:
    """Runs known to one Redis. `client` must return bytes (decode_responses=False)."""

    def __init__(self, client: redis.Redis) -> None:
        self._client = client
        self._create = client.register_script(_CREATE_LUA)
        self._update = client.register_script(_UPDATE_LUA)
        self._runs = key("registry", "runs")

    def _run_key(self, run_id: str) -> str:
        return key("registry", "run", check_name("run_id", run_id))

    def create(self, run_id: str, config: dict) -> None:
        """Register a new run with status "created"; ValueError if `run_id` already exists."""
        ok = self._create(
            keys=[self._run_key(run_id), self._runs], args=[repr(time.time()), _json("config", config), run_id]
        )
        if not ok:
            raise ValueError(f"run {run_id!r} already exists")

    def set_status(self, run_id: str, status: str) -> None:
        """Set the status (one of `STATUSES`); KeyError for an unknown run."""
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        run = self._run_key(run_id)
        if not self._update(keys=[run, run], args=[repr(time.time()), "status", status]):
            raise KeyError(f"unknown run {run_id!r}")

    def update_summary(self, run_id: str, summary: dict) -> None:
        """Merge `summary` into the run's summary (key by key, JSON values); KeyError if unknown."""
        if not summary:
            return
        pairs = [x for name, value in summary.items() for x in (str(name), _json(f"summary[{name!r}]", value))]
        run = self._run_key(run_id)
        if not self._update(keys=[run, f"{run}:summary"], args=[repr(time.time()), *pairs]):
            raise KeyError(f"unknown run {run_id!r}")

    def get(self, run_id: str) -> dict:
        """{"run_id", "config", "status", "summary", "created", "updated"}; KeyError if unknown."""
        run = self._run_key(run_id)
        pipe = self._client.pipeline(transaction=True)
        pipe.hgetall(run)
        pipe.hgetall(f"{run}:summary")
        fields, summary = pipe.execute()
        if not fields:
            raise KeyError(f"unknown run {run_id!r}")
        f = {k.decode(): v.decode() for k, v in fields.items()}
        return {
            "run_id": run_id,
            "config": json.loads(f["config"]),
            "status": f["status"],
            "summary": {k.decode(): json.loads(v) for k, v in summary.items()},
            "created": float(f["created"]),
            "updated": float(f["updated"]),
        }

    def list_runs(self) -> list[str]:
        """All run ids, oldest first."""
        return [r.decode() for r in self._client.zrange(self._runs, 0, -1)]
