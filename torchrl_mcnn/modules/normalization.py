"""Input and action normalization of the networks: :func:`input_normalization`, :class:`ObservationScaler` (torchrl's ``ObservationNorm`` plus a clip), :class:`ActionScaler`.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs import ObservationNorm

from torchrl_mcnn.functional import (
    check_real,
)

__all__ = [
    "ActionScaler",
    "INPUT_NORMS",
    "InputNorm",
    "ObservationScaler",
    "input_normalization",
]


class ActionScaler(nn.Module):
    """Maps actions between env units ``[low, high]`` and normalized units ``[-1, 1]``.

    Why not torchrl's ``TanhModule``: it maps a network output into the bounds one way only; the blend also needs
    the inverse map (memory actions and policy actions into ``[-1, 1]`` units, where the clip and ``L`` apply).

    Args:
        low: ``(A,)`` lower bounds (or a scalar); defaults to -1.
        high: ``(A,)`` upper bounds; defaults to 1.
        action_dim: the action size, to expand scalar bounds.

    Raises:
        ValueError: if a bound is not finite or ``high <= low``.
    """

    def __init__(self, low=None, high=None, action_dim: int | None = None):
        super().__init__()
        low = torch.as_tensor(-1.0 if low is None else low, dtype=torch.get_default_dtype())
        high = torch.as_tensor(1.0 if high is None else high, dtype=torch.get_default_dtype())
        if action_dim is not None:
            low, high = low.expand(action_dim).clone(), high.expand(action_dim).clone()
        huge = torch.finfo(low.dtype).max / 4  # (high - low) must stay finite
        if not (torch.isfinite(low).all() and torch.isfinite(high).all()) or (low.abs() > huge).any() or (
            high.abs() > huge
        ).any():
            raise ValueError(
                "MCNN needs finite action bounds to normalize actions to [-1, 1]; got low/high "
                f"{low.tolist()} / {high.tolist()}. Pass a Bounded action spec or action_low/action_high."
            )
        if (high <= low).any():
            raise ValueError(f"action bounds must satisfy high > low, got low={low.tolist()}, high={high.tolist()}.")
        self.register_buffer("low", low)
        self.register_buffer("high", high)

    def normalize(self, action: torch.Tensor) -> torch.Tensor:
        return 2.0 * (action - self.low) / (self.high - self.low) - 1.0

    def unnormalize(self, action: torch.Tensor) -> torch.Tensor:
        return self.low + (action + 1.0) * 0.5 * (self.high - self.low)

    @classmethod
    def from_spec(cls, action_spec, action_dim: int | None = None) -> ActionScaler:
        """From a torchrl ``Bounded`` spec (or ``None`` for ``[-1, 1]``)."""
        if action_spec is None:
            return cls(action_dim=action_dim)
        from torchrl.data import Unbounded

        space = getattr(action_spec, "space", None)
        # torchrl's Unbounded box carries +-float max, which is finite: refuse it by type, or actions go NaN
        if isinstance(action_spec, Unbounded) or space is None or not hasattr(space, "low"):
            raise ValueError(
                f"MCNN needs a bounded action spec (torchrl Bounded); got {type(action_spec).__name__}. "
                "Pass action_low/action_high instead."
            )
        return cls(space.low, space.high)


#: Input normalizations of a network (see :func:`input_normalization`).
InputNorm = Literal["none", "zscore", "zscore_clip", "isotropic"]


INPUT_NORMS: tuple[str, ...] = ("none", "zscore", "zscore_clip", "isotropic")


def input_normalization(
    observations: torch.Tensor, kind: InputNorm = "none", *, eps: float = 1e-3, clip: float = 5.0
) -> tuple[torch.Tensor, torch.Tensor, float | None]:
    """``(loc, scale, clip)`` of a network's input ``clamp((obs - loc) / scale, -clip, clip)``, fitted on data.

    This is the *network's* input; where memories are searched is the bank's own z-scoring.

    * ``"none"``: the raw observation (loc 0, scale 1), as d3rlpy's and CORL's BC without a scaler.
    * ``"zscore"``: per-dimension mean and standard deviation (floored at ``eps``), the usual
      observation normalization (torchrl ``ObservationNorm(standard_normal=True)``).
    * ``"zscore_clip"``: z-score with the result clipped to ``[-clip, clip]`` (as SB3's
      ``VecNormalize(clip_obs=...)``): a dimension that barely moves in the demos cannot send the
      network far outside what it was trained on.
    * ``"isotropic"``: one scale for every dimension (the root mean variance), which keeps the
      geometry of the raw observation and only fixes its overall size.

    Raises:
        ValueError: for an unknown ``kind`` or observations that are not ``(N, D)`` with ``N >= 1``.

    Examples:
        >>> import torch
        >>> obs = torch.tensor([[0.0, 10.0], [2.0, 10.1]])
        >>> input_normalization(obs, "zscore")[1]
        tensor([1.0000, 0.0500])
        >>> input_normalization(obs, "none")[:2]
        (tensor([0., 0.]), tensor([1., 1.]))
    """
    if kind not in INPUT_NORMS:
        raise ValueError(f"Unknown input normalization {kind!r}; expected one of {', '.join(map(repr, INPUT_NORMS))}.")
    if observations.ndim != 2 or observations.shape[0] == 0:
        raise ValueError(f"input_normalization: observations must be (N, D) with N >= 1, got {tuple(observations.shape)}.")
    d = observations.shape[-1]
    if kind == "none":
        return observations.new_zeros(d), observations.new_ones(d), None
    loc = observations.mean(0)
    std = observations.std(0, unbiased=False)
    if kind == "isotropic":
        return loc, std.pow(2).mean().sqrt().clamp_min(eps).expand(d).clone(), None
    return loc, std.clamp_min(eps), (float(clip) if kind == "zscore_clip" else None)


class ObservationScaler(ObservationNorm):
    """torchrl's ``ObservationNorm(loc, scale, standard_normal=True)`` with an optional clip: ``clamp((obs - loc) / scale, -clip, clip)``.

    The z-scoring is torchrl's; this subclass adds what ``ObservationNorm`` lacks: the clip of
    ``input_norm="zscore_clip"``, :meth:`set_stats` (in-place, so losses holding functional copies
    see new stats), and a shape check that names the key instead of broadcasting. It works as a
    module of a ``TensorDictSequential`` actor (``forward``) and as an env transform.

    ``loc``, ``scale`` and ``clip`` are buffers (saved with the weights; ``clip = inf`` is no clip);
    ``standard_normal`` is not saved (always ``True``), so the state-dict keys are ``loc``, ``scale``, ``clip``.

    Args:
        loc: ``(D,)`` mean.
        scale: ``(D,)`` scale (already clamped).
        in_key: observation key.
        out_key: where the normalized observation goes.
        clip: optional bound on the normalized values.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> scaler = ObservationScaler(torch.tensor([1.0, 0.0]), torch.tensor([2.0, 0.1]), clip=5.0)
        >>> scaler(TensorDict({"observation": torch.tensor([[3.0, 1.0]])}, [1]))["mcnn", "observation"]
        tensor([[1., 5.]])
    """

    def __init__(
        self,
        loc: torch.Tensor,
        scale: torch.Tensor,
        in_key: NestedKey = "observation",
        out_key: NestedKey = ("mcnn", "observation"),
        clip: float | None = None,
    ):
        loc, scale = torch.as_tensor(loc).detach().clone(), torch.as_tensor(scale).detach().clone()
        if loc.ndim != 1 or scale.shape != loc.shape:
            raise ValueError(
                f"ObservationScaler: loc and scale must both be (D,), got {tuple(loc.shape)} and {tuple(scale.shape)}."
            )
        super().__init__(loc, scale, in_keys=[in_key], out_keys=[out_key], standard_normal=True)
        # always standard_normal: not saved, so the saved keys (loc, scale, clip) are those of earlier versions
        self.register_buffer("standard_normal", torch.tensor(True), persistent=False)
        clip = math.inf if clip is None else check_real("clip", clip, low=0.0, low_inclusive=False)
        self.register_buffer("clip", torch.tensor(clip, dtype=self.loc.dtype))

    def set_stats(self, loc: torch.Tensor, scale: torch.Tensor) -> None:
        """Updates loc/scale in place (visible to losses holding functional copies)."""
        if loc.shape != self.loc.shape or scale.shape != self.scale.shape:
            raise ValueError(
                f"ObservationScaler: new loc/scale have shapes {tuple(loc.shape)}/{tuple(scale.shape)}, the actor "
                f"was built for {tuple(self.loc.shape)}; build a new actor for a different observation size."
            )
        with torch.no_grad():
            self.loc.copy_(loc)
            self.scale.copy_(scale)

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.shape[-1:] != self.loc.shape:
            raise ValueError(
                f"{self.in_keys[0]!r} has shape {tuple(obs.shape)}, expected (*batch, {self.loc.shape[-1]})."
            )
        x = super()._apply_transform(obs)
        if torch.isfinite(self.clip):
            x = x.clamp(-self.clip, self.clip)
        return x
