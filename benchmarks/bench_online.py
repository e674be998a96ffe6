"""Online fine-tuning benchmarks: one RL update with the MCNN actor vs an MLP actor, and bank growth.

Every figure is printed beside a baseline measured in the same run, and all of them are written
to ``benchmarks/results/online.json``. Timings are the best of several repeats (the machine may be
shared).

* **update**: one optimisation step (loss forward, backward, Adam step, target update) at batch 256
  under the same torchrl loss, the MCNN actor against an MLP actor of the same size (256-256):
  ``TD3BCLoss`` with the deterministic actors, ``SACLoss`` with the probabilistic ones (the same
  :class:`~torchrl_mcnn.modules.probabilistic.MCNNTruncatedNormal` head for both). Door-sized
  data (D = 39, A = 28), 2,000 memories. Target: ratio <= 1.3.
* **growth**: adding 1,000 transitions to a 100k-memory bank with :meth:`MemoryBank.add`, search
  state included (exact backend: the z-scored rows and norms are written, the next lookup needs
  nothing else), against rebuilding the bank with ``set_memories`` (the only way before). The
  approximate backends (faiss IVF, torch IVF) update their index inside ``add``
  (``SearchIndex.update_rows``: the written rows move to their nearest cells), so the next lookup
  costs what a cached one does; both are reported. Target: add, index included, <= 50 ms.

Usage::

    python benchmarks/bench_online.py
    python benchmarks/bench_online.py --only growth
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

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from _data import trajectory_dataset  # noqa: E402
from bench_core import best_time, paired_best_time  # noqa: E402

from torchrl_mcnn.memories.bank import MemoryBank  # noqa: E402


def _data(n: int, dim: int, act_dim: int, seed: int = 0):
    from tensordict import TensorDict

    obs, act = trajectory_dataset(n + 1, dim, act_dim, seed=seed)
    act = act.clamp(-1, 1)
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": obs[:-1], "action": act[:-1],
            "next": {
                "observation": obs[1:], "reward": torch.randn(n, 1, generator=g),
                "done": torch.zeros(n, 1, dtype=torch.bool), "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def bench_update(batch: int = 256, memories: int = 2_000, dim: int = 39, act_dim: int = 28) -> dict:
    from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule, TensorDictSequential
    from torchrl.data import Bounded
    from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
    from torchrl.objectives import SACLoss, SoftUpdate, TD3BCLoss

    from torchrl_mcnn.memories.builders import build_memories
    from torchrl_mcnn.modules.mcnn import MCNNActor
    from torchrl_mcnn.modules.probabilistic import MCNNTruncatedNormal, ProbabilisticMCNNActor, share_memories

    print(f"\n== one online update, batch {batch}, D = {dim}, A = {act_dim}, {memories:,} memories ==")
    data = _data(20_000, dim, act_dim)
    bank = build_memories(data["observation"], data["action"], method="random", num_memories=memories, seed=0)
    g = torch.Generator().manual_seed(1)
    batches = [data[torch.randint(0, data.shape[0], (batch,), generator=g)].clone() for _ in range(8)]
    spec = Bounded(-1.0, 1.0, shape=(act_dim,))

    def q_net():
        class Q(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.m = MLP(in_features=dim + act_dim, out_features=1, num_cells=[256, 256])

            def forward(self, o, a):
                return self.m(torch.cat([o, a], -1))

        return ValueOperator(Q(), in_keys=["observation", "action"])

    def mlp_module(out_key):
        net = torch.nn.Sequential(MLP(in_features=dim, out_features=act_dim, num_cells=[256, 256]), torch.nn.Tanh())
        return TensorDictModule(net, in_keys=["observation"], out_keys=[out_key])

    def make_step(loss, updater):
        opt = torch.optim.Adam(loss.parameters(), lr=3e-4)
        state = {"i": 0}

        def step():
            td = batches[state["i"] % len(batches)]
            state["i"] += 1
            out = loss(td)
            total = sum(v for k, v in out.items() if k.startswith("loss_"))
            opt.zero_grad()
            total.backward()
            opt.step()
            updater.step()

        return step

    results = {"batch": batch, "memories": memories, "D": dim, "A": act_dim}
    # TD3+BC: deterministic actors. Both steps alternate in one timing loop (paired_best_time), so a
    # change in the machine's load hits both alike.
    torch.manual_seed(0)
    mlp_td3 = TD3BCLoss(mlp_module("action"), q_net(), action_spec=spec)
    torch.manual_seed(0)
    mcnn_td3 = TD3BCLoss(MCNNActor(bank, action_spec=spec), q_net(), action_spec=spec)
    share_memories(mcnn_td3)
    t_mlp, t_mcnn = paired_best_time(make_step(mlp_td3, SoftUpdate(mlp_td3, tau=0.005)),
                                     make_step(mcnn_td3, SoftUpdate(mcnn_td3, tau=0.005)),
                                     repeat=30, warmup=3, min_time=2.0)
    results["td3bc"] = {"mlp_ms": t_mlp * 1e3, "mcnn_ms": t_mcnn * 1e3, "ratio": t_mcnn / t_mlp}
    # SAC: probabilistic actors, the same distribution head
    torch.manual_seed(0)
    mlp_prob = ProbabilisticActor(
        TensorDictSequential(
            mlp_module("loc"),
            TensorDictModule(AddStateIndependentNormalScale(act_dim, scale_mapping="biased_softplus_0.3"),
                             in_keys=["loc"], out_keys=["loc", "scale"]),
        ),
        in_keys=["loc", "scale"], spec=spec, distribution_class=MCNNTruncatedNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
    )
    mlp_sac = SACLoss(mlp_prob, q_net())
    torch.manual_seed(0)
    mcnn_sac = SACLoss(ProbabilisticMCNNActor(MCNNActor(bank, action_spec=spec, out_key="loc")), q_net())
    t_mlp_sac, t_mcnn_sac = paired_best_time(make_step(mlp_sac, SoftUpdate(mlp_sac, tau=0.005)),
                                             make_step(mcnn_sac, SoftUpdate(mcnn_sac, tau=0.005)),
                                             repeat=30, warmup=3, min_time=2.0)
    results["sac"] = {"mlp_ms": t_mlp_sac * 1e3, "mcnn_ms": t_mcnn_sac * 1e3, "ratio": t_mcnn_sac / t_mlp_sac}
    for name in ("td3bc", "sac"):
        r = results[name]
        r["target_le_1.3x"] = r["ratio"] <= 1.3
        print(
            f"{name:>6}: MLP actor {r['mlp_ms']:.2f} ms | MCNN actor {r['mcnn_ms']:.2f} ms | ratio {r['ratio']:.2f} "
            f"(target <= 1.3: {'MET' if r['target_le_1.3x'] else 'NOT MET'})"
        )
    return results


def bench_growth(m: int = 100_000, add: int = 1_000, dim: int = 39, act_dim: int = 28) -> dict:
    print(f"\n== adding {add:,} transitions to a {m:,}-memory bank (D = {dim}) ==")
    obs, act = trajectory_dataset(m + 20 * add, dim, act_dim, seed=0)
    base_obs, base_act = obs[:m], act[:m]
    new = [(obs[m + i * add: m + (i + 1) * add], act[m + i * add: m + (i + 1) * add]) for i in range(20)]
    queries = obs[m:m + 256] + 0.01
    out: dict = {"M": m, "added": add, "D": dim}

    bank = MemoryBank.from_tensors(base_obs, base_act)
    bank.set_capacity(m + 10 * add)
    state = {"i": 0}

    def add_once():
        o, a = new[state["i"] % len(new)]
        state["i"] += 1
        bank.add(o, a)

    t_add = best_time(add_once, repeat=20, warmup=2)
    # the search state is fresh after add: the next lookup does no derived-state work (checked here)
    bank.lookup(queries)
    key = bank._derived_key
    add_once()
    assert bank._derived_key == bank._state_key(), "add left the search state stale"
    t_lookup_after = best_time(lambda: bank.lookup(queries), repeat=10, warmup=1)
    exact = torch.cdist(bank.normalize(queries), bank.normed_observations[: bank.num_memories]).argmin(-1)
    assert torch.equal(bank.lookup(queries).index, exact)
    del key
    # baseline: what growing cost before, rebuilding the bank with all memories (set_memories, a resize)
    plain = MemoryBank.from_tensors(base_obs, base_act)
    grown_obs, grown_act = torch.cat([base_obs, new[0][0]]), torch.cat([base_act, new[0][1]])
    flip = {"i": 0}

    def rebuild():
        flip["i"] += 1
        n = m + add if flip["i"] % 2 else m  # alternate so that each call resizes
        plain.set_memories(grown_obs[:n], grown_act[:n], loc=plain.loc, scale=plain.scale)

    t_rebuild = best_time(rebuild, repeat=6, warmup=1)
    out["exact"] = {
        "add_ms": t_add * 1e3, "lookup_B256_after_add_ms": t_lookup_after * 1e3,
        "rebuild_set_memories_ms": t_rebuild * 1e3, "rebuild_over_add": t_rebuild / t_add,
        "target_le_50ms": t_add * 1e3 <= 50.0,
    }
    print(
        f" exact: add {t_add * 1e3:.2f} ms (target <= 50 ms: {'MET' if t_add * 1e3 <= 50 else 'NOT MET'}) | "
        f"rebuild with set_memories {t_rebuild * 1e3:.1f} ms ({t_rebuild / t_add:.1f}x) | B=256 lookup after "
        f"{t_lookup_after * 1e3:.2f} ms"
    )
    # approximate backends: add updates the index in place (SearchIndex.update_rows), the next lookup reuses it
    from torchrl_mcnn.memories.search import faiss_available

    for backend in ("ivf", "faiss"):
        if backend == "faiss" and not faiss_available():
            continue
        approx = MemoryBank.from_tensors(base_obs, base_act)
        approx.set_search_backend(backend, nprobe=8)
        approx.set_capacity(m + 10 * add)
        approx.lookup(queries)  # build once
        index = approx._search_cache._entries[0][3]
        t_hit = best_time(lambda: approx.lookup(queries), repeat=5, warmup=1)  # noqa: B023
        adds = []
        for obs_new, act_new in new[:5]:
            t0 = time.perf_counter()
            approx.add(obs_new, act_new)
            adds.append(time.perf_counter() - t0)
        t_add_a = min(adds)
        t0 = time.perf_counter()
        approx.lookup(queries)
        t_first = time.perf_counter() - t0
        kept = approx._search_cache._entries[0][3] is index
        out[backend] = {
            "add_ms": t_add_a * 1e3, "first_lookup_after_add_ms": t_first * 1e3,
            "cached_lookup_ms": t_hit * 1e3, "index_kept": kept,
            "target_le_50ms": t_add_a * 1e3 <= 50.0,
        }
        print(
            f"{backend:>6}: add with the index updated in place {t_add_a * 1e3:.1f} ms (target <= 50 ms: "
            f"{'MET' if t_add_a * 1e3 <= 50 else 'NOT MET'}); lookup after add {t_first * 1e3:.1f} ms vs cached "
            f"{t_hit * 1e3:.1f} ms; index kept (no rebuild): {kept}"
        )
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", default="update,growth", help="comma list of update, growth")
    parser.add_argument("--out", default=str(HERE / "results" / "online.json"))
    parser.add_argument(
        "--threads", type=int, default=None,
        help="torch threads (default: torch's). On a loaded machine 1 avoids OpenMP regions waiting on a descheduled "
        "thread, which inflate every parallel op by a scheduler quantum",
    )
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    parts = set(args.only.split(","))
    results: dict = {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "load_average_1m_at_start": os.getloadavg()[0],
        "cpu_count": os.cpu_count(),
        "command": " ".join(["python benchmarks/bench_online.py", *(argv if argv is not None else sys.argv[1:])]),
    }
    if "update" in parts:
        results["update"] = bench_update()
    if "growth" in parts:
        results["growth"] = bench_growth()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    results["load_average_1m_at_end"] = os.getloadavg()[0]
    print(f"\nwrote {out} (load average {results['load_average_1m_at_start']:.1f} -> "
          f"{results['load_average_1m_at_end']:.1f} on {os.cpu_count()} cores)")
    return results


if __name__ == "__main__":
    main()
