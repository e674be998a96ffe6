"""Do rollout-free criteria rank the variant's candidates as validation rollouts do? (issue 9, holdout selection)

For one cell and training seed, the recipe's leave-episodes-out folds (``select.folds``) train MLP-BC on the other
episodes and score every ``(k, lambda)`` variant candidate, at every snapshot, on the held-out episodes by two
criteria (``utils.holdout_table``, once with each ``metric``): the mean squared action error (the recipe's
``select.mode=holdout``) and the mean absolute error (a robust error, which a conditional mean does not minimise when
the demonstrations are multi-modal). Each is then compared
with the validation-rollout scores of the same candidates, at the stopping step rollout selection chose, as cached by
the select grid (``benchmarks/results/grid.jsonl``, ``--val-seeds per_seed``, input ``none``): Spearman's rank
correlation over the candidates, and the validation score of each criterion's pick. No eval seed is read.

``--closed-loop`` adds two criteria that see the closed loop without a simulator. Per fold, a dynamics model
(:class:`DynamicsModel`: an MLP of the z-scored state and the action giving the state change, fitted on the fold's
training episodes) runs every candidate from each held-out episode's first state for that episode's length:
``model_track`` (declared beforehand as the one to judge) is the mean squared z-scored distance between the simulated
and the demonstrated state at the same step, ``model_support`` the mean squared z-scored distance of each simulated
state to its nearest memory. The record also keeps the model's one-step error on the training and the held-out
episodes, so a model that does not generalise is visible beside the criterion it drives. The recipe's
``select.criterion=closed_loop`` is the library's version of ``model_track``
(:func:`torchrl_mcnn.selection.closed_loop_errors`, z-scored with the memory bank's scales); this script keeps the
implementation that produced ``results/holdout_criteria_closed_loop.jsonl``, with ``model_support`` beside it.

    python benchmarks/holdout_criteria.py --task pointmaze-umaze --num-steps 10000 --seed 0
    python benchmarks/holdout_criteria.py --task door-expert --num-episodes 10 --seed 0
    python benchmarks/holdout_criteria.py --task door-expert --num-episodes 10 --seed 0 --closed-loop \
        --out results/holdout_criteria_closed_loop.jsonl

Appends one record per run to ``results/holdout_criteria.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from _recipes import benchmark, utils

HERE = Path(__file__).resolve().parent

CRITERIA = ("mse", "mae")  # selection.variant_action_errors' metrics


def _spearman(x: list[float], y: list[float]) -> float:
    """Spearman's rank correlation (average ranks for ties)."""
    def ranks(v):
        order = sorted(range(len(v)), key=v.__getitem__)
        r = [0.0] * len(v)
        i = 0
        while i < len(v):
            j = i
            while j + 1 < len(v) and v[order[j + 1]] == v[order[i]]:
                j += 1
            for t in range(i, j + 1):
                r[order[t]] = (i + j) / 2
            i = j + 1
        return torch.tensor(r)
    a, b = ranks(x), ranks(y)
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / (a.norm() * b.norm()))


def holdout_errors(ds, cfg, seed: int) -> dict[str, dict[str, float]]:
    """``{candidate_key(k, lambda, step): {criterion: error}}``: the recipe's holdout table once per criterion (the
    same folds and seeds, so the same networks)."""
    tables = {name: utils.holdout_table(ds, cfg, seed, metric=name) for name in CRITERIA}
    return {key: {name: tables[name][key] for name in CRITERIA} for key in tables[CRITERIA[0]]}


# ----------------------------------------------------------------------------- closed loop in a learned model
MODEL_CRITERIA = ("model_track", "model_support")  # the first is the one declared before measuring


class DynamicsModel(torch.nn.Module):
    """``s' = s + scale_d * f([z(s), a])``: an MLP fitted on the training episodes' consecutive pairs."""

    def __init__(self, obs: torch.Tensor, act: torch.Tensor, nxt: torch.Tensor, hidden: int = 256):
        super().__init__()
        delta = nxt - obs
        self.register_buffer("s_loc", obs.mean(0))
        self.register_buffer("s_scale", obs.std(0).clamp_min(1e-3))
        self.register_buffer("d_loc", delta.mean(0))
        self.register_buffer("d_scale", delta.std(0).clamp_min(1e-6))
        d, a = obs.shape[1], act.shape[1]
        self.net = torch.nn.Sequential(torch.nn.Linear(d + a, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, hidden),
                                       torch.nn.ReLU(), torch.nn.Linear(hidden, d))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        z = torch.cat([(obs - self.s_loc) / self.s_scale, act], -1)
        return obs + self.d_loc + self.d_scale * self.net(z)


def consecutive_pairs(obs: torch.Tensor, act: torch.Tensor, episode: torch.Tensor):
    """``(s_t, a_t, s_{t+1})`` of every row whose successor is in the same episode (rows are in time order)."""
    same = episode[1:] == episode[:-1]
    return obs[:-1][same], act[:-1][same], obs[1:][same]


def fit_dynamics(obs, act, episode, *, steps: int = 5000, batch: int = 256, lr: float = 1e-3, seed: int = 0):
    s, a, s2 = consecutive_pairs(obs, act, episode)
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = DynamicsModel(s, a, s2)
    opt = torch.optim.Adam(model.net.parameters(), lr=lr)
    target = ((s2 - s) - model.d_loc) / model.d_scale
    for _ in range(steps):
        i = torch.randint(s.shape[0], (batch,), generator=g)
        z = torch.cat([(s[i] - model.s_loc) / model.s_scale, a[i]], -1)
        loss = (model.net(z) - target[i]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    return model


def one_step_error(model, obs, act, episode) -> float:
    """The model's mean squared error of the z-scored state change on these episodes' consecutive pairs."""
    s, a, s2 = consecutive_pairs(obs, act, episode)
    with torch.no_grad():
        return float((((model(s, a) - s2) / model.d_scale).pow(2)).mean())


def closed_loop_errors(base, model, mem_obs, mem_act, starts, tracks, mask, ks, lambdas, z_loc, z_scale):
    """Every ``(k, lambda)`` variant around ``base``'s network, run from each held-out episode's first state in the
    learned ``model`` for the episode's length. ``model_track``: the mean squared z-scored distance between the
    simulated and the demonstrated state at the same step (the held-out demonstration is what a good policy would
    do from that start); ``model_support``: the mean squared z-scored distance of each simulated state to the
    nearest memory (how far the closed loop leaves the data). One search and one network pass per step serve all
    candidates' states."""
    from tensordict import TensorDict

    from torchrl_mcnn.functional import squash
    from torchrl_mcnn.modules.mcnn import knn_memory_term
    from torchrl_mcnn.selection import nearest_memories

    blend = base.blend
    scaler = blend.action_scaler
    cands = [(k, lam) for k in ks for lam in lambdas]
    n_c, n_e, horizon = len(cands), starts.shape[0], tracks.shape[1]
    mem_norm = scaler.normalize(mem_act.to(mem_obs.dtype))
    states = starts.unsqueeze(0).expand(n_c, -1, -1).clone()  # (C, E, D)
    track = torch.zeros(n_c)
    support = torch.zeros(n_c)
    count = 0.0
    kmax = max(ks)
    lo, hi = z_loc - 50 * z_scale, z_loc + 50 * z_scale  # a diverging model rollout is held, not turned into inf
    with torch.no_grad():
        for t in range(horizon - 1):
            q = states.reshape(n_c * n_e, -1)
            idx, dist = nearest_memories(base, mem_obs, q, kmax)
            td = TensorDict({"observation": q}, [q.shape[0]])
            raw = base.backbone(base.observation_scaler(td)).get(blend.in_keys[2])
            net = float(blend.lipschitz) * squash(raw, blend.squash)
            neigh = mem_norm[idx]
            actions = torch.empty(n_c, n_e, mem_act.shape[1])
            for c, (k, lam) in enumerate(cands):
                sl = slice(c * n_e, (c + 1) * n_e)
                a_m, w = knn_memory_term(neigh[sl, :k], dist[sl, :k], float(lam), blend.temperature)
                actions[c] = scaler.unnormalize(a_m * w + (1 - w) * net[sl])
            states = torch.maximum(torch.minimum(model(states, actions), hi), lo)
            m = mask[:, t + 1].to(states.dtype)  # (E,): the demonstration still runs at t + 1
            zt = (states - tracks[:, t + 1]) / z_scale
            track += (zt.pow(2).mean(-1) * m).sum(-1)
            _, d_next = nearest_memories(base, mem_obs, states.reshape(n_c * n_e, -1), 1)
            support += (d_next.reshape(n_c, n_e).pow(2) * m).sum(-1)
            count += float(m.sum())
    return {cands[c]: {"model_track": float(track[c] / count), "model_support": float(support[c] / count)}
            for c in range(n_c)}


def holdout_model_errors(ds, cfg, seed: int, model_steps: int = 5000) -> dict[str, dict[str, float]]:
    """The recipe's leave-episodes-out folds and networks (as ``utils.holdout_table``), with the closed-loop
    criteria beside the held-out action errors: ``{candidate_key: {criterion: value}}``."""
    from torchrl_mcnn.selection import leave_episodes_out, nearest_memories, variant_action_errors

    sel = cfg["select"]
    episodes = ds.data["episode"]
    folds = leave_episodes_out(episodes, int(sel["folds"]), seed=seed)
    ks = sorted({k for k, _ in utils.variant_candidates(cfg)})
    lambdas = list(dict.fromkeys(lam for _, lam in utils.variant_candidates(cfg)))
    total: dict[str, dict[str, float]] = {}
    weights = {name: 0.0 for name in (*CRITERIA, *MODEL_CRITERIA)}
    fits = []
    for f, (train, held) in enumerate(folds):
        sub = utils.Dataset(ds.name, ds.task, ds.data[train], ds.ref_min, ds.ref_max,
                            int(episodes[train].unique().numel()))
        policy, loss, _ = utils.make_policy("mlp_bc", sub, cfg, seed=seed * 100 + f)
        rb = utils.make_replay_buffer(sub, cfg, "mlp_bc", seed=seed)
        rows = held.nonzero().squeeze(-1)
        held_obs, held_act = ds.obs[rows], ds.act[rows]
        model = fit_dynamics(sub.obs, sub.act, episodes[train], steps=model_steps, seed=seed * 100 + f)
        held_eps = episodes[rows]
        fit = {"train": one_step_error(model, sub.obs, sub.act, episodes[train]),
               "held_out": one_step_error(model, held_obs, held_act, held_eps)}
        fits.append(fit)
        ids = held_eps.unique()
        lengths = [int((held_eps == e).sum()) for e in ids]
        tracks = torch.zeros(len(ids), max(lengths), ds.obs.shape[1])
        mask = torch.zeros(len(ids), max(lengths), dtype=torch.bool)
        for i, e in enumerate(ids):
            o = held_obs[held_eps == e]
            tracks[i, : o.shape[0]] = o
            mask[i, : o.shape[0]] = True
        starts = tracks[:, 0]
        z_loc, z_scale = sub.obs.mean(0), sub.obs.std(0).clamp_min(1e-3)
        search: dict = {}
        n_held = int(rows.numel())

        def fold_errors(step, policy=policy, sub=sub, held_obs=held_obs, held_act=held_act, n_held=n_held,
                        search=search, model=model, starts=starts, tracks=tracks, mask=mask, z_loc=z_loc,
                        z_scale=z_scale):
            base = utils.make_variant(policy, sub.obs, sub.act, k=1, lamda=0.0,
                                      temperature=float(cfg["interp"]["temperature"]))
            if not search:
                search["neighbours"] = nearest_memories(base, sub.obs, held_obs, max(1, *ks))
            for name in CRITERIA:
                errs = variant_action_errors(base, sub.obs, sub.act, held_obs, held_act, ks=ks, lambdas=lambdas,
                                             neighbours=search["neighbours"], metric=name)
                for (k, lam), e in errs.items():
                    total.setdefault(utils.candidate_key(k, lam, step), {}).setdefault(name, 0.0)
                    total[utils.candidate_key(k, lam, step)][name] += e * n_held
            n_steps = float(mask[:, 1:].sum())
            closed = closed_loop_errors(base, model, sub.obs, sub.act, starts, tracks, mask, ks, lambdas, z_loc,
                                        z_scale)
            for (k, lam), e in closed.items():
                for name, v in e.items():
                    total.setdefault(utils.candidate_key(k, lam, step), {}).setdefault(name, 0.0)
                    total[utils.candidate_key(k, lam, step)][name] += v * n_steps
            return {}

        utils.train_policy(policy, loss, rb, steps=int(cfg["optim"]["steps"]), lr=float(cfg["optim"]["lr"]),
                           eval_fn=fold_errors, eval_interval=int(sel["interval"]), progress=False, resume=False)
        for name in CRITERIA:
            weights[name] += int(rows.numel())
        for name in MODEL_CRITERIA:
            weights[name] += float(mask[:, 1:].sum())
        print(f"fold {f + 1}/{len(folds)}: {len(ids)} held-out episodes, model one-step error (z-scored "
              f"change, MSE) train {fit['train']:.3f}, held out {fit['held_out']:.3f}",
              flush=True)
    out = {key: {name: v / weights[name] for name, v in d.items()} for key, d in total.items()}
    return out, fits


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True)
    p.add_argument("--num-episodes", type=int, default=None)
    p.add_argument("--num-steps", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--interval", type=int, default=2000, help="snapshot interval (the select grid's)")
    p.add_argument("--grid-cache", type=Path, default=HERE / "results" / "grid.jsonl")
    p.add_argument("--out", type=Path, default=HERE / "results" / "holdout_criteria.jsonl")
    p.add_argument("--closed-loop", action="store_true",
                   help="also score each candidate in closed loop in a dynamics model fitted on the fold's training "
                        "episodes (model_track, model_support)")
    p.add_argument("--model-steps", type=int, default=5000, help="the dynamics model's training steps")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = benchmark._base_cfg(argparse.Namespace(steps=args.steps))
    cfg.update(task=args.task, num_episodes=args.num_episodes, num_steps=args.num_steps, seed=args.seed,
               method="mcnn_interp")
    cfg["select"]["interval"] = args.interval
    cell = {"task": args.task, **({"num_episodes": args.num_episodes} if args.num_episodes else {}),
            **({"num_steps": args.num_steps} if args.num_steps else {})}
    cached = [json.loads(line) for line in args.grid_cache.read_text().splitlines()]
    def same_cell(c: dict) -> bool:  # the grid writes an unset size as null
        return {k: v for k, v in c.items() if v is not None} == cell

    rollout = [r for r in cached if r.get("grid") == "select" and r["method"] == "mcnn_interp_rollout"
               and same_cell(r["cell"]) and r["seed"] == args.seed and r.get("input_norm") == "none"
               and r.get("val_scheme") == "per_seed"]
    if not rollout:
        raise SystemExit(f"no cached select-grid row for {cell}, seed {args.seed} (input none, per-seed validation) "
                         f"in {args.grid_cache}: run the select grid for that cell first")
    step, validation = rollout[0]["best_step"], rollout[0]["validation_variant"]
    fits = None
    if args.closed_loop:
        errors, fits = holdout_model_errors(utils.make_dataset(cfg), cfg, args.seed, model_steps=args.model_steps)
    else:
        errors = holdout_errors(utils.make_dataset(cfg), cfg, args.seed)
    criteria = (*CRITERIA, *MODEL_CRITERIA) if args.closed_loop else CRITERIA
    cands = list(validation)
    scores = [validation[c] for c in cands]
    out = {"command": "python benchmarks/holdout_criteria.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "cell": cell, "seed": args.seed, "rollout_step": step, "validation": validation,
           "rollout_pick": max(cands, key=validation.get), "errors": errors, "criteria": {}}
    if fits is not None:
        out["model_one_step_error"] = fits
    for name in criteria:
        err = [errors[f"{c},step={step}"][name] for c in cands]
        pick = cands[min(range(len(cands)), key=err.__getitem__)]
        out["criteria"][name] = {"spearman_with_validation": _spearman(scores, [-e for e in err]),
                                 "pick_at_rollout_step": pick, "pick_validation_score": validation[pick]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "a") as f:
        f.write(json.dumps(out) + "\n")
    print(json.dumps({k: out[k] for k in ("cell", "seed", "rollout_step", "rollout_pick", "criteria")}, indent=1))
    return out


if __name__ == "__main__":
    main()
