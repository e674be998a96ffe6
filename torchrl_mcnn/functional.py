"""Core MCNN math: the leaky hard clip, the beta schedule and the memory blend.

Everything here is a pure function of tensors; the TorchRL modules build on it.

The MCNN policy (Sridhar et al., ICLR 2024, eq. 3) is::

    a(s) = a_m * w + L * (1 - w) * clip_beta(g(s)),    w = exp(-lambda * d)

with ``(s_m, a_m)`` the nearest memory, ``d`` its distance and ``g`` any backbone. All actions
are in normalized units ([-1, 1]). Because ``|clip_0(x)| <= 1`` and ``|a_m| <= 1``, with
``beta = 0`` and ``L <= 1``: ``|a(s) - a_m| = (1 - w) |L clip(g) - a_m| <= 2 L' (1 - w)``
with ``L' = max(L, 1)``; in particular ``<= 2 L (1 - w)`` for the paper's ``L = 1``.

Examples:
    >>> import torch
    >>> from torchrl_mcnn.functional import clip_beta, mcnn_blend
    >>> clip_beta(torch.tensor([-3.0, 0.5, 3.0]), beta=0.0)
    tensor([-1.0000,  0.5000,  1.0000])
    >>> a, w = mcnn_blend(torch.tensor([0.3]), torch.tensor([]).new_zeros(()), torch.tensor([5.0]), lamda=10.0)
    >>> a, w  # at a memory (d = 0) the demonstrated action is returned
    (tensor([0.3000]), tensor([1.]))
"""

from __future__ import annotations

import math
from typing import Literal

import torch

__all__ = [
    "clip_beta",
    "beta_schedule",
    "memory_weight",
    "mcnn_blend",
    "check_blend_inputs",
    "squash",
    "SquashName",
    "SQUASH_NAMES",
    "check_real",
    "check_squash",
]

SquashName = Literal["hard", "leaky", "tanh", "none"]
SQUASH_NAMES: tuple[str, ...] = ("hard", "leaky", "tanh", "none")


def check_real(name: str, value, *, low: float | None = None, low_inclusive: bool = True) -> float:
    """``value`` as a finite float, checked against a lower bound; a clear error naming ``name`` otherwise.

    Raises:
        TypeError: if ``value`` is not a real number (a string, ``None``, a bool, a tensor of several elements).
        ValueError: if it is NaN, infinite or below the bound.

    Examples:
        >>> check_real("lamda", 10)
        10.0
        >>> check_real("lamda", float("inf"))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: lamda must be finite, got inf...
    """
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, (int, float)) and not hasattr(value, "__float__"):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__} {value!r}.")
    if isinstance(value, str):
        raise TypeError(f"{name} must be a real number, got str {value!r}.")
    value = float(value)
    if not math.isfinite(value):
        hint = " (for 'network only' use a large finite lamda, e.g. 1e9)" if name == "lamda" else ""
        raise ValueError(f"{name} must be finite, got {value}{hint}.")
    if low is not None and (value < low or (value == low and not low_inclusive)):
        raise ValueError(f"{name} must be {'>=' if low_inclusive else '>'} {low:g}, got {value:g}.")
    return value


def check_squash(kind) -> str:
    """``kind`` if it is a known squash name, else a ``ValueError`` listing them."""
    if kind not in SQUASH_NAMES:
        raise ValueError(f"Unknown squash {kind!r}; expected one of {', '.join(map(repr, SQUASH_NAMES))}.")
    return kind


def clip_beta(x: torch.Tensor, beta: float | torch.Tensor = 0.0) -> torch.Tensor:
    """The "tanh-like" leaky hard clip.

    Identity on ``[-1, 1]`` and slope ``beta`` outside: ``clip(x) = x`` for ``|x| <= 1``,
    ``sign(x) * (1 + beta * (|x| - 1))`` otherwise. ``beta = 0`` is ``clamp(x, -1, 1)``.
    This is the official ``shifted_crazy_relu``: ``2 * crazy_relu((x + 1) / 2, beta) - 1``.

    Args:
        x: any tensor.
        beta: the slope outside ``[-1, 1]``, a float or a broadcastable tensor in ``[0, 1]``.
    """
    if not isinstance(beta, torch.Tensor) and beta == 0.0:
        return x.clamp(-1.0, 1.0)
    inner = x.clamp(-1.0, 1.0)
    return inner + beta * (x - inner)


def beta_schedule(step: int, warmup_steps: int = 100, start: float = 0.99, num_decays: int = 10) -> float:
    """The official beta schedule: ``0.99 * (1 - floor(step / 10) / 10)`` for the first 100 steps, then 0.

    In general ``start * (1 - floor(step / (warmup / n)) / n)`` for ``step < warmup``. Use
    ``beta = 0`` at evaluation.

    Examples:
        >>> [round(beta_schedule(s), 4) for s in (0, 9, 10, 55, 99, 100, 10_000)]
        [0.99, 0.99, 0.891, 0.495, 0.099, 0.0, 0.0]
    """
    if step < 0:
        raise ValueError(f"beta_schedule: step must be >= 0, got {step}.")
    if step >= warmup_steps:
        return 0.0
    period = max(warmup_steps // num_decays, 1)
    return start * (1.0 - math.floor(step / period) / num_decays)


def memory_weight(distance: torch.Tensor, lamda: float | torch.Tensor) -> torch.Tensor:
    """``w = exp(-lambda * d)``."""
    return torch.exp(-lamda * distance)


def squash(x: torch.Tensor, kind: SquashName = "hard", beta: float | torch.Tensor = 0.0) -> torch.Tensor:
    """Bounds the backbone output: ``"hard"``/``"leaky"`` use :func:`clip_beta`, ``"tanh"`` uses tanh.

    ``"hard"`` and ``"leaky"`` differ only in the beta their caller passes (the schedule, or
    a constant slope throughout training); ``"none"`` is the identity (no bound).
    """
    if kind in ("hard", "leaky"):
        return clip_beta(x, beta)
    if kind == "tanh":
        return torch.tanh(x)
    if kind == "none":
        return x
    raise ValueError(f"Unknown squash {kind!r}; expected one of 'hard', 'leaky', 'tanh', 'none'.")


def check_blend_inputs(
    memory_action: torch.Tensor, distance: torch.Tensor, network_output: torch.Tensor
) -> torch.Tensor:
    """Checks the shapes of the blend's inputs (nothing is broadcast) and returns ``distance`` as ``(*B, 1)``.

    Raises:
        ValueError: naming the shapes, if they do not line up.
    """
    if distance.shape == memory_action.shape[:-1]:
        distance = distance.unsqueeze(-1)
    if distance.shape != (*memory_action.shape[:-1], 1):
        raise ValueError(
            f"mcnn_blend: distance has shape {tuple(distance.shape)}, expected {tuple(memory_action.shape[:-1])} "
            f"or {(*memory_action.shape[:-1], 1)} for memory_action of shape {tuple(memory_action.shape)}."
        )
    if network_output.shape != memory_action.shape:
        raise ValueError(
            f"mcnn_blend: network output has shape {tuple(network_output.shape)} but memory_action has "
            f"{tuple(memory_action.shape)}; the backbone must output the action dimension."
        )
    return distance


def mcnn_blend(
    memory_action: torch.Tensor,
    distance: torch.Tensor,
    network_output: torch.Tensor,
    *,
    lamda: float | torch.Tensor = 10.0,
    lipschitz: float = 1.0,
    beta: float | torch.Tensor = 0.0,
    squash_kind: SquashName = "hard",
) -> tuple[torch.Tensor, torch.Tensor]:
    """The MCNN blend ``a = a_m * w + L * (1 - w) * clip_beta(g)``.

    Args:
        memory_action: ``(*B, A)`` the nearest memory's action, normalized to ``[-1, 1]``.
        distance: ``(*B,)`` or ``(*B, 1)`` distance to that memory.
        network_output: ``(*B, A)`` the raw backbone output ``g(s)``.
        lamda: the memory-weight decay ``lambda`` (paper: 10).
        lipschitz: ``L`` (paper: 1).
        beta: slope of the leaky clip (0 at evaluation).
        squash_kind: how ``g`` is bounded (see :func:`squash`).

    Returns:
        ``(action, w)`` with ``w`` of shape ``(*B, 1)``.
    """
    distance = check_blend_inputs(memory_action, distance, network_output)
    w = memory_weight(distance, lamda)
    action = memory_action * w + lipschitz * (1.0 - w) * squash(network_output, squash_kind, beta)
    return action, w
