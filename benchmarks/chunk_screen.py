"""Screen: does MLP-BC gain from action chunks (ACT's temporal ensemble), or from a history of observations?
Validation episode seeds only.

    python benchmarks/chunk_screen.py --task door-human --H 8 --seed 0 --eval-at 2000 4000 6000 8000
    python benchmarks/chunk_screen.py --task door-human --K 4 --seed 0 --eval-at 2000 4000 6000 8000 \
        --out benchmarks/results/history_screen.jsonl

The screen run in the twenty-third session to choose `--action-horizon` for the select grid (the numbers in
`docs/analysis.md`; rows in `benchmarks/results/chunk_screen.jsonl`, `--out`). The network is the recipe's MLP-BC
written out in plain torch (256-256 ReLU, tanh head, no input scaling, Adam 3e-4, batch 256) with H * A outputs,
trained on each row's next H actions in its episode (the last one repeated past the end:
`torchrl_mcnn.data.chunks.action_chunks`), and rolled out with ACT's temporal ensemble (weights exp(-m i), i = 0 the
oldest prediction; `--open-loop`: each chunk played out instead). Episodes are seeded 50000 + 1000 * seed, ... (the
select grid's per-seed validation seeds), never the evaluation seeds of `docs/results.md`. The library's version of
the same policy is the recipe's `network.action_horizon` (`torchrl_mcnn.modules.chunking`).

`--K` (the twenty-fourth session's screen): the network's input is the last K observations of the episode, stacked
oldest first (the episode's first observation repeated before its start), and the rollout keeps the same window,
reset where the env's step count is 0 (as torchrl's `CatFrames` is at reset). Human demonstrations pause and correct
themselves; robomimic (Mandlekar et al., CoRL 2021) found policies with a history far ahead of BC on human data.

`--ema d`: the rollouts also use an exponential moving average of the weights (decay d, torch's `AveragedModel`), as
Diffusion Policy (Chi et al., RSS 2023) does, against the swings of the validation score from one snapshot to the
next.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn

HERE = Path(__file__).resolve().parent


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="door-human")
    p.add_argument("--num-episodes", type=int, default=None)
    p.add_argument("--num-steps", type=int, default=None, help="or the first N transitions (PointMaze)")
    p.add_argument("--H", type=int, default=1, help="actions per prediction")
    p.add_argument("--K", type=int, default=1, help="observations in the input window (1: the current one)")
    p.add_argument("--ema", type=float, default=0.0,
                   help="also roll out an exponential moving average of the weights with this decay, beside the "
                        "weights themselves (0: only the weights)")
    p.add_argument("--m", type=float, default=0.01, help="the ensemble's decay")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--val-episodes", type=int, default=20)
    p.add_argument("--open-loop", action="store_true")
    p.add_argument("--eval-at", type=int, nargs="*", default=[], help="steps scored besides the last")
    p.add_argument("--out", default=str(HERE / "results" / "chunk_screen.jsonl"))
    a = p.parse_args(argv)
    os.environ.setdefault("MINARI_DATASETS_PATH", str(HERE.parent / "data_cache" / "minari"))

    from torchrl_mcnn.data.loading import load_minari_tensordict
    from torchrl_mcnn.evaluation import evaluate
    from torchrl_mcnn.tasks import get_task

    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    task = get_task(a.task)
    td = load_minari_tensordict(task.dataset_id, num_episodes=a.num_episodes)
    td = td[: a.num_steps] if a.num_steps else td  # the first N transitions, as the recipe's num_steps
    obs, act, ep = td["observation"], td["action"], td["episode"]
    n, dim, horizon, window = act.shape[0], act.shape[1], a.H, a.K
    obs_dim = obs.shape[1]
    first = torch.zeros(n, dtype=torch.long)  # the first and last rows of each row's episode
    last = torch.zeros(n, dtype=torch.long)
    for e in ep.unique():
        rows = (ep == e).nonzero().squeeze(-1)
        first[rows], last[rows] = rows.min(), rows.max()
    index = torch.stack([torch.minimum(torch.arange(n) + j, last) for j in range(horizon)], -1)  # (N, H)
    target = act[index].reshape(n, horizon * dim)
    past = torch.stack([torch.maximum(torch.arange(n) - j, first) for j in reversed(range(window))], -1)  # (N, K)
    inputs = obs[past].reshape(n, window * obs_dim)
    net = nn.Sequential(nn.Linear(window * obs_dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(),
                        nn.Linear(256, horizon * dim))
    opt = torch.optim.Adam(net.parameters(), lr=3e-4)
    averaged = (torch.optim.swa_utils.AveragedModel(net, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(a.ema))
                if a.ema else None)
    g = torch.Generator().manual_seed(a.seed)

    class ChunkPolicy(TensorDictModuleBase):
        """The ensemble written as ACT states it, its state reset where the env's step count is 0."""

        in_keys = ["observation", "step_count"]
        out_keys = ["action"]

        def __init__(self, played):
            super().__init__()
            self.buf, self.t, self.played = [], 0, played

        def forward(self, t):
            obs_now = t["observation"].reshape(1, obs_dim)
            if int(t["step_count"].reshape(-1)[0]) == 0:
                self.buf, self.t = [], 0
                self.frames = obs_now.repeat(window, 1)
            else:
                self.frames = torch.cat([self.frames[1:], obs_now])
            x = self.frames.reshape(1, -1)
            if a.open_loop:
                if self.t % horizon == 0:
                    self.cur = torch.tanh(self.played(x)).reshape(horizon, dim)
                out = self.cur[self.t % horizon]
            else:
                pred = torch.tanh(self.played(x)).reshape(horizon, dim)
                self.buf.append((self.t, pred))
                self.buf = [(s, q) for s, q in self.buf if self.t - s < horizon]
                acts = torch.stack([q[self.t - s] for s, q in self.buf])  # oldest first
                w = torch.exp(-a.m * torch.arange(len(acts), dtype=torch.float32))
                w = w / w.sum()
                out = (w[:, None] * acts).sum(0)
            self.t += 1
            t["action"] = out.reshape(t["observation"].shape[:-1] + (dim,))
            return t

    val_seed = 50000 + 1000 * a.seed

    def val(step):
        # the weights, then (--ema) their moving average, on the same validation episodes: a paired comparison
        for decay, played in ((0.0, net), *(((a.ema, averaged.module),) if averaged is not None else ())):
            r = evaluate(ChunkPolicy(played), task, episodes=a.val_episodes, seed=val_seed)
            rec = dict(task=a.task, n=a.num_episodes or a.num_steps, H=horizon, m=a.m, open_loop=a.open_loop, seed=a.seed,
                       step=step, val=r.score, score_name=r.score_name, success=r.success_rate, sec=r.seconds,
                       **({"K": window} if window > 1 else {}), **({"ema": decay} if a.ema else {}))
            print(json.dumps(rec), flush=True)
            with open(a.out, "a") as f:
                f.write(json.dumps(rec) + "\n")

    t0 = time.time()
    for step in range(1, a.steps + 1):
        b = torch.randint(n, (256,), generator=g)
        loss = ((torch.tanh(net(inputs[b])) - target[b]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if averaged is not None:
            averaged.update_parameters(net)
        if step in a.eval_at or step == a.steps:
            val(step)
    print("seconds", time.time() - t0, file=sys.stderr)


if __name__ == "__main__":
    main()
