"""Memories: the bank an MCNN policy remembers, how it is searched and how it is built.

* :mod:`~torchrl_mcnn.memories.bank`: :class:`MemoryBank` (memories, their normalization, nearest-memory search);
* :mod:`~torchrl_mcnn.memories.search`: search backends for large banks (exact, faiss, torch IVF);
* :mod:`~torchrl_mcnn.memories.builders`: :func:`build_memories`, which runs one of
  :mod:`~torchrl_mcnn.memories.neural_gas` (the paper's), :mod:`~torchrl_mcnn.memories.kmeans` or a random
  subset, then :mod:`~torchrl_mcnn.memories.snapping` to real dataset points;
  :mod:`~torchrl_mcnn.memories.ivf` is the inverted-file index the builders use on large problems.
"""

from torchrl_mcnn.memories.bank import EpisodeFilter, Eviction, MemoryBank, MemoryMatch, nearest_neighbors
from torchrl_mcnn.memories.builders import (
    BuilderName,
    IVFIndex,
    build_memories,
    kmeans,
    kmeans_plusplus,
    neural_gas,
    quantization_error,
    snap_to_data,
)

__all__ = [
    "MemoryBank",
    "MemoryMatch",
    "nearest_neighbors",
    "EpisodeFilter",
    "Eviction",
    "BuilderName",
    "IVFIndex",
    "build_memories",
    "kmeans",
    "kmeans_plusplus",
    "neural_gas",
    "quantization_error",
    "snap_to_data",
]
