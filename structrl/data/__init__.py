"""Demonstrations (motion planning), datasets, normalisation statistics."""

from structrl.data.dataset import ChunkBatch, DemoFileError, DemoSet, Trajectory, chunk_pairs, load_demos, make_chunk_batch
from structrl.data.normalize import NormStats

__all__ = [
    "ChunkBatch",
    "DemoFileError",
    "DemoSet",
    "NormStats",
    "Trajectory",
    "chunk_pairs",
    "load_demos",
    "make_chunk_batch",
]
