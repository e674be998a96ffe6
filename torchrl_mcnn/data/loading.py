"""Loading Minari datasets into a flat TensorDict or a TorchRL replay buffer.

Why not ``torchrl.data.datasets.MinariExperienceReplay``: in torchrl 0.14.1 it stores all zeros.
This loader reads minari 0.5.4's HDF5 files (``<root>/<id>/data/main_data.hdf5``, one group
``episode_<i>`` per episode) directly with h5py, which is several times faster than
``MinariDataset.iterate_episodes``; other storage formats fall back to ``iterate_episodes``. The
tests check every value against ``iterate_episodes``.

The layout follows what ``torchrl.envs.GymEnv`` produces, one row per transition:

========================  ===========  =======================================================
key                       shape        meaning
========================  ===========  =======================================================
``observation``           ``[N, D]``   ``obs[t]`` (dict observations flattened, keys sorted)
``action``                ``[N, A]``   ``action[t]``
``episode``               ``[N]``      the Minari episode index (int64)
``("next", "observation")`` ``[N, D]`` ``obs[t + 1]``
``("next", "reward")``    ``[N, 1]``   ``reward[t]``
``("next", "terminated")`` ``[N, 1]``  bool
``("next", "truncated")`` ``[N, 1]``   bool
``("next", "done")``      ``[N, 1]``   ``terminated | truncated``
========================  ===========  =======================================================

Floating values are float32. Datasets are found under ``MINARI_DATASETS_PATH`` (default
``~/.minari/datasets``); the project's own datasets are built with
``python -m torchrl_mcnn.data build <name>``.

Examples:
    >>> import os, tempfile
    >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
    >>> from torchrl_mcnn.data import build_pointmaze_dataset, load_minari_tensordict
    >>> _ = build_pointmaze_dataset("umaze", total_steps=400, eval_episodes=1, progress=False)
    >>> td = load_minari_tensordict("mcnn/pointmaze/umaze-v0")
    >>> td["observation"].shape, td["next", "reward"].shape
    (torch.Size([400, 8]), torch.Size([400, 1]))
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_mcnn.data.flatten import flatten_obs_dict

__all__ = ["load_minari_dataset", "load_minari_tensordict", "load_minari_replay_buffer", "dataset_root"]

logger = logging.getLogger(__name__)

_MAIN_FILE = "main_data.hdf5"


def dataset_root() -> Path:
    """The local Minari root: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    return Path(root) if root else Path.home() / ".minari" / "datasets"


def _build_hint(dataset_id: str) -> str:
    from torchrl_mcnn.data.registry import DATASETS
    from torchrl_mcnn.tasks import TASKS

    names = [name for name, task in TASKS.items() if task.dataset_id == dataset_id and name in DATASETS]
    if names:
        return f"It is a project dataset: build it with `python -m torchrl_mcnn.data build {names[0]}`."
    return (
        "If it is a project dataset, build it with `python -m torchrl_mcnn.data build <name>` "
        "(`python -m torchrl_mcnn.data list` lists them); for a remote Minari dataset pass download=True "
        "when online."
    )


def load_minari_dataset(dataset_id: str, *, download: bool = False):
    """``minari.load_dataset`` with errors that say where the dataset was looked for and what to do.

    Args:
        dataset_id: a Minari id, e.g. ``"mcnn/pointmaze/umaze-v0"`` or ``"D4RL/door/human-v2"``.
        download: download it from the Minari server when it is not local (needs internet).

    Raises:
        FileNotFoundError: the dataset is not local and ``download`` is false.
        RuntimeError: the download failed, or the dataset's metadata cannot be read.

    Examples:
        >>> import os, tempfile
        >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
        >>> load_minari_dataset("mcnn/pointmaze/umaze-v0")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        FileNotFoundError: Minari dataset 'mcnn/pointmaze/umaze-v0' not found ...
    """
    import minari

    if not isinstance(dataset_id, str) or not dataset_id:
        raise ValueError(f"dataset_id must be a non-empty string, got {dataset_id!r}.")
    path = dataset_root() / dataset_id
    local = (path / "data").is_dir()
    if not local and not download:
        raise FileNotFoundError(
            f"Minari dataset {dataset_id!r} not found locally (looked in {str(path)!r}; the root is "
            f"MINARI_DATASETS_PATH or ~/.minari/datasets). {_build_hint(dataset_id)}"
        )
    try:
        return minari.load_dataset(dataset_id, download=download)
    except Exception as err:
        if not local:
            raise RuntimeError(
                f"Could not download Minari dataset {dataset_id!r} ({type(err).__name__}: {err}). "
                f"{_build_hint(dataset_id)}"
            ) from err
        if isinstance(err, (json.JSONDecodeError, KeyError, OSError, ValueError)):
            raise RuntimeError(
                f"Cannot read the metadata of Minari dataset {dataset_id!r} in {str(path / 'data')!r} ({err!r}). "
                f"The dataset is damaged: delete that folder and rebuild or re-download it. "
                f"{_build_hint(dataset_id)}"
            ) from err
        raise


def _episode_selection(total: int, dataset_id: str, num_episodes: int | None, episode_indices) -> np.ndarray:
    if num_episodes is not None and episode_indices is not None:
        raise ValueError("Pass num_episodes or episode_indices, not both.")
    if episode_indices is not None:
        idx = np.asarray(episode_indices, dtype=np.int64).reshape(-1)
        if idx.size == 0:
            raise ValueError("episode_indices is empty.")
        bad = idx[(idx < 0) | (idx >= total)]
        if bad.size:
            raise ValueError(
                f"episode_indices {bad[:5].tolist()} out of range: dataset {dataset_id!r} has {total} episodes "
                f"(valid indices 0..{total - 1})."
            )
        return idx
    if num_episodes is None:
        return np.arange(total)
    if int(num_episodes) != num_episodes or num_episodes < 1:
        raise ValueError(f"num_episodes must be a positive integer, got {num_episodes!r}.")
    if num_episodes > total:
        raise ValueError(
            f"num_episodes={num_episodes} but dataset {dataset_id!r} has only {total} episodes; pass "
            f"num_episodes <= {total} or None for all."
        )
    return np.arange(int(num_episodes))


def _plain_space(space) -> bool:
    """Spaces whose HDF5 layout is one array per leaf (no JPEG frames, no text)."""
    import gymnasium as gym
    from minari.dataset.minari_storage import is_image_space

    if isinstance(space, gym.spaces.Dict):
        return all(_plain_space(s) for s in space.spaces.values())
    if isinstance(space, gym.spaces.Tuple):
        return False
    if isinstance(space, gym.spaces.Text):
        return False
    return not is_image_space(space)


def _read_group(node, space):
    import gymnasium as gym

    if isinstance(space, gym.spaces.Dict):
        return {key: _read_group(node[key], space.spaces[key]) for key in space.spaces}
    return node[()]


def _iter_hdf5(file_path: Path, indices: np.ndarray, obs_space, act_space):
    import h5py

    with h5py.File(file_path, "r") as file:
        for i in indices:
            group = file[f"episode_{int(i)}"]
            yield (
                int(i),
                _read_group(group["observations"], obs_space),
                _read_group(group["actions"], act_space),
                group["rewards"][()],
                group["terminations"][()],
                group["truncations"][()],
            )


def _iter_minari(dataset, indices: np.ndarray):
    for ep in dataset.iterate_episodes(indices.tolist()):
        yield ep.id, ep.observations, ep.actions, ep.rewards, ep.terminations, ep.truncations


def _to_tensor(array: np.ndarray) -> torch.Tensor:
    array = np.asarray(array)
    if np.issubdtype(array.dtype, np.floating):
        array = array.astype(np.float32, copy=False)
    return torch.from_numpy(np.ascontiguousarray(array))


def load_minari_tensordict(
    dataset_id: str,
    *,
    download: bool = False,
    num_episodes: int | None = None,
    episode_indices: Sequence[int] | np.ndarray | None = None,
) -> TensorDict:
    """All transitions of a Minari dataset as one flat TensorDict (batch ``[N]``).

    See the module docstring for the keys and shapes. Minari episodes hold ``T + 1`` observations
    and ``T`` actions: row ``t`` has ``observation = obs[t]`` and ``("next", "observation") = obs[t + 1]``.

    Args:
        dataset_id: a Minari id, e.g. ``"mcnn/pointmaze/umaze-v0"``.
        download: download the dataset when it is not local (needs internet).
        num_episodes: keep the first ``num_episodes`` episodes (default: all).
        episode_indices: keep these episodes, in this order (exclusive with ``num_episodes``).

    Raises:
        FileNotFoundError: the dataset is not local (the message says how to build or download it).
        RuntimeError: the HDF5 file cannot be read (the message names the file).
        ValueError: bad ``num_episodes`` / ``episode_indices``, or episodes whose lengths disagree.

    Examples:
        >>> import os, tempfile
        >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
        >>> from torchrl_mcnn.data import build_pointmaze_dataset
        >>> _ = build_pointmaze_dataset("umaze", total_steps=400, eval_episodes=1, progress=False)
        >>> td = load_minari_tensordict("mcnn/pointmaze/umaze-v0", num_episodes=2)
        >>> td["episode"].unique().tolist()
        [0, 1]
    """
    dataset = load_minari_dataset(dataset_id, download=download)
    indices = _episode_selection(dataset.total_episodes, dataset_id, num_episodes, episode_indices)
    file_path = Path(dataset.storage.data_path) / _MAIN_FILE
    direct = (
        dataset.storage.metadata.get("data_format", "hdf5") == "hdf5"
        and file_path.is_file()
        and _plain_space(dataset.observation_space)
        and _plain_space(dataset.action_space)
    )
    episodes = (
        _iter_hdf5(file_path, indices, dataset.observation_space, dataset.action_space)
        if direct
        else _iter_minari(dataset, indices)
    )

    cols: dict[str, list[np.ndarray]] = {
        k: [] for k in ("obs", "next_obs", "action", "reward", "term", "trunc", "ep")
    }
    try:
        for ep_id, obs, act, rew, term, trunc in episodes:
            obs = flatten_obs_dict(obs, batch_dims=1)
            act = flatten_obs_dict(act, batch_dims=1)
            steps = len(rew)
            if (
                obs.shape[0] != steps + 1
                or act.shape[0] != steps
                or len(term) != steps
                or len(trunc) != steps
            ):
                raise ValueError(
                    f"Episode {ep_id} of {dataset_id!r} is inconsistent: {obs.shape[0]} observations, "
                    f"{act.shape[0]} actions, {steps} rewards (expected T+1 observations for T steps)."
                )
            cols["obs"].append(obs[:-1])
            cols["next_obs"].append(obs[1:])
            cols["action"].append(act)
            cols["reward"].append(np.asarray(rew).reshape(steps, 1))
            cols["term"].append(np.asarray(term, dtype=bool).reshape(steps, 1))
            cols["trunc"].append(np.asarray(trunc, dtype=bool).reshape(steps, 1))
            cols["ep"].append(np.full(steps, ep_id, dtype=np.int64))
    except (OSError, KeyError) as err:
        raise RuntimeError(
            f"Cannot read the data of Minari dataset {dataset_id!r} from {str(file_path)!r} ({type(err).__name__}: "
            f"{err}). The file is damaged or incomplete: delete {str(file_path.parent.parent)!r} and rebuild or "
            f"re-download it. {_build_hint(dataset_id)}"
        ) from err

    cat = {k: np.concatenate(v) if v else np.zeros((0,)) for k, v in cols.items()}
    terminated, truncated = _to_tensor(cat["term"]), _to_tensor(cat["trunc"])
    n = cat["ep"].shape[0]
    td = TensorDict(
        {
            "observation": _to_tensor(cat["obs"]),
            "action": _to_tensor(cat["action"]),
            "episode": _to_tensor(cat["ep"]),
            "next": TensorDict(
                {
                    "observation": _to_tensor(cat["next_obs"]),
                    "reward": _to_tensor(cat["reward"]),
                    "terminated": terminated,
                    "truncated": truncated,
                    "done": terminated | truncated,
                },
                batch_size=[n],
            ),
        },
        batch_size=[n],
    )
    logger.info(
        "Loaded %s: %d transitions from %d episodes (%s)",
        dataset_id,
        n,
        len(indices),
        "h5py" if direct else "iterate_episodes",
    )
    return td


def load_minari_replay_buffer(
    dataset_id: str,
    *,
    batch_size: int = 256,
    download: bool = False,
    num_episodes: int | None = None,
    episode_indices: Sequence[int] | np.ndarray | None = None,
    device: torch.device | str = "cpu",
    prefetch: int | None = None,
    sampler=None,
    transform=None,
):
    """A :class:`~torchrl.data.TensorDictReplayBuffer` holding a Minari dataset in memory.

    The data (:func:`load_minari_tensordict`) is put in a :class:`~torchrl.data.LazyTensorStorage`
    sized to the dataset, on ``device``, and sampled uniformly (:class:`~torchrl.data.RandomSampler`)
    unless ``sampler`` is given.

    Args:
        dataset_id: a Minari id, e.g. ``"mcnn/pointmaze/umaze-v0"``.
        batch_size: default sample size.
        download: download the dataset when it is not local.
        num_episodes: keep the first ``num_episodes`` episodes.
        episode_indices: keep these episodes (exclusive with ``num_episodes``).
        device: where the storage lives.
        prefetch: number of batches to prefetch in a background thread.
        sampler: a torchrl sampler (default ``RandomSampler()``).
        transform: an optional replay-buffer transform.

    Raises:
        see :func:`load_minari_tensordict`; ``ValueError`` if ``batch_size < 1``.

    Examples:
        >>> import os, tempfile
        >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
        >>> from torchrl_mcnn.data import build_pointmaze_dataset
        >>> _ = build_pointmaze_dataset("umaze", total_steps=400, eval_episodes=1, progress=False)
        >>> import logging, torchrl; logging.getLogger("torchrl").setLevel(logging.WARNING)  # quiet doctest
        >>> rb = load_minari_replay_buffer("mcnn/pointmaze/umaze-v0", batch_size=32)
        >>> len(rb), rb.sample()["observation"].shape
        (400, torch.Size([32, 8]))
    """
    from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}.")
    td = load_minari_tensordict(
        dataset_id, download=download, num_episodes=num_episodes, episode_indices=episode_indices
    )
    if td.shape[0] == 0:
        raise ValueError(f"Minari dataset {dataset_id!r} has no transitions in the selected episodes.")
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(td.shape[0], device=device),
        sampler=sampler if sampler is not None else RandomSampler(),
        batch_size=int(batch_size),
        prefetch=prefetch,
        transform=transform,
    )
    rb.extend(td)
    return rb
