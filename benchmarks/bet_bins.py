"""Why BeT does not learn door here: the number of k-means bins K and how the bin is chosen.

Trains the recipe's BeT (``method=bet``, small 4x4x72 trunk, AdamW, network input ``none``) on one cell and, every
``--every`` steps, scores it on the **validation** seeds (``VAL_SEED`` = 50000..., never the eval seeds) twice: with
the bin drawn from the softmax (``sampling="sample"``, the official evaluation) and with the most likely bin
(``"argmax"``). It also records the loss on 1024 training windows. K = 1 makes BeT a regression (one bin, the
offset head does all the work), which separates the transformer trunk from the discretization.

Usage::

    python benchmarks/bet_bins.py --out benchmarks/results/bet_bins/w10_k64.json                 # the grid's BeT
    python benchmarks/bet_bins.py --window 1 --batch 256 --bins 1 --out benchmarks/results/bet_bins/w1_k1.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT / "recipes" / "mcnn_offline"))

import benchmark as B  # noqa: E402
import utils  # noqa: E402


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="door-expert")
    p.add_argument("--demos", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--every", type=int, default=2500)
    p.add_argument("--window", type=int, default=10)
    p.add_argument("--bins", type=int, default=64)
    p.add_argument("--gamma", type=float, default=2.0)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--val-episodes", type=int, default=10)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    over = {"optim.lr": a.lr, "optim.batch_size": a.batch, **B.SMALL_BET_TRUNK, "backbone.gamma": a.gamma,
            "backbone.window": a.window, "backbone.num_bins": a.bins}
    job = dict(cell={"task": a.task, "num_episodes": a.demos}, method="bet", seed=a.seed, steps=a.steps,
               overrides=over, val_episodes=a.val_episodes, snapshots=4, input_norm="none")
    cfg = B._backbone_cfg(job)
    ds = B._dataset(cfg)
    torch.manual_seed(a.seed)
    policy, loss, _ = utils.make_policy("bet", ds, cfg, seed=a.seed)
    rb = utils.make_replay_buffer(ds, cfg, "bet", seed=a.seed)
    record = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(a).items()},
              "command": "python benchmarks/bet_bins.py " + " ".join(sys.argv[1:] if argv is None else argv),
              "versions": {"python": platform.python_version(), "torch": torch.__version__},
              "val_seeds": f"{B.VAL_SEED}..{B.VAL_SEED + a.val_episodes - 1}", "rows": []}

    def eval_fn(step: int) -> dict:
        torch.manual_seed(123)  # the same 1024 windows at every score (this also fixes the batches after it)
        with torch.no_grad():
            out = loss(rb.windows.sample(1024))
        row = {"step": step, **{k: float(v) for k, v in out.items() if k.startswith("loss")}}
        for mode in ("sample", "argmax"):
            policy.sampler.sampling = mode
            result, _ = utils.run_eval(policy, ds, a.val_episodes, B.VAL_SEED, diagnostics=False)
            row[mode] = utils.summarize(result)["score"]
        policy.sampler.sampling = "sample"
        record["rows"].append(row)
        print(json.dumps(row), flush=True)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(record, indent=1))
        return {}

    t = time.perf_counter()
    utils.train_policy(policy, loss, rb, steps=a.steps, lr=a.lr, progress=False, eval_fn=eval_fn,
                       eval_interval=a.every, resume=False, **utils.backbone_optimizer(cfg, "bet"))
    record["seconds"] = time.perf_counter() - t
    a.out.write_text(json.dumps(record, indent=1))
    return record


if __name__ == "__main__":
    main()
