"""Task registry: environment ids, D4RL horizons and reference scores.

This module is a leaf: it imports nothing from the rest of the package, so the data,
evaluation and recipe layers can all share one source of truth.

The reference scores are D4RL's ``REF_MIN_SCORE`` / ``REF_MAX_SCORE`` (``d4rl/infos.py``; the Adroit
``*-v1`` datasets reuse the ``<task>-human-v0`` references, the same numbers as
``../shared/data/hand_dapg/README.md``). The normalized score is
``100 * (R - ref_min) / (ref_max - ref_min)``.

Three task families come from the paper (CARLA, its fourth, needs the CARLA simulator and is not
reproduced):

* **Adroit** (``door``, ``pen``, ``hammer``, ``relocate``): D4RL horizons (pen 100, the others 200)
  and hand_dapg's success rule, counted on ``success_steps`` steps with the goal achieved.
* **Franka Kitchen** (``kitchen-complete``, ``kitchen-partial``, ``kitchen-mixed``): Minari's
  ``D4RL/kitchen/*-v2`` datasets, evaluated in ``FrankaKitchen-v1`` with the dataset's four
  sub-tasks (:data:`KITCHEN_SUBTASKS`); the score is the number of sub-tasks completed (0-4).
* **PointMaze**: the project's own datasets (D4RL's maze2d recipe).

Examples:
    >>> from torchrl_mcnn.tasks import get_task, normalized_score
    >>> task = get_task("door-human")
    >>> task.env_id, task.horizon
    ('AdroitHandDoor-v1', 200)
    >>> round(normalized_score("door-human", 2880.5693087298737), 6)
    100.0
    >>> kitchen = get_task("kitchen-mixed")
    >>> kitchen.env_id, kitchen.horizon, kitchen.env_kwargs["tasks_to_complete"]
    ('FrankaKitchen-v1', 280, ['microwave', 'kettle', 'bottom burner', 'light switch'])
    >>> normalized_score(kitchen, 3.0)  # three of the four sub-tasks
    75.0
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

__all__ = [
    "TaskSpec",
    "TASKS",
    "POINTMAZE_EVAL_MAPS",
    "ADROIT_REF_SCORES",
    "KITCHEN_REF_SCORES",
    "KITCHEN_SUBTASKS",
    "get_task",
    "normalized_score",
    "shared_data_dir",
    "SHARED_DATA_ENV_VAR",
]

SHARED_DATA_ENV_VAR = "TORCHRL_MCNN_SHARED_DATA"

#: D4RL reference returns for Adroit (min = random policy, max = expert).
ADROIT_REF_SCORES: dict[str, tuple[float, float]] = {
    "pen": (96.262799, 3076.8331017826877),
    "door": (-56.512833, 2880.5693087298737),
    "hammer": (-274.856578, 12794.134825156867),
    "relocate": (-6.425911, 4233.877797728884),
}

#: D4RL reference returns for Franka Kitchen (``kitchen-*-v0`` in ``d4rl/infos.py``): the return is the
#: number of sub-tasks completed, so 0 and 4 (all four sub-tasks done).
KITCHEN_REF_SCORES: tuple[float, float] = (0.0, 4.0)

#: The ``tasks_to_complete`` of Minari's ``D4RL/kitchen/<name>-v2`` datasets (D4RL's kitchen envs:
#: ``KitchenMicrowaveKettleLightSliderV0`` for complete and partial,
#: ``KitchenMicrowaveKettleBottomBurnerLightV0`` for mixed).
KITCHEN_SUBTASKS: dict[str, tuple[str, ...]] = {
    "complete": ("microwave", "kettle", "light switch", "slide cabinet"),
    "partial": ("microwave", "kettle", "light switch", "slide cabinet"),
    "mixed": ("microwave", "kettle", "bottom burner", "light switch"),
}


@dataclass(frozen=True)
class TaskSpec:
    """Static description of a task.

    Attributes:
        name: the project's task name, e.g. ``"door-human"``.
        env_id: the gymnasium id used for evaluation.
        horizon: the episode length D4RL's reference scores assume.
        family: ``"adroit"``, ``"kitchen"`` or ``"pointmaze"``.
        dataset_id: the local Minari dataset id the project builds for this task.
        ref_min_score: return of a random policy (None where it is measured at build time).
        ref_max_score: return of the expert (None where it is measured at build time).
        success_steps: for Adroit, the number of steps with ``goal_achieved`` that count as a success.
        env_kwargs: extra keyword arguments for ``gymnasium.make`` at evaluation (Franka Kitchen:
            ``tasks_to_complete``, which also fixes the keys of its dict observation).
    """

    name: str
    env_id: str
    horizon: int
    family: Literal["adroit", "kitchen", "pointmaze"]
    dataset_id: str
    ref_min_score: float | None = None
    ref_max_score: float | None = None
    success_steps: int | None = None
    env_kwargs: dict = field(default_factory=dict)


def _adroit(name: str, env: str, horizon: int, success_steps: int, dataset_id: str | None = None) -> TaskSpec:
    kind, quality = name.split("-")
    lo, hi = ADROIT_REF_SCORES[kind]
    return TaskSpec(
        name=name,
        env_id=env,
        horizon=horizon,
        family="adroit",
        dataset_id=dataset_id or f"mcnn/{kind}/{quality}-v0",
        ref_min_score=lo,
        ref_max_score=hi,
        success_steps=success_steps,
    )


_G = "g"
#: Minari's single-goal evaluation maps for PointMaze (the goal cell is "g", resets are any other free cell).
POINTMAZE_EVAL_MAPS: dict[str, list[list[int | str]]] = {
    "umaze": [
        [1, 1, 1, 1, 1],
        [1, _G, 0, 0, 1],
        [1, 1, 1, 0, 1],
        [1, 0, 0, 0, 1],
        [1, 1, 1, 1, 1],
    ],
    "medium": [
        [1, 1, 1, 1, 1, 1, 1, 1],
        [1, 0, 0, 1, 1, 0, 0, 1],
        [1, 0, 0, 1, 0, 0, 0, 1],
        [1, 1, 0, 0, 0, 1, 1, 1],
        [1, 0, 0, 1, 0, 0, 0, 1],
        [1, 0, 1, 0, 0, 1, 0, 1],
        [1, 0, 0, 0, 1, 0, _G, 1],
        [1, 1, 1, 1, 1, 1, 1, 1],
    ],
    "large": [
        [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
        [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1],
        [1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1],
        [1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1],
        [1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1],
        [1, 0, 0, 1, 0, 1, 0, 0, 0, 0, 0, 1],
        [1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1],
        [1, 0, 0, 1, 0, 0, 0, 1, 0, _G, 0, 1],
        [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
    ],
}


def _kitchen(name: Literal["complete", "partial", "mixed"]) -> TaskSpec:
    lo, hi = KITCHEN_REF_SCORES
    return TaskSpec(
        name=f"kitchen-{name}",
        env_id="FrankaKitchen-v1",
        horizon=280,  # D4RL's kitchen envs and gymnasium-robotics' FrankaKitchen-v1 default
        family="kitchen",
        dataset_id=f"D4RL/kitchen/{name}-v2",  # Minari's; download=True when online
        ref_min_score=lo,
        ref_max_score=hi,
        env_kwargs={"tasks_to_complete": list(KITCHEN_SUBTASKS[name])},
    )


def _maze(size: Literal["umaze", "medium", "large"], horizon: int) -> TaskSpec:
    env = {"umaze": "PointMaze_UMaze-v3", "medium": "PointMaze_Medium-v3", "large": "PointMaze_Large-v3"}[size]
    return TaskSpec(
        name=f"pointmaze-{size}",
        env_id=env,
        horizon=horizon,
        family="pointmaze",
        dataset_id=f"mcnn/pointmaze/{size}-v0",
        # evaluation: one fixed goal (Minari's eval maps), no target resets
        env_kwargs={"continuing_task": True, "reset_target": False, "maze_map": POINTMAZE_EVAL_MAPS[size]},
    )


TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in [
        _adroit("door-human", "AdroitHandDoor-v1", 200, 25),
        _adroit("door-expert", "AdroitHandDoor-v1", 200, 25),
        _adroit("pen-expert", "AdroitHandPen-v1", 100, 20),
        # built locally from a DAPG policy file the user provides (hand_dapg ships door and pen only)
        _adroit("hammer-expert", "AdroitHandHammer-v1", 200, 25),
        _adroit("relocate-expert", "AdroitHandRelocate-v1", 200, 25),
        # no local builder for these: Minari's D4RL datasets (download=True when online)
        _adroit("pen-human", "AdroitHandPen-v1", 100, 20, "D4RL/pen/human-v2"),
        _adroit("hammer-human", "AdroitHandHammer-v1", 200, 25, "D4RL/hammer/human-v2"),
        _adroit("relocate-human", "AdroitHandRelocate-v1", 200, 25, "D4RL/relocate/human-v2"),
        # Franka Kitchen: Minari's D4RL datasets (download=True when online)
        _kitchen("complete"),
        _kitchen("partial"),
        _kitchen("mixed"),
        # D4RL maze2d / Minari pointmaze horizons.
        _maze("umaze", 300),
        _maze("medium", 600),
        _maze("large", 800),
    ]
}


def get_task(name: str) -> TaskSpec:
    """Returns the :class:`TaskSpec` for ``name``.

    Raises:
        ValueError: if the task is unknown; the message lists the known tasks.
    """
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(
            f"Unknown task {name!r}. Known tasks: {sorted(TASKS)}. For another Minari dataset pass its id "
            f"(e.g. 'D4RL/pen/human-v2') to torchrl_mcnn.data.load_minari_replay_buffer."
        ) from None


def normalized_score(
    task: str | TaskSpec, returns, ref_min: float | None = None, ref_max: float | None = None, *, dataset=None
):
    """D4RL normalized score ``100 * (R - min) / (max - min)``.

    With ``dataset`` (a ``MinariDataset`` whose metadata holds ``ref_min_score``/``ref_max_score``)
    this is ``100 * minari.get_normalized_score(dataset, returns)``. Without one, the task's
    references (or ``ref_min``/``ref_max``) are used: kept because minari's needs a dataset object,
    and an evaluation of a task (D4RL's Adroit and Kitchen constants) has none. Works on a float, a
    numpy array or a tensor.

    Raises:
        ValueError: if the task (or the dataset) has no reference scores and none are given, if
            ``ref_min``/``ref_max`` are given with a ``dataset`` that disagrees, or if they are equal.

    Examples:
        >>> round(normalized_score("pen-expert", 1586.548), 3)  # half-way between pen's references
        50.0
    """
    spec = task if isinstance(task, TaskSpec) else get_task(task)
    if dataset is not None:
        meta = dataset.storage.metadata
        lo, hi = meta.get("ref_min_score"), meta.get("ref_max_score")
        if lo is None or hi is None:
            raise ValueError(
                f"normalized_score: dataset {dataset.spec.dataset_id!r} has no ref_min_score/ref_max_score in its "
                "metadata; pass ref_min and ref_max instead of the dataset."
            )
        for name, given, stored in (("ref_min", ref_min, lo), ("ref_max", ref_max, hi)):
            if given is not None and float(given) != float(stored):
                raise ValueError(
                    f"normalized_score: {name}={given} but dataset {dataset.spec.dataset_id!r} stores {stored}; "
                    "pass one or the other."
                )
        if hi == lo:
            raise ValueError(f"Reference scores of {dataset.spec.dataset_id!r} are equal ({lo}); cannot normalize.")
        from minari import get_normalized_score

        return 100.0 * get_normalized_score(dataset, returns)
    lo = spec.ref_min_score if ref_min is None else ref_min
    hi = spec.ref_max_score if ref_max is None else ref_max
    if lo is None or hi is None:
        raise ValueError(
            f"Task {spec.name!r} has no reference scores; pass ref_min and ref_max (they are stored in the "
            f"dataset's metadata as ref_min_score / ref_max_score), or the dataset."
        )
    if hi == lo:
        raise ValueError(f"Reference scores for {spec.name!r} are equal ({lo}); cannot normalize.")
    return 100.0 * (returns - lo) / (hi - lo)


def shared_data_dir(path: str | os.PathLike | None = None) -> Path:
    """The folder holding the hand_dapg data (demos and DAPG policies).

    Resolution order: the ``path`` argument, the ``TORCHRL_MCNN_SHARED_DATA`` environment
    variable, then ``../shared/data/hand_dapg`` relative to the current directory.

    Raises:
        FileNotFoundError: naming the path tried and how to set it.
    """
    if path is None:
        path = os.environ.get(SHARED_DATA_ENV_VAR) or Path("..") / "shared" / "data" / "hand_dapg"
    p = Path(path).expanduser().resolve()
    if not p.is_dir():
        raise FileNotFoundError(
            f"hand_dapg shared data folder not found at {str(p)!r}. Point {SHARED_DATA_ENV_VAR} (or the "
            f"`shared_data` argument/config key) at the folder holding door-v0_demos.pickle and policies/."
        )
    return p
