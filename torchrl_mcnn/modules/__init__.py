"""TorchRL modules: the MCNN actor and its parts, the MLP-BC actor, the non-parametric baselines.

* :mod:`~torchrl_mcnn.modules.mcnn`: :class:`MCNNActor` (lookup, input scaler, backbone, blend);
* :mod:`~torchrl_mcnn.modules.mlp`: :class:`MLPBCActor`, :func:`make_mlp`;
* :mod:`~torchrl_mcnn.modules.normalization`: the networks' input and action normalization;
* :mod:`~torchrl_mcnn.modules.nonparametric`: :class:`NearestNeighborActor` (1-NN) and :class:`VINNActor`.
"""

from torchrl_mcnn.modules.mcnn import MCNNActor, MCNNBlend, MemoryLookup, knn_memory_term
from torchrl_mcnn.modules.mlp import MLPBCActor, make_mlp
from torchrl_mcnn.modules.nonparametric import NearestNeighborActor, VINNActor
from torchrl_mcnn.modules.normalization import (
    INPUT_NORMS,
    ActionScaler,
    ObservationScaler,
    input_normalization,
)

__all__ = [
    "MCNNActor",
    "MCNNBlend",
    "MemoryLookup",
    "knn_memory_term",
    "MLPBCActor",
    "make_mlp",
    "NearestNeighborActor",
    "VINNActor",
    "INPUT_NORMS",
    "ActionScaler",
    "ObservationScaler",
    "input_normalization",
]
