"""Snapping centers to distinct real dataset points (:func:`snap_to_data`).
"""

from __future__ import annotations

import logging

import torch

from torchrl_mcnn.memories._utils import SearchMode, _resolve_search
from torchrl_mcnn.memories.bank import nearest_neighbors
from torchrl_mcnn.memories.ivf import IVFIndex

__all__ = [
    "snap_to_data",
]


logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------- snapping
def snap_to_data(
    centers: torch.Tensor,
    data: torch.Tensor,
    *,
    candidates: int = 4,
    search: SearchMode = "auto",
    nprobe: int = 8,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Indices of ``K`` **distinct** data points, each near one center (greedy by distance).

    Every center gets its ``candidates`` nearest data points; the (center, point) pairs are
    assigned greedily in order of increasing distance, each center and each point used once.
    Centers left without a free candidate (collisions) are resolved the same way by an exact
    search over the still-unused points. Result ``i`` belongs to center ``i``.

    Args:
        centers: ``(K, D)`` with ``K <= N``.
        data: ``(N, D)``.
        candidates: nearest points considered per center in the first round.
        search: ``"exact"``, ``"ivf"`` (approximate first round) or ``"auto"`` (by problem size).
        nprobe: IVF cells probed.
        generator: random source of the IVF coarse quantizer.

    Examples:
        >>> import torch
        >>> data = torch.tensor([[0.0], [1.0], [2.0], [10.0]])
        >>> snap_to_data(torch.tensor([[0.1], [0.2], [9.0]]), data).tolist()
        [0, 1, 3]
    """
    k_centers, n = centers.shape[0], data.shape[0]
    if k_centers > n:
        raise ValueError(f"snap_to_data: {k_centers} centers but only {n} data points.")
    mode = _resolve_search(search, k_centers * n)
    cand = min(candidates, n)
    if mode == "ivf":
        index = IVFIndex(data, generator=generator)
        idx, dist = index.search(centers, cand, nprobe)
    else:
        idx, dist = nearest_neighbors(centers, data, cand)
    result = torch.full((k_centers,), -1, dtype=torch.long)
    used = torch.zeros(n, dtype=torch.bool)
    _greedy_assign(idx, dist, torch.arange(k_centers), result, used)
    rounds = 0
    k_round = cand
    while True:
        left = (result < 0).nonzero().squeeze(1)
        if left.numel() == 0:
            break
        rounds += 1
        free = (~used).nonzero().squeeze(1)
        k_round = min(max(2 * k_round, 8), free.numel())
        li, ld = nearest_neighbors(centers[left], data[free], k_round)
        before = left.numel()
        _greedy_assign(free[li], ld, left, result, used)
        logger.debug(
            "snap_to_data: collision round %d resolved %d/%d", rounds, before - int((result < 0).sum()), before
        )
    logger.debug("snap_to_data: %d centers snapped (%d collision rounds)", k_centers, rounds)
    return result


def _greedy_assign(
    idx: torch.Tensor, dist: torch.Tensor, rows: torch.Tensor, result: torch.Tensor, used: torch.Tensor
) -> None:
    """Greedy matching of rows (centers) to candidate points by increasing distance."""
    flat_d = dist.reshape(-1)
    order = torch.argsort(flat_d, stable=True)
    kk = idx.shape[1]
    row_of = (order // kk).tolist()
    pts = idx.reshape(-1)[order].tolist()
    rows_l = rows.tolist()
    res = result.tolist()
    used_np = used.numpy()
    for r, p in zip(row_of, pts, strict=True):
        row = rows_l[r]
        if res[row] < 0 and not used_np[p]:
            res[row] = p
            used_np[p] = True
    result.copy_(torch.tensor(res, dtype=torch.long))
