"""Observation windows for behaviour transformers: :class:`EpisodeWindows`.

Why not torchrl's ``SliceSampler`` alone: ``SliceSampler(slice_len=W, traj_key="episode",
strict_length=True)`` gives windows that never cross episodes, but never one ending before step
``W - 1`` of an episode, while ``CatFrames`` at evaluation feeds exactly those (left-padded with the
first observation) for the first ``W - 1`` steps. :class:`EpisodeWindows` gives both:

* ``pad="first"`` (default): one window ending at **every** step ``t``, the steps before the
  episode start replaced by its first step, which is what
  :func:`~torchrl_mcnn.modules.bet.make_bet_env_transform` (``CatFrames``) feeds at evaluation.
  Padded positions are marked ``True`` under ``pad_key`` so the losses leave them out.
* ``pad="none"``: only full windows inside an episode, the official BeT/MCNN+BeT training set
  (``TrajectorySlicerDataset``; the same windows as ``SliceSampler(strict_length=True)``).

Windows never cross episodes: every index of a window lies in the episode of its last step.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_mcnn.data.windows import EpisodeWindows
    >>> data = TensorDict({"observation": torch.arange(5.0).unsqueeze(-1), "action": torch.zeros(5, 1),
    ...                    "episode": torch.tensor([0, 0, 0, 1, 1])}, [5])
    >>> win = EpisodeWindows(data, window=3)
    >>> win[torch.tensor([0, 2, 4])]["observation_window"].squeeze(-1)
    tensor([[0., 0., 0.],
            [0., 1., 2.],
            [3., 3., 4.]])
    >>> win.sample(8, generator=torch.Generator().manual_seed(0)).batch_size
    torch.Size([8])
"""

from __future__ import annotations

import logging
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["EpisodeWindows"]

logger = logging.getLogger(__name__)


class EpisodeWindows:
    """Windows of ``window`` consecutive steps of a flat dataset, inside episodes.

    Args:
        data: a flat ``[N]`` TensorDict of steps, episodes contiguous and in order (what
            :func:`~torchrl_mcnn.data.loading.load_minari_tensordict` produces), with an episode key.
        window: steps per window.
        pad: ``"first"`` (default, matches ``CatFrames`` at evaluation) or ``"none"`` (official: full
            windows only).
        episode_key: the episode index key (the loader's ``"episode"``).
        observation_key / window_key: the window of observations is also written to ``window_key``
            (the key the BeT actors read), the same tensor as ``observation_key``.
        pad_key: boolean ``(B, window)``, ``True`` at padded positions (``pad="first"`` only).
        short_episodes: with ``pad="none"``, what an episode shorter than ``window`` does:
            ``"error"`` (default) or ``"drop"`` (the official slicer ignores it, logged here).

    Raises:
        KeyError: if the episode key is missing.
        ValueError: for a bad window, episodes that are not contiguous, or (``pad="none"``) an episode
            shorter than the window (``short_episodes="error"``) or no episode long enough.
    """

    def __init__(
        self,
        data: TensorDictBase,
        window: int,
        *,
        pad: Literal["first", "none"] = "first",
        episode_key: NestedKey = "episode",
        observation_key: NestedKey = "observation",
        window_key: NestedKey = "observation_window",
        pad_key: NestedKey = ("window", "padded"),
        short_episodes: Literal["error", "drop"] = "error",
    ):
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"EpisodeWindows: window must be an int >= 1, got {window!r}.")
        if pad not in ("first", "none"):
            raise ValueError(f"EpisodeWindows: unknown pad {pad!r}; use 'first' or 'none'.")
        if short_episodes not in ("error", "drop"):
            raise ValueError(f"EpisodeWindows: unknown short_episodes {short_episodes!r}; use 'error' or 'drop'.")
        if data.batch_dims != 1:
            raise ValueError(f"EpisodeWindows: data must be a flat [N] TensorDict, got batch size {tuple(data.batch_size)}.")
        episode = data.get(episode_key, None)
        if episode is None:
            raise KeyError(f"EpisodeWindows: the data has no episode key {episode_key!r} (keys: {list(data.keys())}).")
        episode = episode.reshape(data.shape[0]).long()
        n = episode.shape[0]
        if n == 0:
            raise ValueError("EpisodeWindows: the data is empty.")
        change = torch.ones(n, dtype=torch.bool)
        change[1:] = episode[1:] != episode[:-1]
        starts = change.nonzero().squeeze(-1)
        if torch.unique(episode[starts]).numel() != starts.numel():
            raise ValueError(
                f"EpisodeWindows: the steps of an episode ({episode_key!r}) are not contiguous; sort the data by "
                "episode (the loader's order) first."
            )
        lengths = torch.diff(torch.cat([starts, torch.tensor([n])]))
        start_of = torch.repeat_interleave(starts, lengths)  # (N,) first step of each step's episode
        ends = torch.arange(n)
        if pad == "none":
            short = lengths < window
            if short.any():
                ids = episode[starts[short]].tolist()
                msg = (
                    f"EpisodeWindows: {int(short.sum())} of {len(lengths)} episodes are shorter than window={window} "
                    f"(shortest {int(lengths.min())} steps; episodes {ids[:5]}{'...' if len(ids) > 5 else ''})"
                )
                if short.all():
                    raise ValueError(msg + "; no full window exists: use a smaller window or pad='first'.")
                if short_episodes == "error":
                    raise ValueError(msg + "; use pad='first', a smaller window, or short_episodes='drop'.")
                logger.warning("%s; dropped (short_episodes='drop').", msg)
            ends = ends[ends - start_of >= window - 1]
        offsets = torch.arange(-window + 1, 1)
        raw = ends.unsqueeze(-1) + offsets  # (M, W)
        first = start_of[ends].unsqueeze(-1)
        self.padded = raw < first
        self.indices = torch.maximum(raw, first)
        self.data = data
        self.window = window
        self.pad = pad
        self.episode_key, self.observation_key, self.window_key, self.pad_key = (
            episode_key, observation_key, window_key, pad_key
        )

    def __len__(self) -> int:
        return self.indices.shape[0]

    def __getitem__(self, idx: torch.Tensor) -> TensorDictBase:
        """The windows ``idx`` (``(B,)`` long): a ``[B]`` TensorDict, every key ``(B, window, ...)``."""
        idx = torch.as_tensor(idx, dtype=torch.long)
        rows = self.indices[idx]  # (B, W)
        out = self.data[rows.reshape(-1)].reshape(*rows.shape)
        out.batch_size = rows.shape[:1]
        out.set(self.window_key, out.get(self.observation_key))
        if self.pad == "first":
            out.set(self.pad_key, self.padded[idx])
        return out

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> TensorDictBase:
        """``batch_size`` windows drawn uniformly with replacement (seeded by ``generator``)."""
        return self[torch.randint(len(self), (batch_size,), generator=generator)]
