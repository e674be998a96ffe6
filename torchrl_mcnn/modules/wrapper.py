"""Memories around any trained policy: the memory blend applied to the policy's action.

:class:`MCNNPolicyWrapper` takes any ``TensorDictModule`` policy that reads ``observation`` and writes
``action`` (TorchRL's ``DiffusionActor``, an epsilon-prediction diffusion policy, a recurrent or
pretrained actor) and a memory bank, and returns

    a(s) = a_m w + (1 - w) clip(pi(s)),      w = exp(-lambda d)

with ``(a_m, d)`` the nearest memory (or the k-nearest kernel, ``k > 1``) and ``clip`` to the action
bounds: the same :class:`~torchrl_mcnn.modules.mcnn.MCNNBlend` the MCNN actor uses, fed the policy's
action in normalized units with ``L = 1`` and the hard clip. ``lambda = 0`` is 1-NN (VINN for
``k > 1``), a large ``lambda`` is the policy itself (clipped to the bounds), and the action is exactly
the memory's where ``d = 0``. This is how the recipe builds the interpolating variant of a backbone whose
chain has no place for a blend inside it (``diffusion_bc_interp``, ``torchrl_diffusion_interp``); MCNN+Diffusion
and MCNN+BeT blend inside the sampler instead (the official method).

Why not a torchrl module: torchrl has no module that blends one policy's action with a lookup's by a
distance-dependent weight.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl.data import Bounded
    >>> from torchrl_mcnn import MemoryBank
    >>> obs, act = torch.randn(50, 3), torch.rand(50, 2) * 2 - 1
    >>> policy = TensorDictModule(torch.nn.Linear(3, 2), in_keys=["observation"], out_keys=["action"])
    >>> wrapped = MCNNPolicyWrapper(policy, MemoryBank.from_tensors(obs, act),
    ...                             action_spec=Bounded(-1.0, 1.0, shape=(2,)), lamda=10.0)
    >>> td = wrapped(TensorDict({"observation": obs[:4]}, [4]))
    >>> torch.equal(td["action"], act[:4])  # at a memory: its action, whatever the policy says
    True
    >>> wrapped.blend.lamda = 0.0  # 1-NN everywhere
    >>> torch.equal(wrapped(TensorDict({"observation": obs[:4] + 0.1}, [4]))["action"],
    ...             act[wrapped.memory_bank.lookup(obs[:4] + 0.1).index])
    True
"""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_mcnn.memories.bank import MemoryBank, load_or_restore
from torchrl_mcnn.modules.mcnn import MCNNBlend, MemoryLookup, check_memory_actions, check_memory_bank
from torchrl_mcnn.modules.normalization import ActionScaler

__all__ = ["MCNNPolicyWrapper"]


class MCNNPolicyWrapper(TensorDictModuleBase):
    """Memories around a trained policy: ``a = a_m w + (1 - w) clip(pi(s))`` (see the module docstring).

    Args:
        policy: a ``TensorDictModuleBase`` that reads ``in_key`` (and any other keys it needs) and writes
            ``policy_out_key``. It runs on the same tensordict, so the other keys it writes stay.
        memory_bank: the memories (built, with actions inside the action bounds).
        action_spec: a bounded action spec (or ``action_low`` / ``action_high``): the clip and the blend's units.
        lamda: ``lambda``; ``0`` is the memories alone, a large value the policy alone.
        lipschitz: ``L``, the scale of the clipped policy action around the centre of the bounds (1: the bounds).
        k: nearest memories in the memory term (1: the paper's; see :class:`~torchrl_mcnn.modules.mcnn.MCNNBlend`).
        kernel_temperature: the k-nearest kernel's ``T``.
        in_key: the observation key the memories are searched with.
        out_key: the action key written.
        memory_key: prefix of the memory keys written (``index``, ``distance``, ``action``, ``weight``).
        policy_out_key: the key the policy writes its action to (default: ``out_key``).

    Raises:
        TypeError: ``policy`` is not a tensordict module, or ``memory_bank`` not a ``MemoryBank``.
        RuntimeError: an empty bank (as every memory actor: :func:`~torchrl_mcnn.modules.mcnn.check_memory_bank`).
        ValueError: ``k`` larger than the bank, bounds that do not match the memory actions' size, or memory
            actions outside the bounds.
    """

    RAW_KEY = ("mcnn", "raw_action")

    def __init__(
        self,
        policy: TensorDictModuleBase,
        memory_bank: MemoryBank,
        *,
        action_spec=None,
        action_low=None,
        action_high=None,
        lamda: float = 10.0,
        lipschitz: float = 1.0,
        k: int = 1,
        kernel_temperature: float = 1.0,
        in_key: NestedKey = "observation",
        out_key: NestedKey = "action",
        memory_key: NestedKey = "memory",
        policy_out_key: NestedKey | None = None,
    ):
        super().__init__()
        if not isinstance(policy, TensorDictModuleBase):
            raise TypeError(f"MCNNPolicyWrapper needs a TensorDictModule policy (reading {in_key!r}, writing an "
                            f"action), got {type(policy).__name__}; wrap a plain nn.Module in "
                            "tensordict.nn.TensorDictModule first.")
        k = check_memory_bank("MCNNPolicyWrapper", memory_bank, k)
        action_dim = memory_bank.action_dim
        scaler = (ActionScaler.from_spec(action_spec, action_dim=action_dim) if action_spec is not None
                  else ActionScaler(action_low, action_high, action_dim=action_dim))
        if scaler.low.shape != (action_dim,):
            raise ValueError(f"MCNNPolicyWrapper: the action bounds have shape {tuple(scaler.low.shape)} but the "
                             f"memories hold actions of size {action_dim}; pass the unbatched spec of one env.")
        scaler.to(memory_bank.actions.dtype)
        check_memory_actions("MCNNPolicyWrapper", memory_bank.actions, scaler)
        self.policy = policy
        self.policy_out_key = out_key if policy_out_key is None else policy_out_key
        self.lookup = MemoryLookup(memory_bank, in_key=in_key, memory_key=memory_key, k=k)
        self.blend = MCNNBlend(scaler, lamda=lamda, lipschitz=lipschitz, squash="hard", raw_key=self.RAW_KEY,
                               memory_key=memory_key, out_key=out_key, k=k, temperature=kernel_temperature)
        extra = [key for key in policy.in_keys if key != in_key]
        self.in_keys = [in_key, *extra]
        self.out_keys = [*self.lookup.out_keys, self.RAW_KEY, *self.blend.out_keys]

    @property
    def memory_bank(self) -> MemoryBank:
        return self.lookup.memory_bank

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """Loads the policy, the memories and ``lamda``; the loaded memory actions are checked against the bounds,
        and on any error the wrapper is left unchanged (as :meth:`MCNNActor.load_state_dict`)."""

        return load_or_restore(
            self, functools.partial(TensorDictModuleBase.load_state_dict, self), state_dict, strict=strict,
            assign=assign,
            check=lambda: check_memory_actions("MCNNPolicyWrapper", self.memory_bank.actions, self.blend.action_scaler))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.lookup(tensordict)
        out = self.policy(tensordict)
        if out is not None and out is not tensordict:  # a module that returns a new tensordict
            tensordict.update(out)
        action = tensordict.get(self.policy_out_key, None)
        if action is None:
            raise KeyError(f"MCNNPolicyWrapper: the wrapped policy wrote no {self.policy_out_key!r} entry (keys: "
                           f"{list(tensordict.keys(True, True))}); pass policy_out_key=<the key it writes>.")
        mem_action = tensordict.get(self.lookup.out_keys[2])
        if action.shape != mem_action.shape:
            raise ValueError(f"MCNNPolicyWrapper: the policy's {self.policy_out_key!r} has shape "
                             f"{tuple(action.shape)}, the memory action {tuple(mem_action.shape)} (nothing is "
                             "broadcast).")
        scaler = self.blend.action_scaler
        tensordict.set(self.RAW_KEY, scaler.normalize(action.to(scaler.low.dtype)))
        return self.blend(tensordict)

    @torch.no_grad()
    def policy_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The wrapped policy's action, clipped to the bounds: the wrapper's action where ``w = 0``."""
        td = self(tensordict.clone(False))
        return self.blend.network_action(td.get(self.RAW_KEY))
