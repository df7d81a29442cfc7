"""Weight versions of a VLA with a frozen VLM, through a real Redis: a version carries the trainable
share and the frozen base's identity; the inference server's follower and a rollout worker's
load (`Agent.load_versioned`) rebuild the learner's full weights bit for bit from the checkpoint
they started from; a version over another base is refused, naming both; the small decoder's
versions carry every tensor as before."""

from __future__ import annotations

import hashlib

import pytest
import torch
from vla_checkpoints import tiny_vla_checkpoint

from services.inference.config import ServeConfig
from services.inference.engine import PolicyEngine
from services.inference.follower import Health, WeightFollower
from services.inference.server import build_app
from services.learner.scaffold import LearnerScaffold
from services.store import WeightStore
from services.store.serialize import pack_tensors
from structrl.agent import Agent
from structrl.frozen_base import FROZEN_BASE, FrozenBase, tensors_digest

STATE_DIM = 9


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[tuple[str, int], str]:
    """Tiny pi0 / pi0.5 checkpoints by (family, seed): two seeds give two different frozen VLMs."""
    root = tmp_path_factory.mktemp("frozen-base")
    return {(f, s): str(tiny_vla_checkpoint(root / f"{f}-{s}", family=f, state_dim=STATE_DIM, seed=s))
            for f in ("pi0", "pi05") for s in (0, 1)}  # fmt: skip


def _trained(path: str) -> Agent:
    """The checkpoint's agent with every trainable tensor moved (as an update moves them)."""
    agent = Agent.from_checkpoint(path)
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for p in agent.parameters():
            if p.requires_grad:
                p.add_(torch.randn(p.shape, generator=g) * 0.01)
    return agent


def _assert_bit_identical(got: dict[str, torch.Tensor], want: dict[str, torch.Tensor]) -> None:
    assert got.keys() == want.keys()
    for k, v in want.items():
        assert got[k].dtype == v.dtype and torch.equal(got[k], v), k


def test_the_digest_is_an_independent_sha256_of_names_dtypes_shapes_and_bytes():
    tensors = {"b": torch.arange(6, dtype=torch.float32).reshape(2, 3), "a": torch.tensor([1, 2], dtype=torch.int16)}
    h = hashlib.sha256()
    h.update(b'["a", "torch.int16", [2]]' + (1).to_bytes(2, "little") + (2).to_bytes(2, "little"))
    h.update(b'["b", "torch.float32", [2, 3]]' + tensors["b"].numpy().tobytes())
    assert tensors_digest(tensors) == h.hexdigest()
    assert tensors_digest({**tensors, "b": tensors["b"].t().contiguous().t()}) == h.hexdigest()  # layout-free
    assert tensors_digest({**tensors, "b": tensors["b"].reshape(3, 2)}) != h.hexdigest()
    assert tensors_digest({**tensors, "b": tensors["b"].double()}) != h.hexdigest()
    with pytest.raises(ValueError, match=r"frozen_base.sha256: expected 64 hex digits"):
        FrozenBase.from_dict({"sha256": "abc", "tensors": 1, "bytes": 4})


@pytest.mark.parametrize("family", ["pi0", "pi05"])
def test_a_frozen_vlm_version_carries_the_trainable_share_and_readers_rebuild_the_learners_weights(
    checkpoints, redis_client, tmp_path, family
):
    path = checkpoints[(family, 0)]
    learner = _trained(path)
    frozen = learner.frozen_names()
    assert frozen and all(k.startswith("model.paligemma.") for k in frozen)
    assert frozen == sorted(k for k in learner.state_dict() if k.startswith("model.paligemma."))
    # published the way the PPO and AWAC services publish
    scaffold = LearnerScaffold("learner", client=redis_client, run_id="run", run_dir=tmp_path, device="cpu")
    assert scaffold.publish(learner) == 1
    store = WeightStore(redis_client, "run")
    info = store.info(1)
    full = learner.tensors()
    shipped, _ = learner.versioned()
    assert set(shipped) == set(full) - set(frozen)
    assert info.size == len(pack_tensors(shipped)) < len(pack_tensors(full))
    trainable = sum(t.nbytes for t in shipped.values())
    assert trainable <= info.size < trainable + 64 * 1024  # the tensors plus the safetensors header
    base = FrozenBase.from_dict(info.config[FROZEN_BASE])
    assert base == FrozenBase.of({k: full[k] for k in frozen}) and base.tensors == len(frozen)
    assert base.bytes == sum(full[k].nbytes for k in frozen)
    assert {k: v for k, v in info.config.items() if k != FROZEN_BASE} == learner.config_dict()

    # the inference server's follower: a server started from the run's checkpoint
    engine = PolicyEngine(Agent.from_checkpoint(path), version=0)
    follower = WeightFollower(store, engine.install, lambda: engine.version, Health(), poll_s=0.1)
    assert follower.step(1.0) and engine.version == 1
    _assert_bit_identical(engine._active.tensors(), full)
    # a rollout worker's (and the evaluator's) load into the agent it built from the checkpoint
    worker = Agent.from_checkpoint(path)
    worker.load_versioned(*store.load()[1:])
    _assert_bit_identical(worker.tensors(), full)
    # the next version swaps into the server's spare agent (built from the version's config)
    with torch.no_grad():
        learner.model.action_out_proj.bias.add_(1.0)
    assert scaffold.publish(learner) == 2 and follower.step(1.0) and engine.version == 2
    _assert_bit_identical(engine._active.tensors(), learner.tensors())


def test_a_version_over_another_frozen_base_is_refused_naming_both(checkpoints, redis_client, redis_url):
    other = _trained(checkpoints[("pi0", 1)])  # another VLM: the run started from another checkpoint
    store = WeightStore(redis_client, "run")
    tensors, config = other.versioned()
    store.publish(tensors, config=config, version=1)
    served = Agent.from_checkpoint(checkpoints[("pi0", 0)])
    before = served.tensors()
    mine = served.frozen_base(tuple(served.frozen_names()))
    theirs = FrozenBase.from_dict(config[FROZEN_BASE])
    assert mine != theirs
    message = (
        rf"another frozen base \(sha256 {theirs.sha256[:12]}.*\) than this process holds "
        rf"\(sha256 {mine.sha256[:12]}"
    )
    with pytest.raises(ValueError, match=message):
        served.load_versioned(*store.load()[1:])
    _assert_bit_identical(served.tensors(), before)  # nothing loaded
    engine = PolicyEngine(served, version=0)
    health = Health()
    follower = WeightFollower(store, engine.install, lambda: engine.version, health, poll_s=0.1)
    with pytest.raises(ValueError, match="another frozen base"):
        follower.step(1.0)
    assert engine.version == 0 and "another frozen base" in health.weights_error
    _assert_bit_identical(engine._active.tensors(), before)
    assert not follower.step(0.2)  # the refused version is not tried again
    # a server following the run without the checkpoint has no base to put under the version
    with pytest.raises(ValueError, match=r"publishes the trainable tensors only.*--checkpoint"):
        build_app(ServeConfig(run="run", wait_for_weights_s=1.0), redis_url=redis_url)


def test_the_small_decoders_versions_carry_every_tensor_as_before(tiny_checkpoint, redis_client, redis_url, tmp_path):
    learner = _trained(tiny_checkpoint("PushCube-v1", state_dim=STATE_DIM))
    assert learner.frozen_names() == []
    tensors, config = learner.versioned()
    assert FROZEN_BASE not in config and config == learner.config_dict()
    _assert_bit_identical(tensors, learner.tensors())
    scaffold = LearnerScaffold("learner", client=redis_client, run_id="run", run_dir=tmp_path, device="cpu")
    scaffold.publish(learner)
    store = WeightStore(redis_client, "run")
    assert store.info(1).size == len(pack_tensors(learner.tensors()))
    engine = PolicyEngine(Agent.from_checkpoint(tiny_checkpoint("PushCube-v1", state_dim=STATE_DIM)), version=0)
    assert WeightFollower(store, engine.install, lambda: engine.version, Health()).step(1.0)
    _assert_bit_identical(engine._active.tensors(), learner.tensors())
    # a server following the run alone builds the policy from the version, as before
    assert build_app(ServeConfig(run="run", wait_for_weights_s=1.0), redis_url=redis_url) is not None


def test_the_server_takes_versions_whose_tokenizer_copy_lies_elsewhere_and_names_another_methods_heads(
    checkpoints, tmp_path
):
    """A learner resumed from its own checkpoint names its own tokenizer copy: the server, started
    from the SFT checkpoint, serves its versions all the same (the place is not the model). A version
    of another exploration method is refused for its heads, not blamed on the frozen base."""
    from services.inference.engine import _architecture
    from services.presets import method

    learner = _trained(checkpoints[("pi0", 0)])
    tensors, config = learner.versioned()
    moved = {**config, "model": {**config["model"], "tokenizer": {"kind": "tokenizer_json", "path": "/a/tok.json",
                                                                  "sha256": "ab"}}}  # fmt: skip
    served = {**config, "model": {**config["model"], "tokenizer": {**moved["model"]["tokenizer"], "path": "/b/t.json"}}}
    assert _architecture(moved) == _architecture(served)
    other = {**served, "model": {**served["model"], "tokenizer": {**served["model"]["tokenizer"], "sha256": "cd"}}}
    assert _architecture(other) != _architecture(served)  # another tokenizer file is another model

    gaussian = Agent.from_checkpoint(checkpoints[("pi0", 0)], method("gaussian", 0.2))
    with pytest.raises(ValueError) as refused:
        gaussian.load_versioned(tensors, config)  # the learner's structrl heads over the same base
    assert "frozen base" not in str(refused.value) and "scheme." in str(refused.value)
