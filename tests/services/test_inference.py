"""The inference server against a real uvicorn on loopback and a real Redis.

Reference for every chunk: the same agent run in-process with a generator seeded like the
request (`Agent.act(obs, generator=manual_seed(seed))`); batching, hot-swaps and the wire format
must not change a single value beyond float rounding.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
import time
from contextlib import contextmanager

import httpx
import msgpack
import numpy as np
import pytest
import torch
import uvicorn
from prometheus_client.parser import text_string_to_metric_families

from services.inference.server import ServeConfig, build_app
from services.store import ReplayBuffer, WeightStore, connect, local_redis_server
from services.store.local_redis import free_port
from structrl.agent import Agent, ExplorationSpec
from structrl.client import AsyncPolicyClient, PolicyClient, PolicyServerError
from structrl.data.normalize import NormStats
from structrl.wire import jsonable, packb

S, C, D = 25, 5, 7
CAPACITY = 1000


@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint) -> str:
    """A random (untrained) policy with PushCube-v1's shapes and non-trivial normalisation."""
    rng = np.random.default_rng(0)
    stats = NormStats(rng.normal(size=S), rng.uniform(0.5, 2, S), rng.normal(size=D) * 0.1, rng.uniform(0.5, 2, D))
    return tiny_checkpoint("PushCube-v1", state_dim=S, action_dim=D, chunk_size=C, stats=stats, name="ckpt")


@contextmanager
def live(app):
    """`app` served by uvicorn on a free loopback port (in a thread); yields its URL."""
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(20)


def _cfg(**kw) -> ServeConfig:
    return ServeConfig(**{"replay": "t", "replay_capacity": CAPACITY, **kw})


@contextmanager
def served(redis_url: str, token: str | None = None, **kw):
    with live(build_app(_cfg(**kw), redis_url=redis_url, api_token=token)) as url:
        yield url


def reference(agent: Agent, state: np.ndarray, seed: int, *, explore: bool = True):
    chunk, sampled = agent.act({"state": state[None].astype(np.float32)},
                               generator=torch.Generator().manual_seed(seed), explore=explore)  # fmt: skip
    return chunk[0], sampled


def _obs(rng, n=None):
    return rng.normal(size=(S,) if n is None else (n, S)).astype(np.float32)


def _metrics(url: str, token: str | None = None) -> dict[str, float]:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    text = httpx.get(f"{url}/metrics", headers=headers).text
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            key = s.name + ("{" + ",".join(f"{k}={v}" for k, v in sorted(s.labels.items())) + "}" if s.labels else "")
            out[key] = s.value
    return out


# ---------------------------------------------------------------------------- /act
def test_act_shapes_seeds_and_wire_formats_match_the_in_process_policy(checkpoint, redis_url, redis_client):
    agent = Agent.from_checkpoint(checkpoint).eval()
    rng = np.random.default_rng(1)
    state = _obs(rng)
    with served(redis_url, checkpoint=checkpoint) as url:
        mp, js = PolicyClient(url), PolicyClient(url, wire="json")
        a = mp.act(state, seed=11)
        assert a.action.shape == a.clean_action.shape == a.latent.shape == (C, D)
        assert isinstance(a.log_prob, float) and a.policy_version == 0 and a.latent_index == 3  # T=4, n=1
        assert set(a.server_timing) >= {"queue_ms", "model_ms", "total_ms", "batch_rows"}
        want, sampled = reference(agent, state, 11)
        np.testing.assert_allclose(a.action, want, atol=1e-5)
        np.testing.assert_allclose(a.latent, sampled.latent[0].numpy(), atol=1e-5)
        assert a.log_prob == pytest.approx(float(sampled.log_prob[0]), rel=1e-4)
        # the same seed again, and through JSON: identical
        np.testing.assert_array_equal(mp.act(state, seed=11).action, a.action)
        np.testing.assert_array_equal(js.act(state, seed=11).action, a.action)
        assert not np.array_equal(mp.act(state, seed=12).action, a.action)
        # a client-side batch: each row is one draw of a batch of B from the seed
        batch = _obs(rng, 3)
        b = mp.act(batch, seed=5)
        assert b.action.shape == (3, C, D) and b.log_prob.shape == (3,) and b.latent_index.shape == (3,)
        chunk, _ = agent.act({"state": batch}, generator=torch.Generator().manual_seed(5))
        np.testing.assert_allclose(b.action, chunk, atol=1e-5)


def test_explore_adds_noise_to_the_clean_chunk_and_deterministic_does_not(checkpoint, redis_url, redis_client):
    state = _obs(np.random.default_rng(2))
    with served(redis_url, checkpoint=checkpoint) as url:
        c = PolicyClient(url)
        noisy, clean = c.act(state, seed=3, explore=True), c.act(state, seed=3, explore=False)
    np.testing.assert_array_equal(clean.action, clean.clean_action)
    assert not np.allclose(noisy.action, noisy.clean_action)
    np.testing.assert_allclose(noisy.clean_action, clean.clean_action, atol=1e-6)  # same x1, same ODE
    agent = Agent.from_checkpoint(checkpoint).eval()
    np.testing.assert_allclose(clean.action, reference(agent, state, 3, explore=False)[0], atol=1e-5)


def test_concurrent_clients_are_batched_and_each_gets_its_solo_result(checkpoint, redis_url, redis_client):
    agent = Agent.from_checkpoint(checkpoint).eval()
    rng = np.random.default_rng(3)
    states = _obs(rng, 32)
    per_client = 4

    async def client_loop(url, i):
        async with AsyncPolicyClient(url) as c:
            return [await c.act(states[i], seed=1000 * i + k) for k in range(per_client)]

    async def main(url):
        return await asyncio.gather(*(client_loop(url, i) for i in range(32)))

    with served(redis_url, checkpoint=checkpoint, max_wait_ms=2.0) as url:
        results = asyncio.run(main(url))
        m = _metrics(url)
    requests = 32 * per_client
    calls = m["structrl_inference_model_calls_total"]
    assert m["structrl_inference_requests_total{endpoint=/act,status=200}"] == requests
    assert calls < requests / 2, f"{calls} model calls for {requests} concurrent requests"
    assert m["structrl_inference_batch_rows_count"] == calls
    assert max(r.server_timing["batch_rows"] for rs in results for r in rs) > 1
    for i, rs in enumerate(results):
        for k, r in enumerate(rs):
            np.testing.assert_allclose(r.action, reference(agent, states[i], 1000 * i + k)[0], atol=1e-5)


def test_hot_swap_under_load_fails_no_request_and_never_mixes_versions(checkpoint, redis_url, redis_client):
    store = WeightStore(redis_client, "swap")
    base = Agent.from_checkpoint(checkpoint)
    config = base.config_dict()
    gen = torch.Generator().manual_seed(0)
    published = {}
    for v in range(1, 7):
        published[v] = {k: t + 0.05 * torch.randn(t.shape, generator=gen) if t.is_floating_point() else t
                        for k, t in base.tensors().items()}  # fmt: skip
    store.publish(published[1], config=config, version=1)
    states = _obs(np.random.default_rng(4), 8)
    log: list[list[tuple[int, int, np.ndarray]]] = [[] for _ in range(8)]
    done = threading.Event()

    async def client_loop(url, i):
        async with AsyncPolicyClient(url, retries=0) as c:
            k = 0
            while not done.is_set():
                r = await c.act(states[i], seed=100 * i + k)
                log[i].append((100 * i + k, r.policy_version, r.action))
                k += 1

    def publisher():
        deadline = time.monotonic() + 30
        while not all(log) and time.monotonic() < deadline:  # every client served by version 1 first
            time.sleep(0.05)
        for v in range(2, 7):
            time.sleep(0.3)
            store.publish(published[v], config=config, version=v)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not any(e[1] == 6 for entries in log for e in entries[-3:]):
            time.sleep(0.05)
        time.sleep(0.2)
        done.set()

    async def main(url):
        await asyncio.gather(*(client_loop(url, i) for i in range(8)))

    with served(redis_url, run="swap", poll_s=0.2) as url:
        t = threading.Thread(target=publisher)
        t.start()
        asyncio.run(main(url))  # any failed request raises here
        t.join()
        m = _metrics(url)
    assert m["structrl_inference_weight_swaps_total"] == 5
    seen = {v for entries in log for _, v, _ in entries}
    assert seen >= {1, 6}
    agents = {}
    for i, entries in enumerate(log):
        versions = [v for _, v, _ in entries]
        assert versions == sorted(versions), f"client {i} saw versions go back: {versions}"
        for seed, v, action in entries[:: max(1, len(entries) // 10)] + entries[-1:]:
            if v not in agents:
                agents[v] = Agent.from_config(config).eval()
                agents[v].load_tensors(published[v])
            np.testing.assert_allclose(action, reference(agents[v], states[i], seed)[0], atol=1e-5)


# ---------------------------------------------------------------------------- /transitions
def _transitions(rng, n=3, **overrides) -> dict:
    batch = {
        "observation": {"state": _obs(rng, n)},
        "next_observation": {"state": _obs(rng, n)},
        "action": rng.normal(size=(n, C, D)).astype(np.float32),
        "rewards": rng.normal(size=(n, C)).astype(np.float32),
        "done": np.zeros(n, bool),
        "latent": rng.normal(size=(n, C, D)).astype(np.float32),
        "latent_index": np.full(n, 3),
        "policy_version": np.zeros(n, np.int64),
        "transition_id": [f"ep0/{i}" for i in range(n)],
    }
    batch.update(overrides)
    return batch


def test_transitions_are_stored_intact_idempotently_and_interventions_reach_the_demo_buffer(
    checkpoint, redis_url, redis_client
):
    rng = np.random.default_rng(5)
    batch = _transitions(rng, 4, intervention=np.array([False, True, False, True]), steps=np.array([5, 5, 2, 5]))
    with served(redis_url, checkpoint=checkpoint) as url:
        c = PolicyClient(url)
        assert c.send_transitions(batch)["accepted"] == 4
        again = c.send_transitions(batch)  # a client retry after a lost reply
        assert again["accepted"] == 0 and again["duplicates"] == 4
        json_reply = PolicyClient(url, wire="json").send_transitions(_transitions(rng, 2, transition_id=["j0", "j1"]))
        assert json_reply["accepted"] == 2
    online = ReplayBuffer(redis_client, "t-online", capacity=CAPACITY)
    demo = ReplayBuffer(redis_client, "t-demo", capacity=CAPACITY)
    assert online.size() == 6 and demo.size() == 2
    sample = online.sample(64, np.random.default_rng(0))
    for j in range(64):
        rows = np.flatnonzero((batch["observation"]["state"] == sample["obs_state"][j]).all(axis=1))
        if not len(rows):
            continue  # one of the JSON batch's rows
        i = rows[0]
        np.testing.assert_array_equal(sample["next_obs_state"][j], batch["next_observation"]["state"][i])
        np.testing.assert_array_equal(sample["action"][j], batch["action"][i])
        np.testing.assert_array_equal(sample["rewards"][j], batch["rewards"][i])
        np.testing.assert_array_equal(sample["latent"][j], batch["latent"][i])
        assert sample["steps"][j] == batch["steps"][i] and sample["intervention"][j] == batch["intervention"][i]
        assert sample["has_latent"][j] and sample["policy_version"][j] == 0
    assert demo.sample(8, np.random.default_rng(0))["intervention"].all()


def _post(url, body, *, kind="json", path="/transitions"):
    if kind == "json":  # json.dumps writes NaN / Infinity tokens, which a JSON parser may accept
        return httpx.post(url + path, content=json.dumps(body), headers={"Content-Type": "application/json"})
    media = {"msgpack": "application/msgpack", "raw-json": "application/json", "text": "text/plain"}[kind]
    return httpx.post(
        url + path,
        content=body,
        headers={
            "Content-Type": media,
        },
    )


BAD_TRANSITIONS = [
    ("missing action", lambda b: {k: v for k, v in b.items() if k != "action"}, 422, "action"),
    ("unknown field", lambda b: {**b, "bonus": 1}, 422, "bonus"),
    ("action shape", lambda b: {**b, "action": np.zeros((3, C, D - 1), np.float32)}, 422, "action"),
    (
        "NaN reward in the last row",
        lambda b: {**b, "rewards": np.where(np.arange(3)[:, None] == 2, np.nan, 0.0)},
        422,
        "rewards",
    ),
    (
        "Inf in next state",
        lambda b: {**b, "next_observation": {"state": np.full((3, S), np.inf, np.float32)}},
        422,
        "next_observation.state",
    ),
    (
        "rows differ",
        lambda b: {**b, "next_observation": {"state": np.zeros((2, S), np.float32)}},
        422,
        "next_observation.state",
    ),
    ("integer actions", lambda b: {**b, "action": np.zeros((3, C, D), np.int32)}, 422, "action"),
    ("float done", lambda b: {**b, "done": np.zeros(3, np.float32)}, 422, "done"),
    ("ids count", lambda b: {**b, "transition_id": ["a"]}, 422, "transition_id"),
    ("empty id", lambda b: {**b, "transition_id": ["a", "", "c"]}, 422, "transition_id[1]"),
    # well-formed, but citing a version the server cannot vouch for: a conflict with its state
    ("unknown version", lambda b: {**b, "policy_version": np.array([0, 0, 99])}, 409, "policy_version"),
    ("latent without index", lambda b: {k: v for k, v in b.items() if k != "latent_index"}, 422, "latent_index"),
    ("steps out of range", lambda b: {**b, "steps": np.array([0, 5, 5])}, 422, "steps"),
    ("state is a string", lambda b: {**b, "observation": {"state": "zeros"}}, 422, "observation.state"),
    ("observation not a map", lambda b: {**b, "observation": [1, 2]}, 422, "observation"),
]


@pytest.mark.parametrize("kind", ["json", "msgpack"])
def test_every_bad_transition_gets_a_4xx_naming_the_field_and_writes_nothing(kind, checkpoint, redis_url, redis_client):
    rng = np.random.default_rng(6)
    with served(redis_url, checkpoint=checkpoint, max_body_bytes=200_000) as url:
        for name, mutate, status, field in BAD_TRANSITIONS:
            if kind == "json" and name == "integer actions":
                continue  # JSON numbers carry no dtype: 0 is a valid float there
            body = mutate(_transitions(rng))
            r = _post(url, jsonable(body) if kind == "json" else packb(body), kind=kind)
            assert r.status_code == status, (name, r.text)
            assert r.json()["field"] == field, (name, r.json())
            assert field in r.json()["detail"]
        big = _transitions(rng, 3, observation={"state": np.zeros((3000, S), np.float32)})
        assert _post(url, packb(big), kind="msgpack").status_code == 413
        assert _post(url, b"\x93\x01", kind="msgpack").status_code == 400  # truncated msgpack
        assert (
            httpx.post(url + "/transitions", content=b"{", headers={"Content-Type": "application/json"}).status_code
            == 400
        )
        assert (
            httpx.post(url + "/transitions", content=b"a=1", headers={"Content-Type": "text/plain"}).status_code == 415
        )
        m = _metrics(url)
    assert m["structrl_inference_transitions_rejected_total{reason=invalid}"] >= len(BAD_TRANSITIONS) - 1
    assert m["structrl_inference_transitions_rejected_total{reason=unknown_version}"] == 3
    assert not any(k.startswith(b"structrl:replay:") and k.endswith(b":inserts") for k in redis_client.scan_iter())


BAD_ACTS = [
    ("missing observation", {"explore": True}, 422, "observation"),
    ("unknown field", {"observation": {"state": [0.0] * S}, "temperature": 1}, 422, "temperature"),
    ("unknown observation field", {"observation": {"state": [0.0] * S, "depth": [1]}}, 422, "observation.depth"),
    ("short state", {"observation": {"state": [0.0] * (S - 1)}}, 422, "observation.state"),
    ("NaN", {"observation": {"state": [float("nan")] * S}}, 422, "observation.state"),
    ("booleans", {"observation": {"state": [True] * S}}, 422, "observation.state"),
    ("ragged", {"observation": {"state": [[0.0] * S, [0.0]]}}, 422, "observation.state"),
    ("explore not a bool", {"observation": {"state": [0.0] * S}, "explore": "yes"}, 422, "explore"),
    ("negative seed", {"observation": {"state": [0.0] * S}, "seed": -3}, 422, "seed"),
    ("float seed", {"observation": {"state": [0.0] * S}, "seed": 1.5}, 422, "seed"),
    ("images for a state policy", {"observation": {"state": [0.0] * S, "rgb": [[[0, 0, 0]]]}}, 422, "observation.rgb"),
    ("too many rows", {"observation": {"state": [[0.0] * S] * 65}}, 422, "observation.state"),
    ("request_id not a string", {"observation": {"state": [0.0] * S}, "request_id": 2**70}, 422, "request_id"),
]


def test_every_bad_act_gets_a_4xx_naming_the_field(checkpoint, redis_url, redis_client):
    with served(redis_url, checkpoint=checkpoint, max_body_bytes=100_000) as url:
        for name, body, status, field in BAD_ACTS:
            r = _post(url, body, path="/act")
            assert r.status_code == status, (name, r.text)
            assert r.json()["field"] == field, (name, r.json())
        inf = packb({"observation": {"state": np.full(S, np.inf, np.float32)}})
        assert _post(url, inf, kind="msgpack", path="/act").json()["field"] == "observation.state"
        ints = packb({"observation": {"state": np.zeros(S, np.int64)}})
        assert _post(url, ints, kind="msgpack", path="/act").status_code == 422
        bad_buffer = msgpack.packb({"observation": {"state": {"dtype": "float32", "shape": [S], "data": b"\0" * 7}}})
        assert _post(url, bad_buffer, kind="msgpack", path="/act").status_code == 400
        odd_dtype = msgpack.packb({"observation": {"state": {"dtype": "object", "shape": [1], "data": b"\0" * 8}}})
        assert _post(url, odd_dtype, kind="msgpack", path="/act").status_code == 400
        assert _post(url, b"\xc1", kind="msgpack", path="/act").status_code == 400
        assert (
            httpx.post(url + "/act", content=b"[1, 2]", headers={"Content-Type": "application/json"}).status_code == 400
        )
        assert _post(url, b"[" * 60_000, kind="raw-json", path="/act").status_code == 400  # nesting
        huge = {"observation": {"state": [0.0] * 50_000}}
        assert httpx.post(url + "/act", json=huge).status_code == 413
        assert httpx.get(url + "/nowhere").status_code == 404
        m = _metrics(url)
    assert not any(k.startswith("structrl_inference_requests_total") and "status=5" in k for k in m)


def test_auth_is_required_on_every_endpoint_but_the_probes(checkpoint, redis_url, redis_client):
    state = [0.0] * S
    with served(redis_url, token="s3cret", checkpoint=checkpoint) as url:
        for path in ("/healthz", "/readyz"):
            assert httpx.get(url + path).status_code == 200
        guarded = [("POST", "/act", {"observation": {"state": state}}), ("GET", "/v1/policy", None),
                   ("GET", "/metrics", None), ("POST", "/transitions", {}), ("GET", "/openapi.json", None)]  # fmt: skip
        for method, path, body in guarded:
            for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "s3cret"}):
                r = httpx.request(method, url + path, json=body, headers=headers)
                assert r.status_code == 401, (path, headers, r.status_code)
                assert r.headers["WWW-Authenticate"] == "Bearer"
        assert PolicyClient(url, token="s3cret").act(np.zeros(S)).action.shape == (C, D)
        with pytest.raises(PolicyServerError) as e:
            PolicyClient(url, token="nope").act(np.zeros(S))
        assert e.value.status == 401
        assert _metrics(url, "s3cret")["structrl_inference_requests_total{endpoint=/act,status=401}"] == 4


def test_metrics_parse_and_policy_metadata_and_openapi_describe_the_policy(checkpoint, redis_url, redis_client):
    with served(redis_url, checkpoint=checkpoint) as url:
        c = PolicyClient(url)
        c.act(np.zeros(S))
        answer = httpx.post(url + "/act", json={"observation": {"state": [0.0] * S}, "request_id": "r"}).json()
        c.send_transitions(_transitions(np.random.default_rng(7), 2))
        info = c.policy()
        spec = httpx.get(url + "/openapi.json").json()
        m = _metrics(url)
    assert info["chunk_size"] == C and info["action_dim"] == D and info["obs_dim"] == S and info["version"] == 0
    assert info["groups"] == {"pos": [0, 1, 2], "rot": [3, 4, 5], "grip": [6]}
    assert info["exploration"]["method"] == "structrl"
    body = spec["paths"]["/act"]["post"]["requestBody"]["content"]
    # the /act answer as served is the one the OpenAPI text describes: every field, nothing else
    response = spec["paths"]["/act"]["post"]["responses"]["200"]["content"]["application/json"]["schema"]
    assert set(answer) <= set(response["properties"]) and set(response["required"]) <= set(answer)
    assert set(response["properties"]) - set(answer) == {"target", "chain"}  # in-chain methods only
    assert len(body["application/json"]["example"]["observation"]["state"]) == S and "application/msgpack" in body
    assert "transition_id" in spec["paths"]["/transitions"]["post"]["requestBody"]["content"]["application/json"][
        "schema"]["properties"]  # fmt: skip
    names = ("structrl_inference_request_seconds_count{endpoint=/act}", "structrl_inference_queue_wait_seconds_count",
             "structrl_inference_model_seconds_count", "structrl_inference_policy_version",
             "structrl_inference_transitions_accepted_total{buffer=online}")  # fmt: skip
    for name in names:
        assert name in m, name
    assert m["structrl_inference_transitions_accepted_total{buffer=online}"] == 2


def _served_noise(url: str, rows: int = 64) -> tuple[dict, float]:
    """(the exploration /v1/policy reports, the std of the noise one exploring /act batch carries
    in the policy's action space: (action - clean) / act_std)."""
    c = PolicyClient(url)
    info = c.policy()
    out = c.act(_obs(np.random.default_rng(5), rows), seed=0)
    return info["exploration"], float(((out.action - out.clean_action) / np.asarray(info["action_std"])).std())


def test_serve_without_a_method_explores_at_the_checkpoints_default_and_a_trained_agent_at_its_own(
    checkpoint, tiny_checkpoint, redis_url, redis_client, tmp_path
):
    """No --method: structrl at `default_sigma` of the checkpoint's action statistics (0.05 in
    controller units, 0.2 z-scored), in what /v1/policy reports and in the noise /act adds; an agent
    checkpoint keeps the exploration it saved (for the saved method also with --method), its noise
    head included."""
    units = tiny_checkpoint("PushCube-v1", state_dim=S, action_dim=D, chunk_size=C, name="units")  # identity stats
    for path, sigma in ((units, 0.05), (checkpoint, 0.2)):
        with served(redis_url, checkpoint=path) as url:
            exploration, noise = _served_noise(url)
        assert (exploration["method"], exploration["sigma"]) == ("structrl", sigma)
        assert abs(noise / sigma - 1) < 0.1, (path, noise)  # the structured head starts at sigma_base
    trained = Agent.from_checkpoint(units, ExplorationSpec("gaussian", 0.3, (("learn_gaussian_sigma", True),)))
    with torch.no_grad():
        trained.scheme.noise.log_sigma.fill_(np.log(0.15))  # a trained head, away from the spec's 0.3
    agent_ckpt = str(trained.save(tmp_path / "agent", step=3))
    for kw in ({}, {"method": "gaussian"}):
        with served(redis_url, checkpoint=agent_ckpt, **kw) as url:
            exploration, noise = _served_noise(url)
        assert ExplorationSpec.from_dict(exploration) == trained.exploration
        assert abs(noise / 0.15 - 1) < 0.1, (kw, noise)  # the saved head, not a fresh one at 0.3
    with served(redis_url, checkpoint=agent_ckpt, method="structrl") as url:
        exploration, noise = _served_noise(url)
    assert (exploration["method"], exploration["sigma"]) == ("structrl", 0.05) and abs(noise / 0.05 - 1) < 0.1


# ---------------------------------------------------------------------------- faults
def test_redis_outage_keeps_serving_last_weights_reports_degraded_and_recovers(checkpoint, tmp_path):
    port = free_port()
    data = tmp_path / "redis"
    base = Agent.from_checkpoint(checkpoint)
    rng = np.random.default_rng(8)

    def wait_for(predicate, what, timeout=20.0):
        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, what
            time.sleep(0.05)

    with local_redis_server(port=port, data_dir=data, persistent=True) as url:
        WeightStore(connect(url), "outage").publish(base.tensors(), config=base.config_dict(), version=1)
        app = build_app(_cfg(run="outage", poll_s=0.2), redis_url=url)
        stack = live(app)
        server_url = stack.__enter__()
        c = PolicyClient(server_url, retries=0)
        assert c.send_transitions(_transitions(rng, 3, policy_version=np.ones(3, np.int64)))["accepted"] == 3
    try:
        # Redis is down: /act still answers with version 1, /readyz says degraded, ingest is 503
        wait_for(lambda: c.ready()["status"] == "degraded", "readyz never reported degraded")
        assert c.act(np.zeros(S)).policy_version == 1
        with pytest.raises(PolicyServerError) as e:
            c.send_transitions(_transitions(rng, 2, transition_id=["late0", "late1"], policy_version=np.ones(2, int)))
        assert e.value.status == 503
        with local_redis_server(port=port, data_dir=data, persistent=True) as url:
            wait_for(lambda: c.ready()["status"] == "ready", "readyz never recovered")
            # the acknowledged transitions survived; the rejected ones are accepted on retry
            assert ReplayBuffer(connect(url), "t-online", capacity=CAPACITY).size() == 3
            late = _transitions(rng, 2, transition_id=["late0", "late1"], policy_version=np.ones(2, int))
            assert c.send_transitions(late)["accepted"] == 2
            WeightStore(connect(url), "outage").publish(base.tensors(), config=base.config_dict(), version=2)
            wait_for(lambda: c.act(np.zeros(S)).policy_version == 2, "the server never swapped to version 2")
    finally:
        stack.__exit__(None, None, None)


def test_weights_of_another_architecture_are_refused_and_the_old_ones_kept(checkpoint, redis_url, redis_client):
    base = Agent.from_checkpoint(checkpoint)
    store = WeightStore(redis_client, "arch")
    store.publish(base.tensors(), config=base.config_dict(), version=1)
    other = base.config_dict()
    other["model"] = {**other["model"], "width": 64}
    wider = Agent.from_config(other)
    with served(redis_url, run="arch", poll_s=0.2) as url:
        c = PolicyClient(url)
        store.publish(wider.tensors(), config=other, version=2)
        deadline = time.monotonic() + 10
        while not c.ready()["reasons"] and time.monotonic() < deadline:
            time.sleep(0.05)
        ready = c.ready()
        assert ready["status"] == "degraded" and "architecture" in ready["reasons"][0]
        assert c.act(np.zeros(S)).policy_version == 1


# ---------------------------------------------------------------------------- client + ManiSkill
def test_the_client_imports_without_torch_ray_or_maniskill():
    code = ("import sys, structrl.client; heavy = {'torch', 'ray', 'mani_skill', 'sapien', 'fastapi'} & "
            "set(sys.modules); print(sorted(heavy)); sys.exit(1 if heavy else 0)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr


def test_client_retries_a_server_that_is_not_up_yet_and_gives_up_with_the_transport_error():
    c = PolicyClient(f"http://127.0.0.1:{free_port()}", retries=2, backoff=0.01, timeout=1.0)
    t0 = time.monotonic()
    with pytest.raises(httpx.TransportError):
        c.act(np.zeros(S))
    assert time.monotonic() - t0 >= 0.03  # backoff 0.01 + 0.02 between the three attempts


def test_maniskill_episodes_through_the_client_match_the_in_process_policy(sft_checkpoint, redis_url, redis_client):
    from services.client_demo import ClientDemoConfig, run_client_demo
    from structrl.envs.maniskill import EnvSpec
    from structrl.evaluation import evaluate, per_chunk_seeds

    agent = Agent.from_checkpoint(sft_checkpoint).eval()
    seeds = [100_000, 100_001, 100_002]
    for explore in (False, True):
        local = evaluate(
            per_chunk_seeds(lambda obs, seed: reference(agent, obs["state"][0], seed, explore=explore)[0][None]),  # noqa: B023
            EnvSpec(task="PushCube-v1", max_episode_steps=30), seeds,
        )  # fmt: skip
        with served(redis_url, checkpoint=sft_checkpoint) as url:
            remote = run_client_demo(ClientDemoConfig(url=url, episodes=3, explore=explore, transitions=not explore,
                                                   max_episode_steps=30))  # fmt: skip
        assert [(e.seed, e.success_at_end, e.steps) for e in local.episodes] == [
            (e["seed"], e["success_at_end"], e["steps"]) for e in remote["episodes"]
        ]
        np.testing.assert_allclose([e.reward for e in local.episodes], [e["reward"] for e in remote["episodes"]],
                                   rtol=1e-4)  # fmt: skip
        chunks = sum(-(-e.steps // C) for e in local.episodes)
        assert remote["transitions"]["accepted"] == (0 if explore else chunks)


def test_serve_command_starts_and_refuses_an_unknown_checkpoint(checkpoint, redis_url, tmp_path):
    bad = subprocess.run([sys.executable, "-m", "services.cli", "serve", "--checkpoint", str(tmp_path / "none")],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and "checkpoint not found" in bad.stderr
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "serve", "--checkpoint", checkpoint, "--port", str(port),
         "--redis-url", redis_url, "--replay", "cli"],
        env={**__import__("os").environ, "STRUCTRL_API_TOKEN": "tok"}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        c = PolicyClient(f"http://127.0.0.1:{port}", token="tok")
        c.wait_ready(60)
        assert c.act(np.zeros(S)).action.shape == (C, D)
        assert c.policy()["exploration"]["sigma"] == 0.2  # no --method: the z-scored checkpoint's default
        assert httpx.get(f"http://127.0.0.1:{port}/v1/policy").status_code == 401
    finally:
        proc.terminate()
        proc.wait(20)


def test_a_swap_to_weights_with_other_normalisation_uses_that_normalisation(checkpoint):
    """Normalisation statistics travel in the config, not the tensors: the engine's reused spare
    agent must take them from each version."""
    from services.inference.engine import PolicyEngine
    from services.inference.schema import ActRequest

    base = Agent.from_checkpoint(checkpoint)
    engine = PolicyEngine(Agent.from_checkpoint(checkpoint), version=0)
    state = _obs(np.random.default_rng(9))
    req = ActRequest(state=state[None], rgb=None, explore=True, seed=4, batched=False)
    for version, scale in ((1, 2.0), (2, 0.5), (3, 3.0)):  # version 3 reuses the spare of version 1
        config = base.config_dict()
        config["stats"] = {**config["stats"], "obs_std": [scale] * S, "act_std": [scale] * D}
        assert engine.install(version, base.tensors(), config)
        want = Agent.from_config(config).eval()
        want.load_tensors(base.tensors())
        np.testing.assert_allclose(engine.act([req])[0].action[0], reference(want, state, 4)[0], atol=1e-5)


def test_robot_sim_waits_for_a_server_that_comes_up_late_and_a_latest_pointer_serves(sft_checkpoint, redis_url):
    """robot-sim started before its server retries (and counts) until it answers; `serve`
    accepts a checkpoints/latest pointer as its checkpoint."""
    from pathlib import Path

    from services.robot_sim import RobotSim, RobotSimConfig

    latest = Path(sft_checkpoint).parent / "latest"
    cfg = _cfg(checkpoint=str(latest))
    port = free_port()
    app = build_app(cfg, redis_url=redis_url)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", access_log=False))
    thread = threading.Thread(target=lambda: (time.sleep(1.0), server.run()), daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{port}"
        sim = RobotSim(RobotSimConfig(url=url, episodes=1, control_hz=0, intervention_rate=0, max_episode_steps=10),
                       PolicyClient(url, retries=0, timeout=5.0))  # fmt: skip
        episode = sim.episode(0)
        sim.close()
        assert sim.stats["act_retries"] > 0 and episode["steps"] == 10 and sim.stats["acknowledged"] == 2
    finally:
        server.should_exit = True
        thread.join(20)
