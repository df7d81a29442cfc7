"""The server's OpenAPI contract: every operation's request body, every response it can give (with
its error body and content type), and the served policy's shapes and the server's limits as
array length and value bounds, so that a request valid under the schema is one the server
accepts and a request the schema rules out is one it refuses.

The bodies are parsed by hand (JSON or msgpack, see `schema`), so FastAPI cannot derive their
schema; `finish` fills in each operation of the document FastAPI generates for the app's routes
and refuses a route this module does not describe. The /act answer is the schema
`structrl.api.ActResult` derives from its own fields, the error body `structrl.api.ErrorBody`'s.

What JSON Schema cannot say is stated in the descriptions: in a /transitions body every column
has the same N rows, and a batched /act observation's images have as many rows as its state.
The msgpack form of a body carries the same fields (arrays also as {"dtype", "shape", "data"}
maps of raw little-endian bytes, see `structrl.wire`). The openpi websocket at `/` is not an
HTTP operation; its reply schema is in `components.schemas.OpenpiReply`.
"""

from __future__ import annotations

from dataclasses import dataclass

from services.inference.schema import (
    MAX_ID_LEN,
    MAX_IMAGE_SIDE,
    MAX_PROMPT_CHARS,
    MAX_SEED,
    MSGPACK,
    TRANSITION_OPTIONAL,
    TRANSITION_REQUIRED,
    PolicySpec,
)
from structrl.api import FLOAT32_MAX, ActResult, ErrorBody
from structrl.transitions import PROMPT_BYTES

JSON = "application/json"
METRICS_TYPE = "text/plain"  # the Prometheus text exposition format (its version is a media type parameter)
INT64_MAX = 2**63 - 1
ERROR = {"$ref": "#/components/schemas/ErrorBody"}


@dataclass(frozen=True)
class Limits:
    """The server's request limits the schema states."""

    max_rows: int  # observation rows per /act request
    max_transitions: int  # rows per /transitions request
    max_body_bytes: int


# ---------------------------------------------------------------------------- building blocks
def _number() -> dict:
    return {"type": "number", "minimum": -FLOAT32_MAX, "maximum": FLOAT32_MAX}


def _array(items: dict, lo: int, hi: int | None = None) -> dict:
    return {"type": "array", "items": items, "minItems": lo} | ({} if hi is None else {"maxItems": hi})


def _numbers(*dims: int | tuple[int, int]) -> dict:
    """Nested arrays of float32-range numbers; an int is an exact length, (lo, hi) a range."""
    schema = _number()
    for d in reversed(dims):
        lo, hi = d if isinstance(d, tuple) else (d, d)
        schema = _array(schema, lo, hi)
    return schema


def _uint8(*dims: int | tuple[int, int]) -> dict:
    schema: dict = {"type": "integer", "minimum": 0, "maximum": 255}
    for d in reversed(dims):
        lo, hi = d if isinstance(d, tuple) else (d, d)
        schema = _array(schema, lo, hi)
    return schema


def _nullable(schema: dict) -> dict:
    """null is read as absent by the server."""
    if "type" in schema and isinstance(schema["type"], str):
        return schema | {"type": [schema["type"], "null"]}
    return {"anyOf": [schema, {"type": "null"}]}


def _observation(
    spec: PolicySpec, rows: tuple[int, int] | None, *, batched_or_single: bool = False, stored: bool = False
) -> dict:
    """An observation map. `rows`: the batch axis' length range; with `batched_or_single`, a
    single observation without the axis is accepted too; `stored` (a /transitions observation):
    named cameras at the policy's image size, the replay row's."""
    s, side = spec.obs_dim, spec.image_size
    state = _numbers(rows, s) if rows else _numbers(s)
    if batched_or_single:
        state = {"oneOf": [_numbers(s), state]}
    props = {"state": state | {"description": f"[{s}], or [N, {s}] for N observations" if batched_or_single
                               else f"[N, {s}]"}}  # fmt: skip

    def image(what: str) -> dict:
        one = _uint8(rows, side, side, 3) if rows else _uint8(side, side, 3)
        if batched_or_single:
            one = {"oneOf": [_uint8(side, side, 3), one]}
        return one | {"description": f"{what}: uint8 [{side}, {side}, 3] (a leading N as the state has)"}

    def camera(name: str) -> dict:
        if stored:
            what = f"camera {name}: uint8 [N, {side}, {side}, 3] (the policy's image size, as the replay stores it)"
            return _uint8(rows, side, side, 3) | {"description": what}
        any_side = (1, MAX_IMAGE_SIDE)
        one = _uint8(rows, any_side, any_side, 3) if rows else _uint8(any_side, any_side, 3)
        if batched_or_single:
            one = {"oneOf": [_uint8(any_side, any_side, 3), one]}
        return one | {"description": f"camera {name}: uint8 [H, W, 3], any size (resized to {side} x {side} keeping "
                                     f"the aspect ratio), a leading N as the state has"}  # fmt: skip

    required = ["state"]
    if spec.cameras:
        props["images"] = {"type": "object", "properties": {c: camera(c) for c in spec.cameras},
                           "required": list(spec.cameras), "additionalProperties": False,
                           "description": "the policy's named cameras"}  # fmt: skip
        props["rgb"] = {"type": "null", "description": "this policy reads named cameras (images)"}
        required.append("images")
    elif spec.use_rgb:
        props["rgb"] = image("the image")
        required.append("rgb")
    else:
        props["rgb"] = {"type": "null", "description": "this policy reads no images"}
    if not spec.cameras:
        props["images"] = {"type": "null", "description": "this policy reads no named cameras"}
    text = {"type": "string", "maxLength": MAX_PROMPT_CHARS}
    if spec.prompt_required and stored:
        text["maxLength"] = min(MAX_PROMPT_CHARS, PROMPT_BYTES)  # UTF-8 bytes are bounded too: see the description
    if spec.prompt_required:
        one = text | {"pattern": "\\S"}  # not blank
        prompt = {"anyOf": [one, {"type": "array", "items": one, "minItems": 1}]} if rows else one
        what = "the task instruction (one, or one per row), within the model's vocabulary and token budget"
        if stored:
            what += (f", at most {PROMPT_BYTES} bytes of UTF-8; next_observation repeats observation's "
                     "(one task per transition)")  # fmt: skip
        props["prompt"] = prompt | {"description": what}
        props["instruction"] = {"type": "null", "description": "the older name of prompt; send prompt"}
        required.append("prompt")
    else:
        for name in ("prompt", "instruction"):
            props[name] = _nullable(text) | {"description": "read by language-conditioned policies only"}
    return {"type": "object", "properties": props, "required": required, "additionalProperties": False}


def _content(schema: dict, *, example: dict | None = None, msgpack: bool = True) -> dict:
    json_entry = {"schema": schema} | ({} if example is None else {"example": example})
    return {JSON: json_entry} | ({MSGPACK: {"schema": schema}} if msgpack else {})


def _error(description: str) -> dict:
    return {"description": description, "content": {JSON: {"schema": ERROR}}}


UNAUTHORIZED = _error("missing or wrong bearer token") | {
    "headers": {"WWW-Authenticate": {"schema": {"type": "string"}, "description": "Bearer"}}}  # fmt: skip
SERVER_ERROR = _error("a server fault (names no client field)")
BAD_BODY = {
    "400": _error("the body is not one JSON or msgpack object (or an array map is malformed)"),
    "413": _error("the body exceeds the server's byte limit"),
    "415": _error("a Content-Type other than application/json or application/msgpack"),
    "422": _error("a field does not match the served policy (the error names it)"),
}


# ---------------------------------------------------------------------------- operations
def act_operation(spec: PolicySpec, limits: Limits) -> dict:
    schema = {
        "type": "object",
        "properties": {
            "observation": _observation(spec, (1, limits.max_rows), batched_or_single=True),
            "explore": _nullable({"type": "boolean"}) | {"default": True, "description": "false: the noise-free chunk"},
            "seed": _nullable({"type": "integer", "minimum": 0, "maximum": MAX_SEED})
            | {"description": "reproducible x1 and noise for this request"},
            "request_id": _nullable({"type": "string", "maxLength": MAX_ID_LEN}) | {"description": "echoed back"},
        },
        "required": ["observation"],
        "additionalProperties": False,
    }
    obs: dict = {"state": [0.0] * spec.obs_dim}
    if spec.use_rgb:
        blank = [[[0, 0, 0]] * spec.image_size] * spec.image_size
        if spec.cameras:
            obs["images"] = dict.fromkeys(spec.cameras, blank)
        else:
            obs["rgb"] = blank
    if spec.prompt_required:
        obs["prompt"] = "the task instruction"
    example = {"observation": obs, "explore": True, "seed": 7}
    answer = ActResult.openapi_schema(chunk_size=spec.chunk_size, action_dim=spec.action_dim,
                                      denoise_steps=spec.denoise_steps)  # fmt: skip
    return {
        "requestBody": {"required": True, "content": _content(schema, example=example)},
        "responses": {
            "200": {
                "description": "the chunk and what the learner needs to score it later (JSON, or msgpack when the "
                "request was msgpack or Accept asks for it)",
                "content": _content(answer),
            },
            **BAD_BODY,
            "500": SERVER_ERROR,
        },
    }


def transitions_operation(spec: PolicySpec, limits: Limits) -> dict:
    c, d, n = spec.chunk_size, spec.action_dim, (1, limits.max_transitions)
    rows = lambda items: _array(items, *n)  # noqa: E731
    boolean = rows({"type": "boolean"})
    props = {
        "observation": _observation(spec, n, stored=True),
        "next_observation": _observation(spec, n, stored=True),
        "action": _numbers(n, c, d) | {"description": f"executed chunks [N, {c}, {d}] in env units"},
        "rewards": _numbers(n, c) | {"description": "per-step rewards, 0 after the executed steps"},
        "done": boolean | {"description": "terminated (success or failure), not a time limit"},
        "steps": _nullable(rows({"type": "integer", "minimum": 1, "maximum": c})) | {
            "description": f"executed steps, 1..{c} (default {c})"},
        "truncated": _nullable(boolean),
        "latent": _nullable(_numbers(n, c, d)) | {"description": "the replay latent /act returned"},
        "latent_index": _nullable(rows({"type": "integer", "minimum": 0, "maximum": spec.denoise_steps - 1})),
        "intervention": _nullable(boolean) | {"description": "a human's chunk (also kept in the demo buffer)"},
        "demo": _nullable(boolean) | {"description": "also keep in the demo buffer"},
        "policy_version": _nullable(rows({"type": "integer", "minimum": -1, "maximum": INT64_MAX})) | {
            "description": "-1: none (a human's chunk); else a version this server served or the weight store holds"},
        "transition_id": _nullable(rows({"type": "string", "minLength": 1, "maxLength": MAX_ID_LEN})) | {
            "description": "idempotency keys: a row whose id was ingested before is skipped"},
    }  # fmt: skip
    assert set(props) == set(TRANSITION_REQUIRED) | set(TRANSITION_OPTIONAL)
    absent = {"type": "null"}
    schema = {
        "type": "object",
        "description": "Columnar chunk transitions: every column has the same N rows (1 to "
        f"{limits.max_transitions}).",
        "properties": props,
        "required": list(TRANSITION_REQUIRED),
        "additionalProperties": False,
        # latent and latent_index go together
        "anyOf": [{"properties": {"latent": absent, "latent_index": absent}},
                  {"required": ["latent", "latent_index"],
                   "properties": {"latent": {"type": "array"}, "latent_index": {"type": "array"}}}],
    }  # fmt: skip
    zeros = [[0.0] * d] * c
    example = {
        "observation": {"state": [[0.0] * spec.obs_dim]},
        "next_observation": {"state": [[0.0] * spec.obs_dim]},
        "action": [zeros], "rewards": [[0.0] * c], "done": [False],
        "policy_version": [-1], "transition_id": ["episode-3/chunk-0"],
    }  # fmt: skip
    if spec.use_rgb:
        image = [[[0, 0, 0]] * spec.image_size] * spec.image_size
        for obs in (example["observation"], example["next_observation"]):
            if spec.cameras:
                obs["images"] = {c: [image] for c in spec.cameras}
            else:
                obs["rgb"] = [image]
    if spec.prompt_required:
        example["observation"]["prompt"] = example["next_observation"]["prompt"] = "the task instruction"
    count = {"type": "integer", "minimum": 0}
    answer = {"type": "object", "properties": {k: count for k in ("accepted", "duplicates", "demo_accepted",
                                                                  "online_size", "demo_size")},
              "required": ["accepted", "duplicates", "demo_accepted", "online_size", "demo_size"]}  # fmt: skip
    return {
        "requestBody": {"required": True, "content": _content(schema, example=example)},
        "responses": {
            "200": {"description": "how many rows were new, and the buffers' sizes", "content": _content(answer)},
            **BAD_BODY,
            "404": _error("this server has no replay store"),
            "409": _error("a policy_version this server never served and the weight store does not hold"),
            "500": SERVER_ERROR,
            "503": _error("the replay store is unreachable: retry (with the same transition ids)"),
            "507": _error("the write would take Redis past its memory budget (maxmemory): nothing was written"),
        },
    }


def policy_schema(spec: PolicySpec) -> dict:
    d = spec.action_dim
    integer = {"type": "integer", "minimum": 0}
    props = {
        "version": integer, "task": {"type": "string"}, "control_mode": {"type": "string"},
        "obs_mode": {"type": "string"}, "obs_dim": integer, "chunk_size": integer, "action_dim": integer,
        "denoise_steps": integer, "use_rgb": {"type": "boolean"}, "image_size": {"type": ["integer", "null"]},
        "cameras": {"type": "array", "items": {"type": "string"},
                    "description": "the image fields an observation has: a VLA's camera names "
                                   "(observation.images.<name>), or the small decoder's rgb"},
        "prompt_required": {"type": "boolean", "description": "whether observation.prompt (the task instruction) "
                                                              "is required"},
        "groups": {"type": "object", "additionalProperties": {"type": "array", "items": integer},
                   "description": "action dimensions of each noise group"},
        "exploration": {"type": "object", "properties": {"method": {"type": "string"}, "sigma": {"type": "number"}},
                        "required": ["method"]},
        "action_mean": _array({"type": "number"}, d, d), "action_std": _array({"type": "number"}, d, d),
        "device": {"type": "string"},
    }  # fmt: skip
    return {"type": "object", "properties": props, "required": list(props)}


def _json_answer(description: str, schema: dict) -> dict:
    return {"description": description, "content": {JSON: {"schema": schema}}}


def operations(spec: PolicySpec, limits: Limits, *, auth: bool) -> dict[tuple[str, str], dict]:
    """(path, method) -> the operation's OpenAPI fields (request body, responses, security)."""
    guarded = {"401": UNAUTHORIZED} if auth else {}
    ops = {
        ("/act", "post"): act_operation(spec, limits),
        ("/transitions", "post"): transitions_operation(spec, limits),
        ("/v1/policy", "get"): {"responses": {
            "200": _json_answer("the served policy: shapes, action groups, exploration, version", policy_schema(spec)),
            "500": SERVER_ERROR}},
        ("/metrics", "get"): {"responses": {"200": {
            "description": "Prometheus metrics in the text exposition format",
            "content": {METRICS_TYPE: {"schema": {"type": "string"}}}}}},
        ("/healthz", "get"): {"security": [], "responses": {"200": _json_answer("the process answers", {
            "type": "object", "properties": {"status": {"const": "ok"}}, "required": ["status"]})}},
        ("/readyz", "get"): {"security": [], "responses": {"200": _json_answer(
            "weights loaded; 'degraded' (still serving) while Redis is unreachable or new weights were refused",
            {"type": "object", "properties": {
                "status": {"enum": ["ready", "degraded"]}, "version": {"type": "integer", "minimum": 0},
                "reasons": {"type": "array", "items": {"type": "string"}}},
             "required": ["status", "version", "reasons"]})}},
    }  # fmt: skip
    for op in ops.values():
        if auth and op.get("security") != []:
            op["responses"] = op["responses"] | guarded
    return ops


def finish(doc: dict, spec: PolicySpec, limits: Limits, *, auth: bool) -> dict:
    """Fill FastAPI's generated document `doc` with the contract; raises for a route it does not describe."""
    ops = operations(spec, limits, auth=auth)
    for path, methods in doc["paths"].items():
        for method, op in methods.items():
            extra = ops.get((path, method))
            if extra is None:
                raise AssertionError(f"{method.upper()} {path} has no description in services.inference.openapi")
            op.pop("responses", None)
            op.update(extra)
    missing = set(ops) - {(p, m) for p, ms in doc["paths"].items() for m in ms}
    if missing:
        raise AssertionError(f"described but not routed: {sorted(missing)}")
    reply = ActResult.openapi_schema(chunk_size=spec.chunk_size, action_dim=spec.action_dim,
                                     denoise_steps=spec.denoise_steps, form="openpi")  # fmt: skip
    doc.setdefault("components", {})["schemas"] = {
        "ErrorBody": ErrorBody.openapi_schema(),
        "OpenpiReply": reply | {"description": "the websocket's reply to one observation frame (msgpack-numpy)"},
    }
    if auth:
        doc["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
        doc["security"] = [{"bearer": []}]
    return doc


DESCRIPTION = """Noisy action chunks from a flow policy (POST /act) and chunk-transition ingest (POST /transitions).

Bodies are JSON or `application/msgpack` (the same fields; arrays may also travel as {{"dtype", "shape", "data"}} maps
of raw little-endian bytes); an answer is msgpack when the request was, or when `Accept` asks for it. A body may be at
most {max_body_bytes} bytes. Every refusal is an `ErrorBody` whose `field` names the offending field.

The same port serves openpi's websocket protocol at `/` (`openpi_client.WebsocketClientPolicy(host, port, api_key)`):
one msgpack metadata frame on connect (GET /v1/policy's description), then one reply (`OpenpiReply`) per observation
frame (`observation/state`, `observation/image`, `prompt`, optional `explore`, `seed`, or the nested `observation` of
/act), batched with the HTTP requests. A bad frame is answered with a text frame holding an `ErrorBody`."""
