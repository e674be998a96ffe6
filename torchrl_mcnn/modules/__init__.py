"""TorchRL modules: the MCNN actor and its parts, the MLP-BC actor, the non-parametric baselines.

* :mod:`~torchrl_mcnn.modules.mcnn`: :class:`MCNNActor` (lookup, input scaler, backbone, blend);
* :mod:`~torchrl_mcnn.modules.mlp`: :class:`MLPBCActor`, :func:`make_mlp`;
* :mod:`~torchrl_mcnn.modules.normalization`: the networks' input and action normalization;
* :mod:`~torchrl_mcnn.modules.nonparametric`: :class:`NearestNeighborActor` (1-NN) and :class:`VINNActor`;
* :mod:`~torchrl_mcnn.modules.diffusion`: Diffusion-BC (epsilon or x0) and MCNN+Diffusion (the x0 blended at
  every denoising step), plus a factory for TorchRL's own ``DiffusionActor``;
* :mod:`~torchrl_mcnn.modules.bet`: behaviour transformers (BeT) and MCNN+BeT (the bin offset blended);
* :mod:`~torchrl_mcnn.modules.probabilistic`: :class:`ProbabilisticMCNNActor` for SAC / IQL / CQL fine-tuning,
  :class:`LambdaSchedule` and :func:`share_memories`;
* :mod:`~torchrl_mcnn.modules.wrapper`: :class:`MCNNPolicyWrapper` (memories around any trained policy's action);
* :mod:`~torchrl_mcnn.modules.trust_region`: :class:`TrustRegionActor` (the action within a radius of a frozen
  snapshot: offline-to-online fine-tuning of a deterministic actor);
* :mod:`~torchrl_mcnn.modules.chunking`: :class:`TemporalEnsemble` and :class:`ActionChunkPolicy` (action chunks
  executed with ACT's temporal ensemble, around any actor);
* :mod:`~torchrl_mcnn.modules.dynamics`: :class:`DynamicsModel` fitted on demonstrations, for the closed-loop
  holdout criterion of :mod:`~torchrl_mcnn.selection`.
"""

from torchrl_mcnn.modules.bet import BeTActor, MCNNBeTActor, fit_action_bins, make_bet_env_transform
from torchrl_mcnn.modules.chunking import ActionChunkPolicy, TemporalEnsemble
from torchrl_mcnn.modules.diffusion import (
    DDPMSchedule,
    DiffusionDenoiser,
    DiffusionPolicyActor,
    MCNNDiffusionActor,
    make_torchrl_diffusion_actor,
)
from torchrl_mcnn.modules.dynamics import DynamicsModel, fit_dynamics_model, one_step_error
from torchrl_mcnn.modules.mcnn import MCNNActor, MCNNBlend, MemoryLookup, knn_memory_term
from torchrl_mcnn.modules.mlp import MLPBCActor, make_mlp
from torchrl_mcnn.modules.nonparametric import NearestNeighborActor, VINNActor
from torchrl_mcnn.modules.normalization import (
    INPUT_NORMS,
    ActionScaler,
    ObservationScaler,
    input_normalization,
)
from torchrl_mcnn.modules.probabilistic import LambdaSchedule, ProbabilisticMCNNActor, share_memories
from torchrl_mcnn.modules.trust_region import TrustRegionActor
from torchrl_mcnn.modules.wrapper import MCNNPolicyWrapper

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
    "BeTActor",
    "MCNNBeTActor",
    "fit_action_bins",
    "make_bet_env_transform",
    "DDPMSchedule",
    "DiffusionDenoiser",
    "DiffusionPolicyActor",
    "MCNNDiffusionActor",
    "make_torchrl_diffusion_actor",
    "LambdaSchedule",
    "ProbabilisticMCNNActor",
    "share_memories",
    "TrustRegionActor",
    "MCNNPolicyWrapper",
    "ActionChunkPolicy",
    "TemporalEnsemble",
    "DynamicsModel",
    "fit_dynamics_model",
    "one_step_error",
]
