"""Helpers shared by the memory builders: thread and progress control, input checks, block sizes.
"""

from __future__ import annotations

import contextlib
from typing import Any, Literal

import numpy as np
import torch

from torchrl_mcnn.memories.bank import nearest_neighbors

__all__ = [
    "quantization_error",
]


SearchMode = Literal["auto", "exact", "ivf"]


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
