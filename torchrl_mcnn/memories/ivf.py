"""The pure-torch inverted-file index (:class:`IVFIndex`) the builders use on large problems.
"""

from __future__ import annotations

import math
from typing import Literal

import torch

from torchrl_mcnn.memories._utils import _BLOCK_ELEMENTS, _num_threads
from torchrl_mcnn.memories.bank import nearest_neighbors

__all__ = [
    "IVFIndex",
]


# ---------------------------------------------------------------------------------------- IVF
class IVFIndex:
    """Approximate nearest-neighbour search with an inverted file (IVF).

    The base points are partitioned into ``nlist`` cells by a coarse k-means; a query probes its
    ``nprobe`` nearest cells and is compared exactly (fp32, on residuals to the cell centroid,
    which keeps the expansion ``|q-c|^2 + |b-c|^2 - 2 (q-c).(b-c)`` well conditioned) with the
    points of those cells only. The returned distances are recomputed directly from the selected
    rows. A query whose probed cells hold fewer than ``k`` points falls back to exact search.

    Base points can move (:meth:`update`): moved points are re-assigned to their nearest
    centroid; the centroids themselves stay fixed.

    The per-cell products are small, so their cost is dominated by per-call overhead rather than
    arithmetic: bf16 would not speed them up on CPU, and fp32 avoids re-ranking.

    Args:
        base: ``(M, D)`` points (held by reference; :meth:`update` writes into it).
        nlist: number of cells (default ``~2 sqrt(M)``).
        generator: the random source of the coarse k-means.
        train_size: points the coarse k-means is trained on (a random subsample).
        n_iter: coarse k-means iterations.

    Examples:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> base = torch.randn(2000, 3, generator=g)
        >>> index = IVFIndex(base, nlist=20, generator=g)
        >>> q = torch.randn(100, 3, generator=g)
        >>> approx, _ = index.search(q, k=1, nprobe=5)
        >>> exact, _ = nearest_neighbors(q, base, 1)
        >>> float((approx == exact).float().mean()) > 0.9
        True
    """

    def __init__(
        self,
        base: torch.Tensor,
        nlist: int | None = None,
        *,
        generator: torch.Generator | None = None,
        train_size: int | None = None,
        n_iter: int = 8,
    ):
        m = base.shape[0]
        if m == 0:
            raise ValueError("IVFIndex: the base is empty.")
        if nlist is None:
            nlist = int(round(2.0 * math.sqrt(m)))
        nlist = max(1, min(nlist, m))
        self.base = base
        self.nlist = nlist
        train_size = min(m, train_size or 64 * nlist)
        perm = torch.randperm(m, generator=generator)
        train = base[perm[:train_size]]
        centroids = train[:nlist].clone()
        for _ in range(n_iter):
            assign = nearest_neighbors(train, centroids, 1)[0].squeeze(1)
            sums = torch.zeros_like(centroids).index_add_(0, assign, train)
            counts = torch.bincount(assign, minlength=nlist)
            nonempty = counts > 0
            centroids[nonempty] = sums[nonempty] / counts[nonempty].unsqueeze(1).to(sums.dtype)
        self.centroids = centroids
        self.centroid_sq = (centroids * centroids).sum(-1)
        self.assign = self._nearest_cell(base)
        self._rebuild()

    def _nearest_cell(self, x: torch.Tensor) -> torch.Tensor:
        out = torch.empty(x.shape[0], dtype=torch.long)
        rows = max(1, _BLOCK_ELEMENTS // self.nlist)
        ct = self.centroids.t()
        for s in range(0, x.shape[0], rows):
            out[s : s + rows] = torch.addmm(self.centroid_sq, x[s : s + rows], ct, alpha=-2.0).argmin(1)
        return out

    def _rebuild(self) -> None:
        self.order = torch.argsort(self.assign, stable=True)
        counts = torch.bincount(self.assign, minlength=self.nlist)
        self._bcounts = counts.tolist()
        self._boffsets = [0, *torch.cumsum(counts, 0).tolist()]
        cells = self.assign[self.order]
        self._res = self.base[self.order] - self.centroids[cells]
        self._res_sq = (self._res * self._res).sum(-1)

    def update(self, ids: torch.Tensor, positions: torch.Tensor) -> None:
        """Moves base points ``ids`` to ``positions`` and re-assigns them to cells."""
        if ids.numel() == 0:
            return
        self.base[ids] = positions
        self.assign[ids] = self._nearest_cell(positions)
        self._rebuild()

    def _scan_cells(self, qcounts, qres, res, res_sq, boff, bcnt, cand_d, cand_i, kk) -> None:
        qs = 0
        for c in range(self.nlist):
            qc = qcounts[c]
            if qc == 0:
                continue
            qe = qs + qc
            nb = bcnt[c]
            if nb > 0:
                b0 = boff[c]
                sc = torch.addmm(res_sq[b0 : b0 + nb], qres[qs:qe], res[b0 : b0 + nb].t(), alpha=-2.0)
                kc = min(kk, nb)
                if kc == 1:
                    v, i = sc.min(dim=1, keepdim=True)
                else:
                    v, i = sc.topk(kc, dim=1, largest=False, sorted=False)
                cand_d[qs:qe, :kc] = v
                cand_i[qs:qe, :kc] = i + b0
            qs = qe

    def search(self, queries: torch.Tensor, k: int = 1, nprobe: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
        """Approximate ``k`` nearest base points: ``(index, distance)`` of shape ``(n, k)``, sorted."""
        n, m = queries.shape[0], self.base.shape[0]
        if k > m:
            raise ValueError(f"IVFIndex.search: k={k} is larger than the number of base points ({m}).")
        nprobe = max(1, min(nprobe, self.nlist))
        if n == 0:
            return torch.empty(0, k, dtype=torch.long), torch.empty(0, k, dtype=queries.dtype)
        # coarse: the nprobe nearest cells of each query
        probes = torch.empty(n, nprobe, dtype=torch.long)
        rows = max(1, _BLOCK_ELEMENTS // self.nlist)
        ct = self.centroids.t()
        for s in range(0, n, rows):
            sc = torch.addmm(self.centroid_sq, queries[s : s + rows], ct, alpha=-2.0)
            probes[s : s + rows] = sc.topk(nprobe, dim=1, largest=False, sorted=False).indices
        # (query, cell) pairs grouped by cell
        cell = probes.reshape(-1)
        pair_order = torch.argsort(cell, stable=True)
        qid = pair_order // nprobe
        cell_sorted = cell[pair_order]
        qres = queries[qid] - self.centroids[cell_sorted]
        qres_sq = (qres * qres).sum(-1)
        qcounts = torch.bincount(cell, minlength=self.nlist).tolist()
        kk = k
        cand_d = torch.full((n * nprobe, kk), math.inf, dtype=queries.dtype)
        cand_i = torch.zeros((n * nprobe, kk), dtype=torch.long)
        res, res_sq, boff, bcnt = self._res, self._res_sq, self._boffsets, self._bcounts
        # The per-cell products are tiny: one thread avoids the thread-pool handshake per op,
        # which dominates (and degrades badly when the cores are shared).
        with _num_threads(1):
            self._scan_cells(qcounts, qres, res, res_sq, boff, bcnt, cand_d, cand_i, kk)
        cand_d += qres_sq.unsqueeze(1)
        # back to query-major order: (n, nprobe * kk)
        full_d = torch.empty_like(cand_d)
        full_i = torch.empty_like(cand_i)
        full_d[pair_order] = cand_d
        full_i[pair_order] = cand_i
        full_d = full_d.reshape(n, nprobe * kk)
        full_i = full_i.reshape(n, nprobe * kk)
        if k == 1:
            best_d, best = full_d.min(dim=1, keepdim=True)
        else:
            best_d, best = full_d.topk(k, dim=1, largest=False, sorted=False)
        idx = self.order[full_i.gather(1, best)]
        dist = (queries.unsqueeze(1) - self.base[idx]).norm(dim=-1)
        if k > 1:
            dist, srt = dist.sort(dim=1)
            idx = idx.gather(1, srt)
        missing = torch.isinf(best_d).any(dim=1)
        if bool(missing.any()):
            rows_missing = missing.nonzero().squeeze(1)
            ei, ed = nearest_neighbors(queries[rows_missing], self.base, k)
            idx[rows_missing], dist[rows_missing] = ei, ed
        return idx, dist


def _knn(
    queries: torch.Tensor,
    base: torch.Tensor,
    k: int,
    mode: Literal["exact", "ivf"],
    index: IVFIndex | None,
    nprobe: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    if mode == "exact" or index is None:
        return nearest_neighbors(queries, base, k)
    return index.search(queries, k, nprobe)
