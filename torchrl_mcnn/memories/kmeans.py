"""k-means with k-means++ seeding, an alternative memory builder: :func:`kmeans`.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import torch

from torchrl_mcnn.memories._utils import (
    _EXACT_MAX_PAIRS,
    SearchMode,
    _min_sq_dist_update,
    _progress,
    _resolve_search,
)
from torchrl_mcnn.memories.ivf import IVFIndex, _knn

__all__ = [
    "kmeans",
    "kmeans_plusplus",
]


logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------- k-means
def kmeans_plusplus(
    x: torch.Tensor, num_centers: int, *, generator: torch.Generator | None = None, rounds: int = 64
) -> torch.Tensor:
    """k-means++ seeding: indices of ``num_centers`` distinct rows of ``x``.

    The first center is uniform; the next ones are drawn with probability proportional to the
    squared distance to the nearest chosen center. For ``num_centers <= rounds`` this is the
    classical one-at-a-time k-means++; above, centers are drawn ``ceil(K / rounds)`` at a time
    (without replacement) between distance updates, a batched variant in the spirit of
    k-means|| (Bahmani et al. 2012) that keeps the cost at ``rounds`` dense passes. Large
    problems (``N * K > 2**29``) update the distances with bf16 matmuls (only the sampling
    probabilities are affected).

    Examples:
        >>> import torch
        >>> x = torch.tensor([[0.0], [0.1], [5.0], [5.1], [10.0]])
        >>> idx = kmeans_plusplus(x, 3, generator=torch.Generator().manual_seed(0))
        >>> sorted({int(v) // 2 for v in idx}) == [0, 1, 2]  # one per cluster
        True
    """
    n = x.shape[0]
    if not 1 <= num_centers <= n:
        raise ValueError(f"kmeans_plusplus: num_centers={num_centers} must be in [1, N={n}].")
    low = n * num_centers > _EXACT_MAX_PAIRS
    x_sq = (x * x).sum(-1)
    chosen = torch.zeros(n, dtype=torch.bool)
    first = torch.randint(n, (1,), generator=generator)
    picks = [first]
    chosen[first] = True
    d2 = torch.full((n,), math.inf)
    _min_sq_dist_update(x, x_sq, x[first], d2, low)
    d2[chosen] = 0.0
    batch = 1 if num_centers <= rounds else math.ceil(num_centers / rounds)
    have = 1
    while have < num_centers:
        b = min(batch, num_centers - have)
        w = d2.double()
        w[chosen] = 0.0
        if float(w.sum()) <= 0.0:  # all remaining points coincide with centers: uniform
            w = (~chosen).double()
        new = torch.multinomial(w, b, replacement=False, generator=generator)
        chosen[new] = True
        picks.append(new)
        have += b
        if have < num_centers:
            _min_sq_dist_update(x, x_sq, x[new], d2, low)
            d2[chosen] = 0.0
    return torch.cat(picks)


def kmeans(
    x: torch.Tensor,
    num_centers: int,
    *,
    seed: int = 0,
    n_iter: int = 10,
    tol: float = 1e-4,
    init_size: int | None = None,
    search: SearchMode = "auto",
    nprobe: int = 8,
    progress: bool = False,
    return_info: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, dict[str, Any]]:
    """k-means: k-means++ seeding and Lloyd iterations.

    The seeding (:func:`kmeans_plusplus`) runs on a random subsample of
    ``init_size = min(N, max(3 K, 10_000))`` points (all of them for small data). Each Lloyd
    iteration assigns every point to its nearest center (exact search for small problems, an
    :class:`IVFIndex` rebuilt over the centers each iteration for large ones: approximate) and
    moves each center to the mean of its points; a center that gets no point stays where it is.
    Stops after ``n_iter`` iterations or when the mean distance improves by less than ``tol``
    (relative).

    Args:
        x: ``(N, D)`` points (already normalized).
        num_centers: ``K``.
        seed: seeds the subsample, the seeding and the IVF quantizers.
        n_iter: maximum Lloyd iterations.
        tol: relative improvement of the mean point-center distance below which it stops.
        init_size: subsample size of the seeding.
        search: ``"auto"``, ``"exact"`` or ``"ivf"``.
        nprobe: IVF cells probed.
        progress: show a tqdm bar.
        return_info: also return ``{"iterations", "mean_distance"}``.

    Examples:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.cat([torch.randn(200, 2, generator=g) * 0.1 + c for c in (-3.0, 0.0, 3.0)])
        >>> centers = kmeans(x, 3, seed=0)
        >>> sorted(round(float(v)) for v in centers[:, 0])
        [-3, 0, 3]
    """
    x = x.detach().float().contiguous()
    n = x.shape[0]
    if not 1 <= num_centers <= n:
        raise ValueError(f"kmeans: num_centers={num_centers} must be in [1, N={n}].")
    if n_iter < 0:
        raise ValueError(f"kmeans: n_iter={n_iter} must be >= 0.")
    k = num_centers
    gen = torch.Generator().manual_seed(seed)
    m = min(n, init_size or max(3 * k, 10_000))
    m = max(m, k)
    sub = torch.randperm(n, generator=gen)[:m] if m < n else torch.arange(n)
    centers = x[sub[kmeans_plusplus(x[sub], k, generator=gen)]].clone()
    mode = _resolve_search(search, n * k)
    logger.info("kmeans: N=%d K=%d init on %d points, search=%s", n, k, m, mode)
    prev = math.inf
    mean_dist = math.inf
    it = 0
    for it in _progress(range(1, n_iter + 1), n_iter, "k-means", progress):
        index = IVFIndex(centers, generator=gen) if (mode == "ivf" and k > 1) else None
        assign = torch.empty(n, dtype=torch.long)
        dist_sum = 0.0
        rows = 65536
        for s in range(0, n, rows):
            a, dd = _knn(x[s : s + rows], centers, 1, mode, index, nprobe)
            assign[s : s + rows] = a.squeeze(1)
            dist_sum += float(dd.sum())
        mean_dist = dist_sum / n
        sums = torch.zeros_like(centers).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=k)
        nonempty = counts > 0
        centers[nonempty] = sums[nonempty] / counts[nonempty].unsqueeze(1).float()
        logger.debug(
            "kmeans: iteration %d mean distance %.5f, %d empty", it, mean_dist, int((~nonempty).sum())
        )
        if prev < math.inf and (prev - mean_dist) <= tol * prev:
            break
        prev = mean_dist
    info = {"iterations": it, "mean_distance": mean_dist}
    logger.info("kmeans: %d iterations, mean distance %.4f", it, mean_dist)
    return (centers, info) if return_info else centers
