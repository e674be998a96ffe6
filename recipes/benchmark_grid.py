"""What the benchmark grids are: their cells, seeds, lambda candidates and caches, and the recipe config every job
starts from. Shared by the runner (``recipes/benchmark.py``) and its report (``recipes/benchmark_report.py``); torch is
imported only by ``_task_family``, which reads a task's family through the recipe.
"""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes" / "mcnn_offline"))  # the recipe's utils (task_spec, lazily)

ADROIT_EVAL_EPISODES = 100  # eval episodes per seed (the runner's --adroit-episodes default)
MAZE_EVAL_EPISODES = 50  # on PointMaze (--maze-episodes)

EVAL_SEED = 10_000  # eval episodes: EVAL_SEED, EVAL_SEED + 1, ...
VAL_SEED = 50_000  # validation episodes (for choosing the variant's lambda), disjoint from eval
VAL_SEED_STRIDE = 1_000  # select grid, per-seed scheme: training seed s validates on VAL_SEED + s * stride, ...
INTERP_LAMBDAS = [0.0, 0.3, 1.0, 3.0, 10.0, 1e9]  # 0: 1-NN exactly; 1e9: MLP-BC (except at exact data points)

ADROIT_SIZES = [5, 10, 25, 100]
MAZE_SIZES = [10_000, 100_000, 1_000_000]
BACKBONES_CACHE = ROOT / "benchmarks" / "results" / "backbones.jsonl"


def _cells(grid: str, quick: bool) -> list[dict]:
    if quick:
        return [
            {"task": "door-expert", "num_episodes": 5},
            {"task": "door-expert", "num_episodes": 25},
            {"task": "pointmaze-umaze", "num_steps": 10_000},
        ]
    if grid == "ablations":
        return [{"task": "door-expert", "num_episodes": 10}]
    if grid == "backbones":
        return _backbone_cells()
    if grid == "early_stop":
        return [c for c in _cells("main", False) if not c["task"].startswith("pointmaze")]
    if grid == "norms":  # MLP-BC with other input normalizations, on the select grid's cells
        return _cells("select", False)
    if grid == "select":  # the few-demo cells first: a partial run covers what matters most
        first = [("door-expert", 10), ("door-expert", 5), ("pen-expert", 10), ("pen-expert", 5), ("door-human", None),
                 ("door-expert", 25), ("pen-expert", 25), ("door-expert", 100), ("pen-expert", 100)]
        cells = [{"task": t, "num_episodes": n} for t, n in first]
        for n in MAZE_SIZES:
            cells += [{"task": task, "num_steps": n} for task in ("pointmaze-umaze", "pointmaze-medium")]
        return cells
    # ordered so that a partial run covers the regime the paper highlights (few demos) first
    cells = []
    for task in ("door-expert", "pen-expert"):
        cells += [{"task": task, "num_episodes": n} for n in ADROIT_SIZES if n <= 25]
    cells.append({"task": "door-human", "num_episodes": None})
    for task in ("door-expert", "pen-expert"):
        cells += [{"task": task, "num_episodes": n} for n in ADROIT_SIZES if n > 25]
    for n in MAZE_SIZES:
        cells += [{"task": task, "num_steps": n} for task in ("pointmaze-umaze", "pointmaze-medium")]
    return cells


def _custom_cells(args) -> list[dict] | None:
    """Cells from the command line (``--tasks`` with ``--num-episodes`` or ``--num-steps``), for any task or Minari id."""
    if not args.tasks:
        return None
    if args.num_episodes and args.num_steps:
        raise SystemExit("pass --num-episodes or --num-steps, not both")
    cells = []
    for task in args.tasks:
        if args.num_steps:
            cells += [{"task": task, "num_steps": n} for n in args.num_steps]
        else:
            cells += [{"task": task, "num_episodes": n} for n in (args.num_episodes or [None])]
    return cells


def _planned_cells(grid: str, args, rows: list[dict] = ()) -> list[dict]:
    """The cells a report expects: those of ``--tasks`` when the command line names any; else, for a report of
    another folder (``--out-dir``), the cells its rows of that grid hold; else the grid's own."""
    if args is not None and getattr(args, "tasks", None):
        return _custom_cells(args)
    if args is not None and getattr(args, "out_dir", None) is not None:
        return [json.loads(c) for c in sorted({json.dumps(r["cell"], sort_keys=True) for r in rows if r["grid"] == grid})]
    return _cells(grid, False)


def _base_cfg(args) -> dict:
    import yaml

    cfg = yaml.safe_load((ROOT / "recipes" / "mcnn_offline" / "config.yaml").read_text())
    cfg.pop("hydra", None)
    cfg["optim"]["steps"] = args.steps
    cfg["progress"] = False
    cfg["logger"]["backend"] = ""
    cfg["checkpoint"]["interval"] = 0
    cfg["build"] = {}
    return cfg


@functools.cache
def _task_family(task: str) -> str:
    """The family of a project task or a local Minari id (its env, from the dataset's metadata)."""
    from utils import task_spec

    return task_spec(task).family


def _eval_episodes(args, task: str) -> int:
    """Eval episodes per seed for a cell of ``task``: ``--maze-episodes`` where its env is PointMaze (a project task
    or any Minari id whose env spec names PointMaze), else ``--adroit-episodes``."""
    return args.maze_episodes if _task_family(task) == "pointmaze" else args.adroit_episodes


def _cell_name(cell: dict) -> tuple[str, str]:
    if cell.get("num_steps"):
        return cell["task"], f"{cell['num_steps'] // 1000}k steps"
    n = cell.get("num_episodes")
    return cell["task"], "all 25 demos" if n is None else f"{n} demos"



# ----------------------------------------------------------------------------- backbones grid (issue 10)
BACKBONE_GRID_METHODS = ("diffusion_bc", "mcnn_diffusion", "diffusion_bc_x0", "diffusion_interp", "bet", "mcnn_bet",
                         "bet_interp", "torchrl_diffusion", "diffusion_bc_interp", "torchrl_diffusion_interp")
#: as shipped: no input normalization, so not keyed or reported by one
RAW_INPUT_METHODS = ("torchrl_diffusion", "torchrl_diffusion_interp")
BET_GRID_METHODS = ("bet", "mcnn_bet", "bet_interp")  # utils.BET_METHODS, here without importing torch for the report


def _backbone_cells() -> list[dict]:
    """The issue's cells, the few-demo door cell first (a partial run covers it), the 25-demo cells last."""
    return [{"task": "door-expert", "num_episodes": 10}, {"task": "pen-expert", "num_episodes": 10},
            {"task": "door-human", "num_episodes": None}, {"task": "pointmaze-umaze", "num_steps": 100_000},
            {"task": "door-expert", "num_episodes": 25}, {"task": "pen-expert", "num_episodes": 25}]
