"""torchrl-mcnn: Memory-Consistent Neural Networks (Sridhar et al., ICLR 2024) for TorchRL.

The layers, each importing only from the ones above it:

1. core math: :mod:`~torchrl_mcnn.functional`, :mod:`~torchrl_mcnn.memory_bank`, :mod:`~torchrl_mcnn.builders`;
2. TorchRL modules: :mod:`~torchrl_mcnn.actor`, :mod:`~torchrl_mcnn.transform`, :mod:`~torchrl_mcnn.loss`,
   :mod:`~torchrl_mcnn.baselines`;
3. data and evaluation: :mod:`~torchrl_mcnn.tasks`, :mod:`~torchrl_mcnn.data`, :mod:`~torchrl_mcnn.envs`,
   :mod:`~torchrl_mcnn.evaluation`;
4. recipes (``recipes/``).
"""

from __future__ import annotations

from torchrl_mcnn.actor import MCNNActor, MemoryLookup, MLPBCActor, make_mlp
from torchrl_mcnn.baselines import NearestNeighborActor, VINNActor
from torchrl_mcnn.builders import build_memories
from torchrl_mcnn.functional import beta_schedule, clip_beta, mcnn_blend
from torchrl_mcnn.loss import MCNNLoss
from torchrl_mcnn.memory_bank import MemoryBank, MemoryMatch
from torchrl_mcnn.transform import MemoryTransform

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
