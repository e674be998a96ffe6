"""BeT benchmarks: one training step of MCNN+BeT against BeT, and the single-env action latency.

Both trunks: the official one (6 layers, 6 heads, 120 embedding, window 10) and a small CPU one
(4 layers, 4 heads, 72 embedding, window 10, as Chi et al.'s BeT baseline). Batch 256 windows
(every token trained, as the official loss), D = 45, A = 6, K = 64 bins, 10k memories. Ratios
are against BeT measured in the same run; timings are the best of several repeats. Results go to
``benchmarks/results/bet.json``.

Usage::

    python benchmarks/bench_bet.py
    python benchmarks/bench_bet.py --device cuda   # where a GPU is available
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from _data import trajectory_dataset  # noqa: E402
from bench_core import best_time  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from torchrl_mcnn.data.windows import EpisodeWindows  # noqa: E402
from torchrl_mcnn.envs.transforms import MemoryTransform  # noqa: E402
from torchrl_mcnn.memories.builders import build_memories  # noqa: E402
from torchrl_mcnn.modules.bet import BeTActor, MCNNBeTActor  # noqa: E402
from torchrl_mcnn.objectives.bet import BeTLoss, MCNNBeTLoss  # noqa: E402

TRUNKS = {
    "official 6x6x120": dict(n_layer=6, n_head=6, n_embd=120),
    "small 4x4x72": dict(n_layer=4, n_head=4, n_embd=72),
}


def _sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def bench(device: str = "cpu", batch: int = 256, window: int = 10, dim: int = 45, act_dim: int = 6,
          memories: int = 10_000, bins: int = 64) -> list[dict]:
    obs, act = trajectory_dataset(memories * 10, dim, act_dim)
    act = act.clamp(-1, 1)
    n = obs.shape[0]
    data = TensorDict({"observation": obs, "action": act, "episode": torch.arange(n) // 1000}, [n])
    bank = build_memories(obs, act, method="random", num_memories=memories, seed=0)
    # the recipe's way: every step's nearest memory written once (MemoryTransform), gathered with the windows
    annotated = MemoryTransform(bank)(data.clone())
    windows = EpisodeWindows(annotated, window)
    g = torch.Generator().manual_seed(0)
    sample = windows.sample(batch, g).to(device)
    single = TensorDict({"observation_window": sample["observation_window"][0]}, []).to(device)
    rows = []
    print(f"\n== BeT vs MCNN+BeT, batch {batch} windows of {window}, D = {dim}, A = {act_dim}, K = {bins}, "
          f"{memories:,} memories, device {device} ==")
    print(f"{'trunk':>18} | {'BeT ms':>8} {'MCNN+BeT ms':>12} {'ratio':>6} | {'searching ms':>12} {'ratio':>6} | "
          f"{'BeT act ms':>10} {'MCNN act ms':>11}")
    for name, trunk in TRUNKS.items():
        torch.manual_seed(0)
        kw = dict(num_bins=bins, window=window, seed=0, **trunk)
        bet = BeTActor.from_data(obs, act, **kw).to(device)
        mcnn = MCNNBeTActor.from_data(bank, obs, act, **kw).to(device)

        def make_step(loss):
            opt = torch.optim.AdamW(loss.parameters(), lr=1e-4)

            def step():
                out = loss(sample)
                opt.zero_grad()
                (out["loss_bin"] + out["loss_offset"]).backward()
                opt.step()
                _sync(device)

            return step

        t_bet = best_time(make_step(BeTLoss(bet)), repeat=10, warmup=2, min_time=1.0)
        t_mcnn = best_time(make_step(MCNNBeTLoss(mcnn, reuse_memory_keys=True)), repeat=10, warmup=2, min_time=1.0)
        t_search = best_time(make_step(MCNNBeTLoss(mcnn)), repeat=10, warmup=2, min_time=1.0)
        bet.eval(), mcnn.eval()

        def act_fn(actor):
            def f():
                with torch.no_grad():
                    actor(single.clone())
                _sync(device)
            return f

        lat_bet = best_time(act_fn(bet), repeat=50, warmup=5, min_time=0.5)
        lat_mcnn = best_time(act_fn(mcnn), repeat=50, warmup=5, min_time=0.5)
        row = {
            "trunk": name, **trunk, "window": window, "batch": batch, "device": device,
            "bet_step_ms": t_bet * 1e3, "mcnn_bet_step_ms": t_mcnn * 1e3, "ratio": t_mcnn / t_bet,
            "mcnn_bet_searching_step_ms": t_search * 1e3, "searching_ratio": t_search / t_bet,
            "bet_action_ms": lat_bet * 1e3, "mcnn_bet_action_ms": lat_mcnn * 1e3,
            "action_ratio": lat_mcnn / lat_bet, "target_le_1.3x": t_mcnn / t_bet <= 1.3,
        }
        rows.append(row)
        print(f"{name:>18} | {row['bet_step_ms']:8.1f} {row['mcnn_bet_step_ms']:12.1f} {row['ratio']:6.2f} | "
              f"{row['mcnn_bet_searching_step_ms']:12.1f} {row['searching_ratio']:6.2f} | "
              f"{row['bet_action_ms']:10.2f} {row['mcnn_bet_action_ms']:11.2f}")
    return rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", default=str(HERE / "results" / "bet.json"))
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads (1 on a loaded 2-core machine: 2-thread kernels stall there)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    results = {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "command": " ".join(["python benchmarks/bench_bet.py", *(argv if argv is not None else sys.argv[1:])]),
        "variant": "MCNNBeTActor + MCNNBeTLoss(reuse_memory_keys=True: per-token memories precomputed by "
                   "MemoryTransform and gathered with the windows) vs BeTActor + BeTLoss; 'searching' looks up "
                   "every token's memory at each step",
        "train": bench(args.device),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"\nwrote {out}")
    return results


if __name__ == "__main__":
    main()
