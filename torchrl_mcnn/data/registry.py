"""The project's datasets by name, and how to build each one.

``pointmaze-{umaze,medium,large}`` are built by :mod:`torchrl_mcnn.data.pointmaze`; ``door-human``
and the ``{door,pen,hammer,relocate}-expert`` datasets by :mod:`torchrl_mcnn.data.adroit` (imported
only when one of them is built, since it needs the hand_dapg shared data or a DAPG policy file:
``hammer-expert`` and ``relocate-expert`` need ``policy_path``, the shared folder holds only door's
and pen's policies). The dataset ids are the tasks' ``dataset_id``
(:data:`torchrl_mcnn.tasks.TASKS`). The Franka Kitchen tasks use Minari's own ``D4RL/kitchen/*-v2``
datasets (``minari.load_dataset(id, download=True)``), which are not built here.

Examples:
    >>> from torchrl_mcnn.data.registry import DATASETS, dataset_id
    >>> sorted(DATASETS)
    ['door-expert', 'door-human', 'hammer-expert', 'pen-expert', 'pointmaze-large', 'pointmaze-medium', 'pointmaze-umaze', 'relocate-expert']
    >>> dataset_id("pointmaze-umaze")
    'mcnn/pointmaze/umaze-v0'
"""

from __future__ import annotations

import logging

from torchrl_mcnn.tasks import TASKS

__all__ = ["DATASETS", "build_dataset", "dataset_id", "describe_datasets"]

logger = logging.getLogger(__name__)

#: name -> one-line description of how it is made.
DATASETS: dict[str, str] = {
    "pointmaze-umaze": "PointMaze UMaze, 1M steps of a noisy BFS/PD planner (D4RL maze2d recipe)",
    "pointmaze-medium": "PointMaze Medium, 1M steps of a noisy BFS/PD planner (D4RL maze2d recipe)",
    "pointmaze-large": "PointMaze Large, 1M steps of a noisy BFS/PD planner (D4RL maze2d recipe)",
    "door-human": "AdroitHandDoor, the 25 human demonstrations (hand_dapg shared data)",
    "door-expert": "AdroitHandDoor, rollouts of the DAPG expert policy",
    "pen-expert": "AdroitHandPen, rollouts of the DAPG expert policy",
    "hammer-expert": "AdroitHandHammer, rollouts of a DAPG expert policy you provide (--policy-path)",
    "relocate-expert": "AdroitHandRelocate, rollouts of a DAPG expert policy you provide (--policy-path)",
}


def _check(name: str) -> None:
    if name not in DATASETS:
        raise ValueError(f"Unknown dataset {name!r}. Known datasets: {sorted(DATASETS)}.")


def dataset_id(name: str) -> str:
    """The Minari id a project dataset is written under (e.g. ``"mcnn/pointmaze/umaze-v0"``).

    Raises:
        ValueError: for an unknown name; the message lists the known ones.
    """
    _check(name)
    return TASKS[name].dataset_id


def describe_datasets() -> list[tuple[str, str, str]]:
    """``(name, dataset_id, description)`` for every project dataset, sorted by name."""
    return [(name, dataset_id(name), DATASETS[name]) for name in sorted(DATASETS)]


def build_dataset(name: str, **kwargs):
    """Builds the project dataset ``name`` and returns the :class:`minari.MinariDataset`.

    Keyword arguments go to the builder: :func:`torchrl_mcnn.data.pointmaze.build_pointmaze_dataset`
    (``total_steps``, ``seed``, ``dataset_id``, ``eval_episodes``, ``progress``, ``force``),
    ``torchrl_mcnn.data.adroit.build_door_human_dataset`` (``shared_data``, ``dataset_id``, ``seed``,
    ``progress``, ``force``) or ``torchrl_mcnn.data.adroit.build_expert_dataset`` (``num_episodes``,
    ``seed``, ``shared_data``, ``policy_path``, ``dataset_id``, ``progress``, ``force``). Every builder checks
    ``dataset_id`` with :func:`torchrl_mcnn.data.loading.validate_dataset_id` before it collects,
    writes or deletes anything.

    Raises:
        ValueError: for an unknown name (the message lists the known ones), or an invalid
            ``dataset_id`` (raised by the builder before any work).

    Examples:
        >>> import os, tempfile
        >>> os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp()
        >>> ds = build_dataset("pointmaze-umaze", total_steps=300, eval_episodes=1, progress=False)
        >>> ds.total_steps
        300
        >>> build_dataset("door-cloned")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: Unknown dataset 'door-cloned'. Known datasets: [...].
    """
    _check(name)
    logger.info("Building dataset %s (%s)", name, dataset_id(name))
    if name.startswith("pointmaze-"):
        from torchrl_mcnn.data.pointmaze import build_pointmaze_dataset

        return build_pointmaze_dataset(name.removeprefix("pointmaze-"), **kwargs)
    if name == "door-human":
        from torchrl_mcnn.data.adroit import build_door_human_dataset

        return build_door_human_dataset(**kwargs)
    from torchrl_mcnn.data.adroit import build_expert_dataset

    task = name.split("-")[0]
    return build_expert_dataset(task, **kwargs)
