"""The benchmark report: ``docs/results.md`` and its plots, rebuilt from the runner's JSONL caches.

    python recipes/benchmark.py --report-only --out docs/results.md

Every figure comes from a cached row (``benchmarks/results/*.jsonl``); nothing here trains or evaluates (a few
sections read a constant or a name of the library or the recipe, imported where they are written). The grids themselves are defined in ``recipes/benchmark_grid.py`` and run by ``recipes/benchmark.py``.
"""

from __future__ import annotations

import argparse
import functools
import importlib.metadata as md
import json
import logging
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
from benchmark_grid import (
    ADROIT_EVAL_EPISODES,
    BACKBONE_GRID_METHODS,
    BET_GRID_METHODS,
    EVAL_SEED,
    INTERP_LAMBDAS,
    MAZE_EVAL_EPISODES,
    RAW_INPUT_METHODS,
    ROOT,
    VAL_SEED,
    VAL_SEED_STRIDE,
    _backbone_cells,
    _base_cfg,
    _cell_name,
    _cells,
    _eval_episodes,
    _planned_cells,
)

log = logging.getLogger("benchmark")


# ----------------------------------------------------------------------------- report
def _versions() -> str:
    names = ["torch", "torchrl", "tensordict", "minari", "gymnasium", "gymnasium-robotics", "mujoco", "numpy"]
    vs = []
    for n in names:
        try:
            vs.append(f"{n} {md.version(n)}")
        except md.PackageNotFoundError:
            pass
    return f"Python {platform.python_version()}, " + ", ".join(vs)


def _machines(rows: list[dict]) -> str:
    """How many rows each recorded CPU computed (rows written before 2026-12-24 did not record one)."""
    counts: dict[str, int] = {}
    for r in rows:
        m = r.get("machine")
        env = "".join(f", {k}={v}" for k, v in sorted((m or {}).get("rounding_env", {}).items()))
        name = f"{m['cpu']} ({m['cpu_capability']}, torch {m['torch']}{env})" if m else "not recorded"
        counts[name] = counts.get(name, 0) + 1
    return ("; ".join(f"{n}: {c} row{'' if c == 1 else 's'}" for n, c in sorted(counts.items(), key=lambda kv: -kv[1]))
            + ". The same code, seed and data give other per-seed scores on another CPU (its rounding differs); "
              "see docs/analysis.md, twenty-seventh and twenty-eighth sessions.")


def _stats(rows: list[dict]) -> dict:
    scores = [s for r in rows for s in (r["normalized_per_episode"] or [])]
    per_seed = [r["normalized_mean"] for r in rows]
    arr = np.asarray(scores, dtype=float)
    return {
        "mean": float(arr.mean()) if arr.size else math.nan,
        "se": float(arr.std(ddof=1) / math.sqrt(arr.size)) if arr.size > 1 else math.nan,
        "per_seed": per_seed,
        "success": float(np.mean([r["success_rate"] for r in rows])),
        "w_train": _mean(rows, "w_train_mean"),
        "w_eval": _mean(rows, "w_eval_mean"),
        "w001": _mean(rows, "w_eval_gt_001"),
        "w05": _mean(rows, "w_eval_gt_05"),
        "d_med": _mean(rows, "d_eval_median"),
        "seconds": float(np.mean([r["seconds"] for r in rows])),
        "steps": rows[0]["steps"] if rows[0]["method"] not in ("nn1", "vinn") else 0,
        "n": len(rows),
        "lamda": [r.get("lamda") for r in rows] if rows[0]["method"].startswith("mcnn_interp") else None,
        "best_step": [r.get("best_step") for r in rows] if rows[0].get("best_step") is not None else None,
    }


def _job_minutes(rows: list[dict]) -> str:
    """Worker-minutes per grid. An MLP-BC job also makes the variant row, whose ``seconds`` include the training.

    Select rows cached before ``seconds_share`` count their seed's earlier evals again (up to about twice the job's
    time); the report says how many of its select minutes come from such rows.
    """
    by_key = {r["key"]: r for r in rows}  # a run shared by several ablation tables is cached once per table
    total: dict[str, float] = {}
    for r in by_key.values():
        if r["key"] + "+interp" in by_key:  # counted with its variant row
            continue
        bc = by_key.get(r["key"].removesuffix("+interp")) if r["key"].endswith("+interp") else None
        t = r["seconds"] + (bc["seconds"] - bc["train_seconds"] if bc else 0.0)
        total[r["grid"]] = total.get(r["grid"], 0.0) + t
        if r["grid"] == "select" and not r.get("seconds_share"):
            total["_old_select"] = total.get("_old_select", 0.0) + t
    old = total.pop("_old_select", 0.0)
    return ", ".join(f"{g} {t / 60:.0f}" + (f" ({old / 60:.0f} of them from rows that count their seed's earlier evals "
                                            "again, an overcount of up to 2x)" if g == "select" and old else "")
                     for g, t in total.items())


def _mean(rows, key):
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(vals)) if vals else None


def _fmt(x, nd=1):
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def _fmt_choice(row: dict, lamda_key: str, k_key: str) -> str:
    """A backbone variant's chosen lambda, with its k where that is not 1 (``k=10 0.3``)."""
    k = row.get(k_key) or 1
    return _fmt_lambda(row.get(lamda_key)) if k == 1 else f"k={k} {_fmt_lambda(row.get(lamda_key))}"


def _fmt_lambda(x) -> str:
    """A lambda as the docs write it: ``0.3``, ``10``, ``1e9`` (the backbone alone), ``–`` for none."""
    if x is None:
        return "–"
    return f"{x:g}".replace("e+0", "e").replace("e+", "e")


METHOD_LABEL = {"nn1": "1-NN", "vinn": "VINN", "mlp_bc": "MLP-BC (z-scored input)",
                "mlp_bc_default": "MLP-BC (input {norm}: the recipe's default; `--grid norms`)",
                "mcnn": "MCNN+MLP (paper setting)",
                "mcnn_interp": "MCNN-interp (variant)", "mlp_bc_oversample": "MLP-BC oversampled",
                "mlp_bc_es": "MLP-BC, early-stopped", "mcnn_interp_es": "MCNN-interp, early-stopped network"}
PLOT_METHODS = ("mcnn", "mlp_bc", "nn1", "vinn", "mcnn_interp", "mcnn_interp_es")


def _row_input(row: dict) -> str:
    """The network input a main, early_stop or ablations row recorded ("zscore" for rows cached before they did)."""
    return row.get("input_norm") or "zscore"


def _main_input_norm(rows: list[dict]) -> str:
    """The network input of a main-grid MLP-BC group: "zscore" for rows cached before rows recorded it (the default
    then), else the recorded one; a group that mixes inputs is an error, never one averaged row."""
    norms = {_row_input(r) for r in rows}
    if len(norms) > 1:
        cell = json.dumps(rows[0]["cell"], sort_keys=True)
        raise ValueError(f"main-grid rows of {cell}, method {rows[0]['method']}, mix network inputs {sorted(norms)}; "
                         "move the rows of one input to another cache (--cache / --out-dir)")
    return norms.pop()


def _mlp_bc_label(rows: list[dict], zscore_label: str, other: str) -> str:
    """``zscore_label`` for z-scored main-grid MLP-BC rows, else ``other`` with their input in ``{norm}``."""
    norm = _main_input_norm(rows)
    return zscore_label if norm == "zscore" else other.format(norm=norm)


#: the main grid's methods with a network input: the MLP-BC network and the variant built on it
NETWORK_INPUT_METHODS = ("mlp_bc", "mcnn_interp")


def _main_parts(main: list[dict], methods: tuple[str, ...] = NETWORK_INPUT_METHODS) -> list[tuple[str, list[dict]]]:
    """The main (or early_stop) grid's rows, one part per network input of its ``methods`` rows (MLP-BC and the
    variant built on it), z-scored first (the rows cached before the input was a setting). The other rows (1-NN,
    VINN, the paper's MCNN, which z-scores with its bank) read no network input and join every part that has
    network rows of their cell."""
    nets = [r for r in main if r["method"] in methods]
    norms = sorted({_row_input(r) for r in nets}, key=lambda n: (n != "zscore", n))
    if len(norms) <= 1:
        return [(norms[0] if norms else "zscore", main)]
    parts = []
    for n in norms:
        own = [r for r in nets if _row_input(r) == n]
        cells = {json.dumps(r["cell"], sort_keys=True) for r in own}
        parts.append((n, [r for r in main if r["method"] not in methods
                          and json.dumps(r["cell"], sort_keys=True) in cells] + own))
    return parts


def _key_input(row: dict) -> str | None:
    """The network input a row's job key names (None: z-scored, or no network input)."""
    try:
        fields = json.loads(row.get("job_key", row["key"]))
    except json.JSONDecodeError:
        return None
    return fields.get("input_norm") if isinstance(fields, dict) else None


def _main_label(method: str, rows: list[dict], default_norm: str) -> str:
    """A main-grid row's label; the MLP-BC and variant rows say their network input unless it is z-scored."""
    if method == "mlp_bc":
        return _mlp_bc_label(rows, METHOD_LABEL[method], "MLP-BC (input {norm})")
    if method == "mcnn_interp":
        return _mlp_bc_label(rows, METHOD_LABEL[method], "MCNN-interp (variant, input {norm})")
    return METHOD_LABEL[method].format(norm=default_norm)


def _group(rows: list[dict]) -> tuple[list[str], dict]:
    """The cells (as sorted JSON, in first-seen order) and the rows of each (cell, method)."""
    cells, by = [], {}
    for r in rows:
        c = json.dumps(r["cell"], sort_keys=True)
        if c not in cells:
            cells.append(c)
        by.setdefault((c, r["method"]), []).append(r)
    return cells, by


def _variant_1m_section(path: Path, rows: list[dict]) -> list[str]:
    """The PointMaze 1M variant job's wall time, exact search against ``search.backend=auto``
    (``benchmarks/bench_variant_1m.py``), beside the main grid's variant jobs of the same cell (before)."""
    if not path.exists():
        return []
    d = json.loads(path.read_text())
    runs = d["runs"]
    cell = {"task": d["task"], "num_steps": d["num_steps"]}
    before = sorted(round(r["seconds"]) for r in rows
                    if r["grid"] == "main" and r["method"] == "mcnn_interp" and r["cell"] == cell)
    lines = [f"## Wall time of the {d['task']} {d['num_steps'] // 1000}k variant job (lookups among "
             f"{d['memories']:,} memories)", "",
             f"Command: `{d['command'].strip()}` (`benchmarks/results/variant_1m.json`; 1 torch thread, load average "
             f"{d['load_average_1m_at_start']:.1f} at the start on {d['cpu_count']} cores). One MLP-BC network "
             f"({d['train_seconds']:.0f} s of training), then the variant's lambda chosen on "
             f"{d['val_episodes_per_lambda']} validation episodes per candidate and {d['episodes']} eval episodes, "
             "with each search in turn.", "",
             "| search | selection + eval s | job s | lambda | score | success |", "|---|---|---|---|---|---|"]
    for name, r in runs.items():
        label = name if name == r.get("searched_with", name) else f"{name} ({r['searched_with']})"
        lines.append(f"| {label} | {r['seconds']:.0f} | {r['job_seconds']:.0f} | {r['chosen_lambda']:g} | "
                     f"{_fmt(r['score'])} | {_fmt(100 * r['success_rate'], 0)}% |")
    lines.append("")
    if before:
        lines.append(f"- Before (the main grid's variant jobs of this cell, exact search, 3 seeds): "
                     f"{', '.join(map(str, before))} s.")
    for name, r in runs.items():
        if "speedup_vs_exact" in r:
            how = (f", faiss tuned on its first {r['search_options']['warmup_queries']} lookups (nprobe {r['effort']})"
                   if r.get("search_options", {}).get("warmup_queries") and r.get("effort") else "")
            lines.append(f"- `{name}`{how} against the exact search in the same process: "
                         f"**{r['speedup_vs_exact']:.1f}x** on the selection and evaluation.")
    for other in sorted(path.parent.glob(path.stem + "_*.json")):  # other runs of the same benchmark
        e = json.loads(other.read_text())
        for name, r in e["runs"].items():
            if "speedup_vs_exact" not in r:
                continue
            how = ("faiss tuned leave-one-out" if "search_options" not in r and other.stem.endswith("_loo")
                   else "the same search" if "search_options" not in r else "faiss, " + json.dumps(r["search_options"]))
            lines.append(f"- Another run (`{other.name}`), `{name}` ({how}): {r['seconds']:.0f} s against "
                         f"{e['runs']['exact']['seconds']:.0f} s exact ({r['speedup_vs_exact']:.1f}x), lambda "
                         f"{r['chosen_lambda']:g}, score {_fmt(r['score'])} (exact: {_fmt(e['runs']['exact']['score'])}); "
                         f"load average {e['load_average_1m_at_start']:.1f} at its start, "
                         f"{e['load_average_1m_at_end']:.1f} at its end.")
    if lines[-1].startswith("- Another run"):
        lines.append("- Wall times on this 2-core machine move with the other jobs running beside a benchmark: compare "
                     "the two searches within one run.")
    return lines + [""]


PEER_ROW_LABEL = {
    "d3rlpy": "d3rlpy 2.8.1 BC (the peer)",
    "plain": "ours, input none, bare loop (numpy indices, F.mse_loss)",
    "none": "ours, input none (BCLoss + replay buffer)",
    "isotropic": "ours, input isotropic",
    "zscore": "ours, input zscore",
    "zscore_clip": "ours, input zscore_clip",
}


PEER_CACHE = ROOT / "benchmarks" / "results" / "peer_bc.jsonl"


NEW_TASKS_DIR = ROOT / "benchmarks" / "results" / "new_tasks"  # the runner's --out-dir for tasks nothing was tuned on


def _cell_flags(cell: dict) -> str:
    """The runner's command-line flags for one cell."""
    size = (f" --num-steps {cell['num_steps']}" if cell.get("num_steps") is not None
            else f" --num-episodes {cell['num_episodes']}" if cell.get("num_episodes") is not None else "")
    return f"--tasks {cell['task']}{size}"


def _new_tasks_section(folder: Path, default_norm: str) -> list[str]:
    """Cells of tasks no setting was tuned on: the main and select grids' rows of ``folder``'s cache (``--out-dir``).

    Their rows live in their own cache, so the 15 cells' targets above never count them; the section repeats, for
    these cells, the main grid's table and the select grid's (its targets included) with the same code.
    """
    cache = folder / "grid.jsonl"
    if not cache.exists():
        return []
    rows = [json.loads(line) for line in cache.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r["grid"] in ("main", "select")]
    if not rows:
        return []
    cells = [json.loads(c) for c in sorted({json.dumps(r["cell"], sort_keys=True) for r in rows})]
    where = _project_path(folder)
    commands = "; ".join(
        f"`python recipes/benchmark.py --grid main {_cell_flags(c)} --out-dir {where}`, then `python recipes/benchmark.py "
        f"--grid select --input-norm {default_norm} --val-seeds per_seed --val-episodes 10 {_cell_flags(c)} "
        f"--out-dir {where}`" for c in cells)
    lines = ["## Tasks no setting was tuned on", "",
             f"Cells: {', '.join(' '.join(_cell_name(c)) for c in cells)}. Every setting of both grids (the recipe's "
             "defaults, the lambda and k candidates, the snapshot interval, the validation episodes) was fixed on the "
             "cells above before these were run, and none was changed for them: they check the fixed recipe where it "
             f"was never tuned. Commands: {commands} (its own report: `{where / 'results.md'}`). The rows are in "
             f"`{where / 'grid.jsonl'}`, not in the main cache, so the targets above never count them.", ""]
    main = [r for r in rows if r["grid"] == "main"]
    rerun = f"python recipes/benchmark.py --grid main {_cell_flags(cells[0])} --out-dir {where}"
    body, by = [], {}
    for i, (norm, part) in enumerate(_main_parts(main)):
        main_lines, _, part_by, _ = _main_section(part, rows, cells, default_norm, rerun=rerun,
                                                  title="Main grid" if i == 0 else f"Main grid (network input {norm})")
        body += main_lines + [""]
        if i == 0:  # the select tables compare with the first main-grid table (z-scored, if any)
            by = part_by
    for group, members in _select_groups([r for r in rows if r["grid"] == "select"], default_norm):
        body += _select_section(members, by, [], default=group[0] == default_norm, planned_cells=cells)
    return lines + [("#" + line) if line.startswith("#") else line for line in body]


DATA_SANITY = ROOT / "benchmarks" / "results" / "data_sanity.json"


def _demo_score_at_horizon(path: Path, task: str) -> float | None:
    """The normalized score of a dataset's own episodes over the eval horizon, from ``benchmarks/data_sanity.py``."""
    if not path.exists():
        return None
    return json.loads(path.read_text()).get("datasets", {}).get(task, {}).get("episode_normalized_at_horizon")


def _peer_eval_scores(path: Path, task: str, num_episodes: int) -> list[float]:
    """d3rlpy's BC scores on the eval seeds (``peer_bc.py --eval-seeds``), by training seed."""
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r["score"] for r in sorted(rows, key=lambda r: r["seed"])
            if r.get("seeds_kind") == "eval" and r["row"] == "d3rlpy" and r["task"] == task
            and r["num_episodes"] == num_episodes and r.get("num_steps") is None]


def _peer_section(path: Path, default_norm: str | None = None) -> list[str]:
    """MLP-BC against d3rlpy's BC on validation seeds (``benchmarks/peer_bc.py``): mean and SE over training seeds."""
    if not path.exists():
        return []
    every = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    rows = [r for r in every if r.get("seeds_kind", "validation") == "validation"]
    eval_rows = [r for r in every if r.get("seeds_kind") == "eval"]
    if not rows:
        return []
    lines = ["## MLP-BC against the peer's BC (validation seeds)", "",
             "Command: `PYTHONPATH=<d3rlpy 2.8.1> python benchmarks/peer_bc.py --task door-expert --num-episodes 10 "
             "--seeds ...` (`benchmarks/results/peer_bc.jsonl`). Every row: 256-256 ReLU MLP, tanh head, Adam 3e-4, "
             "batch 256, 10k steps, on the same demos, scored by our `evaluate` on validation episode seeds (from "
             f"{rows[0]['val_seed']}, {rows[0]['eps']} episodes per training seed), never the eval seeds. "
             "`±` is the standard error over training seeds.", "",
             "| task | data | row | score ± se | training seeds | per-seed means |", "|---|---|---|---|---|---|"]
    def table(rows):
        out = []
        cells = sorted({(r["task"], r["num_episodes"], r.get("num_steps")) for r in rows}, key=str)
        for task, n, n_steps in cells:
            size = _cell_name({"task": task, "num_episodes": n, "num_steps": n_steps})[1]
            for name in PEER_ROW_LABEL:
                vals = [r["score"] for r in sorted(rows, key=lambda r: r["seed"])
                        if (r["task"], r["num_episodes"], r.get("num_steps"), r["row"]) == (task, n, n_steps, name)]
                if not vals:
                    continue
                se = float(np.std(vals, ddof=1) / math.sqrt(len(vals))) if len(vals) > 1 else math.nan
                label = PEER_ROW_LABEL[name] + (" (the recipe's default)" if name == default_norm else "")
                out.append(f"| {task} | {size} | {label} | {_fmt(float(np.mean(vals)))} ± {_fmt(se)} | "
                           f"{len(vals)} | {', '.join(_fmt(v) for v in vals)} |")
        return out

    lines += [*table(rows), ""]
    if eval_rows:
        lines += ["### The same rows on the eval seeds", "",
                  "Command: the same with `--eval-seeds`: every row scored on the eval seeds of the grids (from "
                  f"{eval_rows[0]['val_seed']}, {eval_rows[0]['eps']} episodes per training seed), as the issue's "
                  "peer figure was. Run after the default was fixed; nothing is chosen from these rows.", "",
                  "| task | data | row | score ± se | training seeds | per-seed means |", "|---|---|---|---|---|---|",
                  *table(eval_rows), ""]
    sources: dict = {}
    for r in rows:
        if r.get("source"):
            sources.setdefault(r["source"], []).append(f"{r['row']} seed {r['seed']}")
    for src, which in sources.items():
        lines.append(f"- From {src}: {', '.join(which)}.")
    lines.append("- The same math, checked: from the same weights and batch, five Adam steps of `MLPBCActor` under "
                 "torchrl's `BCLoss` give the same losses and weights as a bare `F.mse_loss(tanh(MLP(s)), a)` loop "
                 "(`tests/test_shipped_parts.py::test_mlp_bc_under_torchrl_bcloss_takes_the_same_steps_as_a_bare_mse_loop`); "
                 "the rows differ only in their random draws.")
    lines.append("")
    hold_path = path.with_name("input_norm_holdout.jsonl")
    if hold_path.exists():
        hold = [json.loads(line) for line in hold_path.read_text().splitlines() if line.strip()]
        lines += ["### Choosing the normalization from the demonstrations alone", "",
                  "Command: `python benchmarks/input_norm_holdout.py --task T --num-episodes N|--num-steps N` "
                  "(`benchmarks/results/input_norm_holdout.jsonl`): MLP-BC's mean squared action error (normalized "
                  "units) on held-out episodes, the recipe's leave-episodes-out folds, after the last of 10k steps; "
                  "training seed 0; no rollout. Beside it, the validation-rollout score of the table above. "
                  "`network.input_norm=auto` picks the lowest held-out error.", "",
                  "| task | data | input | held-out MSE (last step) | validation score |", "|---|---|---|---|---|"]
        for r in hold:
            size = _cell_name({"task": r["task"], "num_episodes": r["num_episodes"], "num_steps": r["num_steps"]})[1]
            vals = [p["score"] for p in rows if p["task"] == r["task"] and p["row"] == r["norm"]
                    and p["num_episodes"] == r["num_episodes"] and p.get("num_steps") == r["num_steps"]]
            val = f"{_fmt(float(np.mean(vals)))} ({len(vals)} seeds)" if vals else "–"
            lines.append(f"| {r['task']} | {size} | {r['norm']} | {r['heldout_mse_last']:.4f} | {val} |")
        lines.append("")
    return lines + [""]


def _main_section(main: list[dict], rows: list[dict], planned_cells: list[dict], default_norm: str,
                  rerun: str = "python recipes/benchmark.py --grid main --workers 2",
                  title: str = "Main grid") -> tuple[list[str], list, dict, dict]:
    """The main grid's table: its lines, cells, rows by (cell, method) and per-(cell, method) statistics."""
    lines = []
    cells, by = _group(main)
    norms_default: dict = {}  # MLP-BC at the recipe's input normalization (the norms grid), beside the old rows
    for r in rows:
        if r["grid"] == "norms" and r.get("input_norm") == default_norm:
            norms_default.setdefault(json.dumps(r["cell"], sort_keys=True), []).append(r)
    planned = [json.dumps(c, sort_keys=True) for c in planned_cells]
    complete = [c for c in planned if all((c, m) in by for m in ("mcnn", "mlp_bc", "nn1", "vinn", "mcnn_interp"))
                and len(by[(c, "mcnn")]) >= 3 and len(by[(c, "mlp_bc")]) >= 3]
    missing = [" ".join(_cell_name(json.loads(c))) for c in planned if c not in complete]
    lines += [f"## {title}", "",
              f"Cells complete (every method, 3 training seeds): **{len(complete)} of {len(planned)}**."
              + (f" Not yet run or partial: {', '.join(missing)}. `{rerun}` "
                 "continues from the cache." if missing else ""), "",
              "| task | data | method | score ± se | per-seed means | success | w train | w eval | eval w>0.01 | eval w>0.5 | median d eval | s/run |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    summary = {}
    for c in cells:
        cell = json.loads(c)
        task, size = _cell_name(cell)
        for m in ("mcnn", "mlp_bc", "mlp_bc_default", "nn1", "vinn", "mcnn_interp"):
            rs = by.get((c, m)) if m != "mlp_bc_default" else norms_default.get(c)
            if not rs:
                continue
            s = _stats(rs)
            summary[(c, m)] = s
            seeds = ", ".join(_fmt(x) for x in s["per_seed"]) if len(s["per_seed"]) > 1 else "–"
            lam = f" (lambda {', '.join(map(_fmt_lambda, s['lamda']))})" if s["lamda"] else ""
            label = _main_label(m, rs, default_norm)
            lines.append(
                f"| {task} | {size} | {label}{lam} | {_fmt(s['mean'])} ± {_fmt(s['se'])} | {seeds} | "
                f"{_fmt(100 * s['success'], 0)}% | {_fmt(s['w_train'], 3)} | {_fmt(s['w_eval'], 4)} | "
                f"{_fmt(s['w001'], 3)} | {_fmt(s['w05'], 3)} | {_fmt(s['d_med'], 2)} | {_fmt(s['seconds'], 0)} |"
            )
    return lines, cells, by, summary


def _project_path(path: Path) -> Path:
    """``path`` relative to the project when it lies inside it (as the report names files), else absolute."""
    path = Path(path).resolve()
    return path.relative_to(ROOT) if path.is_relative_to(ROOT) else path


def _beside(out: Path, name: str) -> str:
    """A file written beside the report ``out``, named as the report names files."""
    return str(_project_path(out.parent / name))


def _cache_name(args) -> str:
    """The cache a report is rebuilt from, named as the report names files."""
    return str(_project_path(getattr(args, "main_cache", None) or getattr(args, "cache", None)
                             or ROOT / "benchmarks" / "results" / "grid.jsonl"))


def write_report(rows: list[dict], out: Path, command: str, args) -> None:
    bb = [r for r in rows if r["grid"] == "backbones"]  # reported in their own section only
    rows = [r for r in rows if r["grid"] != "backbones"]
    main = [r for r in rows if r["grid"] == "main"]
    lines = ["# Results", "",
             "Every figure here was produced by the benchmark runner on this project's 2-core CPU machine and",
             f"is rebuilt from its cache (`{_cache_name(args)}`) each time. Nothing is copied from the paper.", "",
             "- Commands that fill the cache: `python recipes/benchmark.py --grid main --workers 2` (main grid) and",
             "  `python recipes/benchmark.py --grid ablations --workers 2` (ablations); each skips the jobs already cached.",
             f"- This report was written by: `{command}`", f"- Versions: {_versions()}",
             f"- Machines: {_machines(rows + bb)}",
             f"- Generated: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
             f"- Gradient steps per trained run: {sorted({r['steps'] for r in rows})} (Adam 3e-4, batch 256, 256-256 MLP)",
             f"- Eval episode seeds start at {EVAL_SEED} (the same for every method of a cell); the variant's lambda is",
             f"  chosen on validation seeds starting at {VAL_SEED}, from {INTERP_LAMBDAS}.",
             "- Score: D4RL normalized score x100 (PointMaze: references from the dataset metadata: random policy and",
             "  noiseless planner). `±` is the standard error over all eval episodes of all seeds; the per-seed means follow.",
             "- Memory diagnostics: `w train` is the mean w over the training points (a fixed sample of 20,000 of them when",
             "  there are more; rows cached before that change used every point); the eval columns cover every step of",
             "  every eval episode. `median d eval` is the median distance to the nearest memory on those steps.",
             f"- Job time in the cache (sum over jobs, in worker-minutes; divide by the workers for wall time): {_job_minutes(rows)}.",
             ""]
    default_norm = _base_cfg(argparse.Namespace(steps=10_000))["network"]["input_norm"]
    # the main grid's MLP-BC and variant rows, one table per network input; the first (the z-scored rows cached
    # before the input was a setting, if any) is the one the later sections compare with
    (primary_norm, primary), *others = _main_parts(main)
    main_lines, cells, by, summary = _main_section(primary, rows, _planned_cells("main", args, rows), default_norm)
    lines += main_lines
    lines += ["", *_targets(cells, summary, by), ""]
    main_of = {primary_norm: (by, summary)}  # the main-grid rows and statistics of each network input
    for norm, part in others:
        part_lines, part_cells, part_by, part_summary = _main_section(
            part, rows, _planned_cells("main", args, rows), default_norm, title=f"Main grid (network input {norm})",
            rerun=f"python recipes/benchmark.py --grid main --input-norm {norm} --workers 2")
        lines += part_lines
        lines += ["", *_targets(part_cells, part_summary, part_by, title=f"Targets, measured (network input {norm})"),
                  ""]
        main_of[norm] = (part_by, part_summary)
    sel_rows = [r for r in rows if r["grid"] == "select"]
    norm_rows = _baseline_norm_rows(rows)
    for group, members in _select_groups(sel_rows, default_norm):
        lines += _select_section(members, by, norm_rows, default=group[0] == default_norm,
                                 planned_cells=_planned_cells("select", args, rows))
    lines += _horizon_choice_section(sel_rows)
    # a report of another folder's cache (--out-dir) leaves out the sections read from the project's own files
    project = args is None or getattr(args, "out_dir", None) is None
    if project:
        lines += _new_tasks_section(NEW_TASKS_DIR, default_norm)
        lines += _peer_section(PEER_CACHE, default_norm)
        lines += _variant_1m_section(ROOT / "benchmarks" / "results" / "variant_1m.json", rows)
    es = [r for r in rows if r["grid"] == "early_stop"]
    # the early_stop grid's MLP-BC and variant rows beside the main grid's of the same network input (the summary of
    # the first gains its rows: the plots draw them)
    es_parts = _main_parts(es, ("mlp_bc_es", "mcnn_interp_es")) if es else []
    for i, (norm, part) in enumerate(es_parts):
        part_by, part_summary = main_of.get(norm) or (
            by, {k: v for k, v in summary.items() if k[1] not in NETWORK_INPUT_METHODS})  # no main rows of that input
        lines += _early_stop_section(part, part_summary, part_by, title=None if i == 0 else f"network input {norm}",
                                     planned=_planned_cells("early_stop", args, rows))
    curves = [r for r in main if r.get("history")]  # each labelled by its own network input
    if curves:
        steps = sorted({h["step"] for r in curves for h in r["history"]})
        lines += ["## Learning curves (training seed 0, 10 validation episodes per point)", "",
                  "Normalized score during training, on validation episode seeds (not the eval seeds). "
                  f"Plot: `{_beside(out, 'results_learning_curves.png')}`; scores against data size: "
                  f"`{_beside(out, 'results_scores.png')}`.", "",
                  "| task | data | method | " + " | ".join(f"step {x}" for x in steps) + " |",
                  "|---|---|---|" + "---|" * len(steps)]
        for r in curves:
            t, sz = _cell_name(r["cell"])
            at = {h["step"]: h["normalized_mean"] for h in r["history"]}
            lines.append(f"| {t} | {sz} | {_main_label(r['method'], [r], default_norm)} | "
                         + " | ".join(_fmt(at.get(x)) for x in steps) + " |")
        lines.append("")
    abl = [r for r in rows if r["grid"] == "ablations"]
    if abl:
        cells_abl = ", ".join(" ".join(_cell_name(json.loads(c))) for c in {json.dumps(r["cell"], sort_keys=True) for r in abl})
        lines += ["## Ablations", "",
                  f"Cell: {cells_abl}; MCNN+MLP in the paper setting except for the one setting each table varies; "
                  f"{len({r['seed'] for r in abl})} training seeds, {abl[0]['episodes']} eval episodes per seed, "
                  f"{abl[0]['steps']} gradient steps. The paper-setting row is one run shared by the tables.", ""]
        tables = []
        for r in abl:
            if r["table"] not in tables:
                tables.append(r["table"])
        for t in tables:
            lines += [f"### {t}", "", "| setting | score ± se | per-seed means | success | w eval | eval w>0.01 |", "|---|---|---|---|---|---|"]
            labels = []  # a setting's rows of another network input (named in their key) are a row of their own
            for r in abl:
                if r["table"] == t and (r["label"], _key_input(r)) not in labels:
                    labels.append((r["label"], _key_input(r)))
            for lab, norm in labels:
                s = _stats([r for r in abl if r["table"] == t and (r["label"], _key_input(r)) == (lab, norm)])
                lab = lab if norm is None else f"{lab} (network input {norm})"
                lines.append(f"| {lab} | {_fmt(s['mean'])} ± {_fmt(s['se'])} | {', '.join(_fmt(x) for x in s['per_seed'])} | "
                             f"{_fmt(100 * s['success'], 0)}% | {_fmt(s['w_eval'], 4)} | {_fmt(s['w001'], 3)} |")
            lines.append("")
    if bb:
        lines += _backbone_sections(bb, primary, norm_rows)
    if project:
        lines += _rerun_section(main, bb)
        lines += _online_section(ROOT / "benchmarks" / "results" / "online_grid" / "grid.jsonl")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    _plots(cells, summary, primary, out.parent)
    log.info("wrote %s", out)


SELECT_LABEL = {
    "mlp_bc": "MLP-BC (input: {norm}, last step)",
    "mlp_bc_es": "MLP-BC, early-stopped (rollout)",
    "mlp_bc_es_holdout": "MLP-BC, early-stopped (holdout)",
    "mcnn_interp_rollout": "**MCNN k-NN variant (rollout selection)**",
    "mcnn_interp_holdout": "MCNN k-NN variant (holdout selection)",
    # raced jobs only (--val-rounds > 1): the choice of the race's first round alone, on the same networks
    "mcnn_interp_rollout1": "MCNN k-NN variant (rollout selection, first round only)",
}


def _shared_diffs(a: list[float], b: list[float]) -> list[float]:
    """``a - b`` per eval episode over the episodes both hold (their first ``min(len(a), len(b))``)."""
    n = min(len(a), len(b))
    return [x - y for x, y in zip(a[:n], b[:n], strict=True)]


def _paired(a: list[dict], b: list[dict]) -> tuple[float, float]:
    """Mean and standard error of the per-episode difference a - b, paired by training seed and eval episode.

    A baseline with one row (1-NN, VINN: nothing is trained) is paired with every seed of ``a``.
    """
    bs = {r["seed"]: r["normalized_per_episode"] for r in b}
    diffs = []
    for r in a:
        other = bs.get(r["seed"], bs[next(iter(bs))] if len(bs) == 1 else None)
        if other is None:
            continue
        diffs += _shared_diffs(r["normalized_per_episode"], other)
    arr = np.asarray(diffs, dtype=float)
    if arr.size < 2:
        return math.nan, math.nan
    return float(arr.mean()), float(arr.std(ddof=1) / math.sqrt(arr.size))


def _loo_search_note(entries) -> list[str]:
    """A line naming the cells whose variant rows were evaluated with the faiss index tuned leave-one-out (rows of
    100k memories or more cached before ``search.warmup_queries``), against 1-NN rows searched exactly.

    ``entries``: ``(cell_json, method, rows)`` triples; the variants are ``mcnn_interp*`` and ``*_interp``."""
    from torchrl_mcnn.memories.search import AUTO_EXACT_MAX_POINTS

    old = sorted({" ".join(_cell_name(json.loads(c))) for c, key, rs in entries
                  if (key.startswith("mcnn_interp") or key.endswith("_interp"))
                  and any(r.get("n_train", 0) >= AUTO_EXACT_MAX_POINTS and "eval_search_options" not in r
                          for r in rs)})
    if not old:
        return []
    return ["", f"- Searched with the faiss index tuned leave-one-out (the earlier `search.backend=auto` at 100k memories "
                f"or more; the 1-NN rows search exactly): {', '.join(old)}. On PointMaze UMaze 100k that index found the "
                "exact nearest memory for 97.2% of a rollout's states, and lambda 0 scored 46.4 where exact 1-NN "
                "scores 48.2 (`docs/reliability.md`); new rows tune it on the rollout's first 1000 lookups."]


def _criterion_text(criterion: str, sel: list[dict]) -> str:
    """How a select section's holdout rows scored the candidates, when not by held-out action error."""
    text = ("; **here by `select.criterion=" + criterion + "`**: each fold also fits a dynamics model on its training "
            "episodes and runs every candidate from each held-out episode's first state for the episode's length, "
            "scored by the mean squared z-scored distance to the demonstrated states")
    if criterion == "auto":
        text += (", used in a cell when the fold models' mean one-step error on their held-out episodes is below "
                 "`select.model_max_error` (0.5; 1.0 is no better than the mean change), else the action error")
    used = {}
    for r in sel:
        if r["method"] == "mcnn_interp_holdout" and r.get("model_one_step_error"):
            used[" ".join(_cell_name(r["cell"]))] = (r.get("holdout_criterion_used"),
                                                     float(np.mean(r["model_one_step_error"])))
    if used:
        text += (" (per cell, the criterion used and the models' mean held-out one-step error: "
                 + "; ".join(f"{c}: {u}, {e:.3f}" for c, (u, e) in sorted(used.items())) + ")")
    return text


def _select_groups(sel_rows: list[dict], default_norm: str) -> list[tuple[tuple, list[dict]]]:
    """The select grid's sections: one per network input normalization, validation-seed scheme, holdout criterion,
    race, moving average of the weights and action horizon, the recipe's default first (and the per-seed scheme first: the shared one is the grid's
    first design)."""
    def group(r):
        return (r.get("input_norm", "isotropic"), r.get("val_scheme", "shared"), r.get("holdout_criterion", "action_error"),
                _val_rounds(r), _ema(r), _action_horizon(r))

    order = sorted({group(r) for r in sel_rows},
                   key=lambda g: (g[0] != default_norm, g[1] != "per_seed", g[2] != "action_error", g[0], g[2], g[3],
                                  g[4], g[5]))
    return [(g, [r for r in sel_rows if group(r) == g]) for g in order]


def _pooled_best(row: dict) -> float:
    """The best pooled validation score among a rollout-variant row's candidates (what its choice was worth there)."""
    pooled = row.get("pooled_validation") or {}
    return max(pooled.values()) if pooled else math.nan


def _horizon_choice_section(sel_rows: list[dict]) -> list[str]:
    """The action horizon chosen per cell on the validation seeds: the rollout variant of each horizon run (one round,
    the same normalization and validation scheme), the horizon whose best pooled validation score is higher (a tie:
    the shorter). Only the validation evidence chooses; the eval seeds score the choice."""
    variants = [r for r in sel_rows if r["method"] == "mcnn_interp_rollout" and _val_rounds(r) == 1
                and r.get("holdout_criterion", "action_error") == "action_error" and _ema(r) == 0]
    setting = {}
    for r in variants:
        setting.setdefault((json.dumps(r["cell"], sort_keys=True), r.get("input_norm", "isotropic"),
                            r.get("val_scheme", "shared")), {}).setdefault(_action_horizon(r), []).append(r)
    compared = {k: v for k, v in setting.items() if len(v) > 1 and 1 in v}
    if not compared:
        return []
    lines = ["## The action horizon chosen on the validation seeds (select grid, rollout variant)", "",
             "Per cell, the rollout variant of each action horizon run (`--action-horizon`; 1: one action a "
             "prediction) was chosen on pooled validation episodes; the horizon whose chosen candidate scored higher "
             "there is the choice (a tie: the shorter), and the eval seeds only score it. The recipe makes the same "
             "choice for one training seed with `network.action_horizon=[1,8]` (`docs/method.md`). Rows of other "
             "horizons were trained in other sessions, possibly on another machine (see `docs/analysis.md`).", "",
             "| cell | input | horizon: best pooled validation | horizon: eval (per-seed means) | chosen | chosen - H 1, "
             "paired |", "|---|---|---|---|---|---|"]
    for (cell, norm, scheme), by_h in sorted(compared.items()):
        seeds = set.intersection(*({r["seed"] for r in rs} for rs in by_h.values()))
        by_h = {h: sorted([r for r in rs if r["seed"] in seeds], key=lambda r: r["seed"]) for h, rs in by_h.items()}
        val = {h: float(np.mean([_pooled_best(r) for r in rs])) for h, rs in by_h.items()}  # pooled: equal per seed
        chosen = max(sorted(val), key=lambda h: val[h])
        diff, se = _paired(by_h[chosen], by_h[1])
        lines.append(
            f"| {' '.join(_cell_name(json.loads(cell)))} | {norm}, {scheme} | "
            + "; ".join(f"{h}: {_fmt(val[h])}" for h in sorted(val)) + " | "
            + "; ".join(f"{h}: {_fmt(_stats(rs)['mean'])} ({', '.join(_fmt(x) for x in _stats(rs)['per_seed'])})"
                        for h, rs in sorted(by_h.items())) + f" | {chosen} | "
            + ("0.0" if chosen == 1 else f"{_fmt(diff)} ± {_fmt(se)}") + " |")
    return [*lines, ""]


def _baseline_norm_rows(rows: list[dict]) -> list[dict]:
    """MLP-BC at every input normalization measured, one row per cell, seed and normalization: the norms grid's rows
    and the select grid's own last-step rows (they do not depend on the validation scheme). A chunked network
    (``--action-horizon``) or an averaged one (``--ema``) is another policy: its rows stay in its own section."""
    out = {}
    for r in [r for r in rows if r["grid"] == "norms"] + [r for r in rows if r["grid"] == "select"
                                                           and r["method"] == "mlp_bc" and _action_horizon(r) == 1
                                                           and _ema(r) == 0]:
        out.setdefault((json.dumps(r["cell"], sort_keys=True), r["seed"], r.get("input_norm", "isotropic")),
                       {**r, "input_norm": r.get("input_norm", "isotropic")})
    return list(out.values())


def _job_setting(row: dict, name: str, unset: int | float = 1, kind: type = int):
    """An optional setting of a row's job (``unset`` when unset): the row's own field, else its job's key (rows
    written before the field joined them)."""
    return kind(row.get(name) or json.loads(row.get("job_key") or "{}").get(name) or unset)


def _action_horizon(row: dict) -> int:
    """The actions per prediction of a select row's network and memories (1: no chunks)."""
    return _job_setting(row, "action_horizon")


def _ema(row: dict) -> float:
    """The decay of the moving average of a select row's network weights (0: the weights themselves)."""
    return _job_setting(row, "ema", 0.0, float)


def _val_rounds(row: dict) -> int:
    """The rounds of a select row's raced rollout choice (1: no race)."""
    return _job_setting(row, "val_rounds")


def _select_section(sel: list[dict], main_by: dict, norm_rows: list[dict] = (), default: bool = True,
                    planned_cells: list[dict] | None = None) -> list[str]:
    """The select grid: the k-NN variant chosen by rollout or by held-out episodes, against every baseline.

    ``norm_rows`` (the ``norms`` grid) add MLP-BC at other input normalizations; the targets compare the variant
    with the strongest MLP-BC of each cell, whatever its normalization.
    """
    cells, by = _group(sel)
    norm_by: dict = {}
    for r in norm_rows:
        norm_by.setdefault((json.dumps(r["cell"], sort_keys=True), f"mlp_bc_{r['input_norm']}"), []).append(r)
    own_norm = sel[0].get("input_norm", "isotropic")
    norm_keys = sorted({k for _, k in norm_by if k != f"mlp_bc_{own_norm}"})  # its own MLP-BC row is the select job's
    planned = [json.dumps(c, sort_keys=True) for c in (planned_cells or _cells("select", False))]
    missing = [" ".join(_cell_name(json.loads(c))) for c in planned if c not in cells]
    first = sel[0]
    scheme = first.get("val_scheme", "shared")
    criterion = first.get("holdout_criterion", "action_error")
    rounds = _val_rounds(first)
    horizon = _action_horizon(first)
    ema = _ema(first)
    title = "## Best in every cell: the k-NN variant, rollout or holdout selection (select grid" + (
        "" if default else f"; network input {own_norm}, not the recipe's default") + (
        "" if scheme == "per_seed" else "; validation seeds shared by the training seeds") + (
        "" if criterion == "action_error" else f"; holdout criterion `{criterion}`") + (
        "" if rounds == 1 else f"; the rollout choice raced over up to {rounds} rounds") + (
        "" if horizon == 1 else f"; actions in chunks of {horizon}, ACT's temporal ensemble") + (
        "" if not ema else f"; weights averaged, decay {ema:g}") + ")"
    if scheme == "per_seed":
        val_text = (f"validation seeds of training seed s from {VAL_SEED} + {VAL_SEED_STRIDE} s, so the pooled evidence "
                    "holds distinct episodes for every seed")
    else:
        val_text = (f"validation seeds from {VAL_SEED} for every training seed, so a candidate that does not use the "
                    "network (lambda 0) is pooled over the same episodes three times; the per-seed scheme fixes this")
    lines = [title, "",
             f"Command: `python recipes/benchmark.py --grid select --input-norm {own_norm} --val-seeds {scheme} "
             f"--val-episodes {first.get('val_episodes', 10)}"
             + ("" if criterion == "action_error" else f" --holdout-criterion {criterion}")
             + ("" if rounds == 1 else f" --val-rounds {rounds}")
             + ("" if horizon == 1 else f" --action-horizon {horizon}")
             + ("" if not ema else f" --ema {ema:g}")
             + " --workers 2` (one job per cell, "
             "its 3 training seeds pooled). Per seed, MLP-BC is trained with the input normalization "
             f"`network.input_norm={own_norm}`{' (the recipe default)' if default else ''} and a snapshot every "
             f"{first.get('select_interval')} steps. "
             "The variant is that network with every dataset point as a memory, searched in z-scored space, and the "
             "k-nearest-memory term (k in {1, 10}: `a_m = sum softmax(-d) a_i`, `w = sum softmax(-d) exp(-lambda d_i)`; "
             f"lambda in {INTERP_LAMBDAS}). **Rollout selection**: the snapshot with the best validation score "
             f"({val_text}), then the (k, lambda) with the best validation score pooled over the 3 "
             "seeds" + ("" if rounds == 1 else _race_text(rounds, first.get("val_episodes", 10)))
             + ". **Holdout selection**: no simulator; 3 leave-episodes-out folds per seed, each candidate (k, lambda, "
             "step) scored by its held-out action error, pooled over folds and seeds (a fold with more than 50,000 "
             "held-out rows, only the 1M-step PointMaze cells, scores a seeded sample of 50,000: "
             "`select.holdout_max_rows`)"
             + ("" if criterion == "action_error" else _criterion_text(criterion, sel))
             + ". One choice per cell and mode; each "
             f"seed is then scored on the eval seeds from {EVAL_SEED}. 1-NN, VINN and the z-scored MLP-BC rows are the "
             "main grid's (same data, same eval seeds); MLP-BC rows at other input normalizations are the `norms` grid's "
             "(`python recipes/benchmark.py --grid norms --norms none`) or the select grid's at that normalization "
             "(same seeds and eval seeds)."
             + ("" if horizon == 1 else
                f" Here the network (its last-step and early-stopped rows, and the variant's memories) predicts the next "
                f"{horizon} actions, played with ACT's temporal ensemble (`network.action_horizon={horizon}`); the "
                "1-NN, VINN and other-normalization MLP-BC rows are the one-action baselines.")
             + ("" if not ema else
                f" Here every snapshot, validation rollout and row of the network (its last-step and early-stopped rows, "
                f"and the variant's network) uses an exponential moving average of its weights with decay {ema:g} "
                f"(`optim.ema={ema:g}`, as Diffusion Policy), training going on from the weights themselves; the "
                "1-NN, VINN and other-normalization MLP-BC rows are the baselines without it."), "",
             f"Cells done: **{len(cells)} of {len(planned)}**." + (f" Not run yet: {', '.join(missing)}." if missing else ""),
             "", "| task | data | method | score ± se | per-seed means | success | chosen (k, lambda, step) |",
             "|---|---|---|---|---|---|---|"]
    results = {}
    for c in cells:
        task, size = _cell_name(json.loads(c))
        entries = [("nn1", "1-NN", main_by.get((c, "nn1"))), ("vinn", "VINN (k = 10)", main_by.get((c, "vinn"))),
                   ("mlp_bc_z", _mlp_bc_label(main_by[(c, "mlp_bc")], "MLP-BC (old: z-scored input, last step)",
                                              "MLP-BC (main grid, input: {norm}, last step)")
                    if main_by.get((c, "mlp_bc")) else "", main_by.get((c, "mlp_bc")))]
        entries += [(k, f"MLP-BC (input: {k.removeprefix('mlp_bc_')}, last step)", norm_by.get((c, k)))
                    for k in norm_keys]
        entries += [(m, SELECT_LABEL[m].format(norm=own_norm), by.get((c, m))) for m in SELECT_LABEL]
        for key, label, rs in entries:
            if not rs:
                continue
            st = _stats(rs)
            results[(c, key)] = (st, rs)
            chosen = ""
            if rs[0].get("chosen"):
                ch = rs[0]["chosen"]
                chosen = f"k={ch['k']}, lambda={ch['lamda']:g}, step {', '.join(str(r.get('best_step')) for r in rs)}"
            elif rs[0].get("best_step") is not None:
                chosen = "step " + ", ".join(str(r.get("best_step")) for r in rs)
            seeds = ", ".join(_fmt(x) for x in st["per_seed"]) if len(st["per_seed"]) > 1 else "–"
            lines.append(f"| {task} | {size} | {label} | {_fmt(st['mean'])} ± {_fmt(st['se'])} | {seeds} | "
                         f"{_fmt(100 * st['success'], 0)}% | {chosen} |")
    lines += _loo_search_note((c, key, rs) for (c, key), (_, rs) in results.items())
    lines += ["", *_choice_stability(by, cells)]
    if rounds != 1:
        lines += _race_against_one_round(by, cells)
    lines += ["", "### Targets (reported whichever way they fall)", ""]
    de10 = json.dumps({"task": "door-expert", "num_episodes": 10}, sort_keys=True)
    if (de10, "mlp_bc") in results and default:
        v = results[(de10, "mlp_bc")][0]["mean"]
        if horizon == 1 and not ema:
            lines.append(f"- Default MLP-BC (input {own_norm}) at door-expert 10 demos: **{_fmt(v)}** (target >= 103, the peer's "
                         f"d3rlpy BC): {'met' if v >= 103 else 'missed'}.")
        else:  # the target is the default's (one action, the weights themselves); this row is another policy
            what = (f"action chunks of {horizon}" if horizon != 1 else f"its weights averaged (decay {ema:g})")
            default_is = ("predicts one action" if horizon != 1 else "uses the weights themselves")
            lines.append(f"- MLP-BC with {what} (input {own_norm}; not the recipe's default, which "
                         f"{default_is}) at door-expert 10 demos: **{_fmt(v)}**, {'at or above' if v >= 103 else 'below'} "
                         "the peer's level (103) that the target asks of the default.")
        peer = _peer_eval_scores(PEER_CACHE, "door-expert", 10)
        if peer:
            se = float(np.std(peer, ddof=1) / math.sqrt(len(peer))) if len(peer) > 1 else math.nan
            lines.append(f"  - d3rlpy's BC on the same eval seeds, measured here (`benchmarks/peer_bc.py --eval-seeds`): "
                         f"{_fmt(float(np.mean(peer)))} ± {_fmt(se)} over {len(peer)} training seeds "
                         f"({', '.join(_fmt(x) for x in peer)}).")
        es_rows = [(what, results[(de10, key)][0]["mean"]) for key, what in
                   (("mlp_bc_es", "by validation rollouts, `select.mode=rollout`"),
                    ("mlp_bc_es_holdout", "by held-out demos, `select.mode=holdout`")) if (de10, key) in results]
        if horizon == 1 and not ema and es_rows:
            lines.append("  - The row above is the last step, as d3rlpy's BC returns it. `train.py method=mlp_bc` stops "
                         "early by default (`select.early_stop: true`); the same rule at this grid's snapshots (every "
                         f"{sel[0].get('select_interval', 2000)} steps; the recipe's `select.interval` is 1000) scores "
                         + "; ".join(f"**{_fmt(v)}** {what}" for what, v in es_rows)
                         + " (the early-stopped rows of the table).")
    if (de10, "mlp_bc_none") in results and own_norm != "none":
        v = results[(de10, "mlp_bc_none")][0]["mean"]
        lines.append(f"- MLP-BC with input `none` (d3rlpy's setting) at door-expert 10 demos: **{_fmt(v)}** "
                     f"(the peer's 103.8): {'at or above' if v >= 103 else 'below'} 103.")
    required = ("nn1", "vinn", "mlp_bc", "mlp_bc_es")
    for mode in ("rollout", "holdout"):
        m = f"mcnn_interp_{mode}"
        at_least, above, misses, close = 0, 0, [], 0
        n = 0
        for c in cells:
            if (c, m) not in results or not all((c, b) in results for b in required):
                continue
            n += 1
            # every baseline of the cell, MLP-BC at each input normalization measured (its strongest counts)
            base_keys = [b for b in (*required, "mlp_bc_es_holdout", "mlp_bc_z", *norm_keys) if (c, b) in results]
            best_b = max(base_keys, key=lambda b: results[(c, b)][0]["mean"])
            diff, se = _paired(results[(c, m)][1], results[(c, best_b)][1])
            if results[(c, m)][0]["mean"] >= results[(c, best_b)][0]["mean"] - TOL:
                at_least += 1
            else:
                misses.append(f"{' '.join(_cell_name(json.loads(c)))} ({_fmt(diff)} ± {_fmt(se)} against "
                              f"{best_b})")
                close += bool(diff >= -se)
            if all(_paired(results[(c, m)][1], results[(c, b)][1])[0]
                   > _paired(results[(c, m)][1], results[(c, b)][1])[1] for b in base_keys):
                above += 1
        lines.append(f"- Variant ({mode} selection) >= max(1-NN, VINN, MLP-BC at each input normalization measured, "
                     f"MLP-BC early-stopped by rollout and by holdout) in **{at_least} of {n}** cells (target: every cell); above all of them by "
                     f"more than one paired standard error in **{above}** (target: at least 3)."
                     + (f" Misses: {'; '.join(misses)}." if misses else "")
                     + (f" Within one paired standard error of that baseline: {close} of the {len(misses)} "
                        f"{'miss' if len(misses) == 1 else 'misses'}." if misses else ""))
    dh = json.dumps({"task": "door-human", "num_episodes": None}, sort_keys=True)
    for mode in ("rollout", "holdout"):
        if (dh, f"mcnn_interp_{mode}") in results:
            v = results[(dh, f"mcnn_interp_{mode}")][0]["mean"]
            lines.append(f"- door-human, variant ({mode}): **{_fmt(v)}** (target >= 15, IBC's published figure): "
                         f"{'met' if v >= 15 else 'missed'}.")
    demo = _demo_score_at_horizon(DATA_SANITY, "door-human")
    if demo is not None and any((dh, f"mcnn_interp_{m}") in results for m in ("rollout", "holdout")):
        lines.append(f"  - For scale: the 25 demonstrations themselves score **{_fmt(demo)}** over their first "
                     "200 steps, the eval horizon (their full length, 223-300 steps, scores more; "
                     "`benchmarks/data_sanity.py`, `benchmarks/results/data_sanity.json`).")
    gaps = [results[(c, "mcnn_interp_rollout")][0]["mean"] - results[(c, "mcnn_interp_holdout")][0]["mean"]
            for c in cells if (c, "mcnn_interp_rollout") in results and (c, "mcnn_interp_holdout") in results]
    if gaps:
        lines.append(f"- Holdout against rollout selection: mean gap (rollout - holdout) **{_fmt(float(np.mean(gaps)))}** "
                     f"points over {len(gaps)} cells (target: within 2).")
    lines.append("")
    return lines


def _race_text(rounds: int, episodes: int) -> str:
    return (f", in a race (`select.val_rounds={rounds}`): every candidate plays {episodes} validation episodes per "
            "seed, and after each round the candidates worse than the leader by more than 2 paired standard errors "
            f"(`select.race_z`) leave, the rest playing each seed's next {episodes}, up to {rounds} rounds; the choice is "
            "the best pooled mean of those left")


def _choice_stability(by: dict, cells: list[str]) -> list[str]:
    """How stable the rollout choice of (k, lambda) is: the choice made again with each training seed's validation
    evidence left out in turn (the pooled means of the other seeds), and the chosen candidate's lead."""
    same, moved, n, seeds = 0, [], 0, set()
    for c in cells:
        rs = sorted(by.get((c, "mcnn_interp_rollout"), []), key=lambda r: r["seed"])
        if len(rs) < 2 or not all(r.get("validation_variant") for r in rs):
            continue
        n += 1
        seeds.update(r["seed"] for r in rs)
        chosen = _candidate(rs[0]["chosen"])
        dropped = (rs[0].get("validation_race") or {}).get("dropped", {})  # a race: the candidates still in it
        cands = [k for k in rs[0]["validation_variant"] if k not in dropped]
        alt = []
        for r in rs:
            rest = [o["validation_variant"] for o in rs if o is not r]
            pooled = {k: float(np.mean([t[k] for t in rest])) for k in cands}
            alt.append(max(cands, key=lambda k: (pooled[k], -cands.index(k))))
        pooled = rs[0]["pooled_validation"]
        lead = pooled[chosen] - max((pooled[k] for k in cands if k != chosen), default=math.nan)
        if all(a == chosen for a in alt):
            same += 1
        else:
            moved.append(f"{' '.join(_cell_name(json.loads(c)))} ({chosen}, lead {_fmt(lead)}: "
                         f"{', '.join(alt)})")
    if not n:
        return []
    return [f"- Stability of the rollout choice: with one training seed's validation episodes left out in turn, the "
            f"other seeds' pooled evidence makes the same (k, lambda) choice in **{same} of {n}** cells"
            + (" (a raced choice: among the candidates the race kept)" if any(
                (r.get("validation_race") or {}) for rs in by.values() for r in rs[:1]) else "") + "."
            + (f" Where it moves (the choice, its pooled lead over the next candidate, and the choices without seed "
               f"{', '.join(map(str, sorted(seeds)))}): {'; '.join(moved)}." if moved else "")]


def _candidate(chosen: dict) -> str:
    return f"k={chosen['k']},lamda={chosen['lamda']:g}"


def _race_against_one_round(by: dict, cells: list[str]) -> list[str]:
    """The raced rollout choice against its first round's choice (same job: same networks, same eval seeds)."""
    out = []
    for c in cells:
        rs, base = by.get((c, "mcnn_interp_rollout"), []), by.get((c, "mcnn_interp_rollout1"), [])
        if not rs or not base:
            continue
        race = rs[0].get("validation_race") or {}
        played = sum(race.get("episodes", {}).values())
        first = len(race.get("episodes", {})) * rs[0].get("val_episodes", 10) * len(rs)
        diff, se = _paired(rs, base)
        out.append(f"{' '.join(_cell_name(json.loads(c)))}: {_candidate(rs[0]['chosen'])} against "
                   f"{_candidate(base[0]['chosen'])}, {_fmt(diff)} ± {_fmt(se)}; {race.get('rounds')} rounds, "
                   f"{played} validation episodes against {first} for one round")
    if not out:
        return []
    return ["- The race against its first round alone (the choice one round of the same evidence makes, scored on "
            "the same networks and eval seeds; paired difference raced - first round): " + "; ".join(out) + "."]


def _targets(cells, summary, by, title: str = "Targets, measured") -> list[str]:
    lines = [f"## {title}", ""]
    def get(c, m):
        return summary.get((c, m), {}).get("mean")
    rows = [(c, json.loads(c)) for c in cells if get(c, "mcnn") is not None and get(c, "mlp_bc") is not None]
    if not rows:
        return lines + ["Not enough finished cells yet.", ""]
    ge = [c for c, _ in rows if get(c, "mcnn") >= get(c, "mlp_bc")]
    lines.append(f"- MCNN+MLP (paper setting) >= MLP-BC: **{len(ge)} of {len(rows)} cells**.")
    low = [(c, cell) for c, cell in rows if cell.get("num_episodes") is not None and cell["num_episodes"] <= 25
           or cell["task"] == "door-human"]
    if low:
        gains = []
        for c, _ in low:
            b = get(c, "mlp_bc")
            gains.append((get(c, "mcnn") - b) / max(abs(b), 1e-6))
        lines.append(f"- Low-data cells (<= 25 demos): mean relative gain of MCNN over MLP-BC **{100 * np.mean(gains):.0f}%** "
                     f"(target: >= +50%; per cell: {', '.join(f'{100 * g:.0f}%' for g in gains)}).")
    for other in ("nn1", "vinn"):
        ok = [c for c, _ in rows if get(c, other) is not None and get(c, "mcnn") > get(c, other)]
        lines.append(f"- MCNN+MLP > {METHOD_LABEL[other]}: **{len(ok)} of {len(rows)} cells**.")
    paired = []
    for c, _ in rows:
        a = {r["seed"]: r["normalized_mean"] for r in by.get((c, "mcnn"), [])}
        b = {r["seed"]: r["normalized_mean"] for r in by.get((c, "mlp_bc"), [])}
        paired += [a[s] - b[s] for s in a if s in b]
    if paired:
        lines.append(f"- Paired per-seed differences MCNN − MLP-BC: {sum(d < 0 for d in paired)} of {len(paired)} negative.")
    vrows = [c for c, _ in rows if get(c, "mcnn_interp") is not None and get(c, "nn1") is not None]
    if vrows:
        ok, above, missed = _against_parents(vrows, summary, "mcnn_interp")
        lines.append(f"- Variant (MCNN-interp) >= max(1-NN, MLP-BC): **{len(ok)} of {len(vrows)} cells**; above both in "
                     f"{len(above)} (within {TOL} points counts as equal).")
        lines += missed
    return lines


TOL = 0.05  # within 0.05 points counts as equal (rows made before the exact env-unit blend differ from 1-NN by float rounding)


def _against_parents(cells, summary, method: str, bc: str = "mlp_bc") -> tuple[list, list, list[str]]:
    """Cells where ``method`` is >= max(1-NN, ``bc``), cells where it is above both, and a line per miss."""
    def gap(c):
        return summary[(c, method)]["mean"] - max(summary[(c, "nn1")]["mean"], summary[(c, bc)]["mean"])

    ok = [c for c in cells if gap(c) >= -TOL]
    above = [c for c in cells if gap(c) > TOL]
    missed = [f"  - missed: {' '.join(_cell_name(json.loads(c)))}: {gap(c):+.1f} points "
              f"(its standard error {summary[(c, method)]['se']:.1f})." for c in cells if c not in ok]
    return ok, above, missed


def _summary_cell(summary: dict, c: str, m: str, extra: str | None = None) -> str:
    """``mean ± se`` of ``(cell, method)`` in ``summary`` (``–`` when absent), with its ``extra`` list in brackets."""
    st = summary.get((c, m))
    if st is None:
        return "–"
    out = f"{_fmt(st['mean'])} ± {_fmt(st['se'])}"
    if extra and st.get(extra):
        out += f" ({', '.join(str(x) for x in st[extra])})"
    return out


def _es_cells_done(es: list[dict], planned: list[dict] | None) -> list[str]:
    """How many of the grid's cells hold the early-stopped variant for 3 training seeds, naming the others."""
    if not planned:
        return []
    seeds: dict = {}
    for r in es:
        if r["method"] == "mcnn_interp_es":
            seeds.setdefault(json.dumps(r["cell"], sort_keys=True), set()).add(r["seed"])
    missing = [" ".join(_cell_name(c)) for c in planned if len(seeds.get(json.dumps(c, sort_keys=True), ())) < 3]
    done = f"Cells done (3 training seeds): **{len(planned) - len(missing)} of {len(planned)}**."
    return [done + (f" Not run or partial: {', '.join(missing)} (`--grid early_stop` continues from the cache)."
                    if missing else ""), ""]


def _early_stop_section(es: list[dict], summary: dict, main_by: dict | None = None,
                        title: str | None = None, planned: list[dict] | None = None) -> list[str]:
    """The early-stopped variant next to the main-grid rows of the same cells (adds its rows to ``summary``);
    ``title``: what sets these rows apart, in the heading; ``planned``: the grid's cells, to count those done."""
    by: dict = {}
    for r in es:
        by.setdefault((json.dumps(r["cell"], sort_keys=True), r["method"]), []).append(r)
    cells = []
    for r in es:
        c = json.dumps(r["cell"], sort_keys=True)
        if c not in cells:
            cells.append(c)
    for key, rs in by.items():
        summary[key] = _stats(rs)
    lines = ["## The variant with an early-stopped network" + (f" ({title})" if title else ""), "",
             "Grid `early_stop` (`python recipes/benchmark.py --grid early_stop --workers 2`): MLP-BC trained again with",
             "the same seeds and steps, scored on the validation seeds every tenth of training; the best weights are kept",
             "(`MLP-BC, early-stopped`), and the variant is built on that network with lambda chosen on the same",
             "validation seeds. Eval seeds are the main grid's, so every column is paired. The other columns are the",
             "main grid's rows.", "",
             *_es_cells_done(es, planned),
             "| task | data | 1-NN | VINN | MLP-BC | MLP-BC, early-stopped (best steps) | MCNN-interp | MCNN-interp, early-stopped (lambda) | success |",
             "|---|---|---|---|---|---|---|---|---|"]

    cellfmt = functools.partial(_summary_cell, summary)

    for c in cells:
        t, sz = _cell_name(json.loads(c))
        s_es = summary.get((c, "mcnn_interp_es"))
        succ = f"{_fmt(100 * s_es['success'], 0)}%" if s_es else "–"
        lines.append(f"| {t} | {sz} | {cellfmt(c, 'nn1')} | {cellfmt(c, 'vinn')} | {cellfmt(c, 'mlp_bc')} | "
                     f"{cellfmt(c, 'mlp_bc_es', 'best_step')} | {cellfmt(c, 'mcnn_interp')} | "
                     f"{cellfmt(c, 'mcnn_interp_es', 'lamda')} | {succ} |")
    lines.append("")

    def get(c, m):
        return summary.get((c, m), {}).get("mean")

    rows = [c for c in cells if all(get(c, m) is not None for m in ("mcnn_interp_es", "nn1", "mlp_bc", "vinn"))]
    if rows:
        ok, above, missed = _against_parents(rows, summary, "mcnn_interp_es")
        ge_vinn = [c for c in rows if get(c, "mcnn_interp_es") >= get(c, "vinn") - TOL]
        lines.append(f"- MCNN-interp, early-stopped >= max(1-NN, MLP-BC): **{len(ok)} of {len(rows)} cells**; above both "
                     f"in {len(above)}; >= VINN in {len(ge_vinn)} of {len(rows)}.")
        lines += missed
        bc = [c for c in rows if get(c, "mlp_bc_es") is not None]
        ok_es, _, _ = _against_parents(bc, summary, "mcnn_interp_es", bc="mlp_bc_es")
        lines.append(f"- Against the early-stopped MLP-BC instead: >= max(1-NN, MLP-BC early-stopped) in **{len(ok_es)} of "
                     f"{len(bc)} cells** (gaps: "
                     + ", ".join(f"{get(c, 'mcnn_interp_es') - max(get(c, 'nn1'), get(c, 'mlp_bc_es')):+.1f}" for c in bc)
                     + ").")
        if bc:
            diffs = [get(c, "mlp_bc_es") - get(c, "mlp_bc") for c in bc]
            lines.append(f"- Early stopping alone (MLP-BC, early-stopped − MLP-BC): mean {np.mean(diffs):+.1f} points over "
                         f"{len(bc)} cells ({', '.join(f'{d:+.1f}' for d in diffs)}).")
        lines.append("")
    if title is None:  # the paper's MCNN reads no network input: its table comes once, under the first section
        lines += _paper_mcnn_early_stop(cells, by, summary, main_by or {})
    return lines


def _paper_mcnn_early_stop(cells: list[str], by: dict, summary: dict, main_by: dict) -> list[str]:
    """The paper's fixed setting (``mcnn``) early-stopped on the same validation seeds, against its last step."""
    done = [c for c in cells if (c, "mcnn_es") in by]
    if not done:
        return []
    missing = [" ".join(_cell_name(json.loads(c))) for c in cells if c not in done]
    lines = ["### The paper's MCNN, early-stopped", "",
             "The `mcnn` jobs of the same grid: the paper's fixed setting (10% neural-gas memories, lambda 10, L 1, hard",
             "clip with the annealed beta, z-scored network input as in the official code), scored on the same",
             "validation seeds every tenth of training, the best weights kept (`MCNN, early-stopped`). `MCNN` is the",
             "main grid's last step. `MLP-BC (z-scored), early-stopped` is this grid's MLP-BC row, made before",
             "`network.input_norm` existed (z-scored input, as the main grid's MLP-BC); the unscaled, early-stopped",
             "MLP-BC is the select grid's `MLP-BC, early-stopped (rollout)`. Differences are paired per training seed",
             "and eval episode (mean ± standard error).",
             f"Cells done: {len(done)} of {len(cells)}" + (f"; not run yet: {', '.join(missing)}." if missing else "."),
             "",
             "| task | data | MCNN | MCNN, early-stopped (best steps) | MLP-BC (z-scored), early-stopped | ES − last (MCNN) | "
             "MCNN ES − MLP-BC ES | mean w on eval steps (last / ES) | median d on eval steps (last / ES) |",
             "|---|---|---|---|---|---|---|---|---|"]

    cellfmt = functools.partial(_summary_cell, summary)

    def diff(a, b):
        if not a or not b:
            return "–"
        m, se = _paired(a, b)
        return "–" if math.isnan(m) else f"{m:+.1f} ± {_fmt(se)}"

    gains = []
    for c in done:
        t, sz = _cell_name(json.loads(c))
        es_rows, last_rows = by[(c, "mcnn_es")], main_by.get((c, "mcnn"), [])
        if last_rows:
            gains.append(_paired(es_rows, last_rows)[0])
        w = [summary.get((c, m), {}).get("w_eval") for m in ("mcnn", "mcnn_es")]
        d = [summary.get((c, m), {}).get("d_med") for m in ("mcnn", "mcnn_es")]
        lines.append(f"| {t} | {sz} | {cellfmt(c, 'mcnn')} | {cellfmt(c, 'mcnn_es', 'best_step')} | "
                     f"{cellfmt(c, 'mlp_bc_es')} | {diff(es_rows, last_rows)} | "
                     f"{diff(es_rows, by.get((c, 'mlp_bc_es'), []))} | "
                     + " / ".join("–" if x is None or math.isnan(x) else f"{x:.1e}" for x in w) + " | "
                     + " / ".join(_fmt(x, 2) for x in d) + " |")
    lines.append("")
    if gains:
        lines += [f"- Early stopping the paper's MCNN: mean {np.mean(gains):+.1f} points over {len(gains)} cells.", ""]
    return lines


def _plots(cells, summary, main, folder: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = []
    for c in cells:
        t = json.loads(c)["task"]
        if t not in tasks and t != "door-human":
            tasks.append(t)
    _, by = _group(main)
    labels = {m: _main_label(m, rs, "") for (_, m), rs in by.items() if m in NETWORK_INPUT_METHODS}
    if tasks:
        fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.6), squeeze=False)
        for ax, t in zip(axes[0], tasks, strict=False):
            for m in PLOT_METHODS:
                xs, ys, es = [], [], []
                for c in cells:
                    cell = json.loads(c)
                    if cell["task"] != t or (c, m) not in summary:
                        continue
                    xs.append(cell.get("num_episodes") or cell.get("num_steps"))
                    ys.append(summary[(c, m)]["mean"])
                    es.append(summary[(c, m)]["se"])
                if xs:
                    order = np.argsort(xs)
                    ax.errorbar(np.asarray(xs)[order], np.asarray(ys)[order], yerr=np.asarray(es)[order],
                                marker="o", capsize=3, label=labels.get(m, METHOD_LABEL[m]))
            ax.set_xscale("log")
            sizes = sorted({json.loads(c).get("num_episodes") or json.loads(c).get("num_steps") for c in cells
                            if json.loads(c)["task"] == t})
            ax.set_xticks(sizes, [f"{x // 1000}k" if x >= 1000 else str(x) for x in sizes])
            ax.minorticks_off()
            ax.set_title(t)
            ax.set_xlabel("demonstrations" if "maze" not in t else "transitions")
            ax.set_ylabel("normalized score")
        axes[0][0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(folder / "results_scores.png", dpi=110)
        plt.close(fig)
    curves = [r for r in main if r.get("history")]
    if curves:
        fig, ax = plt.subplots(figsize=(6, 4))
        for r in curves:
            t, s = _cell_name(r["cell"])
            h = r["history"]
            ax.plot([x["step"] for x in h], [x["normalized_mean"] for x in h], marker=".",
                    label=f"{_main_label(r['method'], [r], '')} {t} {s}")
        ax.set_xlabel("gradient step")
        ax.set_ylabel("normalized score (10 validation episodes)")
        ax.legend(fontsize=5, ncol=2)
        fig.tight_layout()
        fig.savefig(folder / "results_learning_curves.png", dpi=110)
        plt.close(fig)


def bet_variant(row: dict) -> tuple[str, int] | None:
    """A BeT row's bin settings ``(sampling, K)``: ``("sample", 64)`` is the official evaluation and number of
    k-means bins; ``None`` for the other methods."""
    if row["method"] not in BET_GRID_METHODS:
        return None
    o = row.get("overrides") or {}
    return o.get("backbone.sampling", "sample"), int(o.get("backbone.num_bins", 64))


OFFICIAL_BET_BINS = ("sample", 64)


def _bet_variant_title(variant: tuple[str, int]) -> str:
    sampling, k = variant
    parts = (["the bin by argmax, not the official multinomial draw"] if sampling == "argmax" else []) + (
        [f"K = {k} bins, not the official 64"] if k != 64 else [])
    return f" (BeT: {'; '.join(parts)})"


BB_LABEL = {"nn1": "1-NN", "diffusion_bc": "Diffusion-BC (eps)", "diffusion_bc_x0": "Diffusion-BC (x0)",
            "torchrl_diffusion": "TorchRL DiffusionActor (as shipped)", "mcnn_diffusion": "MCNN+Diffusion",
            "diffusion_interp": "Diffusion variant (every point a memory)", "bet": "BeT", "mcnn_bet": "MCNN+BeT",
            "bet_interp": "BeT variant (every point a memory)",
            "diffusion_bc_interp": "Diffusion-BC (eps) variant (every point a memory, action blended)",
            "torchrl_diffusion_interp": "TorchRL DiffusionActor variant (every point a memory, action blended)"}
BB_OFFICIAL = {"diffusion": "1M steps, lr 3e-5 (Adam), batch 256", "bet": "1M steps, AdamW lr 5.5e-5 wd 2e-4, batch 256, 6x6x120 trunk"}


def _prefix(rows: list[dict], n: int) -> list[dict]:
    """Rows cut to their first ``n`` eval episodes (the same seeds: EVAL_SEED, EVAL_SEED + 1, ...)."""
    out = []
    for r in rows:
        per = (r["normalized_per_episode"] or [])[:n]
        out.append({**r, "normalized_per_episode": per, "normalized_mean": float(np.mean(per)) if per else math.nan})
    return out


def _n_eval(row: dict) -> int:
    """The number of eval episodes ``row`` was scored on."""
    return len(row["normalized_per_episode"] or [])


def _episodes(rows: list[dict]) -> str:
    """The eval episodes per seed of ``rows``: one count, or each seed's where they differ."""
    counts = [_n_eval(r) for r in rows]
    return str(counts[0]) if len(set(counts)) == 1 else ", ".join(map(str, counts))


def _best_rows(rows: list[dict]) -> list[dict]:
    return [{**r, **r["best"], "seed": r["seed"]} if r.get("best") else r for r in rows]


def _trunk(r: dict) -> str:
    o = r.get("overrides") or {}
    if r["method"] in BET_GRID_METHODS:
        return f"{o.get('backbone.n_layer', 6)}x{o.get('backbone.n_head', 6)}x{o.get('backbone.n_embd', 120)}"
    return ""


def _step_times() -> list[str]:
    """The backbones' training-step times from benchmarks/results/{diffusion,bet}.json (measured by benchmarks/)."""
    out = []
    for name in ("diffusion", "bet"):
        path = ROOT / "benchmarks" / "results" / f"{name}.json"
        if not path.exists():
            continue
        data = json.loads(path.read_text())
        if name == "diffusion" and "cpu" in data:
            t = data["cpu"]["train_step_ms"]
            out.append("  - `benchmarks/results/diffusion.json` (batch 256, 1 thread): "
                       + ", ".join(f"{k} {v:.1f} ms" for k, v in t.items()) + ".")
        if name == "bet":
            out.append("  - `benchmarks/results/bet.json` (batch 256, window 10, 1 thread, machine loaded): "
                       + "; ".join(f"{t['trunk']}: BeT {t['bet_step_ms']:.0f} ms, MCNN+BeT {t['mcnn_bet_step_ms']:.0f} ms"
                                   for t in data.get("train", [])) + ".")
    return out


def _memory_weights(sums: list[dict]) -> str:
    """Mean memory weight on the eval steps at online step 0 and at the last evaluation, with the (k, lambda) each
    seed's data chose (``memory.select=holdout``); ``-`` where the actor records none (MLP, probabilistic MCNN)."""
    w0 = [x.get("w_offline", math.nan) for x in sums]
    w1 = [x.get("w_last", math.nan) for x in sums]

    def mean(values: list[float]) -> str:
        values = [v for v in values if math.isfinite(v)]
        return f"{np.mean(values):.2f}" if values else "-"

    text = "-" if not any(math.isfinite(v) for v in w0 + w1) else f"{mean(w0)} / {mean(w1)}"
    chosen = [x.get("chosen") for x in sums if x.get("chosen")]
    if chosen:
        text += " (k, lambda: " + ", ".join(f"{c['k']}, {c['lamda']:g}" for c in chosen) + ")"
    return text


def _online_section(cache: Path) -> list[str]:
    """The offline-to-online rows of ``recipes/online_grid.py`` (its own cache): one table per budget, the training
    seeds pooled (mean +- standard error over seeds, per-seed values beside), and the issue's targets per budget."""
    if not cache.exists():
        return []
    sys.path.insert(0, str(ROOT / "recipes"))
    import online_grid  # noqa: E402  (the grid runner of recipes/mcnn_online)

    records = online_grid.read_cache(cache)
    if not records:
        return []
    lines = ["## Offline-to-online", "",
             "From `recipes/online_grid.py` (cache `benchmarks/results/online_grid/grid.jsonl`, one job per row and "
             "training seed);",
             "every row of a table shares the budget printed above it and the eval episode seeds; the training seeds "
             "are pooled (mean +- standard error over seeds; the per-seed values in brackets).",
             "The recipe, the rows and what was not run are in [online.md](online.md), with the plot.", ""]
    plots = sorted((ROOT / "docs").glob("online_curves_pooled_*.png"))
    if plots:  # written by `online_grid.py --report --pool-seeds --out docs/online_curves_pooled_<task>.png`
        lines += ["Score against online steps, mean +- s.e. over the training seeds, one plot per task (`python "
                  "recipes/online_grid.py --report --pool-seeds --task T <budget> --rows R ... --out "
                  "docs/online_curves_pooled_T.png`; the budgets and commands are in online.md):", ""]
        lines += [f"![{p.stem}]({p.name})" for p in plots] + [""]

    def pooled(values: list[float]) -> str:
        values = [v for v in values if math.isfinite(v)]
        if not values:
            return "n/a"
        mean = float(np.mean(values))
        if len(values) == 1:
            return f"{mean:.1f}"
        se = float(np.std(values, ddof=1) / math.sqrt(len(values)))
        return f"{mean:.1f} +- {se:.1f} ({', '.join(f'{v:.1f}' for v in values)})"

    def unseeded(rec: dict) -> dict:  # the budget without the training seed: the seeds of a budget are pooled
        return {k: v for k, v in rec["budget"].items() if k != "seed"}

    budgets: list = []
    for rec in records:
        b = unseeded(rec)
        if b not in budgets:
            budgets.append(b)
    targets: list[str] = []
    tasks: dict[str, set] = {}
    for b in budgets:
        recs = [r for r in records if unseeded(r) == b]
        names = list(dict.fromkeys(r["row"] for r in recs))
        seeds = sorted({r["budget"]["seed"] for r in recs})
        tasks.setdefault(b["task"], set()).update(seeds)
        lines += [f"Budget: `{json.dumps(b, sort_keys=True)}`, training seeds {seeds}", "",
                  "| row | actor | loss | seeds | offline (step 0) | lowest early | final | dip minus offline | "
                  "steps to 80 (per seed) | success step 0 / final | memory weight step 0 / last | minutes |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        rows = {}
        for name in names:
            mine = sorted((r for r in recs if r["row"] == name), key=lambda r: r["budget"]["seed"])
            sums = [online_grid.summarize_row(r) for r in mine]
            rows[name] = sums
            reach = ", ".join(str(x["steps_to_80"]) if x["steps_to_80"] is not None else "-" for x in sums)
            lines.append(
                f"| {name} | {mine[0]['actor']} | {mine[0]['loss']} | {len(sums)} | "
                f"{pooled([x['offline'] for x in sums])} | {pooled([x['dip'] for x in sums])} | "
                f"{pooled([x['final'] for x in sums])} | {pooled([x['dip'] - x['offline'] for x in sums])} | "
                f"{reach} | {np.mean([x['success_offline'] for x in sums]):.2f} / "
                f"{np.mean([x['success_final'] for x in sums]):.2f} | {_memory_weights(sums)} | "
                f"{np.mean([x['wall_minutes'] for x in sums]):.1f} |")
        lines.append("")

        def mean(name, key, rows=rows):
            vals = [x[key] for x in rows.get(name, []) if math.isfinite(x[key])]
            return float(np.mean(vals)) if vals else math.nan

        parts = []
        for loss in ("td3bc", "iql", "cql", "calql"):
            m, p = f"mcnn_{loss}", f"mlp_{loss}"
            if rows.get(m) and rows.get(p):
                mf, pf = mean(m, "final"), mean(p, "final")
                verdict = ("tied to 2 decimals" if f"{mf:.2f}" == f"{pf:.2f}" else
                           "above" if mf > pf else "not above")
                parts.append(f"{loss}: MCNN {mf:.2f} vs MLP {pf:.2f} ({verdict})")
        dips = [f"{n} {float(np.mean([x['dip'] - x['offline'] for x in r])):+.1f}" for n, r in rows.items()
                if n.startswith("mcnn") and all(math.isfinite(x["dip"] - x["offline"]) for x in r)]
        if dips:
            parts.append(f"dip minus offline score (seed mean): {', '.join(dips)}")
        if not parts:
            parts.append("no MCNN row at this budget (no target to check)")
        frames = b["frames"]
        extra = "".join(f", {label} {b[key]:g}" for key, (_, _, _, label) in online_grid.OPTIONAL_BUDGET.items()
                        if key in b)  # the optional budget keys, so that no two budgets read the same
        targets.append(f"- {b['task']} ({frames} online steps, offline objective {b.get('offline_objective')}{extra}, "
                       f"{len(seeds)} seed{'s' if len(seeds) > 1 else ''}): " + "; ".join(parts) + ".")
    lines += ["Targets (the MCNN actor ends above the MLP actor under the same loss on at least 2 of 3 tasks; its dip",
              "is at most 5 points below its offline score on every task), per budget, from the rows above:", "",
              *targets, "",
              f"Tasks run: {len(tasks)} of 3 ({', '.join(f'{t} (seeds {sorted(s)})' for t, s in sorted(tasks.items()))}); "
              "every budget is far below the issue's 100k online steps (see online.md).", ""]
    return lines


RERUNS_CACHE = ROOT / "benchmarks" / "results" / "reruns.jsonl"


def _search_label(row: dict) -> str:
    """How a 1-NN row's evaluation searched its memories: ``exact``, or ``approximate (auto)`` where the ``auto``
    setting met a bank of at least ``AUTO_EXACT_MAX_POINTS`` points (1-NN's memories are its training points).
    A row without the setting predates it: exact."""
    from torchrl_mcnn.memories.search import AUTO_EXACT_MAX_POINTS

    setting = row.get("eval_search") or "exact"
    if setting == "exact" or (setting == "auto" and int(row.get("n_train") or 0) < AUTO_EXACT_MAX_POINTS):
        return "exact"
    return f"approximate ({setting})"


def _rerun_section(main: list[dict], bb: list[dict], reruns: list[dict] | None = None) -> list[str]:
    """1-NN trains nothing and draws no random number: its main-grid row and a later row of the same cell (the
    backbones grid's, or a rerun in ``benchmarks/results/reruns.jsonl``) differ only in where and when they ran.
    Their per-episode gap measures how far a rerun on another machine moves a score with nothing else changed,
    unless their evaluation searched the memories differently (the ``search`` column, :func:`_search_label`)."""
    if reruns is None:
        reruns = ([json.loads(line) for line in RERUNS_CACHE.read_text().splitlines() if line.strip()]
                  if RERUNS_CACHE.exists() else [])
    later = [("backbones grid", r) for r in bb if r["method"] == "nn1"]
    later += [(f"rerun {r.get('rerun_date', '')}".strip(), r) for r in reruns if r["method"] == "nn1"]
    pairs = []
    for source, b in later:
        for m in (r for r in main if r["method"] == "nn1" and r["cell"] == b["cell"]):
            n = min(len(b["normalized_per_episode"] or []), len(m["normalized_per_episode"] or []))
            if n:
                x = np.asarray(m["normalized_per_episode"][:n], dtype=float)
                y = np.asarray(b["normalized_per_episode"][:n], dtype=float)
                pairs.append((" ".join(_cell_name(b["cell"])), source, n, x, y,
                              f"{_search_label(m)} / {_search_label(b)}"))
    if not pairs:
        return []
    from torchrl_mcnn.memories.search import AUTO_EXACT_MAX_POINTS

    lines = ["## The same 1-NN row run twice (reruns in later sessions)", "",
             "1-NN trains nothing and draws no random number. So its main-grid row and a later row of the same cell "
             "differ only in the machine and session that ran them. Each new machine rebuilds the datasets from the "
             "same sources and seeds. The later rows are the backbones grid's and the reruns in "
             "`benchmarks/results/reruns.jsonl`. The first rows of a rerun can agree with the earlier run to the "
             "last digit, or they can drift apart in the last bits until some episodes diverge. Rows of one table "
             "that were run in different sessions carry this noise too. Where the search column differs, the two "
             "evaluations also searched the memories differently: rows without a search setting predate it and "
             "searched exactly; `auto` searches exactly below "
             f"{AUTO_EXACT_MAX_POINTS:,} memories and with a recall-tuned faiss index from there.", "",
             "| cell | later row | episodes | main grid | later | episodes within 1e-3 | largest per-episode gap | "
             "search (main / later) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, source, n, x, y, search in pairs:
        gap = np.abs(x - y)
        lines.append(f"| {name} | {source} | {n} | {_fmt(float(x.mean()))} | {_fmt(float(y.mean()))} | "
                     f"{int((gap <= 1e-3).sum())} of {n} | {_fmt(float(gap.max()))} | {search} |")
    return lines + [""]


def _backbone_sections(bb: list[dict], main: list[dict], norm_rows: list[dict]) -> list[str]:
    """The backbone tables: one per network input normalization (the recipe default first), and within it one
    per BeT bin setting other than the official one (argmax bins, another K; see :func:`bet_variant`). 1-NN
    trains nothing: it joins every table that has its cell; TorchRL's DiffusionActor reads no normalization: it
    joins every official table that has its cell."""
    lines: list[str] = []
    default_norm = _base_cfg(argparse.Namespace(steps=10_000))["network"]["input_norm"]
    # rows that read no normalization (1-NN, TorchRL's DiffusionActor) join every section that has their cell
    shared = ("nn1", *RAW_INPUT_METHODS)
    norms = sorted({r.get("input_norm", "isotropic") for r in bb if r["method"] not in shared},
                   key=lambda n: (n != default_norm, n))
    for norm in norms or ["isotropic"]:
        at_norm = [r for r in bb if r["method"] not in shared and r.get("input_norm", "isotropic") == norm]
        suffix = "" if norm == default_norm else f" (network input {norm}, not the recipe's default)"
        # BeT rows with other bin settings (argmax, another K) get a table each: never pooled with the official ones
        variants = sorted({v for r in at_norm if (v := bet_variant(r)) not in (None, OFFICIAL_BET_BINS)})
        for variant in (None, *variants):
            official = variant is None
            trained = [r for r in at_norm if (bet_variant(r) in (None, OFFICIAL_BET_BINS) if official
                                               else bet_variant(r) == variant)]
            if not trained:
                continue
            cells_here = {json.dumps(r["cell"], sort_keys=True) for r in trained}
            section = [r for r in bb if r["method"] in shared and json.dumps(r["cell"], sort_keys=True) in cells_here
                       and (official or r["method"] == "nn1")]
            section += trained
            lines += _backbones_section(
                section, main, mlp_rows=[r for r in norm_rows if r["input_norm"] == norm],
                title_suffix=suffix + ("" if official else _bet_variant_title(variant)),
                methods=BACKBONE_GRID_METHODS if official else BET_GRID_METHODS)
    return lines


def _short_of_planned_episodes(cells: list[str], by: dict, methods: tuple[str, ...]) -> list[str]:
    """Per cell, the methods with a row scored on fewer eval episodes than the runner plans by default
    (``--adroit-episodes``, ``--maze-episodes``): rows kept from before a cell was rerun at more episodes."""
    defaults = argparse.Namespace(adroit_episodes=ADROIT_EVAL_EPISODES, maze_episodes=MAZE_EVAL_EPISODES)
    out = []
    for c in cells:
        try:
            n = _eval_episodes(defaults, json.loads(c)["task"])
        except FileNotFoundError as e:  # a Minari id that is not local here: its planned count is unknown
            log.warning("report: no planned eval count for %s (%s)", json.loads(c)["task"], e)
            continue
        few = [m for m in methods if any(_n_eval(r) < n for r in by.get((c, m), []))]
        if few:
            out.append(f"{' '.join(_cell_name(json.loads(c)))}: {', '.join(few)} ({n} planned)")
    return out


def _nn1_on_validation(rows: list[dict], which: str) -> tuple[float, int] | None:
    """What lambda 0 (exactly 1-NN) scored on the validation seeds that chose a variant's lambda, averaged over its
    training seeds, and over how many episodes: where a variant misses 1-NN on the eval seeds, this says whether
    the choice saw a weaker 1-NN than the eval seeds hold (``None`` where the rows keep no lambda-0 candidate)."""
    from utils import candidate_key  # the recipe's name of a candidate, as the rows store it

    vals = []
    for r in rows:
        cand = (r.get("selection") or {}).get("validation_variant") if which == "best" else None
        x = (cand or r.get("validation_variant") or {}).get(candidate_key(1, 0.0))
        if x is not None:
            vals.append(float(x))
    eps = {r.get("val_episodes") for r in rows}
    if not vals or len(eps) != 1 or None in eps:
        return None
    return float(np.mean(vals)), int(eps.pop())


def _backbones_section(bb: list[dict], main: list[dict], title_suffix: str = "",
                       mlp_rows: list[dict] | None = None,
                       methods: tuple[str, ...] = BACKBONE_GRID_METHODS) -> list[str]:
    """Diffusion and BeT backbones (issue 10): last and best-on-validation scores, targets, beside the MLP rows.

    ``mlp_rows``: MLP-BC's last-step rows at this section's input normalization (norms and select grids), shown
    beside the main grid's rows (which z-score the input). ``methods``: the backbone methods this table holds
    (the others are neither listed as missing nor checked against a target).
    """
    cells, by = _group(bb)
    _, main_by = _group(main)
    planned = [json.dumps(c, sort_keys=True) for c in _backbone_cells()]
    have = {(c, m): len(by.get((c, m), [])) for c in planned for m in methods}
    not_run = [" ".join(_cell_name(json.loads(c))) for c in planned if not any(have[(c, m)] for m in methods)]
    missing = [f"{' '.join(_cell_name(json.loads(c)))}: " + ", ".join(
        f"{m} ({have[(c, m)]}/3 seeds)" for m in methods if have[(c, m)] < 3) for c in planned
        if any(have[(c, m)] < 3 for m in methods) and " ".join(_cell_name(json.loads(c))) not in not_run]
    if not_run:
        missing.append(f"not run at all: {', '.join(not_run)}")
    short = _short_of_planned_episodes(planned, by, ("nn1", *methods))
    steps = {}
    for r in bb:
        if r["method"] != "nn1":
            steps.setdefault("bet" if r["method"] in BET_GRID_METHODS else "diffusion", set()).add(
                (r["steps"], r["lr"], r.get("batch_size", 256), _trunk(r)))
    lines = [f"## Backbones (diffusion and behaviour transformers){title_suffix}", "",
             "Command: `python recipes/benchmark.py --grid backbones` with the budget flags below (cache "
             "`benchmarks/results/backbones.jsonl`, resumable). Every method is the recipe's "
             "(`recipes/mcnn_offline/train.py method=... backbone=diffusion|bet`), network input "
             f"{', '.join(f'`{n}`' for n in sorted({r.get('input_norm', 'isotropic') for r in bb if r['method'] not in ('nn1', *RAW_INPUT_METHODS)}))} (TorchRL's DiffusionActor: the raw observation, as shipped; memories "
             "searched z-scored), trained and evaluated on the CPU with 1 torch thread per job, `nice -n 5`, on the shared 2-core "
             "machine while other jobs ran (load average 7-10), so wall times are several times an idle machine's.", "",
             f"- Eval episodes: the first {sorted({r['episodes'] for r in bb})} seeds from {EVAL_SEED} (the same seeds "
             f"as the other grids; each row's count is in its `episodes` column, and the MLP rows below are cut to the "
             f"largest count of their cell, so rows with the same count are paired episode by episode). "
             f"Validation: {sorted({r.get('val_episodes') for r in bb if r.get('val_episodes')})} episodes from "
             f"{VAL_SEED} per snapshot and per lambda candidate.",
             "- **Last** = the weights after the last step; **best** = the snapshot with the best validation score "
             "(CORL's last and best). For the variants, lambda is chosen on the validation seeds from "
             f"[{', '.join(map(_fmt_lambda, INTERP_LAMBDAS))}] (k = 1; lambda 0 = 1-NN, 1e9 = the backbone) around the "
             "last / the best network.",
             "- Step budgets used (steps, lr, batch, trunk): "
             + "; ".join(f"{k}: " + ", ".join(f"{s} steps lr {lr:g} batch {b}" + (f" trunk {tr}" if tr else "")
                                              for s, lr, b, tr in sorted(v)) for k, v in steps.items())
             + ". Official: diffusion " + BB_OFFICIAL["diffusion"] + "; BeT " + BB_OFFICIAL["bet"]
             + ". These budgets are a small fraction of the official ones, so the backbone rows are far from converged; "
               "the trunk 4x4x72 is the small CPU trunk (Chi et al.'s BeT baseline), not the official 6x6x120.",
             "- Measured training-step times (wall ms per step at the batch above, in these runs, validation excluded, on the "
             "loaded machine): " + ", ".join(
                 f"{BB_LABEL[m]} {_fmt(_mean(by_m, 'step_ms'), 0)}" for m in BACKBONE_GRID_METHODS
                 if (by_m := [r for r in bb if r['method'] == m and r.get('step_ms')])) + ".",
             *_step_times(),
             f"- Versions: {_versions()}.",
             ("- Not yet run or partial: " + "; ".join(missing) + "." if missing else "- Every planned cell is complete."),
             *(["- Fewer eval episodes per seed than planned: " + "; ".join(short) + "."] if short else []),
             "",
             "| task | data | method | steps | episodes | last ± se | best ± se | per-seed last | per-seed best "
             "| success last/best | w eval | eval w>0.01 | eval w>0.5 | median d eval | lambda last/best | ms/step |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    stats = {}
    for c in cells:
        task, size = _cell_name(json.loads(c))
        # the MLP rows are cut to the cell's largest count (a cell rerun at more episodes keeps older rows beside it)
        n_eval = max(r["episodes"] for r in bb if json.dumps(r["cell"], sort_keys=True) == c)
        for m in ("nn1", *methods):
            rs = sorted(by.get((c, m), []), key=lambda r: r["seed"])
            if not rs:
                continue
            s, b = _stats(rs), _stats(_best_rows(rs))
            stats[(c, m)] = (rs, s, b)
            lam = (f"{', '.join(_fmt_choice(r, 'lamda', 'k') for r in rs)} / "
                   f"{', '.join(_fmt_choice(r, 'best_lamda', 'best_k') for r in rs)}"
                   if m.endswith("_interp") else "")
            trunk = f" ({_trunk(rs[0])})" if _trunk(rs[0]) else ""
            if m == "nn1":
                best_cell, per_best, succ = "–", "–", f"{_fmt(100 * s['success'], 0)}%"
            else:
                best_cell, per_best = f"{_fmt(b['mean'])} ± {_fmt(b['se'])}", ", ".join(_fmt(x) for x in b["per_seed"])
                succ = f"{_fmt(100 * s['success'], 0)}% / {_fmt(100 * b['success'], 0)}%"
            lines.append(
                f"| {task} | {size} | {BB_LABEL[m]}{trunk} | {rs[0]['steps']} | {_episodes(rs)} | "
                f"{_fmt(s['mean'])} ± {_fmt(s['se'])} | "
                f"{best_cell} | {', '.join(_fmt(x) for x in s['per_seed'])} | {per_best} | {succ} | "
                f"{_fmt(s['w_eval'], 4)} | {_fmt(s['w001'], 3)} | {_fmt(s['w05'], 3)} | {_fmt(s['d_med'], 2)} | {lam} | "
                f"{_fmt(_mean(rs, 'step_ms'), 0)} |")
        # MLP-BC reading the same input as the backbones above (norms/select grids), then the main grid's MLP rows;
        # cut to the cell's largest eval count
        same = sorted((r for r in mlp_rows or [] if json.dumps(r["cell"], sort_keys=True) == c),
                      key=lambda r: r["seed"])
        mlp = [(f"MLP-BC (input {same[0]['input_norm']}, last step; norms/select grid)", same)
               ] if same else []
        mlp += [(f"{_main_label(m, main_by[(c, m)], '')} (main grid)" if (c, m) in main_by else "",
                 sorted(main_by.get((c, m), []), key=lambda r: r["seed"])) for m in ("mlp_bc", "mcnn", "mcnn_interp")]
        for label, rs in mlp:
            if rs:
                s = _stats(_prefix(rs, n_eval))
                lines.append(
                    f"| {task} | {size} | {label} | {rs[0]['steps']} | {_episodes(_prefix(rs, n_eval))} | "
                    f"{_fmt(s['mean'])} ± {_fmt(s['se'])} | – | {', '.join(_fmt(x) for x in s['per_seed'])} | – | "
                    f"{_fmt(100 * s['success'], 0)}% | {_fmt(s['w_eval'], 4)} | {_fmt(s['w001'], 3)} | "
                    f"{_fmt(s['w05'], 3)} | {_fmt(s['d_med'], 2)} | – | – |")
    lines += _loo_search_note((c, m, rs) for (c, m), (rs, _, _) in stats.items())
    lines += ["", "### Targets (reported whichever way they fall)", "",
              f"A difference within {TOL} points counts as equal (\"met\"), so a seed at -0.05 meets a >= target; the "
              "per-seed figures show where that rule decides.", ""]
    for c in cells:
        cname = " ".join(_cell_name(json.loads(c)))
        for a, bname in (("mcnn_diffusion", "diffusion_bc"), ("mcnn_bet", "bet")):
            if a not in methods:
                continue
            if (c, a) not in stats or (c, bname) not in stats:
                lines.append(f"- {cname}: {BB_LABEL[a]} >= {BB_LABEL[bname]}: not measured (rows missing).")
                continue
            for which, pick in (("last", lambda r: r), ("best", lambda r: _best_rows([r])[0])):
                ra = {r["seed"]: pick(r) for r in stats[(c, a)][0]}
                rb = {r["seed"]: pick(r) for r in stats[(c, bname)][0]}
                seeds = sorted(set(ra) & set(rb))
                # per seed on the episodes both rows hold (a rerun at more episodes may sit beside an older row)
                diffs = [float(np.mean(_shared_diffs(ra[s]["normalized_per_episode"], rb[s]["normalized_per_episode"])))
                         for s in seeds]
                d, se = _paired([ra[s] for s in seeds], [rb[s] for s in seeds])
                ok = all(x >= -TOL for x in diffs)
                low = all(max(ra[s]["normalized_mean"], rb[s]["normalized_mean"]) < 5.0 for s in seeds)
                lines.append(f"- {cname}, {which}: {BB_LABEL[a]} - {BB_LABEL[bname]} per seed "
                             f"{', '.join(f'seed {s}: {x:+.2f}' for s, x in zip(seeds, diffs, strict=True))} "
                             f"(paired over episodes {_fmt(d, 2)} ± {_fmt(se, 2)}): **{'met' if ok else 'not met'}** "
                             f"on {len(seeds)} seed(s)"
                             + (" (both score below 5: neither policy has learned the task at this budget, so this "
                                "says nothing about the memories)." if low else "."))
        for v, parents in (("diffusion_interp", ("nn1", "diffusion_bc", "diffusion_bc_x0")), ("bet_interp", ("nn1", "bet")),
                           ("diffusion_bc_interp", ("nn1", "diffusion_bc")),
                           ("torchrl_diffusion_interp", ("nn1", "torchrl_diffusion"))):
            if v not in methods:
                continue
            have_p = [p for p in parents if (c, p) in stats]
            if (c, v) not in stats or not have_p:
                lines.append(f"- {cname}: {BB_LABEL[v]} >= max({', '.join(BB_LABEL[p] for p in parents)}): not measured.")
                continue
            # every row is cut to the episodes all of them hold (a cell rerun at a larger count keeps older rows)
            rows_of = {m: stats[(c, m)][0] for m in (v, *have_p)}
            count = {m: [_n_eval(r) for r in rs] for m, rs in rows_of.items()}
            n_v = min(n for ns in count.values() for n in ns)
            cut_v, cut = max(count[v]) > n_v, any(max(count[p]) > n_v for p in have_p)
            for which, idx in (("last", 1), ("best", 2)):
                picked = {m: rs if m == "nn1" or idx == 1 else _best_rows(rs) for m, rs in rows_of.items()}
                vs = _stats(_prefix(picked[v], n_v))["mean"]
                ps = {p: _stats(_prefix(picked[p], n_v))["mean"] for p in have_p}
                top = max(ps, key=ps.get)
                ok = vs >= ps[top] - TOL
                val_nn1 = _nn1_on_validation(rows_of[v], which) if not ok and top == "nn1" else None
                lines.append(f"- {cname}, {which}: {BB_LABEL[v]} {_fmt(vs)} vs max({', '.join(f'{BB_LABEL[p]} {_fmt(x)}' for p, x in ps.items())}) "
                             f"= {_fmt(ps[top])}: **{'met' if ok else 'not met'}**"
                             + (f" (every row on its first {n_v} eval episodes)" if cut_v
                                else f" (the parents on the variant's first {n_v} eval episodes)" if cut else "")
                             + ("" if len(have_p) == len(parents) else f" (missing: {', '.join(p for p in parents if p not in have_p)})")
                             + ("" if val_nn1 is None else
                                f" (on the validation seeds the lambda choice read, lambda 0 = 1-NN scored {_fmt(val_nn1[0])} "
                                f"over {val_nn1[1]} episodes, against {_fmt(ps['nn1'])} here)") + ".")
    return lines + [""]
