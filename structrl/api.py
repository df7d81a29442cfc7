"""The inference server's /act response, described once and without torch (the robot-side
client imports it).

`ActResult` is the answer to one POST /act, and to one observation frame on the openpi websocket.
Its fields below are the whole description: the server builds the HTTP body with `to_payload()`
and the websocket reply with `to_openpi_payload()`, a client parses either with `from_payload` /
`from_openpi_payload`, and the OpenAPI descriptions of both are `ActResult.openapi_schema(...)`.
Arrays carry a leading batch axis N when the request's observation had one (then `latent_index`
and `log_prob` are arrays too).

The websocket reply is the same answer in openpi's vocabulary: the executed chunk is `actions`,
`server_timing` gains openpi's `infer_ms` and `prev_total_ms`, `policy_timing` holds the model's
`infer_ms`, and every array has the chunk's steps as its first axis (the chain travels as
[C, T+1, D]) so that openpi's `ActionChunkBroker`, which slices every array of a reply along its
first axis one control step at a time, hands out step k of each field.

`ErrorBody` is what every refusal carries: the HTTP error body, and the text frame the websocket
sends for a bad frame.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

import numpy as np

FLOAT32_MAX = float(np.finfo(np.float32).max)  # the largest magnitude a float field accepts


def _meta(kind: str, description: str, *, optional: bool = False, openpi: str | None = None) -> dict:
    """A response field's description: its `kind` sets how it is parsed and its schema; an
    `optional` one is left out of the body when it is None; `openpi` is its name on the websocket
    (default: the same name)."""
    return {"kind": kind, "description": description, "optional": optional, "openpi": openpi}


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

# server_timing's entries: name -> (JSON type, description). The HTTP answer has the first five;
# the websocket reply adds openpi's two.
TIMING = {
    "queue_ms": ("number", "wait for a model batch"),
    "model_ms": ("number", "the batch's forward pass"),
    "batch_rows": ("integer", "observation rows in that forward"),
    "batch_requests": ("integer", "requests that shared it"),
    "total_ms": ("number", "time in the server, from the request read to the answer built"),
}
OPENPI_TIMING = {
    "infer_ms": ("number", "openpi's name: queue_ms + model_ms"),
    "prev_total_ms": ("number", "openpi's name: the previous frame's total time, its send included (absent on the "
                                "first frame of a connection)"),
}  # fmt: skip
OPENPI_POLICY_TIMING = {"infer_ms": ("number", "openpi's policy_timing: the model's forward, model_ms")}


@dataclass
class ActResult:
    """One /act answer."""

    action: np.ndarray = field(metadata=_meta("chunk", "executed chunk [C, D] in env units (clip to the robot's limits "
                                                      "before use)", openpi="actions"))  # fmt: skip
    clean_action: np.ndarray = field(metadata=_meta("chunk", "the noise-free chunk [C, D] in env units"))
    latent: np.ndarray = field(metadata=_meta("chunk", "replay state x_{t_n} [C, D] in the policy's action space"))
    latent_index: int | np.ndarray = field(metadata=_meta("index", "Euler index of `latent` (sent back with the "
                                                                   "transition)"))  # fmt: skip
    log_prob: float | np.ndarray = field(metadata=_meta("number", "log-density of the executed chunk"))
    policy_version: int = field(metadata=_meta("integer", "the weights version that produced the chunk"))
    explore: bool = field(default=True, metadata=_meta("boolean", "whether noise was added (the request's flag)"))
    seed: int | None = field(default=None, metadata=_meta("seed", "the request's seed; null when it sent none"))
    server_timing: dict = field(default_factory=dict, metadata=_meta(
        "timing", "where the request's time went in the server"))  # fmt: skip
    request_id: str | None = field(default=None, metadata=_meta("string", "the request's request_id, echoed",
                                                                optional=True))  # fmt: skip
    target: np.ndarray | None = field(default=None, metadata=_meta(
        "chunk", "Flow-SDE: the sampled next chain state [C, D]", optional=True))  # fmt: skip
    chain: np.ndarray | None = field(default=None, metadata=_meta(
        "chain", "Flow-Noise and random-depth replay: the whole chain [T+1, C, D] ([C, T+1, D] on the websocket)",
        optional=True))  # fmt: skip

    def to_payload(self) -> dict:
        """The response body (numpy values; `structrl.wire` encodes them for JSON or msgpack)."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (f.metadata["optional"] and value is None):
                out[f.name] = value
        return out

    def to_openpi_payload(self) -> dict:
        """The websocket reply: the same fields under their openpi names, every array with the
        chunk's steps first, and openpi's policy_timing."""
        out = {}
        for name, value in self.to_payload().items():
            f = _FIELDS[name]
            if f.metadata["kind"] == "chain":
                value = np.swapaxes(value, -3, -2)  # [.., T+1, C, D] -> [.., C, T+1, D]
            out[f.metadata["openpi"] or name] = value
        out["policy_timing"] = {"infer_ms": self.server_timing.get("model_ms", 0.0)}
        return out

    @classmethod
    def from_payload(cls, p: dict) -> ActResult:
        """Parse a response body; fields this version does not know are ignored."""
        batched = np.ndim(p["action"]) == 3
        values = {}
        for f in dataclasses.fields(cls):
            if f.name in p and not (f.metadata["optional"] and p[f.name] is None):
                kind = f.metadata["kind"]
                values[f.name] = dict(p[f.name]) if kind == "timing" else _PARSE[kind][batched](p[f.name])
        return cls(**values)

    @classmethod
    def from_openpi_payload(cls, p: dict) -> ActResult:
        """Parse a websocket reply (the inverse of `to_openpi_payload`)."""
        body = {}
        for f in dataclasses.fields(cls):
            name = f.metadata["openpi"] or f.name
            if name in p:
                value = p[name]
                if f.metadata["kind"] == "chain" and value is not None:
                    value = np.swapaxes(value, -3, -2)
                body[f.name] = value
        return cls.from_payload(body)

    @classmethod
    def openapi_schema(cls, *, chunk_size: int, action_dim: int, denoise_steps: int, form: str = "http") -> dict:
        """JSON Schema of the answer for a policy with these shapes: the JSON body of /act
        (form "http") or the websocket reply (form "openpi")."""
        if form not in ("http", "openpi"):
            raise ValueError(f"form must be 'http' or 'openpi', got {form!r}")
        openpi = form == "openpi"
        props, required = {}, []
        for f in dataclasses.fields(cls):
            kind, desc = f.metadata["kind"], f.metadata["description"]
            name = (f.metadata["openpi"] or f.name) if openpi else f.name
            schema = _schema(kind, chunk_size, action_dim, denoise_steps + 1, openpi=openpi)
            props[name] = schema | {"description": desc}
            if not f.metadata["optional"]:
                required.append(name)
        if openpi:
            props["policy_timing"] = _object(OPENPI_POLICY_TIMING, required=("infer_ms",)) | {
                "description": "openpi's policy timing"}  # fmt: skip
            required.append("policy_timing")
        return {"type": "object", "properties": props, "required": required}


_FIELDS = {f.name: f for f in dataclasses.fields(ActResult)}


@dataclass(frozen=True)
class ErrorBody:
    """A refusal: a message that starts with the dotted path of the offending field, and that
    field on its own ("" when no one field is at fault)."""

    detail: str
    field: str = ""

    def to_payload(self) -> dict:
        return {"detail": self.detail, "field": self.field}

    def to_text(self) -> str:
        """The websocket's text frame: the same body as JSON."""
        return json.dumps(self.to_payload())

    @classmethod
    def from_payload(cls, p: dict) -> ErrorBody:
        return cls(str(p.get("detail", "")), str(p.get("field", "")))

    @staticmethod
    def openapi_schema() -> dict:
        return {
            "type": "object",
            "properties": {
                "detail": {"type": "string", "description": "what is wrong, starting with the field's path"},
                "field": {"type": "string", "description": "the offending field's dotted path; '' when none"},
            },
            "required": ["detail", "field"],
        }


def _number() -> dict:
    return {"type": "number", "minimum": -FLOAT32_MAX, "maximum": FLOAT32_MAX}


def _numbers(*dims: int | str) -> dict:
    """Nested arrays of numbers; an int dimension is an exact length, a name (N) at least one."""
    schema: dict = _number()
    for d in reversed(dims):
        lo, hi = (d, d) if isinstance(d, int) else (1, None)
        schema = {"type": "array", "items": schema, "minItems": lo} | ({} if hi is None else {"maxItems": hi})
    return schema | {"description": f"shape [{', '.join(str(d) for d in dims)}]"}


def _single_or_batch(one: dict, batch: dict) -> dict:
    return {"oneOf": [one, batch]}


def _object(entries: dict[str, tuple[str, str]], *, required: tuple[str, ...]) -> dict:
    props = {k: {"type": t, "description": d} | ({"minimum": 0} if t in ("integer", "number") else {})
             for k, (t, d) in entries.items()}  # fmt: skip
    return {"type": "object", "properties": props, "required": list(required)}


def _schema(kind: str, c: int, d: int, t1: int, *, openpi: bool = False) -> dict:
    if kind == "chunk":
        return _single_or_batch(_numbers(c, d), _numbers("N", c, d))
    if kind == "chain":
        one = (c, t1, d) if openpi else (t1, c, d)
        return _single_or_batch(_numbers(*one), _numbers("N", *one))
    if kind == "index":
        index = {"type": "integer", "minimum": 0, "maximum": t1 - 2}
        return _single_or_batch(index, {"type": "array", "items": index, "minItems": 1})
    if kind == "number":
        return _single_or_batch({"type": "number"}, {"type": "array", "items": {"type": "number"}, "minItems": 1})
    if kind == "seed":
        return {"type": ["integer", "null"]}
    if kind == "timing":
        entries = TIMING | (OPENPI_TIMING if openpi else {})
        return _object(entries, required=(*TIMING, "infer_ms") if openpi else tuple(TIMING))
    return {"type": kind}  # integer, boolean, string
