"""The memory bank: memory observations and actions, their normalization, and exact nearest-memory search.

Examples:
    >>> import torch
    >>> from torchrl_mcnn.memories.bank import MemoryBank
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

import copy
import logging
from collections.abc import Mapping
from typing import Literal, NamedTuple

import torch
from torch import nn

__all__ = ["MemoryBank", "MemoryMatch", "DistanceSpace", "nearest_neighbors", "load_or_restore"]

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

    **State, and what is derived from it.** The search tensors (the z-scored memories and the
    squared norms of the search space) are *non-persistent buffers*: they are not in the
    ``state_dict`` (a checkpoint holds only the five tensors above and ``distance_space``), but
    they travel with every other buffer through ``TensorDict.from_module``, ``to_module``, the
    functional copies of torchrl losses and collector weight syncs. Before every lookup the bank
    compares the identity, version counter, shape, dtype and device of the tensors it is about to
    read with those it last derived from, and recomputes the search tensors (in place, so every
    holder of a shared copy sees them) when anything changed: after ``load_state_dict``, an
    in-place ``copy_``/``update_``, a ``to_module`` swap, ``.to(device)`` or ``.double()``, the
    lookup is exact. Writes through ``.data`` bypass version counters; they are safe when they
    copy a whole module state (derived buffers included, as ``from_module(...).data.update_`` and
    weight syncs do), but a write to ``observations.data`` alone is not detected: change memories
    with :meth:`set_memories` or ``load_state_dict``.

    **Rebuilding.** :meth:`set_memories` replaces the memories. Same-size memories are copied in
    place, so a loss that holds a functional copy of the bank (``BCLoss``, :class:`MCNNLoss`)
    sees them. A new size must reallocate: a copy made before that is then *stale*, and a lookup
    through it raises (its ``size`` buffer, shared in place, no longer matches its
    ``observations``); :class:`~torchrl_mcnn.objectives.mcnn.MCNNLoss` re-points its copy by itself.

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
        >>> restored = MemoryBank.from_state_dict(bank.state_dict())
        >>> torch.equal(restored.observations, bank.observations)
        True
    """

    _STATE = ("observations", "actions", "indices", "loc", "scale")
    _DERIVED = ("normed_observations", "search_sq_norms")

    def __init__(
        self,
        obs_dim: int = 0,
        action_dim: int = 0,
        distance_space: DistanceSpace = "normalized",
        search_backend: str = "exact",
        search_options: Mapping | None = None,
    ):
        super().__init__()
        _check_distance_space(distance_space)
        self.distance_space = distance_space
        self.set_search_backend(search_backend, **dict(search_options or {}))
        self.register_buffer("observations", torch.zeros(0, obs_dim))
        self.register_buffer("actions", torch.zeros(0, action_dim))
        self.register_buffer("indices", torch.zeros(0, dtype=torch.long))
        self.register_buffer("loc", torch.zeros(obs_dim))
        self.register_buffer("scale", torch.ones(obs_dim))
        # derived, recomputed whenever the state changes (see the class docstring)
        self.register_buffer("normed_observations", torch.zeros(0, obs_dim), persistent=False)
        self.register_buffer("search_sq_norms", torch.zeros(0), persistent=False)
        # M, written in place on every resize so that a stale functional copy can tell
        self.register_buffer("size", torch.zeros((), dtype=torch.long), persistent=False)
        self._derived_key: tuple | None = None
        self._refresh()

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

    @classmethod
    def from_state_dict(cls, state_dict: Mapping[str, torch.Tensor], prefix: str = "") -> MemoryBank:
        """A bank sized and filled from a saved ``state_dict`` (its own, or an actor's with ``prefix``).

        Args:
            state_dict: a mapping holding ``{prefix}observations``, ``actions``, ``indices``, ``loc``,
                ``scale`` (and ``_extra_state`` with the distance space, when saved by this version).
            prefix: e.g. ``"module.0.memory_bank."`` for an :class:`~torchrl_mcnn.modules.mcnn.MCNNActor`'s.

        Raises:
            KeyError: naming the missing key.
            RuntimeError: if the saved state is not a valid bank (see :meth:`load_state_dict`).
        """
        for name in cls._STATE:
            if prefix + name not in state_dict:
                raise KeyError(
                    f"MemoryBank.from_state_dict: no {prefix + name!r} in the state_dict "
                    f"(keys: {sorted(state_dict)[:8]}...); pass the right prefix."
                )
        obs, act = state_dict[prefix + "observations"], state_dict[prefix + "actions"]
        extra = state_dict.get(prefix + "_extra_state") or {}
        space = extra.get("distance_space", "normalized") if isinstance(extra, Mapping) else "normalized"
        bank = cls(obs.shape[-1], act.shape[-1], distance_space=space)
        if obs.is_floating_point():
            bank.to(obs.dtype)
        sub = {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}
        bank.load_state_dict(sub)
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

        An empty bank takes the floating dtype of ``observations`` (a float64 dataset gives a
        float64 bank); a built one keeps its dtype and casts the new memories to it.

        Args:
            observations: ``(M, D)`` memory observations (raw units).
            actions: ``(M, A)`` memory actions.
            indices: ``(M,)`` dataset indices; defaults to ``arange(M)``.
            loc: ``(D,)`` normalization mean; defaults to the current one if its size matches,
                else to ``observations.mean(0)``.
            scale: ``(D,)`` normalization scale; same default rule with ``std.clamp_min(eps)``.
            eps: lower bound on the scale.

        Raises:
            ValueError: on mismatched shapes, non-finite values, a non-positive scale or an empty set.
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
        device = self.observations.device
        if self.is_built or not observations.is_floating_point():
            dtype = self.observations.dtype
        else:
            dtype = observations.dtype
        if indices is None:
            indices = torch.arange(m)
        indices = torch.as_tensor(indices)
        if indices.shape != (m,):
            raise ValueError(f"set_memories: indices have shape {tuple(indices.shape)}, expected ({m},).")
        obs = observations.detach().to(device=device, dtype=dtype)
        if loc is None:
            loc = self.loc if self.loc.shape == (d,) and self.is_built else obs.mean(0)
        if scale is None:
            scale = self.scale if self.scale.shape == (d,) and self.is_built else obs.std(0, unbiased=False)
        loc = torch.as_tensor(loc).detach().to(device=device, dtype=dtype)
        scale = torch.as_tensor(scale).detach().to(device=device, dtype=dtype)
        if eps > 0:
            scale = scale.clamp_min(eps)
        state = {
            "observations": obs,
            "actions": actions.detach().to(device=device, dtype=dtype),
            "indices": indices.detach().to(device=device, dtype=torch.long),
            "loc": loc,
            "scale": scale,
        }
        problem = _state_problem(state)
        if problem:
            raise ValueError(f"set_memories: {problem}")
        self._assign_state(state)
        logger.debug("MemoryBank: set %d memories of dim %d", m, d)

    def _assign_state(self, state: Mapping[str, torch.Tensor]) -> None:
        """Writes validated state: in place where shapes and dtypes match (shared copies see it)."""
        with torch.no_grad():
            for name in self._STATE:
                current, new = getattr(self, name), state[name]
                if current.shape == new.shape and current.dtype == new.dtype and current.device == new.device:
                    current.copy_(new)
                else:
                    setattr(self, name, new.clone())
        self._refresh(force=True)

    def set_search_backend(self, backend: str = "exact", **options) -> None:
        """How lookups search: ``"exact"`` (default), ``"faiss"`` / ``"ivf"`` (approximate, for large banks) or ``"auto"``.

        See :mod:`torchrl_mcnn.memories.search` (recall, speed and the size above which ``"auto"`` leaves the
        exact search). An approximate index is derived state like the others: it is rebuilt whenever
        the search tensors change. Keep approximate backends for evaluation and the transform; a loss
        swaps tensors in at every step, which would rebuild the index each time.

        Raises:
            ValueError: for an unknown backend; ImportError (naming ``faiss-cpu``) if faiss is missing.
        """
        from torchrl_mcnn.memories.search import IndexCache, make_index

        make_index(backend, num_points=0, **options)  # validates the name and the options now, not at first lookup
        self.search_backend = backend
        self._search_cache = IndexCache(backend, **options)

    # ------------------------------------------------------------------ derived state
    def _state_key(self) -> tuple:
        return tuple(
            (id(t), t.data_ptr(), t._version, t.shape, t.dtype, t.device)
            for t in (self.observations, self.loc, self.scale, self.normed_observations, self.search_sq_norms)
        )

    def _refresh(self, force: bool = False) -> None:
        """Recomputes the search tensors if the tensors they derive from changed (or ``force``).

        Raises:
            RuntimeError: if this module holds a stale copy of a bank that was resized since.
        """
        obs = self.observations
        m = obs.shape[0]
        size = self.size
        if not force and int(size) != m:
            raise RuntimeError(
                f"MemoryBank: this copy of the bank holds {m} memories but the bank was rebuilt with "
                f"{int(size)}: a module (e.g. a loss built with convert_to_functional) kept the tensors of "
                "the old memories. Rebuild that module after changing the number of memories (MCNNLoss "
                "follows its actor by itself)."
            )
        if not force and self._derived_key == self._state_key():
            return
        with torch.no_grad():
            normed = (obs - self.loc) / self.scale if m else obs.clone()
            search = normed if self.distance_space == "normalized" else obs
            sq = _sq_norms(search)
            for name, value in (("normed_observations", normed), ("search_sq_norms", sq)):
                current = getattr(self, name)
                if current.shape == value.shape and current.dtype == value.dtype and current.device == value.device:
                    current.copy_(value)
                else:
                    setattr(self, name, value)
            if int(size) != m:
                size.fill_(m)
        self._derived_key = self._state_key()

    def _search_tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(normed, search, search_sq)``, fresh (see :meth:`_refresh`)."""
        self._refresh()
        normed = self.normed_observations
        search = normed if self.distance_space == "normalized" else self.observations
        return normed, search, self.search_sq_norms

    def _apply(self, fn, recurse: bool = True):
        out = super()._apply(fn, recurse)
        self._refresh(force=True)
        return out

    def get_extra_state(self) -> dict:
        return {"distance_space": self.distance_space, "search_backend": self.search_backend}

    def set_extra_state(self, state) -> None:
        space = state.get("distance_space") if isinstance(state, Mapping) else None
        _check_distance_space(space)
        self.distance_space = space
        backend = state.get("search_backend", "exact")
        if backend != self.search_backend:  # options (e.g. calibration queries) are not saved: defaults
            self.set_search_backend(backend)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        # Validate the saved bank as a whole before writing anything; then resize the buffers so
        # that a bank of any size loads into an empty (or differently sized) one.
        present = {name: state_dict[prefix + name] for name in self._STATE if prefix + name in state_dict}
        if present:
            lacking = [prefix + name for name in self._STATE if name not in present]
            if lacking:
                problem = f"it lacks {lacking} (a bank is saved and loaded as a whole)"
            elif not all(isinstance(v, torch.Tensor) for v in present.values()):
                problem = "its entries must be tensors"
            elif not present["observations"].is_floating_point():
                problem = f"observations have dtype {present['observations'].dtype}, expected a floating dtype"
            else:
                problem = _state_problem(present, allow_empty=True)
            if problem:
                error_msgs.append(f"MemoryBank at {prefix or '<root>'!r}: the saved bank is not valid: {problem}")
                return
            for name, value in present.items():
                current = getattr(self, name)
                if current.shape != value.shape:
                    setattr(self, name, torch.empty(value.shape, dtype=current.dtype, device=current.device))
        n_missing = len(missing_keys)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        extra_key = prefix + "_extra_state"
        if extra_key not in state_dict and extra_key in missing_keys[n_missing:]:
            missing_keys.remove(extra_key)  # checkpoints of earlier versions: distance_space stays as built
        self._refresh(force=True)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """``nn.Module.load_state_dict`` that validates the saved bank and changes nothing if loading fails."""
        return load_or_restore(self, super().load_state_dict, state_dict, strict=strict, assign=assign)

    # ------------------------------------------------------------------ properties
    @property
    def num_memories(self) -> int:
        return self.observations.shape[0]

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def action_dim(self) -> int:
        return self.actions.shape[1]

    @property
    def is_built(self) -> bool:
        return self.observations.shape[0] > 0

    def extra_repr(self) -> str:
        return (
            f"num_memories={self.num_memories}, obs_dim={self.obs_dim}, action_dim={self.action_dim}, "
            f"distance_space={self.distance_space!r}"
        )

    # ------------------------------------------------------------------ lookup
    def normalize(self, observation: torch.Tensor) -> torch.Tensor:
        """Z-scores observations with the bank's ``loc``/``scale``."""
        return (observation - self.loc) / self.scale

    def check_observation(self, observation: torch.Tensor, key: str = "observation") -> None:
        """Raises a clear error if ``observation`` cannot be looked up in this bank.

        Raises:
            RuntimeError: if the bank is empty (not built yet).
            ValueError: on a wrong last dimension, a non-floating or mismatched dtype, a
                mismatched device, or NaN/inf values.
        """
        obs_buf = self.observations
        if obs_buf.shape[0] == 0:
            raise RuntimeError(
                "MemoryBank is empty: build it first, e.g. `bank = build_memories(obs, actions)`, "
                "`actor.set_memories(bank)` or `MemoryTransform.init_memories(data)`."
            )
        d = obs_buf.shape[1]
        if not isinstance(observation, torch.Tensor):
            raise TypeError(f"{key!r} must be a torch.Tensor, got {type(observation).__name__}.")
        if observation.ndim == 0 or observation.shape[-1] != d:
            raise ValueError(
                f"{key!r} has shape {tuple(observation.shape)} but the memory bank holds observations of size "
                f"{d}: expected shape (*batch, {d})."
            )
        if observation.dtype != obs_buf.dtype:
            if not observation.is_floating_point():
                hint = f"cast the observation to the bank's dtype (`obs.to({obs_buf.dtype})`)"
            else:
                hint = f"cast one of them (`obs.to({obs_buf.dtype})` or `module.to({observation.dtype})`)"
            raise ValueError(
                f"{key!r} has dtype {observation.dtype} but the memory bank is {obs_buf.dtype}; {hint}."
            )
        if observation.device != obs_buf.device:
            raise ValueError(
                f"{key!r} is on {observation.device} but the memory bank is on {obs_buf.device}; "
                f"move the module with `.to(device)`."
            )
        if not torch.isfinite(observation).all():
            bad = (~torch.isfinite(observation)).nonzero()[0].tolist()
            raise ValueError(f"{key!r} contains NaN or inf (first at index {bad}); the lookup needs finite values.")

    def lookup(self, observation: torch.Tensor, key: str = "observation") -> MemoryMatch:
        """Exact nearest memory of each observation, over any leading batch shape (empty included).

        Args:
            observation: ``(*B, D)`` raw observations.
            key: the name used in error messages.

        Returns:
            A :class:`MemoryMatch` with leading shape ``*B``.
        """
        self.check_observation(observation, key)
        normed_mem, search, search_sq = self._search_tensors()
        batch = observation.shape[:-1]
        flat = observation.reshape(-1, observation.shape[-1])
        normed = (flat - self.loc) / self.scale
        query = normed if self.distance_space == "normalized" else flat
        idx = self._search_cache.nearest(query, search, search_sq)  # exact: one addmv at B = 1, tiled GEMM above
        distance = (normed - normed_mem[idx]).norm(dim=-1)
        return MemoryMatch(
            index=idx.reshape(batch),
            distance=distance.reshape(batch),
            observation=self.observations[idx].reshape(*batch, self.obs_dim),
            action=self.actions[idx].reshape(*batch, self.action_dim),
        )

    def knn(self, observation: torch.Tensor, k: int, key: str = "observation") -> tuple[torch.Tensor, torch.Tensor]:
        """The ``k`` nearest memories (z-scored L2), sorted: ``(index, distance)`` of shape ``(*B, k)``."""
        self.check_observation(observation, key)
        if isinstance(k, bool) or not isinstance(k, int) or k < 1 or k > self.num_memories:
            raise ValueError(f"knn: k must be in [1, {self.num_memories}] (an int), got {k!r}.")
        normed_mem, _, search_sq = self._search_tensors()
        normed_sq = search_sq if self.distance_space == "normalized" else _sq_norms(normed_mem)
        batch = observation.shape[:-1]
        normed = self.normalize(observation.reshape(-1, observation.shape[-1]))
        if self.distance_space == "normalized":
            idx, dist = self._search_cache.search(normed, normed_mem, k, normed_sq)
        else:  # the index serves the raw search space; k-NN is always z-scored
            idx, dist = nearest_neighbors(normed, normed_mem, k, normed_sq)
        return idx.reshape(*batch, k), dist.reshape(*batch, k)

    def forward(self, observation: torch.Tensor) -> MemoryMatch:
        return self.lookup(observation)


def _check_distance_space(space) -> None:
    if space not in ("normalized", "raw"):
        raise ValueError(f"distance_space must be 'normalized' or 'raw', got {space!r}.")


def _state_problem(state: Mapping[str, torch.Tensor], allow_empty: bool = False) -> str | None:
    """What is wrong with a bank state (shapes, finiteness, scale > 0), or ``None``."""
    obs, act, idx, loc, scale = (state[n] for n in MemoryBank._STATE)
    if obs.ndim != 2 or act.ndim != 2:
        return f"observations and actions must be 2-D, got {tuple(obs.shape)} and {tuple(act.shape)}."
    m, d = obs.shape
    if m == 0 and not allow_empty:
        return "0 memories."
    if act.shape[0] != m:
        return f"{m} observations but {act.shape[0]} actions."
    if idx.shape != (m,):
        return f"indices have shape {tuple(idx.shape)}, expected ({m},)."
    if loc.shape != (d,) or scale.shape != (d,):
        return f"loc/scale have shapes {tuple(loc.shape)}/{tuple(scale.shape)}, expected ({d},)."
    for name, t in (("observations", obs), ("actions", act), ("loc", loc), ("scale", scale)):
        if t.numel() and not torch.isfinite(t).all():
            return f"{name} contain NaN or inf; clean the dataset first."
    if scale.numel() and not (scale > 0).all():
        bad = (scale <= 0).nonzero().flatten()[:5].tolist()
        return f"scale must be > 0 (it divides the observations), got {scale[bad].tolist()} at dims {bad}."
    return None


def load_or_restore(module: nn.Module, load, state_dict, strict: bool = True, assign: bool = False):
    """Calls ``load(state_dict, strict=strict, assign=assign)``; if it raises, puts ``module``'s state back.

    ``nn.Module.load_state_dict`` copies every tensor that fits before it reports the ones that
    did not, so a failed load would leave a module half-loaded (a new memory bank with the old
    network, for instance). This restores the state it had before, then re-raises.
    """
    backup = {
        k: (v.detach().clone() if isinstance(v, torch.Tensor) else copy.deepcopy(v))
        for k, v in module.state_dict().items()
    }
    try:
        return load(state_dict, strict=strict, assign=assign)
    except Exception:
        load(backup, strict=False)
        raise
