"""Local Minari datasets for the Adroit tasks, built from the hand_dapg files.

D4RL's Adroit datasets cannot be downloaded on an offline machine, so the project rebuilds
them from the public hand_dapg data (see ``../shared/data/hand_dapg/README.md``) as real Minari
datasets, written with :func:`minari.create_dataset_from_buffers`:

* :func:`build_door_human_dataset` replays the 25 human door demonstrations open loop in
  ``AdroitHandDoor-v1`` from each demo's ``init_state_dict``; observations, rewards,
  terminations, truncations and infos come from the environment, the actions are the demo's
  clipped to ``[-1, 1]`` (as D4RL did). The replay fidelity (observation error against the
  stored demo) is measured and written into the dataset's metadata and description.
* :func:`build_expert_dataset` samples episodes from a DAPG expert policy **with** its Gaussian
  noise (as D4RL's ``*-expert`` data were sampled) at D4RL's horizon (pen 100; door, hammer and
  relocate 200), for any Adroit task whose policy file is given (``policy_path``; default
  ``<shared_data>/policies/<task>-v0.pickle``). The shared hand_dapg folder holds the door and pen
  policies only; hammer's and relocate's are ``dapg/policies/{hammer,relocate}-v0.pickle`` in the
  public hand_dapg repository, and must be provided by the user.
* :func:`evaluate_dapg_policy` rolls a DAPG policy out (mean or sampled actions) and reports
  returns, normalized scores and success rates.

Success follows D4RL/hand_dapg: an episode is a success when the environment's goal flag
(``info["success"]`` in gymnasium-robotics, ``goal_achieved`` in D4RL) is true for at least
``TaskSpec.success_steps`` steps (door, hammer, relocate 25; pen 20; hand_dapg's own
``evaluate_success`` uses a strict ``>``).

The module is also a command line tool; the figures in ``docs/data.md`` come from it::

    python -m torchrl_mcnn.data.adroit evaluate --task door --mode mean --episodes 50
    python -m torchrl_mcnn.data.adroit build door-human
    python -m torchrl_mcnn.data.adroit build pen-expert --episodes 100
    python -m torchrl_mcnn.data.adroit build hammer-expert --policy-path /path/to/hammer-v0.pickle

Examples:
    >>> import os, tempfile
    >>> from torchrl_mcnn.data.adroit import build_expert_dataset
    >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()  # doctest: +SKIP
    >>> ds = build_expert_dataset("door", num_episodes=2, progress=False)  # doctest: +SKIP
    >>> ds.total_episodes, ds.total_steps  # doctest: +SKIP
    (2, 400)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import gymnasium_robotics
import minari
import numpy as np
from minari.data_collector.episode_buffer import EpisodeBuffer
from tqdm.auto import tqdm

from torchrl_mcnn.data.loading import delete_local_dataset, validate_dataset_id
from torchrl_mcnn.data.mjrl_policy import DAPGPolicy, load_dapg_policy, load_mjrl_pickle
from torchrl_mcnn.tasks import SHARED_DATA_ENV_VAR, TASKS, TaskSpec, normalized_score, shared_data_dir

__all__ = [
    "build_door_human_dataset",
    "build_expert_dataset",
    "evaluate_dapg_policy",
    "load_door_demos",
    "make_adroit_env",
    "rollout_episode",
    "episode_success",
    "expert_policy_path",
    "EXPERT_TASKS",
    "RolloutEpisode",
]

logger = logging.getLogger(__name__)

gym.register_envs(gymnasium_robotics)

DOOR_DEMOS_FILE = "door-v0_demos.pickle"
AUTHOR = "torchrl-mcnn"
#: Steps from which the "settled" replay error is averaged.
REPLAY_SETTLED_FROM = 50
#: Steps at which the replay's max-abs observation error (mean over demos) is recorded.
REPLAY_REPORT_STEPS = (0, 1, 10, 30, 50, 100, 200)
#: Adroit task -> its expert dataset's task name (``TASKS``).
EXPERT_TASKS: dict[str, str] = {
    "door": "door-expert",
    "pen": "pen-expert",
    "hammer": "hammer-expert",
    "relocate": "relocate-expert",
}
_EXPERT_TASKS = EXPERT_TASKS  # the name used before hammer and relocate were added
_VERSIONED_PACKAGES = ("minari", "gymnasium", "gymnasium-robotics", "mujoco", "numpy", "torch")


# ----------------------------------------------------------------------------------------------
# Environments and rollouts
# ----------------------------------------------------------------------------------------------
def make_adroit_env(env_id: str, max_episode_steps: int) -> gym.Env:
    """``gym.make(env_id, max_episode_steps=...)`` for a gymnasium-robotics Adroit env.

    Examples:
        >>> from torchrl_mcnn.data.adroit import make_adroit_env
        >>> env = make_adroit_env("AdroitHandDoor-v1", 200)
        >>> env.spec.max_episode_steps
        200
    """
    return gym.make(env_id, max_episode_steps=int(max_episode_steps))


@dataclass
class RolloutEpisode:
    """One recorded episode (Minari layout: ``T + 1`` observations, ``T`` of everything else).

    Attributes:
        observations: ``(T + 1, obs_dim)``, the reset observation first.
        actions: ``(T, act_dim)``, the actions sent to the environment.
        rewards: ``(T,)``.
        terminations: ``(T,)`` bool.
        truncations: ``(T,)`` bool.
        success: ``(T,)`` bool, the environment's per-step goal flag.
        seed: the seed given to ``env.reset``.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    success: np.ndarray
    seed: int | None

    @property
    def episode_return(self) -> float:
        """Sum of rewards."""
        return float(self.rewards.sum())

    def to_buffer(self, episode_id: int, options: dict | None = None) -> EpisodeBuffer:
        """Minari :class:`EpisodeBuffer` (``infos["success"]`` has ``T + 1`` entries; the reset entry is False)."""
        success = np.concatenate([[False], self.success]).astype(bool)
        return EpisodeBuffer(
            id=episode_id,
            seed=self.seed,
            options=options,
            observations=self.observations,
            actions=self.actions,
            rewards=self.rewards,
            terminations=self.terminations,
            truncations=self.truncations,
            infos={"success": success},
        )


def rollout_episode(
    env: gym.Env,
    act: Callable[[np.ndarray, int], np.ndarray],
    num_steps: int,
    *,
    seed: int | None = None,
    options: dict | None = None,
    truncate_last: bool = False,
) -> RolloutEpisode:
    """Runs one episode of at most ``num_steps`` steps.

    Actions returned by ``act(obs, t)`` are clipped to ``[-1, 1]`` and cast to the action
    space's dtype before stepping; the recorded actions are exactly those sent.

    Args:
        env: the environment.
        act: ``act(observation, t) -> action``.
        num_steps: the step budget (the episode stops earlier on termination/truncation).
        seed: passed to ``env.reset``.
        options: passed to ``env.reset`` (e.g. ``{"initial_state_dict": ...}``).
        truncate_last: mark the last step truncated when the budget runs out without the
            environment ending the episode (a demo that simply ends).

    Examples:
        >>> import numpy as np
        >>> from torchrl_mcnn.data.adroit import make_adroit_env, rollout_episode
        >>> env = make_adroit_env("AdroitHandDoor-v1", 5)
        >>> ep = rollout_episode(env, lambda obs, t: np.zeros(28), 5, seed=0)
        >>> ep.observations.shape, ep.actions.shape, bool(ep.truncations[-1])
        ((6, 39), (5, 28), True)
    """
    space = env.action_space
    obs, _ = env.reset(seed=seed, options=options)
    observations, actions, rewards, terms, truncs, success = [obs], [], [], [], [], []
    for t in range(num_steps):
        action = np.clip(np.asarray(act(obs, t), dtype=np.float64), space.low, space.high).astype(space.dtype)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(reward)
        terms.append(terminated)
        truncs.append(truncated)
        success.append(bool(info.get("success", info.get("goal_achieved", False))))
        if terminated or truncated:
            break
    if truncate_last and not (terms[-1] or truncs[-1]):
        truncs[-1] = True
    return RolloutEpisode(
        observations=np.asarray(observations, dtype=env.observation_space.dtype),
        actions=np.asarray(actions, dtype=space.dtype),
        rewards=np.asarray(rewards, dtype=np.float64),
        terminations=np.asarray(terms, dtype=bool),
        truncations=np.asarray(truncs, dtype=bool),
        success=np.asarray(success, dtype=bool),
        seed=seed,
    )


def episode_success(success: np.ndarray | Sequence[bool], task: str | TaskSpec) -> bool:
    """D4RL Adroit success: the goal flag is true for at least ``success_steps`` steps.

    Examples:
        >>> from torchrl_mcnn.data.adroit import episode_success
        >>> episode_success([True] * 25 + [False] * 175, "door-human")
        True
        >>> episode_success([True] * 19, "pen-expert")
        False
    """
    spec = task if isinstance(task, TaskSpec) else TASKS[task]
    if spec.success_steps is None:
        raise ValueError(f"Task {spec.name!r} has no success_steps (not an Adroit task).")
    return int(np.sum(success)) >= spec.success_steps


def _episode_seeds(seed: int, num_episodes: int) -> list[tuple[int, np.random.Generator]]:
    """Per-episode ``(env_seed, noise_rng)`` from one seed: episode i depends only on (seed, i)."""
    out = []
    for child in np.random.SeedSequence(seed).spawn(num_episodes):
        env_ss, noise_ss = child.spawn(2)
        out.append((int(env_ss.generate_state(1)[0]), np.random.default_rng(noise_ss)))
    return out


def _policy_actor(policy: DAPGPolicy, mode: Literal["mean", "sample"], rng: np.random.Generator | None):
    if mode == "mean":
        return lambda obs, t: policy.mean_action(obs)
    if mode == "sample":
        return lambda obs, t: policy.sample(obs, rng)
    raise ValueError(f"mode must be 'mean' or 'sample'; got {mode!r}.")


def _expert_task(task: str) -> TaskSpec:
    if task not in EXPERT_TASKS:
        raise ValueError(f"Unknown Adroit expert task {task!r}; expected one of {sorted(EXPERT_TASKS)}.")
    return TASKS[EXPERT_TASKS[task]]


def expert_policy_path(
    task: str,
    *,
    policy_path: str | os.PathLike | None = None,
    shared_data: str | os.PathLike | None = None,
) -> Path:
    """The DAPG policy file for ``task``: ``policy_path`` if given, else ``<shared_data>/policies/<task>-v0.pickle``.

    Args:
        task: ``"door"``, ``"pen"``, ``"hammer"`` or ``"relocate"``.
        policy_path: an mjrl policy pickle (the ``policy_path`` setting; CLI ``--policy-path``).
        shared_data: the hand_dapg folder used when ``policy_path`` is not given (see
            :func:`torchrl_mcnn.tasks.shared_data_dir`).

    Raises:
        ValueError: for a task that is not an Adroit task.
        FileNotFoundError: if the file (or, without ``policy_path``, the shared folder) is missing;
            the message names the path and the ``policy_path`` / ``--policy-path`` setting.

    Examples:
        >>> from torchrl_mcnn.data.adroit import expert_policy_path
        >>> expert_policy_path("door").name  # doctest: +SKIP
        'door-v0.pickle'
        >>> expert_policy_path("hammer", policy_path="/no/such/hammer-v0.pickle")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        FileNotFoundError: DAPG expert policy for 'hammer' not found at '/no/such/hammer-v0.pickle' ...
    """
    _expert_task(task)
    where = (
        f"The shared hand_dapg folder holds the door and pen policies only; {task}'s is "
        f"dapg/policies/{task}-v0.pickle in the public hand_dapg repository (aravindr93/hand_dapg)."
    )
    if policy_path is not None:
        path = Path(policy_path).expanduser()
        if not path.is_file():
            raise FileNotFoundError(
                f"DAPG expert policy for {task!r} not found at {str(path)!r} (the policy_path setting; CLI "
                f"--policy-path). Pass the path of an existing mjrl policy pickle. {where}"
            )
        return path
    folder = shared_data_dir(shared_data)
    path = folder / "policies" / f"{task}-v0.pickle"
    if not path.is_file():
        available = sorted(p.stem.removesuffix("-v0") for p in (folder / "policies").glob("*-v0.pickle"))
        raise FileNotFoundError(
            f"DAPG expert policy for {task!r} not found at {str(path)!r} (policies in {str(folder)!r}: "
            f"{available}). Pass the file with policy_path= (CLI: --policy-path P), or point "
            f"{SHARED_DATA_ENV_VAR} (or the `shared_data` argument) at a hand_dapg folder holding "
            f"policies/{task}-v0.pickle. {where}"
        )
    return path


def _load_expert(task: str, policy_file: Path, env: gym.Env) -> DAPGPolicy:
    """Loads the policy and checks that its input and output sizes fit ``env``."""
    policy = load_dapg_policy(policy_file)
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    if (policy.obs_dim, policy.act_dim) != (obs_dim, act_dim):
        raise ValueError(
            f"The DAPG policy {str(policy_file)!r} maps {policy.obs_dim}-d observations to {policy.act_dim}-d "
            f"actions, but {env.spec.id} ({task}) has {obs_dim}-d observations and {act_dim}-d actions: it is "
            f"not a {task} policy. Pass {task}'s policy file (policy_path / --policy-path)."
        )
    return policy


def _summary(episodes: Sequence[RolloutEpisode], spec: TaskSpec) -> dict[str, Any]:
    returns = np.array([ep.episode_return for ep in episodes])
    successes = np.array([episode_success(ep.success, spec) for ep in episodes])
    return {
        "episodes": len(episodes),
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "normalized_score": float(normalized_score(spec, returns.mean())),
        "success_rate": float(successes.mean()),
        "returns": returns.tolist(),
        "successes": successes.tolist(),
    }


def evaluate_dapg_policy(
    task: Literal["door", "pen", "hammer", "relocate"],
    *,
    episodes: int = 20,
    mode: Literal["mean", "sample"] = "mean",
    seed: int = 0,
    horizon: int | None = None,
    shared_data: str | os.PathLike | None = None,
    policy_path: str | os.PathLike | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Rolls a DAPG expert policy out and reports returns, normalized score and success rate.

    Args:
        task: ``"door"``, ``"pen"``, ``"hammer"`` or ``"relocate"``.
        episodes: number of episodes.
        mode: ``"mean"`` actions or mjrl's Gaussian ``"sample"``.
        seed: episode seeds (and noise streams) derive from it as in :func:`build_expert_dataset`.
        horizon: steps per episode; default D4RL's (pen 100; door, hammer, relocate 200).
        shared_data: the hand_dapg folder (see :func:`torchrl_mcnn.tasks.shared_data_dir`).
        policy_path: the policy file; default ``<shared_data>/policies/<task>-v0.pickle`` (see
            :func:`expert_policy_path`).
        progress: show a tqdm bar.

    Returns:
        ``{"episodes", "mean_return", "std_return", "normalized_score", "success_rate",
        "returns", "successes", "horizon", "mode", "task", "seed"}``.

    Examples:
        >>> from torchrl_mcnn.data.adroit import evaluate_dapg_policy
        >>> res = evaluate_dapg_policy("door", episodes=2, progress=False)  # doctest: +SKIP
        >>> res["success_rate"]  # doctest: +SKIP
        1.0
    """
    spec = _expert_task(task)
    horizon = int(horizon or spec.horizon)
    policy_file = expert_policy_path(task, policy_path=policy_path, shared_data=shared_data)
    env = make_adroit_env(spec.env_id, horizon)
    policy = _load_expert(task, policy_file, env)
    recorded = []
    for env_seed, rng in tqdm(_episode_seeds(seed, episodes), desc=f"{task} {mode}", disable=not progress):
        recorded.append(rollout_episode(env, _policy_actor(policy, mode, rng), horizon, seed=env_seed))
    env.close()
    out = _summary(recorded, spec)
    out.update(task=task, mode=mode, horizon=horizon, seed=seed)
    logger.info(
        "DAPG %s (%s actions, %d steps, %d episodes): return %.1f, normalized %.1f, success %.0f%%",
        task, mode, horizon, episodes, out["mean_return"], out["normalized_score"], 100 * out["success_rate"],
    )  # fmt: skip
    return out


# ----------------------------------------------------------------------------------------------
# Dataset writing helpers
# ----------------------------------------------------------------------------------------------
def _package_versions() -> dict[str, str]:
    versions = {}
    for name in _VERSIONED_PACKAGES:
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:  # pragma: no cover
            versions[name] = "unknown"
    return versions


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_new_dataset(dataset_id: str, force: bool = False) -> None:
    """Validates the id; with ``force`` deletes an existing dataset, else refuses to overwrite it."""
    path = validate_dataset_id(dataset_id)
    if not path.exists():
        return
    if force:
        delete_local_dataset(dataset_id)
        return
    raise FileExistsError(
        f"Minari dataset {dataset_id!r} already exists at {str(path)!r}. Load it with "
        f"minari.load_dataset({dataset_id!r}), rebuild it with force=True (CLI: --force), delete it with "
        f"minari.delete_dataset({dataset_id!r}), or pass another dataset_id. (MINARI_DATASETS_PATH sets the "
        f"datasets folder.)"
    )


def _shared_file(shared_data: str | os.PathLike | None, name: str) -> Path:
    folder = shared_data_dir(shared_data)
    path = folder / name
    if not path.is_file():
        raise FileNotFoundError(
            f"{name} not found at {str(path)!r}: the hand_dapg folder {str(folder)!r} is incomplete. Point "
            f"{SHARED_DATA_ENV_VAR} (or the `shared_data` argument) at the hand_dapg folder holding {name}."
        )
    return path


def _write_dataset(
    dataset_id: str,
    buffers: list[EpisodeBuffer],
    *,
    spec: TaskSpec,
    data_env: gym.Env,
    algorithm_name: str,
    description: str,
    extra_metadata: Mapping[str, Any],
) -> minari.MinariDataset:
    versions = _package_versions()
    eval_env = make_adroit_env(spec.env_id, spec.horizon)
    dataset = minari.create_dataset_from_buffers(
        dataset_id=dataset_id,
        buffer=buffers,
        env=data_env.spec,
        eval_env=eval_env.spec,
        algorithm_name=algorithm_name,
        author=AUTHOR,
        author_email="torchrl-mcnn developers (see the project repository)",
        code_permalink="torchrl_mcnn/data/adroit.py",
        ref_min_score=float(spec.ref_min_score),
        ref_max_score=float(spec.ref_max_score),
        description=description,
        requirements=[
            f"gymnasium-robotics=={versions['gymnasium-robotics']}",
            f"mujoco=={versions['mujoco']}",
        ],
    )
    eval_env.close()
    dataset.storage.update_metadata({"task": spec.name, "package_versions": versions, **extra_metadata})
    return dataset


# ----------------------------------------------------------------------------------------------
# door-human
# ----------------------------------------------------------------------------------------------
def load_door_demos(shared_data: str | os.PathLike | None = None) -> list[dict[str, Any]]:
    """The 25 human door demonstrations (``door-v0_demos.pickle``, read with an allow-list unpickler).

    Raises:
        FileNotFoundError: if the shared folder or the file is missing.

    Examples:
        >>> from torchrl_mcnn.data.adroit import load_door_demos
        >>> demos = load_door_demos()  # doctest: +SKIP
        >>> len(demos), sum(len(d["actions"]) for d in demos)  # doctest: +SKIP
        (25, 6729)
    """
    demos = load_mjrl_pickle(_shared_file(shared_data, DOOR_DEMOS_FILE))
    if not isinstance(demos, list) or not all(isinstance(d, dict) for d in demos):
        raise ValueError(f"{DOOR_DEMOS_FILE}: expected a list of dicts, got {type(demos).__name__}.")
    for i, d in enumerate(demos):
        missing = {"observations", "actions", "rewards", "init_state_dict"} - set(d)
        if missing:
            raise ValueError(f"{DOOR_DEMOS_FILE}: demo {i} lacks {sorted(missing)}.")
    return demos


def _replay_errors(replayed: np.ndarray, stored: np.ndarray) -> dict[str, float]:
    diff = np.abs(replayed[: len(stored)] - stored)
    return {
        "t0_max_abs": float(diff[0].max()),
        "t1_max_abs": float(diff[1].max()),
        "t1_mean_abs": float(diff[1].mean()),
        "t1_l2": float(np.linalg.norm(diff[1])),
        "settled_max_abs": float(diff[REPLAY_SETTLED_FROM:].max(axis=1).mean()),
        "settled_mean_abs": float(diff[REPLAY_SETTLED_FROM:].mean()),
        "settled_l2": float(np.linalg.norm(diff[REPLAY_SETTLED_FROM:], axis=1).mean()),
    }


def build_door_human_dataset(
    *,
    shared_data: str | os.PathLike | None = None,
    dataset_id: str | None = None,
    seed: int = 0,
    progress: bool = True,
    force: bool = False,
) -> minari.MinariDataset:
    """Builds the ``door-human`` Minari dataset by replaying the 25 human demos in ``AdroitHandDoor-v1``.

    Each demo is replayed open loop from its ``init_state_dict`` (``env.reset(options=...)``,
    stored as the episode's reset options) with its actions clipped to ``[-1, 1]``; the env
    provides observations, rewards, terminations, truncations and ``infos["success"]``. The
    last step of each demo is marked truncated (the recording ends). The observation error of
    the replay against the stored demo (at t=1 and averaged from t=50 on; max-abs, mean-abs and
    L2 per step, averaged over demos) is stored under the metadata key ``replay_fidelity``.

    Args:
        shared_data: the hand_dapg folder; default ``TORCHRL_MCNN_SHARED_DATA`` or ``../shared/data/hand_dapg``.
        dataset_id: Minari id; default ``TASKS["door-human"].dataset_id``.
        seed: base of the per-episode reset seeds (``seed + i``); the replay itself is deterministic.
        progress: show a tqdm bar.
        force: delete an existing dataset with the same id first (after the shared files are found;
            only a real dataset folder, with its ``data/metadata.json``, is deleted).

    Returns:
        The new :class:`minari.MinariDataset` (25 episodes, 6729 steps).

    Raises:
        ValueError: for an invalid ``dataset_id`` (see
            :func:`torchrl_mcnn.data.loading.validate_dataset_id`), checked before anything else.
        FileNotFoundError: if the shared folder or ``door-v0_demos.pickle`` is missing.
        FileExistsError: if the dataset id already exists and ``force`` is false.

    Examples:
        >>> import os, tempfile
        >>> from torchrl_mcnn.data.adroit import build_door_human_dataset
        >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()  # doctest: +SKIP
        >>> ds = build_door_human_dataset(progress=False)  # doctest: +SKIP
        >>> ds.total_episodes, ds.total_steps  # doctest: +SKIP
        (25, 6729)
    """
    spec = TASKS["door-human"]
    dataset_id = dataset_id or spec.dataset_id
    validate_dataset_id(dataset_id)
    demo_path = _shared_file(shared_data, DOOR_DEMOS_FILE)
    _check_new_dataset(dataset_id, force=force)
    start = time.perf_counter()
    demos = load_door_demos(shared_data)
    max_len = max(len(d["actions"]) for d in demos)
    env = make_adroit_env(spec.env_id, max_len)

    buffers, episodes, errors = [], [], []
    for i, demo in enumerate(tqdm(demos, desc="door-human replay", disable=not progress)):
        actions = np.asarray(demo["actions"], dtype=np.float64)
        init_state = {k: np.asarray(v, dtype=np.float64) for k, v in demo["init_state_dict"].items()}
        ep = rollout_episode(
            env,
            lambda obs, t, a=actions: a[t],
            len(actions),
            seed=seed + i,
            options={"initial_state_dict": init_state},
            truncate_last=True,
        )
        if len(ep.actions) != len(actions):
            raise RuntimeError(
                f"door demo {i}: the env ended the replay after {len(ep.actions)} of {len(actions)} steps."
            )
        errors.append(_replay_errors(ep.observations, np.asarray(demo["observations"])))
        episodes.append(ep)
        buffers.append(ep.to_buffer(i, options={"initial_state_dict": init_state}))

    fidelity = {key: float(np.mean([e[key] for e in errors])) for key in errors[0]}
    fidelity["worst_demo_settled_max_abs"] = float(max(e["settled_max_abs"] for e in errors))
    fidelity["settled_from_step"] = REPLAY_SETTLED_FROM
    shortest = min(len(d["observations"]) for d in demos)
    max_abs = np.mean(
        [
            np.abs(ep.observations[:shortest] - np.asarray(d["observations"])[:shortest]).max(axis=1)
            for ep, d in zip(episodes, demos, strict=True)
        ],
        axis=0,
    )
    fidelity["max_abs_by_step"] = {str(t): float(max_abs[t]) for t in REPLAY_REPORT_STEPS if t < shortest}
    summary = _summary(episodes, spec)
    stored_returns = np.array([np.sum(d["rewards"]) for d in demos])
    description = (
        "D4RL door-human rebuilt: the 25 human VR-glove demonstrations of hand_dapg (door-v0_demos.pickle, "
        f"sha256 {_sha256(demo_path)[:16]}...) replayed open loop in {spec.env_id} (gymnasium-robotics) from each "
        "demo's init_state_dict (reset options), actions clipped to [-1, 1] as D4RL did. Observations, rewards, "
        "terminations, truncations and infos['success'] come from the env; the last step of each demo is truncated. "
        f"Replay fidelity (|replayed - stored| observation error, averaged over demos): at t=1 max-abs "
        f"{fidelity['t1_max_abs']:.3f} / L2 {fidelity['t1_l2']:.3f}; from t={REPLAY_SETTLED_FROM} on, mean over steps of "
        f"max-abs {fidelity['settled_max_abs']:.3f}, mean-abs {fidelity['settled_mean_abs']:.4f}, L2 "
        f"{fidelity['settled_l2']:.3f}. The reset observation differs from the stored first observation (max-abs "
        f"{fidelity['t0_max_abs']:.3f}) because init_state_dict holds a zero arm pose, not the one the recording "
        "started from; the position actuators pull the arm to the demonstrated pose within about 30 steps "
        f"(max-abs {fidelity['max_abs_by_step'].get('30', float('nan')):.3f} at t=30), after which the open-loop "
        f"replay drifts slowly (max-abs {fidelity['max_abs_by_step'].get('200', float('nan')):.3f} at t=200). Success (>= {spec.success_steps} steps with the door open) "
        f"in {100 * summary['success_rate']:.0f}% of the episodes. Evaluate on {spec.env_id} with D4RL's "
        f"{spec.horizon}-step horizon (eval_env_spec) and D4RL's reference scores."
    )
    dataset = _write_dataset(
        dataset_id,
        buffers,
        spec=spec,
        data_env=env,
        algorithm_name="human-demonstrations-replay",
        description=description,
        extra_metadata={
            "seed": seed,
            "source_file": DOOR_DEMOS_FILE,
            "source_sha256": _sha256(demo_path),
            "action_clip": [-1.0, 1.0],
            "replay_fidelity": fidelity,
            "dataset_mean_return": summary["mean_return"],
            "dataset_normalized_score": summary["normalized_score"],
            "dataset_success_rate": summary["success_rate"],
            "stored_demo_mean_return": float(stored_returns.mean()),
            "build_seconds": time.perf_counter() - start,
        },
    )
    env.close()
    logger.info(
        "Built %s: %d episodes, %d steps, %.2f MB in %.1f s; replay error t1 max-abs %.3f, settled mean-abs %.4f",
        dataset_id, dataset.total_episodes, dataset.total_steps, dataset.storage.metadata.get("dataset_size", float("nan")),
        time.perf_counter() - start, fidelity["t1_max_abs"], fidelity["settled_mean_abs"],
    )  # fmt: skip
    return dataset


# ----------------------------------------------------------------------------------------------
# expert datasets
# ----------------------------------------------------------------------------------------------
def build_expert_dataset(
    task: Literal["door", "pen", "hammer", "relocate"],
    *,
    num_episodes: int = 100,
    seed: int = 0,
    shared_data: str | os.PathLike | None = None,
    policy_path: str | os.PathLike | None = None,
    dataset_id: str | None = None,
    progress: bool = True,
    force: bool = False,
) -> minari.MinariDataset:
    """Builds a ``<task>-expert`` Minari dataset by sampling the DAPG expert policy.

    Actions are sampled as mjrl's ``GaussianMLP.get_action`` did (mean plus
    ``exp(log_std) * N(0, 1)``, D4RL's expert data were sampled this way), clipped to
    ``[-1, 1]`` (what the env executes) and recorded. Episodes last D4RL's horizon
    (``TASKS[...].horizon``: pen 100; door, hammer, relocate 200) and end truncated. D4RL used 5000
    episodes; the count is ``num_episodes`` here.

    Any Adroit task is accepted; its policy file is ``policy_path`` or, by default,
    ``<shared_data>/policies/<task>-v0.pickle`` (:func:`expert_policy_path`). The shared hand_dapg
    folder holds door's and pen's; hammer's and relocate's must be provided.

    Seeding: ``np.random.SeedSequence(seed).spawn(num_episodes)`` gives each episode an env
    reset seed (stored as the episode's ``seed``) and a noise stream, so episode ``i`` depends
    only on ``(seed, i)`` and the same seed rebuilds the same data on the same software stack.

    Args:
        task: ``"door"``, ``"pen"``, ``"hammer"`` or ``"relocate"``.
        num_episodes: episodes to sample.
        seed: the dataset seed.
        shared_data: the hand_dapg folder; default ``TORCHRL_MCNN_SHARED_DATA`` or ``../shared/data/hand_dapg``.
        policy_path: the DAPG policy file (CLI ``--policy-path``); default
            ``<shared_data>/policies/<task>-v0.pickle``.
        dataset_id: Minari id; default ``TASKS["<task>-expert"].dataset_id``.
        progress: show a tqdm bar.
        force: delete an existing dataset with the same id first (after the policy file is found
            and fits the env; only a real dataset folder, with its ``data/metadata.json``, is deleted).

    Returns:
        The new :class:`minari.MinariDataset`.

    Raises:
        ValueError: for an unknown task, ``num_episodes < 1``, an invalid ``dataset_id`` (see
            :func:`torchrl_mcnn.data.loading.validate_dataset_id`), or a policy whose input/output
            sizes do not fit the task's env (another task's policy).
        FileNotFoundError: if the policy file (or, without ``policy_path``, the shared folder) is
            missing; the message names the path and the ``policy_path`` / ``--policy-path`` setting.
        FileExistsError: if the dataset id already exists and ``force`` is false.

    Examples:
        >>> import os, tempfile
        >>> from torchrl_mcnn.data.adroit import build_expert_dataset
        >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()  # doctest: +SKIP
        >>> ds = build_expert_dataset("pen", num_episodes=3, progress=False)  # doctest: +SKIP
        >>> [len(ep) for ep in ds.iterate_episodes()]  # doctest: +SKIP
        [100, 100, 100]
    """
    spec = _expert_task(task)
    if int(num_episodes) < 1:
        raise ValueError(f"num_episodes must be >= 1; got {num_episodes}.")
    dataset_id = dataset_id or spec.dataset_id
    validate_dataset_id(dataset_id)
    policy_file = expert_policy_path(task, policy_path=policy_path, shared_data=shared_data)
    # the shared layout keeps its relative name in the metadata; another file is named by its file name
    policy_path_hint = Path("policies") / policy_file.name if policy_path is None else Path(policy_file.name)
    start = time.perf_counter()
    env = make_adroit_env(spec.env_id, spec.horizon)
    policy = _load_expert(task, policy_file, env)  # before anything is deleted
    _check_new_dataset(dataset_id, force=force)

    buffers, episodes = [], []
    seeds = _episode_seeds(seed, int(num_episodes))
    for i, (env_seed, rng) in enumerate(tqdm(seeds, desc=f"{task}-expert sampling", disable=not progress)):
        ep = rollout_episode(env, _policy_actor(policy, "sample", rng), spec.horizon, seed=env_seed)
        episodes.append(ep)
        buffers.append(ep.to_buffer(i))

    summary = _summary(episodes, spec)
    description = (
        f"D4RL {task}-expert rebuilt: {num_episodes} episodes of {spec.horizon} steps (D4RL: 5000) in {spec.env_id} "
        f"(gymnasium-robotics), sampled from the DAPG expert policy {policy_path_hint} (sha256 "
        f"{_sha256(policy_file)[:16]}...) with its Gaussian "
        "noise (mean + exp(log_std) * N(0, 1), as mjrl's get_action and D4RL), actions clipped to [-1, 1] (what the "
        f"env executes). Seeded by np.random.SeedSequence({seed}).spawn(n): per-episode env reset seed and noise "
        f"stream. Mean return {summary['mean_return']:.1f}, normalized score {summary['normalized_score']:.1f}, "
        f"success (>= {spec.success_steps} goal steps) {100 * summary['success_rate']:.0f}%."
    )
    dataset = _write_dataset(
        dataset_id,
        buffers,
        spec=spec,
        data_env=env,
        algorithm_name="DAPG-expert-gaussian-sampling",
        description=description,
        extra_metadata={
            "seed": seed,
            "seeding": "np.random.SeedSequence(seed).spawn(num_episodes); child.spawn(2) -> (env seed, noise rng)",
            "source_file": str(policy_path_hint),
            "source_sha256": _sha256(policy_file),
            "action_clip": [-1.0, 1.0],
            "horizon": spec.horizon,
            "dataset_mean_return": summary["mean_return"],
            "dataset_normalized_score": summary["normalized_score"],
            "dataset_success_rate": summary["success_rate"],
            "build_seconds": time.perf_counter() - start,
        },
    )
    env.close()
    logger.info(
        "Built %s: %d episodes, %d steps, %.2f MB in %.1f s; return %.1f (normalized %.1f), success %.0f%%",
        dataset_id, dataset.total_episodes, dataset.total_steps, dataset.storage.metadata.get("dataset_size", float("nan")),
        time.perf_counter() - start, summary["mean_return"], summary["normalized_score"], 100 * summary["success_rate"],
    )  # fmt: skip
    return dataset


# ----------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------
def _main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_mcnn.data.adroit", description=__doc__.split("\n")[0]
    )
    sub = parser.add_subparsers(dest="command", required=True)
    ev = sub.add_parser("evaluate", help="roll a DAPG expert policy out")
    ev.add_argument("--task", choices=sorted(EXPERT_TASKS), required=True)
    ev.add_argument("--mode", choices=["mean", "sample"], default="mean")
    ev.add_argument("--episodes", type=int, default=20)
    ev.add_argument("--horizon", type=int, default=None)
    ev.add_argument("--seed", type=int, default=0)
    bd = sub.add_parser("build", help="build a local Minari dataset")
    bd.add_argument("dataset", choices=["door-human", *sorted(EXPERT_TASKS.values())])
    bd.add_argument("--episodes", type=int, default=100, help="expert datasets only")
    bd.add_argument("--seed", type=int, default=0)
    bd.add_argument("--dataset-id", default=None)
    bd.add_argument("--force", action="store_true", help="delete an existing dataset with the same id first")
    for p in (ev, bd):
        p.add_argument(
            "--shared-data", default=None, help=f"hand_dapg folder (default ${SHARED_DATA_ENV_VAR})"
        )
        p.add_argument("--json", default=None, help="also write the result as JSON to this file")
    for p in (ev, bd):
        p.add_argument(
            "--policy-path", default=None,
            help="DAPG policy file of the expert task (default <shared-data>/policies/<task>-v0.pickle)",
        )  # fmt: skip
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

    if args.command == "evaluate":
        result = evaluate_dapg_policy(
            args.task, episodes=args.episodes, mode=args.mode, seed=args.seed, horizon=args.horizon,
            shared_data=args.shared_data, policy_path=args.policy_path,
        )  # fmt: skip
    else:
        start = time.perf_counter()
        if args.dataset == "door-human":
            if args.policy_path is not None:
                raise SystemExit("--policy-path applies to the expert datasets, not door-human.")
            ds = build_door_human_dataset(
                shared_data=args.shared_data, dataset_id=args.dataset_id, seed=args.seed, force=args.force
            )
        else:
            ds = build_expert_dataset(
                args.dataset.split("-")[0], num_episodes=args.episodes, seed=args.seed,
                shared_data=args.shared_data, policy_path=args.policy_path, dataset_id=args.dataset_id,
                force=args.force,
            )  # fmt: skip
        meta = ds.storage.metadata
        result = {
            "dataset_id": meta["dataset_id"],
            "path": str(Path(minari.storage.get_dataset_path(meta["dataset_id"]))),
            "total_episodes": ds.total_episodes,
            "total_steps": ds.total_steps,
            "dataset_size_mb": meta.get("dataset_size"),
            "wall_seconds": time.perf_counter() - start,
            **{
                k: meta[k]
                for k in ("dataset_mean_return", "dataset_normalized_score", "dataset_success_rate")
            },
        }
        if "replay_fidelity" in meta:
            result["replay_fidelity"] = meta["replay_fidelity"]
    summary = {k: v for k, v in result.items() if k not in ("returns", "successes")}
    logger.info("result: %s", json.dumps(summary, default=float))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2, default=float))
    return result


if __name__ == "__main__":
    _main()
