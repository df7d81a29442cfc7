"""The inference server's /act response, described once and without torch (the robot-side
client imports it).

`ActResult` is the answer to one POST /act. Its fields below are the whole description: the
server builds the body with `to_payload()`, a client parses a body with `ActResult.from_payload`,
and the OpenAPI description of the response is `ActResult.openapi_schema(...)`. Arrays carry a
leading batch axis N when the request's observation had one (then `latent_index` and `log_prob`
are arrays too).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np


def _meta(kind: str, description: str, *, optional: bool = False) -> dict:
    """A response field's description: its `kind` sets how it is parsed and its schema; an
    `optional` one is left out of the body when it is None."""
    return {"kind": kind, "description": description, "optional": optional}


def _floats(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


_PARSE = {  # kind -> (single-observation parser, batched parser)
    "chunk": (_floats, _floats),
    "chain": (_floats, _floats),
    "index": (int, lambda x: np.asarray(x, np.int64)),
    "number": (float, _floats),
    "integer": (int, int),
    "boolean": (bool, bool),
    "seed": (lambda x: None if x is None else int(x), lambda x: None if x is None else int(x)),
    "object": (dict, dict),
    "string": (str, str),
}


@dataclass
class ActResult:
    """One /act answer."""

    action: np.ndarray = field(metadata=_meta("chunk", "executed chunk [C, D] in env units (clip to the robot's limits "
                                                      "before use)"))  # fmt: skip
    clean_action: np.ndarray = field(metadata=_meta("chunk", "the noise-free chunk [C, D] in env units"))
    latent: np.ndarray = field(metadata=_meta("chunk", "replay state x_{t_n} [C, D] in the policy's action space"))
    latent_index: int | np.ndarray = field(metadata=_meta("index", "Euler index of `latent` (sent back with the "
                                                                   "transition)"))  # fmt: skip
    log_prob: float | np.ndarray = field(metadata=_meta("number", "log-density of the executed chunk"))
    policy_version: int = field(metadata=_meta("integer", "the weights version that produced the chunk"))
    explore: bool = field(default=True, metadata=_meta("boolean", "whether noise was added (the request's flag)"))
    seed: int | None = field(default=None, metadata=_meta("seed", "the request's seed; null when it sent none"))
    server_timing: dict = field(default_factory=dict, metadata=_meta(
        "object", "queue_ms, model_ms, batch_rows, batch_requests, total_ms"))  # fmt: skip
    request_id: str | None = field(default=None, metadata=_meta("string", "the request's request_id, echoed",
                                                                optional=True))  # fmt: skip
    target: np.ndarray | None = field(default=None, metadata=_meta(
        "chunk", "Flow-SDE: the sampled next chain state [C, D]", optional=True))  # fmt: skip
    chain: np.ndarray | None = field(default=None, metadata=_meta(
        "chain", "Flow-Noise and random-depth replay: the whole chain [T+1, C, D]", optional=True))  # fmt: skip

    def to_payload(self) -> dict:
        """The response body (numpy values; `structrl.wire` encodes them for JSON or msgpack)."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (f.metadata["optional"] and value is None):
                out[f.name] = value
        return out

    @classmethod
    def from_payload(cls, p: dict) -> ActResult:
        """Parse a response body; fields this version does not know are ignored."""
        batched = np.ndim(p["action"]) == 3
        values = {}
        for f in dataclasses.fields(cls):
            if f.name in p and not (f.metadata["optional"] and p[f.name] is None):
                values[f.name] = _PARSE[f.metadata["kind"]][batched](p[f.name])
        return cls(**values)

    @classmethod
    def openapi_schema(cls, *, chunk_size: int, action_dim: int, denoise_steps: int) -> dict:
        """JSON Schema of the JSON body for a policy with these shapes."""
        c, d, t1 = str(chunk_size), str(action_dim), str(denoise_steps + 1)
        props, required = {}, []
        for f in dataclasses.fields(cls):
            kind, desc = f.metadata["kind"], f.metadata["description"]
            props[f.name] = _schema(kind, c, d, t1) | {"description": desc}
            if not f.metadata["optional"]:
                required.append(f.name)
        return {"type": "object", "properties": props, "required": required}


def _numbers(*dims: str) -> dict:
    schema: dict = {"type": "number"}
    for _ in dims:
        schema = {"type": "array", "items": schema}
    return schema | {"description": f"shape [{', '.join(dims)}]"}


def _single_or_batch(one: dict, batch: dict) -> dict:
    return {"oneOf": [one, batch]}


def _schema(kind: str, c: str, d: str, t1: str) -> dict:
    if kind == "chunk":
        return _single_or_batch(_numbers(c, d), _numbers("N", c, d))
    if kind == "chain":
        return _single_or_batch(_numbers(t1, c, d), _numbers("N", t1, c, d))
    if kind == "index":
        return _single_or_batch({"type": "integer"}, {"type": "array", "items": {"type": "integer"}})
    if kind == "number":
        return _single_or_batch({"type": "number"}, {"type": "array", "items": {"type": "number"}})
    if kind == "seed":
        return {"type": ["integer", "null"]}
    return {"type": kind}  # integer, boolean, object, string
