"""Core benchmarks: nearest-memory lookup, memory building, one training step.

Every figure is printed beside a baseline measured in the same run, and all of them are written
to ``benchmarks/results/core.json``. Timings are the best of several repeats (the machine may be
shared).

Usage::

    python benchmarks/bench_core.py            # full sizes (1M x 45 builds: a few minutes)
    python benchmarks/bench_core.py --quick    # small builds (100k x 45, K = 10k)
    python benchmarks/bench_core.py --only lookup,train
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from _data import trajectory_dataset  # noqa: E402

from torchrl_mcnn.memories import builders  # noqa: E402
from torchrl_mcnn.memories.bank import MemoryBank, nearest_neighbors  # noqa: E402


def best_times(*fns, repeat: int = 20, warmup: int = 3, min_time: float = 0.0) -> list[float]:
    """Best wall time in seconds of each of ``fns`` over ``repeat`` rounds (after ``warmup``), calling them in turn.

    With several functions, for a ratio on a shared machine: they see the same load at the same moments, where
    timings taken one after the other can fall in a quiet and a busy stretch.
    """
    for _ in range(warmup):
        for fn in fns:
            fn()
    best = [float("inf")] * len(fns)
    start = time.perf_counter()
    i = 0
    while i < repeat or (time.perf_counter() - start) < min_time:
        for j, fn in enumerate(fns):
            t = time.perf_counter()
            fn()
            best[j] = min(best[j], time.perf_counter() - t)
        i += 1
    return best


def best_time(fn, repeat: int = 20, warmup: int = 3, min_time: float = 0.0) -> float:
    """Best wall time of ``fn()`` in seconds over ``repeat`` runs (after ``warmup``)."""
    return best_times(fn, repeat=repeat, warmup=warmup, min_time=min_time)[0]


def paired_best_time(fn_a, fn_b, repeat: int = 30, warmup: int = 3, min_time: float = 0.0) -> tuple[float, float]:
    """Best wall times ``(a, b)`` of two functions timed in alternation (see :func:`best_times`)."""
    a, b = best_times(fn_a, fn_b, repeat=repeat, warmup=warmup, min_time=min_time)
    return a, b


# ------------------------------------------------------------------------------------------ lookup
def bench_lookup(dim: int = 45) -> list[dict]:
    print(f"\n== nearest-memory lookup (MemoryBank.lookup, exact), D = {dim} ==")
    print(
        f"{'B':>6} {'M':>7} | {'lookup ms':>10} {'matmul ms':>10} {'ratio':>6} | {'cdist ms':>9} {'speedup':>8}"
    )
    rows = []
    g = torch.Generator().manual_seed(0)
    for m in (1_000, 10_000, 100_000):
        mem = torch.randn(m, dim, generator=g)
        bank = MemoryBank.from_tensors(mem, torch.rand(m, 6, generator=g))
        normed = bank.normalize(mem)
        for b in (1, 256, 1024):
            q = torch.randn(b, dim, generator=g)
            reps = 200 if b * m <= 1e6 else (30 if b * m <= 3e7 else 8)
            t_lookup = best_time(lambda: bank.lookup(q), reps)  # noqa: B023
            t_mm = best_time(lambda: q @ normed.T, reps)  # noqa: B023
            t_cdist = best_time(lambda: torch.cdist(q, normed).argmin(1), reps)  # noqa: B023
            rows.append(
                {
                    "B": b,
                    "M": m,
                    "D": dim,
                    "lookup_ms": t_lookup * 1e3,
                    "matmul_ms": t_mm * 1e3,
                    "lookup_over_matmul": t_lookup / t_mm,
                    "cdist_argmin_ms": t_cdist * 1e3,
                    "cdist_over_lookup": t_cdist / t_lookup,
                }
            )
            print(
                f"{b:>6} {m:>7} | {t_lookup * 1e3:>10.4f} {t_mm * 1e3:>10.4f} {t_lookup / t_mm:>6.2f} | "
                f"{t_cdist * 1e3:>9.4f} {t_cdist / t_lookup:>7.2f}x"
            )
    return rows


# ------------------------------------------------------------------------------------------ build
def bench_build(n: int, k: int, dim: int = 45, kmeans_iter: int = 10) -> dict:
    print(f"\n== memory building: N = {n:,} x {dim}, K = {k:,} (trajectory-like synthetic data) ==")
    obs, _ = trajectory_dataset(n, dim)
    z = ((obs - obs.mean(0)) / obs.std(0, unbiased=False).clamp_min(1e-3)).contiguous()
    out: dict = {"N": n, "K": k, "D": dim}

    # baseline: exact search of a 10k-sample subset against K points, extrapolated to all N samples
    g = torch.Generator().manual_seed(0)
    sub = z[torch.randperm(n, generator=g)[:10_000]]
    nodes0 = z[torch.randperm(n, generator=g)[:k]].clone()
    t_sub = best_time(lambda: nearest_neighbors(sub, nodes0, 2), repeat=2, warmup=0)
    t_exact_pass = t_sub * n / sub.shape[0]
    out["baseline_exact_pass_s"] = t_exact_pass
    print(
        f"baseline: one exact (fp32, chunked addmm) s1/s2 search of all {n:,} samples over {k:,} nodes "
        f"= {t_exact_pass:.1f} s (measured on 10k samples, x{n // 10_000})"
    )

    t = time.perf_counter()
    nodes, info = builders.neural_gas(z, k, seed=0, return_info=True)
    t_ng = time.perf_counter() - t
    t = time.perf_counter()
    idx = builders.snap_to_data(nodes, z, generator=torch.Generator().manual_seed(1))
    t_snap = time.perf_counter() - t
    total = t_ng + t_snap
    # IVF quality on the final nodes: recall of s1 against the exact search
    probe = z[torch.randperm(n, generator=g)[:2000]]
    ivf = builders.IVFIndex(nodes.clone(), generator=torch.Generator().manual_seed(0))
    approx, _ = ivf.search(probe, 2, 8)
    exact, _ = nearest_neighbors(probe, nodes, 2)
    recall = float((approx[:, 0] == exact[:, 0]).float().mean())
    qe_nodes = builders.quantization_error(probe, nodes)
    qe_mem = builders.quantization_error(probe, z[idx])
    qe_rand = builders.quantization_error(probe, nodes0)
    out["neural_gas"] = {
        "epoch_s": t_ng,
        "snap_s": t_snap,
        "total_s": total,
        "over_exact_pass": total / t_exact_pass,
        "ivf_recall_s1": recall,
        "distinct": int(idx.unique().numel()),
        "qe_nodes": qe_nodes,
        "qe_memories": qe_mem,
        "qe_random": qe_rand,
        "search": info["search"],
        "chunk_size": info["chunk_size"],
    }
    print(
        f"neural gas: epoch {t_ng:.1f} s + snap {t_snap:.1f} s = {total:.1f} s "
        f"({total / t_exact_pass:.2f}x the exact-search baseline; target <= 60 s: "
        f"{'MET' if total <= 60 else 'NOT MET'}); IVF s1 recall {recall:.3f}; "
        f"quantization error nodes {qe_nodes:.3f}, memories {qe_mem:.3f}, random {qe_rand:.3f}"
    )

    t = time.perf_counter()
    centers, kinfo = builders.kmeans(z, k, seed=0, n_iter=kmeans_iter, return_info=True)
    t_km = time.perf_counter() - t
    t = time.perf_counter()
    kidx = builders.snap_to_data(centers, z, generator=torch.Generator().manual_seed(1))
    t_ksnap = time.perf_counter() - t
    out["kmeans"] = {
        "fit_s": t_km,
        "snap_s": t_ksnap,
        "total_s": t_km + t_ksnap,
        "iterations": kinfo["iterations"],
        "over_exact_pass": (t_km + t_ksnap) / t_exact_pass,
        "qe_centers": builders.quantization_error(probe, centers),
        "qe_memories": builders.quantization_error(probe, z[kidx]),
    }
    print(
        f"k-means: fit {t_km:.1f} s ({kinfo['iterations']} Lloyd iterations) + snap {t_ksnap:.1f} s = "
        f"{t_km + t_ksnap:.1f} s ({(t_km + t_ksnap) / t_exact_pass:.2f}x the baseline); "
        f"quantization error centers {out['kmeans']['qe_centers']:.3f}, memories {out['kmeans']['qe_memories']:.3f}"
    )
    return out


# ------------------------------------------------------------------------------------------ train
def bench_train(batch: int = 256, dim: int = 45, act_dim: int = 6, memories: int = 10_000) -> dict:
    print(f"\n== one training step, batch {batch}, D = {dim}, A = {act_dim}, {memories:,} memories ==")
    from tensordict import TensorDict
    from torchrl.objectives import BCLoss

    g = torch.Generator().manual_seed(0)
    obs, act = trajectory_dataset(memories * 10, dim, act_dim)
    bank = builders.build_memories(obs, act, method="random", num_memories=memories, seed=0)
    data = TensorDict({"observation": obs[:batch], "action": act[:batch]}, [batch])

    def make_step(loss_module):
        opt = torch.optim.Adam(loss_module.parameters(), lr=1e-3)

        def step():
            loss = loss_module(data)
            total = sum(v for k, v in loss.items() if k.startswith("loss_"))
            opt.zero_grad()
            total.backward()
            opt.step()

        return step

    from torchrl_mcnn.envs.transforms import MemoryTransform
    from torchrl_mcnn.modules.mcnn import MCNNActor
    from torchrl_mcnn.modules.mlp import MLPBCActor
    from torchrl_mcnn.objectives.mcnn import MCNNLoss

    # baseline, MLP-BC: the same 256-256 MLP on z-scored observations with a tanh head, torchrl BCLoss (MSE)
    torch.manual_seed(0)
    bc_actor = MLPBCActor(bank.loc, bank.scale, act_dim)
    bc_step = make_step(BCLoss(bc_actor, loss_function="mse"))
    # MCNN as the recipe trains it: each sample's nearest memory precomputed once by MemoryTransform
    # (stored with the data in the replay buffer), the loss reusing those keys
    torch.manual_seed(0)
    mcnn_actor = MCNNActor(bank, action_low=-1.0, action_high=1.0)
    annotated = MemoryTransform(bank)(data.clone())
    opt = torch.optim.Adam(mcnn_actor.parameters(), lr=1e-3)
    reuse_loss = MCNNLoss(mcnn_actor, reuse_memory_keys=True)

    def mcnn_step():
        loss = reuse_loss(annotated)
        opt.zero_grad()
        loss["loss_bc"].backward()
        opt.step()

    # MCNN searching the bank at every step (no precomputation)
    search_step = make_step(MCNNLoss(mcnn_actor))
    del g
    t_bc = best_time(bc_step, repeat=50, warmup=5, min_time=1.0)
    t_mcnn = best_time(mcnn_step, repeat=50, warmup=5, min_time=1.0)
    t_search = best_time(search_step, repeat=30, warmup=3, min_time=1.0)
    ratio = t_mcnn / t_bc
    print(
        f"MLP-BC step {t_bc * 1e3:.3f} ms | MCNN step (precomputed memory keys) {t_mcnn * 1e3:.3f} ms | ratio "
        f"{ratio:.2f} (target <= 1.3: {'MET' if ratio <= 1.3 else 'NOT MET'}) | MCNN step searching {memories:,} "
        f"memories every step {t_search * 1e3:.3f} ms ({t_search / t_bc:.2f}x)"
    )
    return {
        "batch": batch,
        "memories": memories,
        "variant": "MCNNActor + MCNNLoss(reuse_memory_keys=True) vs MLPBCActor + BCLoss(mse)",
        "mlp_bc_ms": t_bc * 1e3,
        "mcnn_ms": t_mcnn * 1e3,
        "ratio": ratio,
        "mcnn_search_every_step_ms": t_search * 1e3,
        "search_every_step_ratio": t_search / t_bc,
    }


def lookup_targets(rows: list[dict]) -> dict:
    r1 = next(r for r in rows if r["B"] == 1024 and r["M"] == 10_000)
    r2 = next(r for r in rows if r["B"] == 1 and r["M"] == 10_000)
    t = {
        "lookup_B1024_M10k_within_2x_matmul": r1["lookup_over_matmul"] <= 2.0,
        "lookup_B1_M10k_le_0.15ms": r2["lookup_ms"] <= 0.15,
    }
    print(
        f"targets: B=1024,M=10k lookup/matmul = {r1['lookup_over_matmul']:.2f} (<= 2: "
        f"{'MET' if t['lookup_B1024_M10k_within_2x_matmul'] else 'NOT MET'}); B=1,M=10k lookup = "
        f"{r2['lookup_ms']:.4f} ms (<= 0.15: {'MET' if t['lookup_B1_M10k_le_0.15ms'] else 'NOT MET'})"
    )
    return t


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="small builds: N = 100k, K = 10k")
    parser.add_argument("--only", default="lookup,build,train", help="comma list of lookup, build, train")
    parser.add_argument("--out", default=str(HERE / "results" / "core.json"))
    args = parser.parse_args(argv)
    parts = set(args.only.split(","))
    results: dict = {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "quick": args.quick,
        "command": "python benchmarks/bench_core.py" + (" --quick" if args.quick else ""),
    }
    if "lookup" in parts:
        results["lookup"] = bench_lookup()
        results["lookup_targets"] = lookup_targets(results["lookup"])
    if "build" in parts:
        n, k = (100_000, 10_000) if args.quick else (1_000_000, 100_000)
        results["build"] = bench_build(n, k)
        results["build"]["neural_gas_target_le_60s"] = results["build"]["neural_gas"]["total_s"] <= 60.0
    if "train" in parts:
        results["train"] = bench_train()
        results["train"]["target_le_1.3x"] = results["train"]["ratio"] <= 1.3
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"\nwrote {out}")
    return results


if __name__ == "__main__":
    main()
