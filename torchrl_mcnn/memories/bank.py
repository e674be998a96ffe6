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

import contextlib
import copy
import logging
import math
from collections.abc import Mapping
from typing import Literal, NamedTuple

import torch
from torch import nn

__all__ = [
    "DistanceSpace",
    "EpisodeFilter",
    "Eviction",
    "MemoryBank",
    "MemoryMatch",
    "load_or_restore",
    "nearest_neighbors",
]

logger = logging.getLogger(__name__)

DistanceSpace = Literal["normalized", "raw"]
Eviction = Literal["fifo", "lowest_return"]

#: Scalar buffers of a growing bank (see ``MemoryBank.set_capacity``).
_GROWTH = ("num_filled", "num_offline", "cursor")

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
        # growth (see :meth:`set_capacity` / :meth:`add`): rows [0, num_filled) are memories, the first
        # num_offline of them never evicted; cursor is the next online slot (FIFO), returns rank online
        # memories for the "lowest_return" rule. Buffers, so weight syncs and loss copies carry them.
        for name in _GROWTH:
            self.register_buffer(name, torch.zeros((), dtype=torch.long))
        self.register_buffer("returns", torch.zeros(0))
        self.eviction: Eviction = "fifo"
        self.fixed_capacity = False
        self._view_cache: tuple | None = None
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
        rows = m
        if self.fixed_capacity:
            rows = self.observations.shape[0]
            if m > rows:
                raise ValueError(
                    f"set_memories: {m} memories do not fit the bank's fixed capacity of {rows}; raise it first "
                    f"with `bank.set_capacity({m})` (a resize: rebuild losses and collectors afterwards)."
                )
            state = _padded(state, rows)
        self._assign_state(state, filled=m, offline=m)
        logger.debug("MemoryBank: set %d memories of dim %d", m, d)

    def _assign_state(
        self, state: Mapping[str, torch.Tensor], filled: int, offline: int, cursor: int = 0,
        returns: torch.Tensor | None = None,
    ) -> None:
        """Writes validated state: in place where shapes and dtypes match (shared copies see it)."""
        rows = state["observations"].shape[0]
        if returns is None:
            returns = torch.zeros(rows, dtype=state["observations"].dtype, device=state["observations"].device)
        state = {**state, "returns": returns}
        with torch.no_grad():
            for name in (*self._STATE, "returns"):
                current, new = getattr(self, name), state[name]
                if current.shape == new.shape and current.dtype == new.dtype and current.device == new.device:
                    current.copy_(new)
                else:
                    setattr(self, name, new.clone())
            for name, value in zip(_GROWTH, (filled, offline, cursor), strict=True):
                getattr(self, name).fill_(value)
        self._refresh(force=True)

    # ------------------------------------------------------------------ growth
    @property
    def capacity(self) -> int:
        """Rows of storage: the most memories the bank can hold without reallocating."""
        return self.observations.shape[0]

    def memories(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(observations, actions, indices)`` of the memories (views of the filled rows; no padding)."""
        n = self.num_memories
        return self.observations[:n], self.actions[:n], self.indices[:n]

    def set_capacity(self, capacity: int, *, eviction: Eviction = "fifo") -> None:
        """Preallocates storage for ``capacity`` memories so that :meth:`add` never reallocates.

        The memories held now become *offline* memories: they are never evicted. Storage rows past
        the memories are padding (copies of memory 0, index ``-1``) that no search ever returns.
        Call it once, before building losses or collectors: it is a resize (copies made before it
        are stale and raise). Afterwards every :meth:`add` and every same-or-smaller
        :meth:`set_memories` writes in place, so a loss's functional copy, a ``MemoryTransform``
        sharing the bank and collector policies after ``update_policy_weights_()`` (whose shared
        weights have a fixed size) all see the new memories.

        Args:
            capacity: storage rows, ``>=`` the memories held now.
            eviction: when the bank is full, :meth:`add` overwrites online memories only:
                ``"fifo"`` the oldest ones, ``"lowest_return"`` those with the lowest ``returns``.

        Raises:
            RuntimeError: if the bank is empty. ValueError: for a capacity below the memories held
            (the offline ones included) or an unknown eviction rule.

        Examples:
            >>> import torch
            >>> bank = MemoryBank.from_tensors(torch.randn(4, 2), torch.zeros(4, 1))
            >>> bank.set_capacity(7)  # the 4 memories become offline ones; 3 online slots
            >>> bank.add(torch.randn(2, 2), torch.ones(2, 1)).tolist()
            [4, 5]
            >>> bank.add(torch.randn(2, 2), torch.ones(2, 1)).tolist()  # the free slot, then the oldest online one
            [6, 4]
            >>> bank.num_memories, bank.capacity
            (7, 7)
        """
        if not self.is_built:
            raise RuntimeError("set_capacity: the bank is empty; build it first (build_memories / set_memories).")
        if isinstance(capacity, bool) or not isinstance(capacity, int):
            raise TypeError(f"set_capacity: capacity must be an int, got {capacity!r}.")
        if eviction not in ("fifo", "lowest_return"):
            raise ValueError(f"set_capacity: eviction must be 'fifo' or 'lowest_return', got {eviction!r}.")
        n, off = self.num_memories, int(self.num_offline)
        if capacity < off:
            raise ValueError(
                f"set_capacity: capacity={capacity} is below the {off} offline memories the bank holds (they are "
                f"never evicted); pass capacity >= {off}."
            )
        if capacity < n:
            raise ValueError(
                f"set_capacity: capacity={capacity} is below the {n} memories the bank holds ({n - off} online); "
                f"pass capacity >= {n} or rebuild the memories with set_memories."
            )
        obs, act, idx = (t.clone() for t in self.memories())
        returns = self.returns[:n].clone()
        if n > off:  # online memories in age order (oldest first), so FIFO goes on where it was
            order = torch.cat([torch.arange(off), off + (int(self.cursor) + torch.arange(n - off)) % (n - off)])
            if n < self.capacity:
                order = torch.arange(n)
            order = order.to(obs.device)
            obs, act, idx, returns = obs[order], act[order], idx[order], returns[order]
        state = _padded(
            {"observations": obs, "actions": act, "indices": idx, "loc": self.loc.clone(), "scale": self.scale.clone()},
            capacity,
        )
        online_cap = capacity - off
        self.fixed_capacity, self.eviction = True, eviction
        self._view_cache = None
        self._assign_state(
            state, filled=n, offline=off, cursor=(n - off) % online_cap if online_cap else 0,
            returns=torch.cat([returns, returns.new_zeros(capacity - n)]),
        )

    def add(
        self,
        observations: torch.Tensor,
        actions: torch.Tensor,
        *,
        returns: torch.Tensor | float | None = None,
        indices: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Adds memories in place (online experience); the search state is updated before it returns.

        Only the added rows are written (and their z-scored copies and norms), so it costs
        ``O(k D)``, not a rebuild; the normalization ``loc``/``scale`` stays the offline one. An approximate
        index (faiss or torch IVF) is updated in place too: the written rows move to their nearest cells,
        the cells' centroids stay those built on the earlier memories (faiss HNSW is rebuilt at the next
        lookup).
        When the bank is full, online memories are evicted by the rule given to
        :meth:`set_capacity`; offline memories never are.

        Args:
            observations: ``(k, D)`` raw observations.
            actions: ``(k, A)`` actions (env units; an actor checks its bounds in
                :meth:`~torchrl_mcnn.modules.mcnn.MCNNActor.add_memories`).
            returns: ``(k,)`` (or a number) ranking the new memories for ``"lowest_return"``,
                e.g. the return of the episode each transition came from. Default 0.
            indices: ``(k,)`` int64 provenance (e.g. replay-buffer rows); default ``-1``.

        Returns:
            The ``(k,)`` storage rows written.

        Raises:
            RuntimeError: if :meth:`set_capacity` was not called (the storage would have to grow,
                leaving every copy of the bank stale) or the bank is empty.
            ValueError: on wrong shapes, NaN/inf values, or more rows than the online capacity.
        """
        if not self.is_built:
            raise RuntimeError("MemoryBank.add: the bank is empty; build the offline memories first.")
        if not self.fixed_capacity:
            raise RuntimeError(
                f"MemoryBank.add: the bank has no fixed capacity; call `bank.set_capacity(C)` once (C >= "
                f"{self.num_memories}), before building losses and collectors, so that growth happens in place."
            )
        d, a = self.obs_dim, self.action_dim
        if not isinstance(observations, torch.Tensor) or not isinstance(actions, torch.Tensor):
            raise TypeError("MemoryBank.add: observations and actions must be torch.Tensors.")
        if observations.ndim != 2 or observations.shape[1] != d:
            raise ValueError(f"MemoryBank.add: observations have shape {tuple(observations.shape)}, expected (k, {d}).")
        k = observations.shape[0]
        if actions.shape != (k, a):
            raise ValueError(f"MemoryBank.add: actions have shape {tuple(actions.shape)}, expected ({k}, {a}).")
        dev, dtype = self.observations.device, self.observations.dtype
        returns = torch.zeros(k) if returns is None else torch.as_tensor(returns, dtype=torch.float64)
        if returns.ndim == 0:
            returns = returns.expand(k)
        if returns.shape != (k,):
            raise ValueError(f"MemoryBank.add: returns have shape {tuple(returns.shape)}, expected ({k},).")
        indices = torch.full((k,), -1, dtype=torch.long) if indices is None else torch.as_tensor(indices)
        if indices.shape != (k,):
            raise ValueError(f"MemoryBank.add: indices have shape {tuple(indices.shape)}, expected ({k},).")
        for name, t in (("observations", observations), ("actions", actions), ("returns", returns)):
            if not torch.isfinite(t).all():
                row = int((~torch.isfinite(t)).reshape(k, -1).any(-1).nonzero()[0])
                raise ValueError(f"MemoryBank.add: {name} contain NaN or inf (first at row {row}); add finite values.")
        cap, off, n = self.capacity, int(self.num_offline), self.num_memories
        online_cap = cap - off
        if k > online_cap:
            raise ValueError(
                f"MemoryBank.add: {k} new memories but only {online_cap} online slots (capacity {cap} - {off} "
                "offline); add fewer or raise the capacity."
            )
        if k == 0:
            return torch.zeros(0, dtype=torch.long, device=dev)
        if self.eviction == "fifo":
            cursor = int(self.cursor)
            slots = off + (cursor + torch.arange(k, device=dev)) % online_cap
            new_cursor = (cursor + k) % online_cap
        else:
            free = torch.arange(n, min(cap, n + k), device=dev)
            need = k - free.numel()
            evict = self.returns[off:n].topk(need, largest=False).indices + off if need > 0 else free[:0]
            slots, new_cursor = torch.cat([free, evict]), 0
        obs = observations.detach().to(device=dev, dtype=dtype)
        self._refresh()  # derived state of everything before this add (normally a no-op); the added rows below
        old_search = self._search_tensors()[1]  # an approximate index of it is updated, not rebuilt (below)
        with torch.no_grad():
            self.observations.index_copy_(0, slots, obs)
            self.actions.index_copy_(0, slots, actions.detach().to(device=dev, dtype=dtype))
            self.indices.index_copy_(0, slots, indices.to(device=dev, dtype=torch.long))
            self.returns.index_copy_(0, slots, returns.to(device=dev, dtype=self.returns.dtype))
            self.num_filled.fill_(min(cap, n + k))
            self.cursor.fill_(new_cursor)
            normed = (obs - self.loc) / self.scale
            self.normed_observations.index_copy_(0, slots, normed)
            self.search_sq_norms.index_copy_(
                0, slots, _sq_norms(normed if self.distance_space == "normalized" else obs)
            )
        self._derived_key = self._state_key()
        self._search_cache.update(old_search, self._search_tensors()[1], slots)
        return slots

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
        self._other_caches: dict[tuple, IndexCache] = {}

    @contextlib.contextmanager
    def searching_with(self, backend: str, **options):
        """Lookups inside the block search with ``backend`` (see :meth:`set_search_backend`); the bank's own comes back after.

        For evaluation with a fast index while training keeps the exact search. The index built for
        ``backend`` (and ``options``, passed to the index class as by :meth:`set_search_backend`, e.g.
        ``target_recall``, ``warmup_queries``) is kept between blocks and reused while the memories are
        unchanged (rebuilt when they change, like every derived tensor), so a run that evaluates often
        builds it once.

        Examples:
            >>> import torch
            >>> bank = MemoryBank.from_tensors(torch.randn(5000, 3), torch.rand(5000, 1))
            >>> with bank.searching_with("ivf"):
            ...     bank.search_backend
            'ivf'
            >>> bank.search_backend
            'exact'
        """
        if backend == self.search_backend and options == self._search_cache.options:
            yield self
            return
        from torchrl_mcnn.memories.search import IndexCache, make_index

        caches = self.__dict__.setdefault("_other_caches", {})  # (absent on a bank unpickled from an older version)
        key = (backend, *sorted(options.items()))
        cache = caches.get(key)
        if cache is None:
            # the clear errors (unknown name or option, faiss missing) before anything changes
            make_index(backend, num_points=0, **options)
            cache = caches[key] = IndexCache(backend, **options)
        own = (self.search_backend, self._search_cache)
        self.search_backend, self._search_cache = backend, cache
        try:
            yield self
        finally:
            self.search_backend, self._search_cache = own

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
        """``(normed, search, search_sq)`` over the filled rows, fresh (see :meth:`_refresh`)."""
        self._refresh()
        normed = self.normed_observations
        search = normed if self.distance_space == "normalized" else self.observations
        n = int(self.num_filled)
        if n == normed.shape[0]:
            return normed, search, self.search_sq_norms
        tensors = (normed, search, self.search_sq_norms)
        # the same view objects while nothing changes, so the IndexCache of an approximate backend
        # (keyed on the tensor object and its version) keeps its index between lookups
        key = (n, tuple((id(t), t.data_ptr(), t.shape) for t in tensors))
        if self._view_cache is None or self._view_cache[0] != key:
            self._view_cache = (key, tuple(t[:n] for t in tensors))
        return self._view_cache[1]

    def _apply(self, fn, recurse: bool = True):
        out = super()._apply(fn, recurse)
        self._refresh(force=True)
        return out

    def get_extra_state(self) -> dict:
        return {
            "distance_space": self.distance_space, "search_backend": self.search_backend,
            "fixed_capacity": self.fixed_capacity, "eviction": self.eviction,
        }

    def set_extra_state(self, state) -> None:
        space = state.get("distance_space") if isinstance(state, Mapping) else None
        _check_distance_space(space)
        self.distance_space = space
        self.fixed_capacity = bool(state.get("fixed_capacity", False))
        eviction = state.get("eviction", "fifo")
        if eviction not in ("fifo", "lowest_return"):
            raise ValueError(f"MemoryBank: the saved eviction rule {eviction!r} is not 'fifo' or 'lowest_return'.")
        self.eviction = eviction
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
            rows = present["observations"].shape[0]
            growth = {name: state_dict.get(prefix + name) for name in (*_GROWTH, "returns")}
            if all(v is None for v in growth.values()):  # a checkpoint of a version without growth
                state_dict = dict(state_dict)
                for name, value in zip(_GROWTH, (rows, rows, 0), strict=True):
                    state_dict[prefix + name] = torch.tensor(value)
                state_dict[prefix + "returns"] = torch.zeros(rows)
                growth = {name: state_dict[prefix + name] for name in (*_GROWTH, "returns")}
            problem = _growth_problem(growth, rows)
            if problem:
                error_msgs.append(f"MemoryBank at {prefix or '<root>'!r}: the saved bank is not valid: {problem}")
                return
            for name, value in (*present.items(), ("returns", growth["returns"])):
                current = getattr(self, name)
                if current.shape != value.shape:
                    setattr(self, name, torch.empty(value.shape, dtype=current.dtype, device=current.device))
        n_missing = len(missing_keys)
        self._view_cache = None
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
        """Memories held (the filled rows; :attr:`capacity` rows of storage)."""
        return int(self.num_filled)

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def action_dim(self) -> int:
        return self.actions.shape[1]

    @property
    def is_built(self) -> bool:
        return self.num_memories > 0

    def extra_repr(self) -> str:
        return (
            f"num_memories={self.num_memories}, obs_dim={self.obs_dim}, action_dim={self.action_dim}, "
            f"distance_space={self.distance_space!r}"
            + (f", capacity={self.capacity}, eviction={self.eviction!r}" if self.fixed_capacity else "")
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
        if self.num_memories == 0:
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


def _padded(state: Mapping[str, torch.Tensor], rows: int) -> dict[str, torch.Tensor]:
    """The state with ``rows`` storage rows: padding rows copy memory 0 (finite, in bounds), index -1."""
    m = state["observations"].shape[0]
    out = dict(state)
    for name in ("observations", "actions"):
        t = state[name]
        out[name] = torch.cat([t, t[:1].expand(rows - m, t.shape[1])])
    out["indices"] = torch.cat([state["indices"], state["indices"].new_full((rows - m,), -1)])
    return out


def _growth_problem(growth: Mapping[str, torch.Tensor | None], rows: int) -> str | None:
    """What is wrong with the saved growth buffers of a bank of ``rows`` storage rows, or ``None``."""
    if any(v is None for v in growth.values()):
        return f"it lacks some of {[*_GROWTH, 'returns']} (saved and loaded together)"
    filled, offline, cursor = (int(growth[n]) for n in _GROWTH)
    if not 0 <= offline <= filled <= rows:
        return f"num_offline={offline}, num_filled={filled} for {rows} rows (need 0 <= offline <= filled <= rows)"
    if not 0 <= cursor < max(rows - offline, 1):
        return f"cursor={cursor} outside [0, {max(rows - offline, 1)})"
    if growth["returns"].shape != (rows,) or torch.isnan(growth["returns"]).any():
        return f"returns have shape {tuple(growth['returns'].shape)} (expected ({rows},), no NaN)"
    return None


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


def load_or_restore(module: nn.Module, load, state_dict, strict: bool = True, assign: bool = False, check=None):
    """Calls ``load(state_dict, strict=strict, assign=assign)``, then ``check()`` if given; if either raises, puts
    ``module``'s state back.

    ``nn.Module.load_state_dict`` copies every tensor that fits before it reports the ones that
    did not, so a failed load would leave a module half-loaded (a new memory bank with the old
    network, for instance). This restores the state it had before, then re-raises. ``check`` is
    what the loaded state must satisfy (the memory actors pass their memory-action bounds check),
    so a state that loads but is invalid is refused the same way.
    """
    backup = {
        k: (v.detach().clone() if isinstance(v, torch.Tensor) else copy.deepcopy(v))
        for k, v in module.state_dict().items()
    }
    try:
        out = load(state_dict, strict=strict, assign=assign)
        if check is not None:
            check()
        return out
    except Exception:
        load(backup, strict=False)
        raise


class EpisodeFilter:
    """Which online episodes become memories: complete episodes whose return and success clear a bar.

    Call it on collected transitions (a ``TensorDict`` with time as the last batch dimension, as
    ``torchrl.collectors.Collector`` yields: ``(T,)`` or ``(n_envs, T)``). Episodes are cut at
    ``done``; an episode still running at the end of the batch is left out (give whole episodes,
    e.g. ``frames_per_batch`` a multiple of the episode length, or a replay buffer's episodes).
    The counts of the last call are in :attr:`seen` and :attr:`kept`.

    Args:
        min_return: keep episodes whose summed reward is ``>= min_return`` (``None``: no bar).
        require_success: keep only episodes where ``success_key`` is true at some step.
        reward_key / done_key / success_key: where the per-step reward, done flag and success flag are.

    Returns (of a call):
        The kept transitions, flattened to ``(N,)``, with an extra ``"episode_return"`` entry ``(N,)``
        (what :meth:`MemoryBank.add` takes as ``returns``).

    Raises:
        KeyError: naming a missing key. ValueError: on NaN/inf rewards.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([0, 0, 1, 0, 1, 0], dtype=torch.bool).unsqueeze(-1)
        >>> reward = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.5, 9.0]).unsqueeze(-1)
        >>> data = TensorDict({"observation": torch.arange(6.0).unsqueeze(-1),
        ...                    "next": {"reward": reward, "done": done}}, [6])
        >>> kept = EpisodeFilter(min_return=2.0)(data)  # episodes: [0..2] (3.0), [3..4] (0.5), [5] (running)
        >>> kept["observation"].squeeze(-1).tolist(), kept["episode_return"].tolist()
        ([0.0, 1.0, 2.0], [3.0, 3.0, 3.0])
    """

    def __init__(
        self,
        min_return: float | None = None,
        require_success: bool = False,
        *,
        reward_key=("next", "reward"),
        done_key=("next", "done"),
        success_key=("next", "success"),
    ):
        if min_return is not None and not math.isfinite(float(min_return)):
            raise ValueError(f"EpisodeFilter: min_return must be finite or None, got {min_return!r}.")
        self.min_return = None if min_return is None else float(min_return)
        self.require_success = bool(require_success)
        self.reward_key, self.done_key, self.success_key = reward_key, done_key, success_key
        self.seen = 0
        self.kept = 0

    def _get(self, data, key):
        if key not in data.keys(True, True):
            raise KeyError(f"EpisodeFilter: no {key!r} entry in the data (keys: {sorted(map(str, data.keys(True, True)))}).")
        value = data.get(key)
        return value.reshape(*data.shape, -1).any(-1) if value.dtype == torch.bool else value.reshape(*data.shape, -1).sum(-1)

    def __call__(self, data):
        if data.ndim == 0:
            raise ValueError("EpisodeFilter: the data has no batch dimension; pass transitions with time last.")
        data = data.reshape(-1, data.shape[-1]) if data.ndim > 1 else data.unsqueeze(0)
        reward, done = self._get(data, self.reward_key), self._get(data, self.done_key)
        if not torch.isfinite(reward).all():
            raise ValueError(f"EpisodeFilter: {self.reward_key!r} contains NaN or inf; clean the collected data.")
        success = self._get(data, self.success_key) if self.require_success else None
        keep = torch.zeros(data.shape, dtype=torch.bool)
        returns = torch.zeros(data.shape, dtype=torch.float64)
        self.seen = self.kept = 0
        for row in range(data.shape[0]):
            start = 0
            for end in (done[row].nonzero().flatten() + 1).tolist():
                ret = float(reward[row, start:end].double().sum())
                ok = (self.min_return is None or ret >= self.min_return) and (
                    success is None or bool(success[row, start:end].any())
                )
                self.seen += 1
                if ok:
                    self.kept += 1
                    keep[row, start:end] = True
                    returns[row, start:end] = ret
                start = end
        out = data[keep]
        out.set("episode_return", returns[keep])
        return out
