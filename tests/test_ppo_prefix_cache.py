"""The PPO learner's frozen-VLM prefix cache: an update that encodes each observation's prefix once
gives the losses and parameters of one that encodes it in every minibatch of every epoch (float
tolerance), for pi0-tiny and pi05-tiny, over two updates (pi0's value features follow the
trained expert); a trainable VLM, or a cache over `prefix_cache_bytes`, encodes every minibatch;
`prefix_bytes_per_row` equals the bytes `encode_prefix` returns."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from vla_checkpoints import tiny_vla_checkpoint

from structrl.agent import Agent
from structrl.envs.instructions import TASK_INSTRUCTIONS
from structrl.learners.ppo import PPOConfig, PPOLearner
from structrl.models import build_model
from structrl.models.base import Observation
from structrl.segment import Segment, SegmentBatch

STATE_DIM, SIZE, CAMERAS = 9, 64, ("base", "hand")
CHUNKS, SEGMENTS = 4, 3
PROMPT = TASK_INSTRUCTIONS["PushCube-v1"]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("prefix-cache")
    return {f: str(tiny_vla_checkpoint(root / f, family=f, state_dim=STATE_DIM, cameras=CAMERAS))
            for f in ("pi0", "pi05")}  # fmt: skip


def _segments(agent: Agent, seed: int) -> list[Segment]:
    """Segments of random frames and states, scored by the agent's own rollout (its Sampled); in
    each an episode is truncated after chunk 1 and one terminates after chunk 3."""
    rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(SEGMENTS):
        obs = rng.standard_normal((CHUNKS + 1, STATE_DIM)).astype(np.float32)
        images = {c: rng.integers(0, 256, (CHUNKS + 1, SIZE, SIZE, 3), dtype=np.uint8) for c in CAMERAS}
        _, sampled = agent.act({"state": obs[:-1], "images": {c: x[:-1] for c, x in images.items()},
                                "prompt": PROMPT}, generator=g)  # fmt: skip
        truncated, done = np.zeros(CHUNKS, bool), np.zeros(CHUNKS, bool)
        truncated[1], done[3] = True, True
        final_obs = np.zeros((CHUNKS, STATE_DIM), np.float32)
        final_obs[[1, 3]] = rng.standard_normal((2, STATE_DIM))
        out.append(Segment(
            obs=obs, final_obs=final_obs, reward=rng.standard_normal(CHUNKS).astype(np.float32), done=done,
            truncated=truncated, success=done.copy(), sampled=sampled, images=images,
            final_images={c: rng.integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8) for c in CAMERAS},
            prompt=PROMPT,
        ))  # fmt: skip
    return out


def _counting(agent: Agent) -> list[int]:
    """Rows through the VLM prefix (SigLIP + Gemma), counted at `embed_prefix`."""
    rows = [0]
    embed = agent.model.embed_prefix

    def counted(obs: Observation):
        rows[0] += obs.batch_size
        return embed(obs)

    agent.model.embed_prefix = counted
    return rows


def _learner(path: str, **config) -> tuple[PPOLearner, list[int]]:
    torch.manual_seed(0)  # the same fresh value and noise heads for every learner
    agent = Agent.from_checkpoint(path)
    cfg = PPOConfig(
        **{"critic_warmup_updates": 0, "epochs": 3, "minibatch": 4, "value_batch": 5, "target_kl": None, **config}
    )
    return PPOLearner(agent, cfg, seed=0), _counting(agent)


@pytest.mark.parametrize("family", ["pi0", "pi05"])
def test_an_update_with_the_prefix_cache_equals_one_without_and_encodes_each_row_once(checkpoints, family):
    cached, cached_rows = _learner(checkpoints[family])
    plain, plain_rows = _learner(checkpoints[family], prefix_cache_bytes=0)
    assert cached.agent.model.context_frozen
    n, t = SEGMENTS, CHUNKS
    per_update = n * (t + 1) + n  # the values pass (every observation) and one truncated final per segment
    minibatches = cached.config.epochs * -(-n * t // cached.config.minibatch)
    start = {k: v.clone() for k, v in cached.agent.tensors().items()}
    for update in range(2):
        segments = _segments(cached.agent, seed=update)
        before = cached_rows[0], plain_rows[0]
        a, b = cached.update(segments), plain.update(segments)
        assert a["prefix_cached"] == 1 and b["prefix_cached"] == 0
        assert a["minibatches"] == b["minibatches"] == minibatches
        # each row's prefix once, against once per epoch
        assert cached_rows[0] - before[0] == a["prefix_rows_encoded"] == per_update
        assert plain_rows[0] - before[1] == b["prefix_rows_encoded"] == per_update + cached.config.epochs * n * t
        for k, v in b.items():
            assert a[k] == pytest.approx(v, rel=1e-4, abs=1e-6) or k.startswith("prefix_"), k
        after, other = cached.agent.tensors(), plain.agent.tensors()
        for k, p in after.items():
            torch.testing.assert_close(p, other[k], rtol=1e-5, atol=1e-7, msg=k)
    moved = {k for k, p in after.items() if not torch.equal(p, start[k])}
    assert {"model.action_out_proj.weight", "value.net.0.weight"} <= moved
    assert not any(k.startswith("model.paligemma.") for k in moved)


def test_a_trainable_vlm_or_a_cache_past_its_cap_encodes_every_minibatch(checkpoints):
    agent = Agent.from_checkpoint(checkpoints["pi0"])
    agent.model.paligemma.requires_grad_(requires_grad=True)  # --train-vlm
    learner = PPOLearner(agent, PPOConfig(critic_warmup_updates=0, epochs=2, minibatch=6, target_kl=None), seed=0)
    assert not agent.model.context_frozen
    segments = _segments(agent, seed=0)
    stats = learner.update(segments)
    n, t = SEGMENTS, CHUNKS
    assert stats["prefix_cached"] == 0 and stats["prefix_rows_encoded"] == n * (t + 1) + n + 2 * n * t
    assert learner.agent.model.paligemma.language_model.embed_tokens.weight.grad is not None  # the VLM trained
    per_row = agent.model.prefix_bytes_per_row()
    for cap, cached in ((n * t * per_row, 1), (n * t * per_row - 1, 0)):
        small, _ = _learner(checkpoints["pi0"], prefix_cache_bytes=cap)
        assert small.update(segments)["prefix_cached"] == cached


@pytest.mark.parametrize("family", ["pi0", "pi05"])
@pytest.mark.parametrize("bf16", [False, True])
def test_prefix_bytes_per_row_are_the_bytes_of_the_encoded_prefix(checkpoints, family, bf16):
    model = Agent.from_checkpoint(checkpoints[family]).model
    if bf16:
        model = build_model(family, dataclasses.replace(model.config, autocast_bf16=True))
    rng = np.random.default_rng(0)
    obs = Observation(state=torch.randn(3, STATE_DIM), prompt=PROMPT,
                      images={c: torch.from_numpy(rng.integers(0, 256, (3, SIZE, SIZE, 3), dtype=np.uint8))
                              for c in CAMERAS})  # fmt: skip
    with torch.no_grad():
        prefix = model.encode_prefix(obs)
        full = model.encode(obs)
    assert prefix.keys[0].dtype == (torch.bfloat16 if bf16 else torch.float32)
    assert prefix.nbytes == 3 * model.prefix_bytes_per_row()
    torch.testing.assert_close(model.finish_context(prefix).features, full.features, rtol=0, atol=0)
    # a cache made by new_rows and filled by rows gives back the rows
    cache = prefix.new_rows(3)
    cache[torch.tensor([2, 0, 1])] = prefix  # row i of the prefix into row [2, 0, 1][i]
    for got, want in zip(cache[torch.tensor([2, 0, 1])]._tensors(), prefix._tensors(), strict=True):
        assert torch.equal(got, want)


@pytest.mark.parametrize("recompute", [True, False])
@pytest.mark.parametrize("cache_bytes", [4 << 30, 0])
def test_recomputed_advantages_read_the_value_head_as_each_epoch_starts(checkpoints, monkeypatch, recompute,
                                                                      cache_bytes):  # fmt: skip
    import structrl.learners.ppo as ppo_module

    learner, _ = _learner(checkpoints["pi0"], recompute_advantages=recompute, prefix_cache_bytes=cache_bytes)
    segments = _segments(learner.agent, seed=0)
    batch = SegmentBatch.stack(segments)
    n, t1 = SEGMENTS, CHUNKS + 1
    every = torch.arange(n * t1)
    truncated = batch.truncated.flatten().nonzero().flatten()
    calls, real_gae = [], ppo_module.gae

    def recording(rewards, values, dones, **kw):
        # the reference: every observation through a whole encode, with the value head as it is now
        want = learner._values(batch.observation(every // t1, every % t1)).view(n, t1).cpu()
        want_final = learner._values(batch.final_observation(truncated)).cpu()
        calls.append((values.clone(), want, kw["bootstrap"].flatten()[truncated], want_final))
        return real_gae(rewards, values, dones, **kw)

    monkeypatch.setattr(ppo_module, "gae", recording)
    stats = learner.update(segments)
    assert stats["prefix_cached"] == float(cache_bytes > 0)
    assert len(calls) == (learner.config.epochs if recompute else 1)
    for got, want, got_final, want_final in calls:
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(got_final, want_final, rtol=1e-5, atol=1e-5)
    if recompute:
        assert not torch.allclose(calls[0][0], calls[-1][0])  # the head moved between the epochs
