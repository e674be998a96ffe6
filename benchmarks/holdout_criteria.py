"""Do rollout-free criteria rank the variant's candidates as validation rollouts do? (issue 9, holdout selection)

For one cell and training seed, the recipe's leave-episodes-out folds (``select.folds``) train MLP-BC on the other
episodes and score every ``(k, lambda)`` variant candidate, at every snapshot, on the held-out episodes by two
criteria (``utils.holdout_table``, once with each ``metric``): the mean squared action error (the recipe's
``select.mode=holdout``) and the mean absolute error (a robust error, which a conditional mean does not minimise when
the demonstrations are multi-modal). Each is then compared
with the validation-rollout scores of the same candidates, at the stopping step rollout selection chose, as cached by
the select grid (``benchmarks/results/grid.jsonl``, ``--val-seeds per_seed``, input ``none``): Spearman's rank
correlation over the candidates, and the validation score of each criterion's pick. No eval seed is read.

    python benchmarks/holdout_criteria.py --task pointmaze-umaze --num-steps 10000 --seed 0
    python benchmarks/holdout_criteria.py --task door-expert --num-episodes 10 --seed 0

Appends one record per run to ``results/holdout_criteria.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from _recipes import benchmark, utils

HERE = Path(__file__).resolve().parent

CRITERIA = ("mse", "mae")  # selection.variant_action_errors' metrics


def _spearman(x: list[float], y: list[float]) -> float:
    """Spearman's rank correlation (average ranks for ties)."""
    def ranks(v):
        order = sorted(range(len(v)), key=v.__getitem__)
        r = [0.0] * len(v)
        i = 0
        while i < len(v):
            j = i
            while j + 1 < len(v) and v[order[j + 1]] == v[order[i]]:
                j += 1
            for t in range(i, j + 1):
                r[order[t]] = (i + j) / 2
            i = j + 1
        return torch.tensor(r)
    a, b = ranks(x), ranks(y)
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / (a.norm() * b.norm()))


def holdout_errors(ds, cfg, seed: int) -> dict[str, dict[str, float]]:
    """``{candidate_key(k, lambda, step): {criterion: error}}``: the recipe's holdout table once per criterion (the
    same folds and seeds, so the same networks)."""
    tables = {name: utils.holdout_table(ds, cfg, seed, metric=name) for name in CRITERIA}
    return {key: {name: tables[name][key] for name in CRITERIA} for key in tables[CRITERIA[0]]}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True)
    p.add_argument("--num-episodes", type=int, default=None)
    p.add_argument("--num-steps", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--interval", type=int, default=2000, help="snapshot interval (the select grid's)")
    p.add_argument("--grid-cache", type=Path, default=HERE / "results" / "grid.jsonl")
    p.add_argument("--out", type=Path, default=HERE / "results" / "holdout_criteria.jsonl")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = benchmark._base_cfg(argparse.Namespace(steps=args.steps))
    cfg.update(task=args.task, num_episodes=args.num_episodes, num_steps=args.num_steps, seed=args.seed,
               method="mcnn_interp")
    cfg["select"]["interval"] = args.interval
    cell = {"task": args.task, **({"num_episodes": args.num_episodes} if args.num_episodes else {}),
            **({"num_steps": args.num_steps} if args.num_steps else {})}
    cached = [json.loads(line) for line in args.grid_cache.read_text().splitlines()]
    def same_cell(c: dict) -> bool:  # the grid writes an unset size as null
        return {k: v for k, v in c.items() if v is not None} == cell

    rollout = [r for r in cached if r.get("grid") == "select" and r["method"] == "mcnn_interp_rollout"
               and same_cell(r["cell"]) and r["seed"] == args.seed and r.get("input_norm") == "none"
               and r.get("val_scheme") == "per_seed"]
    if not rollout:
        raise SystemExit(f"no cached select-grid row for {cell}, seed {args.seed} (input none, per-seed validation) "
                         f"in {args.grid_cache}: run the select grid for that cell first")
    step, validation = rollout[0]["best_step"], rollout[0]["validation_variant"]
    errors = holdout_errors(utils.make_dataset(cfg), cfg, args.seed)
    cands = list(validation)
    scores = [validation[c] for c in cands]
    out = {"command": "python benchmarks/holdout_criteria.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "cell": cell, "seed": args.seed, "rollout_step": step, "validation": validation,
           "rollout_pick": max(cands, key=validation.get), "errors": errors, "criteria": {}}
    for name in CRITERIA:
        err = [errors[f"{c},step={step}"][name] for c in cands]
        pick = cands[min(range(len(cands)), key=err.__getitem__)]
        out["criteria"][name] = {"spearman_with_validation": _spearman(scores, [-e for e in err]),
                                 "pick_at_rollout_step": pick, "pick_validation_score": validation[pick]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "a") as f:
        f.write(json.dumps(out) + "\n")
    print(json.dumps({k: out[k] for k in ("cell", "seed", "rollout_step", "rollout_pick", "criteria")}, indent=1))
    return out


if __name__ == "__main__":
    main()
