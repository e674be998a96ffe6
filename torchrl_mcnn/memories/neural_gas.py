"""Neural gas (Martinetz and Schulten), the paper's memory builder: :func:`neural_gas`.
"""

from __future__ import annotations

import logging
import math
import warnings
from typing import Any

import numpy as np
import torch

from torchrl_mcnn.memories._utils import SearchMode, _num_threads, _progress, _resolve_search
from torchrl_mcnn.memories.ivf import IVFIndex, _knn

__all__ = [
    "neural_gas",
]


logger = logging.getLogger(__name__)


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
      Small problems use the exact :func:`~torchrl_mcnn.memories.bank.nearest_neighbors`.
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
        >>> from torchrl_mcnn.memories import neural_gas, quantization_error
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
