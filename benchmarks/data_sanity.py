#!/usr/bin/env python
"""Sanity figures for the project's datasets: planners, experts, sizes, build/load times, 1-NN.

Measures, with the library's own functions (nothing is re-implemented here):

* **planner**: success rate and mean return of the PointMaze BFS/PD planner, noiseless and with the
  dataset's Gaussian action noise (sigma 0.5), and of a uniform random policy, on the evaluation env
  (``make_pointmaze_eval_env``; ``pointmaze.evaluate_policy``) for UMaze, Medium and Large;
* **experts**: the DAPG pen and door experts with mean and sampled (noisy) actions
  (``adroit.evaluate_dapg_policy``): success rate, return, D4RL normalized score;
* **datasets**: for door-human, pen-expert and door-expert (``--adroit-episodes``, default 100) and
  PointMaze UMaze/Medium/Large (``--steps``, default 1M): build time (``build_dataset``), size on
  disk, load time (``load_minari_tensordict``), the return / normalized score of the dataset's own
  episodes, and the score of 1-NN (``NearestNeighborActor`` over every transition) evaluated with
  ``evaluation.evaluate`` (``--eval-episodes``, default 50; PointMaze normalized with the dataset's
  ``ref_min_score`` / ``ref_max_score``).

Datasets are built in a temporary ``MINARI_DATASETS_PATH`` and deleted afterwards (``--keep`` keeps
them; the 1M-step PointMaze datasets are ~350 MB each). Results are printed and written as JSON
(after every section, so an interrupted run keeps what it measured).

Usage::

    MUJOCO_GL=egl python benchmarks/data_sanity.py                       # full figures, ~20 min on 2 cores
    python benchmarks/data_sanity.py --steps 20000 --adroit-episodes 5 \\
        --eval-episodes 3 --planner-episodes 5 --expert-episodes 3        # quick check, ~2 min
    python benchmarks/data_sanity.py --only datasets --datasets door-human pointmaze-umaze

The default output is ``benchmarks/results/data_sanity.json`` for the default sizes and
``benchmarks/results/data_sanity_quick.json`` otherwise (``--out`` overrides).
"""

from __future__ import annotations

import argparse
import datetime
import gc
import importlib.metadata
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_mcnn.data import build_dataset, load_minari_tensordict
from torchrl_mcnn.data.adroit import evaluate_dapg_policy
from torchrl_mcnn.data.pointmaze import (
    ACTION_NOISE,
    PointMazePlanner,
    evaluate_policy,
    make_pointmaze_eval_env,
)
from torchrl_mcnn.data.registry import DATASETS, dataset_id
from torchrl_mcnn.evaluation import evaluate
from torchrl_mcnn.modules.nonparametric import NearestNeighborActor
from torchrl_mcnn.tasks import get_task, normalized_score, shared_data_dir

RESULTS = Path(__file__).resolve().parent / "results"
MAZES = ("umaze", "medium", "large")
ADROIT_DATASETS = ("door-human", "pen-expert", "door-expert")
DEFAULTS = {
    "steps": 1_000_000,
    "adroit_episodes": 100,
    "eval_episodes": 50,
    "planner_episodes": 100,
    "expert_episodes": 50,
}
_PACKAGES = (
    "torch",
    "torchrl",
    "tensordict",
    "minari",
    "h5py",
    "gymnasium",
    "gymnasium-robotics",
    "mujoco",
    "numpy",
)


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ------------------------------------------------------------------------------------------------
# Sections
# ------------------------------------------------------------------------------------------------
def planner_section(episodes: int, seed: int) -> dict[str, Any]:
    """Noiseless / noisy planner and random policy on each maze's evaluation env."""
    out: dict[str, Any] = {}
    for size in MAZES:
        t0 = time.perf_counter()
        env = make_pointmaze_eval_env(size)
        planner = PointMazePlanner(env.unwrapped.maze)
        plan_ret, plan_succ = evaluate_policy(env, planner, episodes, seed=seed, reset_fn=planner.reset)
        rng = np.random.default_rng(seed)

        def noisy(obs, planner=planner, rng=rng):
            return np.clip(planner(obs) + ACTION_NOISE * rng.standard_normal(2), -1.0, 1.0)

        noisy_ret, noisy_succ = evaluate_policy(env, noisy, episodes, seed=seed, reset_fn=planner.reset)
        env.action_space.seed(seed)
        rand_ret, rand_succ = evaluate_policy(
            env, lambda obs, space=env.action_space: space.sample(), episodes, seed=seed
        )
        env.close()
        lo, hi = float(rand_ret.mean()), float(plan_ret.mean())
        out[size] = {
            "horizon": get_task(f"pointmaze-{size}").horizon,
            "episodes": episodes,
            "planner_success": float(plan_succ.mean()),
            "planner_return": hi,
            "noisy_planner_success": float(noisy_succ.mean()),
            "noisy_planner_return": float(noisy_ret.mean()),
            # normalized against this section's own random / noiseless-planner means
            "noisy_planner_normalized": 100.0 * (float(noisy_ret.mean()) - lo) / (hi - lo),
            "random_success": float(rand_succ.mean()),
            "random_return": lo,
            "seconds": time.perf_counter() - t0,
        }
        r = out[size]
        _log(
            f"planner {size}: success {r['planner_success']:.2f} (return {r['planner_return']:.1f}); "
            f"noisy {r['noisy_planner_success']:.2f} ({r['noisy_planner_return']:.1f}, "
            f"normalized {r['noisy_planner_normalized']:.1f}); random {r['random_success']:.2f} "
            f"({r['random_return']:.1f}) [{r['seconds']:.0f}s]"
        )
    return out


def expert_section(episodes: int, seed: int, shared: Path) -> dict[str, Any]:
    """The DAPG experts with mean and sampled actions at D4RL's horizons."""
    out: dict[str, Any] = {}
    for task in ("pen", "door"):
        for mode in ("mean", "sample"):
            t0 = time.perf_counter()
            res = evaluate_dapg_policy(
                task, episodes=episodes, mode=mode, seed=seed, shared_data=shared, progress=False
            )
            row = {
                k: res[k]
                for k in (
                    "episodes",
                    "horizon",
                    "mean_return",
                    "std_return",
                    "normalized_score",
                    "success_rate",
                )
            }
            row["seconds"] = time.perf_counter() - t0
            out[f"{task}-{mode}"] = row
            _log(
                f"expert {task} ({mode}): success {row['success_rate']:.2f}, return {row['mean_return']:.1f}, "
                f"normalized {row['normalized_score']:.1f} [{row['seconds']:.0f}s]"
            )
    return out


def dataset_row(name: str, args: argparse.Namespace, root: Path, shared: Path | None) -> dict[str, Any]:
    """Build, measure, load, score the dataset's episodes and 1-NN, then delete."""
    import minari

    ds_id = dataset_id(name)
    task = get_task(name)
    if name.startswith("pointmaze-"):
        kwargs: dict[str, Any] = {"total_steps": args.steps, "seed": args.seed, "progress": False}
    elif name == "door-human":
        kwargs = {"shared_data": shared, "seed": args.seed, "progress": False}
    else:
        kwargs = {
            "num_episodes": args.adroit_episodes,
            "seed": args.seed,
            "shared_data": shared,
            "progress": False,
        }
    _log(f"{name}: building ({ {k: v for k, v in kwargs.items() if k != 'shared_data'} })")
    t0 = time.perf_counter()
    ds = build_dataset(name, **kwargs)
    build_s = time.perf_counter() - t0
    meta = dict(ds.storage.metadata)
    path = Path(ds.storage.data_path).parent
    row: dict[str, Any] = {
        "dataset_id": ds_id,
        "episodes": int(ds.total_episodes),
        "steps": int(ds.total_steps),
        "build_seconds": build_s,
        "disk_mb": _dir_bytes(path) / 1e6,
        "dataset_size_mb": meta.get("dataset_size"),
    }
    del ds
    gc.collect()

    t0 = time.perf_counter()
    td = load_minari_tensordict(ds_id)
    row["load_seconds"] = time.perf_counter() - t0

    if task.family == "pointmaze":
        ref_min, ref_max = float(meta["ref_min_score"]), float(meta["ref_max_score"])
        row.update(ref_min_score=ref_min, ref_max_score=ref_max)
    else:
        ref_min, ref_max = task.ref_min_score, task.ref_max_score
    # the dataset's own episodes: return of each episode from the loaded rewards
    ep = td["episode"]
    reward = td["next", "reward"].reshape(-1).double()
    n_ep = int(ep.max()) + 1
    returns = torch.zeros(n_ep, dtype=torch.float64).index_add_(0, ep, reward).numpy()
    lengths = torch.bincount(ep, minlength=n_ep).numpy()
    row["episode_mean_length"] = float(lengths.mean())
    row["episode_mean_return"] = float(returns.mean())
    row["episode_normalized"] = float(
        normalized_score(task, returns.mean(), ref_min=ref_min, ref_max=ref_max)
    )
    if task.family == "adroit":
        row["episode_success_rate"] = meta.get("dataset_success_rate")
    if (lengths > task.horizon).any():
        # door-human demos run 223-300 steps; evaluation stops at the task horizon
        first = torch.arange(len(ep)) - torch.from_numpy(np.concatenate([[0], np.cumsum(lengths)[:-1]]))[ep]
        keep = first < task.horizon
        ret_h = torch.zeros(n_ep, dtype=torch.float64).index_add_(0, ep[keep], reward[keep]).numpy()
        row["episode_normalized_at_horizon"] = float(
            normalized_score(task, ret_h.mean(), ref_min=ref_min, ref_max=ref_max)
        )

    if args.eval_episodes > 0:
        nn1 = NearestNeighborActor(td["observation"], td["action"])
        res = evaluate(
            nn1, task, episodes=args.eval_episodes, seed=args.seed, ref_min=ref_min, ref_max=ref_max
        )
        row["nn1"] = {
            "episodes": res.episodes,
            "mean_return": res.mean_return,
            "normalized_mean": res.normalized_mean,
            "normalized_std": res.normalized_std,
            "success_rate": res.success_rate,
            "seconds": res.seconds,
        }
        del nn1
    del td
    gc.collect()
    if not args.keep:
        minari.delete_dataset(ds_id)
    nn_txt = (
        f"1-NN normalized {row['nn1']['normalized_mean']:.1f} success {row['nn1']['success_rate']:.2f} "
        f"[{row['nn1']['seconds']:.0f}s]"
        if "nn1" in row
        else "1-NN skipped"
    )
    _log(
        f"{name}: {row['episodes']} episodes / {row['steps']} steps, build {build_s:.1f}s, "
        f"{row['disk_mb']:.1f} MB, load {row['load_seconds']:.1f}s; own episodes return "
        f"{row['episode_mean_return']:.1f} (normalized {row['episode_normalized']:.1f}); {nn_txt}"
    )
    return row


# ------------------------------------------------------------------------------------------------
# Main
# ------------------------------------------------------------------------------------------------
def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=DEFAULTS["steps"], help="PointMaze dataset size (default 1M)")
    p.add_argument(
        "--adroit-episodes", type=int, default=DEFAULTS["adroit_episodes"], help="pen/door-expert episodes"
    )
    p.add_argument(
        "--eval-episodes",
        type=int,
        default=DEFAULTS["eval_episodes"],
        help="1-NN evaluation episodes (0: skip)",
    )
    p.add_argument("--planner-episodes", type=int, default=DEFAULTS["planner_episodes"])
    p.add_argument("--expert-episodes", type=int, default=DEFAULTS["expert_episodes"])
    p.add_argument("--seed", type=int, default=0, help="dataset and evaluation seed")
    p.add_argument(
        "--only",
        nargs="+",
        choices=["planner", "experts", "datasets"],
        default=["planner", "experts", "datasets"],
    )
    p.add_argument("--datasets", nargs="+", choices=sorted(DATASETS), default=None, help="default: all six")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (default 1: on a loaded 2-core machine the 2-thread OpenMP "
        "kernels of a per-step 1-NN lookup are far slower than one thread)",
    )
    p.add_argument(
        "--workdir", default=None, help="where the temporary MINARI_DATASETS_PATH goes (default: $TMPDIR)"
    )
    p.add_argument("--keep", action="store_true", help="keep the built datasets (prints where)")
    p.add_argument("--out", default=None, help="JSON output (default: see the module docstring)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = _parse(argv)
    torch.set_num_threads(args.threads)
    full = all(getattr(args, k) == v for k, v in DEFAULTS.items())
    out_path = (
        Path(args.out) if args.out else RESULTS / ("data_sanity.json" if full else "data_sanity_quick.json")
    )
    out_path.parent.mkdir(parents=True, exist_ok=True)
    try:
        shared: Path | None = shared_data_dir()
    except FileNotFoundError as e:
        shared = None
        _log(f"no hand_dapg shared data ({e}); skipping the Adroit figures")
    names = args.datasets or [f"pointmaze-{m}" for m in MAZES] + list(ADROIT_DATASETS)
    if shared is None:
        names = [n for n in names if n.startswith("pointmaze-")]

    results: dict[str, Any] = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]) if argv is None else " ".join(argv),
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "settings": vars(args) | {"full": full},
        "versions": _versions(),
        "machine": {
            "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "load_average_start": os.getloadavg(),
            "platform": platform.platform(),
        },
    }

    def save() -> None:
        results["machine"]["load_average_now"] = os.getloadavg()
        out_path.write_text(json.dumps(results, indent=2, default=float))

    start = time.perf_counter()
    if "planner" in args.only:
        results["planner"] = planner_section(args.planner_episodes, args.seed)
        save()
    if "experts" in args.only and shared is not None:
        results["experts"] = expert_section(args.expert_episodes, args.seed, shared)
        save()
    if "datasets" in args.only:
        root = Path(tempfile.mkdtemp(prefix="mcnn_sanity_", dir=args.workdir))
        old = os.environ.get("MINARI_DATASETS_PATH")
        os.environ["MINARI_DATASETS_PATH"] = str(root)
        results["datasets"] = {}
        try:
            for name in names:
                results["datasets"][name] = dataset_row(name, args, root, shared)
                save()
        finally:
            if old is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = old
            if args.keep:
                _log(f"datasets kept under {root}")
            else:
                shutil.rmtree(root, ignore_errors=True)
    results["total_seconds"] = time.perf_counter() - start
    save()
    _log(f"wrote {out_path} ({results['total_seconds']:.0f}s)")
    return results


if __name__ == "__main__":
    main()
