"""Nearest-memory search backends: the exact torch search, and fast approximate indices for large banks.

A :class:`SearchIndex` is built once on a base ``(M, D)`` (the memories) and answers
``search(queries (N, D), k) -> (index (N, k) int64, distance (N, k))``. Whatever the backend, the
returned distances are exact L2 distances recomputed on the returned rows (as
:func:`~torchrl_mcnn.memories.bank.nearest_neighbors` does), sorted by increasing distance; only the
*choice* of rows of an approximate backend can differ from the exact search.

* :class:`ExactIndex`: exhaustive search in torch (:func:`exact_nearest`, :func:`exact_knn`). The default.
* :class:`FaissIndex`: a `faiss <https://github.com/facebookresearch/faiss>`_ ``IndexIVFFlat``
  (default) or ``IndexHNSWFlat``; needs ``pip install faiss-cpu`` (or ``torchrl-mcnn[fast]``).
* :class:`TorchIVFIndex`: the inverted-file index of :mod:`~torchrl_mcnn.builders`
  (:class:`~torchrl_mcnn.memories.ivf.IVFIndex`), pure torch, for when faiss is not installed.

The approximate indices tune their search effort (``nprobe``, ``efSearch``) when they are built
so that the recall of the nearest neighbour reaches ``target_recall`` (0.99 by default) on
``calibration_queries`` when given (observations like the ones that will be looked up), else on a
leave-one-out sample of the base (each sampled point queries the others), which can be far too
optimistic (see :class:`ApproximateIndex`); :meth:`ApproximateIndex.tune` re-tunes on any queries.

:func:`make_index` picks a backend by name; ``"auto"`` uses the exact search below
:data:`AUTO_EXACT_MAX_POINTS` memories (100k: from there faiss is not slower than the exact search
for a single query even on unstructured 45-D data, see ``benchmarks/README.md``) and faiss above
it when it is installed. :class:`IndexCache` keeps an index per base tensor and rebuilds it when the
tensor changes (its identity, version counter, shape, dtype or device): it is how a
:class:`~torchrl_mcnn.memories.bank.MemoryBank` keeps its index fresh.

Examples:
    >>> import torch
    >>> from torchrl_mcnn.memories.search import make_index
    >>> g = torch.Generator().manual_seed(0)
    >>> base = torch.randn(1000, 4, generator=g)
    >>> index = make_index("exact")
    >>> index.build(base)
    >>> idx, dist = index.search(base[:3] + 1e-3, k=2)
    >>> idx[:, 0].tolist()
    [0, 1, 2]
    >>> idx.shape, dist.shape
    (torch.Size([3, 2]), torch.Size([3, 2]))
    >>> bool((dist[:, 0] <= dist[:, 1]).all())
    True
"""

from __future__ import annotations

import logging
import math
from typing import Any, ClassVar, Literal

import torch

__all__ = [
    "AUTO_EXACT_MAX_POINTS",
    "ApproximateIndex",
    "ExactIndex",
    "FaissIndex",
    "IndexCache",
    "SearchBackend",
    "SearchIndex",
    "TorchIVFIndex",
    "exact_knn",
    "exact_nearest",
    "faiss_available",
    "make_index",
    "recall_at_1",
]

logger = logging.getLogger(__name__)

SearchBackend = Literal["exact", "faiss", "ivf", "auto"]
_BACKENDS = ("exact", "faiss", "ivf", "auto")

#: ``make_index("auto", num_points=M)`` uses the exact search for ``M`` below this, faiss above.
#: Measured by ``benchmarks/bench_search.py`` (``benchmarks/README.md``): the M at which faiss IVF,
#: calibrated to recall 0.99, matches the exact search of one query on the hardest data (i.i.d.
#: Gaussian, D = 45: 1.03x at 100k); on structured data it is faster from ~10k (door-like 45-D
#: states: 5x at 100k) and on D = 8 from ~30k, so above 100k faiss is never the slower choice.
AUTO_EXACT_MAX_POINTS = 100_000

#: :func:`exact_nearest` tiles: ``_EXACT_ROWS`` queries x ``_EXACT_TILE // _EXACT_ROWS`` base points
#: (8 MB of float32 scores, cache-resident), reduced by groups of ``_EXACT_GROUP`` columns.
_EXACT_ROWS = 512
_EXACT_TILE = 1 << 21
_EXACT_GROUP = 128

_FAISS_MISSING = (
    "The 'faiss' search backend needs the faiss package: pip install faiss-cpu "
    "(or `pip install torchrl-mcnn[fast]`); or use backend='exact' or 'ivf'."
)


# ------------------------------------------------------------------------------------------ exact
def _row_min_first(scores: torch.Tensor, group: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``scores.min(dim=1)`` (values, first index of the minimum): numpy's argmin on CPU, else a two-level reduction.

    ``Tensor.min(dim)`` with indices runs at about a third of the speed of ``amin`` on CPU; here
    ``amin`` reduces each group of ``group`` columns, the (small) group minima give the first
    group holding the row minimum, and ``min`` runs only inside that group. Ties resolve to the
    first index, as ``min`` does.
    """
    if scores.device.type == "cpu" and scores.dtype in (torch.float32, torch.float64) and not scores.requires_grad:
        # numpy's argmin is vectorised: about 4x this two-level reduction on CPU (B 256 x M 2000: 0.055 against
        # 0.22 ms; 1024 x 10k: 1.6 against 7.1 ms), and it also returns the first index of a tie
        index = torch.from_numpy(scores.numpy().argmin(axis=1))
        return scores.gather(1, index.unsqueeze(1)).squeeze(1), index
    r, w = scores.shape
    w0 = (w // group) * group
    if w0 == 0:
        return scores.min(dim=1)
    groups = scores[:, :w0].unflatten(1, (w0 // group, group))
    value, block = groups.amin(dim=-1).min(dim=1)
    index = block * group + groups[torch.arange(r, device=scores.device), block].min(dim=1).indices
    if w0 < w:
        tail_value, tail_index = scores[:, w0:].min(dim=1)
        take = tail_value < value
        value = torch.where(take, tail_value, value)
        index = torch.where(take, tail_index + w0, index)
    return value, index


def exact_nearest(
    queries: torch.Tensor,
    base: torch.Tensor,
    base_sq: torch.Tensor | None = None,
    *,
    block_rows: int = _EXACT_ROWS,
    tile_elements: int = _EXACT_TILE,
    group: int = _EXACT_GROUP,
) -> torch.Tensor:
    """Index of the exact nearest row of ``base`` for each query (L2): a faster exact 1-NN search.

    The same ranking as :func:`~torchrl_mcnn.memories.bank.nearest_neighbors` with ``k = 1``
    (``|m|^2 - 2 q.m`` by ``addmm``, first index of the minimum), computed differently:

    * tiles of ``block_rows`` queries x ``tile_elements / block_rows`` base points, so that the
      matmul keeps enough rows to run fast at any ``M`` and each score tile (8 MB) is read back
      from cache rather than from memory; a running minimum (strictly smaller wins, so ties keep
      the first index) combines the tiles of a row block;
    * the minimum of each tile by a two-level reduction (``amin`` over groups of ``group``
      columns, then ``min`` inside the winning group): ``Tensor.min(dim)`` with indices is about
      3x slower per element than ``amin`` on CPU and took half of the time.

    One query is a single ``addmv``.

    Args:
        queries: ``(N, D)``.
        base: ``(M, D)`` with ``M >= 1``.
        base_sq: optional ``(M,)`` squared norms of ``base`` (computed if not given).
        block_rows: queries per tile.
        tile_elements: score elements per tile.
        group: columns per first-level group.

    Returns:
        ``(N,)`` int64 indices into ``base``.

    Examples:
        >>> import torch
        >>> from torchrl_mcnn.memories.bank import nearest_neighbors
        >>> g = torch.Generator().manual_seed(0)
        >>> base, q = torch.randn(5000, 8, generator=g), torch.randn(300, 8, generator=g)
        >>> torch.equal(exact_nearest(q, base), nearest_neighbors(q, base, 1)[0].squeeze(1))
        True
    """
    n, m = queries.shape[0], base.shape[0]
    if m == 0:
        raise ValueError("exact_nearest: the base is empty.")
    if base_sq is None:
        base_sq = (base * base).sum(-1)
    if n == 1:
        scores = torch.addmv(base_sq, base, queries[0], beta=1.0, alpha=-2.0)
        return _row_min_first(scores.unsqueeze(0), group)[1]
    out = torch.empty(n, dtype=torch.long, device=queries.device)
    if n == 0:
        return out
    rows = max(1, min(block_rows, n))
    group = max(1, int(group))
    cols = max(group, tile_elements // rows)
    n_col_blocks = max(1, math.ceil(m / cols))
    cols = math.ceil(m / n_col_blocks / group) * group  # equal column blocks, whole groups
    base_t = base.t()
    for start in range(0, n, rows):
        q = queries[start : start + rows]
        best_v = best_i = None
        for c0 in range(0, m, cols):
            scores = torch.addmm(base_sq[c0 : c0 + cols], q, base_t[:, c0 : c0 + cols], beta=1.0, alpha=-2.0)
            v, i = _row_min_first(scores, group)
            if best_v is None:
                best_v, best_i = v, i
            else:
                better = v < best_v
                best_v = torch.where(better, v, best_v)
                best_i = torch.where(better, i + c0, best_i)
        out[start : start + rows] = best_i
    return out


def exact_knn(
    queries: torch.Tensor,
    base: torch.Tensor,
    k: int,
    base_sq: torch.Tensor | None = None,
    *,
    block_rows: int = _EXACT_ROWS,
    tile_elements: int = _EXACT_TILE,
) -> torch.Tensor:
    """Indices ``(N, k)`` of the exact ``k`` nearest rows of ``base`` (L2), in the tiles of :func:`exact_nearest`.

    Each tile keeps its ``k`` best scores (``|m|^2 - 2 q.m``) and merges them with the running
    best of its row block, so the matmul keeps ``block_rows`` rows at any ``M`` (a ``(N, M)``
    chunk of ``2^22`` elements has only 4 rows at ``M = 1M``). Rows are ordered by score; callers
    that need exact distances recompute and sort them (:meth:`SearchIndex.search` does).

    Args:
        queries: ``(N, D)``.
        base: ``(M, D)``.
        k: ``1 <= k <= M``.
        base_sq: optional ``(M,)`` squared norms of ``base``.
        block_rows: queries per tile.
        tile_elements: score elements per tile.

    Examples:
        >>> import torch
        >>> from torchrl_mcnn.memories.bank import nearest_neighbors
        >>> g = torch.Generator().manual_seed(0)
        >>> base, q = torch.randn(5000, 8, generator=g), torch.randn(300, 8, generator=g)
        >>> torch.equal(exact_knn(q, base, 3), nearest_neighbors(q, base, 3)[0])
        True
    """
    n, m = queries.shape[0], base.shape[0]
    if k > m:
        raise ValueError(f"exact_knn: k={k} is larger than the number of base points ({m}).")
    if k == 1:
        return exact_nearest(
            queries, base, base_sq, block_rows=block_rows, tile_elements=tile_elements
        ).unsqueeze(1)
    if base_sq is None:
        base_sq = (base * base).sum(-1)
    out = torch.empty(n, k, dtype=torch.long, device=queries.device)
    rows = max(1, min(block_rows, n))
    cols = max(k, tile_elements // max(rows, 1))
    cols = math.ceil(m / max(1, math.ceil(m / cols)))
    base_t = base.t()
    for start in range(0, n, rows):
        q = queries[start : start + rows]
        best_v = best_i = None
        for c0 in range(0, m, cols):
            scores = torch.addmm(base_sq[c0 : c0 + cols], q, base_t[:, c0 : c0 + cols], beta=1.0, alpha=-2.0)
            kk = min(k, scores.shape[1])
            v, i = scores.topk(kk, dim=1, largest=False, sorted=False)
            i = i + c0
            if best_v is not None:
                v, i = torch.cat([best_v, v], 1), torch.cat([best_i, i], 1)
                if v.shape[1] > k:
                    v, j = v.topk(k, dim=1, largest=False, sorted=False)
                    i = i.gather(1, j)
            best_v, best_i = v, i
        order = best_v.argsort(dim=1, stable=True)
        out[start : start + rows] = best_i.gather(1, order)
    return out


def recall_at_1(distance: torch.Tensor, exact_distance: torch.Tensor, rtol: float = 1e-5) -> float:
    """Fraction of queries whose returned nearest distance equals the exact one (ties count as hits).

    Args:
        distance: ``(N,)`` or ``(N, k)`` distances returned by an index (column 0 is used).
        exact_distance: the exact search's distances, same shape.
        rtol: relative tolerance for a tie (two rows at the same distance).

    Examples:
        >>> import torch
        >>> recall_at_1(torch.tensor([1.0, 2.0, 3.5]), torch.tensor([1.0, 2.0, 3.0]))
        0.6666666865348816
    """
    d = distance[:, 0] if distance.ndim == 2 else distance
    e = exact_distance[:, 0] if exact_distance.ndim == 2 else exact_distance
    if d.numel() == 0:
        return 1.0
    return float((d <= e * (1 + rtol) + 1e-7).float().mean())


def faiss_available() -> bool:
    """Whether ``import faiss`` works (``pip install faiss-cpu``)."""
    try:
        _import_faiss()
    except ImportError:
        return False
    return True


def _import_faiss():
    try:
        import faiss
    except ImportError as e:
        raise ImportError(_FAISS_MISSING) from e
    return faiss


# ------------------------------------------------------------------------------------------ base
class SearchIndex:
    """A nearest-neighbour index over a base ``(M, D)``: :meth:`build` once, then :meth:`search`.

    Subclasses implement ``_build(base)`` and ``_search(queries, k) -> (N, k)`` int64 indices
    (``-1`` where they found fewer than ``k`` rows: those queries are answered exactly). The
    base class validates inputs, recomputes exact distances on the returned rows and sorts them.
    """

    backend: ClassVar[str] = ""

    def __init__(self) -> None:
        self._base: torch.Tensor | None = None

    # -------------------------------------------------------------- public
    @property
    def is_built(self) -> bool:
        return self._base is not None

    @property
    def num_points(self) -> int:
        return 0 if self._base is None else self._base.shape[0]

    @property
    def dim(self) -> int | None:
        return None if self._base is None else self._base.shape[1]

    def build(self, base: torch.Tensor) -> None:
        """Indexes ``base`` ``(M, D)`` (floating, finite, ``M >= 1``); held by reference.

        Raises:
            ValueError: on a non-2-D, empty, non-floating or non-finite base.
        """
        name = type(self).__name__
        if not isinstance(base, torch.Tensor):
            raise TypeError(f"{name}.build: base must be a torch.Tensor, got {type(base).__name__}.")
        if base.ndim != 2:
            raise ValueError(f"{name}.build: base must be 2-D (M, D), got shape {tuple(base.shape)}.")
        if base.shape[0] == 0:
            raise ValueError(f"{name}.build: the base is empty (0 rows); index at least one point.")
        if not base.is_floating_point():
            raise ValueError(f"{name}.build: base has dtype {base.dtype}; cast it to a floating dtype.")
        if not torch.isfinite(base).all():
            raise ValueError(f"{name}.build: base contains NaN or inf.")
        base = base.detach()
        self._base = base
        self._build(base)

    def search(self, queries: torch.Tensor, k: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``k`` nearest base rows of each query.

        Args:
            queries: ``(N, D)``, the base's dtype and device.
            k: neighbours per query, ``1 <= k <= M``.

        Returns:
            ``(index, distance)``, both ``(N, k)``: int64 rows of the base and their exact L2
            distances, sorted by increasing distance.

        Raises:
            RuntimeError: if the index is not built.
            ValueError: on a wrong shape, dtype or device, or ``k`` out of range.
        """
        name = type(self).__name__
        base = self._base
        if base is None:
            raise RuntimeError(f"{name}.search: the index is not built; call build(base) first.")
        m, d = base.shape
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"{name}.search: k must be a positive int, got {k!r}.")
        if k > m:
            raise ValueError(f"{name}.search: k={k} is larger than the number of indexed points ({m}).")
        if not isinstance(queries, torch.Tensor) or queries.ndim != 2 or queries.shape[1] != d:
            shape = tuple(queries.shape) if isinstance(queries, torch.Tensor) else type(queries).__name__
            raise ValueError(f"{name}.search: queries must have shape (N, {d}), got {shape}.")
        if queries.dtype != base.dtype or queries.device != base.device:
            raise ValueError(
                f"{name}.search: queries are {queries.dtype} on {queries.device} but the index holds "
                f"{base.dtype} on {base.device}; cast/move the queries."
            )
        n = queries.shape[0]
        if n == 0:
            return (
                torch.empty(0, k, dtype=torch.long, device=base.device),
                torch.empty(0, k, dtype=base.dtype, device=base.device),
            )
        queries = queries.detach()
        idx = self._answer(queries, k)
        return _finish(queries, base, idx)

    def _answer(self, queries: torch.Tensor, k: int) -> torch.Tensor:
        # the rows that answer checked queries; an approximate index may answer some exactly
        return self._search(queries, k)

    def update_rows(self, base: torch.Tensor, rows: torch.Tensor) -> bool:
        """Re-indexes in place after ``rows`` of the indexed points were written (or appended).

        ``base`` is the current ``(M', D)`` base, ``M' >= M``: the indexed one with ``rows`` overwritten
        and rows ``M .. M'-1`` appended (each appended row must be in ``rows``). Every other row must be
        unchanged: the caller (:meth:`MemoryBank.add <torchrl_mcnn.memories.bank.MemoryBank.add>`)
        knows which rows it wrote. The search effort tuned at build time is kept.

        Returns:
            ``True`` if the index was updated, ``False`` if this index cannot update in place (the
            caller rebuilds it).

        Raises:
            ValueError: on a base of another width, fewer rows, rows out of range or appended rows
                missing from ``rows``.
        """
        name = type(self).__name__
        if self._base is None:
            return False
        m_old, d = self._base.shape
        if not isinstance(base, torch.Tensor) or base.ndim != 2 or base.shape[1] != d or base.shape[0] < m_old:
            shape = tuple(base.shape) if isinstance(base, torch.Tensor) else type(base).__name__
            raise ValueError(f"{name}.update_rows: base must be (M', {d}) with M' >= {m_old}, got {shape}.")
        rows = torch.as_tensor(rows, dtype=torch.long).reshape(-1).cpu()
        m = base.shape[0]
        if rows.numel() and (int(rows.min()) < 0 or int(rows.max()) >= m):
            raise ValueError(f"{name}.update_rows: rows must lie in [0, {m}), got [{int(rows.min())}, {int(rows.max())}].")
        if m > m_old:
            covered = torch.zeros(m - m_old, dtype=torch.bool)
            new = rows[rows >= m_old] - m_old
            covered[new] = True
            if not bool(covered.all()):
                raise ValueError(f"{name}.update_rows: rows {m_old}..{m - 1} were appended but are not all in `rows`.")
        if rows.numel() and not torch.isfinite(base[rows.to(base.device)]).all():
            raise ValueError(f"{name}.update_rows: the written rows contain NaN or inf.")
        base = base.detach()
        if not self._update_rows(base, rows):
            return False
        self._base = base
        return True

    # -------------------------------------------------------------- subclass hooks
    def _update_rows(self, base: torch.Tensor, rows: torch.Tensor) -> bool:
        return False  # no in-place update: the caller rebuilds

    def _build(self, base: torch.Tensor) -> None:
        raise NotImplementedError

    def _search(self, queries: torch.Tensor, k: int) -> torch.Tensor:
        raise NotImplementedError

    def __repr__(self) -> str:
        built = f"num_points={self.num_points}, dim={self.dim}" if self.is_built else "not built"
        return f"{type(self).__name__}({built})"


def _finish(
    queries: torch.Tensor, base: torch.Tensor, idx: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact answers for rows with missing (-1) indices, exact distances, sorted."""
    k = idx.shape[1]
    missing = (idx < 0).any(dim=1)
    if bool(missing.any()):
        rows = missing.nonzero().squeeze(1)
        idx[rows] = exact_knn(queries[rows], base, k)
    if k == 1:
        dist = (queries - base[idx[:, 0]]).norm(dim=-1).unsqueeze(1)
    else:
        dist = (queries.unsqueeze(1) - base[idx]).norm(dim=-1)
        dist, order = dist.sort(dim=1)
        idx = idx.gather(1, order)
    return idx, dist


class ExactIndex(SearchIndex):
    """Exhaustive search in torch: the exact nearest rows (:func:`exact_nearest`, :func:`exact_knn`).

    Args:
        base_sq: optional precomputed ``(M,)`` squared norms of the base given to :meth:`build`
            (e.g. the bank's ``search_sq_norms``); computed at build time if not given.

    Examples:
        >>> import torch
        >>> index = ExactIndex()
        >>> index.build(torch.tensor([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]]))
        >>> idx, dist = index.search(torch.tensor([[0.9, 0.1]]), k=3)
        >>> idx.tolist()
        [[1, 0, 2]]
        >>> round(float(dist[0, 0]), 4)
        0.1414
    """

    backend = "exact"

    def __init__(self, base_sq: torch.Tensor | None = None) -> None:
        super().__init__()
        self._given_sq = base_sq
        self._base_sq: torch.Tensor | None = None

    def _build(self, base: torch.Tensor) -> None:
        sq = self._given_sq
        if sq is None or sq.shape != (base.shape[0],) or sq.dtype != base.dtype or sq.device != base.device:
            sq = (base * base).sum(-1)
        self._base_sq = sq
        self._given_sq = None

    def _search(self, queries: torch.Tensor, k: int) -> torch.Tensor:
        return exact_knn(queries, self._base, k, self._base_sq)


# ------------------------------------------------------------------------------------------ approximate
class ApproximateIndex(SearchIndex):
    """An index whose search effort (cells probed, graph beam) trades recall for speed.

    After :meth:`build`, unless an effort was given, :meth:`tune` picks the smallest effort whose
    recall of the nearest neighbour reaches ``target_recall`` on a leave-one-out sample of the base.

    Leave-one-out measures how well the index finds a memory's nearest *other memory*. When the
    real queries are farther from the memories than the memories are from each other, it is
    optimistic: memories along trajectories have a close neighbour on their own trajectory, an
    unseen episode's state does not. On a bank of 100-step synthetic trajectories in 45-D it chose
    ``nprobe = 6``, which finds the nearest memory of states of unseen episodes for only 33% of
    them (``benchmarks/README.md``); on the human door demos it holds. Pass ``calibration_queries``
    drawn like the real queries (dataset observations, in the index's space: z-scored for a bank
    searching in ``"normalized"`` space) to tune on them.

    When no such sample exists before the lookups start (the states a policy will visit),
    ``warmup_queries=N`` tunes on the real queries themselves: the first ``N`` queries searched
    after a build are answered by the exact search and kept, and the effort is then re-tuned on
    them (:attr:`warming_up` says whether that is still pending). Measured on the first 100k steps
    of the PointMaze UMaze data (8-D, a bank of every point): leave-one-out chose ``nprobe = 3``
    (recall 0.994 on its own sample), which finds the exact nearest memory for only 97.2% of the
    states that exact 1-NN rollouts visit, and lowered the 1-NN policy's score from 48.2 to 46.4;
    leave-one-*episode*-out (the nearest point of another episode as the target) chose the same
    ``nprobe = 3``. A warm-up on the first 1000 lookups (target 0.999) chose ``nprobe = 6``: recall
    0.9987 on those states, score 47.9 (``docs/reliability.md``).

    Args:
        target_recall: recall of the nearest neighbour to reach when tuning.
        calibration_size: leave-one-out base points (or calibration queries) used by :meth:`tune`.
        calibration_queries: optional ``(N, D)`` queries to tune on at build time instead of
            leave-one-out (a random ``calibration_size`` of them).
        seed: random source of training and calibration samples.
        warmup_queries: answer this many first queries after each build exactly, then tune on
            them, instead of tuning at build time (``0``: no warm-up). Ignored when the effort is
            given (``nprobe``, ``ef_search``).
    """

    def __init__(
        self,
        target_recall: float = 0.99,
        calibration_size: int = 1000,
        calibration_queries: torch.Tensor | None = None,
        seed: int = 0,
        warmup_queries: int = 0,
    ) -> None:
        super().__init__()
        if not 0.0 < target_recall <= 1.0:
            raise ValueError(f"target_recall must be in (0, 1], got {target_recall!r}.")
        if isinstance(warmup_queries, bool) or not isinstance(warmup_queries, int) or warmup_queries < 0:
            raise ValueError(
                f"warmup_queries must be an int >= 0 (queries answered exactly, then tuned on), got {warmup_queries!r}."
            )
        if calibration_queries is not None and (
            not isinstance(calibration_queries, torch.Tensor) or calibration_queries.ndim != 2
        ):
            raise ValueError("calibration_queries must be a 2-D (N, D) tensor.")
        self.target_recall = float(target_recall)
        self.calibration_size = int(calibration_size)
        self.calibration_queries = calibration_queries
        self.seed = int(seed)
        self.warmup_queries = int(warmup_queries)
        self.tuned_recall: float | None = None
        self._warmup: list[torch.Tensor] | None = None  # the queries kept while warming up

    # -------------------------------------------------------------- effort (subclass hooks)
    def _efforts(self) -> list[int]:
        raise NotImplementedError

    @property
    def effort(self) -> int:
        raise NotImplementedError

    @effort.setter
    def effort(self, value: int) -> None:
        raise NotImplementedError

    def _given_effort(self) -> int | None:
        raise NotImplementedError

    # -------------------------------------------------------------- tuning
    @property
    def warming_up(self) -> bool:
        """Whether the next queries are still answered exactly, to be tuned on (``warmup_queries``)."""
        return self._warmup is not None

    def _answer(self, queries: torch.Tensor, k: int) -> torch.Tensor:
        if self._warmup is None:
            return self._search(queries, k)
        idx = exact_knn(queries, self._base, k)
        self._warmup.append(queries.clone())
        seen = sum(q.shape[0] for q in self._warmup)
        if seen >= self.warmup_queries:
            kept = torch.cat(self._warmup)
            self._warmup = None
            self.tune(kept)
            logger.info(
                "%s: tuned on the first %d real queries (answered exactly): effort %d, recall %.4f",
                type(self).__name__, kept.shape[0], self.effort, self.tuned_recall,
            )
        return idx

    def build(self, base: torch.Tensor) -> None:
        super().build(base)
        given = self._given_effort()
        # a fixed effort stays fixed: no warm-up re-tunes it
        self._warmup = [] if self.warmup_queries > 0 and given is None else None
        if given is not None:
            self.effort = given
            return
        if self._warmup is not None:
            return  # tuned on the first real queries instead (answered exactly until then)
        q = self.calibration_queries
        if q is not None:
            if q.shape[1] != base.shape[1]:
                raise ValueError(
                    f"{type(self).__name__}: calibration_queries have {q.shape[1]} features, the base {base.shape[1]}."
                )
            if q.shape[0] > self.calibration_size:
                pick = torch.randperm(q.shape[0], generator=torch.Generator().manual_seed(self.seed + 2))
                q = q[pick[: self.calibration_size].to(q.device)]
        self.tune(q)

    def tune(self, queries: torch.Tensor | None = None, target_recall: float | None = None) -> float:
        """Sets the smallest effort whose nearest-neighbour recall reaches ``target_recall``.

        Recall is monotone in the effort, so the effort is found by doubling then bisection over
        the candidate efforts (1, 2, 3, 4, 6, 8, 12, ...). Ties (another row at the same distance)
        count as hits.

        Args:
            queries: ``(N, D)`` queries to tune on (e.g. observations seen at evaluation). If not
                given, ``calibration_size`` base points each query the rest of the base
                (leave-one-out: their nearest *other* point is the target).
            target_recall: defaults to the index's ``target_recall``.

        Returns:
            The recall reached at the chosen effort (below the target only if even the largest
            effort does not reach it; a warning is logged then).
        """
        if self._base is None:
            raise RuntimeError(f"{type(self).__name__}.tune: build the index first.")
        target = self.target_recall if target_recall is None else float(target_recall)
        base = self._base
        g = torch.Generator().manual_seed(self.seed + 1)
        if queries is None:
            m = base.shape[0]
            if m < 2:
                self.effort = self._efforts()[-1]
                self.tuned_recall = 1.0
                return 1.0
            sample = torch.randperm(m, generator=g)[: min(self.calibration_size, m)].to(base.device)
            q = base[sample]
            exact_idx, exact_d = _finish(q, base, exact_knn(q, base, 2))
            # the nearest *other* point's distance (a duplicate of the point counts: distance 0)
            target_d = torch.where(exact_idx[:, 0] == sample, exact_d[:, 1], exact_d[:, 0])

            def measure() -> float:
                idx = self._search(q, 2)
                idx = torch.where(idx < 0, sample.unsqueeze(1), idx)
                d = (q.unsqueeze(1) - base[idx]).norm(dim=-1)
                d = torch.where(idx == sample.unsqueeze(1), torch.full_like(d, math.inf), d)
                return recall_at_1(d.min(dim=1).values, target_d)

        else:
            q = queries.detach().to(device=base.device, dtype=base.dtype)
            exact_d = _finish(q, base, exact_knn(q, base, 1))[1]

            def measure() -> float:
                _, d = _finish(q, base, self._search(q, 1))
                return recall_at_1(d, exact_d)

        efforts = self._efforts()
        cache: dict[int, float] = {}

        def recall_at(i: int) -> float:
            if i not in cache:
                self.effort = efforts[i]
                cache[i] = measure()
            return cache[i]

        # the ladder doubles every two steps: climb two at a time (each evaluation about twice the
        # cost of the one before), then one bisection step; the cost is that of ~2 evaluations at
        # the chosen effort, and the largest effort is tried only if nothing below reaches the target
        lo, hi = -1, 0
        while hi < len(efforts) - 1 and recall_at(hi) < target:
            lo, hi = hi, min(len(efforts) - 1, hi + 2)
        if recall_at(hi) >= target:
            while hi - lo > 1:
                mid = (lo + hi) // 2
                if recall_at(mid) >= target:
                    hi = mid
                else:
                    lo = mid
        else:
            logger.warning(
                "%s.tune: the largest effort (%d) reaches recall %.4f < target %.4f",
                type(self).__name__,
                efforts[hi],
                recall_at(hi),
                target,
            )
        self.effort = efforts[hi]
        self.tuned_recall = recall_at(hi)
        logger.info(
            "%s: effort %d gives recall %.4f (target %.4f) on %d %s queries",
            type(self).__name__,
            self.effort,
            self.tuned_recall,
            target,
            q.shape[0],
            "given" if queries is not None else "leave-one-out",
        )
        return self.tuned_recall


def _ladder(top: int) -> list[int]:
    """Candidate efforts 1, 2, 3, 4, 6, 8, 12, 16, 24, ... below ``top``, then ``top``."""
    values, v = set(), 1
    while v < top:
        values.update((v, v * 3 // 2))
        v *= 2
    return sorted(x for x in values if x < top) + [top]


def _default_nlist(m: int) -> int:
    # ~4 sqrt(M) cells, with at least ~39 points per cell to train them (faiss's own rule)
    return max(1, min(int(round(4.0 * math.sqrt(m))), m // 39))


class FaissIndex(ApproximateIndex):
    """A faiss index: ``IndexIVFFlat`` (default) or ``IndexHNSWFlat``, effort tuned to a target recall.

    faiss works in float32 on CPU: other dtypes and devices are converted for the search, and
    the returned rows are indices into the base as given, with distances recomputed in its dtype.

    Args:
        kind: ``"ivf"`` (inverted file of ``nlist`` k-means cells; effort = ``nprobe`` cells
            probed) or ``"hnsw"`` (graph with ``hnsw_m`` links per node; effort = ``efSearch``).
            IVF builds much faster (seconds for 1M x 45 on 2 cores; HNSW takes minutes).
        nlist: IVF cells (default ``~4 sqrt(M)``, at most ``M / 39``).
        nprobe: IVF cells probed; ``None`` tunes it at build time (see :meth:`tune`).
        hnsw_m: HNSW links per node.
        ef_construction: HNSW build beam.
        ef_search: HNSW search beam; ``None`` tunes it.
        train_size: points the IVF k-means is trained on (default ``40 * nlist``).
        n_iter: IVF k-means iterations.
        threads: faiss OpenMP threads (``None``: faiss's default). faiss's setting is global.
        target_recall, calibration_size, calibration_queries, seed, warmup_queries: see
            :class:`ApproximateIndex`.

    Raises:
        ImportError: if faiss is not installed (``pip install faiss-cpu``).

    Examples:
        >>> import torch
        >>> from torchrl_mcnn.memories.bank import nearest_neighbors
        >>> g = torch.Generator().manual_seed(0)
        >>> base, q = torch.randn(5000, 8, generator=g), torch.randn(500, 8, generator=g)
        >>> # FaissIndex() needs `pip install faiss-cpu`; the pure-torch IVF stands in without it
        >>> index = FaissIndex() if faiss_available() else TorchIVFIndex()
        >>> index.build(base)
        >>> idx, dist = index.search(q, k=1)
        >>> recall_at_1(dist, nearest_neighbors(q, base, 1)[1]) >= 0.98
        True
        >>> index.tuned_recall >= 0.99  # the leave-one-out recall its effort was tuned to
        True
    """

    backend = "faiss"

    def __init__(
        self,
        kind: Literal["ivf", "hnsw"] = "ivf",
        *,
        nlist: int | None = None,
        nprobe: int | None = None,
        hnsw_m: int = 32,
        ef_construction: int = 40,
        ef_search: int | None = None,
        train_size: int | None = None,
        n_iter: int = 10,
        threads: int | None = None,
        target_recall: float = 0.99,
        calibration_size: int = 1000,
        calibration_queries: torch.Tensor | None = None,
        seed: int = 0,
        warmup_queries: int = 0,
    ) -> None:
        self._faiss = _import_faiss()
        super().__init__(target_recall, calibration_size, calibration_queries, seed, warmup_queries)
        if kind not in ("ivf", "hnsw"):
            raise ValueError(f"FaissIndex: kind must be 'ivf' or 'hnsw', got {kind!r}.")
        self.kind = kind
        self.nlist = nlist
        self.nprobe = nprobe
        self.hnsw_m = hnsw_m
        self.ef_construction = ef_construction
        self.ef_search = ef_search
        self.train_size = train_size
        self.n_iter = n_iter
        self.threads = threads
        self._index = None

    def _given_effort(self) -> int | None:
        return self.nprobe if self.kind == "ivf" else self.ef_search

    def _efforts(self) -> list[int]:
        if self.kind == "ivf":
            return _ladder(self._index.nlist)
        # from faiss's default beam (16): a base point finds itself in the graph, so the
        # leave-one-out estimate is optimistic for HNSW below it
        return [e for e in _ladder(4096) if e >= 16]

    @property
    def effort(self) -> int:
        return int(self._index.nprobe if self.kind == "ivf" else self._index.hnsw.efSearch)

    @effort.setter
    def effort(self, value: int) -> None:
        if self.kind == "ivf":
            self._index.nprobe = int(max(1, min(value, self._index.nlist)))
        else:
            self._index.hnsw.efSearch = int(max(2, value))

    @staticmethod
    def _as_numpy(x: torch.Tensor):
        return x.detach().to(device="cpu", dtype=torch.float32).contiguous().numpy()

    def _build(self, base: torch.Tensor) -> None:
        faiss = self._faiss
        if self.threads is not None:
            faiss.omp_set_num_threads(int(self.threads))
        xb = self._as_numpy(base)
        m, d = xb.shape
        if self.kind == "ivf":
            nlist = max(1, min(self.nlist or _default_nlist(m), m))
            quantizer = faiss.IndexFlatL2(d)
            index = faiss.IndexIVFFlat(quantizer, d, nlist, faiss.METRIC_L2)
            index.cp.niter = int(self.n_iter)
            index.cp.seed = self.seed
            index.cp.min_points_per_centroid = 1  # no warning for small cells
            train_size = min(m, self.train_size or 40 * nlist)
            if train_size < m:
                g = torch.Generator().manual_seed(self.seed)
                train = xb[torch.randperm(m, generator=g)[:train_size].numpy()]
            else:
                train = xb
            index.train(train)
            index.add(xb)
        else:
            index = faiss.IndexHNSWFlat(d, int(self.hnsw_m))
            index.hnsw.efConstruction = int(self.ef_construction)
            index.add(xb)
        self._index = index
        logger.debug("FaissIndex(%s): indexed %d x %d", self.kind, m, d)

    def _update_rows(self, base: torch.Tensor, rows: torch.Tensor) -> bool:
        if self.kind != "ivf" or rows.numel() == 0:  # HNSW cannot remove points
            return self.kind == "ivf"
        import numpy as np

        ids = np.ascontiguousarray(rows.numpy().astype(np.int64))
        # the IVF lists hold row numbers as ids (``add`` numbered them 0..M-1): replace the written ones
        self._index.remove_ids(self._faiss.IDSelectorBatch(ids.size, self._faiss.swig_ptr(ids)))
        self._index.add_with_ids(self._as_numpy(base[rows.to(base.device)]), ids)
        return True

    def _search(self, queries: torch.Tensor, k: int) -> torch.Tensor:
        _, idx = self._index.search(self._as_numpy(queries), k)
        return torch.from_numpy(idx).to(device=queries.device, dtype=torch.long)

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_faiss"] = None
        if self._index is not None:
            state["_index"] = self._faiss.serialize_index(self._index)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._faiss = _import_faiss()
        if self._index is not None:
            self._index = self._faiss.deserialize_index(self._index)

    def __repr__(self) -> str:
        extra = (
            f", {'nprobe' if self.kind == 'ivf' else 'efSearch'}={self.effort}"
            if self._index is not None
            else ""
        )
        return f"{super().__repr__()[:-1]}, kind={self.kind!r}{extra})"


class TorchIVFIndex(ApproximateIndex):
    """The pure-torch inverted-file index of :mod:`~torchrl_mcnn.builders`, effort = ``nprobe``.

    Used when faiss is not installed. CPU only (other devices are searched on CPU).

    Args:
        nlist: cells (default ``~4 sqrt(M)``, at most ``M / 39``).
        nprobe: cells probed; ``None`` tunes it at build time.
        train_size: points the coarse k-means is trained on (default ``40 * nlist``).
        n_iter: coarse k-means iterations.
        target_recall, calibration_size, calibration_queries, seed, warmup_queries: see
            :class:`ApproximateIndex`.

    Examples:
        >>> import torch
        >>> from torchrl_mcnn.memories.bank import nearest_neighbors
        >>> g = torch.Generator().manual_seed(0)
        >>> base, q = torch.randn(5000, 8, generator=g), torch.randn(500, 8, generator=g)
        >>> index = TorchIVFIndex()
        >>> index.build(base)
        >>> idx, dist = index.search(q, k=1)
        >>> recall_at_1(dist, nearest_neighbors(q, base, 1)[1]) >= 0.98
        True
        >>> warm = TorchIVFIndex(warmup_queries=100)  # tuned on its first 100 queries, answered exactly
        >>> warm.build(base)
        >>> warm.warming_up
        True
        >>> first, _ = warm.search(q[:100], k=1)
        >>> torch.equal(first, nearest_neighbors(q[:100], base, 1)[0]), warm.warming_up
        (True, False)
    """

    backend = "ivf"

    def __init__(
        self,
        *,
        nlist: int | None = None,
        nprobe: int | None = None,
        train_size: int | None = None,
        n_iter: int = 8,
        target_recall: float = 0.99,
        calibration_size: int = 1000,
        calibration_queries: torch.Tensor | None = None,
        seed: int = 0,
        warmup_queries: int = 0,
    ) -> None:
        super().__init__(target_recall, calibration_size, calibration_queries, seed, warmup_queries)
        self.nlist = nlist
        self.nprobe = nprobe
        self.train_size = train_size
        self.n_iter = n_iter
        self._ivf = None
        self._nprobe = 1

    def _given_effort(self) -> int | None:
        return self.nprobe

    def _efforts(self) -> list[int]:
        return _ladder(self._ivf.nlist)

    @property
    def effort(self) -> int:
        return self._nprobe

    @effort.setter
    def effort(self, value: int) -> None:
        self._nprobe = int(max(1, min(value, self._ivf.nlist)))

    def _build(self, base: torch.Tensor) -> None:
        from torchrl_mcnn.memories.ivf import IVFIndex

        cpu = base.to("cpu")
        nlist = max(1, min(self.nlist or _default_nlist(cpu.shape[0]), cpu.shape[0]))
        self._ivf = IVFIndex(
            cpu,
            nlist,
            generator=torch.Generator().manual_seed(self.seed),
            train_size=self.train_size or 40 * nlist,
            n_iter=self.n_iter,
        )

    def _update_rows(self, base: torch.Tensor, rows: torch.Tensor) -> bool:
        ivf = self._ivf
        cpu = base.to("cpu")
        extra = cpu.shape[0] - ivf.base.shape[0]
        assign = torch.cat([ivf.assign, ivf.assign.new_zeros(extra)]) if extra else ivf.assign
        ivf.base = cpu
        if rows.numel():
            assign[rows] = ivf._nearest_cell(cpu[rows])  # the centroids stay: only the written rows move
        ivf.assign = assign
        ivf._rebuild()
        return True

    def _search(self, queries: torch.Tensor, k: int) -> torch.Tensor:
        idx, _ = self._ivf.search(queries.to("cpu"), k, self._nprobe)
        return idx.to(queries.device)


# ------------------------------------------------------------------------------------------ factory
def make_index(
    backend: SearchBackend = "auto", *, num_points: int | None = None, **options: Any
) -> SearchIndex:
    """A search index by backend name.

    Args:
        backend: ``"exact"`` (:class:`ExactIndex`), ``"faiss"`` (:class:`FaissIndex`), ``"ivf"``
            (:class:`TorchIVFIndex`) or ``"auto"``: exact below :data:`AUTO_EXACT_MAX_POINTS`
            points (or when faiss is not installed), faiss above.
        num_points: the number of base points ``M`` the index will hold (needed by ``"auto"``).
        **options: keyword arguments of the chosen class (ignored when ``"auto"`` picks exact).

    Raises:
        ValueError: on an unknown backend name, or ``"auto"`` without ``num_points``.
        ImportError: for ``"faiss"`` without faiss installed (``pip install faiss-cpu``).

    Examples:
        >>> make_index("exact")
        ExactIndex(not built)
        >>> make_index("auto", num_points=1000)
        ExactIndex(not built)
        >>> make_index("annoy")
        Traceback (most recent call last):
        ...
        ValueError: unknown search backend 'annoy': expected one of 'exact', 'faiss', 'ivf', 'auto'.
    """
    if backend not in _BACKENDS:
        raise ValueError(
            f"unknown search backend {backend!r}: expected one of "
            + ", ".join(repr(b) for b in _BACKENDS)
            + "."
        )
    if backend == "auto":
        if num_points is None or isinstance(num_points, bool) or not isinstance(num_points, int):
            raise ValueError(f"make_index('auto') needs num_points=M (an int), got {num_points!r}.")
        if num_points < AUTO_EXACT_MAX_POINTS or not faiss_available():
            return ExactIndex(options.get("base_sq"))
        options.pop("base_sq", None)
        return FaissIndex(**options)
    if backend == "exact":
        return ExactIndex(**options)
    if backend == "faiss":
        return FaissIndex(**options)
    return TorchIVFIndex(**options)


# ------------------------------------------------------------------------------------------ cache
def _tensor_key(t: torch.Tensor) -> tuple:
    try:
        version = t._version
    except RuntimeError:  # inference tensors have no version counter
        version = None
    return (t.data_ptr(), version, tuple(t.shape), t.dtype, t.device)


#: Rows of the base compared by value on every cached search (writes through ``.data`` bypass
#: version counters: a collector weight sync, for instance).
_FINGERPRINT_ROWS = 64


def _fingerprint(t: torch.Tensor) -> torch.Tensor:
    m = t.shape[0]
    rows = torch.linspace(0, max(m - 1, 0), min(m, _FINGERPRINT_ROWS), device=t.device).long()
    return t[rows].detach().clone()


class IndexCache:
    """The index of a base tensor, rebuilt whenever that tensor changes.

    :meth:`search` is given the *current* base tensor at every call. An index built on it is kept
    (up to ``maxsize`` of them: a module whose buffers are swapped by ``to_module`` has two) and
    reused as long as the tensor is the same object with the same version counter, shape, dtype
    and device, and 64 evenly spaced rows of it hold the same values; an in-place write
    (``copy_``, ``update_``), a new tensor or a ``.to()`` builds a new one at the next search.
    Writes through ``.data`` bypass version counters: those that replace the memories (a
    collector weight sync) change the sampled rows and are seen, an edit of a few rows only may
    not be (call :meth:`clear` after one).
    The exact backend keeps nothing (it reads the base directly). Copies and pickles of the cache
    drop their indices (rebuilt on use), so a module holding one can be deep-copied and sent to
    worker processes.

    Args:
        backend: see :func:`make_index`; ``"auto"`` decides from the size of each base.
        maxsize: indices kept.
        **options: passed to the index class.

    Examples:
        >>> import torch
        >>> cache = IndexCache("ivf", nprobe=4)
        >>> base = torch.randn(2000, 3)
        >>> idx, _ = cache.search(base[:5], base)
        >>> idx.squeeze(1).tolist()
        [0, 1, 2, 3, 4]
        >>> first = cache.index_for(base)
        >>> cache.index_for(base) is first
        True
        >>> with torch.no_grad():
        ...     _ = base.mul_(2.0)  # an in-place change: the next search rebuilds
        >>> cache.index_for(base) is first
        False
    """

    def __init__(self, backend: SearchBackend = "exact", maxsize: int = 2, **options: Any) -> None:
        if backend not in _BACKENDS:
            raise ValueError(
                f"unknown search backend {backend!r}: expected one of "
                + ", ".join(repr(b) for b in _BACKENDS)
                + "."
            )
        if backend == "faiss":
            _import_faiss()  # fail now, not at the first lookup
        self.backend = backend
        self.maxsize = max(1, int(maxsize))
        self.options = dict(options)
        self._faiss_ok = backend == "auto" and faiss_available()
        self._entries: list[tuple[torch.Tensor, tuple, torch.Tensor, SearchIndex]] = []

    def resolves_to(self, num_points: int) -> str:
        """The search a base of ``num_points`` rows gets: the backend, or for ``"auto"`` ``"exact"`` or ``"faiss"``."""
        if self.backend != "auto":
            return self.backend
        return "exact" if num_points < AUTO_EXACT_MAX_POINTS or not self._faiss_ok else "faiss"

    def _uses_exact(self, base: torch.Tensor) -> bool:
        return self.resolves_to(base.shape[0]) == "exact"

    def index_for(self, base: torch.Tensor, base_sq: torch.Tensor | None = None) -> SearchIndex:
        """The index of ``base``: the cached one if ``base`` is unchanged, else a new one (built)."""
        key = _tensor_key(base)
        for i, (tensor, k, fp, index) in enumerate(self._entries):
            if tensor is base and k == key and torch.equal(fp, _fingerprint(base)):
                if i:
                    self._entries.insert(0, self._entries.pop(i))
                return index
        # an entry for this same tensor is stale: drop it
        self._entries = [e for e in self._entries if e[0] is not base]
        if self._uses_exact(base):
            index: SearchIndex = ExactIndex(base_sq)
        else:
            index = make_index(self.backend, num_points=base.shape[0], **self.options)
        index.build(base)
        logger.debug("IndexCache: built %r", index)
        self._entries.insert(0, (base, key, _fingerprint(base), index))
        del self._entries[self.maxsize :]
        return index

    def search(
        self, queries: torch.Tensor, base: torch.Tensor, k: int = 1, base_sq: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(index, distance)`` ``(N, k)`` of the ``k`` nearest rows of ``base`` (see :meth:`SearchIndex.search`).

        Args:
            queries: ``(N, D)``.
            base: ``(M, D)``, the current base tensor.
            k: neighbours per query.
            base_sq: optional ``(M,)`` squared norms of ``base`` (used by the exact backend).
        """
        if self._uses_exact(base):
            # no state: the exact search reads the current tensors
            if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= base.shape[0]:
                raise ValueError(
                    f"IndexCache.search: k must be an int in [1, {base.shape[0]}] (the number of base points), got {k!r}."
                )
            if queries.shape[0] == 0:
                return (
                    torch.empty(0, k, dtype=torch.long, device=base.device),
                    torch.empty(0, k, dtype=base.dtype, device=base.device),
                )
            return _finish(queries, base, exact_knn(queries, base, k, base_sq))
        return self.index_for(base, base_sq).search(queries, k)

    def nearest(
        self, queries: torch.Tensor, base: torch.Tensor, base_sq: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``(N,)`` int64 index of the nearest row of ``base`` for each query (no distances).

        The exact backend runs :func:`exact_nearest` on the current tensors (``queries`` must be
        valid: the caller checks them, as ``MemoryBank.lookup`` does).
        """
        if self._uses_exact(base):
            return exact_nearest(queries, base, base_sq)
        return self.index_for(base, base_sq).search(queries, 1)[0].squeeze(1)

    def update(self, old_base: torch.Tensor, base: torch.Tensor, rows: torch.Tensor) -> bool:
        """Carries the index of ``old_base`` over to ``base`` after ``rows`` were written (see
        :meth:`SearchIndex.update_rows`), instead of rebuilding it at the next search.

        Returns ``True`` if an index was updated; ``False`` if none was cached for ``old_base`` or it
        cannot update in place (it is dropped, so the next search builds a fresh one).
        """
        for i, (tensor, _, _, index) in enumerate(self._entries):
            if tensor is old_base:
                if index.update_rows(base, rows):
                    self._entries[i] = (base, _tensor_key(base), _fingerprint(base), index)
                    return True
                del self._entries[i]
                return False
        return False

    def clear(self) -> None:
        """Drops every cached index."""
        self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)

    def __getstate__(self):
        return {
            "backend": self.backend,
            "maxsize": self.maxsize,
            "options": self.options,
            "_faiss_ok": self._faiss_ok,
            "_entries": [],
        }

    def __setstate__(self, state):
        self.__dict__.update(state)

    def __deepcopy__(self, memo):
        import copy

        new = IndexCache.__new__(IndexCache)
        new.__setstate__(copy.deepcopy(self.__getstate__(), memo))
        return new

    def __repr__(self) -> str:
        return f"IndexCache(backend={self.backend!r}, cached={len(self._entries)}, options={self.options})"
