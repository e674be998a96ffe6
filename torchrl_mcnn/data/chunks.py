"""Action chunks for chunked actors: :func:`action_chunks`.

A chunked actor (:mod:`torchrl_mcnn.modules.chunking`) learns, and an MCNN actor remembers, the next ``H``
demonstrated actions of every row instead of one. Why not torchrl's ``SliceSampler``: it samples slices
for a sequence model, while here every row (the memories' too) needs its own chunk, the short ones at an
episode's end included.

Examples:
    >>> import torch
    >>> from torchrl_mcnn.data.chunks import action_chunks
    >>> actions = torch.arange(6.0).reshape(6, 1)
    >>> action_chunks(actions, torch.tensor([0, 0, 0, 1, 1, 1]), horizon=2).squeeze(-1)
    tensor([[0., 1.],
            [1., 2.],
            [2., 2.],
            [3., 4.],
            [4., 5.],
            [5., 5.]])
"""

from __future__ import annotations

import torch

__all__ = ["action_chunks"]


def action_chunks(actions: torch.Tensor, episodes: torch.Tensor, horizon: int) -> torch.Tensor:
    """The next ``horizon`` actions of every row, inside its episode: ``(N, horizon, A)``.

    Row ``t`` holds ``(a_t, ..., a_{t+H-1})``; steps past its episode's end repeat the episode's last
    action (the demonstrator holding still), so no chunk mixes two episodes.

    Args:
        actions: ``(N, A)``, episodes contiguous and in order (the loader's layout).
        episodes: ``(N,)`` episode index of each row.
        horizon: ``H >= 1``.

    Raises:
        ValueError: ``horizon < 1``; shapes that disagree; episodes that are not contiguous.
    """
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"action_chunks: horizon must be an int >= 1, got {horizon!r}.")
    if actions.ndim != 2 or episodes.shape != actions.shape[:1]:
        raise ValueError(
            f"action_chunks: expected actions (N, A) and episodes (N,), got {tuple(actions.shape)} and "
            f"{tuple(episodes.shape)}."
        )
    n = actions.shape[0]
    starts = torch.ones(n, dtype=torch.bool)
    starts[1:] = episodes[1:] != episodes[:-1]
    if int(starts.sum()) != int(episodes.unique().numel()):
        raise ValueError("action_chunks: the episodes are not contiguous; sort the rows by episode first.")
    ends = torch.ones(n, dtype=torch.bool)
    ends[:-1] = starts[1:]
    # the last row of each row's episode: the next end at or after it
    end_rows = ends.nonzero().squeeze(-1)
    last = end_rows[torch.searchsorted(end_rows, torch.arange(n))]
    index = torch.minimum(torch.arange(n).unsqueeze(-1) + torch.arange(int(horizon)), last.unsqueeze(-1))
    return actions[index]
