"""PPO with a pi0 / pi0.5 on real parts: rollout segments carry the frames by camera and the prompt
and come back from the Redis rollout queue exactly (zstd, PNG or raw); the learner, reading them back,
replays the rollout's log-prob and trains the action expert, never the frozen VLM; and
`structrl sft --policy pi0-tiny`, `structrl train` (local Ray, a local redis-server, rendered
ManiSkill cameras) and `structrl eval` of the run's checkpoint run end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from vla_demos import synthetic_image_demos

from services.store import ImageCodec, RolloutQueue, pack_arrays
from services.store.images import decode_frames
from services.store.serialize import SerializationError
from structrl.agent import Agent
from structrl.checkpoint import load_checkpoint
from structrl.envs import TASK_INSTRUCTIONS, ChunkedEnv, EnvSpec
from structrl.learners.ppo import PPOConfig, PPOLearner
from structrl.rollout import SegmentCollector
from structrl.segment import Segment, SegmentBatch, SegmentError

TASK = "PushCube-v1"
SIZE = 16  # the tiny presets' 16 px patches: one image token per camera
CAMERAS = ("base", "hand")
SPEC = EnvSpec(task=TASK, max_episode_steps=10, backend="cpu")  # episodes of 2 chunks of 5 steps
PRESETS = ("pi0-tiny", "pi05-tiny")


class _Checkpoints(dict):
    """SFT checkpoints by preset (one step on two synthetic demos of PushCube's rgb-mode state, 25
    dims, with both cameras), each trained when a test first asks for it."""

    def __init__(self, root) -> None:
        super().__init__()
        self.root = root
        self.demos = synthetic_image_demos(root / "demos", task=TASK, cameras=CAMERAS, image_size=SIZE, num=2)

    def __missing__(self, preset: str) -> str:
        from structrl.sft import SFTConfig, train_sft

        self[preset] = str(train_sft(SFTConfig(demos=(str(self.demos),), out_dir=str(self.root / preset),
                                               policy=preset, image_size=SIZE, steps=1, batch_size=4,
                                               warmup_steps=1)))  # fmt: skip
        return self[preset]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, str]:
    return _Checkpoints(tmp_path_factory.mktemp("vla-ppo"))


@pytest.fixture(scope="module")
def env(checkpoints):
    """One rendered env for every test here: the policies' observation (both cameras at 16 px)."""
    spec = Agent.from_checkpoint(checkpoints["pi0-tiny"]).observe_in(SPEC)
    assert spec.obs_mode == "rgb" and spec.cameras == CAMERAS and spec.image_size == SIZE
    with ChunkedEnv(spec) as e:
        yield e


def _segments(agent: Agent, env, *, chunks: int, count: int, seed: int) -> list[Segment]:
    collector = SegmentCollector(agent.eval(), env, worker_seed=seed)
    return [collector.collect(chunks) for _ in range(count)]


def _assert_same(back: Segment, seg: Segment) -> None:
    for name in ("obs", "final_obs", "reward", "done", "truncated", "success"):
        got, want = getattr(back, name), getattr(seg, name)
        assert got.dtype == want.dtype and np.array_equal(got, want), name
    for name, t in seg.sampled.tensors().items():
        assert torch.equal(back.sampled.tensors()[name], t), name
    for field in ("images", "final_images"):
        got, want = getattr(back, field), getattr(seg, field)
        assert got.keys() == want.keys(), field
        for camera, x in want.items():
            assert got[camera].dtype == np.uint8 and np.array_equal(got[camera], x), (field, camera)
    assert back.prompt == seg.prompt and back.env_steps == seg.env_steps


def test_a_vla_segment_carries_frames_and_prompt_and_comes_back_from_the_queue_exactly(checkpoints, env, redis_client):
    agent = Agent.from_checkpoint(checkpoints["pi0-tiny"])
    [seg] = _segments(agent, env, chunks=3, count=1, seed=3)  # the first episode ends after chunk 1
    assert seg.obs.shape == (4, 25) and seg.prompt == TASK_INSTRUCTIONS[TASK]
    assert set(seg.images) == set(CAMERAS)
    for camera in CAMERAS:
        assert seg.images[camera].shape == (4, SIZE, SIZE, 3) and seg.images[camera].dtype == np.uint8
        assert seg.final_images[camera].shape == (1, SIZE, SIZE, 3)  # one ended chunk
    assert np.flatnonzero(seg.done | seg.truncated).tolist() == [1]
    assert seg.images["base"].std() > 0 and not np.array_equal(seg.images["base"], seg.images["hand"])
    sizes = {}
    for name, codec in (("zstd", ImageCodec("zstd")), ("png", ImageCodec("png")), ("raw", None)):
        queue = RolloutQueue(redis_client, f"vla-{name}", max_staleness=1, image_codec=codec)
        queue.push(seg.to_arrays(), version=0, worker_id="w")
        sizes[name] = len(redis_client.lindex(f"structrl:run:vla-{name}:rollouts:queue", 0))
        [batch] = queue.pop(current_version=0, max_items=1, timeout=1.0)
        _assert_same(Segment.from_arrays(batch.arrays), seg)
    assert sizes["raw"] not in (sizes["png"], sizes["zstd"])  # the frames travelled as files, or raw


def test_bad_segment_frames_and_prompts_are_errors_naming_the_field(checkpoints, env, redis_client):
    agent = Agent.from_checkpoint(checkpoints["pi0-tiny"])
    [seg] = _segments(agent, env, chunks=2, count=1, seed=5)
    arrays = seg.to_arrays()
    cases = [
        ({"images/base": arrays["images/base"].astype(np.float32)}, r"'images/base': float32 \[3, 16, 16, 3\], "
                                                                   r"expected uint8 \[3, H, W, 3\]"),
        ({"final_images/hand": arrays["final_images/hand"][:0]}, r"'final_images/hand': uint8 \[0, 16, 16, 3\], "
                                                                 r"expected uint8 \[1, H, W, 3\]"),
        ({"images/hand": arrays["images/hand"][:, :8]}, r"'final_images/hand': frames \[16, 16, 3\], but "
                                                        r"images/hand has \[8, 16, 3\]"),
        ({"prompt": np.array([0xFF, 0xFE], np.uint8)}, r"'prompt': not UTF-8"),
        ({"prompt": np.zeros((2, 2), np.uint8)}, r"'prompt': uint8 \[2, 2\], expected UTF-8 bytes"),
    ]  # fmt: skip
    for change, message in cases:
        with pytest.raises(SegmentError, match=message):
            Segment.from_arrays({**arrays, **change})
    with pytest.raises(SegmentError, match=r"final_images: cameras \['base'\], but images has \['base', 'hand'\]"):
        Segment.from_arrays({k: v for k, v in arrays.items() if k != "final_images/hand"})
    renamed = {k.replace("/base", "/a camera"): v for k, v in arrays.items()}
    with pytest.raises(SegmentError, match="'images/a camera': not a camera name"):
        Segment.from_arrays(renamed)
    with pytest.raises(SegmentError, match="different cameras"):
        SegmentBatch.stack([seg, Segment.from_arrays({k: v for k, v in arrays.items() if "hand" not in k})])
    with pytest.raises(SegmentError, match="'prompt': some segments have a prompt"):
        SegmentBatch.stack([seg, Segment.from_arrays({k: v for k, v in arrays.items() if k != "prompt"})])
    # the queue: lossless frames only, and a frame file that does not decode is dropped and counted
    with pytest.raises(ValueError, match="stores frames losslessly"):
        RolloutQueue(redis_client, "bad", max_staleness=1, image_codec=ImageCodec("jpeg", 90))
    with pytest.raises(SerializationError, match="'images/base': stored bytes are not a png image"):
        decode_frames(ImageCodec("png"), b"not an image", (3, SIZE, SIZE, 3), "images/base")
    bomb = ImageCodec("zstd").encode(np.zeros((64, 64, 3), np.uint8))
    with pytest.raises(SerializationError, match=r"'images/base': frames of shape \[100000, 64, 64, 3\] are over"):
        decode_frames(ImageCodec("zstd"), bomb, (100_000, 64, 64, 3), "images/base")  # a shape the meta claims
    queue = RolloutQueue(redis_client, "bad", max_staleness=1)
    frames = {"images/base": {"shape": [3, SIZE, SIZE, 3], "codec": ["png"]}}
    garbage = {**arrays, "images/base": np.frombuffer(b"not an image", np.uint8)}
    redis_client.rpush("structrl:run:bad:rollouts:queue",
                       pack_arrays(garbage, {"version": 0, "worker_id": "w", "frames": frames}))  # fmt: skip
    assert queue.pop(current_version=0, max_items=1, timeout=0) == [] and queue.dropped_malformed() == 1


@pytest.mark.parametrize("preset", PRESETS)
def test_the_learner_replays_the_rollout_log_prob_from_the_segments_frames_and_prompt(
    checkpoints, env, redis_client, preset
):
    """Scored under the acting weights, each stored chunk's log-prob from the segment's own
    observation (state, both cameras' frames, the prompt; through the PNG rollout queue) equals
    the one the rollout recorded: the learner encodes what the policy acted on."""
    agent = Agent.from_checkpoint(checkpoints[preset])
    queue = RolloutQueue(redis_client, "replay", max_staleness=1, image_codec=ImageCodec("png"))
    for seg in _segments(agent, env, chunks=3, count=2, seed=7):
        queue.push(seg.to_arrays(), version=0, worker_id="w")
    segments = [Segment.from_arrays(b.arrays) for b in queue.pop(current_version=0, max_items=2, timeout=1.0)]
    batch = SegmentBatch.stack(segments)
    rows = torch.arange(6)
    obs = batch.observation(rows // 3, rows % 3)
    assert obs.prompt == [TASK_INSTRUCTIONS[TASK]] * 6 and obs.images["hand"].shape == (6, SIZE, SIZE, 3)
    with torch.no_grad():
        ev = agent.scheme.evaluate(agent.model, agent.model.encode(obs), batch.sampled)
    torch.testing.assert_close(ev.log_prob, batch.sampled.log_prob, atol=1e-4, rtol=1e-5)
    # each camera's frames in the other's place change the score: the frames are read
    swapped = batch.observation(rows // 3, rows % 3)
    swapped.images = {"base": obs.images["hand"], "hand": obs.images["base"]}
    with torch.no_grad():
        other = agent.scheme.evaluate(agent.model, agent.model.encode(swapped), batch.sampled).log_prob
    # (a random frozen VLM passes the frames on weakly, pi0.5's most: compared with the replay's error)
    replay_error = float((ev.log_prob - batch.sampled.log_prob).abs().max())
    assert float((other - batch.sampled.log_prob).abs().max()) > max(1e-4, 10 * replay_error)
    # the final observation of every ended chunk: its own frames
    ended = (batch.done | batch.truncated).flatten().nonzero().flatten()
    final = batch.final_observation(ended)
    assert ended.tolist() == [1, 3, 5]  # episodes of 2 chunks: segment 0's chunk 1, segment 1's chunks 0 and 2
    for camera in CAMERAS:
        want = np.concatenate([s.final_images[camera] for s in segments])
        np.testing.assert_array_equal(final.images[camera].numpy(), want)
    for k, row in enumerate(ended.tolist()):
        np.testing.assert_array_equal(final.state[k].numpy(), segments[row // 3].final_obs[row % 3])
    assert final.prompt == [TASK_INSTRUCTIONS[TASK]] * 3


def test_a_ppo_update_on_vla_segments_trains_the_action_expert_and_not_the_frozen_vlm(checkpoints, env):
    agent = Agent.from_checkpoint(checkpoints["pi0-tiny"])
    assert agent.model.config.freeze_vlm  # the SFT default
    segments = _segments(agent, env, chunks=3, count=2, seed=9)
    learner = PPOLearner(agent, PPOConfig(critic_warmup_updates=0, epochs=1, minibatch=4, value_batch=5), seed=0)
    held = {id(p) for group in learner.optimizer.param_groups for p in group["params"]}
    assert not held & {id(p) for p in agent.model.vlm_parameters()}
    assert {id(p) for p in agent.model.expert_parameters()} <= held
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    stats = learner.update(segments)
    assert stats["transitions"] == 6 and stats["minibatches"] == math.ceil(6 / 4) and stats["actor_updated"] == 1
    assert math.isfinite(stats["loss"]) and abs(stats["approx_kl"]) < 1e-3  # scored near the acting policy
    after = agent.state_dict()
    vlm = [k for k in before if k.startswith("model.paligemma.")]
    assert vlm and all(torch.equal(before[k], after[k]) for k in vlm)
    assert all(p.grad is None for p in agent.model.vlm_parameters())
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    for name in ("model.action_out_proj.weight", "model.action_in_proj.weight", "model.state_proj.weight",
                 "model.expert.layers.0.mlp.down_proj.weight", "value.net.0.weight"):  # fmt: skip
        assert name in moved, name


@pytest.mark.slow
def test_sft_then_train_then_eval_a_pi0_tiny_end_to_end(tmp_path):
    """`structrl sft --policy pi0-tiny` on two synthetic RGB demos, `structrl train` two iterations
    (one rollout worker rendering both cameras, local Ray, a local redis-server), then `structrl
    eval` of the run's final checkpoint, as `structrl` runs them (`services.cli.main`).

    Slow (about 2 minutes on the shared 2-core machine): most of it is four rendered envs created
    in fresh processes (the worker's, the evaluator's two evaluations, `structrl eval`'s)."""
    from services.cli import main

    demos = synthetic_image_demos(tmp_path / "demos", task=TASK, cameras=CAMERAS, image_size=SIZE, num=2)
    main(["sft", "--policy", "pi0-tiny", "--demos", str(demos), "--image-size", str(SIZE), "--steps", "3",
          "--batch-size", "8", "--warmup-steps", "1", "--checkpoint-every", "3",
          "--out-dir", str(tmp_path / "sft")])  # fmt: skip
    sft = tmp_path / "sft" / "checkpoints" / "latest"
    main(["train", "--checkpoint", str(sft), "--workers", "1", "--segment-chunks", "2", "--segments-per-update", "2",
          "--max-iterations", "2", "--max-episode-steps", "10", "--eval-every", "100", "--eval-episodes", "1",
          "--checkpoint-every", "100", "--out-dir", str(tmp_path / "runs"), "--run-id", "vla", "--no-tensorboard",
          "--ppo.critic-warmup-updates", "0", "--ppo.epochs", "1", "--ppo.minibatch", "4"])  # fmt: skip
    run = tmp_path / "runs" / "vla"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["iterations"] == 2 and summary["version"] == 2
    history = [json.loads(x) for x in (run / "history.jsonl").read_text().splitlines()]
    assert [h["version"] for h in history] == [1, 2] and all(h["transitions"] == 4 for h in history)
    evals = [json.loads(x) for x in (run / "evals.jsonl").read_text().splitlines()]
    assert [e["version"] for e in evals] == [0, 2] and all(e["episodes"] == 1 for e in evals)
    trained, start = load_checkpoint(summary["checkpoint"]), load_checkpoint(sft)
    assert trained.family == "pi0" and trained.model_config.cameras == CAMERAS
    vlm = [k for k in start.weights if k.startswith("paligemma.")]
    assert all(torch.equal(start.weights[k], trained.weights[k]) for k in vlm)
    assert not torch.equal(start.weights["action_out_proj.weight"], trained.weights["action_out_proj.weight"])
    report = tmp_path / "eval.json"
    main(["eval", "--checkpoint", summary["checkpoint"], "--episodes", "1", "--max-episode-steps", "10",
          "--out", str(report)])  # fmt: skip
    result = json.loads(report.read_text())
    assert result["task"] == TASK and result["num_episodes"] == 1 and result["env_steps"] == 10


def test_train_refuses_the_small_decoder_on_the_rgb_image_in_one_line(tmp_path):
    """What still does not train: the small decoder reading the rgb image (its segments would need
    the "rgb" frames, which no segment carries)."""
    from services.train import TrainConfig, Trainer
    from structrl.checkpoint import PolicyConfig, save_checkpoint
    from structrl.data.normalize import NormStats
    from structrl.envs.groups import action_groups
    from structrl.models.state_flow import FlowModelConfig, TransformerFlow

    cfg = FlowModelConfig(state_dim=25, action_dim=7, width=32, depth=1, heads=2, use_rgb=True, image_size=16,
                          groups=action_groups("pd_ee_delta_pose").to_dict())  # fmt: skip
    stats = NormStats(np.zeros(25), np.ones(25), np.zeros(7), np.ones(7))
    path = save_checkpoint(tmp_path / "rgb", model=TransformerFlow(cfg), stats=stats, step=0,
                           policy=PolicyConfig(TASK, "pd_ee_delta_pose", obs_mode="rgb"))  # fmt: skip
    with pytest.raises(ValueError, match="a transformer_flow policy that reads the rgb image; PPO's rollout segments"):
        Trainer(TrainConfig(checkpoint=str(path), out_dir=str(tmp_path / "runs")))
    assert not (tmp_path / "runs").exists()
