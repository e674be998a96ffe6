"""Diffusion losses: :class:`DiffusionPolicyLoss` (Diffusion-BC, epsilon or x0) and :class:`MCNNDiffusionLoss`.

Both are the official ``p_losses`` at a uniform random step ``t``: ``x_t = sqrt(abar_t) a + sqrt(1 - abar_t) eps``
with the expert action ``a`` in normalized units, then an MSE on the noise (epsilon prediction), on the clean
action (x0 prediction), or, for MCNN+Diffusion, on the memory-blended x0 prediction
``x0_hat = a_m w + L (1 - w) clip(f(x_t, t, s))``.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_mcnn.memories.builders import build_memories
    >>> from torchrl_mcnn.modules.diffusion import DiffusionPolicyActor, MCNNDiffusionActor
    >>> from torchrl_mcnn.objectives.diffusion import DiffusionPolicyLoss, MCNNDiffusionLoss
    >>> obs, act = torch.randn(256, 4), torch.rand(256, 2) * 2 - 1
    >>> batch = TensorDict({"observation": obs, "action": act}, [256])
    >>> loss = DiffusionPolicyLoss(DiffusionPolicyActor.from_data(obs, action_dim=2))
    >>> loss(batch)["loss_diffusion"].backward()
    >>> mcnn = MCNNDiffusionLoss(MCNNDiffusionActor(build_memories(obs, act, method="random", seed=0)))
    >>> out = mcnn(batch)
    >>> sorted(out.keys())
    ['beta', 'loss_diffusion', 'memory_distance', 'memory_weight']
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from torchrl_mcnn.functional import beta_schedule as official_beta_schedule
from torchrl_mcnn.functional import squash
from torchrl_mcnn.modules.diffusion import DIFFUSION_OBS_KEY, DiffusionPolicyActor, MCNNDiffusionActor
from torchrl_mcnn.objectives.common import ImitationLoss

__all__ = ["DiffusionPolicyLoss", "MCNNDiffusionLoss"]


class _DiffusionLossBase(ImitationLoss):
    """What both diffusion losses share: keys, reduction, masks, the forward-process sample."""

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            observation: the observation the actor reads. Default ``"observation"``.
            action: the expert action (env units). Default ``"action"``.
            pad_mask: as in torchrl's ``BCLoss``: a boolean entry marking padded rows or action
                elements (``True`` = padded) to leave out of the loss. Default ``None`` (none).
                TorchRL's automatic masks (``("collector", "mask")``, ``shifted_valid``) are honoured
                as well, through ``LossModule._reduce_loss``.
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        pad_mask: NestedKey | None = None

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(self, actor_network, *, reduction: Literal["mean", "sum", "none"] | None = "mean"):
        if reduction is None:
            reduction = "mean"
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"Unknown reduction {reduction!r}; use 'mean', 'sum' or 'none'.")
        super().__init__()
        self._in_keys = None
        # There is no target network, so no functional copy (convert_to_functional): the loss uses the
        # live actor, whose memories, schedule and settings can then never go stale here.
        self.actor_network = actor_network
        self.reduction = reduction

    def _input_keys(self) -> list:
        return [self.tensor_keys.observation, self.tensor_keys.action]

    def _inputs(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor]:
        name = type(self).__name__
        for key in (self.tensor_keys.observation, self.tensor_keys.action):
            if key not in tensordict.keys(True, True):
                raise KeyError(f"{name}: the batch has no {key!r} entry (keys: {list(tensordict.keys(True, True))}).")
        td = tensordict.copy()
        obs_key = self.tensor_keys.observation
        actor_in = self.actor_network.observation_scaler.in_keys[0]
        if obs_key != actor_in:
            td.set(actor_in, td.get(obs_key))
        expert = td.get(self.tensor_keys.action)
        obs = td.get(actor_in)
        if expert.shape[:-1] != obs.shape[:-1] or expert.shape[-1] != self.actor_network.action_scaler.low.shape[-1]:
            raise ValueError(
                f"{name}: the expert action {self.tensor_keys.action!r} has shape {tuple(expert.shape)}, expected "
                f"{(*obs.shape[:-1], self.actor_network.action_scaler.low.shape[-1])} for observations of shape "
                f"{tuple(obs.shape)}."
            )
        return td, expert

    def _check_expert(self, expert: torch.Tensor, valid: torch.Tensor | None, loss: torch.Tensor) -> None:
        bad = ~torch.isfinite(expert)
        if valid is not None:
            bad &= self._expand_loss_mask(valid, loss)
        if bad.any():
            raise ValueError(
                f"{type(self).__name__}: the expert action {self.tensor_keys.action!r} contains NaN or inf (first at "
                f"index {bad.nonzero()[0].tolist()}); clean the dataset, or mark those rows with pad_mask."
            )

    @staticmethod
    def _forward_process(sampler, a_norm: torch.Tensor):
        """A uniform step ``t`` and the noised action ``x_t`` per row (official ``loss`` + ``q_sample``)."""
        n = a_norm.shape[0]
        t = torch.randint(0, sampler.num_steps, (n,), device=a_norm.device)
        noise = torch.randn_like(a_norm)
        return t, noise, sampler.schedule.q_sample(a_norm, t, noise)


class DiffusionPolicyLoss(_DiffusionLossBase):
    """Diffusion-BC: the denoising MSE of a :class:`~torchrl_mcnn.modules.diffusion.DiffusionPolicyActor`.

    The target follows the actor's ``prediction``: the noise for ``"epsilon"`` (the official
    Diffusion-BC, ``predict_epsilon=True``), the clean normalized action for ``"x0"``. Observations
    go through the actor's own input scaler; actions are normalized by its action bounds.

    Args:
        actor_network: a :class:`~torchrl_mcnn.modules.diffusion.DiffusionPolicyActor`.

    Keyword Args:
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (per element, ``(*B, A)``).

    The output holds ``loss_diffusion``.
    """

    out_keys = ["loss_diffusion"]
    actor_network: DiffusionPolicyActor

    def __init__(self, actor_network: DiffusionPolicyActor, *, reduction: Literal["mean", "sum", "none"] | None = "mean"):
        if not isinstance(actor_network, DiffusionPolicyActor):
            raise TypeError(
                f"DiffusionPolicyLoss needs a DiffusionPolicyActor, got {type(actor_network).__name__} (MCNN+Diffusion: "
                "MCNNDiffusionLoss; TorchRL's DiffusionActor: torchrl.objectives.DiffusionBCLoss)."
            )
        super().__init__(actor_network, reduction=reduction)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        td, expert = self._inputs(tensordict)
        actor = self.actor_network
        sampler = actor.sampler
        actor.observation_scaler(td)
        s = td.get(DIFFUSION_OBS_KEY)
        batch_shape = expert.shape[:-1]
        a_norm = actor.action_scaler.normalize(expert).reshape(-1, expert.shape[-1])
        t, noise, x_t = self._forward_process(sampler, a_norm)
        raw = sampler.denoiser(x_t, t, s.reshape(-1, s.shape[-1]))
        target = noise if sampler.prediction == "epsilon" else a_norm
        loss = (raw - target).pow(2).reshape(*batch_shape, -1)
        valid = self._pad_valid(td)
        self._check_expert(expert, valid, loss)
        return TensorDict({"loss_diffusion": self._reduce_loss(loss, tensordict=td, mask=valid)}, batch_size=[])


class MCNNDiffusionLoss(_DiffusionLossBase):
    """MCNN+Diffusion: ``MSE(x0_hat, a)`` at a uniform step, ``x0_hat`` the memory-blended x0 prediction.

    Official ``MCNN_Diffusion.p_losses`` with ``predict_epsilon=False``: the blended (not yet
    clamped) prediction ``a_m w + L (1 - w) clip_beta(f(x_t, t, s))`` against the expert action, in
    normalized units. The official code keeps ``beta = 0`` (hard clip) throughout diffusion
    training, hence ``beta_schedule="zero"`` by default; ``"official"`` anneals it as
    :class:`~torchrl_mcnn.objectives.mcnn.MCNNLoss` does for the MLP.

    Args:
        actor_network: a :class:`~torchrl_mcnn.modules.diffusion.MCNNDiffusionActor`.

    Keyword Args:
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.
        beta_schedule: ``"zero"`` (default, the official diffusion code), ``"official"`` (the MLP's
            annealing, :func:`~torchrl_mcnn.functional.beta_schedule`) or ``"constant"``.
        beta / beta_warmup_steps: the annealing's start and length (0.99, 100).
        train_on: ``"blend"`` (default, the paper) or ``"network"``: the MSE on ``L clip(f)`` alone
            (the network learns a full x0 policy, memories blend in at inference only; the
            interpolating variant).
        reuse_memory_keys: use the memory keys already in the batch (a
            :class:`~torchrl_mcnn.envs.transforms.MemoryTransform` wrote them) instead of a lookup.

    The output holds ``loss_diffusion`` and the diagnostics ``memory_weight``, ``memory_distance``
    (batch means) and ``beta``.
    """

    out_keys = ["loss_diffusion", "memory_weight", "memory_distance", "beta"]
    actor_network: MCNNDiffusionActor

    def __init__(
        self,
        actor_network: MCNNDiffusionActor,
        *,
        reduction: Literal["mean", "sum", "none"] | None = "mean",
        beta_schedule: Literal["zero", "official", "constant"] = "zero",
        beta: float = 0.99,
        beta_warmup_steps: int = 100,
        train_on: Literal["blend", "network"] = "blend",
        reuse_memory_keys: bool = False,
    ):
        if not isinstance(actor_network, MCNNDiffusionActor):
            raise TypeError(f"MCNNDiffusionLoss needs an MCNNDiffusionActor, got {type(actor_network).__name__}.")
        if beta_schedule not in ("zero", "official", "constant"):
            raise ValueError(f"Unknown beta_schedule {beta_schedule!r}; use 'zero', 'official' or 'constant'.")
        if train_on not in ("blend", "network"):
            raise ValueError(f"Unknown train_on {train_on!r}; use 'blend' or 'network'.")
        super().__init__(actor_network, reduction=reduction)
        self.beta_schedule = beta_schedule
        self.beta = float(beta)
        self.beta_warmup_steps = int(beta_warmup_steps)
        self.train_on = train_on
        self.reuse_memory_keys = reuse_memory_keys
        # the step of the beta schedule, saved in the state_dict so a resumed run continues it
        self.register_buffer("step", torch.zeros((), dtype=torch.long))

    def current_beta(self) -> float:
        """The beta the next training forward will use."""
        if self.beta_schedule == "zero":
            return 0.0
        if self.beta_schedule == "constant":
            return self.beta
        return official_beta_schedule(int(self.step), warmup_steps=self.beta_warmup_steps, start=self.beta)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        td, expert = self._inputs(tensordict)
        actor = self.actor_network
        sampler, blend = actor.sampler, actor.blend
        training = self.training and torch.is_grad_enabled()
        beta = self.current_beta() if training else 0.0
        with actor.lookup.reuse_context(self.reuse_memory_keys):
            actor.lookup(td)
        actor.observation_scaler(td)
        s = td.get(DIFFUSION_OBS_KEY)
        batch_shape = expert.shape[:-1]
        n = batch_shape.numel()
        a_norm = actor.action_scaler.normalize(expert).reshape(n, expert.shape[-1])
        t, _, x_t = self._forward_process(sampler, a_norm)
        raw = sampler.denoiser(x_t, t, s.reshape(n, s.shape[-1]))
        context = sampler._context(td, batch_shape, n)
        with blend.beta_context(beta):
            x0_env, w = sampler.blend_x0(raw, context)
            if self.train_on == "network":
                pred = blend.lipschitz * squash(raw, blend.squash, beta)
            else:
                pred = actor.action_scaler.normalize(x0_env)
        loss = (pred - a_norm).pow(2).reshape(*batch_shape, -1)
        valid = self._pad_valid(td)
        self._check_expert(expert, valid, loss)
        loss = self._reduce_loss(loss, tensordict=td, mask=valid)
        distance = td.get(blend.in_keys[1]).detach()
        distance = distance[..., :1] if blend.k > 1 else distance
        if training:
            self.step += 1
        return TensorDict(
            {
                "loss_diffusion": loss,
                "memory_weight": w.detach().mean(),
                "memory_distance": distance.mean(),
                "beta": torch.tensor(beta),
            },
            batch_size=[],
        )
