"""PointMaze datasets built the way D4RL (maze2d) and Minari (``D4RL/pointmaze/*``) built theirs.

A single long stream is collected in ``PointMaze_<Size>-v3`` with ``continuing_task=True`` and
``reset_target=True``: each time the point reaches its goal (``info["success"]``) the env draws a
new goal and the stream is cut into a new episode (the last step of each episode has
``truncations=True``, ``terminations`` are always ``False``, as in Minari's datasets). Actions come
from :class:`PointMazePlanner` (a breadth-first-search shortest path over maze cells followed by a
PD controller ``a = 10 * (waypoint - pos) - 1 * vel``, moving to the next waypoint within 0.1),
plus Gaussian noise ``sigma=0.5``, clipped to ``[-1, 1]``.

Evaluation uses the Minari evaluation maps: a single goal cell ("g") and resets anywhere else,
``continuing_task=True, reset_target=False`` and the D4RL horizon from :mod:`torchrl_mcnn.tasks`
(UMaze 300, Medium 600, Large 800). The reward is sparse (1 per step within 0.45 of the goal), so
the return counts the steps spent at the goal. ``ref_min_score`` is the mean return of a uniform
random policy, ``ref_max_score`` that of the **noiseless** planner (as Minari's ``expert_policy``
and D4RL's maze2d experts), both measured in the evaluation env at build time.

Differences from Minari's script, on purpose: the planner is BFS rather than Q-iteration (both
give shortest cell paths), it replans when the noise pushes the point off its path, and the
first observation of each episode carries the *new* goal (the env's ``step`` returns the old
goal on the success step and only updates it internally), so every action in an episode is
conditioned on the goal that episode goes to.

Examples:
    >>> import os, tempfile
    >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
    >>> from torchrl_mcnn.data.pointmaze import build_pointmaze_dataset
    >>> ds = build_pointmaze_dataset("umaze", total_steps=500, eval_episodes=1, progress=False)
    >>> ds.total_steps
    500
    >>> sorted(ds.storage.metadata)[:3]
    ['action_space', 'algorithm_name', 'author']
"""

from __future__ import annotations

import copy
import logging
import time
from collections import deque
from collections.abc import Mapping
from typing import Literal

import gymnasium as gym
import numpy as np

__all__ = [
    "PointMazePlanner",
    "build_pointmaze_dataset",
    "make_pointmaze_env",
    "make_pointmaze_eval_env",
    "evaluate_policy",
    "EVAL_MAZE_MAPS",
    "ACTION_NOISE",
]

from torchrl_mcnn.tasks import POINTMAZE_EVAL_MAPS  # noqa: E402

logger = logging.getLogger(__name__)

MazeSize = Literal["umaze", "medium", "large"]

#: Standard deviation of the Gaussian action noise used for the data (D4RL / Minari value).
ACTION_NOISE = 0.5
#: Distance within which the planner moves on to its next waypoint.
WAYPOINT_RADIUS = 0.1
#: PD gains of the waypoint controller.
KP, KD = 10.0, 1.0

#: Minari's single-goal evaluation maps (the goal cell is "g"); they live in the task registry.
EVAL_MAZE_MAPS = POINTMAZE_EVAL_MAPS


def _task(size: str):
    from torchrl_mcnn.tasks import get_task

    if size not in EVAL_MAZE_MAPS:
        raise ValueError(f"Unknown PointMaze size {size!r}; expected one of {sorted(EVAL_MAZE_MAPS)}.")
    return get_task(f"pointmaze-{size}")


def _register() -> None:
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


def make_pointmaze_env(size: MazeSize, *, max_episode_steps: int = 1_000_000) -> gym.Env:
    """The data-collection env: random goals, ``continuing_task=True, reset_target=True``.

    Examples:
        >>> env = make_pointmaze_env("umaze", max_episode_steps=10)
        >>> env.spec.kwargs["reset_target"]
        True
    """
    _register()
    task = _task(size)
    return gym.make(task.env_id, continuing_task=True, reset_target=True, max_episode_steps=max_episode_steps)


def make_pointmaze_eval_env(size: MazeSize, *, max_episode_steps: int | None = None) -> gym.Env:
    """The evaluation env: Minari's single-goal map, ``continuing_task=True, reset_target=False``.

    Args:
        size: ``"umaze"``, ``"medium"`` or ``"large"``.
        max_episode_steps: the horizon; defaults to the task's D4RL horizon (300/600/800).

    Examples:
        >>> env = make_pointmaze_eval_env("umaze")
        >>> env.spec.max_episode_steps, env.spec.kwargs["reset_target"]
        (300, False)
    """
    _register()
    task = _task(size)
    return gym.make(
        task.env_id,
        maze_map=copy.deepcopy(EVAL_MAZE_MAPS[size]),
        continuing_task=True,
        reset_target=False,
        max_episode_steps=max_episode_steps or task.horizon,
    )


class PointMazePlanner:
    """Shortest-path (BFS) waypoint planner with a PD controller for PointMaze.

    The maze cells are a 4-connected grid (walls are ``1`` in ``maze.maze_map``). For a goal the
    planner finds the shortest cell path from the point's cell, takes the centres of the following
    cells as waypoints (the last one is the goal itself) and outputs
    ``clip(10 * (waypoint - pos) - 1 * vel, -1, 1)``, moving on once within 0.1 of a waypoint. It
    replans when the goal changes or when the point leaves the cells of its path.

    Args:
        maze: the env's ``env.unwrapped.maze`` (a ``gymnasium_robotics`` ``Maze``).

    Examples:
        >>> env = make_pointmaze_eval_env("umaze")
        >>> planner = PointMazePlanner(env.unwrapped.maze)
        >>> obs, _ = env.reset(seed=0)
        >>> action = planner(obs)
        >>> action.shape, bool(np.all(np.abs(action) <= 1))
        ((2,), True)
    """

    def __init__(self, maze) -> None:
        self.maze = maze
        self._free = np.array([[cell != 1 for cell in row] for row in maze.maze_map], dtype=bool)
        self.reset()

    def reset(self) -> None:
        """Forgets the current plan (call at each env reset)."""
        self._goal: np.ndarray | None = None
        self._waypoints: list[np.ndarray] = []
        self._cells: list[tuple[int, int]] = []
        self._idx = 0

    def _cell(self, xy: np.ndarray) -> tuple[int, int]:
        i, j = (int(v) for v in self.maze.cell_xy_to_rowcol(xy))
        i = min(max(i, 0), self._free.shape[0] - 1)
        j = min(max(j, 0), self._free.shape[1] - 1)
        if not self._free[i, j]:  # numerically on a wall boundary: use the nearest free cell
            free = np.argwhere(self._free)
            centres = np.stack([self.maze.cell_rowcol_to_xy(c) for c in free])
            i, j = (int(v) for v in free[np.argmin(np.linalg.norm(centres - xy, axis=-1))])
        return i, j

    def shortest_path(self, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
        """BFS shortest path of cells from ``start`` to ``goal`` (both included).

        Raises:
            ValueError: if the goal cell cannot be reached from the start cell.
        """
        parent: dict[tuple[int, int], tuple[int, int] | None] = {start: None}
        queue = deque([start])
        while queue:
            cell = queue.popleft()
            if cell == goal:
                break
            i, j = cell
            for nxt in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)):
                if (
                    0 <= nxt[0] < self._free.shape[0]
                    and 0 <= nxt[1] < self._free.shape[1]
                    and self._free[nxt]
                    and nxt not in parent
                ):
                    parent[nxt] = cell
                    queue.append(nxt)
        if goal not in parent:
            raise ValueError(f"PointMazePlanner: goal cell {goal} is not reachable from cell {start}.")
        path = [goal]
        while parent[path[-1]] is not None:
            path.append(parent[path[-1]])
        return path[::-1]

    def _plan(self, pos: np.ndarray, goal: np.ndarray) -> None:
        start = self._cell(pos)
        path = self.shortest_path(start, self._cell(goal))
        self._cells = path  # path[0] is the start cell, waypoints follow it
        self._waypoints = [
            np.asarray(self.maze.cell_rowcol_to_xy(np.array(c)), dtype=np.float64) for c in path[1:]
        ]
        self._waypoints.append(np.asarray(goal, dtype=np.float64).copy())
        if len(path) > 1:  # the last cell's centre is replaced by the goal itself
            self._waypoints.pop(-2)
        self._idx = 0
        self._goal = np.asarray(goal, dtype=np.float64).copy()

    def __call__(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """The action for a PointMaze dict observation (``observation`` = pos(2), vel(2))."""
        state = np.asarray(obs["observation"], dtype=np.float64)
        pos, vel = state[:2], state[2:4]
        goal = np.asarray(obs["desired_goal"], dtype=np.float64)
        if self._goal is None or not np.array_equal(goal, self._goal):
            self._plan(pos, goal)
        else:
            cell = self._cell(pos)
            # On the path means in the cell left last or the cell of the current waypoint.
            if cell not in self._cells[self._idx : self._idx + 2]:
                self._plan(pos, goal)
        while (
            self._idx < len(self._waypoints) - 1
            and np.linalg.norm(self._waypoints[self._idx] - pos) <= WAYPOINT_RADIUS
        ):
            self._idx += 1
        action = KP * (self._waypoints[self._idx] - pos) - KD * vel
        return np.clip(action, -1.0, 1.0)


def evaluate_policy(
    env: gym.Env,
    policy,
    num_episodes: int,
    *,
    seed: int = 0,
    reset_fn=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Returns ``(returns, successes)`` of ``policy`` over ``num_episodes`` episodes.

    ``successes[i]`` is whether ``info["success"]`` was true at least once in episode ``i``.

    Args:
        env: a (time-limited) gymnasium env.
        policy: a callable ``obs -> action``.
        num_episodes: number of episodes.
        seed: the first reset is seeded with it (later resets continue the env's RNG).
        reset_fn: called before each episode (e.g. ``planner.reset``).

    Examples:
        >>> env = make_pointmaze_eval_env("umaze", max_episode_steps=20)
        >>> returns, successes = evaluate_policy(env, lambda obs: np.zeros(2), 2)
        >>> returns.shape
        (2,)
    """
    returns, successes = np.zeros(num_episodes), np.zeros(num_episodes, dtype=bool)
    for ep in range(num_episodes):
        obs, info = env.reset(seed=seed if ep == 0 else None)
        if reset_fn is not None:
            reset_fn()
        done = False
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            returns[ep] += float(reward)
            successes[ep] |= bool(info.get("success", False))
            done = terminated or truncated
    return returns, successes


def _reference_scores(size: MazeSize, episodes: int, seed: int) -> dict[str, float]:
    env = make_pointmaze_eval_env(size)
    env.action_space.seed(seed)
    rand_ret, rand_succ = evaluate_policy(env, lambda obs: env.action_space.sample(), episodes, seed=seed)
    planner = PointMazePlanner(env.unwrapped.maze)
    plan_ret, plan_succ = evaluate_policy(env, planner, episodes, seed=seed + 1, reset_fn=planner.reset)
    env.close()
    return {
        "ref_min_score": float(rand_ret.mean()),
        "ref_max_score": float(plan_ret.mean()),
        "random_success_rate": float(rand_succ.mean()),
        "planner_success_rate": float(plan_succ.mean()),
    }


def _collect_stream(size: MazeSize, total_steps: int, seed: int, progress: bool):
    """Runs the noisy planner for ``total_steps`` steps; returns the per-episode buffers."""
    from minari.data_collector import EpisodeBuffer
    from tqdm.auto import tqdm

    env = make_pointmaze_env(size, max_episode_steps=total_steps)
    base = env.unwrapped  # no TimeLimit/checker wrappers in the loop: 3x faster, same dynamics
    rng = np.random.default_rng(seed)
    planner = PointMazePlanner(base.maze)
    obs, info = env.reset(seed=seed)

    keys = sorted(obs)
    n = total_steps
    obs_buf = {k: np.empty((n + 1, *obs[k].shape), dtype=np.float64) for k in keys}
    start_obs: list[dict[str, np.ndarray]] = [{k: obs[k].copy() for k in keys}]
    actions = np.empty((n, 2), dtype=np.float32)
    rewards = np.empty(n, dtype=np.float64)
    success = np.empty(n, dtype=bool)
    ends: list[int] = []
    for k in keys:
        obs_buf[k][0] = obs[k]
    cur = obs
    for t in tqdm(range(n), desc=f"pointmaze-{size}", disable=not progress, mininterval=1.0):
        action = planner(cur) + ACTION_NOISE * rng.standard_normal(2)
        action = np.clip(action, -1.0, 1.0).astype(np.float32)
        nxt, reward, _, _, info = base.step(action)
        actions[t], rewards[t], success[t] = action, reward, info["success"]
        for k in keys:
            obs_buf[k][t + 1] = nxt[k]
        cur = nxt
        if info["success"]:
            ends.append(t)
            # The env has drawn a new goal inside step(); the next episode starts from the same
            # state with that goal.
            cur = {k: np.array(nxt[k], copy=True) for k in keys}
            cur["desired_goal"] = np.array(base.goal, dtype=np.float64, copy=True)
            start_obs.append(cur)
    env.close()
    if not ends or ends[-1] != n - 1:
        ends.append(n - 1)  # the stream's last, unfinished episode
        start_obs = start_obs[: len(ends)]

    buffers = []
    begin = 0
    for ep, end in enumerate(ends):
        length = end - begin + 1
        observations = {k: obs_buf[k][begin : end + 2].copy() for k in keys}
        for k in keys:
            observations[k][0] = start_obs[ep][k]
        truncations = np.zeros(length, dtype=bool)
        truncations[-1] = True
        ep_success = np.concatenate([[False], success[begin : end + 1]])
        buffers.append(
            EpisodeBuffer(
                id=ep,
                seed=seed if ep == 0 else None,
                observations=observations,
                actions=actions[begin : end + 1].copy(),
                rewards=rewards[begin : end + 1].copy(),
                terminations=np.zeros(length, dtype=bool),
                truncations=truncations,
                infos={"success": ep_success},
            )
        )
        begin = end + 1
    return env, buffers, int(success.sum())


def build_pointmaze_dataset(
    size: MazeSize,
    *,
    total_steps: int = 1_000_000,
    seed: int = 0,
    dataset_id: str | None = None,
    eval_episodes: int = 100,
    progress: bool = True,
    force: bool = False,
):
    """Builds a local Minari PointMaze dataset (see the module docstring for the recipe).

    The dataset is written under ``MINARI_DATASETS_PATH`` (default ``~/.minari/datasets``) and is
    fully determined by ``(size, total_steps, seed)``.

    Args:
        size: ``"umaze"``, ``"medium"`` or ``"large"``.
        total_steps: number of transitions in the dataset.
        seed: seeds the env (goals, resets) and the action noise.
        dataset_id: defaults to ``TASKS[f"pointmaze-{size}"].dataset_id`` (e.g. ``"mcnn/pointmaze/umaze-v0"``).
        eval_episodes: episodes of the evaluation env used for ``ref_min_score`` (random policy) and
            ``ref_max_score`` (noiseless planner).
        progress: show a tqdm progress bar.
        force: delete an existing dataset with the same id first (only a real dataset folder, with
            its ``data/metadata.json``, is deleted).

    Returns:
        the :class:`minari.MinariDataset`.

    Raises:
        ValueError: for an unknown size, ``total_steps < 1``, ``eval_episodes < 1``, an invalid
            ``dataset_id`` (see :func:`torchrl_mcnn.data.loading.validate_dataset_id`; checked before
            any data is collected), if the dataset exists and ``force`` is false, or if ``force`` would
            delete a folder that is not a Minari dataset.

    Examples:
        >>> import os, tempfile
        >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
        >>> ds = build_pointmaze_dataset("umaze", total_steps=300, eval_episodes=1, progress=False)
        >>> ds.spec.dataset_id, ds.total_steps
        ('mcnn/pointmaze/umaze-v0', 300)
    """
    import minari

    from torchrl_mcnn.data.loading import delete_local_dataset, validate_dataset_id

    task = _task(size)
    if total_steps < 1:
        raise ValueError(f"total_steps must be >= 1, got {total_steps}.")
    if eval_episodes < 1:
        raise ValueError(f"eval_episodes must be >= 1, got {eval_episodes}.")
    dataset_id = dataset_id or task.dataset_id
    path = validate_dataset_id(dataset_id)  # before anything is collected, written or deleted
    if path.exists():
        if not force:
            raise ValueError(
                f"Dataset {dataset_id!r} already exists at {str(path)!r}. Load it with "
                f"torchrl_mcnn.data.load_minari_tensordict({dataset_id!r}), or rebuild with force=True "
                f"(CLI: --force)."
            )
        delete_local_dataset(dataset_id)

    t0 = time.perf_counter()
    logger.info("Collecting %d steps in %s (seed %d)", total_steps, task.env_id, seed)
    env, buffers, n_success = _collect_stream(size, total_steps, seed, progress)
    t_collect = time.perf_counter() - t0
    logger.info("Collected %d episodes (%d goals reached) in %.1fs", len(buffers), n_success, t_collect)

    scores = _reference_scores(size, eval_episodes, seed)
    logger.info(
        "Reference scores over %d eval episodes: random %.2f, planner %.2f (planner success %.2f)",
        eval_episodes,
        scores["ref_min_score"],
        scores["ref_max_score"],
        scores["planner_success_rate"],
    )
    eval_env = make_pointmaze_eval_env(size)
    description = (
        f"PointMaze {size} ({task.env_id}), {total_steps} steps, seed {seed}, built by torchrl_mcnn.data.pointmaze. "
        f"One stream with continuing_task=True, reset_target=True (random goals), cut into an episode at each "
        f"goal success (truncations=True on the last step; terminations always False). Actions: BFS shortest "
        f"cell path, PD controller a = {KP:g}*(waypoint - pos) - {KD:g}*vel, next waypoint within "
        f"{WAYPOINT_RADIUS:g}, Gaussian noise sigma={ACTION_NOISE:g}, clipped to [-1, 1]. The first observation of "
        f"each episode carries the new goal. Sparse reward. Evaluation env: Minari's single-goal map, "
        f"continuing_task=True, reset_target=False, horizon {task.horizon}. ref_min_score: uniform random policy; "
        f"ref_max_score: the noiseless planner; each the mean return over {eval_episodes} evaluation episodes "
        f"(planner success rate {scores['planner_success_rate']:.3f}, random {scores['random_success_rate']:.3f})."
    )
    import gymnasium_robotics
    import mujoco

    dataset = minari.create_dataset_from_buffers(
        dataset_id=dataset_id,
        buffer=buffers,
        env=env.spec,
        eval_env=eval_env.spec,
        algorithm_name="BFS waypoint planner + PD controller, Gaussian action noise 0.5",
        author="torchrl-mcnn",
        author_email="torchrl-mcnn@users.noreply.github.com",
        code_permalink="torchrl_mcnn/data/pointmaze.py",
        action_space=env.action_space,
        observation_space=env.observation_space,
        ref_min_score=scores["ref_min_score"],
        ref_max_score=scores["ref_max_score"],
        num_episodes_average_score=eval_episodes,
        description=description,
        requirements=[
            f"gymnasium-robotics=={gymnasium_robotics.__version__}",
            f"mujoco=={mujoco.__version__}",
        ],
    )
    eval_env.close()
    dataset.storage.update_metadata(
        {
            "planner_success_rate": scores["planner_success_rate"],
            "random_success_rate": scores["random_success_rate"],
            "build_seed": seed,
        }
    )
    logger.info(
        "Wrote %s (%d episodes) in %.1fs", dataset_id, dataset.total_episodes, time.perf_counter() - t0
    )
    return dataset
