"""OpenAPI descriptions of /act (request body and response) and /transitions (request body),
with examples shaped like the served policy.

The bodies are parsed by hand (JSON or msgpack, see `schema`), so FastAPI cannot derive their
schema; these JSON Schemas describe the JSON form, and the msgpack form carries the same fields
with arrays as {"dtype", "shape", "data"} maps. The /act response schema is the one
`structrl.api.ActResult` derives from its own fields.
"""

from __future__ import annotations

from services.inference.schema import MSGPACK, TRANSITION_OPTIONAL, TRANSITION_REQUIRED, PolicySpec
from structrl.api import ActResult


def _numbers(*dims: str) -> dict:
    schema: dict = {"type": "number"}
    for _ in dims:
        schema = {"type": "array", "items": schema}
    return schema | {"description": f"shape [{', '.join(dims)}]"}


def _observation(spec: PolicySpec, *, batched: bool) -> dict:
    lead = ("N",) if batched else ()
    props = {"state": _numbers(*lead, str(spec.obs_dim)), "instruction": {"type": "string"}}
    if spec.use_rgb:
        props["rgb"] = _numbers(*lead, str(spec.image_size), str(spec.image_size), "3")
    return {"type": "object", "properties": props, "required": ["state"], "additionalProperties": False}


def _body(schema: dict, example: dict) -> dict:
    return {
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": schema, "example": example},
                MSGPACK: {"schema": {"type": "string", "format": "binary"}},
            },
        }
    }


def act_openapi(spec: PolicySpec) -> dict:
    schema = {
        "type": "object",
        "properties": {
            "observation": _observation(spec, batched=False),
            "explore": {"type": "boolean", "default": True, "description": "false: the noise-free chunk"},
            "seed": {"type": "integer", "minimum": 0, "description": "reproducible x1 and noise for this request"},
            "request_id": {"type": "string", "description": "echoed back"},
        },
        "required": ["observation"],
        "additionalProperties": False,
    }
    example = {"observation": {"state": [0.0] * spec.obs_dim}, "explore": True, "seed": 7}
    answer = ActResult.openapi_schema(chunk_size=spec.chunk_size, action_dim=spec.action_dim,
                                      denoise_steps=spec.denoise_steps)  # fmt: skip
    responses = {"200": {"description": "the chunk and what the learner needs to score it later", "content": {
        "application/json": {"schema": answer}, MSGPACK: {"schema": {"type": "string", "format": "binary"}}}}}
    return _body(schema, example) | {"responses": responses}


def transitions_openapi(spec: PolicySpec) -> dict:
    c, d = str(spec.chunk_size), str(spec.action_dim)
    props = {
        "observation": _observation(spec, batched=True),
        "next_observation": _observation(spec, batched=True),
        "action": _numbers("N", c, d) | {"description": "executed chunks [N, C, D] in env units"},
        "rewards": _numbers("N", c) | {"description": "per-step rewards, 0 after the executed steps"},
        "done": {"type": "array", "items": {"type": "boolean"}},
        "steps": {"type": "array", "items": {"type": "integer"}, "description": f"executed steps, 1..{c}"},
        "truncated": {"type": "array", "items": {"type": "boolean"}},
        "latent": _numbers("N", c, d) | {"description": "the replay latent /act returned"},
        "latent_index": {"type": "array", "items": {"type": "integer"}},
        "intervention": {"type": "array", "items": {"type": "boolean"}, "description": "a human's chunk"},
        "demo": {"type": "array", "items": {"type": "boolean"}, "description": "also keep in the demo buffer"},
        "policy_version": {"type": "array", "items": {"type": "integer"}, "description": "-1: none"},
        "transition_id": {"type": "array", "items": {"type": "string"}, "description": "idempotency keys"},
    }
    assert set(props) == set(TRANSITION_REQUIRED) | set(TRANSITION_OPTIONAL)
    schema = {"type": "object", "properties": props, "required": list(TRANSITION_REQUIRED),
              "additionalProperties": False}  # fmt: skip
    zeros = [[0.0] * spec.action_dim] * spec.chunk_size
    example = {
        "observation": {"state": [[0.0] * spec.obs_dim]},
        "next_observation": {"state": [[0.0] * spec.obs_dim]},
        "action": [zeros], "rewards": [[0.0] * spec.chunk_size], "done": [False],
        "policy_version": [1], "transition_id": ["episode-3/chunk-0"],
    }  # fmt: skip
    return _body(schema, example)
