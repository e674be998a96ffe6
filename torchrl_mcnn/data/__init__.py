"""Datasets: build the project's Minari datasets and load any Minari dataset into TorchRL.

Examples:
    >>> import os, tempfile
    >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
    >>> from torchrl_mcnn.data import build_dataset, load_minari_replay_buffer
    >>> _ = build_dataset("pointmaze-umaze", total_steps=300, eval_episodes=1, progress=False)
    >>> import logging, torchrl; logging.getLogger("torchrl").setLevel(logging.WARNING)  # quiet doctest
    >>> rb = load_minari_replay_buffer("mcnn/pointmaze/umaze-v0", batch_size=16)
    >>> rb.sample()["action"].shape
    torch.Size([16, 2])
"""

from __future__ import annotations

from torchrl_mcnn.data.chunks import action_chunks
from torchrl_mcnn.data.flatten import flatten_obs_dict, obs_key_order
from torchrl_mcnn.data.loading import load_minari_dataset, load_minari_replay_buffer, load_minari_tensordict
from torchrl_mcnn.data.pointmaze import PointMazePlanner, build_pointmaze_dataset
from torchrl_mcnn.data.registry import DATASETS, build_dataset
from torchrl_mcnn.data.windows import EpisodeWindows

__all__ = [
    "DATASETS",
    "EpisodeWindows",
    "PointMazePlanner",
    "action_chunks",
    "build_dataset",
    "build_pointmaze_dataset",
    "flatten_obs_dict",
    "load_minari_dataset",
    "load_minari_replay_buffer",
    "load_minari_tensordict",
    "obs_key_order",
]
