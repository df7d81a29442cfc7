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
def served(redis_url: str, checkpoint: str, **serve):
    """The app of `structrl serve --checkpoint checkpoint` (replay "vla"; `serve`: other ServeConfig
    fields) on a real uvicorn; yields its URL."""
    cfg = ServeConfig(**{"checkpoint": checkpoint, "replay": "vla", "replay_capacity": 100, **serve})
    app = build_app(cfg, redis_url=redis_url)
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


# ---------------------------------------------------------------------------- /transitions
def _transitions(rng, n: int) -> dict:
    """A /transitions body of n chunks with both cameras' frames of o_t and o_{t+C} and a prompt."""
    obs, nxt = _observation(rng, n), _observation(rng, n)
    return {"observation": obs, "next_observation": nxt, "action": rng.normal(size=(n, C, D)).astype(np.float32),
            "rewards": rng.random((n, C)).astype(np.float32), "done": np.arange(n) == 0,
            "latent": rng.normal(size=(n, C, D)).astype(np.float32), "latent_index": np.zeros(n, np.int64),
            "intervention": np.arange(n) == 1, "policy_version": np.zeros(n, np.int64),
            "transition_id": [f"vla/{i}" for i in range(n)]}  # fmt: skip


def _post_transitions(url: str, body: dict, *, kind: str = "msgpack") -> httpx.Response:
    if kind == "json":
        return httpx.post(f"{url}/transitions", content=json.dumps(jsonable(body)),
                          headers={"Content-Type": "application/json"}, timeout=30)  # fmt: skip
    return httpx.post(f"{url}/transitions", content=packb(body), headers={"Content-Type": "application/msgpack"},
                      timeout=30)  # fmt: skip


def test_transitions_with_images_and_a_prompt_are_stored_as_sent(checkpoint, redis_url, redis_client):
    from services.store import ReplayBuffer
    from structrl.transitions import image_field, unpack_prompts

    rng = np.random.default_rng(5)
    body = _transitions(rng, 3)
    body["observation"]["prompt"] = body["next_observation"]["prompt"] = [PROMPT, TASK_INSTRUCTIONS["PickCube-v1"],
                                                                         PROMPT]  # fmt: skip
    single = _transitions(rng, 2)  # one prompt for the batch, as JSON lists
    single["transition_id"] = ["vla/a", "vla/b"]
    with served(redis_url, checkpoint) as url:
        r = _post_transitions(url, body)
        assert r.status_code == 200, r.text
        assert unpackb(r.content) == {"accepted": 3, "duplicates": 0, "demo_accepted": 1, "online_size": 3,
                                           "demo_size": 1}  # fmt: skip
        r = _post_transitions(url, single, kind="json")
        assert r.status_code == 200 and r.json()["accepted"] == 2, r.text
        # the OpenAPI body describes what was taken: both cameras at the policy's image size, the prompt
        doc = httpx.get(f"{url}/openapi.json").json()["paths"]["/transitions"]["post"]["requestBody"]["content"]
        schema = doc["application/json"]["schema"]
        jsonschema.validate(jsonable(single), schema)
        camera = schema["properties"]["observation"]["properties"]["images"]["properties"]["base"]
        assert "[N, 64, 64, 3]" in camera["description"]
        wide = _camera(OBS, "base", np.zeros((2, 48, 80, 3), np.uint8))(single)
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(jsonable(wide), schema)
        assert unpackb(_post_transitions(url, body).content)["duplicates"] == 3  # idempotent per id
    rows = ReplayBuffer(redis_client, "vla-online", capacity=100).rows(range(5))
    assert rows["obs_state"].shape == (5, S) and rows["action"].shape == (5, C, D)
    sent = [(body, i) for i in range(3)] + [(single, i) for i in range(2)]
    for k, (b, i) in enumerate(sent):
        for camera in CAMERAS:  # PNG: the frames exactly
            np.testing.assert_array_equal(rows[image_field(camera)][k], b["observation"]["images"][camera][i])
            np.testing.assert_array_equal(rows[image_field(camera, next_obs=True)][k],
                                          b["next_observation"]["images"][camera][i])  # fmt: skip
        np.testing.assert_array_equal(rows["next_obs_state"][k], b["next_observation"]["state"][i])
        np.testing.assert_allclose(rows["latent"][k], b["latent"][i])
    prompts = unpack_prompts(rows["prompt"], rows["prompt_len"])
    assert prompts == [PROMPT, TASK_INSTRUCTIONS["PickCube-v1"], PROMPT, PROMPT, PROMPT]
    demo = ReplayBuffer(redis_client, "vla-demo", capacity=100).rows([0])
    np.testing.assert_array_equal(demo[image_field("hand")][0], body["observation"]["images"]["hand"][1])
    assert unpack_prompts(demo["prompt"], demo["prompt_len"]) == [TASK_INSTRUCTIONS["PickCube-v1"]]


OBS, NEXT = "observation", "next_observation"


def _camera(where: str, camera: str, frames):
    """A change of a /transitions body: `where`'s frames of `camera` replaced (None: removed)."""

    def change(body: dict) -> dict:
        images = {c: x for c, x in body[where]["images"].items() if c != camera}
        if frames is not None:
            images[camera] = frames(body) if callable(frames) else frames
        return {**body, where: {**body[where], "images": images}}

    return change


def _field(where: str, name: str, value):
    """A change of a /transitions body: `where`'s field `name` set to `value` (None: removed)."""

    def change(body: dict) -> dict:
        obs = {k: v for k, v in body[where].items() if k != name}
        if value is not None:
            obs[name] = value(body) if callable(value) else value
        return {**body, where: obs}

    return change


PICK = TASK_INSTRUCTIONS["PickCube-v1"]
TRANSITIONS_BAD = [
    ("image shape", _camera(OBS, "base", np.zeros((2, SIDE, SIDE), np.uint8)), "observation.images.base"),
    ("image dtype", _camera(NEXT, "hand", np.zeros((2, SIDE, SIDE, 3), np.float32)), "next_observation.images.hand"),
    ("image rows", _camera(OBS, "hand", lambda b: b[OBS]["images"]["hand"][:1]), "observation.images.hand"),
    ("image not at the policy's size", _camera(OBS, "base", np.zeros((2, 48, 80, 3), np.uint8)),
     "observation.images.base"),
    ("next image not at the policy's size", _camera(NEXT, "hand", np.zeros((2, 2 * SIDE, 2 * SIDE, 3), np.uint8)),
     "next_observation.images.hand"),
    ("missing camera", _camera(OBS, "hand", None), "observation.images.hand"),
    ("unknown camera", _camera(NEXT, "left", lambda b: b[NEXT]["images"]["base"]), "next_observation.images.left"),
    ("no images", _field(NEXT, "images", None), "next_observation.images"),
    ("rgb instead of images", lambda b: _field(OBS, "rgb", b[OBS]["images"]["base"])(_field(OBS, "images", None)(b)),
     "observation.rgb"),
    ("missing prompt", _field(OBS, "prompt", None), "observation.prompt"),
    ("missing next prompt", _field(NEXT, "prompt", None), "next_observation.prompt"),
    ("empty prompt", _field(OBS, "prompt", " "), "observation.prompt"),
    ("over-long prompt", _field(OBS, "prompt", " ".join([PROMPT] * 3)), "observation.prompt"),
    ("over-long text", _field(OBS, "prompt", "push " * 500), "observation.prompt"),
    ("word outside the vocabulary", _field(NEXT, "prompt", "push the banana"), "next_observation.prompt"),
    ("a row's word outside the vocabulary", _field(OBS, "prompt", [PROMPT, "push the banana"]),
     "observation.prompt[1]"),
    ("prompts for other rows", _field(OBS, "prompt", [PROMPT] * 3), "observation.prompt"),
    ("another task's prompt next", _field(NEXT, "prompt", PICK), "next_observation.prompt"),
    ("a row's other prompt next", _field(NEXT, "prompt", [PROMPT, PICK]), "next_observation.prompt[1]"),
]  # fmt: skip


def test_every_bad_transition_image_or_prompt_is_a_4xx_naming_the_field_and_writes_nothing(
    checkpoint, redis_url, redis_client
):
    from services.store import ReplayBuffer

    body = _transitions(np.random.default_rng(6), 2)
    online = ReplayBuffer(redis_client, "vla-online", capacity=100)
    demo = ReplayBuffer(redis_client, "vla-demo", capacity=100)
    with served(redis_url, checkpoint) as url:
        for what, mutate, field in TRANSITIONS_BAD:
            r = _post_transitions(url, mutate(body))
            assert 400 <= r.status_code < 500, (what, r.status_code, r.text)
            err = ErrorBody.from_payload(unpackb(r.content) if r.content[:1] != b"{" else r.json())
            assert err.field == field and err.detail.startswith(field), (what, err)
        # JSON lists: frames of non-integral numbers
        r = _post_transitions(url, _camera(NEXT, "base", np.full((2, SIDE, SIDE, 3), 0.5))(body), kind="json")
        assert r.status_code == 422 and r.json()["field"] == "next_observation.images.base", r.text
        assert online.inserts() == demo.inserts() == 0 and not redis_client.keys("structrl:replay:*")
        wide = _camera(OBS, "base", np.zeros((2, 48, 80, 3), np.uint8))(body)
        r = _post_transitions(url, wide, kind="json")
        assert "image size: expected shape [2, 64, 64, 3], got [2, 48, 80, 3]" in r.json()["detail"]
        assert _post_transitions(url, body).status_code == 200  # and the server still takes good ones
    assert online.inserts() == 2
