"""The 1-NN policy's score with each evaluation search, and the recall of each index on the states a rollout visits.

The 1-NN policy (``method=nn1``: every dataset point is a memory) is the policy most exposed to an approximate
search: each action is the action of the memory found. This runs it on the eval episodes with

* the exact search;
* faiss IVF tuned leave-one-out on the memories (target recall 0.99: the recipe's evaluation before the warm-up);
* faiss IVF tuned on the first ``--warmup`` lookups, answered exactly (``search.warmup_queries``; target 0.999,
  ``search.target_recall``: the recipe's default);
* faiss IVF at given ``--nprobe`` values;

and measures the recall of the nearest memory of the leave-one-out and warm-up indices on the states of exact-1-NN
rollouts (``--recall-episodes`` episodes from the validation seed, not the eval seeds). Writes ``results/search_closed_loop.json``.

    python benchmarks/search_closed_loop.py --task pointmaze-umaze --num-steps 100000

Needs faiss (``pip install faiss-cpu``) and the local dataset (``python -m torchrl_mcnn.data build pointmaze-umaze``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch
from _recipes import benchmark, utils

from torchrl_mcnn.evaluation import evaluate
from torchrl_mcnn.memories.search import FaissIndex, _finish, exact_knn, recall_at_1

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="pointmaze-umaze")
    p.add_argument("--num-steps", type=int, default=100_000)
    p.add_argument("--num-episodes", type=int, default=None)
    p.add_argument("--episodes", type=int, default=50, help="eval episodes per search")
    p.add_argument("--recall-episodes", type=int, default=10, help="exact-1-NN episodes whose states measure recall")
    p.add_argument("--warmup", type=int, default=1000)
    p.add_argument("--target-recall", type=float, default=0.999)
    p.add_argument("--nprobe", type=int, nargs="*", default=[12])
    p.add_argument("--out", type=Path, default=HERE / "results" / "search_closed_loop.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = benchmark._base_cfg(argparse.Namespace(steps=0))
    cfg.update(task=args.task, num_steps=None if args.num_episodes else args.num_steps,
               num_episodes=args.num_episodes, method="nn1")
    ds = utils.make_dataset(cfg)
    policy, _, _ = utils.make_policy("nn1", ds, cfg, seed=0)
    bank = policy.memory_bank
    settings = {
        "exact": ("exact", {}),
        "faiss, leave-one-out (target 0.99)": ("faiss", {}),
        f"faiss, warm-up {args.warmup} (target {args.target_recall})":
            ("faiss", {"warmup_queries": args.warmup, "target_recall": args.target_recall}),
        **{f"faiss, nprobe {n}": ("faiss", {"nprobe": n}) for n in args.nprobe},
    }
    runs = {}
    for name, (backend, options) in settings.items():
        ds.eval_search, ds.eval_search_options = backend, options
        t = time.perf_counter()
        result, _ = utils.run_eval(policy, ds, args.episodes, benchmark.EVAL_SEED, diagnostics=False)
        cache = bank._other_caches.get((backend, *sorted(options.items())))
        index = cache.index_for(bank._search_tensors()[1]) if cache is not None and backend != "exact" else None
        runs[name] = {"score": result.score, "success_rate": result.success_rate,
                      "seconds": time.perf_counter() - t, "nprobe": None if index is None else index.effort}
        print(name, runs[name], flush=True)

    # the recall of each tuning on the states exact 1-NN rollouts visit
    rollouts = evaluate(policy, ds.task, episodes=args.recall_episodes, seed=benchmark.VAL_SEED,
                        ref_min=ds.ref_min, ref_max=ds.ref_max, return_rollouts=True).rollouts
    states = torch.cat([r["observation"].reshape(-1, ds.obs.shape[-1]) for r in rollouts])
    base = bank._search_tensors()[1]  # the z-scored memories the bank searches
    queries = ((states - bank.loc) / bank.scale).to(base.dtype)
    exact_d = _finish(queries, base, exact_knn(queries, base, 1))[1]
    for run in runs.values():
        if run["nprobe"] is not None:
            index = FaissIndex(nprobe=run["nprobe"])
            index.build(base)
            run["recall_on_rollout_states"] = recall_at_1(index.search(queries, 1)[1], exact_d)
    out = {
        "command": "python benchmarks/search_closed_loop.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "torch": torch.__version__, "python": platform.python_version(), "cpu_count": os.cpu_count(),
        "task": args.task, "num_steps": args.num_steps, "num_episodes": args.num_episodes,
        "memories": int(base.shape[0]), "eval_episodes": args.episodes, "eval_seed": benchmark.EVAL_SEED,
        "recall_queries": int(queries.shape[0]), "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(json.dumps(runs, indent=1))
    return out


if __name__ == "__main__":
    main()
