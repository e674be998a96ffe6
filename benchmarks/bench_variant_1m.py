"""Wall time of the PointMaze 1M variant job with the exact search and with ``search.backend=auto`` (issue 9).

The job is the main grid's variant (``recipes/benchmark.py``): MLP-BC trained on the first 1M transitions, then
every transition as a memory, lambda chosen from ``INTERP_LAMBDAS`` on the validation episodes, and the chosen
variant scored on the eval episodes. Every rollout step looks its nearest memory up among the 1M. The network is
trained once; the selection and the final evaluation then run with each search backend in turn, in one process,
so the two wall times are measured on the same machine at the same time. ``auto`` is the recipe's default: the
exact search below 100k memories, faiss above (when ``faiss-cpu`` is installed).

    python benchmarks/bench_variant_1m.py --task pointmaze-umaze            # writes results/variant_1m.json

Needs the local ``mcnn/pointmaze/umaze-v0`` dataset with 1M steps (``python -m torchrl_mcnn.data pointmaze-umaze``).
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

from torchrl_mcnn.memories.search import IndexCache

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="pointmaze-umaze")
    p.add_argument("--num-steps", type=int, default=1_000_000)
    p.add_argument("--steps", type=int, default=10_000, help="MLP-BC training steps (the main grid's)")
    p.add_argument("--val-episodes", type=int, default=20, help="per lambda (the main grid's)")
    p.add_argument("--episodes", type=int, default=50, help="final eval episodes (the main grid's for PointMaze)")
    p.add_argument("--backends", nargs="+", default=["exact", "auto"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=HERE / "results" / "variant_1m.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    load0 = os.getloadavg()[0]

    cfg = benchmark._base_cfg(argparse.Namespace(steps=args.steps))
    cfg.update(task=args.task, num_steps=args.num_steps, seed=args.seed, method="mlp_bc")
    ds = utils.make_dataset(cfg)
    torch.manual_seed(args.seed)
    policy, loss, bank = utils.make_policy("mlp_bc", ds, cfg, seed=args.seed)
    rb = utils.make_replay_buffer(ds, cfg, "mlp_bc", bank=bank, seed=args.seed)
    t0 = time.perf_counter()
    utils.train_policy(policy, loss, rb, steps=args.steps, lr=cfg["optim"]["lr"], progress=False)
    train_s = time.perf_counter() - t0
    print(f"trained MLP-BC on {ds.obs.shape[0]:,} transitions in {train_s:.0f} s")

    runs = {}
    for backend in args.backends:
        ds.eval_search = backend
        t1 = time.perf_counter()
        actor = benchmark._interp_from_bc(policy, ds, benchmark.INTERP_LAMBDAS[0])
        val = {}
        for lam in benchmark.INTERP_LAMBDAS:
            actor.blend.lamda = float(lam)
            r, _ = utils.run_eval(actor, ds, args.val_episodes, benchmark.VAL_SEED, diagnostics=False)
            val[str(lam)] = r.score
        chosen = max(benchmark.INTERP_LAMBDAS, key=lambda lam: (val[str(lam)], -benchmark.INTERP_LAMBDAS.index(lam)))
        actor.blend.lamda = float(chosen)
        r, _ = utils.run_eval(actor, ds, args.episodes, benchmark.EVAL_SEED, diagnostics=False)
        seconds = time.perf_counter() - t1
        resolved = IndexCache(backend).resolves_to(actor.memory_bank.num_memories)
        options = {} if backend == "exact" else dict(ds.eval_search_options)
        bank = actor.memory_bank
        cache = bank._other_caches.get((backend, *sorted(options.items())))
        effort = None
        if cache is not None and resolved != "exact":
            effort = getattr(cache.index_for(bank._search_tensors()[1]), "effort", None)
        runs[backend] = {"seconds": seconds, "job_seconds": train_s + seconds, "chosen_lambda": chosen,
                         "validation": val, "score": r.score, "success_rate": r.success_rate,
                         "searched_with": resolved, "search_options": options, "effort": effort}
        print(f"{backend:>6}: selection + eval {seconds:.0f} s (job {train_s + seconds:.0f} s), lambda {chosen:g}, "
              f"score {r.score:.1f}, success {r.success_rate:.2f}")
    out = {
        "command": "python benchmarks/bench_variant_1m.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "torch": torch.__version__, "python": platform.python_version(), "threads": 1, "cpu_count": os.cpu_count(),
        "load_average_1m_at_start": load0, "load_average_1m_at_end": os.getloadavg()[0],
        "task": args.task, "num_steps": args.num_steps, "memories": int(ds.obs.shape[0]), "train_seconds": train_s,
        "val_episodes_per_lambda": args.val_episodes, "lambdas": benchmark.INTERP_LAMBDAS, "episodes": args.episodes,
        "runs": runs,
    }
    if "exact" in runs and len(runs) > 1:
        for b, r in runs.items():
            if b != "exact":
                r["speedup_vs_exact"] = runs["exact"]["seconds"] / r["seconds"]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")
    return out


if __name__ == "__main__":
    main()
