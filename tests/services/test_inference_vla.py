"""The inference server with a tiny pi0 (two named cameras, a prompt) on a real uvicorn on
loopback and a real Redis: /v1/policy describes the observation, /act answers images and a
prompt (msgpack raw buffers, or JSON lists) with the in-process agent's chunk, and every bad
image or prompt is a 4xx naming the field."""

from __future__ import annotations

import json
import re
import threading
import time
from contextlib import contextmanager

import httpx
import jsonschema
import numpy as np
import pytest
import torch
import uvicorn
from vla_checkpoints import D, tiny_vla_checkpoint

from services.inference.server import ServeConfig, build_app
from services.store.local_redis import free_port
from structrl.agent import Agent
from structrl.api import ActResult, ErrorBody
from structrl.envs.instructions import TASK_INSTRUCTIONS
from structrl.wire import jsonable, packb, unpackb

S, C, SIDE = 25, 5, 64
CAMERAS = ("base", "hand")
PROMPT = TASK_INSTRUCTIONS["PushCube-v1"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> str:
    return str(tiny_vla_checkpoint(tmp_path_factory.mktemp("pi0") / "ckpt", state_dim=S, cameras=CAMERAS))


@contextmanager
def served(redis_url: str, checkpoint: str):
    app = build_app(ServeConfig(checkpoint=checkpoint, replay="vla", replay_capacity=100), redis_url=redis_url)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(20)


def _observation(rng, n: int | None = None) -> dict:
    lead = () if n is None else (n,)
    return {"state": rng.normal(size=(*lead, S)).astype(np.float32),
            "images": {c: rng.integers(0, 256, (*lead, SIDE, SIDE, 3), dtype=np.uint8) for c in CAMERAS},
            "prompt": PROMPT}  # fmt: skip


def _post(url: str, body: dict, *, kind: str = "msgpack") -> httpx.Response:
    if kind == "json":
        return httpx.post(f"{url}/act", content=json.dumps(jsonable(body)),
                          headers={"Content-Type": "application/json"}, timeout=30)  # fmt: skip
    return httpx.post(f"{url}/act", content=packb(body), headers={"Content-Type": "application/msgpack"}, timeout=30)


def _answer(r: httpx.Response) -> ActResult:
    assert r.status_code == 200, r.text
    body = unpackb(r.content) if r.headers["content-type"].startswith("application/msgpack") else r.json()
    return ActResult.from_payload(body)


def _reference(agent: Agent, obs: dict, seed: int) -> np.ndarray:
    batch = {"state": obs["state"][None], "images": {c: v[None] for c, v in obs["images"].items()},
             "prompt": obs["prompt"]}  # fmt: skip
    chunk, _ = agent.act(batch, generator=torch.Generator().manual_seed(seed))
    return chunk[0]


def test_policy_lists_the_cameras_the_image_size_and_the_prompt(checkpoint, redis_url, redis_client):
    with served(redis_url, checkpoint) as url:
        meta = httpx.get(f"{url}/v1/policy").json()
        spec = httpx.get(f"{url}/openapi.json").json()
    assert meta["cameras"] == list(CAMERAS) and meta["image_size"] == SIDE and meta["prompt_required"] is True
    assert meta["chunk_size"] == C and meta["action_dim"] == D
    obs = spec["paths"]["/act"]["post"]["requestBody"]["content"]["application/json"]["schema"]["properties"]
    obs = obs["observation"]
    assert set(obs["required"]) == {"state", "images", "prompt"}
    assert obs["properties"]["images"]["required"] == list(CAMERAS)
    described = spec["paths"]["/v1/policy"]["get"]["responses"]["200"]["content"]["application/json"]["schema"]
    jsonschema.validate(meta, described)


def test_act_with_images_and_a_prompt_answers_the_in_process_chunk(checkpoint, redis_url, redis_client):
    agent = Agent.from_checkpoint(checkpoint).eval()
    rng = np.random.default_rng(0)
    obs = _observation(rng)
    with served(redis_url, checkpoint) as url:
        a = _answer(_post(url, {"observation": obs, "seed": 3}))
        assert a.action.shape == a.clean_action.shape == (C, D) and np.isfinite(a.action).all()
        np.testing.assert_allclose(a.action, _reference(agent, obs, 3), atol=1e-5)
        # JSON lists for small images: the same chunk
        np.testing.assert_allclose(_answer(_post(url, {"observation": obs, "seed": 3}, kind="json")).action,
                                   a.action, atol=1e-6)  # fmt: skip
        # the prompt reaches the model
        other = _answer(_post(url, {"observation": {**obs, "prompt": TASK_INSTRUCTIONS["PickCube-v1"]}, "seed": 3}))
        assert not np.allclose(other.action, a.action, atol=1e-4)
        # images at another size (a camera's own): resized by the model's one preprocessing function,
        # in-process and served alike, and batched apart from other sizes
        wide = {**obs, "images": {"base": rng.integers(0, 256, (48, 80, 3), dtype=np.uint8),
                                  "hand": obs["images"]["hand"]}}  # fmt: skip
        w = _answer(_post(url, {"observation": wide, "seed": 3}))
        np.testing.assert_allclose(w.action, _reference(agent, wide, 3), atol=1e-5)
        assert not np.allclose(w.action, a.action, atol=1e-4)
        # a client batch with one prompt per row
        batch = _observation(rng, 2)
        batch["prompt"] = [PROMPT, TASK_INSTRUCTIONS["StackCube-v1"]]
        b = _answer(_post(url, {"observation": batch, "seed": 5}))
        assert b.action.shape == (2, C, D)
        want, _ = agent.act(batch, generator=torch.Generator().manual_seed(5))
        np.testing.assert_allclose(b.action, want, atol=1e-5)


def _without(d: dict, key: str) -> dict:
    return {k: v for k, v in d.items() if k != key}


BAD = [
    ("image shape", lambda o: {**o, "images": {**o["images"], "base": np.zeros((SIDE, SIDE), np.uint8)}},
     "observation.images.base"),
    ("image too large", lambda o: {**o, "images": {**o["images"], "base": np.zeros((1, 4096, 3), np.uint8)}},
     "observation.images.base"),
    ("image batch axis", lambda o: {**o, "images": {**o["images"], "base": o["images"]["base"][None]}},
     "observation.images.base"),
    ("image channels", lambda o: {**o, "images": {**o["images"], "hand": np.zeros((SIDE, SIDE, 4), np.uint8)}},
     "observation.images.hand"),
    ("image dtype", lambda o: {**o, "images": {**o["images"], "base": np.zeros((SIDE, SIDE, 3), np.float32)}},
     "observation.images.base"),
    ("missing camera", lambda o: {**o, "images": _without(o["images"], "hand")}, "observation.images.hand"),
    ("unknown camera", lambda o: {**o, "images": {**o["images"], "left": o["images"]["base"]}},
     "observation.images.left"),
    ("no images", lambda o: _without(o, "images"), "observation.images"),
    ("rgb instead of images", lambda o: {**_without(o, "images"), "rgb": o["images"]["base"]}, "observation.rgb"),
    ("missing prompt", lambda o: _without(o, "prompt"), "observation.prompt"),
    ("empty prompt", lambda o: {**o, "prompt": "  "}, "observation.prompt"),
    ("prompt not a string", lambda o: {**o, "prompt": 7}, "observation.prompt"),
    ("over-long prompt", lambda o: {**o, "prompt": " ".join([PROMPT] * 3)}, "observation.prompt"),
    ("over-long text", lambda o: {**o, "prompt": "push " * 500}, "observation.prompt"),
    ("word outside the vocabulary", lambda o: {**o, "prompt": "push the banana"}, "observation.prompt"),
]  # fmt: skip


def test_every_bad_image_or_prompt_gets_a_4xx_naming_the_field(checkpoint, redis_url, redis_client):
    rng = np.random.default_rng(1)
    obs = _observation(rng)
    with served(redis_url, checkpoint) as url:
        for what, mutate, field in BAD:
            r = _post(url, {"observation": mutate(obs)})
            assert 400 <= r.status_code < 500, (what, r.status_code, r.text)
            err = ErrorBody.from_payload(unpackb(r.content) if r.content[:1] != b"{" else r.json())
            assert err.field == field, (what, err)
            assert err.detail.startswith(field), (what, err)
        # the budget and the vocabulary are named in the message
        r = _post(url, {"observation": {**obs, "prompt": "push the banana"}}, kind="json")
        assert "banana" in r.json()["detail"]
        r = _post(url, {"observation": {**obs, "prompt": " ".join([PROMPT] * 3)}}, kind="json")
        assert "budget" in r.json()["detail"]
        # a batch's prompt list names its row
        batch = _observation(rng, 2)
        batch["prompt"] = [PROMPT, "push the banana"]
        assert _post(url, {"observation": batch}, kind="json").json()["field"] == "observation.prompt[1]"
        batch["prompt"] = [PROMPT]
        assert _post(url, {"observation": batch}, kind="json").json()["field"] == "observation.prompt"
        # and the server still answers
        assert _post(url, {"observation": obs}).status_code == 200


def test_concurrent_image_clients_each_get_their_solo_chunk(checkpoint, redis_url, redis_client):
    from concurrent.futures import ThreadPoolExecutor

    agent = Agent.from_checkpoint(checkpoint).eval()
    rng = np.random.default_rng(2)
    prompts = [TASK_INSTRUCTIONS[t] for t in ("PushCube-v1", "PickCube-v1", "StackCube-v1", "PlugCharger-v1")]
    bodies = [{"observation": {**_observation(rng), "prompt": p}, "seed": 20 + i} for i, p in enumerate(prompts * 2)]
    for body in bodies[::3]:  # some at the cameras' native size, which the model resizes
        body["observation"]["images"]["hand"] = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
    with served(redis_url, checkpoint) as url, ThreadPoolExecutor(len(bodies)) as pool:
        answers = [_answer(r) for r in pool.map(lambda b: _post(url, b), bodies)]
    for body, a in zip(bodies, answers, strict=True):
        np.testing.assert_allclose(a.action, _reference(agent, body["observation"], body["seed"]), atol=1e-5)


def test_a_pi05_prompt_budget_counts_the_state_tokens(tmp_path, redis_url, redis_client):
    ckpt = str(tiny_vla_checkpoint(tmp_path / "pi05", family="pi05", state_dim=S, cameras=CAMERAS))
    agent = Agent.from_checkpoint(ckpt).eval()
    obs = _observation(np.random.default_rng(3))
    with served(redis_url, ckpt) as url:
        a = _answer(_post(url, {"observation": obs, "seed": 1}))
        np.testing.assert_allclose(a.action, _reference(agent, obs, 1), atol=1e-5)
        # "<bos> Task : {n words} , State : {25 bins} ; \n Action :" is n + 35 tokens: 29 words fit the
        # budget of 64, 30 do not
        assert _post(url, {"observation": {**obs, "prompt": " ".join(["push"] * 29)}}).status_code == 200
        r = _post(url, {"observation": {**obs, "prompt": " ".join(["push"] * 30)}}, kind="json")
        assert r.status_code == 422 and r.json()["field"] == "observation.prompt"
        assert "65 tokens, over the model's budget of 64" in r.json()["detail"]


@pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")
def test_openpi_websocket_frames_carry_the_two_cameras_and_the_prompt(checkpoint, redis_url, redis_client):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    agent = Agent.from_checkpoint(checkpoint).eval()
    obs = _observation(np.random.default_rng(4))
    frame = {"observation/state": obs["state"], "observation/image": obs["images"]["base"],
             "observation/wrist_image": obs["images"]["hand"], "prompt": PROMPT, "seed": 9}  # fmt: skip
    with served(redis_url, checkpoint) as url:
        host, port = url.removeprefix("http://").split(":")
        ws = WebsocketClientPolicy(host, int(port))
        keys = ws.get_server_metadata()["observation_keys"]
        assert keys["observation/image"]["camera"] == "base" and keys["observation/wrist_image"]["camera"] == "hand"
        assert keys["prompt"]["required"] is True
        reply = ws.infer(frame)
        np.testing.assert_allclose(reply["actions"], _reference(agent, obs, 9), atol=1e-5)
        for key, value in (("observation/wrist_image", np.zeros((SIDE, SIDE, 4), np.uint8)), ("prompt", "the banana")):
            with pytest.raises(RuntimeError, match=re.escape(key)):
                ws.infer({**frame, key: value})
        with pytest.raises(RuntimeError, match="prompt"):
            ws.infer({k: v for k, v in frame.items() if k != "prompt"})
