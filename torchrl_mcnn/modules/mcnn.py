"""The MCNN actor: a TensorDictSequential of memory lookup, backbone and memory blend.

``MCNNActor`` reads ``"observation"`` and writes ``"action"``. On the way it writes the
nearest-memory keys under ``("memory", ...)`` (``index``, ``distance``, ``action`` and the
blend ``weight``), the z-scored observation at ``("mcnn", "observation")`` and the raw backbone
output at ``("mcnn", "raw_action")``. It works as-is in ``env.rollout``, in
``torchrl.collectors.Collector`` and in a plain training loop (with ``BCLoss`` or
:class:`~torchrl_mcnn.objectives.mcnn.MCNNLoss`).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_mcnn import MCNNActor, build_memories
    >>> obs, act = torch.randn(200, 5), torch.rand(200, 2) * 2 - 1
    >>> bank = build_memories(obs, act, method="random", fraction=0.1, seed=0)
    >>> actor = MCNNActor(bank)
    >>> td = actor(TensorDict({"observation": bank.observations[:3]}, [3]))
    >>> torch.allclose(td["action"], bank.actions[:3], atol=1e-6)  # at a memory: its action
    True
    >>> td["memory", "weight"].squeeze(-1)
    tensor([1., 1., 1.])
"""

from __future__ import annotations

import contextlib
import functools
import logging
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn

from torchrl_mcnn.functional import (
    SquashName,
    check_blend_inputs,
    check_real,
    check_squash,
    memory_weight,
    squash,
)
from torchrl_mcnn.memories.bank import MemoryBank, load_or_restore
from torchrl_mcnn.modules.mlp import _wrap_backbone
from torchrl_mcnn.modules.normalization import ActionScaler, ObservationScaler

__all__ = [
    "MEMORY_KEYS",
    "MCNNActor",
    "MCNNBlend",
    "MemoryLookup",
    "check_k",
    "check_memory_actions",
    "check_memory_bank",
    "knn_memory_term",
    "memory_key_path",
    "memory_out_keys",
]


logger = logging.getLogger(__name__)


#: Keys the lookup writes (relative to its ``memory_key`` prefix).
MEMORY_KEYS = ("index", "distance", "action")


def memory_key_path(prefix: NestedKey, name: str) -> tuple[str, ...]:
    """``(*prefix, name)``: e.g. ``("memory", "index")`` for the default prefix."""
    prefix = (prefix,) if isinstance(prefix, str) else tuple(prefix)
    return (*prefix, name)


class MemoryLookup(TensorDictModuleBase):
    """Writes the nearest memory of ``observation`` under ``memory_key``: ``index``, ``distance``, ``action``.

    This is the single lookup code path, shared by :class:`MCNNActor` and
    :class:`~torchrl_mcnn.envs.transforms.MemoryTransform`.

    Args:
        memory_bank: the bank to search.
        in_key: the observation key.
        memory_key: prefix of the written keys.
        reuse: if ``True`` and the input already carries the memory keys (e.g. written by a
            ``MemoryTransform`` on the replay buffer), they are used as they are. Leave it off in
            env rollouts: ``step_mdp`` carries the previous step's keys over, so they would be
            stale. :class:`~torchrl_mcnn.objectives.mcnn.MCNNLoss` switches it on only inside its forward
            (``reuse_memory_keys=True``), where the keys come from the replay buffer.
        k: nearest memories to write. ``k = 1`` (default) writes only the nearest one; for
            ``k > 1`` the ``k`` nearest (sorted) also go under ``(memory_key, "neighbors", ...)``
            with shapes ``(*B, k)`` and ``(*B, k, A)``, for the k-nearest-memory blend.
    """

    def __init__(
        self,
        memory_bank: MemoryBank,
        in_key: NestedKey = "observation",
        memory_key: NestedKey = "memory",
        reuse: bool = False,
        k: int = 1,
    ):
        super().__init__()
        self.memory_bank = memory_bank
        self.in_keys = [in_key]
        self.memory_key = memory_key
        self.k = check_k(k)
        self.out_keys = memory_out_keys(memory_key, self.k)
        self.reuse = reuse

    def get_extra_state(self) -> dict:
        return {"k": self.k}

    def set_extra_state(self, state) -> None:
        k = check_k(state.get("k", 1) if isinstance(state, dict) else None)
        if k != self.k:
            raise ValueError(
                f"MemoryLookup: the saved module looks up k={k} memories, this one k={self.k} (k decides the "
                "keys it writes); build the actor with that k, e.g. `MCNNActor.from_state_dict(state_dict)`."
            )

    @contextlib.contextmanager
    def reuse_context(self, reuse: bool = True):
        """Temporarily reuses memory keys already present in the input."""
        previous, self.reuse = self.reuse, reuse
        try:
            yield
        finally:
            self.reuse = previous

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.reuse and all(k in tensordict.keys(True, True) for k in self.out_keys):
            return tensordict
        in_key = self.in_keys[0]
        obs = tensordict.get(in_key, None)
        if obs is None:
            raise KeyError(
                f"MemoryLookup: the input has no {in_key!r} entry (keys: {list(tensordict.keys(True, True))})."
            )
        if self.k == 1:
            match = self.memory_bank.lookup(obs, key=str(in_key))
            index, distance, action = match.index, match.distance.unsqueeze(-1), match.action
        else:
            if self.k > self.memory_bank.num_memories:
                raise ValueError(
                    f"MemoryLookup: k={self.k} nearest memories requested but the bank holds "
                    f"{self.memory_bank.num_memories}; use k <= {self.memory_bank.num_memories}."
                )
            idx, dist = self.memory_bank.knn(obs, self.k, key=str(in_key))
            index, distance, action = idx[..., 0], dist[..., :1], self.memory_bank.actions[idx[..., 0]]
        index_key, distance_key, action_key = self.out_keys[:3]
        tensordict.set(index_key, index)
        tensordict.set(distance_key, distance)
        tensordict.set(action_key, action)
        if self.k > 1:
            n_index, n_distance, n_action = self.out_keys[3:]
            tensordict.set(n_index, idx)
            tensordict.set(n_distance, dist)
            tensordict.set(n_action, self.memory_bank.actions[idx])
        return tensordict


def check_memory_actions(owner: str, actions: torch.Tensor, scaler: ActionScaler) -> None:
    """Raises if a memory action lies outside the scaler's bounds (within 1e-5 of the range): at a memory the
    policy returns the memory's action, so it must be one the env accepts.

    Raises:
        ValueError: naming ``owner``, how many memories are outside, and the first one with its bounds.
    """
    act = actions.to(scaler.low)
    low, high = scaler.low, scaler.high
    tol = 1e-5 * (high - low)
    outside = (act < low - tol) | (act > high + tol)
    if outside.any():
        row, dim = (int(i) for i in outside.nonzero()[0])
        raise ValueError(
            f"{owner}: {int(outside.any(-1).sum())} of {act.shape[0]} memory actions lie outside the "
            f"action bounds (first: memory {row}, dim {dim}: {float(act[row, dim]):.4g} not in "
            f"[{float(low[dim]):.4g}, {float(high[dim]):.4g}]). At a memory the policy returns its action: "
            "clip the dataset's actions to the bounds, or pass the env's action_spec."
        )


def check_memory_bank(owner: str, memory_bank, k: int = 1) -> int:
    """The checks every memory actor makes of its bank: a built :class:`MemoryBank` holding at least ``k``
    memories. Returns ``k`` (checked by :func:`check_k`).

    Raises:
        TypeError: ``memory_bank`` is not a ``MemoryBank``.
        RuntimeError: the bank is empty (nothing built yet).
        ValueError: ``k`` is not a positive int, or larger than the bank.
    """
    if not isinstance(memory_bank, MemoryBank):
        raise TypeError(f"{owner} needs a MemoryBank, got {type(memory_bank).__name__}.")
    if not memory_bank.is_built:
        raise RuntimeError(
            f"{owner}: the memory bank is empty. Build it first with "
            "`torchrl_mcnn.build_memories(observations, actions)`, `MemoryBank.from_tensors(observations, actions)` "
            "or `MemoryTransform.init_memories(data)`."
        )
    k = check_k(k)
    if k > memory_bank.num_memories:
        raise ValueError(f"{owner}: k={k} but the bank holds {memory_bank.num_memories} memories.")
    return k


def check_k(k) -> int:
    """``k`` (nearest memories) as a positive int, or a clear error."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"k (the number of nearest memories) must be an int >= 1, got {k!r}.")
    return k


def memory_out_keys(memory_key: NestedKey, k: int) -> list[tuple[str, ...]]:
    """The keys a lookup with ``k`` neighbours writes: the nearest memory's, plus ``neighbors`` ones for k > 1."""
    keys = [memory_key_path(memory_key, name) for name in MEMORY_KEYS]
    if k > 1:
        keys += [memory_key_path(memory_key_path(memory_key, "neighbors"), name) for name in MEMORY_KEYS]
    return keys


class MCNNBlend(TensorDictModuleBase):
    """``a = a_m w + L (1 - w) clip_beta(g)`` in normalized action units, written back in env units.

    Reads the memory action and distance and the raw backbone output; writes ``action`` and
    ``(memory_key, "weight")``.

    With ``k > 1`` the memory term is the k-nearest-memory kernel of VINN: with ``kappa =
    softmax(-d / T)`` over the ``k`` nearest memories (distances ``d_i``, actions ``a_i``),
    ``a_m = sum_i kappa_i a_i`` and ``w = sum_i kappa_i exp(-lambda d_i)``. ``k = 1`` is exactly
    the paper's blend; ``lambda = 0`` is VINN's action; the deviation from ``a_m`` is still at
    most ``2 L (1 - w)`` (``a_m`` is a convex combination of in-bound actions).

    Args:
        action_scaler: maps between env and normalized action units.
        lamda: ``lambda`` (paper: 10).
        lipschitz: ``L`` (paper: 1).
        squash: ``"hard"`` (the paper's leaky clip with annealed beta), ``"leaky"`` (its caller
            keeps ``beta > 0``), ``"tanh"`` or ``"none"``.
        raw_key: the backbone output key.
        memory_key: prefix of the memory keys.
        out_key: the action key.
        k: nearest memories in the memory term (the lookup must write as many).
        temperature: ``T`` of the kernel (VINN: 1, in z-scored distance units).
    """

    def __init__(
        self,
        action_scaler: ActionScaler,
        lamda: float = 10.0,
        lipschitz: float = 1.0,
        squash: SquashName = "hard",
        raw_key: NestedKey = ("mcnn", "raw_action"),
        memory_key: NestedKey = "memory",
        out_key: NestedKey = "action",
        k: int = 1,
        temperature: float = 1.0,
    ):
        super().__init__()
        self.action_scaler = action_scaler
        # lambda and L define the policy: buffers, so they are saved, loaded and synced with the weights
        self.register_buffer("lamda", torch.tensor(check_real("lamda", lamda, low=0.0), dtype=action_scaler.low.dtype))
        self.register_buffer(
            "lipschitz", torch.tensor(check_real("lipschitz", lipschitz, low=0.0, low_inclusive=False),
                                      dtype=action_scaler.low.dtype)
        )
        self.squash = check_squash(squash)
        self.k = check_k(k)
        self.temperature = check_real("temperature", temperature, low=0.0, low_inclusive=False)
        #: slope of the leaky clip; 0 except while a loss anneals it (see :meth:`beta_context`).
        self.beta = 0.0
        self.memory_key = memory_key
        source = memory_key if self.k == 1 else memory_key_path(memory_key, "neighbors")
        self.in_keys = [memory_key_path(source, "action"), memory_key_path(source, "distance"), raw_key]
        self.out_keys = [out_key, memory_key_path(memory_key, "weight")]

    def __setattr__(self, name, value):
        # `blend.lamda = 3.0` writes the buffer in place, so functional copies (a loss's) see it too;
        # assigning a tensor replaces the buffer as usual (that is what `to_module` does).
        if name in ("lamda", "lipschitz") and name in self.__dict__.get("_buffers", {}) and not isinstance(
            value, torch.Tensor
        ):
            low_inclusive = name == "lamda"
            value = check_real(name, value, low=0.0, low_inclusive=low_inclusive)
            with torch.no_grad():
                self._buffers[name].fill_(value)
            return
        super().__setattr__(name, value)

    def get_extra_state(self) -> dict:
        return {"squash": self.squash, "k": self.k, "temperature": self.temperature}

    def set_extra_state(self, state) -> None:
        if not isinstance(state, dict):
            raise ValueError(f"MCNNBlend: the saved extra state must be a dict, got {type(state).__name__}.")
        squash_kind = check_squash(state.get("squash"))
        k = check_k(state.get("k", 1))
        if k != self.k:
            raise ValueError(
                f"MCNNBlend: the saved blend uses k={k} memories, this one k={self.k}; build the actor with that "
                "k, e.g. `MCNNActor.from_state_dict(state_dict)`."
            )
        self.temperature = check_real("temperature", state.get("temperature", 1.0), low=0.0, low_inclusive=False)
        self.squash = squash_kind

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        for name, low_inclusive in (("lamda", True), ("lipschitz", False)):
            key = prefix + name
            if key not in state_dict:
                continue
            value = state_dict[key]
            try:
                loaded = check_real(name, value, low=0.0, low_inclusive=low_inclusive)
            except (TypeError, ValueError) as err:
                error_msgs.append(f"MCNNBlend at {prefix!r}: the saved {name} is not valid: {err}")
                return
            current = float(getattr(self, name))
            if loaded != current:
                logger.info("MCNNBlend: loading %s=%g (the module had %g)", name, loaded, current)
        extra = prefix + "_extra_state"
        if extra in state_dict and isinstance(state_dict[extra], dict):
            saved = state_dict[extra].get("squash")
            if saved != self.squash:
                logger.info("MCNNBlend: loading squash=%r (the module had %r)", saved, self.squash)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)

    @contextlib.contextmanager
    def beta_context(self, beta: float):
        """Temporarily sets ``beta`` (used by :class:`~torchrl_mcnn.objectives.mcnn.MCNNLoss` during training)."""
        previous, self.beta = self.beta, float(beta)
        try:
            yield
        finally:
            self.beta = previous

    def network_action(self, raw: torch.Tensor) -> torch.Tensor:
        """The network part in env units: ``unnormalize(L clip_beta(g))``, the action where ``w = 0``."""
        return self.action_scaler.unnormalize(self.lipschitz * squash(raw, self.squash, self.beta))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        mem_action_key, distance_key, raw_key = self.in_keys
        mem_action = tensordict.get(mem_action_key)
        raw = tensordict.get(raw_key)
        if self.k == 1:
            distance = check_blend_inputs(mem_action, tensordict.get(distance_key), raw)
            w = memory_weight(distance, self.lamda)
        else:
            mem_action, w = knn_memory_term(mem_action, tensordict.get(distance_key), self.lamda, self.temperature)
            check_blend_inputs(mem_action, w, raw)
        # mcnn_blend in normalized units, mapped back to env units. The map is affine and the weights
        # sum to 1, so unnormalize(a_m' w + (1 - w) L clip(g)) = a_m w + (1 - w) unnormalize(L clip(g)):
        # blending in env units is the same action, and exactly the memory's action where w = 1.
        network = self.network_action(raw)
        tensordict.set(self.out_keys[0], mem_action * w + (1.0 - w) * network)
        tensordict.set(self.out_keys[1], w)
        return tensordict


def knn_memory_term(
    actions: torch.Tensor, distances: torch.Tensor, lamda: float | torch.Tensor, temperature: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """The k-nearest-memory term: ``(a_m, w)`` with ``kappa = softmax(-d / T)``, ``a_m = sum kappa_i a_i``, ``w = sum kappa_i exp(-lambda d_i)``.

    Args:
        actions: ``(*B, k, A)`` the neighbours' actions.
        distances: ``(*B, k)`` their distances.
        lamda: the weight decay.
        temperature: the kernel's ``T``.

    Returns:
        ``a_m`` of shape ``(*B, A)`` and ``w`` of shape ``(*B, 1)``.

    Raises:
        ValueError: if the shapes do not line up (nothing is broadcast).
    """
    if actions.ndim < 2 or distances.shape != actions.shape[:-1]:
        raise ValueError(
            f"knn_memory_term: distances have shape {tuple(distances.shape)}, expected {tuple(actions.shape[:-1])} "
            f"for neighbour actions of shape {tuple(actions.shape)}."
        )
    kappa = torch.softmax(-distances / temperature, dim=-1)
    a_m = (kappa.unsqueeze(-1) * actions).sum(-2)
    # a convex combination of values in [0, 1]; the clamp removes float32 rounding above 1 (k > 1, lambda 0)
    w = (kappa * memory_weight(distances, lamda)).sum(-1, keepdim=True).clamp(max=1.0)
    return a_m, w


class MCNNActor(TensorDictSequential):
    """The MCNN policy as a ``TensorDictSequential``: lookup, scaler, backbone, blend.

    Args:
        memory_bank: a built :class:`~torchrl_mcnn.memories.bank.MemoryBank` (see
            :func:`~torchrl_mcnn.memories.builders.build_memories`). Its ``loc``/``scale`` z-score the
            backbone input.
        backbone: any ``nn.Module`` mapping the z-scored observation ``(*B, D)`` to a raw action
            ``(*B, A)``, or a ``TensorDictModule`` (it should read ``("mcnn", "observation")``
            and write ``("mcnn", "raw_action")``; its first out_key is used). Default: torchrl's
            ``MLP`` 256-256 ReLU.
        action_spec: a torchrl ``Bounded`` action spec: actions are normalized to ``[-1, 1]`` by
            its bounds. Alternatively ``action_low``/``action_high``; default ``[-1, 1]``.
        lamda: ``lambda`` (paper: 10).
        lipschitz: ``L`` (paper: 1).
        squash: how the backbone is bounded (``"hard"`` is the paper's).
        num_cells: hidden sizes of the default MLP.
        in_key: observation key.
        out_key: action key.
        memory_key: prefix of the memory keys.
        k: nearest memories in the memory term (1: the paper's; see :class:`MCNNBlend`).
        kernel_temperature: the k-nearest-memory kernel's ``T``.
        input_loc / input_scale / input_clip: the network's input normalization (see
            :func:`input_normalization`). Default: the bank's z-scoring, no clip. The memory
            search always uses the bank's own ``loc``/``scale``.

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> from torchrl_mcnn import MCNNActor, build_memories
        >>> bank = build_memories(torch.randn(100, 4), torch.rand(100, 2), method="random", seed=0)
        >>> actor = MCNNActor(bank, action_spec=Bounded(0.0, 1.0, shape=(2,)))
        >>> from tensordict import TensorDict
        >>> out = actor(TensorDict({"observation": torch.randn(7, 4)}, [7]))
        >>> out["action"].shape, out["memory", "weight"].shape
        (torch.Size([7, 2]), torch.Size([7, 1]))
    """

    def __init__(
        self,
        memory_bank: MemoryBank,
        backbone: nn.Module | TensorDictModuleBase | None = None,
        *,
        action_spec=None,
        action_low=None,
        action_high=None,
        lamda: float = 10.0,
        lipschitz: float = 1.0,
        squash: SquashName = "hard",
        num_cells: Sequence[int] = (256, 256),
        in_key: NestedKey = "observation",
        out_key: NestedKey = "action",
        memory_key: NestedKey = "memory",
        k: int = 1,
        kernel_temperature: float = 1.0,
        input_loc: torch.Tensor | None = None,
        input_scale: torch.Tensor | None = None,
        input_clip: float | None = None,
    ):
        k = check_memory_bank("MCNNActor", memory_bank, k)
        obs_dim, action_dim = memory_bank.obs_dim, memory_bank.action_dim
        if action_spec is not None:
            scaler = ActionScaler.from_spec(action_spec)
        else:
            scaler = ActionScaler(action_low, action_high, action_dim=action_dim)
        if scaler.low.ndim > 1:
            raise ValueError(
                f"MCNNActor: the action bounds have shape {tuple(scaler.low.shape)}, a batched (vectorised-env) action "
                f"spec; pass the unbatched spec of one env, shape ({action_dim},) (e.g. `env.full_action_spec_unbatched"
                "['action']` or `env.action_spec[0]`): the actor runs on any batch."
            )
        if scaler.low.shape[-1] != action_dim:
            raise ValueError(
                f"action bounds have shape {tuple(scaler.low.shape)} but the memories hold actions of size {action_dim}."
            )
        norm_key, raw_key = ("mcnn", "observation"), ("mcnn", "raw_action")
        lookup = MemoryLookup(memory_bank, in_key=in_key, memory_key=memory_key, k=k)
        scaler_obs = ObservationScaler(
            memory_bank.loc if input_loc is None else torch.as_tensor(input_loc).to(memory_bank.loc),
            memory_bank.scale if input_scale is None else torch.as_tensor(input_scale).to(memory_bank.scale),
            in_key=in_key, out_key=norm_key, clip=input_clip,
        )
        if scaler_obs.loc.shape != (obs_dim,) or scaler_obs.scale.shape != (obs_dim,):
            raise ValueError(
                f"MCNNActor: input_loc/input_scale have shapes {tuple(scaler_obs.loc.shape)}/"
                f"{tuple(scaler_obs.scale.shape)}, expected ({obs_dim},)."
            )
        net = _wrap_backbone(backbone, obs_dim, action_dim, num_cells, norm_key, raw_key)
        blend = MCNNBlend(
            scaler, lamda=lamda, lipschitz=lipschitz, squash=squash, raw_key=net.out_keys[0],
            memory_key=memory_key, out_key=out_key, k=k, temperature=kernel_temperature,
        )
        super().__init__(lookup, scaler_obs, net, blend)
        dtype = memory_bank.observations.dtype
        if dtype != scaler.low.dtype:
            # a float64 bank (float64 data) gets float64 bounds, scaler and blend; and the default MLP
            scaler.to(dtype)
            blend.to(dtype)
            if backbone is None:
                net.to(dtype)
        self._check_memory_actions()

    # ------------------------------------------------------------------ saving and loading
    def _check_memory_actions(self, actions: torch.Tensor | None = None) -> None:
        """Raises if a memory action (the bank's, or ``actions``) lies outside the action bounds (the policy would return it)."""
        bank = self.memory_bank
        if actions is None and not bank.is_built:
            return
        check_memory_actions("MCNNActor", bank.memories()[1] if actions is None else actions, self.blend.action_scaler)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """Loads weights, memories, ``lamda``, ``L`` and ``squash``; on any error the actor is left unchanged.

        The memory bank may have another size than the actor's (it is resized). The loaded memory
        actions are checked against the loaded action bounds.
        """

        return load_or_restore(self, functools.partial(TensorDictSequential.load_state_dict, self), state_dict,
                               strict=strict, assign=assign, check=self._check_memory_actions)

    @classmethod
    def from_state_dict(
        cls,
        state_dict,
        backbone: nn.Module | TensorDictModuleBase | None = None,
        *,
        num_cells: Sequence[int] | None = None,
        in_key: NestedKey = "observation",
        out_key: NestedKey = "action",
        memory_key: NestedKey = "memory",
    ) -> MCNNActor:
        """An actor rebuilt from a saved ``actor.state_dict()``: memories, bounds, ``lamda``, ``L``, ``squash``, weights.

        No dummy bank is needed: the bank is sized from the saved one. For the default MLP the
        hidden sizes are read from the saved weights (or pass ``num_cells``); a custom backbone
        must be passed, built as it was.

        Raises:
            KeyError: if the state_dict is not an ``MCNNActor``'s (the message names the missing key).
            RuntimeError: if it does not load (e.g. a backbone that does not match).

        Examples:
            >>> import torch
            >>> from torchrl_mcnn import MCNNActor, build_memories
            >>> actor = MCNNActor(build_memories(torch.randn(50, 3), torch.rand(50, 2), method="random"), lamda=2.0)
            >>> clone = MCNNActor.from_state_dict(actor.state_dict())
            >>> float(clone.blend.lamda), clone.memory_bank.num_memories
            (2.0, 5)
        """
        bank = MemoryBank.from_state_dict(state_dict, prefix="module.0.memory_bank.")
        for key in ("module.3.action_scaler.low", "module.3.action_scaler.high"):
            if key not in state_dict:
                raise KeyError(f"MCNNActor.from_state_dict: no {key!r} in the state_dict; is it an MCNNActor's?")
        if backbone is None and num_cells is None:
            layers = sorted(
                (int(k.split(".")[3]), v) for k, v in state_dict.items()
                if k.startswith("module.2.module.") and k.endswith(".weight") and k.split(".")[3].isdigit()
            )
            if not layers:
                raise KeyError("MCNNActor.from_state_dict: no default-MLP weights under 'module.2.module.'; pass the backbone.")
            num_cells = [w.shape[0] for _, w in layers[:-1]]
        extra = state_dict.get("module.3._extra_state") or {}
        extra = extra if isinstance(extra, dict) else {}
        clip = state_dict.get("module.1.clip")
        actor = cls(
            bank, backbone, action_low=state_dict["module.3.action_scaler.low"],
            action_high=state_dict["module.3.action_scaler.high"],
            lamda=float(state_dict.get("module.3.lamda", 10.0)),
            lipschitz=float(state_dict.get("module.3.lipschitz", 1.0)),
            squash=extra.get("squash", "hard"), k=int(extra.get("k", 1)),
            kernel_temperature=float(extra.get("temperature", 1.0)),
            input_clip=None if clip is None or not torch.isfinite(clip) else float(clip),
            num_cells=num_cells if num_cells is not None else (256, 256),
            in_key=in_key, out_key=out_key, memory_key=memory_key,
        )
        actor.load_state_dict(state_dict)
        return actor

    # named access to the parts
    @property
    def lookup(self) -> MemoryLookup:
        return self.module[0]

    @property
    def memory_bank(self) -> MemoryBank:
        return self.module[0].memory_bank

    @property
    def observation_scaler(self) -> ObservationScaler:
        return self.module[1]

    @property
    def backbone(self) -> TensorDictModuleBase:
        return self.module[2]

    @property
    def blend(self) -> MCNNBlend:
        return self.module[3]

    def network_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The network's own bounded action ``unnormalize(L clip_beta(g(s)))``, in env units, with no memory lookup.

        It is the actor's action wherever ``w = 0``. Training it alone (behaviour cloning of this action) is how
        the interpolating variant's network is trained before its memories join: at a memory ``w = 1`` and the
        blended action gives the network no gradient. ``tensordict`` is not written to.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl_mcnn import MCNNActor, build_memories
            >>> obs, act = torch.randn(50, 3), torch.rand(50, 2) * 2 - 1
            >>> actor = MCNNActor(build_memories(obs, act, method="random", fraction=1.0), lamda=1.0)
            >>> td = TensorDict({"observation": obs[:4]}, [4])
            >>> torch.allclose(actor(td.clone())["action"], act[:4], atol=1e-6)  # every point is a memory: w = 1
            True
            >>> actor.network_action(td).shape, "action" in td.keys()
            (torch.Size([4, 2]), False)
        """
        obs = tensordict.select(*self.observation_scaler.in_keys).clone(False)
        raw = self.backbone(self.observation_scaler(obs)).get(self.blend.in_keys[2])
        return self.blend.network_action(raw)

    def set_memories(self, bank: MemoryBank, update_normalization: bool = True) -> None:
        """Replaces the memories with those of ``bank`` (in place: losses built earlier see them).

        Args:
            bank: a built bank with the same observation and action sizes.
            update_normalization: also copy its ``loc``/``scale`` into the backbone's input scaler.
        """
        if not bank.is_built:
            raise RuntimeError("set_memories: the new memory bank is empty; build it first.")
        if (bank.obs_dim, bank.action_dim) != (self.memory_bank.obs_dim, self.memory_bank.action_dim):
            raise ValueError(
                f"set_memories: new bank has obs/action sizes {(bank.obs_dim, bank.action_dim)}, the actor "
                f"was built for {(self.memory_bank.obs_dim, self.memory_bank.action_dim)}."
            )
        observations, actions, indices = bank.memories()
        self._check_memory_actions(actions)  # before anything is written
        self.memory_bank.set_memories(observations, actions, indices=indices, loc=bank.loc, scale=bank.scale, eps=0.0)
        if update_normalization:
            self.observation_scaler.set_stats(bank.loc, bank.scale)

    def add_memories(self, observations: torch.Tensor, actions: torch.Tensor, **kwargs) -> torch.Tensor:
        """Adds memories to the bank in place (:meth:`MemoryBank.add`) after checking the actions against the bounds.

        The bank needs a fixed capacity first (``actor.memory_bank.set_capacity(C)``). Returns the rows written.
        """
        if isinstance(actions, torch.Tensor) and actions.ndim == 2:
            self._check_memory_actions(actions)
        return self.memory_bank.add(observations, actions, **kwargs)

    # torchrl's stochastic losses read these from the actor; a deterministic actor has neither.
    _NOT_PROBABILISTIC = (
        "MCNNActor is deterministic: this loss (SACLoss, IQLLoss, CQLLoss, PPO, A2C) needs a probabilistic actor "
        "with a distribution. Wrap it: `ProbabilisticMCNNActor.from_actor(actor)` "
        "(torchrl_mcnn.modules.probabilistic); TD3Loss, TD3BCLoss, DDPGLoss and BCLoss take the MCNNActor as is."
    )

    @property
    def log_prob_keys(self):
        raise TypeError(self._NOT_PROBABILISTIC)

    def get_dist(self, *args, **kwargs):
        raise TypeError(self._NOT_PROBABILISTIC)
