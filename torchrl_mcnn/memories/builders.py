"""Memory builders: pick the ``K`` dataset points an MCNN policy remembers.

:func:`build_memories` z-scores the observations, runs one of three builders in that space and
returns a :class:`~torchrl_mcnn.memories.bank.MemoryBank` of **real dataset points** with their actions:

* ``"neural_gas"`` (the paper's choice): one epoch of growing-neural-gas updates of ``K`` nodes
  (:func:`neural_gas`), each node then snapped to its nearest dataset point (distinct points).
* ``"kmeans"``: k-means++ seeding and Lloyd iterations (:func:`kmeans`), snapped the same way.
* ``"random"``: a uniform subset of ``K`` distinct points.

Large problems (one million points, ``K = 100k``) use an approximate inverted-file search
(:class:`IVFIndex`); small ones use the exact :func:`~torchrl_mcnn.memories.bank.nearest_neighbors`.

Examples:
    >>> import torch
    >>> from torchrl_mcnn.memories.builders import build_memories
    >>> g = torch.Generator().manual_seed(0)
    >>> obs = torch.randn(500, 4, generator=g)
    >>> act = torch.tanh(obs[:, :2])
    >>> bank = build_memories(obs, act, fraction=0.1, seed=0)
    >>> bank.num_memories
    50
    >>> torch.equal(bank.observations, obs[bank.indices]), torch.equal(bank.actions, act[bank.indices])
    (True, True)
    >>> len(set(bank.indices.tolist()))
    50
"""

from __future__ import annotations

import logging
from typing import Any, Literal

import numpy as np
import torch

from torchrl_mcnn.memories._utils import _to_2d_float, quantization_error
from torchrl_mcnn.memories.bank import DistanceSpace, MemoryBank
from torchrl_mcnn.memories.ivf import IVFIndex
from torchrl_mcnn.memories.kmeans import kmeans, kmeans_plusplus
from torchrl_mcnn.memories.neural_gas import neural_gas
from torchrl_mcnn.memories.snapping import snap_to_data

__all__ = [
    "BuilderName",
    "IVFIndex",
    "build_memories",
    "kmeans",
    "kmeans_plusplus",
    "neural_gas",
    "quantization_error",
    "snap_to_data",
]


logger = logging.getLogger(__name__)


BuilderName = Literal["neural_gas", "kmeans", "random"]


_BUILDERS = ("neural_gas", "kmeans", "random")


# ---------------------------------------------------------------------------------------- entry point
def build_memories(
    observations: torch.Tensor | np.ndarray,
    actions: torch.Tensor | np.ndarray,
    *,
    method: BuilderName = "neural_gas",
    fraction: float | None = 0.1,
    num_memories: int | None = None,
    seed: int = 0,
    distance_space: DistanceSpace = "normalized",
    eps: float = 1e-3,
    progress: bool = False,
    **method_kwargs: Any,
) -> MemoryBank:
    """Builds a memory bank of ``K`` real dataset points with their actions.

    Observations are z-scored (``loc = mean``, ``scale = std.clamp_min(eps)``); the builder runs in
    that space and its centers are snapped to distinct dataset points (:func:`snap_to_data`).

    Args:
        observations: ``(N, D)`` tensor or array.
        actions: ``(N, A)`` tensor or array.
        method: ``"neural_gas"`` (:func:`neural_gas`), ``"kmeans"`` (:func:`kmeans`) or
            ``"random"`` (uniform subset).
        fraction: ``K = max(1, round(fraction * N))``, in ``(0, 1]``; ignored if ``num_memories``
            is given.
        num_memories: ``K`` directly, in ``[1, N]``.
        seed: same seed, same memories.
        distance_space: passed to the :class:`~torchrl_mcnn.memories.bank.MemoryBank`.
        eps: lower bound of the normalization scale.
        progress: tqdm progress bars.
        **method_kwargs: passed to the builder (e.g. ``chunk_size``, ``nprobe``, ``n_iter``).

    Returns:
        The bank; ``bank.indices`` are the dataset rows it holds.

    Raises:
        ValueError: on bad shapes, non-finite values, an empty dataset, a bad count or an
            unknown method.

    Examples:
        >>> import torch
        >>> t = torch.linspace(0, 6.28, 400).unsqueeze(1)
        >>> obs, act = torch.cat([t.sin(), t.cos()], 1), t.sin() * 0.5
        >>> bank = build_memories(obs, act, method="kmeans", num_memories=16, seed=1)
        >>> bank.num_memories, bool((bank.observations == obs[bank.indices]).all())
        (16, True)
    """
    if method not in _BUILDERS:
        raise ValueError(f"build_memories: unknown method {method!r}; known methods: {', '.join(_BUILDERS)}.")
    obs = _to_2d_float(observations, "observations")
    act = _to_2d_float(actions, "actions")
    n = obs.shape[0]
    if act.shape[0] != n:
        raise ValueError(
            f"build_memories: {n} observations but {act.shape[0]} actions; they must pair up row by row."
        )
    if n == 0:
        raise ValueError(
            "build_memories: the dataset is empty (0 observations); nothing to build memories from."
        )
    for name, t in (("observations", obs), ("actions", act)):
        if not torch.isfinite(t).all():
            bad = (~torch.isfinite(t)).nonzero()[0].tolist()
            raise ValueError(
                f"build_memories: {name} contain NaN or inf (first at index {bad}); clean the dataset first."
            )
    if num_memories is not None:
        if isinstance(num_memories, bool) or int(num_memories) != num_memories:
            raise ValueError(f"build_memories: num_memories must be an integer, got {num_memories!r}.")
        k = int(num_memories)
        if not 1 <= k <= n:
            raise ValueError(f"build_memories: num_memories={k} must be in [1, N={n}].")
    elif fraction is not None:
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"build_memories: fraction={fraction} must be in (0, 1].")
        k = max(1, round(fraction * n))
    else:
        raise ValueError("build_memories: give fraction or num_memories (both are None).")

    obs32 = obs.detach().float()
    loc = obs32.mean(0)
    scale = obs32.std(0, unbiased=False).clamp_min(eps)
    z = ((obs32 - loc) / scale).contiguous()
    logger.info("build_memories: method=%s N=%d D=%d K=%d seed=%d", method, n, obs.shape[1], k, seed)

    if method == "random":
        if method_kwargs:
            raise TypeError(
                f"build_memories: method 'random' takes no extra arguments, got {sorted(method_kwargs)}."
            )
        gen = torch.Generator().manual_seed(seed)
        idx = torch.randperm(n, generator=gen)[:k]
    else:
        search = method_kwargs.get("search", "auto")
        nprobe = method_kwargs.get("nprobe", 8)
        if method == "neural_gas":
            centers = neural_gas(z, k, seed=seed, progress=progress, **method_kwargs)
        else:
            centers = kmeans(z, k, seed=seed, progress=progress, **method_kwargs)
        idx = snap_to_data(
            centers, z, search=search, nprobe=nprobe, generator=torch.Generator().manual_seed(seed + 1)
        )
    return MemoryBank.from_tensors(
        obs[idx],
        act[idx],
        indices=idx,
        loc=loc.to(obs.dtype),
        scale=scale.to(obs.dtype),
        distance_space=distance_space,
        eps=eps,
    )
