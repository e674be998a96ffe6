"""``MCNNLoss``: behaviour cloning for MCNN actors, with the beta schedule and memory diagnostics.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_mcnn import MCNNActor, MCNNLoss, build_memories
    >>> obs, act = torch.randn(256, 4), torch.rand(256, 2) * 2 - 1
    >>> actor = MCNNActor(build_memories(obs, act, method="random", seed=0))
    >>> loss = MCNNLoss(actor)
    >>> out = loss(TensorDict({"observation": obs, "action": act}, [256]))
    >>> sorted(out.keys())
    ['beta', 'loss_bc', 'memory_distance', 'memory_weight']
    >>> out["loss_bc"].backward()
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from torchrl_mcnn.functional import beta_schedule, squash
from torchrl_mcnn.memories.bank import load_or_restore
from torchrl_mcnn.modules.mcnn import MCNNActor
from torchrl_mcnn.objectives.common import ImitationLoss

__all__ = ["MCNNLoss"]


class MCNNLoss(ImitationLoss):
    """Behaviour-cloning MSE on the MCNN action, in normalized action units.

    It is torchrl's ``BCLoss`` with what MCNN needs on top:

    * it steps the beta schedule: during each training forward the actor's clip uses
      ``beta(step)`` (``"official"``: ``0.99 (1 - floor(step / 10) / 10)`` for 100 steps, then 0;
      ``"constant"``: ``beta`` throughout, the leaky-clip ablation; ``"zero"``: the hard clip).
      Outside the loss (rollouts, evaluation) beta is 0;
    * it returns diagnostics: the mean memory weight ``w`` and distance over the batch;
    * it sees rebuilt memories: the actor's memory bank is read live, never through the
      functional copy of its buffers.

    Args:
        actor_network: an :class:`~torchrl_mcnn.modules.mcnn.MCNNActor`.

    Keyword Args:
        loss_function: ``"l2"`` (MSE, default), ``"l1"`` or ``"smooth_l1"``.
        reduction: ``"mean"`` (default; ``None`` means ``"mean"``, as in torchrl's losses), ``"sum"``
            or ``"none"``. Masked rows never count: ``"mean"`` divides by the number of valid elements.
        beta_schedule: ``"official"`` (default), ``"constant"`` or ``"zero"``.
        beta: the starting (or constant) beta, default 0.99.
        beta_warmup_steps: length of the annealing (official: 100).
        normalize_actions: compare actions in normalized ``[-1, 1]`` units (default) or env units.
        train_on: ``"blend"`` (default, the paper): the MSE is on the blended MCNN action, so the
            network learns what the memories leave over. ``"network"``: the MSE is on the bounded
            network alone, ``L * squash(g(s))`` (it learns a full policy, as MLP-BC does) while
            the memories blend in at inference only. This is the "interpolating" variant.
        reuse_memory_keys: use the nearest-memory keys already in the batch (written once for
            the whole dataset by a :class:`~torchrl_mcnn.envs.transforms.MemoryTransform`) instead of
            searching the bank at every step. Only the loss's own forward reuses them.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            action: the expert action (input) and the actor's prediction key. Default ``"action"``.
            memory_weight: the blend weight the actor writes. Default ``("memory", "weight")``.
            memory_distance: the nearest-memory distance. Default ``("memory", "distance")``.
            pad_mask: as in torchrl's ``BCLoss``: a boolean entry marking padded rows or action
                elements (``True`` = padded) to leave out of the loss. Default ``None`` (none).
                TorchRL's automatic masks (``("collector", "mask")``, ``shifted_valid``) are
                honoured as well, through ``LossModule._reduce_loss``.
        """

        action: NestedKey = "action"
        memory_weight: NestedKey = ("memory", "weight")
        memory_distance: NestedKey = ("memory", "distance")
        pad_mask: NestedKey | None = None

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_bc", "memory_weight", "memory_distance", "beta"]
    actor_network: MCNNActor
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: MCNNActor,
        *,
        loss_function: Literal["l2", "mse", "l1", "smooth_l1"] = "l2",
        reduction: Literal["mean", "sum", "none"] | None = "mean",
        beta_schedule: Literal["official", "constant", "zero"] = "official",
        beta: float = 0.99,
        beta_warmup_steps: int = 100,
        normalize_actions: bool = True,
        train_on: Literal["blend", "network"] = "blend",
        reuse_memory_keys: bool = False,
    ):
        if not isinstance(actor_network, MCNNActor):
            raise TypeError(
                f"MCNNLoss needs an MCNNActor, got {type(actor_network).__name__}; use torchrl's BCLoss for other actors."
            )
        if loss_function not in ("l2", "mse", "l1", "smooth_l1"):
            raise ValueError(f"Unsupported loss_function {loss_function!r}; use 'l2', 'l1' or 'smooth_l1'.")
        if beta_schedule not in ("official", "constant", "zero"):
            raise ValueError(f"Unknown beta_schedule {beta_schedule!r}; use 'official', 'constant' or 'zero'.")
        if train_on not in ("blend", "network"):
            raise ValueError(f"Unknown train_on {train_on!r}; use 'blend' or 'network'.")
        if reduction is None:
            reduction = "mean"
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"Unknown reduction {reduction!r}; use 'mean', 'sum' or 'none'.")
        super().__init__()
        self._in_keys = None
        self.convert_to_functional(actor_network, "actor_network")
        self.loss_function = loss_function
        self.reduction = reduction
        self.beta_schedule = beta_schedule
        self.beta = float(beta)
        self.beta_warmup_steps = int(beta_warmup_steps)
        self.normalize_actions = normalize_actions
        self.train_on = train_on
        self.reuse_memory_keys = reuse_memory_keys
        # the step of the beta schedule, saved in the state_dict so a resumed run continues it
        self.register_buffer("step", torch.zeros((), dtype=torch.long))

    def _input_keys(self) -> list:
        return [self.tensor_keys.action, *self.actor_network.in_keys]

    def current_beta(self) -> float:
        """The beta the next training forward will use."""
        if self.beta_schedule == "zero":
            return 0.0
        if self.beta_schedule == "constant":
            return self.beta
        return beta_schedule(int(self.step), warmup_steps=self.beta_warmup_steps, start=self.beta)

    def _distance(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        if self.loss_function in ("l2", "mse"):
            return (pred - target).pow(2)
        if self.loss_function == "l1":
            return (pred - target).abs()
        return torch.nn.functional.smooth_l1_loss(pred, target, reduction="none")

    # ------------------------------------------------------------------ the actor's memories
    _BANK_PREFIX = ("module", "0", "memory_bank")

    def _follow_actor_memories(self) -> None:
        """Points this loss's copy of the memory bank at the actor's, if the actor's was resized since.

        Same-size rebuilds are written in place and shared already; a resize reallocates the
        actor's buffers, which a functional copy would otherwise never see.
        """
        bank, params = self.actor_network.memory_bank, self.actor_network_params
        for name, own in bank.named_buffers(recurse=False):
            key = (*self._BANK_PREFIX, name)
            held = params.get(key, None)
            if held is not None and held.shape != own.shape:
                params.set(key, own.to(device=held.device, dtype=held.dtype))

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """Loads the loss (a bank of any size included); on any error the loss and its actor are left unchanged."""
        prefix = "actor_network_params." + ".".join(self._BANK_PREFIX) + "."

        def load(sd, strict: bool = True, assign: bool = False):
            bank_state = {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
            if bank_state:
                # size the actor's bank to the saved one (validating it), then point our copy at it
                self.actor_network.memory_bank.load_state_dict(bank_state, strict=False)
                self._follow_actor_memories()
            return ImitationLoss.load_state_dict(self, sd, strict=strict, assign=assign)

        return load_or_restore(self, load, state_dict, strict=strict, assign=assign,
                               check=self.actor_network._check_memory_actions)

    def _valid_mask(self, tensordict: TensorDictBase, loss: torch.Tensor) -> torch.Tensor | None:
        """The elements that count: not padded, and valid under TorchRL's automatic masks (as ``_reduce_loss``)."""
        pad_valid = self._pad_valid(tensordict)
        mask = None if pad_valid is None else self._expand_loss_mask(pad_valid, loss)
        for key in self._loss_mask_keys():
            auto = tensordict.get(key, None)
            if auto is not None:
                auto = self._expand_loss_mask(auto.bool(), loss)
                mask = auto if mask is None else mask & auto
        return mask

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes ``loss_bc`` and the diagnostics; steps the beta schedule when training."""
        action_key = self.tensor_keys.action
        if action_key not in tensordict.keys(True, True):
            raise KeyError(f"MCNNLoss: the batch has no expert action at {action_key!r}.")
        self._follow_actor_memories()
        tensordict = tensordict.copy()
        expert = tensordict.get(action_key)
        training = self.training and torch.is_grad_enabled()
        beta = self.current_beta() if training else 0.0
        blend = self.actor_network.blend
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            with blend.beta_context(beta), self.actor_network.lookup.reuse_context(self.reuse_memory_keys):
                out = self.actor_network(tensordict)
            if self.train_on == "network":
                raw = out.get(blend.in_keys[2])
                pred = blend.action_scaler.unnormalize(blend.lipschitz * squash(raw, blend.squash, beta))
            else:
                pred = out.get(blend.out_keys[0])
            if pred.shape != expert.shape:
                raise ValueError(
                    f"MCNNLoss: the actor's action has shape {tuple(pred.shape)} but the expert action "
                    f"{action_key!r} has shape {tuple(expert.shape)}."
                )
            if self.normalize_actions:
                scaler = blend.action_scaler
                pred, expert = scaler.normalize(pred), scaler.normalize(expert)
        loss = self._distance(pred, expert)  # elementwise, as BCLoss's MSE
        mask = self._valid_mask(out, loss)
        bad = ~torch.isfinite(expert)
        if mask is not None:
            bad &= mask
        if bad.any():
            row = bad.nonzero()[0].tolist()
            raise ValueError(
                f"MCNNLoss: the expert action {action_key!r} contains NaN or inf (first at index {row}); "
                "clean the dataset, or mark those rows with pad_mask."
            )
        # TorchRL's reduction: pad_mask as BCLoss passes it, the automatic masks read from the batch
        loss = self._reduce_loss(loss, tensordict=out, mask=self._pad_valid(out))
        weight = out.get(self.tensor_keys.memory_weight).detach()
        distance = out.get(self.tensor_keys.memory_distance).detach()
        if training:
            self.step += 1
        row_mask = None if mask is None else mask.reshape(*weight.shape[:-1], -1).any(-1, keepdim=True)
        return TensorDict(
            {
                "loss_bc": loss,
                "memory_weight": _masked_mean(weight, row_mask),
                "memory_distance": _masked_mean(distance, row_mask),
                "beta": torch.tensor(beta),
            },
            batch_size=[],
        )


def _masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return x.mean()
    mask = mask.expand_as(x)
    return torch.where(mask, x, torch.zeros_like(x)).sum() / mask.sum().clamp_min(1)
