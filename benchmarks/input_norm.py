"""Which input normalization should MLP-BC use? A screen on *validation* episode seeds only.

    python benchmarks/input_norm.py --task door-expert --num-episodes 10 --seeds 0 1 2

Trains torchrl_mcnn's MLP-BC (256-256 ReLU, tanh head, Adam 3e-4, batch 256) with each input
normalization of :func:`torchrl_mcnn.modules.normalization.input_normalization` and scores it on validation episode
seeds (50000, 50001, ...), never on the evaluation seeds of ``docs/results.md`` (10000, ...), so
the default it informs is not tuned on the numbers we report. It also measures *why* z-scoring
can hurt: how far, in training standard deviations, the states the policy visits lie from the
demonstrations, per observation dimension.

Writes ``benchmarks/results/input_norm.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
VAL_SEED = 50_000


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="door-expert")
    p.add_argument("--num-episodes", type=int, default=10)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--norms", nargs="+", default=["none", "zscore", "zscore_clip", "isotropic"])
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--episodes", type=int, default=50, help="validation episodes per policy")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "input_norm.json")
    args = p.parse_args(argv)
    os.environ.setdefault("MINARI_DATASETS_PATH", str(ROOT / "data_cache" / "minari"))
    torch.set_num_threads(1)

    from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
    from torchrl.objectives import BCLoss

    from torchrl_mcnn.data import load_minari_tensordict
    from torchrl_mcnn.envs.factory import make_env
    from torchrl_mcnn.evaluation import evaluate
    from torchrl_mcnn.modules.mlp import MLPBCActor
    from torchrl_mcnn.modules.normalization import input_normalization
    from torchrl_mcnn.tasks import TASKS

    task = TASKS[args.task]
    td = load_minari_tensordict(task.dataset_id, num_episodes=args.num_episodes)
    obs, act = td["observation"], td["action"]
    env = make_env(task)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    train_std = obs.std(0, unbiased=False)
    rows = json.loads(args.out.read_text()) if args.out.exists() else []
    done = {(r["task"], r["num_episodes"], r["norm"], r["seed"], r["steps"]) for r in rows}
    for norm in args.norms:
        for seed in args.seeds:
            if (args.task, args.num_episodes, norm, seed, args.steps) in done:
                continue
            t0 = time.perf_counter()
            torch.manual_seed(seed)
            loc, scale, clip = input_normalization(obs, norm)
            actor = MLPBCActor(loc, scale, act.shape[-1], action_low=low, action_high=high, input_clip=clip)
            loss = BCLoss(actor, loss_function="mse")
            rb = TensorDictReplayBuffer(storage=LazyTensorStorage(obs.shape[0]), sampler=RandomSampler(), batch_size=256)
            rb.extend(td.select("observation", "action"))
            optim = torch.optim.Adam(actor.parameters(), lr=3e-4)
            for _ in range(args.steps):
                out = loss(rb.sample())
                optim.zero_grad()
                out["loss_bc"].backward()
                optim.step()
            result = evaluate(actor, task, episodes=args.episodes, seed=VAL_SEED, env=env, return_rollouts=True)
            visited = torch.cat([r["observation"] for r in result.rollouts])
            # how far the visited states are from the demonstrations, in training standard deviations
            z = ((visited - obs.mean(0)) / train_std.clamp_min(1e-3)).abs()
            row = {
                "task": args.task, "num_episodes": args.num_episodes, "norm": norm, "seed": seed, "steps": args.steps,
                "val_episodes": args.episodes, "val_seed": VAL_SEED,
                "normalized_mean": float(torch.tensor(result.normalized).mean()),
                "success_rate": result.success_rate,
                "visited_z_p99_max_dim": float(z.quantile(0.99, dim=0).max()),
                "visited_z_p99_per_dim": z.quantile(0.99, dim=0).tolist(),
                "train_std_per_dim": train_std.tolist(),
                "seconds": time.perf_counter() - t0,
            }
            rows.append(row)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(rows, indent=1))
            sys.stdout.write(f"{args.task} {args.num_episodes} {norm:12s} seed {seed}: {row['normalized_mean']:.1f} "
                             f"(p99 |z| max over dims {row['visited_z_p99_max_dim']:.1f}, {row['seconds']:.0f}s)\n")
            sys.stdout.flush()
    env.close()
    dims = dimension_report(td)
    args.out.with_name("input_norm_dims.json").write_text(json.dumps(dims, indent=1))
    sys.stdout.write(f"lowest-std dims (std, between-episode share of variance): {dims['lowest_std'][:6]}\n")


def dimension_report(td) -> dict:
    """Per observation dimension: the standard deviation and how much of its variance is between episodes.

    A dimension with a high between-episode share would let a z-scored network identify the episode
    (a shortcut); one with a tiny standard deviation is amplified most by z-scoring.
    """
    obs, ep = td["observation"], td["episode"]
    std = obs.std(0, unbiased=False)
    ids = ep.unique()
    between = torch.stack([obs[ep == e].mean(0) for e in ids]).var(0, unbiased=False)
    within = torch.stack([obs[ep == e].var(0, unbiased=False) for e in ids]).mean(0)
    share = between / (between + within).clamp_min(1e-12)
    order = std.argsort().tolist()
    return {
        "std": std.tolist(),
        "between_episode_share": share.tolist(),
        "lowest_std": [(i, round(float(std[i]), 4), round(float(share[i]), 3)) for i in order],
        "max_over_min_std": float(std.max() / std.min()),
        "dims_with_between_share_over_0.9": (share > 0.9).nonzero().flatten().tolist(),
    }


if __name__ == "__main__":
    main()
