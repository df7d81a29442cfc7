"""openpi's websocket protocol on the inference server, driven by the real `openpi-client` package
against a real uvicorn on loopback (and, for the README's example, a real `structrl serve`).

Reference for every chunk: the in-process agent with a generator seeded like the request, as in
test_inference; a websocket robot must get exactly what an HTTP one gets.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
import test_inference
import torch
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from test_inference import C, D, S, _metrics, reference, served
from websockets.exceptions import InvalidStatus

from services.store import WeightStore
from services.store.local_redis import free_port
from structrl.agent import Agent
from structrl.api import ActResult
from structrl.client import PolicyClient

ROOT = Path(__file__).resolve().parents[2]
# openpi-client 0.1.2 connects without a context manager, which websockets >= 14 deprecates
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
checkpoint = test_inference.checkpoint  # the fixture: a random policy with PushCube-v1's shapes


def _hostport(url: str) -> tuple[str, int]:
    host, port = url.removeprefix("http://").split(":")
    return host, int(port)


def _ws(url: str, **kw) -> WebsocketClientPolicy:
    return WebsocketClientPolicy(*_hostport(url), **kw)


@contextmanager
def _raw(url: str, headers: dict | None = None):
    """A plain websocket connection (for frames openpi's client would not send), its metadata read."""
    with websockets.sync.client.connect("ws" + url.removeprefix("http") + "/", compression=None, max_size=None,
                                        additional_headers=headers) as conn:  # fmt: skip
        msgpack_numpy.unpackb(conn.recv())
        yield conn


def _state(rng) -> np.ndarray:
    return rng.normal(size=S).astype(np.float32)


# ---------------------------------------------------------------------------- the protocol
def test_metadata_frame_is_the_policy_description_with_the_observation_keys(checkpoint, redis_url, redis_client):
    with served(redis_url, checkpoint=checkpoint) as url:
        meta = _ws(url).get_server_metadata()
        info = PolicyClient(url).policy()
    assert {k: v for k, v in meta.items() if k in info} == info
    assert (meta["chunk_size"], meta["action_dim"], meta["version"]) == (C, D, 0)
    assert meta["groups"] == {"pos": [0, 1, 2], "rot": [3, 4, 5], "grip": [6]}
    assert meta["cameras"] == [] and meta["prompt_required"] is False and meta["exploration"]["method"] == "structrl"
    assert meta["observation_keys"]["observation/state"] == {"shape": [S], "dtype": "float32", "required": True}
    assert "observation/image" not in meta["observation_keys"]  # a state policy


def test_infer_returns_openpi_shapes_and_dtypes_and_the_chunk_http_gives(checkpoint, redis_url, redis_client):
    agent = Agent.from_checkpoint(checkpoint).eval()
    state = _state(np.random.default_rng(1))
    with served(redis_url, checkpoint=checkpoint) as url:
        policy = _ws(url)
        out = policy.infer({"observation/state": state.astype(np.float64), "seed": 11})  # LIBERO sends float64
        again = policy.infer({"observation": {"state": state}, "seed": 11})  # our nested names
        http = PolicyClient(url).act(state, seed=11)
    assert out["actions"].shape == (C, D) and out["actions"].dtype == np.float32
    for name in ("clean_action", "latent"):
        assert out[name].shape == (C, D) and out[name].dtype == np.float32
    assert isinstance(out["log_prob"], np.floating) and isinstance(out["latent_index"], np.integer)
    assert out["policy_version"] == 0 and out["seed"] == 11 and out["explore"] is True
    timing = out["server_timing"]
    assert set(timing) == {"queue_ms", "model_ms", "batch_rows", "batch_requests", "total_ms", "infer_ms"}
    assert timing["infer_ms"] == pytest.approx(timing["queue_ms"] + timing["model_ms"])
    assert out["policy_timing"] == {"infer_ms": timing["model_ms"]}
    assert again["server_timing"]["prev_total_ms"] >= timing["total_ms"]  # the previous frame's, send included
    want, sampled = reference(agent, state, 11)
    np.testing.assert_allclose(out["actions"], want, atol=1e-5)
    np.testing.assert_allclose(out["latent"], sampled.latent[0].numpy(), atol=1e-5)
    np.testing.assert_array_equal(again["actions"], out["actions"])
    np.testing.assert_array_equal(http.action, out["actions"])
    parsed = ActResult.from_openpi_payload(out)
    np.testing.assert_array_equal(parsed.action, http.action)
    assert (parsed.log_prob, parsed.latent_index) == pytest.approx((http.log_prob, http.latent_index))


def test_explore_adds_noise_and_deterministic_returns_the_clean_chunk(checkpoint, redis_url, redis_client):
    state = _state(np.random.default_rng(2))
    with served(redis_url, checkpoint=checkpoint) as url:
        policy = _ws(url)
        noisy = policy.infer({"observation/state": state, "seed": 3, "explore": True})
        clean = policy.infer({"observation/state": state, "seed": 3, "explore": np.bool_(False)})
        unseeded = [policy.infer({"observation/state": state})["actions"] for _ in range(2)]
    np.testing.assert_array_equal(clean["actions"], clean["clean_action"])
    assert clean["explore"] is False and noisy["explore"] is True
    assert not np.allclose(noisy["actions"], noisy["clean_action"])
    np.testing.assert_allclose(noisy["clean_action"], clean["clean_action"], atol=1e-6)  # same x1, same ODE
    agent = Agent.from_checkpoint(checkpoint).eval()
    np.testing.assert_allclose(clean["actions"], reference(agent, state, 3, explore=False)[0], atol=1e-5)
    assert not np.array_equal(*unseeded)  # without a seed, the server's own noise stream


def _ndarray(dtype: str, shape: list, data: bytes) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def _frame(**fields) -> bytes:
    return msgpack.packb(fields, use_bin_type=True)


ZEROS = _ndarray("<f4", [S], bytes(4 * S))
BAD_FRAMES = [  # (name, frame, status, field)
    ("malformed msgpack", b"\xc1", 400, "body"),
    ("truncated msgpack", _frame(**{"observation/state": ZEROS})[:-9], 400, "body"),
    ("not a map", msgpack.packb([1, 2]), 400, "body"),
    ("object dtype", _frame(**{"observation/state": _ndarray("|O", [S], bytes(8 * S))}), 400, "observation/state"),
    ("void dtype", _frame(**{"observation/state": _ndarray("|V4", [S], bytes(4 * S))}), 400, "observation/state"),
    ("complex dtype", _frame(**{"observation/state": _ndarray("<c8", [S], bytes(8 * S))}), 400, "observation/state"),
    ("bytes do not match the shape", _frame(**{"observation/state": _ndarray("<f4", [S], b"\0" * 7)}), 400,
     "observation/state"),
    ("scalar dtype", _frame(**{"observation/state": ZEROS, "seed": {b"__npgeneric__": True, b"data": 1,
                                                                     b"dtype": "|O"}}), 400, "seed"),
    ("wrong shape", _frame(**{"observation/state": _ndarray("<f4", [S - 1], bytes(4 * (S - 1)))}), 422,
     "observation/state"),
    ("integer state", _frame(**{"observation/state": _ndarray("<i8", [S], bytes(8 * S))}), 422, "observation/state"),
    ("NaN", _frame(**{"observation/state": _ndarray("<f4", [S], np.full(S, np.nan, np.float32).tobytes())}), 422,
     "observation/state"),
    ("past float32's range", _frame(**{"observation/state": _ndarray("<f8", [S], np.full(S, 1e300).tobytes())}),
     422, "observation/state"),
    ("unknown key", _frame(**{"observation/state": ZEROS, "observation/depth": ZEROS}), 422, "observation/depth"),
    ("missing state", _frame(prompt="push the cube"), 422, "observation/state"),
    ("a second camera", _frame(**{"observation/state": ZEROS, "observation/wrist_image": ZEROS}), 422,
     "observation/wrist_image"),
    ("an image for a state policy", _frame(**{"observation/state": ZEROS,
                                              "observation/image": _ndarray("|u1", [8, 8, 3], bytes(192))}), 422,
     "observation/image"),
    ("prompt not a string", _frame(**{"observation/state": ZEROS, "prompt": 3}), 422, "prompt"),
    ("explore not a bool", _frame(**{"observation/state": ZEROS, "explore": "yes"}), 422, "explore"),
    ("negative seed", _frame(**{"observation/state": ZEROS, "seed": -1}), 422, "seed"),
    ("nested names, bad field", _frame(observation={"state": ZEROS, "depth": 1}), 422, "observation.depth"),
    ("both forms", _frame(observation={"state": ZEROS}, **{"observation/state": ZEROS}), 422, "observation/state"),
]  # fmt: skip


def test_every_bad_frame_gets_a_text_error_naming_the_field_and_the_server_keeps_serving(
    checkpoint, redis_url, redis_client
):
    good = msgpack_numpy.packb({"observation/state": np.zeros(S, np.float32), "seed": 1})
    with served(redis_url, checkpoint=checkpoint, max_body_bytes=10_000) as url:
        other = _ws(url)  # a second robot, served throughout
        want = other.infer({"observation/state": np.zeros(S, np.float32), "seed": 1})["actions"]
        frames = [*BAD_FRAMES, ("oversized", _frame(**{"observation/state": _ndarray("<f4", [4000], bytes(16_000))}),
                                413, "body"), ("text frame", "{}", 400, "body")]  # fmt: skip
        with _raw(url) as conn:
            for name, frame, _, field in frames:
                conn.send(frame)
                reply = conn.recv()
                assert isinstance(reply, str), name
                error = json.loads(reply)
                assert error["field"] == field, (name, error)
                assert error["detail"].startswith(field + ":"), (name, error)
                # the same connection serves the next good frame, and so does the other one
                conn.send(good)
                np.testing.assert_array_equal(msgpack_numpy.unpackb(conn.recv())["actions"], want, err_msg=name)
                again = other.infer({"observation/state": np.zeros(S), "seed": 1})
                np.testing.assert_array_equal(again["actions"], want)
        with pytest.raises(RuntimeError, match=r"Error in inference server:\n.*observation/state: expected shape"):
            other.infer({"observation/state": np.zeros(S + 1)})
        other._ws.close()
        deadline = time.monotonic() + 10
        while _metrics(url)["structrl_inference_websocket_connections"] and time.monotonic() < deadline:
            time.sleep(0.05)
        m = _metrics(url)
    by_status = {k: v for k, v in m.items() if k.startswith("structrl_inference_act_requests_total{status=")}
    statuses = [status for _, _, status, _ in frames] + [422]
    for status in set(statuses):
        assert by_status[f"structrl_inference_act_requests_total{{status={status},transport=websocket}}"] == (
            statuses.count(status))  # fmt: skip
    assert not any("status=5" in k for k in by_status)
    assert m["structrl_inference_websocket_connections"] == 0  # both closed, and counted so


def test_auth_refuses_a_handshake_without_the_key_and_accepts_api_key_or_bearer(checkpoint, redis_url, redis_client):
    frame = {"observation/state": np.zeros(S, np.float32)}
    with served(redis_url, token="s3cret", checkpoint=checkpoint) as url:
        for key in (None, "wrong"):
            with pytest.raises(InvalidStatus) as e:
                _ws(url, api_key=key)
            assert e.value.response.status_code == 401
        for headers in ({"Authorization": "s3cret"}, {"Authorization": "Basic s3cret"}):
            with pytest.raises(InvalidStatus), _raw(url, headers):
                pass
        assert _ws(url, api_key="s3cret").infer(frame)["actions"].shape == (C, D)  # openpi's "Api-Key <key>"
        with _raw(url, {"Authorization": "Bearer s3cret"}) as conn:
            conn.send(msgpack_numpy.packb(frame))
            assert msgpack_numpy.unpackb(conn.recv())["actions"].shape == (C, D)
        # the HTTP side keeps to its bearer token
        assert httpx.get(url + "/v1/policy", headers={"Authorization": "Api-Key s3cret"}).status_code == 401
        m = _metrics(url, "s3cret")
    assert m["structrl_inference_websocket_refused_total"] == 4
    assert m["structrl_inference_act_requests_total{status=200,transport=websocket}"] == 2


# ---------------------------------------------------------------------------- shared batches, hot-swaps
def test_sixteen_concurrent_websocket_clients_share_model_batches(checkpoint, redis_url, redis_client):
    agent = Agent.from_checkpoint(checkpoint).eval()
    states = np.random.default_rng(3).normal(size=(16, S)).astype(np.float32)
    per_client = 6
    results: dict[int, list] = {}
    errors: list[BaseException] = []

    def robot(url: str, i: int) -> None:
        try:
            policy = _ws(url)
            results[i] = [policy.infer({"observation/state": states[i], "seed": 100 * i + k})
                          for k in range(per_client)]  # fmt: skip
        except BaseException as e:
            errors.append(e)

    with served(redis_url, checkpoint=checkpoint, max_wait_ms=2.0) as url:
        threads = [threading.Thread(target=robot, args=(url, i)) for i in range(16)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        m = _metrics(url)
    assert not errors, errors
    requests = 16 * per_client
    calls = m["structrl_inference_model_calls_total"]
    assert m["structrl_inference_act_requests_total{status=200,transport=websocket}"] == requests
    assert calls < requests, f"{calls} model calls for {requests} websocket requests"
    assert max(r["server_timing"]["batch_requests"] for rs in results.values() for r in rs) > 1
    for i, rs in results.items():
        for k, r in enumerate(rs):
            np.testing.assert_allclose(r["actions"], reference(agent, states[i], 100 * i + k)[0], atol=1e-5)


def test_hot_swap_under_websocket_load_fails_no_request_and_versions_only_grow(checkpoint, redis_url, redis_client):
    store = WeightStore(redis_client, "ws-swap")
    base = Agent.from_checkpoint(checkpoint)
    config = base.config_dict()
    gen = torch.Generator().manual_seed(0)
    published = {v: {k: t + 0.05 * torch.randn(t.shape, generator=gen) if t.is_floating_point() else t
                     for k, t in base.tensors().items()} for v in range(1, 5)}  # fmt: skip
    store.publish(published[1], config=config, version=1)
    states = np.random.default_rng(4).normal(size=(6, S)).astype(np.float32)
    log: list[list[tuple[int, int, np.ndarray]]] = [[] for _ in range(6)]
    errors: list[BaseException] = []
    done = threading.Event()

    def robot(url: str, i: int) -> None:
        try:
            policy = _ws(url)
            k = 0
            while not done.is_set():
                out = policy.infer({"observation/state": states[i], "seed": 100 * i + k})
                log[i].append((100 * i + k, int(out["policy_version"]), out["actions"]))
                k += 1
        except BaseException as e:
            errors.append(e)
            done.set()

    with served(redis_url, run="ws-swap", poll_s=0.2) as url:
        threads = [threading.Thread(target=robot, args=(url, i)) for i in range(6)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 30
        while not all(log) and time.monotonic() < deadline:
            time.sleep(0.05)
        for v in range(2, 5):
            time.sleep(0.3)
            store.publish(published[v], config=config, version=v)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not all(entries and entries[-1][1] == 4 for entries in log):
            time.sleep(0.05)
        done.set()
        for t in threads:
            t.join(30)
        m = _metrics(url)
    assert not errors, errors
    assert m["structrl_inference_weight_swaps_total"] == 3
    assert all(entries[-1][1] == 4 for entries in log) and {v for es in log for _, v, _ in es} >= {1, 4}
    agents = {}
    for i, entries in enumerate(log):
        versions = [v for _, v, _ in entries]
        assert versions == sorted(versions), f"robot {i} saw versions go back: {versions}"
        for seed, v, action in entries[:: max(1, len(entries) // 5)] + entries[-1:]:
            if v not in agents:
                agents[v] = Agent.from_config(config).eval()
                agents[v].load_tensors(published[v])
            np.testing.assert_allclose(action, reference(agents[v], states[i], seed)[0], atol=1e-5)


# ---------------------------------------------------------------------------- ManiSkill, the README
def test_maniskill_episodes_through_openpi_clients_match_the_policy_client(sft_checkpoint, redis_url, redis_client):
    """The same seeds through PolicyClient, WebsocketClientPolicy (one chunk per call) and
    ActionChunkBroker (one action per call, as a robot's control loop asks): the same episodes."""
    from services.client_demo import ClientDemoConfig, run_client_demo
    from structrl.envs.maniskill import EnvSpec
    from structrl.evaluation import evaluate, per_chunk_seeds

    with served(redis_url, checkpoint=sft_checkpoint) as url:
        info = PolicyClient(url).policy()
        spec = EnvSpec(task=info["task"], control_mode=info["control_mode"], max_episode_steps=20, backend="cpu")
        policy = _ws(url)
        for explore in (False, True):
            http = run_client_demo(ClientDemoConfig(url=url, episodes=2, explore=explore, max_episode_steps=20))
            want = [(e["seed"], e["success_at_end"], e["steps"], e["reward"]) for e in http["episodes"]]

            def chunk(obs, seed):
                return policy.infer({"observation/state": obs["state"][0], "seed": seed, "explore": explore})  # noqa: B023

            inner = _SeededPolicy(chunk)
            broker = ActionChunkBroker(inner, action_horizon=C)

            def stepped(obs, seed):
                inner.seed = seed  # noqa: B023
                steps = [broker.infer({"observation/state": obs["state"][0]}) for _ in range(C)]  # noqa: B023
                assert all(s["actions"].shape == (D,) and s["clean_action"].shape == (D,) for s in steps)
                return np.stack([s["actions"] for s in steps])[None]

            for act in (lambda obs, seed: chunk(obs, seed)["actions"][None], stepped):
                report = evaluate(per_chunk_seeds(act), spec, [e["seed"] for e in http["episodes"]])
                got = [(e.seed, e.success_at_end, e.steps, e.reward) for e in report.episodes]
                assert got == want, (explore, got, want)


class _SeededPolicy:
    """openpi's BasePolicy over `chunk(obs, seed)`: the broker asks it for a chunk once every C steps,
    with the seed the episode's generator drew for that chunk."""

    def __init__(self, chunk) -> None:
        self.chunk = chunk
        self.seed = 0

    def infer(self, obs: dict) -> dict:
        return self.chunk({"state": obs["observation/state"][None]}, self.seed)

    def reset(self) -> None:
        pass


def _readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("### Using openpi clients", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_example_runs_against_structrl_serve(checkpoint, redis_url, tmp_path):
    port = free_port()
    env = {**os.environ, "STRUCTRL_API_TOKEN": "tok", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "serve", "--checkpoint", checkpoint, "--port", str(port),
         "--redis-url", redis_url, "--replay", "readme", "--log-level", "warning"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        PolicyClient(f"http://127.0.0.1:{port}", token="tok").wait_ready(60)
        code = _readme_example().replace("8000", str(port))
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stdout + out.stderr
        assert f"chunk {C} x {D}" in out.stdout, out.stdout
    finally:
        proc.terminate()
        proc.wait(20)
