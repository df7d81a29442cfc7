"""`PolicyClient` / `AsyncPolicyClient` against a real server on a tiny pi0 (two named cameras, a
prompt): `images=` and `prompt=` travel as `observation.images.<camera>` and `observation.prompt`
(msgpack raw buffers, or JSON lists), the chunk equals the in-process `Agent.act` and
`FlowPolicy.act` for the same images, prompt and seed, and a 422 from the server is a
`PolicyServerError` naming the field."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
import torch
from test_inference_vla import CAMERAS, PROMPT, SIDE, S, served
from vla_checkpoints import tiny_vla_checkpoint

from structrl.agent import Agent
from structrl.client import AsyncPolicyClient, PolicyClient, PolicyServerError
from structrl.envs.instructions import TASK_INSTRUCTIONS
from structrl.policy import FlowPolicy


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> str:
    return str(tiny_vla_checkpoint(tmp_path_factory.mktemp("pi0") / "ckpt", state_dim=S, cameras=CAMERAS))


def _images(rng, n: int | None = None) -> dict[str, np.ndarray]:
    lead = () if n is None else (n,)
    return {c: rng.integers(0, 256, (*lead, SIDE, SIDE, 3), dtype=np.uint8) for c in CAMERAS}


def test_the_clients_chunk_for_images_and_a_prompt_is_the_in_process_one(checkpoint, redis_url, redis_client):
    agent = Agent.from_checkpoint(checkpoint).eval()
    policy = FlowPolicy.from_checkpoint(checkpoint)
    rng = np.random.default_rng(0)
    state, images = rng.normal(size=S).astype(np.float32), _images(rng)
    one = {"state": state[None], "images": {c: v[None] for c, v in images.items()}, "prompt": PROMPT}
    want, _ = agent.act(one, generator=torch.Generator().manual_seed(3))
    clean = policy.act(one, generator=torch.Generator().manual_seed(3))
    with served(redis_url, checkpoint) as url:
        with PolicyClient(url) as client:
            assert client.policy()["cameras"] == list(CAMERAS)
            a = client.act(state, images=images, prompt=PROMPT, seed=3)
            np.testing.assert_allclose(a.action, want[0], atol=1e-5)
            np.testing.assert_allclose(a.clean_action, clean[0], atol=1e-5)
            # explore=False gives the deterministic policy's chunk
            np.testing.assert_allclose(client.act(state, images=images, prompt=PROMPT, seed=3, explore=False).action,
                                       clean[0], atol=1e-5)  # fmt: skip
            # a batch with one prompt per row
            states, frames = rng.normal(size=(2, S)).astype(np.float32), _images(rng, 2)
            prompts = [PROMPT, TASK_INSTRUCTIONS["StackCube-v1"]]
            b = client.act(states, images=frames, prompt=prompts, seed=5)
            batch_want, _ = agent.act({"state": states, "images": frames, "prompt": prompts},
                                      generator=torch.Generator().manual_seed(5))  # fmt: skip
            assert b.action.shape == batch_want.shape
            np.testing.assert_allclose(b.action, batch_want, atol=1e-5)
        with PolicyClient(url, wire="json") as client:  # JSON lists: the same chunk
            np.testing.assert_allclose(client.act(state, images=images, prompt=PROMPT, seed=3).action, a.action,
                                       atol=1e-6)  # fmt: skip

        async def run_async():
            async with AsyncPolicyClient(url) as client:
                return await client.act(state, images=images, prompt=PROMPT, seed=3)

        np.testing.assert_allclose(asyncio.run(run_async()).action, a.action, atol=1e-6)


def test_a_server_422_is_the_clients_error_naming_the_field(checkpoint, redis_url, redis_client):
    rng = np.random.default_rng(1)
    state, images = rng.normal(size=S).astype(np.float32), _images(rng)
    bad = [
        ({"images": images, "prompt": "push the banana"}, "observation.prompt"),
        ({"images": images}, "observation.prompt"),
        ({"images": {"base": images["base"]}, "prompt": PROMPT}, "observation.images.hand"),
        ({"images": {**images, "base": images["base"].astype(np.float32)}, "prompt": PROMPT},
         "observation.images.base"),
        ({"prompt": PROMPT}, "observation.images"),
        ({"rgb": images["base"], "prompt": PROMPT}, "observation.rgb"),
    ]  # fmt: skip
    with served(redis_url, checkpoint) as url, PolicyClient(url, retries=0) as client:
        for kwargs, field in bad:
            with pytest.raises(PolicyServerError) as err:
                client.act(state, **kwargs)
            assert err.value.status == 422 and err.value.field == field, (kwargs.keys(), err.value)
            assert err.value.detail.startswith(field)
        with pytest.raises(TypeError, match="images must map a camera name"):
            client.act(state, images=[images["base"]], prompt=PROMPT)
        assert client.act(state, images=images, prompt=PROMPT).action.shape[-1] == 7
