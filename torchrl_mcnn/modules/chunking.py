"""Action chunking with a temporal ensemble (ACT; Zhao et al., RSS 2023) around any actor.

A chunked actor predicts the next ``H`` actions ``(a_t, ..., a_{t+H-1})`` from the observation at ``t``,
flattened to one ``H * A`` vector. Every existing actor does this unchanged when its actions are the
chunks of :func:`~torchrl_mcnn.data.chunks.action_chunks` (the MCNN actor's memories then hold demonstrated chunks, and its
bound applies to every entry). :class:`TemporalEnsemble` turns the chunks into one action per step:
the action at ``t`` is the weighted mean of the ``min(t + 1, H)`` predictions made for step ``t``,
the prediction made ``j`` steps ago weighted by ``exp(decay * j)`` (ACT's ``w_i = exp(-m i)`` with
``i = 0`` the oldest; ``decay = 0`` is the plain mean). ``H = 1`` is the actor itself.

The ensemble's state (the running sums of the pending predictions) lives in the tensordict, under
``("ensemble", "sum")`` and ``("ensemble", "weight")``, and is written to ``("next", ...)`` as
torchrl's recurrent modules do; :meth:`TemporalEnsemble.make_tensordict_primer` gives the env
transform that zeroes it at every reset, so batched envs and collectors work without module state.

Why not a torchrl module: torchrl has no action-chunk ensemble (its ``MultiStepActorWrapper`` executes
a chunk open loop, without the ensemble that ACT found essential).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_mcnn.modules.chunking import TemporalEnsemble
    >>> ens = TemporalEnsemble(horizon=2, action_dim=1, decay=0.0)
    >>> td = TensorDict({"action_chunk": torch.tensor([[1.0, 3.0]]),
    ...                  "ensemble": {"sum": torch.zeros(1, 2, 1), "weight": torch.zeros(1, 2)}}, [1])
    >>> ens(td)["action"]  # the first step: the one prediction made for it
    tensor([[1.]])
    >>> td = TensorDict({"action_chunk": torch.tensor([[5.0, 7.0]]), "ensemble": td["next", "ensemble"]}, [1])
    >>> ens(td)["action"]  # the mean of 3 (made one step ago) and 5
    tensor([[4.]])
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["ACT_DECAY", "ActionChunkPolicy", "TemporalEnsemble"]

#: ACT's ensemble decay ``m``
ACT_DECAY = 0.01


class TemporalEnsemble(TensorDictModuleBase):
    """ACT's temporal ensemble: one action per step from overlapping action chunks.

    Reads ``in_key`` (``(*B, H * A)`` or ``(*B, H, A)``) and the state ``("ensemble", "sum")``
    ``(*B, H, A)`` and ``("ensemble", "weight")`` ``(*B, H)``; writes ``out_key`` ``(*B, A)`` and the next
    state under ``("next", "ensemble", ...)``. A zero state is a new episode.

    Args:
        horizon: ``H``, the chunk length.
        action_dim: ``A``.
        decay: the ensemble's ``m`` (``>= 0``): a prediction made ``j`` steps ago weighs ``exp(m j)``
            (ACT's default 0.01; 0: the plain mean).
        in_key / out_key: the chunk read and the action written.
        state_key: where the state lives (under the root and under ``"next"``).

    Examples:
        >>> ens = TemporalEnsemble(horizon=4, action_dim=2)
        >>> primer = ens.make_tensordict_primer()  # env.append_transform(primer) zeroes the state at reset
        >>> sorted(primer.primers.keys(True, True))
        [('ensemble', 'sum'), ('ensemble', 'weight')]
    """

    def __init__(self, horizon: int, action_dim: int, decay: float = ACT_DECAY, *, in_key: NestedKey = "action_chunk",
                 out_key: NestedKey = "action", state_key: str = "ensemble"):
        super().__init__()
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"TemporalEnsemble: horizon must be an int >= 1, got {horizon!r}.")
        if int(action_dim) != action_dim or action_dim < 1:
            raise ValueError(f"TemporalEnsemble: action_dim must be an int >= 1, got {action_dim!r}.")
        if not math.isfinite(decay) or decay < 0:
            raise ValueError(f"TemporalEnsemble: decay must be finite and >= 0, got {decay!r}.")
        self.horizon, self.action_dim, self.decay = int(horizon), int(action_dim), float(decay)
        self.sum_key, self.weight_key = (state_key, "sum"), (state_key, "weight")
        self.in_keys = [in_key, self.sum_key, self.weight_key]
        self.out_keys = [out_key, ("next", *self.sum_key), ("next", *self.weight_key)]

    def make_tensordict_primer(self):
        """The ``TensorDictPrimer`` that puts a zero state in the tensordict at every env reset."""
        from torchrl.data import Unbounded
        from torchrl.envs.transforms import TensorDictPrimer

        return TensorDictPrimer(
            {self.sum_key: Unbounded(shape=(self.horizon, self.action_dim)),
             self.weight_key: Unbounded(shape=(self.horizon,))},
            expand_specs=True,
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        in_key, h, a = self.in_keys[0], self.horizon, self.action_dim
        for key in (self.sum_key, self.weight_key):
            if key not in tensordict.keys(True, True):
                raise KeyError(
                    f"TemporalEnsemble: the tensordict has no {key!r} (the ensemble's state). Append "
                    "ensemble.make_tensordict_primer() to the env, or start from zeros of shape "
                    f"(*batch, {h}, {a}) and (*batch, {h})."
                )
        chunk, nb = tensordict.get(in_key), tensordict.batch_dims
        if chunk.ndim == nb + 1 and chunk.shape[-1] == h * a:  # flattened, as the actors write it
            chunk = chunk.unflatten(-1, (h, a))
        batch = chunk.shape[:-2]
        if chunk.ndim != nb + 2 or chunk.shape[-2:] != (h, a):
            raise ValueError(
                f"TemporalEnsemble: {in_key!r} has shape {tuple(chunk.shape)}; expected (*batch, {h * a}) or "
                f"(*batch, {h}, {a}) for horizon {h} and action_dim {a}."
            )
        total, weight = tensordict.get(self.sum_key), tensordict.get(self.weight_key)
        if total.shape != (*batch, h, a) or weight.shape != (*batch, h):
            raise ValueError(
                f"TemporalEnsemble: state shapes {tuple(total.shape)} and {tuple(weight.shape)}; expected "
                f"{(*batch, h, a)} and {(*batch, h)} (was the primer built for another horizon?)."
            )
        grow = math.exp(self.decay)  # older predictions gain exp(m) per step, relative to the newest
        total = total * grow + chunk
        weight = weight * grow + 1.0
        tensordict.set(self.out_keys[0], total[..., 0, :] / weight[..., :1])
        tensordict.set(self.out_keys[1], torch.cat([total[..., 1:, :], torch.zeros_like(total[..., :1, :])], -2))
        tensordict.set(self.out_keys[2], torch.cat([weight[..., 1:], torch.zeros_like(weight[..., :1])], -1))
        return tensordict


class ActionChunkPolicy(TensorDictModuleBase):
    """A chunked actor and its :class:`TemporalEnsemble`: writes one action per step.

    The actor writes its ``H * A`` chunk under ``action_key``; it is moved to ``chunk_key`` and the
    ensemble writes the step's action under ``action_key``. The env needs :meth:`make_tensordict_primer`.

    Args:
        actor: any module reading ``observation`` and writing the flattened chunk under ``action_key``.
        horizon / action_dim / decay: as :class:`TemporalEnsemble`.
        action_key / chunk_key: the actor's output (and this module's) and where the chunk is kept.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> actor = TensorDictModule(torch.nn.Linear(3, 4), in_keys=["observation"], out_keys=["action"])
        >>> policy = ActionChunkPolicy(actor, horizon=2, action_dim=2)
        >>> td = TensorDict({"observation": torch.randn(5, 3), "ensemble": {"sum": torch.zeros(5, 2, 2),
        ...                  "weight": torch.zeros(5, 2)}}, [5])
        >>> out = policy(td)
        >>> out["action"].shape, torch.allclose(out["action"], out["action_chunk"][:, :2])
        (torch.Size([5, 2]), True)
    """

    def __init__(self, actor: TensorDictModuleBase, horizon: int, action_dim: int, decay: float = ACT_DECAY, *,
                 action_key: NestedKey = "action", chunk_key: NestedKey = "action_chunk"):
        super().__init__()
        self.actor = actor
        self.ensemble = TemporalEnsemble(horizon, action_dim, decay, in_key=chunk_key, out_key=action_key)
        self.action_key, self.chunk_key = action_key, chunk_key
        self.in_keys = list(dict.fromkeys([*actor.in_keys, *self.ensemble.in_keys[1:]]))
        self.out_keys = list(dict.fromkeys([*actor.out_keys, chunk_key, *self.ensemble.out_keys]))

    @property
    def horizon(self) -> int:
        """The chunk length ``H``."""
        return self.ensemble.horizon

    def make_tensordict_primer(self):
        """The ensemble's :meth:`TemporalEnsemble.make_tensordict_primer`."""
        return self.ensemble.make_tensordict_primer()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.actor(tensordict)
        tensordict.set(self.chunk_key, tensordict.get(self.action_key))
        return self.ensemble(tensordict)
