"""Redis stores behind narrow interfaces: weights, rollout queue, replay buffers, run registry.

Every store takes a `redis.Redis` client (decode_responses=False, see `connect`) in its
constructor; nothing here holds a module-level connection. Nothing stored is pickled:
arrays travel as msgpack with raw buffers, weights as safetensors bytes.
"""

from services.store.images import ImageCodec
from services.store.local_redis import RedisServerError, connect, local_redis_server
from services.store.registry import STATUSES, RunRegistry
from services.store.replay import Draw, MixedSampler, ReplayBuffer, ReplayMemory, ReplayMemoryError
from services.store.rollouts import RolloutBatch, RolloutQueue
from services.store.serialize import (
    SerializationError,
    pack_arrays,
    pack_rows,
    pack_tensors,
    unpack_arrays,
    unpack_tensors,
)
from services.store.weights import WeightInfo, WeightStore, WeightStoreError

__all__ = [
    "STATUSES",
    "Draw",
    "ImageCodec",
    "MixedSampler",
    "RedisServerError",
    "ReplayBuffer",
    "ReplayMemory",
    "ReplayMemoryError",
    "RolloutBatch",
    "RolloutQueue",
    "RunRegistry",
    "SerializationError",
    "WeightInfo",
    "WeightStore",
    "WeightStoreError",
    "connect",
    "local_redis_server",
    "pack_arrays",
    "pack_rows",
    "pack_tensors",
    "unpack_arrays",
    "unpack_tensors",
]
