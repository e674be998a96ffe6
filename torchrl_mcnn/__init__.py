"""torchrl-mcnn: Memory-Consistent Neural Networks (Sridhar et al., ICLR 2024) for TorchRL.

The package follows TorchRL's namespaces; each layer imports only from the ones above it:

1. core math: :mod:`~torchrl_mcnn.functional` (the blend, the leaky clip, the beta schedule) and
   :mod:`~torchrl_mcnn.memories` (the bank, its search backends, the builders);
2. TorchRL modules: :mod:`~torchrl_mcnn.modules` (actors), :mod:`~torchrl_mcnn.objectives` (losses),
   :mod:`~torchrl_mcnn.envs.transforms` (the memory transform);
3. data and evaluation: :mod:`~torchrl_mcnn.tasks`, :mod:`~torchrl_mcnn.data`, :mod:`~torchrl_mcnn.envs`,
   :mod:`~torchrl_mcnn.evaluation`, :mod:`~torchrl_mcnn.selection`, :mod:`~torchrl_mcnn.rendering`;
4. recipes (``recipes/``).
"""

from __future__ import annotations

from torchrl_mcnn.envs.transforms import MemoryTransform
from torchrl_mcnn.functional import beta_schedule, clip_beta, mcnn_blend
from torchrl_mcnn.memories.bank import MemoryBank, MemoryMatch
from torchrl_mcnn.memories.builders import build_memories
from torchrl_mcnn.modules.mcnn import MCNNActor, MemoryLookup
from torchrl_mcnn.modules.mlp import MLPBCActor, make_mlp
from torchrl_mcnn.modules.nonparametric import NearestNeighborActor, VINNActor
from torchrl_mcnn.objectives.mcnn import MCNNLoss

__version__ = "0.1.0"

__all__ = [
    "MCNNActor",
    "MLPBCActor",
    "MemoryLookup",
    "make_mlp",
    "NearestNeighborActor",
    "VINNActor",
    "build_memories",
    "beta_schedule",
    "clip_beta",
    "mcnn_blend",
    "MCNNLoss",
    "MemoryBank",
    "MemoryMatch",
    "MemoryTransform",
]
