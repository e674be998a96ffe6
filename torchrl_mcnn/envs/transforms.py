"""``MemoryTransform``: builds the memories from data and writes nearest-memory keys.

Fitted like ``ObservationNorm.init_stats``, but on data: :meth:`MemoryTransform.init_memories`
takes a ``TensorDict`` or a ``ReplayBuffer``. Appended to a ``ReplayBuffer`` it writes the
nearest-memory keys into each sampled batch; appended to a ``TransformedEnv`` it writes them
into every observation and updates the observation spec, so ``check_env_specs`` passes.
It uses the same lookup module (:class:`~torchrl_mcnn.modules.mcnn.MemoryLookup`) as the actor.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_mcnn import MemoryTransform
    >>> data = TensorDict({"observation": torch.randn(500, 3), "action": torch.rand(500, 2)}, [500])
    >>> t = MemoryTransform()
    >>> bank = t.init_memories(data, method="kmeans", fraction=0.05, seed=0)
    >>> bank.num_memories
    25
    >>> out = t(data[:4].clone())
    >>> sorted(out["memory"].keys())
    ['action', 'distance', 'index']
"""

from __future__ import annotations

import logging
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, ReplayBuffer, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_mcnn.memories.bank import DistanceSpace, MemoryBank
from torchrl_mcnn.memories.builders import build_memories
from torchrl_mcnn.modules.mcnn import MemoryLookup, check_k, memory_out_keys

__all__ = ["MemoryTransform", "collect_pairs"]

logger = logging.getLogger(__name__)


def collect_pairs(
    data: Any, obs_key: NestedKey = "observation", action_key: NestedKey = "action"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``(observation, action)`` pairs of a TensorDict or a replay buffer, flattened to ``(N, D)``/``(N, A)``.

    ``data`` may be a ``TensorDict``, any torchrl ``ReplayBuffer`` (its storage is read, not
    sampled), an object with a ``storage`` and a length (a replay buffer of another kind), or
    torchrl's ``OfflineToOnlineReplayBuffer``, whose *offline* buffer is read (memories come
    from the dataset; online experience goes in with ``MemoryBank.add``).

    Raises:
        KeyError: if a key is missing (the message lists the keys present).
        TypeError: for an unsupported data type.
        ValueError: for an empty buffer.
    """
    if isinstance(data, TensorDictBase):
        td = data
    else:
        name = type(data).__name__
        offline = getattr(data, "offline_buffer", None)
        if offline is not None and hasattr(data, "online_buffer"):  # torchrl's OfflineToOnlineReplayBuffer
            data = offline
        storage = getattr(data, "storage", None)
        # a torch.Tensor has a `storage()` method and a length: only an indexable storage counts
        if not isinstance(data, ReplayBuffer) and (
            isinstance(data, torch.Tensor) or not hasattr(storage, "__getitem__") or not hasattr(data, "__len__")
        ):
            raise TypeError(
                f"Expected a TensorDict or a ReplayBuffer (torchrl's, an OfflineToOnlineReplayBuffer, or any object with a storage and a length), got {name}."
            )
        n = len(data)
        if n == 0:
            raise ValueError(f"collect_pairs: the replay buffer ({name}) is empty; extend it with data first.")
        td = storage[:n]
        if not isinstance(td, TensorDictBase):
            raise TypeError(f"collect_pairs: the storage of {name} holds {type(td).__name__}, not TensorDicts.")
    keys = td.keys(True, True)
    for k in (obs_key, action_key):
        if k not in keys:
            raise KeyError(f"collect_pairs: no {k!r} entry in the data; keys are {sorted(map(str, keys))}.")
    obs, act = td.get(obs_key), td.get(action_key)
    return obs.reshape(-1, obs.shape[-1]), act.reshape(-1, act.shape[-1])


class MemoryTransform(Transform):
    """Writes ``(memory_key, "index" | "distance" | "action")`` for each observation.

    Args:
        memory_bank: an existing bank (e.g. ``actor.memory_bank``, so actor and transform share
            it). If ``None``, an empty one is created; fill it with :meth:`init_memories`.
        in_keys: the observation key (one).
        memory_key: prefix of the written keys.
        distance_space: for a new bank, where the nearest memory is picked.
        k: nearest memories written (``k > 1`` adds ``(memory_key, "neighbors", ...)``, what an
            actor built with the same ``k`` reads).
    """

    def __init__(
        self,
        memory_bank: MemoryBank | None = None,
        in_keys: list[NestedKey] | None = None,
        memory_key: NestedKey = "memory",
        distance_space: DistanceSpace = "normalized",
        k: int = 1,
    ):
        in_keys = ["observation"] if in_keys is None else list(in_keys)
        if len(in_keys) != 1:
            raise ValueError(f"MemoryTransform takes exactly one observation key, got {in_keys}.")
        k = check_k(k)
        super().__init__(in_keys=in_keys, out_keys=memory_out_keys(memory_key, k))
        if memory_bank is None:
            memory_bank = MemoryBank(distance_space=distance_space)
        self.memory_bank = memory_bank
        self.memory_key = memory_key
        self.k = k
        self._lookup = MemoryLookup(memory_bank, in_key=in_keys[0], memory_key=memory_key, k=k)

    @property
    def initialized(self) -> bool:
        return self.memory_bank.is_built

    def init_memories(
        self,
        data: Any,
        *,
        method: str = "neural_gas",
        fraction: float | None = 0.1,
        num_memories: int | None = None,
        seed: int = 0,
        action_key: NestedKey = "action",
        **kwargs,
    ) -> MemoryBank:
        """Builds the memories from ``data`` (a TensorDict or a replay buffer) and loads them into the bank.

        ``data`` is read by :func:`collect_pairs`: a torchrl ``OfflineToOnlineReplayBuffer`` gives
        its offline dataset.

        Rebuilding is allowed: the bank is updated in place, so an actor or loss sharing it sees
        the new memories.

        Args:
            data: the dataset, with the observation key and ``action_key``.
            method: ``"neural_gas"``, ``"kmeans"`` or ``"random"``.
            fraction: share of the dataset kept as memories (default 10%).
            num_memories: an exact count instead of ``fraction``.
            seed: builder seed.
            action_key: where the actions are.
            **kwargs: passed to :func:`~torchrl_mcnn.memories.builders.build_memories`.

        Returns:
            The (shared) memory bank.
        """
        obs, act = collect_pairs(data, self.in_keys[0], action_key)
        built = build_memories(
            obs, act, method=method, fraction=fraction, num_memories=num_memories, seed=seed,
            distance_space=self.memory_bank.distance_space, **kwargs,
        )
        if not self.memory_bank.is_built and obs.is_floating_point():
            # an empty bank takes the data's dtype (a float64 env gives a float64 bank), not float32
            self.memory_bank.to(obs.dtype)
        bank_dtype = self.memory_bank.observations.dtype
        self.memory_bank.set_memories(
            built.observations.to(bank_dtype), built.actions.to(bank_dtype),
            indices=built.indices, loc=built.loc, scale=built.scale, eps=0.0,
        )
        logger.info("MemoryTransform: built %d memories with %s", self.memory_bank.num_memories, method)
        return self.memory_bank

    # ----------------------------------------------------------------- transform
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._lookup(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._lookup(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._lookup(tensordict_reset)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        in_key = self.in_keys[0]
        if in_key not in observation_spec.keys(True, True):
            raise KeyError(
                f"MemoryTransform: the observation spec has no {in_key!r} entry "
                f"(keys: {list(observation_spec.keys(True, True))})."
            )
        obs_spec = observation_spec[in_key]
        if not self.memory_bank.is_built:
            raise RuntimeError(
                "MemoryTransform: the memory bank is empty, so the spec of the memory keys is unknown. "
                "Call `transform.init_memories(data)` (or pass a built bank) before appending it to an env."
            )
        batch = obs_spec.shape[:-1]
        device = obs_spec.device
        dtype = self.memory_bank.observations.dtype
        index_key, distance_key, action_key = self.out_keys[:3]
        a = self.memory_bank.action_dim
        observation_spec[index_key] = Unbounded(shape=batch, dtype=torch.long, device=device)
        observation_spec[distance_key] = Unbounded(shape=(*batch, 1), dtype=dtype, device=device)
        observation_spec[action_key] = Unbounded(shape=(*batch, a), dtype=dtype, device=device)
        if self.k > 1:
            n_index, n_distance, n_action = self.out_keys[3:]
            observation_spec[n_index] = Unbounded(shape=(*batch, self.k), dtype=torch.long, device=device)
            observation_spec[n_distance] = Unbounded(shape=(*batch, self.k), dtype=dtype, device=device)
            observation_spec[n_action] = Unbounded(shape=(*batch, self.k, a), dtype=dtype, device=device)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(in_keys={self.in_keys}, bank={self.memory_bank.extra_repr()})"
