"""The memory bank: memory observations and actions, their normalization, and exact nearest-memory search.

Examples:
    >>> import torch
    >>> from torchrl_mcnn.memory_bank import MemoryBank
    >>> obs = torch.tensor([[0.0, 0.0], [1.0, 1.0], [4.0, 0.0]])
    >>> act = torch.tensor([[-1.0], [0.0], [1.0]])
    >>> bank = MemoryBank.from_tensors(obs, act)
    >>> match = bank.lookup(torch.tensor([[3.9, 0.1], [0.0, 0.0]]))
    >>> match.index.tolist(), match.action.squeeze(-1).tolist()
    ([2, 0], [1.0, -1.0])
    >>> float(match.distance[1])
    0.0
"""

from __future__ import annotations

import logging
from typing import Literal, NamedTuple

import torch
from torch import nn

__all__ = ["MemoryBank", "MemoryMatch", "DistanceSpace", "nearest_neighbors"]

logger = logging.getLogger(__name__)

DistanceSpace = Literal["normalized", "raw"]

#: Elements of the (chunk, M) score block computed at once (16 MB in float32): bounds memory on
#: large batches while keeping each block's matmul large enough to run at full speed.
_CHUNK_ELEMENTS = 1 << 22


class MemoryMatch(NamedTuple):
    """The result of :meth:`MemoryBank.lookup`, each with the query's leading batch shape.

    Attributes:
        index: ``(*B,)`` int64 index of the nearest memory.
        distance: ``(*B,)`` L2 distance to it in z-scored observation space.
        observation: ``(*B, D)`` the memory's (raw) observation.
        action: ``(*B, A)`` the memory's action (as stored: env units).
    """

    index: torch.Tensor
    distance: torch.Tensor
    observation: torch.Tensor
    action: torch.Tensor


def _sq_norms(x: torch.Tensor) -> torch.Tensor:
    return (x * x).sum(-1)


def nearest_neighbors(
    queries: torch.Tensor, base: torch.Tensor, k: int = 1, base_sq_norms: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact (exhaustive) k-nearest neighbours by L2 distance.

    Uses ``|q - m|^2 = |m|^2 - 2 q.m + |q|^2`` with one fused ``addmm`` per chunk of queries, then
    ``min`` (``k = 1``) or ``topk``; the returned distances are recomputed directly from the
    selected rows, so a query equal to a base row gets distance exactly 0.

    Args:
        queries: ``(N, D)``.
        base: ``(M, D)``.
        k: neighbours per query (``k <= M``).
        base_sq_norms: optional precomputed ``(M,)`` squared norms of ``base``.

    Returns:
        ``(index, distance)`` of shapes ``(N, k)``, sorted by increasing distance.
    """
    n, m = queries.shape[0], base.shape[0]
    if k > m:
        raise ValueError(f"nearest_neighbors: k={k} is larger than the number of base points ({m}).")
    if base_sq_norms is None:
        base_sq_norms = _sq_norms(base)
    rows = max(1, _CHUNK_ELEMENTS // max(m, 1))
    idx_out = torch.empty(n, k, dtype=torch.long, device=queries.device)
    base_t = base.t()
    for start in range(0, n, rows):
        q = queries[start : start + rows]
        # |m|^2 - 2 q.m (|q|^2 is constant per row and does not change the ranking)
        scores = torch.addmm(base_sq_norms, q, base_t, beta=1.0, alpha=-2.0)
        if k == 1:
            # min(dim).indices is about 3x faster than argmin(dim) on CPU here (same result)
            idx_out[start : start + rows, 0] = scores.min(dim=1).indices
        else:
            idx_out[start : start + rows] = scores.topk(k, dim=1, largest=False, sorted=True).indices
    dist = (queries.unsqueeze(1) - base[idx_out]).norm(dim=-1)
    if k > 1:
        # re-sort on the exact distances (the expansion can swap near-ties)
        dist, order = dist.sort(dim=1)
        idx_out = idx_out.gather(1, order)
    return idx_out, dist


class MemoryBank(nn.Module):
    """Memories of an MCNN policy: ``M`` dataset points with their actions.

    Holds, as buffers, the memory observations ``(M, D)`` and actions ``(M, A)``, the indices
    ``(M,)`` of the dataset points they came from, and the observation normalization
    ``loc``/``scale`` ``(D,)`` they were built with (``scale = max(std, eps)``, eps = 1e-3).

    Nearest-memory search is exact. ``distance_space`` says where the nearest memory is
    picked:

    * ``"normalized"`` (default): nearest in z-scored space, the space in which the weight
      ``w = exp(-lambda d)`` is computed. The selected memory is then always the one with the
      largest weight, which is what the blend assumes.
    * ``"raw"``: nearest on raw observations, as the official code does (``mems_obs/update_data.py``);
      ``d`` is still the z-scored distance to that memory, so large-scale dimensions decide the
      pick and the weight can be smaller than that of another memory.

    The bank follows the module's device and dtype (``bank.to(...)``, ``bank.double()``) and
    round-trips through ``state_dict`` (a bank of any size loads into an empty one).

    **Rebuilding.** :meth:`set_memories` replaces the memories. Lookups read the live tensors,
    not attributes that a functional call (e.g. torchrl's ``convert_to_functional`` in
    ``BCLoss``) may have swapped in, so a loss built before the rebuild sees the new memories.

    Args:
        obs_dim: observation size ``D`` (for an empty bank, e.g. before ``load_state_dict``).
        action_dim: action size ``A``.
        distance_space: see above.

    Examples:
        >>> import torch
        >>> bank = MemoryBank(obs_dim=3, action_dim=2)
        >>> bank.is_built
        False
        >>> bank.set_memories(torch.randn(5, 3), torch.rand(5, 2))
        >>> bank.num_memories, bank.obs_dim, bank.action_dim
        (5, 3, 2)
    """

    def __init__(self, obs_dim: int = 0, action_dim: int = 0, distance_space: DistanceSpace = "normalized"):
        super().__init__()
        if distance_space not in ("normalized", "raw"):
            raise ValueError(f"distance_space must be 'normalized' or 'raw', got {distance_space!r}.")
        self.distance_space = distance_space
        self.register_buffer("observations", torch.zeros(0, obs_dim))
        self.register_buffer("actions", torch.zeros(0, action_dim))
        self.register_buffer("indices", torch.zeros(0, dtype=torch.long))
        self.register_buffer("loc", torch.zeros(obs_dim))
        self.register_buffer("scale", torch.ones(obs_dim))
        self._live: dict[str, torch.Tensor] = {}
        self._sync()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_tensors(
        cls,
        observations: torch.Tensor,
        actions: torch.Tensor,
        indices: torch.Tensor | None = None,
        loc: torch.Tensor | None = None,
        scale: torch.Tensor | None = None,
        distance_space: DistanceSpace = "normalized",
        eps: float = 1e-3,
    ) -> MemoryBank:
        """A bank holding ``observations``/``actions``; ``loc``/``scale`` default to their own mean/std."""
        bank = cls(observations.shape[-1], actions.shape[-1], distance_space=distance_space)
        bank.set_memories(observations, actions, indices=indices, loc=loc, scale=scale, eps=eps)
        return bank

    def set_memories(
        self,
        observations: torch.Tensor,
        actions: torch.Tensor,
        indices: torch.Tensor | None = None,
        loc: torch.Tensor | None = None,
        scale: torch.Tensor | None = None,
        eps: float = 1e-3,
    ) -> None:
        """Replaces the memories (and, if given, the normalization).

        Args:
            observations: ``(M, D)`` memory observations (raw units).
            actions: ``(M, A)`` memory actions.
            indices: ``(M,)`` dataset indices; defaults to ``arange(M)``.
            loc: ``(D,)`` normalization mean; defaults to the current one if its size matches,
                else to ``observations.mean(0)``.
            scale: ``(D,)`` normalization scale; same default rule with ``std.clamp_min(eps)``.
            eps: lower bound on the scale.

        Raises:
            ValueError: on mismatched shapes, non-finite values or an empty set.
        """
        if observations.ndim != 2 or actions.ndim != 2:
            raise ValueError(
                f"set_memories: observations and actions must be 2-D (M, D) and (M, A); got "
                f"{tuple(observations.shape)} and {tuple(actions.shape)}."
            )
        m, d = observations.shape
        if actions.shape[0] != m:
            raise ValueError(
                f"set_memories: {m} observations but {actions.shape[0]} actions; they must pair up row by row."
            )
        if m == 0:
            raise ValueError("set_memories: got 0 memories; a memory bank needs at least one memory.")
        for name, t in (("observations", observations), ("actions", actions)):
            if not torch.isfinite(t).all():
                raise ValueError(f"set_memories: {name} contain NaN or inf; clean the dataset first.")
        dtype, device = self.observations.dtype, self.observations.device
        if indices is None:
            indices = torch.arange(m)
        if indices.shape != (m,):
            raise ValueError(f"set_memories: indices have shape {tuple(indices.shape)}, expected ({m},).")
        obs = observations.detach().to(device=device, dtype=dtype)
        if loc is None:
            loc = self.loc if self.loc.shape == (d,) and self.is_built else obs.mean(0)
        if scale is None:
            scale = self.scale if self.scale.shape == (d,) and self.is_built else obs.std(0, unbiased=False)
        loc = torch.as_tensor(loc).to(device=device, dtype=dtype)
        scale = torch.as_tensor(scale).to(device=device, dtype=dtype).clamp_min(eps)
        if loc.shape != (d,) or scale.shape != (d,):
            raise ValueError(
                f"set_memories: loc/scale have shapes {tuple(loc.shape)}/{tuple(scale.shape)}, expected ({d},)."
            )
        self.observations = obs
        self.actions = actions.detach().to(device=device, dtype=dtype)
        self.indices = indices.detach().to(device=device, dtype=torch.long)
        self.loc = loc
        self.scale = scale
        self._sync()
        logger.debug("MemoryBank: set %d memories of dim %d", m, d)

    # ------------------------------------------------------------------ live tensors
    def _sync(self) -> None:
        """Refreshes the live tensors (and the cached normalized memories) from the buffers."""
        obs = self.observations
        normed = (obs - self.loc) / self.scale if obs.shape[0] else obs
        space = normed if self.distance_space == "normalized" else obs
        self._live = {
            "observations": obs,
            "actions": self.actions,
            "indices": self.indices,
            "loc": self.loc,
            "scale": self.scale,
            "normed": normed,
            "search": space,
            "normed_sq": _sq_norms(normed),
        }
        # the search space is the normalized one by default: its norms are the same tensor
        self._live["search_sq"] = self._live["normed_sq"] if space is normed else _sq_norms(space)

    def _apply(self, fn, recurse: bool = True):
        out = super()._apply(fn, recurse)
        self._sync()
        return out

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        # Resize the buffers so a bank of any size loads into an empty (or differently sized) one.
        for name in ("observations", "actions", "indices", "loc", "scale"):
            key = prefix + name
            if key in state_dict:
                current = getattr(self, name)
                setattr(self, name, torch.empty_like(state_dict[key], dtype=current.dtype, device=current.device))
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        self._sync()

    # ------------------------------------------------------------------ properties
    @property
    def num_memories(self) -> int:
        return self._live["observations"].shape[0]

    @property
    def obs_dim(self) -> int:
        return self._live["observations"].shape[1]

    @property
    def action_dim(self) -> int:
        return self._live["actions"].shape[1]

    @property
    def is_built(self) -> bool:
        return self._live["observations"].shape[0] > 0

    def extra_repr(self) -> str:
        return (
            f"num_memories={self.num_memories}, obs_dim={self.obs_dim}, action_dim={self.action_dim}, "
            f"distance_space={self.distance_space!r}"
        )

    # ------------------------------------------------------------------ lookup
    def normalize(self, observation: torch.Tensor) -> torch.Tensor:
        """Z-scores observations with the bank's ``loc``/``scale``."""
        live = self._live
        return (observation - live["loc"]) / live["scale"]

    def check_observation(self, observation: torch.Tensor, key: str = "observation") -> None:
        """Raises a clear error if ``observation`` cannot be looked up in this bank.

        Raises:
            RuntimeError: if the bank is empty (not built yet).
            ValueError: on a wrong last dimension, a non-floating or mismatched dtype, a
                mismatched device, or NaN/inf values.
        """
        live = self._live
        if live["observations"].shape[0] == 0:
            raise RuntimeError(
                "MemoryBank is empty: build it first, e.g. `bank = build_memories(obs, actions)`, "
                "`actor.set_memories(bank)` or `MemoryTransform.init_memories(data)`."
            )
        d = live["observations"].shape[1]
        if observation.ndim == 0 or observation.shape[-1] != d:
            raise ValueError(
                f"{key!r} has shape {tuple(observation.shape)} but the memory bank holds observations of size "
                f"{d}: expected shape (*batch, {d})."
            )
        if observation.dtype != live["observations"].dtype:
            raise ValueError(
                f"{key!r} has dtype {observation.dtype} but the memory bank is {live['observations'].dtype}; "
                f"cast one of them (e.g. `bank.to({observation.dtype})`)."
            )
        if observation.device != live["observations"].device:
            raise ValueError(
                f"{key!r} is on {observation.device} but the memory bank is on {live['observations'].device}; "
                f"move the module with `.to(device)`."
            )
        if not torch.isfinite(observation).all():
            bad = (~torch.isfinite(observation)).nonzero()[0].tolist()
            raise ValueError(f"{key!r} contains NaN or inf (first at index {bad}); the lookup needs finite values.")

    def lookup(self, observation: torch.Tensor, key: str = "observation") -> MemoryMatch:
        """Exact nearest memory of each observation, over any leading batch shape.

        Args:
            observation: ``(*B, D)`` raw observations.
            key: the name used in error messages.

        Returns:
            A :class:`MemoryMatch` with leading shape ``*B``.
        """
        self.check_observation(observation, key)
        live = self._live
        batch = observation.shape[:-1]
        flat = observation.reshape(-1, observation.shape[-1])
        normed = (flat - live["loc"]) / live["scale"]
        query = normed if self.distance_space == "normalized" else flat
        if flat.shape[0] == 1:
            # B = 1: a single fused matvec, no chunking machinery
            scores = torch.addmv(live["search_sq"], live["search"], query[0], beta=1.0, alpha=-2.0)
            idx = scores.min(dim=0).indices.reshape(1)
        else:
            idx = nearest_neighbors(query, live["search"], 1, live["search_sq"])[0].squeeze(1)
        distance = (normed - live["normed"][idx]).norm(dim=-1)
        return MemoryMatch(
            index=idx.reshape(batch),
            distance=distance.reshape(batch),
            observation=live["observations"][idx].reshape(*batch, -1),
            action=live["actions"][idx].reshape(*batch, -1),
        )

    def knn(self, observation: torch.Tensor, k: int, key: str = "observation") -> tuple[torch.Tensor, torch.Tensor]:
        """The ``k`` nearest memories (z-scored L2), sorted: ``(index, distance)`` of shape ``(*B, k)``."""
        self.check_observation(observation, key)
        if k < 1 or k > self.num_memories:
            raise ValueError(f"knn: k must be in [1, {self.num_memories}], got {k}.")
        live = self._live
        batch = observation.shape[:-1]
        normed = self.normalize(observation.reshape(-1, observation.shape[-1]))
        idx, dist = nearest_neighbors(normed, live["normed"], k, live["normed_sq"])
        return idx.reshape(*batch, k), dist.reshape(*batch, k)

    def forward(self, observation: torch.Tensor) -> MemoryMatch:
        return self.lookup(observation)
