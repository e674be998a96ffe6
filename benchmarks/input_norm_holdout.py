"""Can the input normalization be chosen from the demonstrations alone? Held-out action error of MLP-BC per norm.

    python benchmarks/input_norm_holdout.py --task door-expert --num-episodes 10
    python benchmarks/input_norm_holdout.py --task pointmaze-umaze --num-steps 10000

For each input normalization, the recipe's holdout machinery (``utils.holdout_table``: leave-episodes-out folds, the
network trained on the other episodes with the recipe's settings) gives MLP-BC's mean squared action error on the
held-out episodes at every snapshot. No rollout is run and no evaluation or validation seed is read. Compare the
ranking with the validation-rollout screen of ``benchmarks/peer_bc.py`` (``docs/results.md``): if the held-out error
ranks the normalizations as the rollouts do, the normalization can be chosen like lambda, k and the stopping step.
Rows go to ``benchmarks/results/input_norm_holdout.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="door-expert")
    p.add_argument("--num-episodes", type=int, default=None)
    p.add_argument("--num-steps", type=int, default=None)
    p.add_argument("--norms", nargs="+", default=["none", "isotropic", "zscore"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "input_norm_holdout.jsonl")
    args = p.parse_args(argv)
    os.environ.setdefault("MINARI_DATASETS_PATH", str(ROOT / "data_cache" / "minari"))
    import torch

    torch.set_num_threads(1)
    sys.path.insert(0, str(ROOT / "recipes" / "mcnn_offline"))
    sys.path.insert(0, str(ROOT / "recipes"))
    import utils
    from benchmark import _base_cfg

    cfg = _base_cfg(argparse.Namespace(steps=args.steps))
    cfg.update(task=args.task, num_episodes=args.num_episodes, num_steps=args.num_steps, method="mlp_bc")
    ds = utils.make_dataset(cfg)
    for norm in args.norms:
        cfg["network"]["input_norm"] = norm
        t0 = time.perf_counter()
        table = utils.holdout_table(ds, cfg, args.seed)
        bc = {c: e for c, e in table.items() if utils.parse_candidate(c)["lamda"] == utils.NETWORK_ONLY
              and utils.parse_candidate(c)["k"] == 1}
        by_step = {utils.parse_candidate(c)["step"]: e for c, e in bc.items()}
        row = {"task": args.task, "num_episodes": args.num_episodes, "num_steps": args.num_steps, "norm": norm,
               "seed": args.seed, "steps": args.steps, "folds": int(cfg["select"]["folds"]),
               "heldout_mse_by_step": {str(k): v for k, v in sorted(by_step.items())},
               "heldout_mse_last": by_step[max(by_step)], "heldout_mse_best": min(by_step.values()),
               "seconds": time.perf_counter() - t0}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with args.out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        sys.stdout.write(f"{args.task} {norm:10s} held-out MSE last {row['heldout_mse_last']:.4f} "
                         f"best {row['heldout_mse_best']:.4f} ({row['seconds']:.0f} s)\n")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
