"""The benchmark runner: methods x tasks x dataset sizes x seeds, paired eval seeds, docs/results.md.

    python recipes/benchmark.py --grid main --workers 2          # the full grid (about 3 h here)
    python recipes/benchmark.py --grid ablations --workers 2
    python recipes/benchmark.py --grid early_stop --workers 2   # the variant with early stopping
    python recipes/benchmark.py --quick                          # a small grid for trying things
    python recipes/benchmark.py --report-only                    # rewrite docs/results.md from the cache
    python recipes/benchmark.py --grid backbones --tasks door-expert --num-episodes 10 --seeds 0 \
        --diffusion-steps 5000 --bet-steps 10000 --bet-trunk small --bet-lr 1e-3 --bet-batch 64 \
        --adroit-episodes 50 --workers 2

Every finished job is appended to a JSONL cache (``benchmarks/results/grid.jsonl`` by default),
so an interrupted run continues where it stopped and the report is rebuilt from what is there.

Methods: ``mcnn`` (the paper's fixed setting: 10% neural-gas memories, lambda 10, L 1, hard
clip with the annealed beta), ``mlp_bc`` (the same MLP, tanh head), ``nn1`` (1-NN), ``vinn``
(k = 10) and ``mcnn_interp`` (the variant: all dataset points as memories, the MLP-BC network as
the network part, lambda chosen per training seed on *validation* episode seeds from
``INTERP_LAMBDAS``; lambda = 0 is exactly 1-NN and lambda = 1e9 is MLP-BC). Every method of
a cell is evaluated on the same eval episode seeds, so the comparisons are paired.

The ``backbones`` grid (issue 10) runs the diffusion and BeT methods of the recipe (Diffusion-BC eps and
x0, TorchRL's DiffusionActor, MCNN+Diffusion, BeT, MCNN+BeT and each backbone's variant) and reports the
last and the best-on-validation score of each; its rows go to ``benchmarks/results/backbones.jsonl``.

The ``early_stop`` grid trains MLP-BC again on the Adroit cells, scoring it on the validation
seeds every tenth of training and keeping the best weights (``mlp_bc_es``); the variant built on
that network, with lambda chosen on the same validation seeds, is ``mcnn_interp_es``. The paper's
``mcnn`` is trained and stopped the same way beside it (``mcnn_es``).

The main, ablations and early_stop grids' MLP-BC networks (and the variants built on them) train on the input
``--input-norm`` names (default: the recipe's ``network.input_norm``), and their job keys name it unless it is
``zscore``, the input of every row cached before it was a setting; so a run at today's default never takes those
z-scored rows for its own, and the report gives each input its own main-grid table.

The ``norms`` grid (``--grid norms --norms none``) trains MLP-BC on the select grid's cells with each input
normalization named (last step, eval seeds), so that the select grid's targets compare the variant with MLP-BC
at its strongest normalization, not only at the recipe's default.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import math
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np
from benchmark_grid import (  # it also puts recipes/mcnn_offline on sys.path: the recipe's utils
    ADROIT_EVAL_EPISODES,
    BACKBONE_GRID_METHODS,
    BACKBONES_CACHE,
    BET_GRID_METHODS,
    EVAL_SEED,
    INTERP_LAMBDAS,
    MAZE_EVAL_EPISODES,
    RAW_INPUT_METHODS,
    ROOT,
    VAL_SEED,
    VAL_SEED_STRIDE,
    _base_cfg,
    _cell_name,
    _cells,
    _custom_cells,
    _eval_episodes,
)
from benchmark_report import write_report

log = logging.getLogger("benchmark")


ROUNDING_ENV = ("MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS", "ATEN_CPU_CAPABILITY")  # torch's CPU wheel: MKL and ATen


def _machine() -> dict:
    """The CPU and torch build a row was computed with. A 10k-step training is chaotic: the same code, seed and
    data on another CPU (other rounding in its BLAS and vector kernels) gives another network and another score,
    so every row written from 2026-12-24 on records where it ran."""
    import platform

    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:  # not Linux: the platform's own name
        pass
    out = {"cpu": cpu, "cpu_capability": torch.backends.cpu.get_cpu_capability(), "torch": torch.__version__,
           "cores": os.cpu_count()}
    # the variables that change the kernels' rounding on one CPU (docs/analysis.md, twenty-seventh session)
    env = {k: os.environ[k] for k in ROUNDING_ENV if os.environ.get(k)}
    if env:
        out["rounding_env"] = env
    return out


def _ablation_configs() -> list[tuple[str, str, dict]]:
    """(table, label, overrides of the mcnn config)."""
    out = []
    for f in (0.025, 0.05, 0.1, 0.2, 1.0):
        out.append(("memory fraction", f"{100 * f:g}%", {"memory.fraction": f}))
    for b in ("neural_gas", "kmeans", "random"):
        out.append(("builder", b, {"memory.builder": b}))
    for lam in (0.3, 1.0, 10.0, 100.0):
        out.append(("lambda", f"{lam:g}", {"memory.lamda": lam}))
    out.append(("clip during training", "hard (annealed beta, paper)", {}))
    out.append(("clip during training", "leaky (beta=0.5 throughout)", {"memory.beta_schedule": "constant", "memory.beta": 0.5}))
    out.append(("clip during training", "tanh", {"memory.squash": "tanh", "memory.beta_schedule": "zero"}))
    for k in (1, 5, 10):
        out.append(("MLP-BC with memories oversampled", f"k={k}", {"method": "mlp_bc_oversample", "oversample.k": k}))
    return out


def _set(cfg: dict, dotted: str, value) -> None:
    node = cfg
    *path, last = dotted.split(".")
    for p in path:
        node = node[p]
    node[last] = value


# key fields that joined later: left out of a key when None, so that the rows cached before them keep their keys
_OPTIONAL_KEYS = ("input_norm", "val_scheme", "val_episodes_key", "val_rounds", "action_horizon", "ema")


def _jobs(args) -> list[dict]:
    rounds = getattr(args, "val_rounds", 1)
    if rounds < 1:
        raise SystemExit(f"--val-rounds {rounds}: pass 1 (no race) or more rounds")
    horizon = getattr(args, "action_horizon", 1)
    if horizon < 1:
        raise SystemExit(f"--action-horizon {horizon}: pass 1 (one action a prediction) or more")
    if horizon != 1 and args.grid != "select":
        raise SystemExit(f"--action-horizon {horizon} is a setting of the select grid (its MLP-BC network, variant "
                         f"and memories learn action chunks), not of --grid {args.grid}")
    ema = getattr(args, "ema", 0.0)
    if not 0.0 <= ema < 1.0:
        raise SystemExit(f"--ema {ema}: pass a decay in [0, 1) (0: the weights themselves)")
    if ema and args.grid != "select":
        raise SystemExit(f"--ema {ema} is a setting of the select grid (its MLP-BC network's moving average of the "
                         f"weights), not of --grid {args.grid}")
    if rounds != 1 and args.grid not in ("select", "backbones"):
        raise SystemExit(f"--val-rounds {rounds} is a setting of the select and backbones grids (their variants' "
                         f"rollout choice), not of --grid {args.grid}")
    jobs = []
    grids = ["main", "ablations", "early_stop"] if args.grid == "all" else [args.grid]
    legacy_norm = _legacy_input_norm(args)
    for grid in grids:
        for cell in _custom_cells(args) or _cells(grid, args.quick):
            episodes = _eval_episodes(args, cell["task"])  # the ablations use --ablation-episodes instead
            if grid == "backbones":
                jobs += _backbone_jobs(args, cell, episodes)
                continue
            if grid == "select":  # one job per cell: its seeds are pooled for the choice of k, lambda and step
                norm = args.input_norm or _base_cfg(args)["network"]["input_norm"]
                # keys made before the input normalization joined them were all isotropic: those stay valid
                criterion = getattr(args, "holdout_criterion", "action_error")
                jobs.append(dict(grid=grid, cell=cell, method="select", seed=list(args.seeds), seeds=list(args.seeds),
                                 episodes=episodes, select_interval=args.select_interval,
                                 overrides={} if criterion == "action_error" else {"select.criterion": criterion},
                                 input_norm=None if norm == "isotropic" else norm,
                                 val_scheme=None if args.val_seeds == "shared" else args.val_seeds,
                                 val_rounds=None if rounds == 1 else rounds,
                                 action_horizon=None if horizon == 1 else horizon, ema=ema or None))
                continue
            if grid == "norms":  # the baseline at every input normalization asked for (last step, no memories)
                jobs += [dict(grid=grid, cell=cell, method="mlp_bc", seed=seed, episodes=episodes, label=norm,
                              overrides={"network.input_norm": norm}, input_norm=norm)
                         for norm in args.norms for seed in args.seeds]
                continue
            if grid == "ablations":
                for table, label, over in _ablation_configs():
                    method = over.get("method", "mcnn")
                    for seed in args.seeds[: args.ablation_seeds]:
                        jobs.append(dict(grid=grid, cell=cell, method=method, seed=seed, table=table, label=label,
                                         overrides={k: v for k, v in over.items() if k != "method"},
                                         episodes=args.ablation_episodes))
                continue
            if grid == "early_stop":  # one MLP-BC job per seed gives both the mlp_bc_es and mcnn_interp_es rows;
                # the mcnn jobs give mcnn_es, the paper's fixed setting stopped on the same validation seeds
                jobs += [dict(grid=grid, cell=cell, method=method, seed=seed, episodes=episodes, overrides={})
                         for method in ("mlp_bc", "mcnn") for seed in args.seeds]
                continue
            for method in ("nn1", "vinn"):
                jobs.append(dict(grid=grid, cell=cell, method=method, seed=0, episodes=episodes, overrides={}))
            for seed in args.seeds:
                for method in ("mlp_bc", "mcnn"):  # mlp_bc jobs also produce mcnn_interp
                    jobs.append(dict(grid=grid, cell=cell, method=method, seed=seed, episodes=episodes, overrides={}))
    for j in jobs:
        if j["grid"] in LEGACY_ZSCORE_GRIDS and _reads_input_norm(j["method"]):
            j["input_norm"] = legacy_norm
    defaults = _base_cfg(args)
    unique: dict[str, dict] = {}
    for j in jobs:
        j["steps"] = j.get("steps", args.steps)
        j["val_episodes"] = args.val_episodes
        if j.get("val_scheme"):  # keys made before the scheme joined them (all 10 validation episodes) stay valid
            j["val_episodes_key"] = args.val_episodes
            _val_seed(j, max(j["seeds"]))  # overlapping validation episodes fail here, before any job runs
        # overrides equal to the default config are dropped, so the paper setting that several ablation
        # tables share is trained once and reported in each of them
        # (a norms-grid job keeps its normalization explicit, so its key does not change with the default)
        # (and a backbone variant's k candidates, which its grid pins to [1] unless --backbone-ks is given)
        j["overrides"] = {k: v for k, v in j["overrides"].items()
                          if _get(defaults, k) != v or j["grid"] == "norms" or (j["grid"], k) == ("backbones", "interp.ks")}
        j["key"] = json.dumps(
            {k: j.get(k) for k in ("grid", "cell", "method", "seed", "overrides", "episodes", "steps", *_OPTIONAL_KEYS)
             if k not in _OPTIONAL_KEYS or j.get(k) is not None}, sort_keys=True
        )
        alias = (j.get("table"), j.get("label"))
        if j["key"] in unique:
            unique[j["key"]]["aliases"].append(alias)
        else:
            j["aliases"] = [alias]
            unique[j["key"]] = j
    return list(unique.values())


#: grids whose jobs ran before the network input was a setting: their networks z-scored the observation, and the
#: keys of those rows name no input. A job of these grids names its input in the key unless it is ``zscore``.
LEGACY_ZSCORE_GRIDS = ("main", "ablations", "early_stop")


def _reads_input_norm(method: str) -> bool:
    import utils

    return utils.reads_input_norm(method)


def _legacy_input_norm(args) -> str | None:
    """The input of the main, ablations and early_stop grids' networks as their keys name it (None: z-scored)."""
    norm = getattr(args, "input_norm", None) or _base_cfg(args)["network"]["input_norm"]
    if norm == "auto" and args.grid in (*LEGACY_ZSCORE_GRIDS, "all"):
        raise SystemExit(f"--input-norm auto is for the select grid; give --grid {args.grid} one normalization "
                         "(none, zscore, zscore_clip or isotropic)")
    return None if norm == "zscore" else norm


def _network_input(job: dict) -> str:
    """The input normalization a main, ablations or early_stop job's network trains on (None in the key: zscore)."""
    return job.get("input_norm") or "zscore"


def _done_keys(rows: list[dict]) -> set[str]:
    """The job keys a cache holds. A row of those grids cached before its key named the input, but which recorded
    a network input other than zscore (the recipe's default changed first), counts for the key that names it."""
    done = set()
    for r in rows:
        key = r.get("job_key", r["key"])
        done.add(key)
        if r.get("grid") in LEGACY_ZSCORE_GRIDS and r.get("input_norm") not in (None, "zscore"):
            try:
                fields = json.loads(key)
            except json.JSONDecodeError:  # a row of a job that gives several ("<job key>+interp")
                continue
            if isinstance(fields, dict) and "input_norm" not in fields and _reads_input_norm(fields.get("method", "")):
                done.add(json.dumps({**fields, "input_norm": r["input_norm"]}, sort_keys=True))
    return done


def _get(cfg: dict, dotted: str):
    node = cfg
    for p in dotted.split("."):
        if not isinstance(node, dict) or p not in node:
            return None
        node = node[p]
    return node


# ----------------------------------------------------------------------------- one job
_DATA_CACHE: dict = {}


def _dataset(cfg):
    import utils

    key = (cfg["task"], cfg.get("num_episodes"), cfg.get("num_steps"), utils.action_horizon(cfg))
    if key not in _DATA_CACHE:
        _DATA_CACHE.clear()
        _DATA_CACHE[key] = utils.make_dataset(cfg)
    return _DATA_CACHE[key]


def _interp_from_bc(bc_actor, ds, lamda: float):
    """The variant at k = 1 (the recipe's ``make_variant``): only ``actor.blend.lamda`` differs between candidates."""
    import utils

    return utils.make_variant(bc_actor, ds.obs, ds.act, k=1, lamda=lamda)


def _select_cfg(job: dict) -> dict:
    cfg = _base_cfg(argparse.Namespace(steps=job["steps"]))
    cfg.update(task=job["cell"]["task"], num_episodes=job["cell"].get("num_episodes"),
               num_steps=job["cell"].get("num_steps"), method="mcnn_interp")
    cfg["select"].update(val_episodes=job["val_episodes"], val_seed=VAL_SEED, interval=job["select_interval"],
                         val_rounds=job.get("val_rounds") or 1)
    cfg["network"]["input_norm"] = job.get("input_norm") or "isotropic"  # None: a key made before norms joined it
    cfg["network"]["action_horizon"] = job.get("action_horizon") or 1
    cfg["optim"]["ema"] = job.get("ema") or 0.0
    for k, v in job["overrides"].items():
        _set(cfg, k, v)
    return cfg


def _val_seed(job: dict, seed: int) -> int:
    """The first validation episode seed of training seed ``seed`` in a select job.

    ``shared`` (the keys made before the scheme joined them): every training seed validates on the same episodes,
    so a candidate that does not use the network (lambda = 0) is scored on the same episodes three times and the
    pooled evidence holds only ``val_episodes`` distinct episodes. ``per_seed``: seed s validates on
    ``VAL_SEED + s * VAL_SEED_STRIDE, ...``, so the pooled evidence holds ``seeds * val_episodes`` distinct episodes.
    """
    if (job.get("val_scheme") or "shared") == "shared":
        return VAL_SEED
    rounds = job.get("val_rounds") or 1
    if job["val_episodes"] * rounds > VAL_SEED_STRIDE:
        raise SystemExit(f"--val-episodes {job['val_episodes']} x --val-rounds {rounds} > {VAL_SEED_STRIDE}: the "
                         "seeds' validation episodes would overlap; pass fewer validation episodes or rounds, or "
                         "--val-seeds shared")
    return VAL_SEED + int(seed) * VAL_SEED_STRIDE


def run_select_cell(job: dict) -> list[dict]:
    """The ``select`` grid: one cell, every seed; k, lambda (and the step) chosen once per cell from pooled evidence.

    Per seed: MLP-BC (the recipe's default input normalization) is trained with snapshots every
    ``select.interval`` steps, each scored on the validation seeds. Rollout selection: the best
    snapshot (``mlp_bc_es``), then every (k, lambda) variant on the validation seeds around it.
    Holdout selection: leave-episodes-out folds, held-out action error of every (k, lambda, step),
    no rollout. The tables are averaged over the seeds and one choice is made per cell and mode;
    every seed is then evaluated with it on the eval seeds.
    """
    import torch
    import utils

    from torchrl_mcnn.selection import choose_candidate

    torch.set_num_threads(1)
    cfg = _select_cfg(job)
    ds = _dataset(cfg)
    rounds = int(cfg["select"]["val_rounds"])
    per_seed = {}
    given = cfg
    for seed in job["seeds"]:
        t0 = time.perf_counter()
        given["seed"] = seed
        given["select"]["val_seed"] = _val_seed(job, seed)
        # --input-norm auto: the recipe's choice (MLP-BC's held-out action error), made per seed from its own folds
        cfg, norm_choice = utils.resolve_input_norm(ds, given, seed)
        policy, loss, _ = utils.make_policy("mlp_bc", ds, cfg, seed=seed)
        rb = utils.make_replay_buffer(ds, cfg, "mlp_bc", seed=seed)
        snaps, val = utils.Snapshots(None), {}

        def snap(step, policy=policy, snaps=snaps, val=val, cfg=cfg):
            snaps.save(step, policy)
            val[step] = utils.rollout_scores(policy, ds, cfg)
            return {"validation_score": val[step]}

        history = utils.train_policy(policy, loss, rb, steps=job["steps"], lr=cfg["optim"]["lr"], progress=False,
                                     eval_fn=snap, eval_interval=int(cfg["select"]["interval"]), resume=False,
                                     **utils.optim_options(cfg, "mlp_bc"))
        es_step = choose_candidate(val, higher_is_better=True)
        snaps.load(es_step, policy)
        # with --val-rounds > 1 the variant's candidates race once every seed is trained (below)
        variant_val = utils.rollout_variant_table(policy, ds, cfg) if rounds == 1 else None
        holdout_info: dict = {}
        holdout = utils.holdout_table(ds, cfg, seed, info=holdout_info)
        per_seed[seed] = dict(policy=policy, snaps=snaps, val=val, es_step=es_step, variant_val=variant_val,
                              holdout=holdout, holdout_info=holdout_info, history=history,
                              seconds=time.perf_counter() - t0, input_norm=cfg["network"]["input_norm"],
                              norm_choice=norm_choice)
    seeds = job["seeds"]
    criterion = cfg["select"].get("criterion", "action_error")
    model_errors = [e for s in seeds for e in per_seed[s]["holdout_info"].get("model_one_step_error", [])]
    if criterion == "auto":  # one criterion per cell, from every seed's fold models, so the pooled tables agree
        bar = float(cfg["select"].get("model_max_error", 0.5))
        used = "closed_loop" if float(np.mean(model_errors)) < bar else "action_error"
        for s in seeds:
            per_seed[s]["holdout"] = per_seed[s]["holdout_info"]["tables"][used]
    else:
        used = criterion
    race = None
    if rounds > 1:  # one race for the cell: every round plays each seed's next validation episodes
        for s in seeds:
            per_seed[s]["snaps"].load(per_seed[s]["es_step"], per_seed[s]["policy"])
        rollout_choice, race = utils.rollout_variant_race([per_seed[s]["policy"] for s in seeds], ds, cfg,
                                                          [_val_seed(job, s) for s in seeds])
        pooled_val = race.pop("validation_variant")
        for s, table in zip(seeds, race.pop("per_seed"), strict=True):
            per_seed[s]["variant_val"] = table
        one_round_choice = utils.parse_candidate(choose_candidate(race["first_round"], higher_is_better=True))
    else:
        pooled_val = {c: float(np.mean([per_seed[s]["variant_val"][c] for s in seeds]))
                      for c in per_seed[seeds[0]]["variant_val"]}
        rollout_choice = utils.parse_candidate(choose_candidate(pooled_val, higher_is_better=True))
    steps = per_seed[seeds[0]]["snaps"].steps()
    cands = [utils.candidate_key(k, lam, st) for st in steps for k, lam in utils.variant_candidates(cfg)]
    pooled_hold = {c: float(np.mean([per_seed[s]["holdout"][c] for s in seeds])) for c in cands}
    holdout_choice = utils.parse_candidate(choose_candidate(pooled_hold, higher_is_better=False))
    bc_hold = {st: float(np.mean([per_seed[s]["holdout"][utils.candidate_key(1, utils.NETWORK_ONLY, st)]
                                  for s in seeds])) for st in steps}
    bc_hold_step = choose_candidate(bc_hold, higher_is_better=False)
    rows = []
    temperature = float(cfg["interp"]["temperature"])
    for seed in seeds:
        d = per_seed[seed]
        policy, snaps = d["policy"], d["snaps"]
        base = {"grid": job["grid"], "cell": job["cell"], "seed": seed, "episodes": job["episodes"], "steps": job["steps"],
                "n_train": int(ds.obs.shape[0]), "n_episodes_data": ds.num_episodes,
                "input_norm": given["network"]["input_norm"], "select_interval": int(cfg["select"]["interval"]),
                **({"input_norm_chosen": d["input_norm"], "input_norm_heldout_mse": d["norm_choice"]["heldout_mse"]}
                   if d["norm_choice"] else {}),
                "val_scheme": job.get("val_scheme") or "shared", "val_seed": _val_seed(job, seed),
                "val_episodes": job["val_episodes"], "val_rounds": rounds, **_search_record(ds),
                "action_horizon": ds.action_horizon, "ema": float(cfg["optim"]["ema"]),
                **({"holdout_criterion": criterion, "holdout_criterion_used": used,
                    "model_one_step_error": model_errors} if criterion != "action_error" else {})}

        def emit(method, actor, base=base, seed=seed, d=d, **extra):
            t = time.perf_counter()
            r, diag = utils.run_eval(actor, ds, job["episodes"], EVAL_SEED)
            # "seconds": this row's share of the job (a fifth of the seed's training and selection, and its own
            # eval), so that the shares sum to the job's time (rows cached before "seconds_share" count every
            # earlier eval of their seed again)
            rows.append({**base, "key": job["key"] + f"+{method}+seed{seed}", "job_key": job["key"], "method": method,
                         **utils.summarize(r), **diag, **extra, "seconds_share": True,
                         "seconds": d["seconds"] / 5 + time.perf_counter() - t})

        snaps.load(job["steps"], policy)
        emit("mlp_bc", policy, history=d["history"])
        snaps.load(d["es_step"], policy)
        emit("mlp_bc_es", policy, best_step=d["es_step"], validation_bc={str(k): v for k, v in d["val"].items()})
        emit("mcnn_interp_rollout", utils.make_variant(policy, ds.obs, ds.act, k=rollout_choice["k"],
                                                       lamda=rollout_choice["lamda"], temperature=temperature),
             best_step=d["es_step"], chosen=rollout_choice, validation_variant=d["variant_val"],
             pooled_validation=pooled_val, **({"validation_race": race} if race else {}))
        if race:  # the choice the race's first round alone makes, on the same network and eval seeds
            if one_round_choice == rollout_choice:  # the same actor: its eval is the row above, not run twice
                rows.append({**rows[-1], "key": job["key"] + f"+mcnn_interp_rollout1+seed{seed}",
                             "method": "mcnn_interp_rollout1", "chosen": one_round_choice, "seconds": 0.0})
            else:
                emit("mcnn_interp_rollout1", utils.make_variant(policy, ds.obs, ds.act, k=one_round_choice["k"],
                                                                lamda=one_round_choice["lamda"],
                                                                temperature=temperature),
                     best_step=d["es_step"], chosen=one_round_choice, pooled_validation=race["first_round"])
        snaps.load(bc_hold_step, policy)
        emit("mlp_bc_es_holdout", policy, best_step=bc_hold_step)
        snaps.load(holdout_choice["step"], policy)
        emit("mcnn_interp_holdout", utils.make_variant(policy, ds.obs, ds.act, k=holdout_choice["k"],
                                                       lamda=holdout_choice["lamda"], temperature=temperature),
             best_step=holdout_choice["step"], chosen=holdout_choice,
             holdout_errors_best={c: pooled_hold[c] for c in sorted(pooled_hold, key=pooled_hold.get)[:10]})
    return rows


def _search_record(ds) -> dict:
    """How the job's evaluations searched the memories (rows cached before this record have none)."""
    return {"eval_search": ds.eval_search, "eval_search_options": dict(ds.eval_search_options)}


def _job_cfg(job: dict) -> dict:
    """The recipe config of a main, ablations, early_stop or norms job."""
    cfg = _base_cfg(argparse.Namespace(steps=job["steps"]))
    cfg.update(task=job["cell"]["task"], num_episodes=job["cell"].get("num_episodes"),
               num_steps=job["cell"].get("num_steps"), seed=job["seed"], method=job["method"])
    if _reads_input_norm(job["method"]):  # the input the key names (the paper's mcnn z-scores with its bank)
        cfg["network"]["input_norm"] = _network_input(job)
    for k, v in job["overrides"].items():
        _set(cfg, k, v)
    return cfg


def run_job(job: dict) -> list[dict]:
    import torch
    import utils

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    cfg = _job_cfg(job)
    ds = _dataset(cfg)
    torch.manual_seed(job["seed"])
    policy, loss, bank = utils.make_policy(job["method"], ds, cfg, seed=job["seed"])
    history = []
    best = {"score": -math.inf, "step": None, "state": None}
    if loss is not None:
        rb = utils.make_replay_buffer(ds, cfg, job["method"], bank=bank, seed=job["seed"])
        eval_fn, interval = None, max(job["steps"] // 5, 1)
        if job["grid"] == "early_stop":  # score on the validation seeds, keep the best weights
            interval = max(job["steps"] // 10, 1)

            def eval_fn(step):
                r, _ = utils.run_eval(policy, ds, job["val_episodes"], VAL_SEED, diagnostics=False)
                score = utils.summarize(r)["normalized_mean"]
                if score > best["score"]:
                    # deepcopy: an MCNN actor's state holds its bank's extra state (a dict) beside the tensors
                    best.update(score=score, step=step, state=copy.deepcopy(policy.state_dict()))
                return {"normalized_mean": score}
        elif job["seed"] == 0 and job["grid"] == "main":  # learning curves, one seed
            def eval_fn(step):
                r, d = utils.run_eval(policy, ds, 10, VAL_SEED + 1000)
                return {"normalized_mean": utils.summarize(r)["normalized_mean"], **d}
        history = utils.train_policy(policy, loss, rb, steps=job["steps"], lr=cfg["optim"]["lr"], progress=False,
                                     eval_fn=eval_fn, eval_interval=interval,
                                     **utils.optim_options(cfg, job["method"]))
    suffix, extra = "", {}
    if best["state"] is not None:
        policy.load_state_dict(best["state"])
        suffix, extra = "_es", {"best_step": best["step"], "best_validation": best["score"]}
    train_s = time.perf_counter() - t0
    result, diag = utils.run_eval(policy, ds, job["episodes"], EVAL_SEED)
    base = {k: job[k] for k in ("key", "grid", "cell", "seed", "episodes", "steps")}
    base.update(table=job.get("table"), label=job.get("label"), aliases=job.get("aliases"),
                n_train=int(ds.obs.shape[0]), n_episodes_data=ds.num_episodes,
                input_norm=cfg["network"]["input_norm"], **_search_record(ds), **extra)
    rows = [{**base, "method": job["method"] + suffix, **utils.summarize(result), **diag, "history": history,
             "train_seconds": train_s, "seconds": time.perf_counter() - t0}]
    if job["method"] == "mlp_bc" and job["grid"] in ("main", "early_stop"):
        # the variant: choose lambda on validation episodes, then report on the eval episodes
        t1 = time.perf_counter()
        val = {}
        actor = _interp_from_bc(policy, ds, INTERP_LAMBDAS[0])
        for lam in INTERP_LAMBDAS:
            actor.blend.lamda = float(lam)
            r, _ = utils.run_eval(actor, ds, job["val_episodes"], VAL_SEED, diagnostics=False)
            val[str(lam)] = utils.summarize(r)["normalized_mean"]
        chosen = max(INTERP_LAMBDAS, key=lambda lam: (val[str(lam)], -INTERP_LAMBDAS.index(lam)))
        actor.blend.lamda = float(chosen)
        r, d = utils.run_eval(actor, ds, job["episodes"], EVAL_SEED)
        rows.append({**base, "key": base["key"] + "+interp", "method": "mcnn_interp" + suffix, **utils.summarize(r),
                     **d, "lamda": chosen, "validation": val, "train_seconds": train_s,
                     "seconds": train_s + time.perf_counter() - t1})
    return rows


# ----------------------------------------------------------------------------- main
def _prebuild(jobs) -> None:
    """Builds the datasets the jobs need (once, before the workers start)."""
    import utils

    done = set()
    for j in jobs:
        task = j["cell"]["task"]
        if task in done:
            continue
        done.add(task)
        build = {"num_episodes": 100} if task.endswith("-expert") else {}
        utils.make_dataset({"task": task, "build": build, "num_episodes": None, "num_steps": None})


def build_parser() -> argparse.ArgumentParser:
    """The runner's command line (``main`` parses it; tests build jobs from it)."""
    from torchrl_mcnn.modules.normalization import INPUT_NORMS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--grid", choices=["main", "ablations", "early_stop", "select", "norms", "backbones", "all"],
                   default="main")
    p.add_argument("--norms", nargs="+", default=["none"], choices=INPUT_NORMS,
                   help="norms grid: the MLP-BC input normalizations to run")
    p.add_argument("--input-norm", default=None, choices=(*INPUT_NORMS, "auto"),
                   help="the network's input normalization in the select, backbones, main, early_stop and "
                        "ablations grids (default: the recipe's network.input_norm; auto: select grid only)")
    p.add_argument("--tasks", nargs="+", default=None,
                   help="cells for these tasks (project names or local Minari ids) instead of the grid's own")
    p.add_argument("--num-episodes", type=int, nargs="+", default=None, help="with --tasks: demo counts")
    p.add_argument("--num-steps", type=int, nargs="+", default=None, help="with --tasks: transition counts")
    p.add_argument("--out-dir", type=Path, default=None,
                   help="write the cache (grid.jsonl) and the report (results.md, plots) in this folder")
    p.add_argument("--quick", action="store_true", help="a small grid: 3 cells, 1 seed, 2000 steps, 10 episodes")
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--adroit-episodes", type=int, default=ADROIT_EVAL_EPISODES,
                   help="eval episodes per seed on every task whose env is not PointMaze")
    p.add_argument("--maze-episodes", type=int, default=MAZE_EVAL_EPISODES,
                   help="eval episodes per seed on tasks whose env is PointMaze (project tasks and Minari ids alike)")
    p.add_argument("--val-episodes", type=int, default=20,
                   help="validation episodes per candidate (select grid: per seed, pooled over the seeds)")
    p.add_argument("--val-rounds", type=int, default=1,
                   help="select grid: the variant's (k, lambda) race over up to this many rounds of --val-episodes "
                        "per seed, candidates clearly worse than the leader leaving after each (the recipe's "
                        "select.val_rounds; 1: one round, the plain best pooled mean)")
    p.add_argument("--action-horizon", type=int, default=1,
                   help="select grid: the network and the memories predict the next H actions, executed with ACT's "
                        "temporal ensemble (the recipe's network.action_horizon; 1: one action)")
    p.add_argument("--ema", type=float, default=0.0,
                   help="select grid: snapshots, validation and every row use a moving average of the MLP-BC "
                        "network's weights with this decay (the recipe's optim.ema; 0: the weights themselves)")
    p.add_argument("--select-interval", type=int, default=2000, help="select grid: steps between snapshots")
    p.add_argument("--val-seeds", default="per_seed", choices=["per_seed", "shared"],
                   help="select grid: each training seed validates on its own episode seeds (per_seed) or all on "
                        f"the same ones from {VAL_SEED} (shared, the grid's first rows)")
    p.add_argument("--holdout-criterion", default="action_error", choices=["action_error", "closed_loop", "auto"],
                   help="select grid: what holdout selection scores candidates by (the recipe's select.criterion; "
                        "auto: the closed loop in a dynamics model where that model predicts held-out episodes well)")
    p.add_argument("--ablation-seeds", type=int, default=2)
    p.add_argument("--ablation-episodes", type=int, default=50)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--cache", type=Path, default=None,
                   help="the JSONL cache (default benchmarks/results/grid.jsonl; backbones.jsonl for --grid backbones)")
    p.add_argument("--backbones-cache", type=Path, default=BACKBONES_CACHE,
                   help="the backbones grid's cache, also read for the report's Backbones section")
    p.add_argument("--methods", nargs="+", default=None, help="backbones grid: only these methods (and nn1 if named)")
    p.add_argument("--diffusion-steps", type=int, default=None, help="backbones grid: diffusion steps (else --steps)")
    p.add_argument("--bet-steps", type=int, default=None, help="backbones grid: BeT steps (else --steps)")
    p.add_argument("--bet-trunk", choices=["official", "small"], default="official",
                   help="backbones grid: official 6x6x120 or small 4x4x72 minGPT trunk")
    p.add_argument("--diffusion-lr", type=float, default=None, help="backbones grid: diffusion lr (else the group's)")
    p.add_argument("--bet-lr", type=float, default=None, help="backbones grid: BeT lr (else the group's 5.5e-5)")
    p.add_argument("--bet-batch", type=int, default=None,
                   help="backbones grid: BeT windows per batch (else optim.batch_size, 256; each window trains all its tokens)")
    p.add_argument("--bet-sampling", choices=["sample", "argmax"], default="sample",
                   help="backbones grid: BeT's bin at evaluation (official: a multinomial sample; argmax: the most likely)")
    p.add_argument("--backbone-ks", type=int, nargs="+", default=None,
                   help="backbones grid: the variants' k candidates (default 1; part of the key otherwise)")
    p.add_argument("--bet-bins", type=int, default=None,
                   help="backbones grid: BeT's number of k-means action bins K (else the official 64)")
    p.add_argument("--snapshots", type=int, default=4, help="backbones grid: validation snapshots per run")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "results.md")
    p.add_argument("--report-only", action="store_true")
    p.add_argument("--limit", type=int, default=None, help="run at most this many new jobs")
    return p


def main(argv=None) -> None:
    args = build_parser().parse_args(argv)
    if args.out_dir is not None:
        args.out_dir.mkdir(parents=True, exist_ok=True)
        args.cache, args.out = args.out_dir / "grid.jsonl", args.out_dir / "results.md"
        args.backbones_cache = args.out_dir / "backbones.jsonl"
    if args.cache is None:
        args.cache = ROOT / "benchmarks" / "results" / "grid.jsonl"
    main_cache = args.cache  # the report reads both caches; new backbone rows go to their own file
    if args.grid == "backbones" and not args.quick:
        args.cache = args.backbones_cache
    if args.quick:
        args.steps, args.seeds, args.adroit_episodes, args.maze_episodes, args.val_episodes = 2000, [0], 10, 10, 5
        args.cache = args.cache.with_name("grid_quick.jsonl")
        args.out = args.out.with_name("results_quick.md")
    args.main_cache = args.cache if args.quick else main_cache  # the report's header names it
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    os.environ.setdefault("MINARI_DATASETS_PATH", str(ROOT / "data_cache" / "minari"))
    command = "python recipes/benchmark.py " + " ".join(argv if argv is not None else sys.argv[1:])
    args.cache.parent.mkdir(parents=True, exist_ok=True)
    rows = [json.loads(line) for line in args.cache.read_text().splitlines()] if args.cache.exists() else []
    if not args.report_only:
        done = _done_keys(rows)
        todo = _share_variant_training([j for j in _jobs(args) if j["key"] not in done])
        if args.limit is not None:
            todo = todo[: args.limit]
        log.info("%d jobs to run (%d cached rows)", len(todo), len(rows))
        _prebuild(todo)
        from tqdm.auto import tqdm

        ctx = mp.get_context("fork")
        machine = _machine()
        with ctx.Pool(args.workers) if args.workers > 1 else _Serial() as pool, open(args.cache, "a") as f:
            for new in tqdm(pool.imap_unordered(_run, todo), total=len(todo), desc="jobs"):
                new = [{**r, "table": t, "label": lab, "machine": machine} for r in new
                       for t, lab in (r.pop("aliases", None) or [(r.get("table"), r.get("label"))])]
                for r in new:
                    f.write(json.dumps(r) + "\n")
                    f.flush()
                    rows.append(r)
                    log.info("%s %s seed %s: %.1f (%.0fs)", " ".join(_cell_name(r["cell"])), r["method"], r["seed"],
                             r["normalized_mean"], r["seconds"])
    # the main cache, the backbones cache and its siblings backbones_*.jsonl (a second runner's, e.g. one per backbone)
    others = [main_cache, args.backbones_cache, *sorted(args.backbones_cache.parent.glob("backbones_*.jsonl"))]
    seen = {r["key"] for r in rows}
    for path in dict.fromkeys(p for p in others if p != args.cache and p.exists()):
        for line in path.read_text().splitlines():
            r = json.loads(line)
            if r["key"] not in seen:  # a job run by two runners counts once
                seen.add(r["key"])
                rows.append(r)
    write_report(rows, args.out, command, args)


#: a backbone variant whose network is trained exactly as its baseline's (same module, loss and seed): one
#: training scores both rows. ``diffusion_interp`` trains an MCNN+Diffusion actor (lambda 1e9), so it runs alone.
SHARED_VARIANT_TRAINING = {"bet_interp": "bet", "diffusion_bc_interp": "diffusion_bc",
                           "torchrl_diffusion_interp": "torchrl_diffusion"}


def _share_variant_training(todo: list[dict]) -> list[dict]:
    """Folds each variant job (``bet_interp``, ``diffusion_bc_interp``, ``torchrl_diffusion_interp``) into its
    baseline's job of the same cell, seed and budget when both are to run.

    Both train the same network (``make_backbone_policy`` builds the same module and loss for either), so the
    baseline's job trains once and scores both rows; a variant whose baseline is cached runs on its own.
    """
    variants = {j["key"] for j in todo if j["grid"] == "backbones" and j["method"] in SHARED_VARIANT_TRAINING}
    folded = set()
    for j in todo:
        for variant, base in SHARED_VARIANT_TRAINING.items():
            if j["grid"] != "backbones" or j["method"] != base:
                continue
            sibling = json.dumps({**json.loads(j["key"]), "method": variant}, sort_keys=True)
            if sibling in variants:
                j["variant_key"], j["variant_method"] = sibling, variant
                folded.add(sibling)
    return [j for j in todo if j["key"] not in folded]


def _run(job: dict) -> list[dict]:
    if job["grid"] == "backbones":  # one failing job is logged and left uncached (a rerun retries it)
        try:
            return run_backbone_job(job)
        except Exception:
            log.exception("job %s failed", job["key"])
            return []
    return run_select_cell(job) if job["grid"] == "select" else run_job(job)


class _Serial:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def imap_unordered(self, fn, it):
        return map(fn, it)
#: the backbones' interpolating variants (utils.INTERP_BACKBONE_METHODS)
BACKBONE_VARIANT_METHODS = ("diffusion_interp", "bet_interp", "diffusion_bc_interp", "torchrl_diffusion_interp")


SMALL_BET_TRUNK = {"backbone.n_layer": 4, "backbone.n_head": 4, "backbone.n_embd": 72}  # Chi et al.'s BeT baseline


def _backbone_jobs(args, cell: dict, episodes: int) -> list[dict]:
    """nn1 once per cell (nothing trained), then every backbone method per seed (seed-major: seed 0 first)."""
    methods = [m for m in BACKBONE_GRID_METHODS if not args.methods or m in args.methods]
    norm = args.input_norm or _base_cfg(args)["network"]["input_norm"]
    if norm == "auto":
        raise ValueError("--input-norm auto is for the select grid; give the backbones grid one normalization.")
    # keys made before the input normalization joined them were all isotropic: those stay valid
    key_norm = None if norm == "isotropic" else norm
    jobs = []
    if not args.methods or "nn1" in args.methods:
        jobs.append(dict(grid="backbones", cell=cell, method="nn1", seed=0, episodes=episodes, overrides={}, steps=0))
    for seed in args.seeds:
        for method in methods:
            over: dict = {}
            if method in BET_GRID_METHODS:
                steps = args.bet_steps or args.steps
                if args.bet_trunk == "small":
                    over.update(SMALL_BET_TRUNK)
                if args.bet_lr is not None:
                    over["optim.lr"] = args.bet_lr
                if args.bet_batch is not None:
                    if args.bet_batch < 1:
                        raise ValueError(f"--bet-batch must be >= 1, got {args.bet_batch}.")
                    over["optim.batch_size"] = args.bet_batch
                if args.bet_sampling != "sample":  # the official draw stays out of the key (rows cached before it)
                    over["backbone.sampling"] = args.bet_sampling
                if args.bet_bins is not None:
                    if args.bet_bins < 1:
                        raise ValueError(f"--bet-bins must be >= 1, got {args.bet_bins}.")
                    if args.bet_bins != 64:  # the official K stays out of the key
                        over["backbone.num_bins"] = args.bet_bins
            else:
                steps = args.diffusion_steps or args.steps
                if args.diffusion_lr is not None:
                    over["optim.lr"] = args.diffusion_lr
            if method in BACKBONE_VARIANT_METHODS and getattr(args, "val_rounds", 1) != 1:  # raced (k, lambda)
                over["select.val_rounds"] = args.val_rounds
            if method in BACKBONE_VARIANT_METHODS and args.backbone_ks and list(args.backbone_ks) != [1]:
                if any(k < 1 for k in args.backbone_ks):
                    raise ValueError(f"--backbone-ks must be positive integers, got {args.backbone_ks}.")
                over["interp.ks"] = list(args.backbone_ks)
            # TorchRL's DiffusionActor reads the raw observation whatever the setting: one row serves every norm
            jobs.append(dict(grid="backbones", cell=cell, method=method, seed=seed, episodes=episodes, overrides=over,
                             steps=steps, snapshots=args.snapshots,
                             input_norm=None if method in RAW_INPUT_METHODS else key_norm))
    return jobs


def _backbone_cfg(job: dict) -> dict:
    import utils

    cfg = _base_cfg(argparse.Namespace(steps=job["steps"]))
    cfg.pop("defaults", None)
    utils.apply_backbone(cfg, utils.method_backbone(job["method"]))
    cfg["optim"]["steps"] = job["steps"]
    cfg.update(task=job["cell"]["task"], num_episodes=job["cell"].get("num_episodes"),
               num_steps=job["cell"].get("num_steps"), seed=job["seed"], method=job["method"])
    cfg["interp"]["lambdas"] = list(INTERP_LAMBDAS)
    # the backbone variants' k = 1 candidates unless --backbone-ks says otherwise (in the key): the rows measured so
    # far chose lambda among k = 1 candidates only, and each further k adds a validation rollout per lambda
    cfg["interp"]["ks"] = [1]
    cfg["network"]["input_norm"] = job.get("input_norm") or "isotropic"  # None: a key made before norms joined it
    cfg["select"].update(mode="rollout", early_stop=True, val_episodes=job["val_episodes"], val_seed=VAL_SEED,
                         interval=max(job["steps"] // max(job.get("snapshots") or 4, 1), 1))
    for k, v in job["overrides"].items():
        _set(cfg, k, v)
    utils.validate_config(cfg)
    return cfg


def run_backbone_job(job: dict) -> list[dict]:
    """One backbone method, one seed: the last score and the best-on-validation one (CORL's last and best).

    Training takes a snapshot every ``select.interval`` steps, each scored on the validation seeds
    (``VAL_SEED``...). *Last*: the weights after the last step (for a variant, with lambda chosen on the
    validation seeds around them). *Best*: the recipe's :func:`select_policy` (the best snapshot; for a
    variant, then its lambda on the validation seeds). Both are scored on the eval seeds (``EVAL_SEED``...).
    """
    import torch
    import utils

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    cfg = _backbone_cfg(job)
    ds = _dataset(cfg)
    base = {k: job[k] for k in ("key", "grid", "cell", "seed", "episodes", "steps")}
    base.update(n_train=int(ds.obs.shape[0]), n_episodes_data=ds.num_episodes, overrides=job["overrides"],
                input_norm=cfg["network"]["input_norm"], lr=cfg["optim"]["lr"], batch_size=int(cfg["optim"]["batch_size"]),
                val_episodes=job["val_episodes"], **_search_record(ds))
    torch.manual_seed(job["seed"])
    policy, loss, _ = utils.make_policy(job["method"], ds, cfg, seed=job["seed"])
    if loss is None:  # nn1
        result, diag = utils.run_eval(policy, ds, job["episodes"], EVAL_SEED)
        return [{**base, "method": job["method"], **utils.summarize(result), **diag,
                 "seconds": time.perf_counter() - t0}]
    rb = utils.make_replay_buffer(ds, cfg, job["method"], seed=job["seed"])
    snapshots, val, spent = utils.Snapshots(None), {}, [0.0]

    def eval_fn(step):
        t = time.perf_counter()
        snapshots.save(step, policy)
        val[step] = utils.rollout_scores(policy, ds, cfg)
        spent[0] += time.perf_counter() - t
        return {"validation_score": val[step]}

    t_train = time.perf_counter()
    history = utils.train_policy(policy, loss, rb, steps=job["steps"], lr=cfg["optim"]["lr"], progress=False,
                                 eval_fn=eval_fn, eval_interval=int(cfg["select"]["interval"]), resume=False,
                                 **utils.optim_options(cfg, job["method"]))
    step_ms = 1000 * (time.perf_counter() - t_train - spent[0]) / job["steps"]
    # the last weights, to score the variant from them after the baseline's best snapshot is loaded (extra state too)
    trained = copy.deepcopy(policy.state_dict()) if job.get("variant_key") else None
    train_seconds = time.perf_counter() - t_train
    shared = {"step_ms": step_ms, "history": history, "train_seconds": train_seconds}
    rows = [{**base, "method": job["method"], **_score_backbone(job["method"], policy, ds, cfg, job, snapshots, val),
             **shared, "seconds": time.perf_counter() - t0}]
    if job.get("variant_key"):  # the variant trains the same network (same seed, config and loss): score it here
        variant = job.get("variant_method", "bet_interp")
        policy.load_state_dict(trained)
        rows.append({**base, "key": job["variant_key"], "method": variant, "trained_with": job["key"],
                     **_score_backbone(variant, policy, ds, cfg, job, snapshots, val), **shared,
                     "seconds": time.perf_counter() - t0})
    return rows


def _score_backbone(method: str, policy, ds, cfg: dict, job: dict, snapshots, val: dict) -> dict:
    """``method``'s last and best-on-validation scores from a trained ``policy`` and its validated snapshots."""
    import utils

    variant = method in utils.INTERP_BACKBONE_METHODS
    last_extra = {}
    if variant:  # the last step's network, lambda chosen on the validation seeds (raced with --val-rounds)
        chosen, evidence = utils.choose_variant_by_rollout(policy, ds, cfg)
        last_policy = utils.backbone_variant(policy, ds, cfg, lamda=chosen["lamda"], k=chosen["k"])
        last_extra = {"lamda": chosen["lamda"], "k": chosen["k"], **evidence}
    else:
        last_policy = policy
    result, diag = utils.run_eval(last_policy, ds, job["episodes"], EVAL_SEED)
    last = {**utils.summarize(result), **diag}
    if variant and last_policy is policy:
        utils.backbone_variant(policy, ds, cfg, lamda=utils.NETWORK_ONLY)
    best_policy, selection = utils.select_policy(method, policy, ds, cfg, job["seed"], snapshots, val)
    chosen = selection["chosen"]
    if chosen["step"] == job["steps"] and (not variant or (chosen.get("lamda"), chosen.get("k"))
                                           == (last_extra.get("lamda"), last_extra.get("k"))):
        best = {k: last[k] for k in last}  # the same weights (and lambda), reseeded: the same episodes
    else:
        r, d = utils.run_eval(best_policy, ds, job["episodes"], EVAL_SEED)
        best = {**utils.summarize(r), **d}
    return {**last, **last_extra, "best": best, "best_step": chosen["step"], "best_lamda": chosen.get("lamda"),
            "best_k": chosen.get("k"),
            "validation": {str(k): v for k, v in val.items()},
            "selection": {k: v for k, v in selection.items() if k != "chosen"}}


if __name__ == "__main__":
    main()
