"""Non-parametric baselines in the same API as the MCNN actor: 1-NN and VINN.

Both read ``observation`` and write ``action`` (and the nearest-neighbour diagnostics under
``("memory", ...)``), so recipes evaluate every method the same way. The MLP-BC baseline is
:class:`~torchrl_mcnn.modules.mlp.MLPBCActor`.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_mcnn.modules.nonparametric import NearestNeighborActor, VINNActor
    >>> obs, act = torch.randn(50, 3), torch.rand(50, 2)
    >>> nn1 = NearestNeighborActor(obs, act)
    >>> torch.equal(nn1(TensorDict({"observation": obs[:5]}, [5]))["action"], act[:5])
    True
    >>> vinn = VINNActor(obs, act, k=10)
    >>> vinn(TensorDict({"observation": obs[:5]}, [5]))["action"].shape
    torch.Size([5, 2])
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_mcnn.memories.bank import MemoryBank
from torchrl_mcnn.modules.mcnn import memory_key_path

__all__ = ["NearestNeighborActor", "VINNActor"]


def _dataset_bank(observations: torch.Tensor, actions: torch.Tensor, eps: float) -> MemoryBank:
    observations = torch.as_tensor(observations, dtype=torch.get_default_dtype())
    actions = torch.as_tensor(actions, dtype=torch.get_default_dtype())
    if observations.ndim != 2 or actions.ndim != 2 or observations.shape[0] != actions.shape[0]:
        raise ValueError(
            f"Expected observations (N, D) and actions (N, A) with the same N, got {tuple(observations.shape)} "
            f"and {tuple(actions.shape)}."
        )
    return MemoryBank.from_tensors(observations, actions, eps=eps)


class NearestNeighborActor(TensorDictModuleBase):
    """1-NN behaviour cloning: the action of the nearest dataset observation (z-scored L2).

    Args:
        observations: ``(N, D)`` the whole dataset's observations.
        actions: ``(N, A)`` their actions.
        eps: lower bound on the z-scoring scale.
        in_key / out_key / memory_key: tensordict keys.
    """

    def __init__(
        self,
        observations: torch.Tensor,
        actions: torch.Tensor,
        *,
        eps: float = 1e-3,
        in_key: NestedKey = "observation",
        out_key: NestedKey = "action",
        memory_key: NestedKey = "memory",
    ):
        super().__init__()
        self.memory_bank = _dataset_bank(observations, actions, eps)
        self.in_keys = [in_key]
        self.out_keys = [out_key, memory_key_path(memory_key, "index"), memory_key_path(memory_key, "distance")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        match = self.memory_bank.lookup(tensordict.get(self.in_keys[0]), key=str(self.in_keys[0]))
        tensordict.set(self.out_keys[0], match.action)
        tensordict.set(self.out_keys[1], match.index)
        tensordict.set(self.out_keys[2], match.distance.unsqueeze(-1))
        return tensordict


class VINNActor(TensorDictModuleBase):
    """VINN (Pari et al., 2021): a distance-weighted average of the ``k`` nearest actions.

    ``a = sum_i softmax(-d)_i a_i`` over the ``k`` (default 10) nearest dataset points in
    z-scored observation space.

    Args:
        observations: ``(N, D)``.
        actions: ``(N, A)``.
        k: neighbours (clipped to N).
        eps / in_key / out_key / memory_key: as in :class:`NearestNeighborActor`.
    """

    def __init__(
        self,
        observations: torch.Tensor,
        actions: torch.Tensor,
        *,
        k: int = 10,
        eps: float = 1e-3,
        in_key: NestedKey = "observation",
        out_key: NestedKey = "action",
        memory_key: NestedKey = "memory",
    ):
        super().__init__()
        if k < 1:
            raise ValueError(f"VINNActor: k must be >= 1, got {k}.")
        self.memory_bank = _dataset_bank(observations, actions, eps)
        self.k = min(int(k), self.memory_bank.num_memories)
        self.in_keys = [in_key]
        self.out_keys = [out_key, memory_key_path(memory_key, "index"), memory_key_path(memory_key, "distance")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        idx, dist = self.memory_bank.knn(tensordict.get(self.in_keys[0]), self.k, key=str(self.in_keys[0]))
        weights = torch.softmax(-dist, dim=-1)
        actions = self.memory_bank.actions[idx]
        tensordict.set(self.out_keys[0], (weights.unsqueeze(-1) * actions).sum(-2))
        tensordict.set(self.out_keys[1], idx[..., 0])
        tensordict.set(self.out_keys[2], dist[..., :1])
        return tensordict
