"""Screen: does MLP-BC gain from a history of observations (the last K, stacked)? Validation episode seeds only.

    python benchmarks/history_screen.py --task door-human --K 4 --seed 0 --eval-at 2000 4000 6000 8000

Human demonstrations pause and correct themselves, so the action at a state depends on what came before it; robomimic
(Mandlekar et al., CoRL 2021) found policies with a history (BC-RNN) far ahead of BC on human data. The network is
the recipe's MLP-BC written out in plain torch (256-256 ReLU, tanh head, no input scaling, Adam 3e-4, batch 256)
with the last K observations of the episode stacked as its input (oldest first, the episode's first observation
repeated before its start), rolled out with the same window kept over the episode (reset where the env's step count
is 0, as torchrl's ``CatFrames`` does at reset). Episodes are seeded 50000 + 1000 * seed, ... (the select grid's
per-seed validation seeds), never the evaluation seeds of ``docs/results.md``. Rows go to
``benchmarks/results/history_screen.jsonl`` (``--out``).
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
    p.add_argument("--K", type=int, default=1, help="observations in the window (1: the current one only)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--val-episodes", type=int, default=20)
    p.add_argument("--eval-at", type=int, nargs="*", default=[], help="steps scored besides the last")
    p.add_argument("--out", default=str(HERE / "results" / "history_screen.jsonl"))
    a = p.parse_args(argv)
    os.environ.setdefault("MINARI_DATASETS_PATH", str(HERE.parent / "data_cache" / "minari"))

    from torchrl_mcnn.data.loading import load_minari_tensordict
    from torchrl_mcnn.evaluation import evaluate
    from torchrl_mcnn.tasks import get_task

    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    task = get_task(a.task)
    td = load_minari_tensordict(task.dataset_id, num_episodes=a.num_episodes)
    obs, act, ep = td["observation"], td["action"], td["episode"]
    n, obs_dim, k = obs.shape[0], obs.shape[1], a.K
    first = torch.zeros(n, dtype=torch.long)  # the first row of each row's episode
    for e in ep.unique():
        rows = (ep == e).nonzero().squeeze(-1)
        first[rows] = rows.min()
    index = torch.stack([torch.maximum(torch.arange(n) - j, first) for j in reversed(range(k))], -1)  # (N, K)
    inputs = obs[index].reshape(n, k * obs_dim)
    net = nn.Sequential(nn.Linear(k * obs_dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(),
                        nn.Linear(256, act.shape[1]))
    opt = torch.optim.Adam(net.parameters(), lr=3e-4)
    g = torch.Generator().manual_seed(a.seed)

    class HistoryPolicy(TensorDictModuleBase):
        in_keys = ["observation", "step_count"]
        out_keys = ["action"]

        def __init__(self):
            super().__init__()
            self.window = None

        def forward(self, t):
            x = t["observation"].reshape(1, obs_dim)
            if int(t["step_count"].reshape(-1)[0]) == 0 or self.window is None:
                self.window = x.repeat(k, 1)
            else:
                self.window = torch.cat([self.window[1:], x])
            out = torch.tanh(net(self.window.reshape(1, -1)))
            t["action"] = out.reshape(t["observation"].shape[:-1] + (act.shape[1],))
            return t

    val_seed = 50000 + 1000 * a.seed

    def val(step):
        net.eval()
        r = evaluate(HistoryPolicy(), task, episodes=a.val_episodes, seed=val_seed)
        net.train()
        rec = dict(task=a.task, n=a.num_episodes, K=k, seed=a.seed, step=step, val=r.normalized_mean,
                   success=r.success_rate, sec=r.seconds)
        print(json.dumps(rec), flush=True)
        with open(a.out, "a") as f:
            f.write(json.dumps(rec) + "\n")

    t0 = time.time()
    for step in range(1, a.steps + 1):
        b = torch.randint(n, (256,), generator=g)
        loss = ((torch.tanh(net(inputs[b])) - act[b]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step in a.eval_at or step == a.steps:
            val(step)
    print("seconds", time.time() - t0, file=sys.stderr)


if __name__ == "__main__":
    main()
