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
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_mcnn.data.flatten import flatten_obs_dict

__all__ = [
    "load_minari_dataset",
    "load_minari_tensordict",
    "load_minari_replay_buffer",
    "dataset_root",
    "validate_dataset_id",
    "delete_local_dataset",
    "check_device",
]

logger = logging.getLogger(__name__)

_MAIN_FILE = "main_data.hdf5"


def dataset_root() -> Path:
    """The local Minari root: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    return Path(root) if root else Path.home() / ".minari" / "datasets"


_ID_FORM = "'[namespace/]name-vN' (e.g. 'mcnn/pointmaze/umaze-v0')"


def validate_dataset_id(dataset_id: str) -> Path:
    """Checks a Minari dataset id before anything is written or deleted under it; returns its folder.

    A valid id has minari's form ``[namespace/]name-vN`` (``minari.dataset.minari_dataset.DATASET_ID_RE``,
    with the version required: minari itself cannot parse an id without one), no empty path
    component, and resolves (symbolic links followed) to a folder strictly inside the datasets root
    (:func:`dataset_root`). So ``"../outside-v0"``, ``"/tmp/x-v0"`` and a bare namespace such as
    ``"mcnn"`` are refused.

    Args:
        dataset_id: the id to check.

    Returns:
        The dataset's folder, ``<root>/<dataset_id>`` (resolved); it may not exist yet.

    Raises:
        ValueError: the id is malformed or its folder is not inside the root; the message names the
            id and the root.

    Examples:
        >>> import os, tempfile
        >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
        >>> validate_dataset_id("mcnn/pointmaze/umaze-v0").relative_to(dataset_root().resolve()).as_posix()
        'mcnn/pointmaze/umaze-v0'
        >>> validate_dataset_id("../outside-v0")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: Invalid Minari dataset id '../outside-v0': ...
    """
    from minari.dataset.minari_dataset import DATASET_ID_RE

    root = dataset_root().expanduser()
    where = f"the datasets root {str(root)!r} (MINARI_DATASETS_PATH or ~/.minari/datasets)"
    if not isinstance(dataset_id, str) or not dataset_id:
        raise ValueError(
            f"dataset_id must be a non-empty string of the form {_ID_FORM} naming a folder inside {where}, "
            f"got {dataset_id!r}."
        )
    match = DATASET_ID_RE.fullmatch(dataset_id)
    problem = None
    if match is None or "//" in dataset_id:
        problem = (
            f"it is not of the form {_ID_FORM}: only letters, digits, '-', '_' and '/' between "
            "non-empty names (no '..', no absolute path)"
        )
    elif match.group("version") is None:
        problem = (
            f"it has no version suffix '-vN' ({dataset_id!r} alone would name a namespace folder holding "
            f"datasets, not a dataset); ids have the form {_ID_FORM}"
        )
    if problem is None:
        resolved_root = root.resolve()
        path = (resolved_root / dataset_id).resolve()
        if path == resolved_root or resolved_root not in path.parents:
            problem = f"it resolves to {str(path)!r}, outside {where}"
    if problem is not None:
        raise ValueError(
            f"Invalid Minari dataset id {dataset_id!r}: {problem}. Datasets live inside {where}."
        )
    return path


def delete_local_dataset(dataset_id: str, *, missing_ok: bool = True) -> bool:
    """Deletes a local Minari dataset folder, after checking that it is one.

    The id is checked by :func:`validate_dataset_id` first; the folder is deleted only if it holds
    a dataset's ``data/metadata.json`` (so a namespace folder or any other folder is never
    removed). Unlike ``minari.delete_dataset`` nothing is removed on a malformed id.

    Args:
        dataset_id: the dataset to delete.
        missing_ok: return ``False`` when there is no such folder (else raise ``FileNotFoundError``).

    Returns:
        Whether a dataset was deleted.

    Raises:
        ValueError: for an invalid id (see :func:`validate_dataset_id`), or a folder that is not a
            Minari dataset (no ``data/metadata.json``) or is a symbolic link.
        FileNotFoundError: there is no such folder and ``missing_ok`` is false.

    Examples:
        >>> import os, tempfile
        >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
        >>> delete_local_dataset("test/absent-v0")
        False
    """
    path = validate_dataset_id(dataset_id)
    link = dataset_root().expanduser() / dataset_id
    if not path.exists() and not link.is_symlink():
        if missing_ok:
            return False
        raise FileNotFoundError(f"No local Minari dataset {dataset_id!r} (looked in {str(path)!r}).")
    if link.is_symlink():
        raise ValueError(
            f"Refusing to delete {str(link)!r} for dataset {dataset_id!r}: it is a symbolic link. Remove it by hand."
        )
    if not (path / "data" / "metadata.json").is_file():
        raise ValueError(
            f"Refusing to delete {str(path)!r} for dataset {dataset_id!r}: it is not a Minari dataset folder (no "
            f"data/metadata.json in it; a namespace folder or another folder is never deleted). Check the id, or "
            f"remove the folder by hand if you mean to."
        )
    logger.info("Deleting Minari dataset %s at %s", dataset_id, path)
    shutil.rmtree(path)
    return True


def check_device(device: torch.device | str) -> torch.device:
    """A ``torch.device`` that exists on this machine, or a clear error.

    Args:
        device: e.g. ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``.

    Returns:
        ``torch.device(device)``.

    Raises:
        ValueError: for a malformed device string, or a CUDA/MPS device this machine lacks (instead
            of torch's ``AssertionError: Torch not compiled with CUDA enabled`` deep inside).

    Examples:
        >>> check_device("cpu")
        device(type='cpu')
    """
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(
            f"Invalid device {device!r} ({err}); pass e.g. device='cpu' or device='cuda'."
        ) from err
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"device={str(device)!r}: CUDA is not available on this machine; pass device='cpu'."
            )
        count = torch.cuda.device_count()
        if dev.index is not None and dev.index >= count:
            raise ValueError(
                f"device={str(device)!r}: this machine has {count} CUDA device(s) (cuda:0..cuda:{count - 1})."
            )
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device={str(device)!r}: MPS is not available on this machine; pass device='cpu'.")
    return dev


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


def _check_values(dataset_id: str, episode: int, key: str, value, space, space_name: str) -> None:
    """Raises if ``value`` (one episode of one key) disagrees with ``space`` or is not finite."""
    import gymnasium as gym

    where = f"Minari dataset {dataset_id!r}, episode {episode}, key {key!r}"
    if isinstance(space, gym.spaces.Dict):
        if not isinstance(value, Mapping) or set(value) != set(space.spaces):
            found = sorted(value) if isinstance(value, Mapping) else type(value).__name__
            raise ValueError(
                f"{where}: the data holds {found} but the dataset's {space_name} is a Dict with keys "
                f"{sorted(space.spaces)}. The data and the metadata disagree: rebuild the dataset."
            )
        for sub, sub_space in space.spaces.items():
            _check_values(dataset_id, episode, f"{key}/{sub}", value[sub], sub_space, space_name)
        return
    if not isinstance(
        space, (gym.spaces.Box, gym.spaces.Discrete, gym.spaces.MultiBinary, gym.spaces.MultiDiscrete)
    ):
        return  # Tuple, Text, Graph...: no fixed per-step array to compare
    array = np.asarray(value)
    expected = space.shape
    if array.ndim < 1 or tuple(array.shape[1:]) != tuple(expected):
        raise ValueError(
            f"{where}: the data has shape {tuple(array.shape)} (steps x {tuple(array.shape[1:])}), but the "
            f"dataset's {space_name} {space} says {tuple(expected)} per step. The data and the metadata "
            f"disagree: rebuild the dataset (nothing is reshaped or broadcast)."
        )
    _check_finite(where, array)


def _check_finite(where: str, array: np.ndarray) -> None:
    if not np.issubdtype(array.dtype, np.floating):
        return
    finite = np.isfinite(array)
    if finite.all():
        return
    bad = np.argwhere(~finite)
    step = int(bad[0][0])
    raise ValueError(
        f"{where}: {bad.shape[0]} non-finite value(s) (NaN/inf), the first at step {step} "
        f"(index {tuple(int(i) for i in bad[0])}, value {float(array[tuple(bad[0])])}). Clean or rebuild the dataset; "
        f"NaN/inf would poison normalization statistics and training."
    )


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
        ValueError: bad ``num_episodes`` / ``episode_indices``; episodes whose lengths disagree; an
            observation or action whose per-step shape disagrees with the dataset's
            ``observation_space`` / ``action_space``; NaN or inf in an observation, action or reward
            (each message names the dataset id, the episode, the key and the step).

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
            _check_values(
                dataset_id, ep_id, "observation", obs, dataset.observation_space, "observation_space"
            )
            _check_values(dataset_id, ep_id, "action", act, dataset.action_space, "action_space")
            _check_finite(f"Minari dataset {dataset_id!r}, episode {ep_id}, key 'reward'", np.asarray(rew))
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
    keys: Literal["all", "transition"] = "all",
):
    """A :class:`~torchrl.data.TensorDictReplayBuffer` holding a Minari dataset in memory.

    The data (:func:`load_minari_tensordict`) is put in a :class:`~torchrl.data.LazyTensorStorage`
    sized to the dataset, on ``device``, and sampled uniformly (:class:`~torchrl.data.RandomSampler`)
    unless ``sampler`` is given.

    Key sets of the sampled batches:

    * ``keys="all"`` (default): the keys of :func:`load_minari_tensordict` (``"episode"`` included)
      plus the ``"index"`` a ``TensorDictReplayBuffer`` writes into every sample.
    * ``keys="transition"``: only what an env rollout also holds, ``"observation"``, ``"action"``
      and ``("next", "observation" | "reward" | "terminated" | "truncated" | "done")``, from a plain
      :class:`~torchrl.data.ReplayBuffer` (no ``"index"``). Use it as the offline half of torchrl's
      ``OfflineToOnlineReplayBuffer``: its ``torch.cat`` of offline and online batches needs the
      same keys on both sides (``OfflineToOnlineTrainer`` projects online data onto these keys).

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
        keys: ``"all"`` or ``"transition"`` (see above).

    Raises:
        see :func:`load_minari_tensordict`; ``ValueError`` if ``batch_size < 1``, ``device`` is not
        available here (e.g. ``"cuda"`` without CUDA) or ``keys`` is unknown.

    Examples:
        >>> import os, tempfile
        >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
        >>> from torchrl_mcnn.data import build_pointmaze_dataset
        >>> _ = build_pointmaze_dataset("umaze", total_steps=400, eval_episodes=1, progress=False)
        >>> import logging, torchrl; logging.getLogger("torchrl").setLevel(logging.WARNING)  # quiet doctest
        >>> rb = load_minari_replay_buffer("mcnn/pointmaze/umaze-v0", batch_size=32)
        >>> len(rb), rb.sample()["observation"].shape
        (400, torch.Size([32, 8]))
        >>> sorted(load_minari_replay_buffer("mcnn/pointmaze/umaze-v0", keys="transition").sample(4).keys())
        ['action', 'next', 'observation']
    """
    from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer, TensorDictReplayBuffer

    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}.")
    if keys not in ("all", "transition"):
        raise ValueError(f"keys must be 'all' or 'transition', got {keys!r}.")
    device = check_device(device)
    td = load_minari_tensordict(
        dataset_id, download=download, num_episodes=num_episodes, episode_indices=episode_indices
    )
    if td.shape[0] == 0:
        raise ValueError(f"Minari dataset {dataset_id!r} has no transitions in the selected episodes.")
    if keys == "transition":
        td = td.exclude("episode")
    rb = (TensorDictReplayBuffer if keys == "all" else ReplayBuffer)(
        storage=LazyTensorStorage(td.shape[0], device=device),
        sampler=sampler if sampler is not None else RandomSampler(),
        batch_size=int(batch_size),
        prefetch=prefetch,
        transform=transform,
    )
    rb.extend(td)
    return rb
