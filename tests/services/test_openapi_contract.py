"""The server's OpenAPI document is a contract it keeps: schemathesis, with every check, against
the real server (uvicorn on loopback, a real Redis, the bearer token set), and the document's
examples and the websocket's reply schema against what the server sends.

Two things the test supplies that a JSON Schema cannot carry: the msgpack media type's encoding
(the same fields, packed by msgpack; answers decoded by `structrl.wire`), and the rule that every
column of a /transitions body has the same N rows, which a hook restores in each generated body
by repeating rows (a repeated row is as valid, or as invalid, as the original).
"""

from __future__ import annotations

import collections
import json

import jsonschema
import msgpack
import numpy as np
import pytest
import schemathesis
import test_inference
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from schemathesis.engine import events, from_schema
from test_inference import S, _metrics, served

from structrl.wire import jsonable, unpackb

checkpoint = test_inference.checkpoint  # the fixture: a random policy with PushCube-v1's shapes
# openpi-client 0.1.2 connects without a context manager, which websockets >= 14 deprecates
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
TOKEN = "contract-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
MAX_TRANSITIONS = 16  # keeps a body of N rows small enough to generate quickly and far below the byte limit
OPERATIONS = {"POST /act", "POST /transitions", "GET /v1/policy", "GET /healthz", "GET /readyz", "GET /metrics"}


def _fits_msgpack(value):
    """msgpack has no integers past 64 bits: such a number travels as a float (or, past floats, a string)."""
    if isinstance(value, dict):
        return {k: _fits_msgpack(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_fits_msgpack(v) for v in value]
    if isinstance(value, int) and not isinstance(value, bool) and not -(2**63) <= value < 2**64:
        try:
            return float(value)
        except OverflowError:
            return str(value)
    return value


def _register_msgpack() -> None:
    @schemathesis.serializer("application/msgpack")
    def pack(ctx, value) -> bytes:
        return msgpack.packb(_fits_msgpack(value), use_bin_type=True)

    @schemathesis.deserializer("application/msgpack")
    def unpack(ctx, response):
        return jsonable(unpackb(response.content))


def _same_rows(ctx, case):
    """Give every column of a /transitions body the same number of rows (the longest column's)."""
    if case.operation.label != "POST /transitions" or not isinstance(case.body, dict):
        return case
    nested = ("observation", "next_observation")
    # copies: generated bodies share their nested maps, and an edit in place would reach other cases
    body = {k: dict(v) if k in nested and isinstance(v, dict) else v for k, v in case.body.items()}
    columns = [(v, name) for k, v in body.items() if k in nested and isinstance(v, dict)
               for name, rows in v.items() if isinstance(rows, list) and rows]  # fmt: skip
    columns += [(body, k) for k, v in body.items() if k not in nested and isinstance(v, list) and v]
    if columns:
        n = max(len(d[k]) for d, k in columns)
        for d, k in columns:
            d[k] = (d[k] * -(-n // len(d[k])))[:n]
    case.body = body
    return case


def test_schemathesis_finds_no_failure_in_a_thousand_cases_with_every_check(checkpoint, redis_url, redis_client):
    _register_msgpack()
    config = schemathesis.Config.from_dict({
        "headers": AUTH, "seed": 17, "checks": {"enabled": True},
        "generation": {"deterministic": True, "max-examples": 50},
    })  # fmt: skip
    cases: collections.Counter = collections.Counter()
    media: collections.Counter = collections.Counter()
    checks: set[str] = set()
    failures, errors = [], []
    with served(redis_url, token=TOKEN, checkpoint=checkpoint, max_transitions=MAX_TRANSITIONS) as url:
        schema = schemathesis.openapi.from_url(url + "/openapi.json", config=config, headers=AUTH)
        schema.hook("map_case")(_same_rows)
        for event in from_schema(schema).execute():
            if isinstance(event, events.ScenarioFinished):
                recorder = event.recorder
                cases[recorder.label] += len(recorder.cases)
                media.update(node.value.media_type for node in recorder.cases.values())
                for case_id, results in recorder.checks.items():
                    for check in results:
                        checks.add(check.name)
                        if check.failure_info is not None:
                            request = recorder.interactions[case_id].request
                            failures.append(f"{recorder.label} {check.name}: {check.failure_info.failure.title}\n"
                                            f"  {str(request.body)[:400]}")  # fmt: skip
            elif isinstance(event, events.NonFatalError | events.FatalError):
                errors.append(str(getattr(event, "value", None) or getattr(event, "exception", None)))
        served_counts = _metrics(url, TOKEN)
    assert not errors, errors
    assert not failures, "\n".join(failures[:10])
    assert sum(cases.values()) >= 1000, cases
    assert set(cases) == OPERATIONS and all(cases[op] > 0 for op in OPERATIONS), cases
    assert media["application/json"] > 0 and media["application/msgpack"] > 0, media
    assert len(checks) >= 14, sorted(checks)  # every built-in check that applies to these operations
    assert not any(k.startswith("structrl_inference_requests_total") and "status=5" in k for k in served_counts)
    # and the cases reached the server: accepted ones and refused ones on both body operations
    for endpoint in ("/act", "/transitions"):
        assert served_counts[f"structrl_inference_requests_total{{endpoint={endpoint},status=200}}"] > 50
        assert served_counts[f"structrl_inference_requests_total{{endpoint={endpoint},status=422}}"] > 50


def _examples(node, schema=None):
    """(example, the schema beside it) for every `example` in the document."""
    if isinstance(node, dict):
        if "example" in node and "schema" in node:
            yield node["example"], node["schema"]
        for value in node.values():
            yield from _examples(value)
    elif isinstance(node, list):
        for value in node:
            yield from _examples(value)


def test_the_documents_examples_validate_and_the_server_accepts_them(checkpoint, redis_url, redis_client):
    import httpx

    with served(redis_url, token=TOKEN, checkpoint=checkpoint, max_transitions=MAX_TRANSITIONS) as url:
        doc = httpx.get(url + "/openapi.json", headers=AUTH).json()
        found = list(_examples(doc["paths"]))
        for path in ("/act", "/transitions"):
            example = doc["paths"][path]["post"]["requestBody"]["content"]["application/json"]["example"]
            assert httpx.post(url + path, json=example, headers=AUTH).status_code == 200, path
        # the websocket's reply and metadata, against the document's OpenpiReply and /v1/policy schemas
        policy = WebsocketClientPolicy(*url.removeprefix("http://").split(":"), api_key=TOKEN)
        reply = policy.infer({"observation/state": np.zeros(S, np.float32)})
        second = policy.infer({"observation/state": np.zeros((2, S), np.float32), "explore": False})
        meta = policy.get_server_metadata()
    jsonschema.Draft202012Validator.check_schema(doc["components"]["schemas"]["OpenpiReply"])
    assert len(found) == 2
    for example, schema in found:
        jsonschema.validate(example, schema)
    openpi = doc["components"]["schemas"]["OpenpiReply"]
    for answer in (reply, second):
        jsonschema.validate(jsonable(answer), openpi)
    assert set(reply) == set(openpi["properties"]) - {"request_id", "target", "chain"}
    assert "prev_total_ms" in second["server_timing"]
    policy_schema = doc["paths"]["/v1/policy"]["get"]["responses"]["200"]["content"]["application/json"]["schema"]
    jsonschema.validate(json.loads(json.dumps(meta)), policy_schema)
    # the contract states the server's limits and the served shapes
    act = doc["paths"]["/act"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    single, batch = act["properties"]["observation"]["properties"]["state"]["oneOf"]
    assert (single["minItems"], single["maxItems"]) == (S, S) and batch["maxItems"] == 64
    assert doc["paths"]["/metrics"]["get"]["responses"]["200"]["content"].keys() == {"text/plain"}
    assert doc["security"] == [{"bearer": []}] and doc["paths"]["/healthz"]["get"]["security"] == []
