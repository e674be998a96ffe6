"""Cal-QL: CQL whose penalty floors the policy's Q-values at a reference return (Nakamoto et al., NeurIPS 2023).

CQL pushes Q down at the policy's actions and up at the data's. Offline, that keeps the actor near the data;
at the switch to online fine-tuning the learnt Q is far below the true values, and the first online updates
"unlearn" the offline policy while the critic recovers (the dip). Cal-QL keeps CQL but floors, inside the
penalty only, each policy-action Q-value at the Monte-Carlo return-to-go of the data's behaviour policy from
that state, ``max(Q(s, a_pi), V_mu(s))``: Q is then pushed down only where it exceeds a value the data already
achieves. TorchRL 0.14.1 ships CQL and no Cal-QL, hence this module; :func:`mc_return` computes the floor with
torchrl's ``reward2go``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives import CQLLoss
from torchrl.objectives.value.functional import reward2go

__all__ = ["CalQLLoss", "mc_return"]


def mc_return(reward: torch.Tensor, done: torch.Tensor, gamma: float) -> torch.Tensor:
    """The discounted return-to-go of each step of flat, time-ordered transitions ``[N]`` or ``[N, 1]``.

    Episodes end where ``done`` is set (terminated or truncated); a last episode without an end is summed to
    the last step. This is Cal-QL's reference value ``V_mu(s_t) = sum_k gamma^k r_{t+k}`` of the behaviour
    policy that collected the data (truncated episodes are not bootstrapped: the tail is unknown).

    Args:
        reward: ``("next", "reward")``, ``[N]`` or ``[N, 1]``.
        done: ``("next", "done")``, the same shape.
        gamma: the discount, in ``(0, 1]``.

    Returns:
        ``[N, 1]`` float32.

    Raises:
        ValueError: the shapes differ or are not flat, ``gamma`` is outside ``(0, 1]``, or a reward is not finite.

    Examples:
        >>> import torch
        >>> from torchrl_mcnn.objectives.calql import mc_return
        >>> r = torch.ones(4, 1)
        >>> d = torch.tensor([[False], [True], [False], [True]])
        >>> mc_return(r, d, 0.5).flatten().tolist()
        [1.5, 1.0, 1.5, 1.0]
    """
    if reward.shape != done.shape or reward.dim() not in (1, 2) or (reward.dim() == 2 and reward.shape[-1] != 1):
        raise ValueError(f"mc_return: reward {tuple(reward.shape)} and done {tuple(done.shape)} must both be [N] or "
                         f"[N, 1] (flat, time-ordered transitions).")
    if not 0.0 < float(gamma) <= 1.0:
        raise ValueError(f"mc_return: gamma must be in (0, 1], got {gamma}.")
    if not torch.isfinite(reward).all():
        raise ValueError(f"mc_return: {int((~torch.isfinite(reward)).sum())} rewards are not finite.")
    r = reward.reshape(-1, 1).float()
    if r.shape[0] == 0:
        return r
    return reward2go(r, done.reshape(-1, 1).bool(), float(gamma), time_dim=-2).reshape(-1, 1)


class CalQLLoss(CQLLoss):
    """torchrl's ``CQLLoss`` with Cal-QL's calibrated penalty.

    Everything is CQL's (critic, actor and temperature terms, ``min_q_weight``, ``num_random``) except the
    penalty: the Q-values of the policy's sampled actions, at ``s`` and at ``s'``, enter its ``logsumexp`` as
    ``max(Q, mc_return(s))`` (as the official code and d3rlpy's ``CalQL`` floor both with the return from ``s``).
    The random-action term is unchanged. With a floor of ``-inf`` this is exactly ``CQLLoss``.

    The floor is read from the ``mc_return`` key (``set_keys(mc_return=...)``), one value per transition,
    ``[*B, 1]`` or ``[*B]``; :func:`mc_return` computes it from the data.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.data import Bounded
        >>> from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
        >>> from torchrl_mcnn.objectives.calql import CalQLLoss
        >>> spec = Bounded(-1.0, 1.0, shape=(2,))
        >>> net = torch.nn.Sequential(MLP(in_features=3, out_features=4, num_cells=[16]), NormalParamExtractor())
        >>> actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]),
        ...                            in_keys=["loc", "scale"], spec=spec, distribution_class=TanhNormal,
        ...                            return_log_prob=True)
        >>> class Q(torch.nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.net = MLP(in_features=5, out_features=1, num_cells=[16])
        ...     def forward(self, obs, act):
        ...         return self.net(torch.cat([obs, act], -1))
        >>> qvalue = ValueOperator(Q(), in_keys=["observation", "action"])
        >>> loss = CalQLLoss(actor, qvalue, action_spec=spec)
        >>> loss.make_value_estimator(gamma=0.99)
        >>> td = TensorDict({"observation": torch.randn(8, 3), "action": torch.rand(8, 2) * 2 - 1,
        ...                  "mc_return": torch.zeros(8, 1),
        ...                  "next": {"observation": torch.randn(8, 3), "reward": torch.randn(8, 1),
        ...                           "done": torch.zeros(8, 1, dtype=torch.bool),
        ...                           "terminated": torch.zeros(8, 1, dtype=torch.bool)}}, [8])
        >>> sorted(k for k in loss(td).keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_actor_bc', 'loss_alpha', 'loss_cql', 'loss_qvalue']
    """

    @dataclass
    class _AcceptedKeys(CQLLoss._AcceptedKeys):
        """CQL's keys, and ``mc_return``: the penalty's floor, the behaviour policy's return-to-go."""

        mc_return: NestedKey = "mc_return"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    @property
    def in_keys(self):
        keys = list(super().in_keys)
        if self.tensor_keys.mc_return not in keys:
            keys.append(self.tensor_keys.mc_return)
        return keys

    def _floor(self, tensordict: TensorDictBase) -> torch.Tensor:
        key = self.tensor_keys.mc_return
        floor = tensordict.get(key, None)
        if floor is None:
            raise KeyError(f"CalQLLoss: the batch has no {key!r} (the penalty's floor, one return-to-go per "
                           f"transition): add it with torchrl_mcnn.objectives.calql.mc_return, or set_keys(mc_return=...).")
        n = tensordict.numel()
        if floor.numel() != n:
            raise ValueError(f"CalQLLoss: {key!r} has shape {tuple(floor.shape)}; the batch {tuple(tensordict.shape)} "
                             f"needs one value per transition ([*B] or [*B, 1]).")
        return floor.reshape(-1).float()

    def cql_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        # torchrl's cql_loss evaluates, in one vmapped call, the critics at [random; policy at s; policy at s']
        # actions (each num_qvalue_nets rows, num_random actions per state, state-major): the last two blocks are
        # floored here before its logsumexp, so the rest of CQL (and its later fixes) stays torchrl's
        floor = self._floor(tensordict).repeat_interleave(self.num_random)
        nq = self.num_qvalue_nets
        key = self.tensor_keys.state_action_value
        vmapped = self._vmap_qvalue_network00

        def floored(td, params):
            out = vmapped(td, params)
            q = out.get(key)
            if q.shape[0] != 3 * nq or q.shape[1] != floor.shape[0]:
                raise RuntimeError(
                    f"CalQLLoss: torchrl's CQLLoss.cql_loss evaluated Q of shape {tuple(q.shape)}, not "
                    f"[3 * {nq}, {floor.shape[0]}, 1]: this torchrl version lays out the penalty differently."
                )
            low = floor.to(q.dtype).view(1, -1, *([1] * (q.dim() - 2)))
            out.set(key, torch.cat([q[:nq], torch.maximum(q[nq:], low)], 0))
            return out

        self._vmap_qvalue_network00 = floored
        try:
            return super().cql_loss(tensordict)
        finally:
            self._vmap_qvalue_network00 = vmapped

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._floor(tensordict)  # a missing or misshapen floor is named before any term runs
        return super().forward(tensordict)
