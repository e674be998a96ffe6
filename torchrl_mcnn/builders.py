"""Memory builders: pick the ``K`` dataset points an MCNN policy remembers.

:func:`build_memories` z-scores the observations, runs one of three builders in that space and
returns a :class:`~torchrl_mcnn.memory_bank.MemoryBank` of **real dataset points** with their actions:

* ``"neural_gas"`` (the paper's choice): one epoch of growing-neural-gas updates of ``K`` nodes
  (:func:`neural_gas`), each node then snapped to its nearest dataset point (distinct points).
* ``"kmeans"``: k-means++ seeding and Lloyd iterations (:func:`kmeans`), snapped the same way.
* ``"random"``: a uniform subset of ``K`` distinct points.

Large problems (one million points, ``K = 100k``) use an approximate inverted-file search
(:class:`IVFIndex`); small ones use the exact :func:`~torchrl_mcnn.memory_bank.nearest_neighbors`.

Examples:
    >>> import torch
    >>> from torchrl_mcnn.builders import build_memories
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

import contextlib
import logging
import math
import warnings
from typing import Any, Literal

import numpy as np
import torch

from torchrl_mcnn.memory_bank import DistanceSpace, MemoryBank, nearest_neighbors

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
SearchMode = Literal["auto", "exact", "ivf"]
_BUILDERS = ("neural_gas", "kmeans", "random")

#: Above this many (query, base) pairs, ``search="auto"`` switches from exact search to IVF.
_EXACT_MAX_PAIRS = 1 << 29
#: Score-matrix elements computed at once by the dense helpers (keeps blocks in cache).
_BLOCK_ELEMENTS = 1 << 21


# ---------------------------------------------------------------------------------------- helpers
@contextlib.contextmanager
def _num_threads(n: int | None):
    """Temporarily sets torch's intra-op threads (``None``: unchanged)."""
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _progress(iterable, total: int, desc: str, enabled: bool):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, leave=False)


def _to_2d_float(x: Any, name: str) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        raise TypeError(
            f"build_memories: {name} must be a torch.Tensor or numpy array, got {type(x).__name__}."
        )
    if x.ndim != 2:
        raise ValueError(
            f"build_memories: {name} must be 2-D (N, features); got shape {tuple(x.shape)}. "
            "Flatten dict observations first (torchrl_mcnn.data.flatten_obs_dict)."
        )
    if not x.is_floating_point():
        x = x.float()
    return x


def _resolve_search(search: SearchMode, pairs: int) -> Literal["exact", "ivf"]:
    if search == "auto":
        return "exact" if pairs <= _EXACT_MAX_PAIRS else "ivf"
    if search not in ("exact", "ivf"):
        raise ValueError(f"search must be 'auto', 'exact' or 'ivf', got {search!r}.")
    return search


def quantization_error(x: torch.Tensor, centers: torch.Tensor) -> float:
    """Mean L2 distance of each row of ``x`` to its nearest row of ``centers`` (exact).

    Args:
        x: ``(N, D)`` points.
        centers: ``(K, D)`` centers.

    Examples:
        >>> import torch
        >>> quantization_error(torch.tensor([[0.0, 0.0], [3.0, 4.0]]), torch.tensor([[0.0, 0.0]]))
        2.5
    """
    if x.shape[0] == 0:
        raise ValueError("quantization_error: x is empty.")
    _, dist = nearest_neighbors(x, centers.to(x.dtype), 1)
    return float(dist.mean())


def _min_sq_dist_update(
    x: torch.Tensor, x_sq: torch.Tensor, centers: torch.Tensor, current: torch.Tensor, low_precision: bool
) -> None:
    """``current = min(current, min_j |x - c_j|^2)`` in place, blockwise (bf16 matmul if ``low_precision``)."""
    c_sq = (centers * centers).sum(-1)
    ct = centers.t()
    if low_precision:
        ct = ct.to(torch.bfloat16)
    rows = max(1, _BLOCK_ELEMENTS // max(centers.shape[0], 1))
    for s in range(0, x.shape[0], rows):
        xb = x[s : s + rows]
        if low_precision:
            dots = (xb.to(torch.bfloat16) @ ct).float()
        else:
            dots = xb @ ct
        d2 = (c_sq - 2.0 * dots).min(dim=1).values + x_sq[s : s + rows]
        torch.minimum(current[s : s + rows], d2.clamp_min_(0.0), out=current[s : s + rows])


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


# ---------------------------------------------------------------------------------------- neural gas
def _default_chunk(k: int) -> int:
    return max(1, min(k // 8, 16384))


def neural_gas(
    x: torch.Tensor,
    num_nodes: int,
    *,
    seed: int = 0,
    step: float = 0.2,
    neighbour_step: float = 0.05,
    max_edge_age: int = 100,
    error_decay: float = 0.995,
    chunk_size: int | None = None,
    search: SearchMode = "auto",
    nprobe: int = 8,
    progress: bool = False,
    return_info: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, dict[str, Any]]:
    """One epoch of growing-neural-gas updates of ``num_nodes`` fixed nodes (mini-batched).

    Follows neupy's ``GrowingNeuralGas.train_epoch`` as used by the official MCNN code
    (``mems_obs/neural_gas_helpers.py``, ``n_start_nodes = max_nodes = K``, one shuffled epoch):
    ``K`` nodes start at ``K`` distinct random data points; for each sample (in a shuffled order)
    with nearest node ``s1`` and second-nearest ``s2``: ``s1`` accumulates the distance as error
    and moves by ``step`` toward the sample; the edge ``(s1, s2)`` is created or refreshed with age
    0; then every edge of ``s1`` (the fresh one included, as in neupy) whose age is
    ``>= max_edge_age`` is removed, every other one ages by 1 and pulls its neighbour by
    ``neighbour_step`` toward the sample; all errors decay by ``error_decay``. Because the graph
    starts with ``max_nodes`` nodes, no node is ever inserted; unlike neupy, isolated nodes are
    never deleted (exactly ``K`` nodes come out).

    **Mini-batch approximations** (documented honestly; the graph logic itself is exact):

    * Samples are processed in chunks of ``chunk_size`` (default ``clamp(K // 8, 1, 16384)``, so a
      node is on average the winner for at most ~1/8 of the samples of a chunk). ``s1``/``s2`` of
      all samples of a chunk are found against the node positions **at the start of the chunk**
      (the sequential algorithm sees positions moved by earlier samples of the same chunk).
    * For large problems (``N * K > 2**29`` with ``search="auto"``) the search is an approximate
      :class:`IVFIndex` over the nodes (``~2 sqrt(K)`` cells, ``nprobe`` probed, moved nodes
      re-assigned to cells after every chunk): a sample can get a node that is not its exact
      nearest (recall is typically > 0.9, see the tests and ``benchmarks/bench_core.py``).
      Small problems use the exact :func:`~torchrl_mcnn.memory_bank.nearest_neighbors`.
    * Edges and ages are then updated in sample order, exactly as in the sequential algorithm
      given those ``s1``/``s2``.
    * Position updates are aggregated per chunk but in sample order: a node pulled with steps
      ``s_1..s_c`` toward samples ``x_1..x_c`` ends at
      ``prod(1 - s_i) w + sum_i s_i prod_{j>i}(1 - s_j) x_i``, which is exactly the sequential
      result for those pulls.

    Args:
        x: ``(N, D)`` points (already normalized).
        num_nodes: ``K``, ``1 <= K <= N``.
        seed: seeds the start nodes, the epoch's order and the IVF quantizer.
        step: winner step (neupy ``step``), in ``(0, 1)``.
        neighbour_step: neighbour step, in ``[0, 1)``.
        max_edge_age: neupy ``max_edge_age``.
        error_decay: neupy ``error_decay_rate``.
        chunk_size: samples per mini-batch (1 = sequential, with exact search).
        search: ``"auto"``, ``"exact"`` or ``"ivf"``.
        nprobe: IVF cells probed per sample.
        progress: show a tqdm bar.
        return_info: also return a dict with ``error`` (per-node accumulated error),
            ``mean_distance`` (mean sample-to-``s1`` distance during the epoch, neupy's
            return value), ``num_edges`` (alive edges at the end), ``neighbour_pulls`` (total
            neighbour updates), ``chunk_size`` and ``search``.

    Returns:
        ``(K, D)`` node positions (and the info dict if ``return_info``).

    Examples:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.cat([torch.randn(300, 2, generator=g) * 0.1 + c for c in (-2.0, 2.0)])
        >>> nodes = neural_gas(x, 20, seed=0)
        >>> nodes.shape
        torch.Size([20, 2])
        >>> quantization_error(x, nodes) < quantization_error(x, x[:20])
        True
    """
    x = x.detach().float().contiguous()
    n, d = x.shape
    if not 1 <= num_nodes <= n:
        raise ValueError(f"neural_gas: num_nodes={num_nodes} must be in [1, N={n}].")
    if not 0.0 < step < 1.0:
        raise ValueError(f"neural_gas: step={step} must be in (0, 1).")
    if not 0.0 <= neighbour_step < 1.0:
        raise ValueError(f"neural_gas: neighbour_step={neighbour_step} must be in [0, 1).")
    if max_edge_age < 1:
        raise ValueError(f"neural_gas: max_edge_age={max_edge_age} must be >= 1.")
    k = num_nodes
    chunk = _default_chunk(k) if chunk_size is None else int(chunk_size)
    if chunk < 1:
        raise ValueError(f"neural_gas: chunk_size={chunk_size} must be >= 1.")
    mode = _resolve_search(search, n * k)
    gen = torch.Generator().manual_seed(seed)
    start = torch.randperm(n, generator=gen)[:k]
    nodes = x[start].clone()
    order = torch.randperm(n, generator=gen)
    index = IVFIndex(nodes, generator=gen) if (mode == "ivf" and k > 1) else None
    logger.info(
        "neural_gas: N=%d D=%d K=%d chunk=%d search=%s%s",
        n,
        d,
        k,
        chunk,
        mode,
        f" (nlist={index.nlist}, nprobe={nprobe})" if index is not None else "",
    )
    error = torch.zeros(k, dtype=torch.float64)
    total_dist = 0.0
    total_pulls = 0
    graph = _EdgeGraph(k, max_edge_age)
    log_keep_w = math.log1p(-step)
    log_keep_n = math.log1p(-neighbour_step)
    n_chunks = (n + chunk - 1) // chunk
    # small chunks are many tiny ops: one thread avoids the per-op thread-pool handshake
    with _num_threads(1 if chunk < 1024 else None):
        for ci in _progress(range(n_chunks), n_chunks, "neural gas", progress):
            sample_ids = order[ci * chunk : (ci + 1) * chunk]
            xs = x[sample_ids]
            c = xs.shape[0]
            kq = min(2, k)
            nn_idx, nn_dist = _knn(xs, nodes, kq, mode, index, nprobe)
            s1 = nn_idx[:, 0]
            d1 = nn_dist[:, 0]
            total_dist += float(d1.sum())
            # errors: sample p adds d then all errors decay (c - p) times before the chunk ends
            error.mul_(error_decay**c)
            pos = torch.arange(c, dtype=torch.float64)
            error.index_add_(0, s1, d1.double() * torch.pow(error_decay, (c - pos)))
            # graph, in sample order
            if k > 1:
                pull_sample, pull_node = graph.chunk(s1.numpy(), nn_idx[:, 1].numpy())
            else:
                pull_sample, pull_node = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
            # positions: ordered per-node aggregation of all pulls of this chunk
            nb_s = torch.from_numpy(pull_sample)
            total_pulls += pull_sample.shape[0]
            nb_n = torch.from_numpy(pull_node)
            new_pos, touched = _aggregate_pulls(nodes, xs, s1, nb_s, nb_n, log_keep_w, log_keep_n)
            if index is not None:
                index.update(touched, new_pos)  # writes into `nodes` (shared storage)
            else:
                nodes[touched] = new_pos
    num_edges = graph.num_edges
    info = {
        "error": error.float(),
        "mean_distance": total_dist / n,
        "num_edges": num_edges,
        "neighbour_pulls": total_pulls,
        "chunk_size": chunk,
        "search": mode,
    }
    logger.info(
        "neural_gas: done, mean sample-node distance %.4f, %d edges", info["mean_distance"], num_edges
    )
    return (nodes, info) if return_info else nodes


def _aggregate_pulls(
    nodes: torch.Tensor,
    xs: torch.Tensor,
    s1: torch.Tensor,
    nb_sample: torch.Tensor,
    nb_node: torch.Tensor,
    log_keep_w: float,
    log_keep_n: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """New positions of the nodes pulled in one chunk, applying each node's pulls in sample order.

    A node pulled with steps ``s_1..s_m`` toward ``x_1..x_m`` (in sample order) ends at
    ``prod(1 - s_i) w + sum_i s_i prod_{j>i}(1 - s_j) x_i``: the sequential result.
    """
    c = xs.shape[0]
    p_node = torch.cat([s1, nb_node])
    p_sample = torch.cat([torch.arange(c), nb_sample])
    p_logkeep = torch.cat(
        [
            torch.full((c,), log_keep_w, dtype=torch.float64),
            torch.full((nb_node.numel(),), log_keep_n, dtype=torch.float64),
        ]
    )
    srt = torch.argsort(p_node * c + p_sample)
    p_node, p_sample, p_logkeep = p_node[srt], p_sample[srt], p_logkeep[srt]
    touched, inverse, counts = torch.unique_consecutive(p_node, return_inverse=True, return_counts=True)
    csum = torch.cumsum(p_logkeep, 0)
    seg_end = torch.cumsum(counts, 0)
    csum_end = csum[seg_end - 1]
    suffix = csum_end[inverse] - csum  # sum of log(1 - s_j) over the node's later pulls
    seg_total = csum_end - torch.cat([csum.new_zeros(1), csum_end[:-1]])  # log retention per node
    weight = (-torch.expm1(p_logkeep) * torch.exp(suffix)).float()
    crow = torch.cat([torch.zeros(1, dtype=torch.long), seg_end])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
        pulls = torch.sparse_csr_tensor(crow, p_sample, weight, (touched.numel(), c), check_invariants=False)
        acc = torch.sparse.mm(pulls, xs)
    return nodes[touched] * torch.exp(seg_total).float().unsqueeze(1) + acc, touched


class _EdgeGraph:
    """The neural-gas edge set with lazy ages, updated one chunk at a time with array operations.

    Ages are lazy: an edge ``(u, v)`` stores ``base = wins[u] + wins[v]`` at its last refresh
    (``wins`` counts how often a node was the winner ``s1``), so its age is
    ``wins[u] + wins[v] - base``, the number of times either end won since the refresh, and
    aging all edges of the winner costs nothing. An edge is alive while its age is
    ``< max_edge_age``; neupy removes it the next time an end wins with age ``>= max_edge_age``,
    and until it is refreshed again a removed edge and an expired lazy one behave the same.

    Within a chunk, sample ``i`` (winner ``a``, runner-up ``b``) refreshes ``(a, b)`` and then
    pulls every alive neighbour of ``a``; :meth:`chunk` reproduces this sample by sample with
    sorts and searches over the chunk (exact, given the winners).

    The table is a sorted array of directed keys ``u * K + v`` (both directions stored).
    """

    def __init__(self, num_nodes: int, max_edge_age: int):
        self.k = num_nodes
        self.max_age = max_edge_age
        self.wins = np.zeros(num_nodes, dtype=np.int64)
        self.keys = np.zeros(0, dtype=np.int64)
        self.base = np.zeros(0, dtype=np.int64)

    @property
    def num_edges(self) -> int:
        u, v = np.divmod(self.keys, self.k)
        alive = self.wins[u] + self.wins[v] - self.base < self.max_age
        return int(alive.sum()) // 2

    def chunk(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Processes winners ``a`` and runners-up ``b`` of one chunk; returns pulls ``(sample, node)``."""
        k, c = self.k, a.shape[0]
        t = np.arange(c, dtype=np.int64)
        wins0 = self.wins
        # W(u, i): wins of u before sample i
        win_keys = np.sort(a * c + t)

        def wins_before(u: np.ndarray, i: np.ndarray) -> np.ndarray:
            return wins0[u] + np.searchsorted(win_keys, u * c + i) - np.searchsorted(win_keys, u * c)

        # (A) edges present at the chunk start, for each sample's winner
        lo = np.searchsorted(self.keys, a * k)
        hi = np.searchsorted(self.keys, (a + 1) * k)
        cnt = hi - lo
        tot = int(cnt.sum())
        sa = np.repeat(t, cnt)
        pos = np.repeat(lo - np.concatenate(([0], np.cumsum(cnt)[:-1])), cnt) + np.arange(tot)
        xa = self.keys[pos] - a[sa] * k
        ba = self.base[pos]
        pa = np.full(tot, -1, dtype=np.int64)
        # (B) refreshes in this chunk: event (node, partner, time), both directions
        ev_node = np.concatenate([a, b])
        ev_partner = np.concatenate([b, a])
        ev_t = np.concatenate([t, t])
        ev_order = np.argsort(ev_node * c + ev_t, kind="stable")
        ev_key = (ev_node * c + ev_t)[ev_order]
        ev_partner, ev_t = ev_partner[ev_order], ev_t[ev_order]
        lo = np.searchsorted(ev_key, a * c)
        hi = np.searchsorted(ev_key, a * c + t, side="right")  # events of a with time <= i
        cnt = hi - lo
        tot = int(cnt.sum())
        sb = np.repeat(t, cnt)
        pos = np.repeat(lo - np.concatenate(([0], np.cumsum(cnt)[:-1])), cnt) + np.arange(tot)
        xb = ev_partner[pos]
        tb = ev_t[pos]
        bb = wins_before(a[sb], tb) + wins_before(xb, tb)
        # for each (sample, neighbour) keep the latest refresh (in-chunk beats the table)
        s_all = np.concatenate([sa, sb])
        x_all = np.concatenate([xa, xb])
        base_all = np.concatenate([ba, bb])
        prio = np.concatenate([pa, tb])
        order = np.lexsort((prio, x_all, s_all))
        s_all, x_all, base_all = s_all[order], x_all[order], base_all[order]
        last = np.ones(s_all.shape[0], dtype=bool)
        if s_all.shape[0] > 1:
            last[:-1] = (s_all[1:] != s_all[:-1]) | (x_all[1:] != x_all[:-1])
        s_all, x_all, base_all = s_all[last], x_all[last], base_all[last]
        age = wins_before(a[s_all], s_all) + wins_before(x_all, s_all) - base_all
        alive = age < self.max_age
        # table update: refreshed pairs get the base of their last refresh
        wins_end = wins0 + np.bincount(a, minlength=k)
        rk = np.concatenate([a * k + b, b * k + a])
        rb = np.concatenate([wins_before(a, t) + wins_before(b, t)] * 2)
        rt = np.concatenate([t, t])
        o = np.lexsort((rt, rk))
        rk, rb = rk[o], rb[o]
        lastr = np.ones(rk.shape[0], dtype=bool)
        lastr[:-1] = rk[1:] != rk[:-1]
        rk, rb = rk[lastr], rb[lastr]
        loc = np.searchsorted(self.keys, rk)
        found = loc < self.keys.shape[0]
        found[found] = self.keys[loc[found]] == rk[found]
        self.base[loc[found]] = rb[found]
        keys = np.insert(self.keys, loc[~found], rk[~found])
        base = np.insert(self.base, loc[~found], rb[~found])
        u, v = np.divmod(keys, k)
        keep = wins_end[u] + wins_end[v] - base < self.max_age
        self.keys, self.base = keys[keep], base[keep]
        self.wins = wins_end
        return s_all[alive], x_all[alive]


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
        distance_space: passed to the :class:`~torchrl_mcnn.memory_bank.MemoryBank`.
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
