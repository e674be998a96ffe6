"""Is our MLP-BC as strong as the best peer's? d3rlpy's BC against ours, on *validation* episode seeds only.

    pip install --target /tmp/d3 --no-deps d3rlpy==2.8.1 gym==0.26.2 ...   # not a project dependency
    PYTHONPATH=/tmp/d3 python benchmarks/peer_bc.py --task door-expert --num-episodes 10 --seeds 0 1 2

Rows (``--rows``):

* ``d3rlpy``: d3rlpy 2.8.1 ``BCConfig(learning_rate=3e-4, batch_size=256)`` (256-256 ReLU, tanh head, Adam, no
  observation scaler: its defaults), ``fit(n_steps=10000)``, on our first ``N`` demos (the last step of each demo
  marked a timeout, as Minari stores them), its ``squashed_mu`` evaluated by our :func:`evaluate`.
* ``plain``: our ``MLPBCActor`` (input ``none``) trained by a bare loop that samples indices with numpy as d3rlpy does
  and takes ``F.mse_loss``: the same recipe as d3rlpy's, in our modules, without torchrl's ``BCLoss`` and replay buffer.
* ``none`` / ``isotropic`` / ``zscore`` / ``zscore_clip``: our ``MLPBCActor`` with that ``input_norm``, trained with
  torchrl's ``BCLoss`` and a ``TensorDictReplayBuffer`` (as ``benchmarks/input_norm.py`` and the recipe).

Every row is scored on validation seeds (``--val-seed``, default 50000), never on the evaluation seeds of
``docs/results.md`` (10000, ...), so a default chosen from these figures is not tuned on the numbers we report.
``--eval-seeds`` instead scores on the evaluation seeds (100 episodes from 10000, as every grid row): a baseline
row for the report, run after the defaults were fixed; its rows carry ``"seeds_kind": "eval"`` and no default is
chosen from them.
Rows go to ``benchmarks/results/peer_bc.jsonl`` (one JSON object per line; finished rows are skipped on a rerun).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
OURS = ("none", "isotropic", "zscore", "zscore_clip")
EVAL_SEED, EVAL_EPISODES = 10_000, 100  # recipes/benchmark.py's eval seeds and Adroit episodes


def train_d3rlpy(obs, act, episode, seed: int, steps: int):
    try:
        import d3rlpy
    except ImportError as err:
        raise SystemExit(
            f"peer_bc: the d3rlpy row needs d3rlpy 2.8.1 ({err}); install it outside the project venv, e.g. "
            "`pip install --target /tmp/d3 --no-deps d3rlpy==2.8.1 gym==0.26.2 structlog colorama dataclasses-json "
            "marshmallow typing-inspect mypy-extensions scikit-learn scipy narwhals` and run with PYTHONPATH=/tmp/d3"
        ) from None
    from tensordict.nn import TensorDictModule

    d3rlpy.seed(seed)
    ep = episode.numpy()
    timeouts = np.zeros(len(ep))
    timeouts[np.r_[np.nonzero(np.diff(ep))[0], len(ep) - 1]] = 1.0  # each demo's last step
    data = d3rlpy.dataset.MDPDataset(obs.numpy(), act.numpy(), np.zeros(len(ep)), np.zeros(len(ep)), timeouts=timeouts)
    bc = d3rlpy.algos.BCConfig(learning_rate=3e-4, batch_size=256).create(device="cpu:0")
    bc.fit(data, n_steps=steps, n_steps_per_epoch=steps, show_progress=False, save_interval=10**9,
           logger_adapter=d3rlpy.logging.NoopAdapterFactory())

    class Squashed(torch.nn.Module):  # d3rlpy's predict(): tanh of the policy's mean
        def __init__(self, policy):
            super().__init__()
            self.policy = policy

        def forward(self, o):
            return self.policy(o).squashed_mu

    return TensorDictModule(Squashed(bc.impl.modules.imitator), ["observation"], ["action"])


def train_ours(obs, act, norm: str, seed: int, steps: int, low, high, bare: bool):
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
    from torchrl.objectives import BCLoss

    from torchrl_mcnn.modules.mlp import MLPBCActor
    from torchrl_mcnn.modules.normalization import input_normalization

    torch.manual_seed(seed)
    np.random.seed(seed)
    loc, scale, clip = input_normalization(obs, norm)
    actor = MLPBCActor(loc, scale, act.shape[-1], action_low=low, action_high=high, input_clip=clip)
    optim = torch.optim.Adam(actor.parameters(), lr=3e-4)
    if bare:
        for _ in range(steps):
            idx = torch.from_numpy(np.random.randint(len(obs), size=256))
            pred = actor(TensorDict({"observation": obs[idx]}, [256]))["action"]
            loss = torch.nn.functional.mse_loss(pred, act[idx])
            optim.zero_grad()
            loss.backward()
            optim.step()
        return actor
    loss_mod = BCLoss(actor, loss_function="mse")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(len(obs)), sampler=RandomSampler(), batch_size=256)
    rb.extend(TensorDict({"observation": obs, "action": act}, [len(obs)]))
    for _ in range(steps):
        out = loss_mod(rb.sample())
        optim.zero_grad()
        out["loss_bc"].backward()
        optim.step()
    return actor


def summary(rows: list[dict]) -> list[str]:
    """``row: mean +- se over seeds (n seeds; per-seed means)`` for each row name, in a stable order."""
    lines = []
    names = sorted({r["row"] for r in rows}, key=lambda n: (n not in ("d3rlpy", "plain"), n))
    for name in names:
        vals = [r["score"] for r in sorted(rows, key=lambda r: r["seed"]) if r["row"] == name]
        mean = sum(vals) / len(vals)
        se = (sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)) ** 0.5 / math.sqrt(len(vals)) if len(vals) > 1 else float("nan")
        lines.append(f"{name:12s} {mean:6.1f} +- {se:4.1f} over {len(vals)} seeds ({', '.join(f'{v:.1f}' for v in vals)})")
    return lines


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="door-expert")
    p.add_argument("--num-episodes", type=int, default=None, help="keep the first N demos (default 10 without --num-steps)")
    p.add_argument("--num-steps", type=int, default=None, help="or the first N transitions (PointMaze)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--rows", nargs="+", default=["d3rlpy", "plain", *OURS], choices=["d3rlpy", "plain", *OURS])
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--episodes", type=int, default=50, help="validation episodes per policy")
    p.add_argument("--val-seed", type=int, default=50_000)
    p.add_argument("--eval-seeds", action="store_true",
                   help=f"score on the evaluation seeds ({EVAL_SEED}..., {EVAL_EPISODES} episodes) instead: report "
                        "rows only, never a basis for a default")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "peer_bc.jsonl")
    p.add_argument("--summary-only", action="store_true")
    args = p.parse_args(argv)
    if args.num_episodes is None and args.num_steps is None:
        args.num_episodes = 10
    if args.val_seed < 50_000:
        raise SystemExit("peer_bc: --val-seed must be >= 50000 (validation seeds); for the eval seeds pass --eval-seeds")
    kind = "eval" if args.eval_seeds else "validation"
    if args.eval_seeds:
        args.val_seed, args.episodes = EVAL_SEED, EVAL_EPISODES
    os.environ.setdefault("MINARI_DATASETS_PATH", str(ROOT / "data_cache" / "minari"))
    torch.set_num_threads(1)
    rows = [json.loads(line) for line in args.out.read_text().splitlines() if line.strip()] if args.out.exists() else []
    cell = [r for r in rows if r["task"] == args.task and r["num_episodes"] == args.num_episodes
            and r.get("num_steps") == args.num_steps and r["steps"] == args.steps and r["eps"] == args.episodes and r["val_seed"] == args.val_seed
            and r.get("seeds_kind", "validation") == kind]
    if not args.summary_only:
        from torchrl_mcnn.data import load_minari_tensordict
        from torchrl_mcnn.data.loading import load_minari_dataset
        from torchrl_mcnn.envs.factory import make_env
        from torchrl_mcnn.evaluation import evaluate
        from torchrl_mcnn.tasks import TASKS

        task = TASKS[args.task]
        td = load_minari_tensordict(task.dataset_id, num_episodes=args.num_episodes)
        if args.num_steps is not None:
            if args.num_steps > td.shape[0]:
                raise SystemExit(f"peer_bc: --num-steps {args.num_steps} but {task.dataset_id} holds {td.shape[0]}")
            td = td[: args.num_steps]
        meta = load_minari_dataset(task.dataset_id).storage.metadata  # PointMaze's references live here
        refs = dict(ref_min=meta.get("ref_min_score", task.ref_min_score), ref_max=meta.get("ref_max_score", task.ref_max_score))
        obs, act = td["observation"], td["action"]
        env = make_env(task)
        low, high = env.action_spec.space.low, env.action_spec.space.high
        done = {(r["row"], r["seed"]) for r in cell}
        for name in args.rows:
            for seed in args.seeds:
                if (name, seed) in done:
                    continue
                t0 = time.perf_counter()
                if name == "d3rlpy":
                    actor = train_d3rlpy(obs, act, td["episode"], seed, args.steps)
                else:
                    actor = train_ours(obs, act, "none" if name == "plain" else name, seed, args.steps, low, high,
                                       bare=name == "plain")
                train_s = time.perf_counter() - t0
                result = evaluate(actor, task, episodes=args.episodes, seed=args.val_seed, env=env, **refs)
                row = {"task": args.task, "num_episodes": args.num_episodes, "num_steps": args.num_steps, "row": name,
                       "seed": seed,
                       "steps": args.steps, "eps": args.episodes, "val_seed": args.val_seed, "seeds_kind": kind,
                       "score": float(result.normalized_mean), "success_rate": result.success_rate, "train_s": train_s}
                cell.append(row)
                args.out.parent.mkdir(parents=True, exist_ok=True)
                with args.out.open("a") as f:
                    f.write(json.dumps(row) + "\n")
                sys.stdout.write(f"{name} seed {seed}: {row['score']:.1f} ({train_s:.0f} s training)\n")
                sys.stdout.flush()
        env.close()
    sys.stdout.write("\n".join(summary(cell)) + "\n")


if __name__ == "__main__":
    main()
