"""``BeTLoss`` and ``MCNNBeTLoss``: the official BeT / MCNN+BeT objective over every token of the window.

For each token (as the official ``bet.py``, which trains all ``N x T`` tokens, not only the last):
the true bin is the centre nearest to the (normalized) expert action, and

* ``loss_bin = focal(logits, bin)`` (gamma 2; gamma 0 is cross-entropy);
* ``loss_offset = 1000 * MSE(predicted offset of the true bin, a - c_bin)``.

For MCNN+BeT the predicted offset is the official blend
``(a_m - c_bin) w + 2 L (1 - w) clip_beta(o_bin / 2)`` with each token's own nearest memory,
beta annealed as for the MLP (:func:`~torchrl_mcnn.functional.beta_schedule`). Padded positions
of a window (``("window", "padded")`` from :class:`~torchrl_mcnn.data.windows.EpisodeWindows`) do
not count.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_mcnn.modules.bet import BeTActor
    >>> from torchrl_mcnn.objectives.bet import BeTLoss
    >>> obs, act = torch.randn(300, 4), torch.rand(300, 2) * 2 - 1
    >>> actor = BeTActor.from_data(obs, act, num_bins=8, window=3, n_layer=1, n_head=2, n_embd=16)
    >>> batch = TensorDict({"observation_window": obs[:30].reshape(10, 3, 4), "action": act[:30].reshape(10, 3, 2)}, [10])
    >>> out = BeTLoss(actor)(batch)
    >>> sorted(out.keys())
    ['loss_bin', 'loss_offset', 'offset_mse']
    >>> (out["loss_bin"] + out["loss_offset"]).backward()
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch.nn import functional as F

from torchrl_mcnn.functional import beta_schedule, check_real, clip_beta
from torchrl_mcnn.modules.bet import BeTActor, MCNNBeTActor
from torchrl_mcnn.modules.mcnn import MemoryLookup
from torchrl_mcnn.objectives.common import ImitationLoss

__all__ = ["BeTLoss", "MCNNBeTLoss", "focal_loss"]


def focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float = 2.0) -> torch.Tensor:
    """Per-element focal loss ``-(1 - p_t)^gamma log p_t`` (Lin et al. 2017; gamma 0 is cross-entropy).

    Args:
        logits: ``(*B, K)``.
        target: ``(*B,)`` class indices.
        gamma: focusing parameter (BeT: 2).

    Examples:
        >>> logits, target = torch.randn(6, 5), torch.tensor([0, 1, 2, 3, 4, 0])
        >>> torch.allclose(focal_loss(logits, target, 0.0), torch.nn.functional.cross_entropy(logits, target, reduction="none"))
        True
    """
    logp = F.log_softmax(logits, dim=-1).gather(-1, target.unsqueeze(-1)).squeeze(-1)
    if gamma == 0:
        return -logp
    return -((1.0 - logp.exp()) ** gamma) * logp


class BeTLoss(ImitationLoss):
    """The BeT loss: focal cross-entropy on the true bin plus ``offset_weight`` x MSE of its offset.

    Args:
        actor_network: a :class:`~torchrl_mcnn.modules.bet.BeTActor`.

    Keyword Args:
        gamma: focal-loss gamma (official: 2).
        offset_weight: the offset-MSE multiplier (official: 1000).
        reduction: ``"mean"`` (default, over the valid tokens; ``None`` means ``"mean"``), ``"sum"`` or
            ``"none"`` (``loss_bin`` ``(B, T)``, ``loss_offset`` ``(B, T, A)``, zero at padded tokens).

    The batch is ``[B]`` with ``window_key`` ``(B, T, D)`` and the expert ``action`` ``(B, T, A)``
    for every token (:class:`~torchrl_mcnn.data.windows.EpisodeWindows` gives it). Outputs
    ``loss_bin``, ``loss_offset`` (weighted) and ``offset_mse`` (unweighted, detached).
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            action: the expert action of every token, ``(B, T, A)``. Default ``"action"``.
            pad_mask: boolean ``(B, T)``, ``True`` at padded tokens. Default ``("window", "padded")``
                (absent means no padding).
        """

        action: NestedKey = "action"
        pad_mask: NestedKey | None = ("window", "padded")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_bin", "loss_offset", "offset_mse"]
    actor_network: BeTActor
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    _actor_type: type = BeTActor

    def __init__(
        self,
        actor_network: BeTActor,
        *,
        gamma: float = 2.0,
        offset_weight: float = 1000.0,
        reduction: Literal["mean", "sum", "none"] | None = "mean",
    ):
        if not isinstance(actor_network, self._actor_type):
            raise TypeError(
                f"{type(self).__name__} needs a {self._actor_type.__name__}, got {type(actor_network).__name__}."
            )
        if reduction is None:
            reduction = "mean"
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"Unknown reduction {reduction!r}; use 'mean', 'sum' or 'none'.")
        super().__init__()
        self._in_keys = None
        self.convert_to_functional(actor_network, "actor_network")
        self.gamma = check_real("gamma", gamma, low=0.0)
        self.offset_weight = check_real("offset_weight", offset_weight, low=0.0)
        self.reduction = reduction

    def _input_keys(self) -> list:
        return [self.tensor_keys.action, self.actor_network.network.window_key]

    # ------------------------------------------------------------------ the pieces
    def _expert(self, tensordict: TensorDictBase, window: torch.Tensor) -> torch.Tensor:
        key = self.tensor_keys.action
        expert = tensordict.get(key, None)
        if expert is None:
            raise KeyError(f"{type(self).__name__}: the batch has no expert action at {key!r}.")
        a = self.actor_network.sampler.action_scaler.low.shape[-1]
        if expert.shape != (*window.shape[:-1], a):
            raise ValueError(
                f"{type(self).__name__}: the expert action {key!r} has shape {tuple(expert.shape)}, expected "
                f"{(*window.shape[:-1], a)}: one action per token of the window {tuple(window.shape)} "
                "(take windows from `EpisodeWindows`)."
            )
        if not torch.isfinite(expert).all():
            raise ValueError(f"{type(self).__name__}: the expert action {key!r} contains NaN or inf.")
        return expert

    def _valid(self, tensordict: TensorDictBase, shape: torch.Size) -> torch.Tensor | None:
        if self.tensor_keys.pad_mask is None:
            return None
        pad = tensordict.get(self.tensor_keys.pad_mask, None)
        if pad is None:
            return None
        if pad.dtype != torch.bool or pad.shape != shape:
            raise ValueError(
                f"{type(self).__name__}: pad_mask {self.tensor_keys.pad_mask!r} must be boolean {tuple(shape)} "
                f"(True = padded), got {pad.dtype} {tuple(pad.shape)}."
            )
        return ~pad

    def _reduce(self, loss: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
        if valid is not None:
            v = valid.reshape(*valid.shape, *([1] * (loss.ndim - valid.ndim))).expand_as(loss)
            loss = torch.where(v, loss, torch.zeros_like(loss))
            count = v.sum()
        else:
            count = loss.numel()
        if self.reduction == "none":
            return loss
        if self.reduction == "sum":
            return loss.sum()
        return loss.sum() / (count.clamp_min(1) if isinstance(count, torch.Tensor) else max(count, 1))

    def _predicted_offset(self, tensordict, offsets, bins, centers, normalized_expert):
        return offsets.gather(-2, bins[..., None, None].expand(*bins.shape, 1, offsets.shape[-1])).squeeze(-2)

    def _extra(self, tensordict: TensorDictBase, valid) -> dict:
        return {}

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``loss_bin``, ``loss_offset`` (and diagnostics) over the valid tokens of the batch's windows."""
        actor = self.actor_network
        tensordict = tensordict.copy()
        window = tensordict.get(actor.network.window_key, None)
        if window is None:
            raise KeyError(
                f"{type(self).__name__}: the batch has no observation window {actor.network.window_key!r}; take "
                "windows from `torchrl_mcnn.data.windows.EpisodeWindows`."
            )
        expert = self._expert(tensordict, window)
        valid = self._valid(tensordict, window.shape[:-1])
        self._prepare(tensordict)
        with self.actor_network_params.to_module(actor, preserve_module_state=False):
            logits, offsets = actor.network.tokens(tensordict)
            sampler = actor.sampler
            centers = sampler.centers
            target = sampler.action_scaler.normalize(expert)
            bins = torch.cdist(target.reshape(-1, target.shape[-1]), centers).argmin(-1).reshape(target.shape[:-1])
            true_offset = target - centers[bins]
            pred = self._predicted_offset(tensordict, offsets, bins, centers, target)
        loss_bin = self._reduce(focal_loss(logits, bins, self.gamma), valid)
        mse = self._reduce((pred - true_offset).pow(2), valid)
        out = {
            "loss_bin": loss_bin,
            "loss_offset": self.offset_weight * mse,
            "offset_mse": mse.detach(),
        }
        out.update(self._extra(tensordict, valid))
        return TensorDict(out, batch_size=[])

    def _prepare(self, tensordict: TensorDictBase) -> None:
        pass


class MCNNBeTLoss(BeTLoss):
    """The MCNN+BeT loss: :class:`BeTLoss` with the official blended offset and the beta schedule.

    The predicted offset of the true bin ``c`` is ``(a_m - c) w + 2 L (1 - w) clip_beta(o / 2)``,
    the memory of **each token** (looked up in the actor's bank, or reused from the batch with
    ``reuse_memory_keys=True``); the target is ``a - c``, as the official code.

    Keyword Args:
        beta_schedule: ``"official"`` (``0.99 (1 - floor(step / 10) / 10)`` for 100 steps, then 0),
            ``"constant"`` or ``"zero"``.
        beta / beta_warmup_steps: the schedule's start and length.
        reuse_memory_keys: use ``("memory", ...)`` keys already in the batch (per token).
        other arguments: as :class:`BeTLoss`.

    Outputs ``loss_bin``, ``loss_offset``, ``offset_mse``, ``memory_weight``, ``memory_distance`` and ``beta``.
    """

    out_keys = ["loss_bin", "loss_offset", "offset_mse", "memory_weight", "memory_distance", "beta"]
    actor_network: MCNNBeTActor
    _actor_type = MCNNBeTActor

    def __init__(
        self,
        actor_network: MCNNBeTActor,
        *,
        gamma: float = 2.0,
        offset_weight: float = 1000.0,
        reduction: Literal["mean", "sum", "none"] | None = "mean",
        beta_schedule: Literal["official", "constant", "zero"] = "official",
        beta: float = 0.99,
        beta_warmup_steps: int = 100,
        reuse_memory_keys: bool = False,
    ):
        if beta_schedule not in ("official", "constant", "zero"):
            raise ValueError(f"Unknown beta_schedule {beta_schedule!r}; use 'official', 'constant' or 'zero'.")
        super().__init__(actor_network, gamma=gamma, offset_weight=offset_weight, reduction=reduction)
        self.beta_schedule = beta_schedule
        self.beta = check_real("beta", beta, low=0.0)
        self.beta_warmup_steps = int(beta_warmup_steps)
        self.reuse_memory_keys = reuse_memory_keys
        self.register_buffer("step", torch.zeros((), dtype=torch.long))
        self._beta_now = 0.0

    def current_beta(self) -> float:
        """The beta the next training forward will use."""
        if self.beta_schedule == "zero":
            return 0.0
        if self.beta_schedule == "constant":
            return self.beta
        return beta_schedule(int(self.step), warmup_steps=self.beta_warmup_steps, start=self.beta)

    def _prepare(self, tensordict: TensorDictBase) -> None:
        # each token's nearest memory, from the actor's live bank (never a stale functional copy)
        actor = self.actor_network
        lookup = MemoryLookup(
            actor.memory_bank, in_key=actor.network.window_key, memory_key=actor.sampler.memory_key,
            reuse=self.reuse_memory_keys, k=actor.lookup.k,
        )
        lookup(tensordict)
        training = self.training and torch.is_grad_enabled()
        self._beta_now = self.current_beta() if training else 0.0

    def _predicted_offset(self, tensordict, offsets, bins, centers, normalized_expert):
        sampler = self.actor_network.sampler
        raw = super()._predicted_offset(tensordict, offsets, bins, centers, normalized_expert)
        mem_action, w = sampler.memory_term(tensordict)
        if mem_action.shape != normalized_expert.shape:
            raise ValueError(
                f"MCNNBeTLoss: the memory actions have shape {tuple(mem_action.shape)}, the expert actions "
                f"{tuple(normalized_expert.shape)}; with reuse_memory_keys the batch must carry one memory per token."
            )
        c = centers[bins]
        self._w = w.detach()
        # the official blended offset, unclamped (a clamp would stop the gradient of an overshooting offset)
        a_m = sampler.action_scaler.normalize(mem_action)
        return (a_m - c) * w + 2.0 * sampler.lipschitz * (1.0 - w) * clip_beta(raw / 2.0, self._beta_now)

    def _extra(self, tensordict: TensorDictBase, valid) -> dict:
        distance = tensordict.get(self.actor_network.lookup.out_keys[1]).detach()
        w = self._w
        if valid is not None:
            v = valid.unsqueeze(-1)
            mean_w = (w * v).sum() / v.sum().clamp_min(1)
            mean_d = (distance * v).sum() / v.sum().clamp_min(1)
        else:
            mean_w, mean_d = w.mean(), distance.mean()
        beta = self._beta_now
        if self.training and torch.is_grad_enabled():
            self.step += 1
        return {"memory_weight": mean_w, "memory_distance": mean_d, "beta": torch.tensor(beta)}
