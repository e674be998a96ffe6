"""Diffusion backbones: one training step (batch 256) and single-env action latency at T = 5.

MCNN+Diffusion is measured against Diffusion-BC (the same network and schedule) in the same run;
the target is MCNN+X step <= 1.3x X. TorchRL's ``DiffusionActor`` (as shipped: 100 steps) is
reported beside them. Door-sized synthetic data (D = 39, A = 28, 10k pairs, 1k memories, as a
10 % bank of door-human's 6.7k pairs). Timings are the best of several repeats; results go to
``benchmarks/results/diffusion.json``.

Usage::

    python benchmarks/bench_diffusion.py                 # CPU
    python benchmarks/bench_diffusion.py --device cuda   # and on a GPU, where there is one
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import Bounded

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from bench_core import best_time  # noqa: E402

from torchrl_mcnn.envs.transforms import MemoryTransform  # noqa: E402
from torchrl_mcnn.memories.builders import build_memories  # noqa: E402
from torchrl_mcnn.modules.diffusion import (  # noqa: E402
    DiffusionPolicyActor,
    MCNNDiffusionActor,
    make_torchrl_diffusion_actor,
)
from torchrl_mcnn.objectives.diffusion import DiffusionPolicyLoss, MCNNDiffusionLoss  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=5, help="T, the denoising steps of the library's actors")
    p.add_argument("--repeat", type=int, default=30)
    p.add_argument("--threads", type=int, default=1,
                   help="torch intra-op threads (1: stable on the shared 2-core machine, where 2-thread kernels "
                        "of these small matmuls stall under load)")
    p.add_argument("--out", default=str(HERE / "results" / "diffusion.json"))
    args = p.parse_args(argv)
    device = torch.device(args.device)
    torch.set_num_threads(args.threads)
    n, d, a, m, batch = 10_000, 39, 28, 1_000, 256
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(n, d, generator=g)
    act = torch.rand(n, a, generator=g) * 2 - 1
    spec = Bounded(-1.0, 1.0, shape=(a,), device=device)
    bank = build_memories(obs, act, method="random", num_memories=m, seed=0)
    obs, act = obs.to(device), act.to(device)
    torch.manual_seed(0)

    eps = DiffusionPolicyActor.from_data(obs, spec, input_norm="zscore", prediction="epsilon", num_steps=args.steps,
                                         seed=0).to(device)
    x0 = DiffusionPolicyActor.from_data(obs, spec, input_norm="zscore", prediction="x0", num_steps=args.steps,
                                        seed=0).to(device)
    mcnn = MCNNDiffusionActor(bank, action_spec=spec, num_steps=args.steps, seed=0).to(device)
    trl, trl_loss = make_torchrl_diffusion_actor(d, spec)
    trl, trl_loss = trl.to(device), trl_loss.to(device)
    losses = {
        "diffusion_bc_eps": DiffusionPolicyLoss(eps),
        "diffusion_bc_x0": DiffusionPolicyLoss(x0),
        "mcnn_diffusion_lookup": MCNNDiffusionLoss(mcnn),
        "mcnn_diffusion_buffer_keys": MCNNDiffusionLoss(mcnn, reuse_memory_keys=True),
        "torchrl_diffusion": trl_loss,
    }
    idx = torch.randint(0, n, (batch,), generator=g).to(device)
    plain = TensorDict({"observation": obs[idx], "action": act[idx]}, [batch], device=device)
    # the replay-buffer path: MemoryTransform wrote the memory keys once for the whole dataset
    with_keys = MemoryTransform(mcnn.memory_bank)(plain.clone())
    results: dict = {
        "device": str(device), "torch": torch.__version__, "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(), "T": args.steps,
        "sizes": {"N": n, "D": d, "A": a, "memories": m, "batch": batch},
        "train_step_ms": {}, "action_latency_ms": {},
    }
    print(f"== one Adam step, batch {batch}, D = {d}, A = {a}, {m} memories, T = {args.steps}, {device} ==")
    for name, loss in losses.items():
        opt = torch.optim.Adam(loss.parameters(), lr=3e-4)
        data = with_keys if name.endswith("buffer_keys") else plain

        def step(loss=loss, opt=opt, data=data):
            out = loss(data.clone(False))
            value = next(v for k, v in out.items() if k.startswith("loss_"))
            opt.zero_grad()
            value.backward()
            opt.step()
            _sync(device)

        results["train_step_ms"][name] = best_time(step, args.repeat) * 1e3
        print(f"{name:>28}: {results['train_step_ms'][name]:8.3f} ms")

    print(f"== single-env action latency (one observation, no grad), {device} ==")
    single = TensorDict({"observation": obs[0]}, [], device=device)
    actors = {"diffusion_bc_eps": eps, "diffusion_bc_x0": x0, "mcnn_diffusion": mcnn,
              "torchrl_diffusion_T100": trl}
    for name, actor in actors.items():
        def act_once(actor=actor):
            with torch.no_grad():
                actor(single.clone(False))
            _sync(device)

        results["action_latency_ms"][name] = best_time(act_once, args.repeat) * 1e3
        print(f"{name:>28}: {results['action_latency_ms'][name]:8.3f} ms")

    tr, lat = results["train_step_ms"], results["action_latency_ms"]
    results["ratios"] = {
        "train_mcnn_lookup_over_eps": tr["mcnn_diffusion_lookup"] / tr["diffusion_bc_eps"],
        "train_mcnn_buffer_keys_over_eps": tr["mcnn_diffusion_buffer_keys"] / tr["diffusion_bc_eps"],
        "train_mcnn_lookup_over_x0": tr["mcnn_diffusion_lookup"] / tr["diffusion_bc_x0"],
        "latency_mcnn_over_eps": lat["mcnn_diffusion"] / lat["diffusion_bc_eps"],
    }
    target = 1.3
    results["target_train_ratio"] = target
    results["target_met"] = results["ratios"]["train_mcnn_lookup_over_eps"] <= target
    print("== ratios (target: MCNN+Diffusion step <= 1.3x Diffusion-BC) ==")
    for k, v in results["ratios"].items():
        print(f"{k:>34}: {v:6.2f}x")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    existing = json.loads(out.read_text()) if out.exists() else {}
    existing[str(device.type)] = results
    out.write_text(json.dumps(existing, indent=2) + "\n")
    print(f"wrote {out}")
    return results


if __name__ == "__main__":
    main()
