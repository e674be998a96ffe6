"""Evaluation environments: TorchRL ``GymEnv`` set up the way the datasets were recorded.

:func:`make_env` builds a :class:`~torchrl.envs.TransformedEnv` around
``gymnasium.make(task.env_id, **task.env_kwargs)`` (torchrl's ``GymWrapper``) with:

* gymnasium's ``FlattenObservation`` wrapper for dict observations (PointMaze's ``achieved_goal``,
  ``desired_goal`` and ``observation``): the entries are concatenated, in the sorted-key order of
  :func:`torchrl_mcnn.data.flatten.obs_key_order` (gymnasium's ``Dict`` spaces sort their keys), into
  one ``"observation"``. This is the layout the dataset loader uses, so a policy trained on the
  dataset reads the same numbers here.
* :class:`~torchrl.envs.transforms.DoubleToFloat` for float64 observations (Adroit, and the flat dicts).
* :class:`~torchrl.envs.transforms.StepCounter` with ``max_steps=task.horizon``: episodes are truncated
  at D4RL's horizon (pen 100 steps although gymnasium-robotics registers ``AdroitHandPen-v1`` with
  200; door, hammer and relocate 200; PointMaze as in :mod:`torchrl_mcnn.tasks`). The gymnasium
  ``TimeLimit`` is set to the same horizon.
* the per-step success flag from the env's ``info`` dict, written as a boolean ``"success"`` entry of
  shape ``(1,)`` (:data:`SUCCESS_KEY`). gymnasium-robotics' Adroit envs report D4RL's
  ``goal_achieved`` under the info key ``"success"``; PointMaze reports whether the ball is within
  0.45 of the goal under the same key.
* for Franka Kitchen (any ``FrankaKitchen-v1`` env), :class:`SubtaskInfoReader` instead: the number of
  distinct sub-tasks completed so far in the episode (``len(info["episode_task_completions"])``) as an
  int64 ``"subtasks_completed"`` entry (:data:`SUBTASKS_KEY`), and ``"success"`` set once all of the
  env's ``tasks_to_complete`` are done. Its dict observation (``achieved_goal`` and ``desired_goal``,
  each a dict over the sub-tasks, and the 59-d ``observation``) is flattened like PointMaze's, in the
  order Minari's stored dicts are flattened by the dataset loader.

Examples:
    >>> from torchrl.envs.utils import check_env_specs
    >>> from torchrl_mcnn.envs.factory import make_env
    >>> env = make_env("pointmaze-umaze", seed=0)
    >>> env.observation_spec["observation"].shape
    torch.Size([8])
    >>> check_env_specs(env)
    >>> td = env.rollout(5)
    >>> td["next", "success"].shape, td["next", "step_count"][-1].item()
    (torch.Size([5, 1]), 5)
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import DoubleToFloat, StepCounter, Transform, TransformedEnv
from torchrl.envs.gym_like import BaseInfoDictReader
from torchrl.envs.libs.gym import GymWrapper

from torchrl_mcnn.tasks import TaskSpec, get_task

__all__ = [
    "make_env",
    "FlattenObservation",
    "SuccessInfoReader",
    "SubtaskInfoReader",
    "SUCCESS_KEY",
    "SUBTASKS_KEY",
    "resolve_task",
    "use_headless_gl",
]

logger = logging.getLogger(__name__)

#: The key under which the per-step success flag is written (``("next", SUCCESS_KEY)`` in rollouts).
SUCCESS_KEY = "success"
#: The key under which Franka Kitchen's count of completed sub-tasks is written (``("next", SUBTASKS_KEY)``).
SUBTASKS_KEY = "subtasks_completed"


def use_headless_gl(backend: str = "egl") -> str:
    """Selects a headless OpenGL backend for MuJoCo unless ``MUJOCO_GL`` is already set.

    MuJoCo and gymnasium's renderer read ``MUJOCO_GL`` when they are first imported/first render,
    so this only takes effect if it runs before that (set ``MUJOCO_GL=egl`` in the shell to be
    sure). Returns the value in effect.

    Examples:
        >>> use_headless_gl() in ("egl", "osmesa", "glfw")
        True
    """
    return os.environ.setdefault("MUJOCO_GL", backend)


def _register_gym_envs() -> None:
    """Imports gymnasium-robotics, which registers the Adroit and PointMaze ids with gymnasium."""
    import gymnasium
    import gymnasium_robotics

    gymnasium.register_envs(gymnasium_robotics)


def resolve_task(task: str | TaskSpec) -> TaskSpec:
    """Returns ``task`` as a :class:`~torchrl_mcnn.tasks.TaskSpec` (a name is looked up).

    Raises:
        ValueError: for an unknown task name; the message lists the known tasks.
        TypeError: for anything that is neither a name nor a ``TaskSpec``.
    """
    if isinstance(task, TaskSpec):
        return task
    if isinstance(task, str):
        return get_task(task)
    raise TypeError(f"task must be a task name or a TaskSpec, got {type(task).__name__}.")


def _leaf_keys(spec: Composite, prefix: tuple[str, ...] = ()) -> list[NestedKey]:
    """Leaves of ``spec`` depth-first, each level in :func:`obs_key_order` (the dataset's order)."""
    # Imported here, not at module level: ``torchrl_mcnn.data`` may import this module.
    from torchrl_mcnn.data.flatten import obs_key_order

    keys: list[NestedKey] = []
    for key in obs_key_order(spec.keys()):
        sub = spec[key]
        if isinstance(sub, Composite):
            keys.extend(_leaf_keys(sub, prefix + (key,)))
        else:
            keys.append(prefix + (key,) if prefix else key)
    return keys


class FlattenObservation(Transform):
    """Concatenates several observation entries of a TensorDict into one float32 vector.

    :func:`make_env` flattens with gymnasium's ``FlattenObservation`` wrapper; this transform is for
    TensorDicts (offline batches, other envs). Kept because gymnasium's wraps a gym env, not a
    TensorDict, and torchrl's ``CatTensors`` neither flattens multi-dimensional entries, casts to
    float32, keeps the bounds in the spec nor names a missing key.

    Each entry is flattened over its non-batch dimensions (C order) and the pieces are
    concatenated in the order of ``in_keys``. Use :meth:`from_spec` to get the dataset's order
    (sorted keys, nested dicts depth-first, as :func:`torchrl_mcnn.data.flatten.flatten_obs_dict`).
    The input entries are removed (``del_keys=True``); the output key may be one of the inputs
    (PointMaze's 4-d ``"observation"`` becomes the 8-d flat ``"observation"``).

    Works inside an env (``_call``/``_reset``) and offline on batches (``forward``): the batch
    dimensions are the tensordict's ``batch_size``.

    Args:
        in_keys: the entries to concatenate, in order.
        out_key: where the flat vector is written. Defaults to ``"observation"``.
        del_keys: remove the input entries (other than ``out_key``). Defaults to ``True``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = FlattenObservation(["achieved_goal", "desired_goal", "observation"])
        >>> td = TensorDict(
        ...     observation=torch.arange(4.0, dtype=torch.float64),
        ...     desired_goal=torch.tensor([8.0, 9.0], dtype=torch.float64),
        ...     achieved_goal=torch.tensor([6.0, 7.0], dtype=torch.float64),
        ... )
        >>> out = t(td)
        >>> out["observation"].tolist(), out["observation"].dtype, sorted(out.keys())
        ([6.0, 7.0, 8.0, 9.0, 0.0, 1.0, 2.0, 3.0], torch.float32, ['observation'])
    """

    def __init__(
        self, in_keys: Sequence[NestedKey], out_key: NestedKey = "observation", del_keys: bool = True
    ):
        if len(in_keys) == 0:
            raise ValueError("FlattenObservation needs at least one input key.")
        super().__init__(in_keys=list(in_keys), out_keys=[out_key])
        self.del_keys = del_keys

    @classmethod
    def from_spec(
        cls, observation_spec: Composite, out_key: NestedKey = "observation", del_keys: bool = True
    ) -> FlattenObservation:
        """Builds the transform over every leaf of ``observation_spec`` in the dataset's key order.

        Examples:
            >>> from torchrl.data import Composite, Unbounded
            >>> spec = Composite(observation=Unbounded(4), desired_goal=Unbounded(2), achieved_goal=Unbounded(2))
            >>> FlattenObservation.from_spec(spec).in_keys
            ['achieved_goal', 'desired_goal', 'observation']
        """
        return cls(_leaf_keys(observation_spec), out_key=out_key, del_keys=del_keys)

    @property
    def _keys_to_delete(self) -> list[NestedKey]:
        out = self.out_keys[0]
        return [k for k in self.in_keys if k != out] if self.del_keys else []

    def _flatten(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        parts = []
        for key in self.in_keys:
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(
                    f"FlattenObservation expected the entry {key!r}; the tensordict has "
                    f"{sorted(map(str, tensordict.keys(True, True)))}."
                )
            parts.append(value.reshape(*batch, -1).to(torch.float32))
        tensordict.set(self.out_keys[0], torch.cat(parts, dim=-1))
        for key in self._keys_to_delete:
            del tensordict[key]
            # drop parents left empty by a nested key
            if isinstance(key, tuple) and len(key) > 1:
                parent = key[:-1]
                if parent in tensordict.keys(True) and tensordict.get(parent).is_empty():
                    del tensordict[parent]
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._flatten(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._flatten(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._flatten(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        missing = [k for k in self.in_keys if k not in observation_spec.keys(True, True)]
        if missing:
            raise KeyError(
                f"FlattenObservation: keys {missing} are not in the observation spec "
                f"(it has {sorted(map(str, observation_spec.keys(True, True)))})."
            )
        specs = [observation_spec[k] for k in self.in_keys]
        size = sum(max(1, s.shape.numel()) for s in specs)
        device = specs[0].device
        if all(isinstance(s, Bounded) for s in specs):
            low = torch.cat([s.space.low.reshape(-1) for s in specs]).to(torch.float32)
            high = torch.cat([s.space.high.reshape(-1) for s in specs]).to(torch.float32)
            out_spec: TensorSpec = Bounded(
                low=low, high=high, shape=(size,), dtype=torch.float32, device=device
            )
        else:
            out_spec = Unbounded(shape=(size,), dtype=torch.float32, device=device)
        for key in self._keys_to_delete:
            del observation_spec[key]
            if isinstance(key, tuple) and len(key) > 1:
                parent = observation_spec.get(key[:-1], None)
                if isinstance(parent, Composite) and len(parent.keys()) == 0:
                    del observation_spec[key[:-1]]
        observation_spec[self.out_keys[0]] = out_spec
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(in_keys={self.in_keys}, out_key={self.out_keys[0]!r})"


class SuccessInfoReader(BaseInfoDictReader):
    """Reads boolean flags from a gymnasium ``info`` dict into ``(1,)``-shaped bool entries.

    A flag missing from the ``info`` dict (gymnasium-robotics' Adroit ``reset`` returns ``{}``)
    is written as ``False``. Python bools, numpy bools and numbers are accepted.

    Args:
        keys: the info keys to read. Defaults to ``("success",)``.

    Examples:
        >>> from tensordict import TensorDict
        >>> reader = SuccessInfoReader()
        >>> reader({"success": True}, TensorDict())["success"]
        tensor([True])
        >>> reader({}, TensorDict())["success"]
        tensor([False])
    """

    def __init__(self, keys: Sequence[str] = (SUCCESS_KEY,)):
        self.keys = list(keys)
        self._info_spec = Composite(
            {k: Categorical(n=2, shape=(1,), dtype=torch.bool) for k in self.keys}, shape=()
        )

    def __call__(self, info_dict: dict, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.keys:
            value = bool(info_dict.get(key, False)) if isinstance(info_dict, dict) else False
            tensordict.set(key, torch.tensor([value], dtype=torch.bool, device=tensordict.device))
        return tensordict

    def reset(self) -> None:
        """Stateless: nothing to reset."""

    @property
    def info_spec(self) -> Composite:
        return self._info_spec


class SubtaskInfoReader(BaseInfoDictReader):
    """Reads Franka Kitchen's sub-task progress from the ``info`` dict.

    gymnasium-robotics' ``FrankaKitchen-v1`` reports ``info["episode_task_completions"]`` (the
    sub-tasks completed so far this episode) and ``info["tasks_to_complete"]`` (those left, or all of
    them when ``remove_task_when_completed=False``). This reader writes:

    * ``"subtasks_completed"`` (:data:`SUBTASKS_KEY`): int64, shape ``(1,)``, the number of distinct
      sub-tasks completed so far (0 at reset);
    * ``"success"`` (:data:`SUCCESS_KEY`): bool, shape ``(1,)``, true once every sub-task of the episode
      (the union of both lists) is completed.

    A missing key counts as an empty list, so a reset ``info`` without them reads 0 and ``False``.

    Examples:
        >>> from tensordict import TensorDict
        >>> reader = SubtaskInfoReader()
        >>> td = reader({"episode_task_completions": ["microwave"], "tasks_to_complete": ["kettle"]}, TensorDict())
        >>> td["subtasks_completed"], td["success"]
        (tensor([1]), tensor([False]))
        >>> td = reader({"episode_task_completions": ["microwave", "kettle"], "tasks_to_complete": []}, TensorDict())
        >>> td["subtasks_completed"], td["success"]
        (tensor([2]), tensor([True]))
    """

    def __init__(self):
        self._info_spec = Composite(
            {
                SUBTASKS_KEY: Unbounded(shape=(1,), dtype=torch.int64),
                SUCCESS_KEY: Categorical(n=2, shape=(1,), dtype=torch.bool),
            },
            shape=(),
        )

    def __call__(self, info_dict: dict, tensordict: TensorDictBase) -> TensorDictBase:
        info = info_dict if isinstance(info_dict, dict) else {}
        done = set(info.get("episode_task_completions", ()) or ())
        remaining = set(info.get("tasks_to_complete", ()) or ())
        total = len(done | remaining)
        device = tensordict.device
        tensordict.set(SUBTASKS_KEY, torch.tensor([len(done)], dtype=torch.int64, device=device))
        tensordict.set(SUCCESS_KEY, torch.tensor([0 < total == len(done)], dtype=torch.bool, device=device))
        return tensordict

    def reset(self) -> None:
        """Stateless: nothing to reset."""

    @property
    def info_spec(self) -> Composite:
        return self._info_spec


def _is_kitchen(gym_env) -> bool:
    """Whether ``gym_env`` wraps gymnasium-robotics' Franka Kitchen env (whatever the TaskSpec says)."""
    try:
        from gymnasium_robotics.envs.franka_kitchen import KitchenEnv
    except ImportError:  # pragma: no cover - gymnasium-robotics is a dependency
        return False
    return isinstance(getattr(gym_env, "unwrapped", None), KitchenEnv)


def make_env(
    task: str | TaskSpec,
    *,
    seed: int | None = None,
    device: torch.device | str = "cpu",
    from_pixels: bool = False,
    render_mode: str | None = None,
    **overrides,
) -> TransformedEnv:
    """Builds the evaluation env for ``task``.

    Args:
        task: a task name (see :data:`torchrl_mcnn.tasks.TASKS`) or a :class:`TaskSpec`.
        seed: if given, the env is seeded (``env.set_seed(seed)``); the next reset uses it.
        device: the env's device.
        from_pixels: also write rendered frames under ``"pixels"`` (``(H, W, 3)`` uint8). Set
            ``MUJOCO_GL=egl`` before mujoco is first imported to render headless.
        render_mode: gymnasium render mode (``"rgb_array"`` is implied by ``from_pixels``).
        **overrides: keyword arguments for ``gymnasium.make`` that override ``task.env_kwargs``
            (e.g. ``width=256, height=256`` for smaller frames). ``max_episode_steps`` overrides
            the horizon (both the gymnasium ``TimeLimit`` and the ``StepCounter``).

    Returns:
        A :class:`~torchrl.envs.TransformedEnv` whose ``"observation"`` is a float32 vector, with
        ``("next", "success")`` and ``"step_count"`` entries (Franka Kitchen: also
        ``("next", "subtasks_completed")``), truncated at the task's horizon.

    Raises:
        ValueError: for an unknown task name (the message lists the known tasks).

    Examples:
        >>> env = make_env("pen-human", seed=0)
        >>> td = env.rollout(1000)  # stops at D4RL's pen horizon
        >>> td.shape, td["observation"].dtype
        (torch.Size([100]), torch.float32)
        >>> kitchen = make_env("kitchen-complete", seed=0)  # 4 sub-tasks: 11 + 11 goal numbers + 59
        >>> kitchen.observation_spec["observation"].shape
        torch.Size([81])
        >>> kitchen.rollout(3)["next", "subtasks_completed"].reshape(-1).tolist()
        [0, 0, 0]
    """
    spec = resolve_task(task)
    kwargs = dict(spec.env_kwargs)
    kwargs.update(overrides)
    horizon = int(kwargs.pop("max_episode_steps", spec.horizon))
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    if from_pixels:
        kwargs.setdefault("render_mode", "rgb_array")  # as GymEnv(from_pixels=True) sets it
    if from_pixels or render_mode in ("rgb_array", "depth_array"):
        use_headless_gl()
    _register_gym_envs()
    import gymnasium

    gym_env = gymnasium.make(spec.env_id, max_episode_steps=horizon, disable_env_checker=True, **kwargs)
    dict_obs = isinstance(gym_env.observation_space, gymnasium.spaces.Dict)
    if dict_obs:
        # gymnasium's own flattening (Dict spaces keep their keys sorted, nested Dicts depth-first): the order
        # of torchrl_mcnn.data.flatten.flatten_obs_dict, checked equal on stored PointMaze and Kitchen rows
        gym_env = gymnasium.wrappers.FlattenObservation(gym_env)
    base = GymWrapper(gym_env, device=device, from_pixels=from_pixels, pixels_only=False)
    base.set_info_dict_reader(SubtaskInfoReader() if _is_kitchen(base._env) else SuccessInfoReader())

    transforms: list[Transform] = []
    if base.observation_spec["observation"].dtype != torch.float32:
        transforms.append(DoubleToFloat(in_keys=["observation"]))
    transforms.append(StepCounter(max_steps=horizon))
    env = TransformedEnv(base)
    for t in transforms:
        env.append_transform(t)
    if seed is not None:
        env.set_seed(seed)
    logger.debug("make_env(%s): %s, horizon %d, transforms %s", spec.name, spec.env_id, horizon, transforms)
    return env
