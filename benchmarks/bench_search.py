"""Search benchmarks: fast (approximate) backends against the exact search, and the exact search's cost.

Three parts, every ratio against a baseline measured in the same run; results go to
``benchmarks/results/search.json``:

* ``large``: lookups at B = 1 and B = 1024 against M = 1M memories, D = 8 and D = 45, on
  Gaussian data (the hardest case for an approximate index: no structure), on a bank of robot-like
  trajectories (``_data.py``; queries from unseen episodes) and on door-like states driven by 12
  latent dimensions (see :func:`make_data`). For faiss IVF (nprobe tuned at build
  by leave-one-out, and the smallest nprobe reaching recall 0.99 on the timed queries) and the
  pure-torch IVF: build time, recall of the nearest memory against the exact search on the same
  queries, time per query and the throughput ratio to the exact search
  (:func:`torchrl_mcnn.memories.search.exact_nearest`, and ``nearest_neighbors``, today's ``MemoryBank.lookup``
  path). Target: recall >= 0.99 at >= 10x the exact throughput.
* ``crossover``: single-query time of exact vs faiss over M, giving the M above which
  ``make_index("auto")`` uses faiss (``AUTO_EXACT_MAX_POINTS``).
* ``profile``: the exact lookup at B = 1024, M = 10k, D = 45 (``MemoryBank.lookup``) taken apart
  (``addmm``, ``min``, distance recompute, input checks), against the FLOP bound
  ``2 B M D / peak`` with the peak of a 2048^3 float32 matmul measured in the same run, and the
  faster candidate ``exact_nearest``.

Timings are the best of several repeats, interleaved (the machine may be shared).

Usage::

    python benchmarks/bench_search.py --threads 1   # M = 1M: 14 min on the shared 2-core machine
    python benchmarks/bench_search.py --configs gaussian:8,latent:45   # M = 1M, the two cases that pay off
    python benchmarks/bench_search.py --quick       # M = 100k
    python benchmarks/bench_search.py --only profile,crossover
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from _data import trajectory_dataset  # noqa: E402

from torchrl_mcnn.memories import search  # noqa: E402
from torchrl_mcnn.memories.bank import MemoryBank, nearest_neighbors  # noqa: E402
from torchrl_mcnn.memories.search import (  # noqa: E402
    FaissIndex,
    TorchIVFIndex,
    exact_nearest,
    faiss_available,
    recall_at_1,
)

B_LARGE = 1024


def best_times(
    fns: dict, rounds: int = 10, min_time: float = 0.0, warmup: int = 1, max_time: float = math.inf
) -> dict[str, float]:
    """Best wall time (s) of each callable, measured round-robin so that load hits all alike.

    Stops after ``rounds`` rounds (or ``min_time`` seconds, whichever is later), or after the
    first round that ends past ``max_time`` seconds.
    """
    for _ in range(warmup):
        for f in fns.values():
            f()
    best = {k: math.inf for k in fns}
    start = time.perf_counter()
    i = 0
    while i < rounds or time.perf_counter() - start < min_time:
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            best[k] = min(best[k], time.perf_counter() - t)
        i += 1
        if time.perf_counter() - start > max_time:
            break
    return best


def per_query_time(
    search_one, queries: torch.Tensor, n: int = 100, repeat: int = 3, max_time: float = 1.5
) -> float:
    """Seconds per single-query lookup: best over ``repeat`` passes of ``n`` queries one at a time.

    A pass stops early after ``max_time`` seconds (at least 5 queries).
    """
    qs = [queries[i : i + 1] for i in range(min(n, queries.shape[0]))]
    search_one(qs[0])
    best = math.inf
    for _ in range(repeat):
        t = time.perf_counter()
        done = 0
        for q in qs:
            search_one(q)
            done += 1
            if done >= 5 and time.perf_counter() - t > max_time:
                break
        best = min(best, (time.perf_counter() - t) / done)
    return best


def peak_gflops(size: int = 2048, repeat: int = 10) -> float:
    a, b = torch.randn(size, size), torch.randn(size, size)
    t = best_times({"mm": lambda: a @ b}, rounds=repeat)["mm"]
    return 2 * size**3 / t / 1e9


def make_data(
    kind: str, m: int, d: int, n_queries: int, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(base (m, d), queries (n_queries, d), calibration queries (n_queries, d))``, z-scored.

    ``"gaussian"``: i.i.d. standard normal points and queries. ``"trajectory"``: a bank-like base,
    ``m`` states of 100-step episodes (the robot-like curves of ``_data.py`` sampled every 10th
    step: a bank is ~10% of its dataset), and queries from unseen 1000-step episodes (states
    met at evaluation); the calibration queries come from other unseen episodes. Its dimensions
    are independent curves (90% of the variance takes 39 of 45 principal components). ``"latent"``:
    the same with ``d`` observed dimensions driven by 12 latent ones (a fixed random ``tanh``
    layer, plus 1% noise), which is closer to real robot states: 90% of the variance of the
    human door demos (39-D) lies in 11 components.
    """
    g = torch.Generator().manual_seed(seed)
    if kind == "gaussian":
        return tuple(torch.randn(n, d, generator=g) for n in (m, n_queries, n_queries))
    if kind not in ("trajectory", "latent"):
        raise ValueError(f"unknown data set {kind!r}: expected 'gaussian', 'trajectory' or 'latent'.")
    latent = min(12, d) if kind == "latent" else d
    base, _ = trajectory_dataset(m, latent, episode_len=100, seed=seed)
    held, _ = trajectory_dataset(20_000, latent, episode_len=1000, seed=seed + 1)
    if kind == "latent":
        w = torch.randn(latent, d, generator=g) / math.sqrt(latent)
        base = torch.tanh(base @ w)
        base += 0.01 * torch.randn(base.shape, generator=g)
        held = torch.tanh(held @ w)
        held += 0.01 * torch.randn(held.shape, generator=g)
    loc, scale = base.mean(0), base.std(0, unbiased=False).clamp_min(1e-3)
    held = (held - loc) / scale
    half = held.shape[0] // 2
    pick = torch.randperm(half, generator=g)[:n_queries]
    return ((base - loc) / scale).contiguous(), held[pick].contiguous(), held[half + pick].contiguous()


def loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


# ------------------------------------------------------------------------------------------ large
def _index_row(name, index, base, q, exact_d, t_exact_1, t_exact_b, build_s) -> dict:
    idx, dist = index.search(q, 1)
    rec = recall_at_1(dist, exact_d)
    t1 = per_query_time(lambda x: index.search(x, 1), q)
    tb = best_times({"b": lambda: index.search(q, 1)}, rounds=3, warmup=0, max_time=4.0)["b"]
    row = {
        "backend": name,
        "build_s": build_s,
        "effort": index.effort,
        "tuned_recall_loo": index.tuned_recall,
        "recall": rec,
        "B1_ms": t1 * 1e3,
        "B1024_ms": tb * 1e3,
        "speedup_B1": t_exact_1 / t1,
        "speedup_B1024": t_exact_b / tb,
    }
    row["target_met"] = rec >= 0.99 and min(row["speedup_B1"], row["speedup_B1024"]) >= 10
    return row


def _print_row(r: dict) -> None:
    print(
        f"  {r['backend']:<24} build {r['build_s']:6.1f} s | effort {r['effort']:>4} | recall {r['recall']:.4f} | "
        f"B=1 {r['B1_ms']:8.3f} ms ({r['speedup_B1']:6.1f}x) | B=1024 {r['B1024_ms']:9.1f} ms "
        f"({r['speedup_B1024']:6.1f}x){'  MET' if r['target_met'] else ''}"
    )


def bench_large(m: int, configs: list[tuple[str, int]], torch_ivf: bool) -> list[dict]:
    print(f"\n== lookups against M = {m:,} memories (B = 1 and B = {B_LARGE}) ==")
    rows = []
    nn_ms: dict[int, float] = {}
    for kind, d in configs:
        base, q, q_cal = make_data(kind, m, d, B_LARGE)
        sq = (base * base).sum(-1)
        t = time.perf_counter()
        exact_i = exact_nearest(q, base, sq)
        t_first = time.perf_counter() - t
        exact_d = (q - base[exact_i]).norm(dim=-1)
        tb = best_times({"exact": lambda: exact_nearest(q, base, sq)}, rounds=2, warmup=0)["exact"]  # noqa: B023
        tb = min(tb, t_first)
        t1 = per_query_time(lambda x: exact_nearest(x, base, sq), q)  # noqa: B023
        entry = {
            "data": kind,
            "M": m,
            "D": d,
            "exact_B1_ms": t1 * 1e3,
            "exact_B1024_ms": tb * 1e3,
            "backends": [],
        }
        if d not in nn_ms:
            # today's MemoryBank.lookup batch path (nearest_neighbors), once per D: slow at large M
            t = time.perf_counter()
            nn_i = nearest_neighbors(q, base, 1, sq)[0].squeeze(1)
            nn_ms[d] = (time.perf_counter() - t) * 1e3
            entry["exact_nearest_same_indices_as_nearest_neighbors"] = bool(torch.equal(nn_i, exact_i))
        entry["nearest_neighbors_B1024_ms"] = nn_ms[d]
        print(
            f"{kind}, D = {d}: exact B=1 {t1 * 1e3:.3f} ms, B=1024 {tb * 1e3:.1f} ms (exact_nearest; "
            f"nearest_neighbors, today's lookup path: {nn_ms[d]:.1f} ms)"
        )
        if faiss_available():
            t = time.perf_counter()
            fx = FaissIndex(calibration_size=500)
            fx.build(base)
            build = time.perf_counter() - t
            loo = fx.effort
            r = _index_row("faiss-ivf, leave-one-out", fx, base, q, exact_d, t1, tb, build)
            r["nlist"] = fx._index.nlist
            entry["backends"].append(r)
            _print_row(r)
            t = time.perf_counter()
            fx.tune(q_cal, target_recall=0.99)
            r = _index_row(
                "faiss-ivf, calibrated", fx, base, q, exact_d, t1, tb, build + time.perf_counter() - t
            )
            r["nlist"] = fx._index.nlist
            entry["backends"].append(r)
            _print_row(r)
            sweep = []
            tuned = fx.effort
            points = {max(1, tuned // 4), max(1, tuned // 2), max(1, loo // 2), loo}
            if 2 * tuned <= fx._index.nlist // 4:
                points.add(2 * tuned)
            for e in sorted(points - {tuned}):
                fx.effort = e
                _, dist = fx.search(q, 1)
                tt = best_times({"b": lambda: fx.search(q, 1)}, rounds=2, warmup=0, max_time=2.0)["b"]  # noqa: B023
                sweep.append(
                    {
                        "nprobe": fx.effort,
                        "recall": recall_at_1(dist, exact_d),
                        "B1024_ms": tt * 1e3,
                        "speedup_B1024": tb / tt,
                    }
                )
            fx.effort = tuned
            fx_effort_fraction = tuned / fx._index.nlist
            entry["faiss_nprobe_sweep"] = sweep
            print(
                "  faiss nprobe sweep (B=1024): "
                + ", ".join(
                    f"{s['nprobe']}: recall {s['recall']:.3f} at {s['speedup_B1024']:.1f}x" for s in sweep
                )
            )
            del fx
        worth_it = not faiss_available() or fx_effort_fraction <= 1 / 8
        if torch_ivf and not worth_it:
            print(
                "  torch-ivf: skipped (faiss needs over 1/8 of the cells for recall 0.99: no IVF pays off here)"
            )
        if torch_ivf and worth_it:
            t = time.perf_counter()
            tx = TorchIVFIndex(calibration_queries=q_cal)
            tx.build(base)
            build = time.perf_counter() - t
            r = _index_row("torch-ivf, calibrated", tx, base, q, exact_d, t1, tb, build)
            r["nlist"] = tx._ivf.nlist
            entry["backends"].append(r)
            _print_row(r)
            del tx
        rows.append(entry)
    return rows


# ------------------------------------------------------------------------------------------ crossover
def bench_crossover(sizes: list[int], configs: list[tuple[str, int]]) -> dict:
    print("\n== single-query lookup: exact vs faiss IVF (calibrated to recall 0.99 on other queries) ==")
    out: dict = {"rows": [], "crossover_M": {}}
    if not faiss_available():
        print("faiss is not installed: skipped")
        return out
    for kind, d in configs:
        rows = []
        for m in sizes:
            base, q, q_cal = make_data(kind, m, d, 256, seed=1)
            sq = (base * base).sum(-1)
            fx = FaissIndex(calibration_queries=q_cal)
            fx.build(base)
            exact_d = (q - base[exact_nearest(q, base, sq)]).norm(dim=-1)
            _, dist = fx.search(q, 1)
            t_e = per_query_time(lambda x: exact_nearest(x, base, sq), q, n=200)  # noqa: B023
            t_f = per_query_time(lambda x: fx.search(x, 1), q, n=200)  # noqa: B023
            t_e = min(t_e, per_query_time(lambda x: exact_nearest(x, base, sq), q, n=200))  # noqa: B023
            r = {
                "data": kind,
                "D": d,
                "M": m,
                "exact_B1_ms": t_e * 1e3,
                "faiss_B1_ms": t_f * 1e3,
                "nprobe": fx.effort,
                "nlist": fx._index.nlist,
                "recall": recall_at_1(dist, exact_d),
                "faiss_over_exact": t_f / t_e,
            }
            rows.append(r)
            print(
                f"  {kind:>10} D = {d:>2}, M = {m:>9,}: exact {t_e * 1e3:7.4f} ms | faiss {t_f * 1e3:7.4f} ms "
                f"(nprobe {fx.effort}/{fx._index.nlist}, recall {r['recall']:.3f}) | faiss/exact {t_f / t_e:5.2f}"
            )
        out["rows"] += rows
        # first M where faiss is faster, log-interpolated with the size before it
        cross = None
        for a, b in zip(rows, rows[1:], strict=False):
            ra, rb = math.log(a["faiss_over_exact"]), math.log(b["faiss_over_exact"])
            if ra >= 0 > rb:
                f = ra / (ra - rb)
                cross = math.exp(math.log(a["M"]) + f * (math.log(b["M"]) - math.log(a["M"])))
        if rows and rows[0]["faiss_over_exact"] < 1:
            cross = rows[0]["M"]
        out["crossover_M"][f"{kind}:{d}"] = cross
        where = f"M ~ {round(cross):,}" if cross else f"no M up to {sizes[-1]:,}"
        print(f"  {kind}, D = {d}: faiss beats exact for one query above {where}")
    return out


# ------------------------------------------------------------------------------------------ profile
def bench_profile(b: int = 1024, m: int = 10_000, d: int = 45, rounds: int = 30) -> dict:
    print(f"\n== exact lookup B = {b}, M = {m:,}, D = {d}: where the time goes ==")
    g = torch.Generator().manual_seed(0)
    mem = torch.randn(m, d, generator=g)
    bank = MemoryBank.from_tensors(mem, torch.rand(m, 6, generator=g))
    q = torch.randn(b, d, generator=g)
    _, search_t, sq = bank._search_tensors()
    qn = bank.normalize(q)
    base_t = search_t.t()
    rows = max(1, (1 << 22) // m)  # nearest_neighbors' chunk
    scores = torch.addmm(sq, qn, base_t, alpha=-2.0)
    idx = scores.min(dim=1).indices

    def addmm_chunks():
        for s in range(0, b, rows):
            torch.addmm(sq, qn[s : s + rows], base_t, alpha=-2.0)

    def min_chunks():
        for s in range(0, b, rows):
            scores[s : s + rows].min(dim=1)

    a = torch.randn(2048, 2048)
    a2 = torch.randn(2048, 2048)
    fns = {
        "lookup": lambda: bank.lookup(q),
        "nearest_neighbors": lambda: nearest_neighbors(qn, search_t, 1, sq),
        "exact_nearest": lambda: exact_nearest(qn, search_t, sq),
        "addmm (nearest_neighbors' chunks)": addmm_chunks,
        "min(dim=1) (same chunks)": min_chunks,
        "amin(dim=1) (values only, full)": lambda: scores.amin(dim=1),
        "distance recompute (gather + norm)": lambda: (qn - bank.normed_observations[idx]).norm(dim=-1),
        "check_observation (isfinite etc.)": lambda: bank.check_observation(q),
        "normalize": lambda: bank.normalize(q),
        "gather observation + action": lambda: (bank.observations[idx], bank.actions[idx]),
        "peak matmul 2048^3": lambda: a @ a2,
    }
    assert torch.equal(exact_nearest(qn, search_t, sq), nearest_neighbors(qn, search_t, 1, sq)[0].squeeze(1))
    best = best_times(fns, rounds=rounds)
    peak = 2 * 2048**3 / best.pop("peak matmul 2048^3")
    bound = 2 * b * m * d / peak
    out = {
        "B": b,
        "M": m,
        "D": d,
        "peak_gflops": peak / 1e9,
        "flop_bound_ms": bound * 1e3,
        "ms": {k: v * 1e3 for k, v in best.items()},
        "over_bound": {k: v / bound for k, v in best.items()},
        "exact_nearest_identical_indices": True,
        "exact_nearest_speedup_over_nearest_neighbors": best["nearest_neighbors"] / best["exact_nearest"],
    }
    print(f"peak float32 matmul {peak / 1e9:.0f} GFLOP/s -> FLOP bound 2BMD/peak = {bound * 1e3:.3f} ms")
    for k, v in best.items():
        print(
            f"  {k:<38} {v * 1e3:8.3f} ms  ({v / bound:5.2f}x the bound, {v / best['lookup'] * 100:5.1f}% of lookup)"
        )
    print(
        f"exact_nearest (same indices) is {out['exact_nearest_speedup_over_nearest_neighbors']:.2f}x "
        f"nearest_neighbors; {best['exact_nearest'] / bound:.2f}x the FLOP bound"
    )
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="M = 100k instead of 1M")
    parser.add_argument(
        "--only", default="profile,crossover,large", help="comma list of profile, crossover, large"
    )
    parser.add_argument(
        "--configs",
        default="gaussian:8,gaussian:45,trajectory:45,latent:45",
        help="data:D pairs of the large part (data: gaussian, trajectory, latent)",
    )
    parser.add_argument(
        "--no-torch-ivf", action="store_true", help="skip the pure-torch IVF in the large part"
    )
    parser.add_argument(
        "--threads", type=int, default=None, help="torch and faiss threads (default: torch's)"
    )
    parser.add_argument("--out", default=str(HERE / "results" / "search.json"))
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    parts = set(args.only.split(","))
    m = 100_000 if args.quick else 1_000_000
    faiss_version = None
    if faiss_available():
        import faiss

        faiss_version = faiss.__version__
        faiss.omp_set_num_threads(torch.get_num_threads())
    results: dict = {
        "torch": torch.__version__,
        "faiss": faiss_version,
        "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "quick": args.quick,
        "command": "python benchmarks/bench_search.py" + (" " + " ".join(argv or sys.argv[1:])).rstrip(),
        "auto_exact_max_points": search.AUTO_EXACT_MAX_POINTS,
        "loadavg_start": loadavg(),
    }
    t0 = time.perf_counter()
    if "profile" in parts:
        results["profile"] = bench_profile()
    if "crossover" in parts:
        sizes = [3_000, 10_000, 30_000, 100_000, 300_000]
        results["crossover"] = bench_crossover(sizes, [("gaussian", 8), ("gaussian", 45), ("latent", 45)])
    if "large" in parts:
        configs = [(c.split(":")[0], int(c.split(":")[1])) for c in args.configs.split(",")]
        results["large"] = bench_large(m, configs, not args.no_torch_ivf)
    results["total_s"] = time.perf_counter() - t0
    results["loadavg_end"] = loadavg()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(
        f"\nwrote {out} ({results['total_s']:.0f} s; load average {results['loadavg_start']} -> {results['loadavg_end']})"
    )
    return results


if __name__ == "__main__":
    main()
