"""`make demo`: the main job on an offline default, end to end, in a few minutes on 2 CPU cores.

1. builds the door-human Minari dataset locally from the 25 shared human demos (replayed in MuJoCo);
2. trains MCNN+MLP (paper setting: 10% neural-gas memories, lambda 10, L 1) and MLP-BC briefly;
3. evaluates them with 1-NN and VINN on the same episode seeds;
4. prints a comparison table and writes ``demo_out/demo_scores.png``.

    python recipes/demo.py [--task door-human] [--steps 5000] [--episodes 20] [--out demo_out]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes" / "mcnn_offline"))

log = logging.getLogger("demo")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="door-human")
    p.add_argument("--num-episodes", type=int, default=None, help="first N demos (default: all)")
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=ROOT / "demo_out")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    os.environ.setdefault("MINARI_DATASETS_PATH", str(ROOT / "data_cache" / "minari"))

    import utils
    import yaml

    t_start = time.perf_counter()
    cfg = yaml.safe_load((ROOT / "recipes" / "mcnn_offline" / "config.yaml").read_text())
    cfg.pop("hydra", None)
    cfg.update(task=args.task, num_episodes=args.num_episodes, seed=args.seed, progress=True)
    cfg["optim"]["steps"] = args.steps
    cfg["build"] = {"num_episodes": 100} if args.task.endswith("-expert") else {}
    ds = utils.make_dataset(cfg)

    rows = {}
    for method in ("mcnn", "mlp_bc", "nn1", "vinn"):
        t0 = time.perf_counter()
        policy, loss, bank = utils.make_policy(method, ds, cfg, seed=args.seed)
        if loss is not None:
            rb = utils.make_replay_buffer(ds, cfg, method, bank=bank, seed=args.seed)
            utils.train_policy(policy, loss, rb, steps=args.steps, lr=cfg["optim"]["lr"], progress=True)
        result, diag = utils.run_eval(policy, ds, args.episodes, cfg["eval"]["seed"])
        rows[method] = {**utils.summarize(result), **diag, "seconds": time.perf_counter() - t0}
        log.info("%s: normalized %.1f, success %.0f%%", method, rows[method]["normalized_mean"],
                 100 * rows[method]["success_rate"])

    labels = {"mcnn": "MCNN+MLP", "mlp_bc": "MLP-BC", "nn1": "1-NN", "vinn": "VINN"}
    header = f"{'method':<10} {'normalized':>10} {'± se':>6} {'success':>8} {'mean w (eval)':>14} {'seconds':>8}"
    lines = [f"{args.task}: {ds.data.shape[0]} transitions, {ds.num_episodes} demos; {args.steps} gradient steps; "
             f"{args.episodes} eval episodes (seeds {cfg['eval']['seed']}..)", header, "-" * len(header)]
    for m, r in rows.items():
        per = r["normalized_per_episode"]
        se = (sum((x - r["normalized_mean"]) ** 2 for x in per) / max(len(per) - 1, 1)) ** 0.5 / len(per) ** 0.5
        w = r.get("w_eval_mean")
        lines.append(f"{labels[m]:<10} {r['normalized_mean']:>10.1f} {se:>6.1f} {100 * r['success_rate']:>7.0f}% "
                     f"{(f'{w:.4f}' if w is not None else '–'):>14} {r['seconds']:>8.0f}")
    table = "\n".join(lines)
    print(table)

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "demo_results.json").write_text(json.dumps(rows, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    names = [labels[m] for m in rows]
    means = [rows[m]["normalized_mean"] for m in rows]
    ax.bar(names, means, color=["tab:red", "tab:blue", "tab:green", "tab:purple"])
    for m, x in zip(rows, range(len(rows)), strict=True):
        ax.scatter([x] * len(rows[m]["normalized_per_episode"]), rows[m]["normalized_per_episode"], s=6, c="k", alpha=0.4)
    ax.set_ylabel("D4RL normalized score")
    ax.set_title(f"{args.task}, {args.episodes} episodes")
    fig.tight_layout()
    fig.savefig(args.out / "demo_scores.png", dpi=120)
    print(f"plot: {args.out / 'demo_scores.png'}  ({time.perf_counter() - t_start:.0f} s in all)")


if __name__ == "__main__":
    main()
