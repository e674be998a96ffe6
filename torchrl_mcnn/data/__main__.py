"""Command line: build and list the project's Minari datasets.

Usage::

    python -m torchrl_mcnn.data list
    python -m torchrl_mcnn.data build pointmaze-umaze [--steps N] [--seed S] [--force]
    python -m torchrl_mcnn.data build pen-expert [--episodes E] [--seed S] [--force]
    python -m torchrl_mcnn.data build hammer-expert --policy-path P [--episodes E]

Datasets are written under ``MINARI_DATASETS_PATH`` (default ``~/.minari/datasets``). A
``--dataset-id`` is checked before anything is collected, written or deleted: it must have
minari's form ``[namespace/]name-vN`` and stay inside that folder, and ``--force`` deletes only a
real dataset folder (one holding ``data/metadata.json``).

Examples:
    >>> from torchrl_mcnn.data.__main__ import main
    >>> main(["list"])  # doctest: +SKIP
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

from torchrl_mcnn.data.registry import DATASETS, build_dataset, describe_datasets

logger = logging.getLogger("torchrl_mcnn.data")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m torchrl_mcnn.data", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the project datasets and whether they are built")
    build = sub.add_parser("build", help="build a project dataset")
    build.add_argument("name", choices=sorted(DATASETS))
    build.add_argument(
        "--steps", type=int, default=None, help="PointMaze: number of transitions (default 1M)"
    )
    build.add_argument("--episodes", type=int, default=None, help="expert datasets: number of episodes")
    build.add_argument(
        "--eval-episodes", type=int, default=None, help="PointMaze: episodes for the ref scores"
    )
    build.add_argument("--seed", type=int, default=0)
    build.add_argument("--dataset-id", default=None, help="write under this Minari id instead of the default")
    build.add_argument("--shared-data", default=None, help="Adroit: the hand_dapg folder")
    build.add_argument(
        "--policy-path",
        default=None,
        help="expert datasets: the DAPG policy file (default <shared-data>/policies/<task>-v0.pickle; "
        "needed for hammer-expert and relocate-expert)",
    )
    build.add_argument(
        "--force", action="store_true", help="delete an existing dataset with the same id first"
    )
    build.add_argument("--no-progress", action="store_true")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status.

    Raises:
        ValueError: for an invalid ``--dataset-id`` (raised before any data is collected, and
            nothing is created or deleted), or an existing dataset without ``--force``.
        SystemExit: for options that do not apply to the dataset.
    """
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.command == "list":
        from torchrl_mcnn.data.loading import dataset_root

        root = dataset_root()
        for name, ds_id, desc in describe_datasets():
            built = (root / ds_id / "data").is_dir()
            sys.stdout.write(f"{name:18s} {ds_id:28s} {'built' if built else 'not built':10s} {desc}\n")
        sys.stdout.write(f"(root: {root})\n")
        return 0

    from torchrl_mcnn.data.loading import validate_dataset_id

    kwargs: dict = {"seed": args.seed}
    if args.dataset_id is not None:
        validate_dataset_id(args.dataset_id)  # fail now, before the builder collects anything
        kwargs["dataset_id"] = args.dataset_id
    if args.name.startswith("pointmaze-"):
        if args.episodes is not None or args.shared_data is not None or args.policy_path is not None:
            raise SystemExit(
                "--episodes/--shared-data/--policy-path do not apply to PointMaze datasets (use --steps)."
            )
        if args.steps is not None:
            kwargs["total_steps"] = args.steps
        if args.eval_episodes is not None:
            kwargs["eval_episodes"] = args.eval_episodes
    else:
        if args.steps is not None or args.eval_episodes is not None:
            raise SystemExit(
                f"--steps/--eval-episodes do not apply to {args.name} (use --episodes for experts)."
            )
        if args.episodes is not None:
            if args.name == "door-human":
                raise SystemExit("door-human holds the 25 human demos; --episodes does not apply.")
            kwargs["num_episodes"] = args.episodes
        if args.shared_data is not None:
            kwargs["shared_data"] = args.shared_data
        if args.policy_path is not None:
            if args.name == "door-human":
                raise SystemExit("door-human replays the human demos; --policy-path does not apply.")
            kwargs["policy_path"] = args.policy_path
    kwargs["progress"] = not args.no_progress
    kwargs["force"] = args.force  # the builders delete only after their own checks pass
    start = time.perf_counter()
    dataset = build_dataset(args.name, **kwargs)
    logger.info(
        "Built %s: %d episodes, %d steps in %.1fs at %s",
        dataset.spec.dataset_id,
        dataset.total_episodes,
        dataset.total_steps,
        time.perf_counter() - start,
        dataset.storage.data_path,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
