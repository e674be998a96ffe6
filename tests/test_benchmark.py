"""The benchmark runner: its report is recomputed from the cached rows, and the early-stopping job keeps the best weights."""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import benchmark  # noqa: E402
import benchmark_report  # noqa: E402

CACHE = ROOT / "benchmarks" / "results" / "grid.jsonl"


@pytest.fixture(scope="module")
def cached_rows() -> list[dict]:
    if not CACHE.exists():
        pytest.skip(f"{CACHE} not found")
    return [json.loads(line) for line in CACHE.read_text().splitlines()]


def test_report_values_match_the_cached_episodes(cached_rows, tmp_path):
    out = tmp_path / "results.md"
    benchmark_report.write_report(cached_rows, out, "python recipes/benchmark.py --report-only", None)
    text = out.read_text()
    assert (tmp_path / "results_scores.png").stat().st_size > 0
    # the first main-grid table: the z-scored MLP-BC and variant rows (cached before the input was named), the rest
    main = [r for r in cached_rows if r["grid"] == "main"
            and (r["method"] not in ("mlp_bc", "mcnn_interp") or r.get("input_norm") in (None, "zscore"))]
    same = [r for r in main if r["method"] == "mlp_bc" and r["cell"] == {"task": "door-expert", "num_episodes": 5}]
    assert same
    scores = np.concatenate([r["normalized_per_episode"] for r in same])
    line = next(x for x in text.splitlines() if x.startswith("| door-expert | 5 demos | MLP-BC (z-scored input) |"))
    mean, se = map(float, re.search(r"\| ([-\d.]+) ± ([-\d.]+) \|", line).groups())
    assert mean == pytest.approx(scores.mean(), abs=0.051)
    assert se == pytest.approx(scores.std(ddof=1) / math.sqrt(scores.size), abs=0.051)
    # the headline count, recomputed from the rows
    means = {}
    for r in main:
        means.setdefault((json.dumps(r["cell"], sort_keys=True), r["method"]), []).extend(r["normalized_per_episode"])
    cells = {c for c, m in means if m == "mcnn" and (c, "mlp_bc") in means}
    ge = sum(np.mean(means[(c, "mcnn")]) >= np.mean(means[(c, "mlp_bc")]) for c in cells)
    assert f"MCNN+MLP (paper setting) >= MLP-BC: **{ge} of {len(cells)} cells**" in text
    has_es = any(r["grid"] == "early_stop" for r in cached_rows)
    assert ("## The variant with an early-stopped network" in text) == has_es


def test_early_stop_job_keeps_the_best_validation_weights(datasets_path):
    job = dict(grid="early_stop", cell={"task": "door-human", "num_episodes": None}, method="mlp_bc", seed=0,
               episodes=2, overrides={}, steps=30, val_episodes=2, key="test", aliases=[(None, None)])
    bc, interp = benchmark.run_job(job)
    assert bc["method"] == "mlp_bc_es" and interp["method"] == "mcnn_interp_es"
    history = bc["history"]
    assert [h["step"] for h in history] == list(range(3, 31, 3))
    best = max(history, key=lambda h: h["normalized_mean"])  # the first of equal scores wins, as in the runner
    assert bc["best_step"] == best["step"] and bc["best_validation"] == best["normalized_mean"]
    assert interp["best_step"] == bc["best_step"]
    assert interp["lamda"] in benchmark.INTERP_LAMBDAS
    assert set(interp["validation"]) == {str(x) for x in benchmark.INTERP_LAMBDAS}
    assert len(bc["normalized_per_episode"]) == len(interp["normalized_per_episode"]) == 2


def test_early_stop_grid_stops_the_papers_mcnn_too(datasets_path):
    """The early_stop grid runs the paper's mcnn beside MLP-BC; its job keeps the best validation weights."""
    jobs = benchmark._jobs(benchmark.build_parser().parse_args(["--grid", "early_stop", "--seeds", "0", "1"]))
    methods = {(json.dumps(j["cell"], sort_keys=True), j["method"], j["seed"]) for j in jobs}
    assert {m for _, m, _ in methods} == {"mlp_bc", "mcnn"} and len(methods) == len(jobs)
    assert {(c, s) for c, m, s in methods if m == "mcnn"} == {(c, s) for c, m, s in methods if m == "mlp_bc"}
    job = dict(grid="early_stop", cell={"task": "door-human", "num_episodes": 3}, method="mcnn", seed=0,
               episodes=2, overrides={}, steps=30, val_episodes=1, key="test", aliases=[(None, None)])
    (row,) = benchmark.run_job(job)
    assert row["method"] == "mcnn_es"
    best = max(row["history"], key=lambda h: h["normalized_mean"])
    assert row["best_step"] == best["step"] and row["best_validation"] == best["normalized_mean"]


def test_paper_mcnn_early_stop_table_pairs_the_rows_by_seed_and_episode():
    def row(method, seed, scores, grid="early_stop", **extra):
        return {"grid": grid, "cell": {"task": "door-expert", "num_episodes": 10}, "method": method, "seed": seed,
                "normalized_per_episode": scores, "normalized_mean": float(np.mean(scores)), "success_rate": 1.0,
                "seconds": 1.0, "steps": 100, "w_eval_mean": 0.1, **extra}

    es = [row("mcnn_es", 0, [10.0, 20.0], best_step=50), row("mcnn_es", 1, [30.0, 30.0], best_step=100),
          row("mlp_bc_es", 0, [10.0, 10.0], best_step=10), row("mlp_bc_es", 1, [10.0, 10.0], best_step=20)]
    main = [row("mcnn", 0, [0.0, 10.0], grid="main"), row("mcnn", 1, [30.0, 20.0], grid="main")]
    _, main_by = benchmark_report._group(main)
    summary = {k: benchmark_report._stats(v) for k, v in main_by.items()}
    text = "\n".join(benchmark_report._early_stop_section(es, summary, main_by))
    table = text.split("### The paper's MCNN, early-stopped", 1)[1]
    line = next(x for x in table.splitlines() if x.startswith("| door-expert | 10 demos |"))
    diffs = np.array([10.0, 10.0, 0.0, 10.0])  # ES - last, per (seed, episode)
    assert f"| {diffs.mean():+.1f} ± {diffs.std(ddof=1) / 2:.1f} |" in line
    vs_bc = np.array([0.0, 10.0, 20.0, 20.0])
    assert f"| {vs_bc.mean():+.1f} ± {vs_bc.std(ddof=1) / 2:.1f} |" in line
    assert "(50, 100)" in line and "Cells done: 1 of 1." in text
    assert "Early stopping the paper's MCNN: mean +7.5 points over 1 cells." in text


def _peer_bc():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import peer_bc

    return peer_bc


def test_peer_bc_refuses_the_evaluation_seeds():
    with pytest.raises(SystemExit, match="validation seeds"):
        _peer_bc().main(["--val-seed", "10000", "--summary-only"])


def test_peer_bc_without_d3rlpy_names_the_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "d3rlpy", None)  # as if not installed
    with pytest.raises(SystemExit, match="d3rlpy 2.8.1"):
        _peer_bc().train_d3rlpy(None, None, None, 0, 1)


def test_peer_bc_summary_is_mean_and_standard_error_over_seeds():
    rows = [{"row": "none", "seed": s, "score": v} for s, v in enumerate([90.0, 100.0, 110.0])]
    rows.append({"row": "d3rlpy", "seed": 0, "score": 101.0})
    lines = _peer_bc().summary(rows)
    assert lines[0].startswith("d3rlpy")  # the peer first
    assert "100.0 +-  5.8 over 3 seeds (90.0, 100.0, 110.0)" in lines[1]  # se = 10 / sqrt(3)


def test_norms_grid_runs_mlp_bc_at_each_normalization_with_distinct_keys():
    args = benchmark.build_parser().parse_args(
        ["--grid", "norms", "--norms", "none", "isotropic", "--tasks", "door-expert", "--num-episodes", "10"])
    jobs = benchmark._jobs(args)
    assert {(j["input_norm"], j["seed"]) for j in jobs} == {(n, s) for n in ("none", "isotropic") for s in (0, 1, 2)}
    assert all(j["method"] == "mlp_bc" and j["cell"] == {"task": "door-expert", "num_episodes": 10} for j in jobs)
    assert len({j["key"] for j in jobs}) == 6  # isotropic (the default: no override) still has its own key
    none = next(j for j in jobs if j["input_norm"] == "none")
    assert none["overrides"] == {"network.input_norm": "none"}


def test_select_targets_count_mlp_bc_at_its_strongest_normalization(cached_rows):
    de10 = {"task": "door-expert", "num_episodes": 10}
    sel = [r for r in cached_rows if r["grid"] == "select" and r["cell"] == de10]
    if not sel:
        pytest.skip("no select rows for door-expert 10 demos in the cache")
    main_by = benchmark_report._group(benchmark_report._main_parts([r for r in cached_rows if r["grid"] == "main"])[0][1])[1]
    variant = [r for r in sel if r["method"] == "mcnn_interp_rollout"]
    # a baseline 1000 points above every variant episode, with the input normalization "none"
    strong = [{**r, "grid": "norms", "method": "mlp_bc", "input_norm": "none",
               "normalized_per_episode": [x + 1000.0 for x in r["normalized_per_episode"]],
               "normalized_mean": r["normalized_mean"] + 1000.0} for r in variant]
    without = "\n".join(benchmark_report._select_section(sel, main_by))
    with_strong = "\n".join(benchmark_report._select_section(sel, main_by, strong))
    assert "MLP-BC (input: none, last step)" in with_strong and "MLP-BC (input: none" not in without
    assert "against mlp_bc_none" in with_strong and "against mlp_bc_none" not in without
    assert "MLP-BC with input `none` (d3rlpy's setting) at door-expert 10 demos" in with_strong


def test_backbone_jobs_carry_their_network_normalization_in_the_key():
    """A backbones rerun at the recipe's default (none) must not be taken for the cached isotropic rows."""
    parse = benchmark.build_parser().parse_args
    cell = ["--grid", "backbones", "--tasks", "door-expert", "--num-episodes", "10", "--methods", "diffusion_bc",
            "--seeds", "0"]
    default = benchmark._jobs(parse(cell))
    iso = benchmark._jobs(parse([*cell, "--input-norm", "isotropic"]))
    assert [j["method"] for j in default] == ["diffusion_bc"]
    assert '"input_norm": "none"' in default[0]["key"]
    assert '"input_norm"' not in iso[0]["key"]  # the keys of the rows cached before (all isotropic) stay valid
    assert benchmark._backbone_cfg(default[0])["network"]["input_norm"] == "none"
    assert benchmark._backbone_cfg(iso[0])["network"]["input_norm"] == "isotropic"
    with pytest.raises(ValueError, match="select grid"):
        benchmark._jobs(parse([*cell, "--input-norm", "auto"]))


def test_select_jobs_carry_their_network_normalization_in_the_key():
    parse = benchmark.build_parser().parse_args
    cell = ["--grid", "select", "--tasks", "door-expert", "--num-episodes", "10"]
    iso = benchmark._jobs(parse([*cell, "--input-norm", "isotropic", "--val-seeds", "shared"]))[0]
    none = benchmark._jobs(parse([*cell, "--input-norm", "none", "--val-seeds", "shared"]))[0]
    assert '"input_norm"' not in iso["key"]  # the keys of the rows cached before (all isotropic) stay valid
    assert '"input_norm": "none"' in none["key"] and none["key"] != iso["key"]
    assert benchmark._select_cfg(iso)["network"]["input_norm"] == "isotropic"
    assert benchmark._select_cfg(none)["network"]["input_norm"] == "none"


def test_select_jobs_give_each_training_seed_its_own_validation_episodes():
    parse = benchmark.build_parser().parse_args
    cell = ["--grid", "select", "--tasks", "door-expert", "--num-episodes", "10", "--val-episodes", "10"]
    per_seed = benchmark._jobs(parse(cell))[0]  # the default scheme
    shared = benchmark._jobs(parse([*cell, "--val-seeds", "shared"]))[0]
    assert '"val_scheme"' not in shared["key"]  # the rows cached before the scheme keep their keys
    assert '"val_scheme": "per_seed"' in per_seed["key"] and '"val_episodes_key": 10' in per_seed["key"]
    assert [benchmark._val_seed(shared, s) for s in (0, 1, 2)] == [benchmark.VAL_SEED] * 3
    firsts = [benchmark._val_seed(per_seed, s) for s in (0, 1, 2)]
    episodes = [set(range(f, f + per_seed["val_episodes"])) for f in firsts]
    assert not (episodes[0] & episodes[1]) and not (episodes[1] & episodes[2]) and not (episodes[0] & episodes[2])
    assert min(firsts) >= benchmark.VAL_SEED  # never the eval seeds
    other = benchmark._jobs(parse([*cell[:-1], "20"]))[0]
    assert other["key"] != per_seed["key"]  # another number of validation episodes is another job


def test_select_jobs_refuse_validation_episodes_that_would_overlap():
    args = benchmark.build_parser().parse_args(
        ["--grid", "select", "--tasks", "door-expert", "--num-episodes", "10",
         "--val-episodes", str(benchmark.VAL_SEED_STRIDE + 1)])
    with pytest.raises(SystemExit, match="would overlap"):
        benchmark._jobs(args)  # before any job runs
    args.val_seeds = "shared"  # one set of validation episodes for every seed: nothing can overlap
    assert benchmark._jobs(args)[0]["val_episodes"] == benchmark.VAL_SEED_STRIDE + 1


def test_peer_bc_eval_seed_rows_are_marked_and_kept_apart(tmp_path):
    out = tmp_path / "peer.jsonl"
    val = {"task": "door-expert", "num_episodes": 10, "num_steps": None, "row": "none", "seed": 0, "steps": 10000,
           "eps": 50, "val_seed": 50000, "score": 90.0}
    ev = {**val, "eps": 100, "val_seed": 10000, "seeds_kind": "eval", "score": 70.0}
    out.write_text(json.dumps(val) + "\n" + json.dumps(ev) + "\n")
    lines = benchmark_report._peer_section(out, "none")
    text = "\n".join(lines)
    val_part, eval_part = text.split("on the eval seeds", 1)
    assert "90.0" in val_part and "70.0" not in val_part
    assert "70.0" in eval_part
    assert benchmark_report._peer_eval_scores(out, "door-expert", 10) == []  # ours, not the peer
    peer = {**ev, "row": "d3rlpy", "score": 101.0}
    out.write_text(out.read_text() + json.dumps(peer) + "\n" + json.dumps({**peer, "seeds_kind": "validation"}) + "\n")
    assert benchmark_report._peer_eval_scores(out, "door-expert", 10) == [101.0]


def test_select_cell_validates_each_seed_on_its_own_episodes_and_resolves_auto(datasets_path, monkeypatch):
    import utils

    seen = []
    real = utils.run_eval

    def spy(policy, ds, episodes, seed, *a, **k):
        seen.append(seed)
        return real(policy, ds, episodes, seed, *a, **k)

    monkeypatch.setattr(utils, "run_eval", spy)
    args = benchmark.build_parser().parse_args(
        ["--grid", "select", "--tasks", "door-human", "--input-norm", "auto", "--seeds", "0", "1",
         "--steps", "20", "--select-interval", "10", "--val-episodes", "1", "--val-rounds", "2"])
    job = benchmark._jobs(args)[0]
    job["episodes"] = 1
    rows = benchmark.run_select_cell(job)
    assert {r["method"] for r in rows} == set(benchmark_report.SELECT_LABEL) and len(rows) == 2 * len(benchmark_report.SELECT_LABEL)
    for seed in (0, 1):
        mine = [r for r in rows if r["seed"] == seed]
        assert {r["val_seed"] for r in mine} == {benchmark.VAL_SEED + seed * benchmark.VAL_SEED_STRIDE}
        assert {r["input_norm"] for r in mine} == {"auto"}  # the setting; the choice is recorded beside it
        chosen = mine[0]["input_norm_chosen"]
        errors = mine[0]["input_norm_heldout_mse"]
        assert chosen == min(errors, key=errors.get) and set(errors) == set(utils.AUTO_INPUT_NORMS)
    # --val-rounds 2: one race per cell; a second round plays each seed's next validation episode
    (variant,) = [r for r in rows if r["method"] == "mcnn_interp_rollout" and r["seed"] == 0]
    race = variant["validation_race"]
    assert race["rounds"] in (1, 2) and set(race["episodes"]) == set(variant["pooled_validation"])
    second = [c for c, n in race["episodes"].items() if n == 2 * 2]  # 2 seeds x 2 rounds
    assert set(second) == {c for c in race["episodes"] if c not in race["dropped"]} or race["rounds"] == 1
    (first,) = [r for r in rows if r["method"] == "mcnn_interp_rollout1" and r["seed"] == 0]
    pooled = race["first_round"]  # the choice the first round alone makes, scored beside the raced one
    cands = list(pooled)
    assert utils.candidate_key(first["chosen"]["k"], first["chosen"]["lamda"]) == max(
        cands, key=lambda c: (pooled[c], -cands.index(c)))
    if first["chosen"] == variant["chosen"]:
        assert first["normalized_per_episode"] == variant["normalized_per_episode"]
    # the report keeps raced rows apart (by their job's key: rows written before "val_rounds" joined them too)
    assert {benchmark_report._val_rounds(r) for r in rows} == {2}
    assert benchmark_report._val_rounds({**variant, "val_rounds": None}) == 2
    assert benchmark_report._val_rounds({"job_key": json.dumps({"grid": "select"})}) == 1
    report = benchmark_report._select_section(rows, {})
    assert "the rollout choice raced over up to 2 rounds" in report[0] and "--val-rounds 2" in report[2]
    assert any(line.startswith("- The race against its first round alone") for line in report)
    firsts = [benchmark.VAL_SEED + s * benchmark.VAL_SEED_STRIDE for s in (0, 1)]
    validation = {s for s in seen if s >= benchmark.VAL_SEED}
    assert validation == set(firsts) | ({f + 1 for f in firsts} if race["rounds"] == 2 else set())
    assert set(seen) - validation == {benchmark.EVAL_SEED}  # the eval seeds only for the rows' scores


def test_select_jobs_race_only_when_asked_and_refuse_rounds_that_overlap_or_do_not_apply():
    parse = benchmark.build_parser().parse_args
    cell = ["--grid", "select", "--tasks", "door-human", "--val-episodes", "10"]
    plain, raced = benchmark._jobs(parse(cell))[0], benchmark._jobs(parse([*cell, "--val-rounds", "3"]))[0]
    assert "val_rounds" not in plain["key"] and '"val_rounds": 3' in raced["key"]  # the default's keys stay as they were
    assert benchmark._select_cfg(raced)["select"]["val_rounds"] == 3
    assert benchmark._select_cfg(plain)["select"]["val_rounds"] == 1
    with pytest.raises(SystemExit, match=r"--val-episodes 10 x --val-rounds 101 > 1000"):
        benchmark._jobs(parse([*cell, "--val-rounds", "101"]))
    with pytest.raises(SystemExit, match="--val-rounds 0: pass 1"):
        benchmark._jobs(parse([*cell, "--val-rounds", "0"]))
    with pytest.raises(SystemExit, match="--val-rounds 2 is a setting of the select and backbones grids .* not of --grid norms"):
        benchmark._jobs(parse(["--grid", "norms", "--val-rounds", "2"]))
    # the backbones grid: only the variants race (their keys say so); the backbones' own rows keep their keys
    bb = ["--grid", "backbones", "--tasks", "pen-expert", "--num-episodes", "10", "--seeds", "0",
          "--methods", "diffusion_bc", "diffusion_bc_interp"]
    plain = {j["method"]: j for j in benchmark._jobs(parse(bb))}
    raced = {j["method"]: j for j in benchmark._jobs(parse([*bb, "--val-rounds", "3"]))}
    assert raced["diffusion_bc"]["key"] == plain["diffusion_bc"]["key"]
    assert raced["diffusion_bc_interp"]["overrides"] == {**plain["diffusion_bc_interp"]["overrides"],
                                                         "select.val_rounds": 3}
    assert benchmark._backbone_cfg(raced["diffusion_bc_interp"])["select"]["val_rounds"] == 3


def test_select_cell_with_the_auto_criterion_decides_once_per_cell(datasets_path, monkeypatch):
    """--holdout-criterion auto: the key carries it (the default's keys stay as they were), every seed's fold models
    are pooled into one decision per cell, and the holdout rows record it; no validation or eval seed is read for
    the holdout choice (the rollout rows read their own validation seeds)."""
    parse = benchmark.build_parser().parse_args
    cell = ["--grid", "select", "--tasks", "door-human", "--seeds", "0", "1", "--steps", "20",
            "--select-interval", "10", "--val-episodes", "1"]
    plain = benchmark._jobs(parse(cell))[0]
    job = benchmark._jobs(parse([*cell, "--holdout-criterion", "auto"]))[0]
    assert "criterion" not in plain["key"] and '"select.criterion": "auto"' in job["key"]
    job["episodes"] = 1
    job["overrides"].update({"select.model_steps": 20, "select.closed_loop_max_episodes": 1})
    rows = benchmark.run_select_cell(job)
    held = [r for r in rows if r["method"] == "mcnn_interp_holdout"]
    assert len(held) == 2 and {r["holdout_criterion"] for r in rows} == {"auto"}
    errors = held[0]["model_one_step_error"]
    assert len(errors) == 2 * 3 and all(e > 0 for e in errors)  # 2 seeds x 3 folds
    used = {r["holdout_criterion_used"] for r in rows}
    assert used == {"closed_loop" if sum(errors) / len(errors) < 0.5 else "action_error"}
    report = benchmark_report._select_section(rows, {})
    assert "holdout criterion `auto`" in report[0] and "--holdout-criterion auto" in report[2]


def _online_record(row, actor, loss, seed, scores, final, budget_extra=None):
    budget = {"task": "door-expert", "num_episodes": 5, "num_steps": None, "seed": seed, "offline_steps": 2000,
              "frames": 10000, "utd": 0.25, "eval_interval": 2000, "eval_episodes": 10, "offline_objective": "bc",
              "network_input_norm": "none", **(budget_extra or {})}
    curve = [{"frames": 2000 * i, "grad_steps": 2000 + 500 * i, "normalized_mean": v, "success_rate": 0.5,
              "wall_seconds": 60.0 * (i + 1)} for i, v in enumerate(scores)]
    return {"row": row, "budget": budget, "actor": actor, "loss": loss, "final_normalized": final,
            "final_success": 0.5, "counters": {}, "curve": curve}


def test_online_section_pools_the_training_seeds(tmp_path):
    """One table per budget with the seeds pooled (mean, SE, per-seed values), the dip and the MCNN/MLP target;
    rows cached before the budget gained its offline_objective / network_input_norm keys stay apart, labelled."""
    cache = tmp_path / "grid.jsonl"
    recs = [
        _online_record("mcnn_td3bc", "mcnn", "td3bc", 0, [100.0, 90.0, 95.0], 96.0),
        _online_record("mcnn_td3bc", "mcnn", "td3bc", 1, [102.0, 98.0, 99.0], 100.0),
        _online_record("mlp_td3bc", "mlp", "td3bc", 0, [101.0, 60.0, 70.0], 72.0),
        _online_record("mlp_td3bc", "mlp", "td3bc", 1, [99.0, 50.0, 80.0], 84.0),
    ]
    old = _online_record("mcnn_td3bc", "mcnn", "td3bc", 0, [0.5, 0.6], 0.5)
    for key in ("offline_objective", "network_input_norm"):
        del old["budget"][key]
    cache.write_text("\n".join(json.dumps(r) for r in [*recs, old]) + "\n")
    text = "\n".join(benchmark_report._online_section(cache))
    # the dip is the lowest score within max(20% of 10000, 2000) = the evaluation at 2000 steps
    assert "| mcnn_td3bc | mcnn | td3bc | 2 | 101.0 +- 1.0 (100.0, 102.0) | 94.0 +- 4.0 (90.0, 98.0) | " \
           "98.0 +- 2.0 (96.0, 100.0) | -7.0 +- 3.0 (-10.0, -4.0) |" in text
    assert "td3bc: MCNN 98.00 vs MLP 78.00 (above)" in text
    assert "mcnn_td3bc -7.0" in text
    assert text.count("Budget: ") == 2 and '"offline_objective": "loss"' in text  # the old row, labelled
    assert "training seeds [0, 1]" in text


def test_online_dip_is_counted_from_the_end_of_the_actor_warmup(tmp_path):
    """With ``actor_warmup`` the actor is frozen at first, so the dip window (20% of the online steps, at least one
    evaluation interval) starts where the warm-up ends; the targets line names the warm-up."""
    cache = tmp_path / "grid.jsonl"
    warm = [_online_record(row, actor, "td3bc", 0, [100.0, 100.0, 100.0, 0.7, 0.5, 0.5], 0.5,
                           {"actor_warmup": 4000}) for row, actor in (("mcnn_td3bc", "mcnn"), ("mlp_td3bc", "mlp"))]
    plain = _online_record("mcnn_td3bc", "mcnn", "td3bc", 0, [100.0, 0.6, 0.5], 0.5)
    cache.write_text("\n".join(json.dumps(r) for r in [*warm, plain]) + "\n")
    import online_grid

    assert online_grid.summarize_row(warm[0])["dip"] == 0.7  # the evaluation at 6000 = 4000 + 2000 steps
    assert online_grid.summarize_row(plain)["dip"] == 0.6
    text = "\n".join(benchmark_report._online_section(cache))
    assert "| mcnn_td3bc | mcnn | td3bc | 1 | 100.0 | 0.7 | 0.5 | -99.3 |" in text
    assert "(10000 online steps, offline objective bc, actor warm-up 4000, 1 seed)" in text
    assert "td3bc: MCNN 0.50 vs MLP 0.50 (tied to 2 decimals)" in text  # equal finals are not "above"
    assert "(10000 online steps, offline objective bc, 1 seed)" in text


def test_online_section_shows_the_memory_weight_and_the_chosen_memory_term(tmp_path):
    cache = tmp_path / "grid.jsonl"
    rec = _online_record("mcnn_interp_holdout_td3bc", "mcnn", "td3bc", 0, [94.0, 0.6, 0.9], 0.9)
    for point, w in zip(rec["curve"], [0.47, 0.08, 0.02], strict=True):
        point["w_eval_mean"] = w
    rec["memory_selection"] = {"k": 10, "lamda": 0.3}
    mlp = _online_record("mlp_td3bc", "mlp", "td3bc", 0, [100.0, 0.5, 0.5], 0.5)
    cache.write_text("\n".join(json.dumps(r) for r in [rec, mlp]) + "\n")
    text = "\n".join(benchmark_report._online_section(cache))
    assert "| 0.47 / 0.02 (k, lambda: 10, 0.3) |" in text
    assert "| mlp_td3bc | mlp | td3bc | 1 |" in text and "| 0.50 / 0.50 | - |" in text  # no memories: no weight


def test_online_grid_budget_carries_a_non_default_td3bc_alpha_only():
    import argparse

    import online_grid

    args = argparse.Namespace(task="door-expert", num_episodes=5, num_steps=None, seed=0, offline_steps=2000,
                              offline_objective="bc", network_input_norm="none", frames=10000, utd=0.25,
                              eval_interval=2000, eval_episodes=10, run_root="runs", td3bc_alpha=2.5,
                              actor_warmup=0, iql_temperature=3.0, actor_lr=None, trust_region=None)
    default = online_grid.budget(args)
    assert "td3bc_alpha" not in default and "actor_warmup" not in default  # earlier rows keep their keys
    cfg = online_grid.row_config("mlp_td3bc", args)
    assert cfg["online"]["actor_warmup"] == 0 and "warmup" not in cfg["run_dir"]
    args.actor_warmup = 4000
    assert online_grid.budget(args) == {**default, "actor_warmup": 4000}
    cfg = online_grid.row_config("mlp_td3bc", args)
    assert cfg["online"]["actor_warmup"] == 4000 and cfg["run_dir"].endswith("-warmup4000/mlp_td3bc-seed0")
    args.actor_warmup = 0
    assert "iql_temperature" not in default and cfg["optim"]["iql_temperature"] == 3.0
    args.iql_temperature = 0.5
    assert online_grid.budget(args) == {**default, "iql_temperature": 0.5}
    cfg = online_grid.row_config("mcnn_iql", args)
    assert cfg["optim"]["iql_temperature"] == 0.5 and cfg["run_dir"].endswith("-beta0.5/mcnn_iql-seed0")
    args.iql_temperature = 3.0
    cfg = online_grid.row_config("mlp_td3bc", args)
    assert cfg["optim"]["td3bc_alpha"] == 2.5 and "alpha" not in cfg["run_dir"]
    args.td3bc_alpha = 0.1
    assert online_grid.budget(args) == {**default, "td3bc_alpha": 0.1}
    cfg = online_grid.row_config("mlp_td3bc", args)
    assert cfg["optim"]["td3bc_alpha"] == 0.1 and "-alpha0.1" in cfg["run_dir"]
    held = online_grid.row_config("mcnn_interp_holdout_td3bc", args)
    assert held["offline"]["clone"] == "network" and held["memory"]["select"] == "holdout"
    assert held["offline"]["objective"] == "bc" and held["offline"]["steps"] == 2000
    args.td3bc_alpha = 2.5
    assert "actor_lr" not in default and online_grid.row_config("mlp_td3bc", args)["online"]["actor_lr"] is None
    args.actor_lr = 3e-7
    assert online_grid.budget(args) == {**default, "actor_lr": 3e-7}
    cfg = online_grid.row_config("mlp_td3bc", args)
    assert cfg["online"]["actor_lr"] == 3e-7 and cfg["run_dir"].endswith("-alr3e-07/mlp_td3bc-seed0")
    args.actor_lr = None
    assert "trust_region" not in default and online_grid.row_config("mlp_td3bc", args)["online"]["trust_region"] is None
    args.trust_region = 0.01
    assert online_grid.budget(args) == {**default, "trust_region": 0.01}
    cfg = online_grid.row_config("mcnn_td3bc", args)
    assert cfg["online"]["trust_region"] == 0.01 and cfg["run_dir"].endswith("-tr0.01/mcnn_td3bc-seed0")


def test_online_grid_pooled_plot_takes_every_seed_of_the_budget_and_no_other(tmp_path, monkeypatch):
    """``--report --pool-seeds``: one line per row over the seeds of the budget (mean +- s.e.), rows of another
    budget (here a trust region) left out; a budget with no rows is an error naming it."""
    import argparse

    import online_grid

    cache = tmp_path / "grid.jsonl"
    recs = [_online_record("mlp_td3bc", "mlp", "td3bc", s, [100.0, 10.0 * s, 5.0], 5.0) for s in range(3)]
    recs.append(_online_record("mlp_td3bc", "mlp", "td3bc", 0, [100.0, 99.0, 98.0], 98.0, {"trust_region": 0.01}))
    cache.write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    args = argparse.Namespace(task="door-expert", num_episodes=5, num_steps=None, seed=7, offline_steps=2000,
                              offline_objective="bc", network_input_norm="none", frames=10000, utd=0.25,
                              eval_interval=2000, eval_episodes=10, td3bc_alpha=2.5, actor_warmup=0,
                              iql_temperature=3.0, actor_lr=None, trust_region=None, cache=str(cache),
                              out=str(tmp_path / "pooled.png"), pool_seeds=True, rows=["mlp_td3bc"])
    drawn = {}
    monkeypatch.setattr(online_grid, "plot_pooled", lambda records, b, out: drawn.update(records=records, out=out))
    text = online_grid.report(args)
    assert text == "3 records: mlp_td3bc s0, mlp_td3bc s1, mlp_td3bc s2"
    assert [r["budget"]["seed"] for r in drawn["records"]] == [0, 1, 2] and drawn["out"] == args.out
    monkeypatch.undo()
    online_grid.report(args)  # the real plot
    assert (tmp_path / "pooled.png").stat().st_size > 10_000
    args.trust_region = 0.5
    with pytest.raises(SystemExit, match="no rows of this budget"):
        online_grid.report(args)


def test_backbones_report_has_one_section_per_normalization(tmp_path):
    """The committed backbone caches hold isotropic rows and reruns at the default (none): two sections, the
    default first, each with only its own trained rows, plus the rows that read no normalization (1-NN, TorchRL's
    DiffusionActor on the raw observation) in the cells that have trained rows of that normalization."""
    out = tmp_path / "results.md"
    benchmark.main(["--report-only", "--out", str(out)])
    text = out.read_text()
    every = [line for line in text.splitlines() if line.startswith("## Backbones")]
    heads = [line for line in every if "(BeT: " not in line]  # the tables of other BeT bin settings: own test
    assert heads == ["## Backbones (diffusion and behaviour transformers)",
                     "## Backbones (diffusion and behaviour transformers) (network input isotropic, not the recipe's "
                     "default)"]
    default = text.split(heads[0] + "\n", 1)[1].split(every[every.index(heads[0]) + 1], 1)[0]
    assert "network input `none`" in default and "`isotropic`" not in default.split("\n- Eval", 1)[0]
    bb = [json.loads(line) for p in sorted((ROOT / "benchmarks" / "results").glob("backbones*.jsonl"))
          for line in p.read_text().splitlines()]
    none_cells = {" | ".join(benchmark._cell_name(r["cell"])) for r in bb if r.get("input_norm") == "none"}
    raw_cells = {" | ".join(benchmark._cell_name(r["cell"])) for r in bb if r["method"] == "torchrl_diffusion"}
    rows = [line for line in default.splitlines() if line.startswith("| ") and "main grid" not in line][2:]
    assert rows and {" | ".join(line.split(" | ")[:2])[2:] for line in rows} == none_cells
    torchrl = {" | ".join(line.split(" | ")[:2])[2:] for line in rows if "TorchRL DiffusionActor" in line}
    assert torchrl == none_cells & raw_cells
    # MLP-BC reading the same input (`none`) as the section's backbones, beside the main grid's z-scored rows
    mlp = [line for line in rows if "MLP-BC (input none, last step" in line]
    assert any(line.startswith("| door-expert | 10 demos") for line in mlp)
    assert not [line for line in rows if "MLP-BC (input isotropic" in line]


def test_torchrl_diffusion_jobs_are_not_keyed_by_the_input_normalization():
    """TorchRL's DiffusionActor reads the raw observation: a rerun at another normalization reuses its rows."""
    parse = benchmark.build_parser().parse_args
    cell = ["--grid", "backbones", "--tasks", "door-expert", "--num-episodes", "10", "--methods", "torchrl_diffusion",
            "diffusion_bc", "--seeds", "0"]
    keys = {norm: {j["method"]: j["key"] for j in benchmark._jobs(parse([*cell, "--input-norm", norm]))}
            for norm in ("none", "isotropic", "zscore")}
    assert len({k["torchrl_diffusion"] for k in keys.values()}) == 1 and '"input_norm"' not in keys["none"]["torchrl_diffusion"]
    assert len({k["diffusion_bc"] for k in keys.values()}) == 3


def test_bet_batch_flag_reaches_the_recipe_config_and_the_key():
    parse = benchmark.build_parser().parse_args
    cell = ["--grid", "backbones", "--tasks", "door-expert", "--num-episodes", "10", "--methods", "bet",
            "diffusion_bc", "--seeds", "0", "--bet-trunk", "small"]
    plain = benchmark._jobs(parse(cell))
    small = benchmark._jobs(parse([*cell, "--bet-batch", "64"]))
    bet, diff = (next(j for j in small if j["method"] == m) for m in ("bet", "diffusion_bc"))
    assert bet["overrides"]["optim.batch_size"] == 64 and "optim.batch_size" not in diff["overrides"]
    assert benchmark._backbone_cfg(bet)["optim"]["batch_size"] == 64
    assert benchmark._backbone_cfg(diff)["optim"]["batch_size"] == 256
    plain_bet = next(j for j in plain if j["method"] == "bet")
    assert plain_bet["key"] != bet["key"] and "optim.batch_size" not in plain_bet["overrides"]
    with pytest.raises(ValueError, match="--bet-batch"):
        benchmark._jobs(parse([*cell, "--bet-batch", "0"]))


def test_bet_interp_is_folded_into_the_bet_job_of_the_same_seed():
    parse = benchmark.build_parser().parse_args
    cell = ["--grid", "backbones", "--tasks", "door-expert", "--num-episodes", "10", "--methods", "bet", "bet_interp",
            "mcnn_bet", "--seeds", "0", "1", "--bet-trunk", "small"]
    jobs = benchmark._jobs(parse(cell))
    todo = benchmark._share_variant_training(list(jobs))
    assert sorted(j["method"] for j in todo) == ["bet", "bet", "mcnn_bet", "mcnn_bet"]
    by_seed = {j["seed"]: j for j in todo if j["method"] == "bet"}
    interp = {j["seed"]: j["key"] for j in jobs if j["method"] == "bet_interp"}
    assert {s: j["variant_key"] for s, j in by_seed.items()} == interp  # each bet scores its own seed's variant
    # a bet already cached: its bet_interp runs on its own
    alone = benchmark._share_variant_training([j for j in jobs if not (j["method"] == "bet" and j["seed"] == 0)])
    assert [j["seed"] for j in alone if j["method"] == "bet_interp"] == [0]
    assert "variant_key" not in next(j for j in alone if j["method"] == "bet_interp")


def test_diffusion_variants_are_folded_into_their_baselines_jobs():
    parse = benchmark.build_parser().parse_args
    jobs = benchmark._jobs(parse(["--grid", "backbones", "--tasks", "pen-expert", "--num-episodes", "10", "--methods",
                                  "diffusion_bc", "diffusion_bc_interp", "torchrl_diffusion", "torchrl_diffusion_interp",
                                  "diffusion_interp", "--seeds", "0"]))
    todo = benchmark._share_variant_training(list(jobs))
    assert sorted(j["method"] for j in todo) == ["diffusion_bc", "diffusion_interp", "torchrl_diffusion"]
    by = {j["method"]: j for j in todo}
    variant = {j["method"]: j["key"] for j in jobs}
    assert by["diffusion_bc"]["variant_key"] == variant["diffusion_bc_interp"]
    assert by["diffusion_bc"]["variant_method"] == "diffusion_bc_interp"
    assert by["torchrl_diffusion"]["variant_method"] == "torchrl_diffusion_interp"
    assert "variant_key" not in by["diffusion_interp"]  # it trains an MCNN+Diffusion actor: its own job
    # TorchRL's actor reads the raw observation whatever the setting: neither its row nor its variant's is keyed by one
    assert json.loads(variant["torchrl_diffusion_interp"]).get("input_norm") is None


def test_backbone_variants_take_k_candidates_from_the_command_line():
    parse = benchmark.build_parser().parse_args
    base = ["--grid", "backbones", "--tasks", "pen-expert", "--num-episodes", "10", "--methods", "diffusion_bc",
            "diffusion_bc_interp", "bet_interp", "--seeds", "0"]
    plain = {j["method"]: j for j in benchmark._jobs(parse(base))}
    assert all("interp.ks" not in j["overrides"] for j in plain.values())  # k = 1: the keys of the rows measured
    assert benchmark._backbone_cfg(plain["diffusion_bc_interp"])["interp"]["ks"] == [1]
    knn = {j["method"]: j for j in benchmark._jobs(parse([*base, "--backbone-ks", "1", "10"]))}
    assert knn["diffusion_bc_interp"]["overrides"]["interp.ks"] == [1, 10] and "interp.ks" in knn["bet_interp"]["overrides"]
    assert "interp.ks" not in knn["diffusion_bc"]["overrides"]  # the baseline has no variant to choose
    assert benchmark._backbone_cfg(knn["diffusion_bc_interp"])["interp"]["ks"] == [1, 10]
    assert knn["diffusion_bc_interp"]["key"] != plain["diffusion_bc_interp"]["key"]
    with pytest.raises(ValueError, match="--backbone-ks"):
        benchmark._jobs(parse([*base, "--backbone-ks", "0"]))
    row = {"lamda": 0.3, "k": 10, "best_lamda": 1e9, "best_k": 1}
    assert benchmark_report._fmt_choice(row, "lamda", "k") == "k=10 0.3" and benchmark_report._fmt_choice(row, "best_lamda", "best_k") == "1e9"


@pytest.mark.slow
def test_a_shared_bet_job_gives_the_rows_of_two_separate_jobs(datasets_path):
    parse = benchmark.build_parser().parse_args
    args = parse(["--grid", "backbones", "--tasks", "door-human", "--num-episodes", "3", "--methods", "bet",
                  "bet_interp", "--seeds", "0", "--bet-steps", "16", "--adroit-episodes", "1", "--val-episodes", "1",
                  "--snapshots", "2", "--bet-batch", "16"])
    jobs = benchmark._jobs(args)
    for j in jobs:  # a tiny trunk, 3 window tokens, 8 bins
        j["overrides"].update({"backbone.n_layer": 1, "backbone.n_head": 2, "backbone.n_embd": 16,
                               "backbone.window": 3, "backbone.num_bins": 8, "backbone.kmeans_iters": 5})
    bet, interp = (next(j for j in jobs if j["method"] == m) for m in ("bet", "bet_interp"))
    separate = benchmark.run_backbone_job(dict(interp))[0]
    (shared_job,) = benchmark._share_variant_training([dict(bet), dict(interp)])
    shared = benchmark.run_backbone_job(shared_job)
    assert [r["method"] for r in shared] == ["bet", "bet_interp"] and shared[1]["key"] == interp["key"]
    # every backbone row records how its evaluations searched the memories (the report's leave-one-out note reads it)
    assert all(r["eval_search_options"] == separate["eval_search_options"] and "eval_search" in r for r in shared)
    for k in ("normalized_per_episode", "lamda", "best_step", "best_lamda", "validation", "validation_variant"):
        assert shared[1][k] == separate[k], k
    assert shared[1]["best"]["normalized_per_episode"] == separate["best"]["normalized_per_episode"]
    # a job whose actor saves extra state (the MCNN+BeT blend's k) runs through the same path
    mcnn = dict(bet, method="mcnn_bet", key=bet["key"].replace('"bet"', '"mcnn_bet"'))
    (row,) = benchmark.run_backbone_job(mcnn)
    assert row["method"] == "mcnn_bet" and math.isfinite(row["normalized_mean"])


@pytest.mark.slow
def test_a_shared_diffusion_job_gives_the_variant_row_of_a_separate_job(datasets_path):
    parse = benchmark.build_parser().parse_args
    args = parse(["--grid", "backbones", "--tasks", "door-human", "--num-episodes", "3", "--methods", "diffusion_bc",
                  "diffusion_bc_interp", "--seeds", "0", "--diffusion-steps", "16", "--adroit-episodes", "1",
                  "--val-episodes", "1", "--snapshots", "2"])
    jobs = benchmark._jobs(args)
    base, interp = (next(j for j in jobs if j["method"] == m) for m in ("diffusion_bc", "diffusion_bc_interp"))
    separate = benchmark.run_backbone_job(dict(interp))[0]
    (shared_job,) = benchmark._share_variant_training([dict(base), dict(interp)])
    shared = benchmark.run_backbone_job(shared_job)
    assert [r["method"] for r in shared] == ["diffusion_bc", "diffusion_bc_interp"] and shared[1]["key"] == interp["key"]
    for k in ("normalized_per_episode", "lamda", "k", "best_step", "best_lamda", "validation", "validation_variant"):
        assert shared[1][k] == separate[k], k
    assert 0.0 <= shared[1]["w_eval_mean"] <= 1.0


def test_select_report_names_the_cells_searched_with_the_leave_one_out_index():
    """Variant rows of 100k memories or more cached before the search recorded its warm-up are named; newer rows,
    smaller cells and the baselines are not."""
    def cell(**c):
        return json.dumps(c, sort_keys=True)

    old = {"n_train": 100_000}
    new = {"n_train": 1_000_000, "eval_search": "auto", "eval_search_options": {"warmup_queries": 1000}}
    entries = [
        (cell(task="pointmaze-umaze", num_steps=100_000), "mcnn_interp_rollout", [old, old]),
        (cell(task="pointmaze-umaze", num_steps=100_000), "nn1", [old]),
        (cell(task="pointmaze-medium", num_steps=1_000_000), "mcnn_interp_holdout", [new]),
        (cell(task="pointmaze-medium", num_steps=10_000), "mcnn_interp_rollout", [{"n_train": 10_000}]),
        (cell(task="door-expert", num_episodes=10), "mcnn_interp_rollout", [{"n_train": 2000}]),
    ]
    lines = benchmark_report._loo_search_note(entries)
    assert len(lines) == 2 and "pointmaze-umaze 100k steps" in lines[1]
    assert "pointmaze-medium" not in lines[1] and "door-expert" not in lines[1]
    assert benchmark_report._loo_search_note(entries[1:]) == []
    # a backbone's variant is named too
    backbone = [(cell(task="pointmaze-medium", num_steps=100_000), "diffusion_interp", [old])]
    assert "pointmaze-medium 100k steps" in benchmark_report._loo_search_note(backbone)[1]


def test_variant_1m_section_lists_every_run_of_the_benchmark(tmp_path):
    def run(exact_s, auto_s, **auto):
        return {"task": "pointmaze-umaze", "num_steps": 1_000_000, "memories": 1_000_000, "command": "python x",
                "load_average_1m_at_start": 2.0, "load_average_1m_at_end": 3.0, "cpu_count": 2, "train_seconds": 50.0,
                "val_episodes_per_lambda": 20, "episodes": 50,
                "runs": {"exact": {"seconds": exact_s, "job_seconds": exact_s + 50, "chosen_lambda": 1.0, "score": 52.1,
                                   "success_rate": 1.0, "searched_with": "exact"},
                         "auto": {"seconds": auto_s, "job_seconds": auto_s + 50, "chosen_lambda": 1.0, "score": 51.9,
                                  "success_rate": 1.0, "searched_with": "faiss", "speedup_vs_exact": exact_s / auto_s,
                                  **auto}}}

    (tmp_path / "variant_1m.json").write_text(json.dumps(
        run(400.0, 200.0, search_options={"warmup_queries": 1000, "target_recall": 0.999}, effort=16)))
    (tmp_path / "variant_1m_loo.json").write_text(json.dumps(run(756.0, 328.0)))
    lines = benchmark_report._variant_1m_section(tmp_path / "variant_1m.json", [])
    text = "\n".join(lines)
    assert "| exact | 400 | 450 | 1 | 52.1 | 100% |" in text and "| auto (faiss) | 200 | 250 | 1 | 51.9 | 100% |" in text
    assert "faiss tuned on its first 1000 lookups (nprobe 16)" in text and "**2.0x**" in text
    assert "`variant_1m_loo.json`), `auto` (faiss tuned leave-one-out): 328 s against 756 s exact (2.3x)" in text
    assert "compare the two searches within one run" in text


def test_bet_bins_flag_reaches_the_key_and_another_k_gets_its_own_table():
    parse = benchmark.build_parser().parse_args
    cell = ["--grid", "backbones", "--tasks", "door-expert", "--num-episodes", "10", "--methods", "bet", "--seeds", "0"]
    official, k64, k8 = (benchmark._jobs(parse([*cell, *extra]))[0] for extra in ([], ["--bet-bins", "64"],
                                                                                  ["--bet-bins", "8"]))
    assert official["key"] == k64["key"] and k8["overrides"]["backbone.num_bins"] == 8 and k8["key"] != official["key"]
    assert benchmark._backbone_cfg(k8)["backbone"]["num_bins"] == 8
    with pytest.raises(ValueError, match="--bet-bins must be >= 1"):
        benchmark._jobs(parse([*cell, "--bet-bins", "0"]))
    rows = [json.loads(line) for line in (ROOT / "benchmarks" / "results" / "backbones_none_door10_rest.jsonl")
            .read_text().splitlines() if '"method": "bet"' in line]
    both = rows + [{**r, "overrides": {**r["overrides"], "backbone.num_bins": 8, "backbone.sampling": "argmax"}}
                   for r in rows]
    heads = [line for line in benchmark_report._backbone_sections(both, [], {}) if line.startswith("## Backbones")]
    assert heads[1].endswith("(BeT: the bin by argmax, not the official multinomial draw; K = 8 bins, not the "
                             "official 64)") and len(heads) == 2
    assert benchmark_report.bet_variant(rows[0]) == ("sample", 64) and benchmark_report.bet_variant({"method": "nn1"}) is None


def test_bet_sampling_flag_reaches_the_key_and_argmax_rows_get_their_own_table():
    """``--bet-sampling argmax``: a new key (the official draw's rows stay cached under theirs), the recipe setting,
    and in the report a table of their own, never pooled with the sampled BeT rows of the same cell."""
    parse = benchmark.build_parser().parse_args
    cell = ["--grid", "backbones", "--tasks", "door-expert", "--num-episodes", "10", "--methods", "bet", "mcnn_bet",
            "diffusion_bc", "--seeds", "0", "--bet-trunk", "small"]
    plain = {j["method"]: j for j in benchmark._jobs(parse(cell))}
    arg = {j["method"]: j for j in benchmark._jobs(parse([*cell, "--bet-sampling", "argmax"]))}
    assert "backbone.sampling" not in plain["bet"]["overrides"] and plain["diffusion_bc"]["key"] == arg["diffusion_bc"]["key"]
    assert arg["bet"]["overrides"]["backbone.sampling"] == "argmax" and arg["bet"]["key"] != plain["bet"]["key"]
    assert benchmark._backbone_cfg(arg["mcnn_bet"])["backbone"]["sampling"] == "argmax"
    assert benchmark._backbone_cfg(plain["bet"])["backbone"]["sampling"] == "sample"
    assert "backbone.sampling" not in arg["diffusion_bc"]["overrides"]

    rows = [json.loads(line) for line in (ROOT / "benchmarks" / "results" / "backbones_none_door10_rest.jsonl")
            .read_text().splitlines()]
    sampled = [r for r in rows if r["method"] in ("bet", "mcnn_bet")]
    nn1 = [r for p in sorted((ROOT / "benchmarks" / "results").glob("backbones*.jsonl"))
           for r in map(json.loads, p.read_text().splitlines()) if r["method"] == "nn1" and r["cell"] == sampled[0]["cell"]]
    assert nn1
    argmax = [{**r, "overrides": {**r["overrides"], "backbone.sampling": "argmax"}, "key": r["key"] + "-argmax",
               "normalized_per_episode": [x + 50.0 for x in r["normalized_per_episode"]],
               "normalized_mean": r["normalized_mean"] + 50.0}
              for r in sampled]
    lines = benchmark_report._backbone_sections(sampled + argmax + nn1, [], {})
    text = "\n".join(lines)
    heads = [line for line in lines if line.startswith("## Backbones")]
    assert heads == ["## Backbones (diffusion and behaviour transformers)",
                     "## Backbones (diffusion and behaviour transformers) (BeT: the bin by argmax, not the official "
                     "multinomial draw)"]
    first, second = text.split(heads[1])
    mean = lambda rs, m: benchmark_report._fmt(benchmark_report._stats([r for r in rs if r["method"] == m])["mean"])  # noqa: E731
    bet_row = lambda part: next(line for line in part.splitlines() if line.startswith("| door-expert | 10 demos | BeT ("))  # noqa: E731
    assert f"| {mean(sampled, 'bet')} ±" in bet_row(first) and f"| {mean(argmax, 'bet')} ±" in bet_row(second)
    # the argmax table holds BeT rows, 1-NN and the MLP rows only, and checks only the BeT targets
    labels = {line.split(" | ")[2] for line in second.splitlines() if line.startswith("| door-expert")}
    assert {"1-NN", "BeT (4x4x72)", "MCNN+BeT (4x4x72)"} <= labels and not [x for x in labels if "Diffusion" in x]
    targets = second.split("### Targets", 1)[1]
    assert "MCNN+BeT - BeT" in targets and "Diffusion" not in targets, targets


def test_bet_bins_scores_both_bin_choices_on_the_validation_seeds(datasets_path, tmp_path):
    """benchmarks/bet_bins.py: a row per scored step, each with both bin choices on the validation seeds; with one
    bin there is nothing to classify (loss_bin 0) and the draw and the argmax are the same action."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bet_bins

    out = tmp_path / "bins.json"
    rec = bet_bins.main(["--task", "door-human", "--demos", "3", "--steps", "4", "--every", "2", "--window", "2",
                         "--bins", "1", "--batch", "16", "--val-episodes", "1", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(rec))
    assert [r["step"] for r in rec["rows"]] == [2, 4] and rec["val_seeds"] == f"{benchmark.VAL_SEED}..{benchmark.VAL_SEED}"
    for row in rec["rows"]:
        assert row["loss_bin"] == 0.0 and row["loss_offset"] > 0 and row["sample"] == row["argmax"]
        assert math.isfinite(row["sample"])


def test_rerun_section_compares_each_later_1nn_row_with_the_main_grid_episode_by_episode():
    cell = {"task": "door-expert", "num_episodes": 10}
    main = [{"method": "nn1", "cell": cell, "normalized_per_episode": [100.0, 50.0, 0.0, 10.0]},
            {"method": "mlp_bc", "cell": cell, "normalized_per_episode": [1.0] * 4}]
    later = {"method": "nn1", "cell": cell, "normalized_per_episode": [100.0, 50.0004, 30.0], "rerun_date": "2026-12-21"}
    lines = benchmark_report._rerun_section(main, [], [later])
    row = next(line for line in lines if line.startswith("| door-expert"))
    # the first 3 episodes (the shorter row): means 50.0 and 60.0, 2 of 3 within 1e-3, the largest gap 30
    assert row == "| door-expert 10 demos | rerun 2026-12-21 | 3 | 50.0 | 60.0 | 2 of 3 | 30.0 | exact / exact |"
    assert benchmark_report._rerun_section(main, [], []) == []  # nothing to compare: no section
    # a later row whose evaluation searched approximately (auto at >= 100k memories) says so; below, auto is exact
    big = {**later, "eval_search": "auto", "n_train": 100_000}
    row = next(line for line in benchmark_report._rerun_section(main, [], [big]) if line.startswith("| door-expert"))
    assert row.endswith("| exact / approximate (auto) |")
    small = {**later, "eval_search": "auto", "n_train": 2000}
    row = next(line for line in benchmark_report._rerun_section(main, [], [small]) if line.startswith("| door-expert"))
    assert row.endswith("| exact / exact |")


def test_a_backbone_row_records_how_its_evaluation_searched_the_memories(datasets_path):
    """The report names cells whose variant rows searched through the old leave-one-out index by the absence of
    ``eval_search_options``; so a backbone row made today must carry it (1-NN: the cheapest backbone-grid row)."""
    args = benchmark.build_parser().parse_args(
        ["--grid", "backbones", "--tasks", "door-human", "--num-episodes", "3", "--methods", "nn1",
         "--adroit-episodes", "1"])
    (job,) = benchmark._jobs(args)
    (row,) = benchmark.run_backbone_job(job)
    assert row["method"] == "nn1" and row["eval_search"] == "auto"
    assert row["eval_search_options"]["warmup_queries"] > 0
    assert benchmark_report._loo_search_note([(json.dumps(row["cell"], sort_keys=True), "diffusion_interp",
                                        [dict(row, n_train=100_000)])]) == []


def test_a_backbone_cell_rerun_at_more_episodes_shows_each_rows_count_and_cuts_the_mlp_rows_to_the_largest():
    """A cell whose rows were scored on 50 and on 100 eval episodes: each row says how many it holds, and the main
    grid's MLP rows (100 episodes) are cut to the cell's largest count, not its smallest."""
    cache = ROOT / "benchmarks" / "results"
    bb = [json.loads(line) for line in (cache / "backbones_none_door10.jsonl").read_text().splitlines()]
    fifty = [{**r, "episodes": 50, "normalized_per_episode": r["normalized_per_episode"][:50]}
             for r in bb if r["method"] == "diffusion_bc"]
    hundred = [{**r, "episodes": 100, "normalized_per_episode": r["normalized_per_episode"][:50] * 2}
               for r in bb if r["method"] == "mcnn_diffusion"]
    main = [r for r in map(json.loads, (cache / "grid.jsonl").read_text().splitlines())
            if r.get("grid") == "main" and r["cell"] == fifty[0]["cell"] and r["method"] == "mlp_bc"
            and r.get("input_norm") in (None, "zscore")]  # the z-scored rows (the report's first main-grid table)
    assert len(main) == 3 and all(len(r["normalized_per_episode"]) == 100 for r in main)
    lines = benchmark_report._backbones_section(fifty + hundred, main)
    row = lambda label: next(x for x in lines if x.startswith(f"| door-expert | 10 demos | {label} |")).split(" | ")  # noqa: E731
    assert row("Diffusion-BC (eps)")[4] == "50" and row("MCNN+Diffusion")[4] == "100"
    mlp = row("MLP-BC (z-scored input) (main grid)")
    want = np.mean([x for r in main for x in r["normalized_per_episode"][:100]])
    assert mlp[4] == "100" and mlp[5] == f"{benchmark_report._fmt(float(want))} ± " + mlp[5].split(" ± ")[1]
    assert benchmark_report._episodes([*fifty, hundred[0]]) == "50, 50, 50, 100"
    # the runner plans 100 Adroit episodes: the report names the rows that hold fewer, and only those
    assert "- Fewer eval episodes per seed than planned: door-expert 10 demos: diffusion_bc (100 planned)." in lines


def test_backbone_targets_compare_rows_on_the_eval_episodes_both_hold():
    """A row rerun at 100 episodes beside rows at 50: the targets use the first 50 episodes of the longer row, so
    episodes 50-99 (here made absurdly high) never enter a comparison with the shorter row."""
    cache = ROOT / "benchmarks" / "results"
    rows = [json.loads(line) for name in ("backbones_none_door10.jsonl", "backbones_none_door10_rest.jsonl")
            for line in (cache / name).read_text().splitlines()]
    cut = lambda r: {**r, "episodes": 50, "normalized_per_episode": r["normalized_per_episode"][:50],  # noqa: E731
                     "normalized_mean": float(np.mean(r["normalized_per_episode"][:50]))}
    longer = lambda r: {**r, "episodes": 100, "normalized_per_episode": r["normalized_per_episode"][:50] + [1e3] * 50,  # noqa: E731
                        "normalized_mean": float(np.mean(r["normalized_per_episode"][:50] + [1e3] * 50))}
    base = [cut(r) for r in rows if r["method"] in ("diffusion_bc", "diffusion_bc_x0", "diffusion_interp")]
    mcnn = [longer(r) for r in rows if r["method"] == "mcnn_diffusion"]
    nn1 = longer(next(r for p in sorted(cache.glob("backbones*.jsonl")) for r in map(json.loads, p.read_text().splitlines())
                      if r["method"] == "nn1" and r["cell"] == base[0]["cell"]))
    targets = "\n".join(benchmark_report._backbones_section(base + mcnn + [nn1], [])).split("### Targets", 1)[1]
    line = next(x for x in targets.splitlines() if x.startswith("- door-expert 10 demos, last: MCNN+Diffusion"))
    bc = {r["seed"]: r for r in base if r["method"] == "diffusion_bc"}
    want = [np.mean(r["normalized_per_episode"][:50]) - bc[r["seed"]]["normalized_mean"] for r in sorted(mcnn, key=lambda r: r["seed"])]
    assert all(f"seed {s}: {x:+.2f}" in line for s, x in enumerate(want)), line
    line = next(x for x in targets.splitlines() if x.startswith("- door-expert 10 demos, last: Diffusion variant"))
    first50 = benchmark_report._fmt(float(np.mean(nn1["normalized_per_episode"][:50])))
    assert f"1-NN {first50}" in line and line.endswith("(the parents on the variant's first 50 eval episodes).")


def test_a_variant_rerun_at_more_episodes_than_its_parents_is_cut_to_theirs():
    """The other way round: the variant holds 100 episodes (50-99 made absurdly high), its parents 50. The variant
    is scored on its first 50, so the comparison never sees episodes the parents lack."""
    cache = ROOT / "benchmarks" / "results"
    rows = [json.loads(line) for name in ("backbones_none_door10.jsonl", "backbones_none_door10_rest.jsonl")
            for line in (cache / name).read_text().splitlines()]
    first = lambda r: r["normalized_per_episode"][:50]  # noqa: E731
    parents = [{**r, "episodes": 50, "normalized_per_episode": first(r), "normalized_mean": float(np.mean(first(r)))}
               for r in rows if r["method"] in ("diffusion_bc", "diffusion_bc_x0")]
    variant = [{**r, "episodes": 100, "normalized_per_episode": first(r) + [1e3] * 50,
                "normalized_mean": float(np.mean(first(r) + [1e3] * 50))} for r in rows if r["method"] == "diffusion_interp"]
    targets = "\n".join(benchmark_report._backbones_section(parents + variant, [])).split("### Targets", 1)[1]
    line = next(x for x in targets.splitlines() if x.startswith("- door-expert 10 demos, last: Diffusion variant"))
    want = benchmark_report._fmt(float(np.mean([x for r in variant for x in first(r)])))
    assert line.startswith(f"- door-expert 10 demos, last: Diffusion variant (every point a memory) {want} vs")
    assert line.endswith("(every row on its first 50 eval episodes) (missing: nn1)."), line


def test_lambdas_print_as_the_docs_write_them():
    assert [benchmark_report._fmt_lambda(x) for x in (0.0, 0.3, 1.0, 10.0, 1e9, None)] == ["0", "0.3", "1", "10", "1e9", "–"]


def test_a_variant_missing_1nn_says_what_1nn_scored_on_its_validation_seeds():
    """pen-expert 10 demos: every variant chose lambda > 0 and missed 1-NN on the eval seeds. The target line adds
    what lambda 0 (1-NN) scored on the validation episodes that made the choice, read from the variant rows."""
    cache = ROOT / "benchmarks" / "results"
    rows = [r for p in sorted(cache.glob("backbones*.jsonl")) for r in map(json.loads, p.read_text().splitlines())
            if r["cell"] == {"task": "pen-expert", "num_episodes": 10}
            and (r["method"] == "nn1" or r["method"] in ("diffusion_bc", "diffusion_bc_interp") and r["input_norm"] == "none")]
    nn1 = [r for r in rows if r["method"] == "nn1"]
    rows = [r for r in rows if r["method"] != "nn1"] + nn1[:1]
    variant = [r for r in rows if r["method"] == "diffusion_bc_interp"]
    assert len(variant) == 3 and nn1
    targets = "\n".join(benchmark_report._backbones_section(rows, [])).split("### Targets", 1)[1]
    line = next(x for x in targets.splitlines() if x.startswith("- pen-expert 10 demos, last: Diffusion-BC (eps) variant"))
    val = float(np.mean([r["validation_variant"]["k=1,lamda=0"] for r in variant]))
    assert "**not met**" in line
    assert (f"lambda 0 = 1-NN scored {benchmark_report._fmt(val)} over {variant[0]['val_episodes']} episodes, against "
            f"{benchmark_report._fmt(nn1[0]['normalized_mean'])} here" in line), line
    # met targets say nothing of the sort
    door = [r for p in sorted(cache.glob("backbones*.jsonl")) for r in map(json.loads, p.read_text().splitlines())
            if r["cell"] == {"task": "door-expert", "num_episodes": 10} and r["method"] in ("nn1", "diffusion_bc_interp")]
    door_targets = "\n".join(benchmark_report._backbones_section(door, [])).split("### Targets", 1)[1]
    assert "**met**" in door_targets and "1-NN scored" not in door_targets
    assert benchmark_report._nn1_on_validation([{"val_episodes": 20}], "last") is None


def test_job_minutes_sum_the_row_shares_and_name_the_select_rows_that_overcount():
    def row(key, grid, seconds, **extra):
        return {"key": key, "grid": grid, "seconds": seconds, **extra}

    rows = [row("a", "norms", 120.0), row("s1", "select", 60.0, seconds_share=True),
            row("s2", "select", 120.0, seconds_share=True), row("old", "select", 300.0)]
    text = benchmark_report._job_minutes(rows)
    assert text.startswith("norms 2, select 8 (5 of them from rows that count their seed's earlier evals again")
    assert benchmark_report._job_minutes(rows[:3]) == "norms 2, select 3"


def test_choice_stability_redoes_the_pooled_choice_without_each_seed():
    cell = {"task": "door-expert", "num_episodes": 10}

    def row(seed, table, chosen, race=None):
        pooled = {"k=1,lamda=0": 0.0, "k=1,lamda=1": 0.0}
        return {"grid": "select", "cell": cell, "seed": seed, "method": "mcnn_interp_rollout", "chosen": chosen,
                "validation_variant": table, "pooled_validation": pooled | {"k=1,lamda=1": 1.5},
                "normalized_per_episode": [1.0], **({"validation_race": race} if race else {})}

    a, b = {"k": 1, "lamda": 1.0}, "k=1,lamda=1"
    # seed 2 alone prefers lambda 0: without seed 0 or seed 1 the choice moves to it; without seed 2 it stays
    tables = [{"k=1,lamda=0": 10.0, b: 14.0}, {"k=1,lamda=0": 10.0, b: 14.0}, {"k=1,lamda=0": 20.0, b: 10.0}]
    cells, by = benchmark_report._group([row(s, t, a) for s, t in enumerate(tables)])
    (line,) = benchmark_report._choice_stability(by, cells)
    assert "**0 of 1** cells" in line
    assert "door-expert 10 demos (k=1,lamda=1, lead 1.5: k=1,lamda=0, k=1,lamda=0, k=1,lamda=1)" in line
    # a race: candidates it dropped are not chosen again
    race = {"dropped": {"k=1,lamda=0": 0}}
    cells, by = benchmark_report._group([row(s, t, a, race) for s, t in enumerate(tables)])
    (line,) = benchmark_report._choice_stability(by, cells)
    assert "**1 of 1** cells (a raced choice" in line


SELECT_CELL = ["--grid", "select", "--tasks", "door-human", "--val-episodes", "10"]


@pytest.mark.parametrize(
    ("flag", "value", "key", "section", "default", "bad", "bad_message"),
    [("--action-horizon", "8", '"action_horizon": 8', "network", 1, "0", "--action-horizon 0: pass 1"),
     ("--ema", "0.999", '"ema": 0.999', "optim", 0.0, "1.0", "--ema 1.0: pass a decay in")],
)
def test_a_select_setting_joins_the_job_key_only_away_from_its_default(flag, value, key, section, default, bad,
                                                                       bad_message):
    """Old keys stay valid; the job's config takes the value; a bad value and another grid are refused."""
    parse = benchmark.build_parser().parse_args
    plain, other = benchmark._jobs(parse(SELECT_CELL))[0], benchmark._jobs(parse([*SELECT_CELL, flag, value]))[0]
    name = key.split('"')[1]
    assert f'"{name}"' not in plain["key"] and key in other["key"]
    assert benchmark._select_cfg(other)[section][name] == float(value)
    assert benchmark._select_cfg(plain)[section][name] == default
    with pytest.raises(SystemExit, match=bad_message):
        benchmark._jobs(parse([*SELECT_CELL, flag, bad]))
    with pytest.raises(SystemExit, match=f"{flag} {value}.* is a setting of the select grid .* not of --grid norms"):
        benchmark._jobs(parse(["--grid", "norms", flag, value]))


@pytest.mark.parametrize(("flag", "value", "reader", "at", "default"),
                         [("--action-horizon", "8", "_action_horizon", -1, 1), ("--ema", "0.999", "_ema", -2, 0.0)])
def test_the_report_keeps_the_rows_of_a_select_setting_apart(flag, value, reader, at, default):
    """A chunked or averaged row is read from its job's key, gets its own section, and its MLP-BC is never taken for
    the plain baseline's."""
    parse = benchmark.build_parser().parse_args
    plain = benchmark._jobs(parse(SELECT_CELL))[0]
    other = benchmark._jobs(parse([*SELECT_CELL, flag, value]))[0]
    read = getattr(benchmark_report, reader)
    assert read({"job_key": other["key"]}) == float(value) and read({"job_key": plain["key"]}) == default
    cell_d = {"task": "door-human", "num_episodes": None, "num_steps": None}
    base = dict(grid="select", cell=cell_d, input_norm="none", val_scheme="per_seed", seed=0, method="mlp_bc")
    rows = [dict(base, key="a", job_key=plain["key"], normalized_mean=2.0),
            dict(base, key="b", job_key=other["key"], normalized_mean=9.0)]
    groups = benchmark_report._select_groups(rows, "none")
    assert [g[at] for g, _ in groups] == [default, float(value)]
    assert [[r["key"] for r in m] for _, m in groups] == [["a"], ["b"]]
    assert [r["key"] for r in benchmark_report._baseline_norm_rows(rows)] == ["a"]
    assert [r["key"] for r in benchmark_report._baseline_norm_rows(rows[::-1])] == ["a"]  # whichever comes first


@pytest.mark.parametrize(("val8", "chosen"), [(5.0, 8), (3.0, 1), (2.0, 1)])
def test_the_horizon_is_chosen_on_pooled_validation_never_on_the_eval_scores(val8, chosen):
    cell = {"task": "door-human", "num_episodes": None, "num_steps": None}
    chunked = json.dumps({"grid": "select", "action_horizon": 8})

    def row(seed, horizon, val, scores):
        return dict(grid="select", cell=cell, input_norm="none", val_scheme="per_seed", method="mcnn_interp_rollout",
                    seed=seed, job_key=chunked if horizon == 8 else json.dumps({"grid": "select"}),
                    pooled_validation={"k=1,lamda=0": val - 1, "k=1,lamda=1": val}, normalized_per_episode=scores,
                    normalized_mean=float(np.mean(scores)), success_rate=0.0, seconds=1.0, steps=10)
    # H 1 scores higher on the eval seeds; only the validation evidence may choose
    rows = [row(s, 1, 3.0, [10.0 + s, 12.0]) for s in (0, 1)] + [row(s, 8, val8, [4.0, 6.0 + s]) for s in (0, 1)]
    lines = benchmark_report._horizon_choice_section(rows)
    (table_row,) = [x for x in lines if x.startswith("| door-human")]
    cells = [c.strip() for c in table_row.split("|")[1:-1]]
    assert cells[2] == f"1: 3.0; 8: {val8:.1f}" and cells[4] == str(chosen)
    assert cells[5] == ("0.0" if chosen == 1 else "-6.0 ± 0.4")
    assert benchmark_report._horizon_choice_section([r for r in rows if benchmark_report._action_horizon(r) == 8]) == []


def test_averaged_rows_name_their_decay_and_stay_out_of_the_horizon_choice():
    parse = benchmark.build_parser().parse_args
    averaged = benchmark._jobs(parse([*SELECT_CELL, "--ema", "0.999"]))[0]
    with pytest.raises(SystemExit, match="--ema -0.5: pass a decay in"):
        benchmark._jobs(parse([*SELECT_CELL, "--ema", "-0.5"]))
    assert benchmark_report._ema({"ema": 0.99}) == 0.99  # the row's own field first
    cell_d = {"task": "door-human", "num_episodes": None, "num_steps": None}
    row = dict(grid="select", cell=cell_d, input_norm="none", val_scheme="per_seed", seed=0, method="mlp_bc",
               key="b", job_key=averaged["key"], normalized_mean=9.0, normalized_per_episode=[9.0], success_rate=0.0,
               seconds=1.0, steps=10)
    section = benchmark_report._select_section([row], {}, default=True)
    assert section[0].endswith("; weights averaged, decay 0.999)") and "--ema 0.999" in section[2]
    # at door-expert 10 its MLP-BC is reported beside the default's target, never as the default
    de10 = dict(row, cell={"task": "door-expert", "num_episodes": 10}, normalized_per_episode=[104.0])
    text = "\n".join(benchmark_report._select_section([de10], {}, default=True))
    assert "Default MLP-BC" not in text
    assert "MLP-BC with its weights averaged (decay 0.999) (input none; not the recipe's default" in text
    # the horizon choice compares variants without the average only
    variant = dict(row, method="mcnn_interp_rollout", pooled_validation={"k=1,lamda=0": 1.0})
    rows = [variant, dict(variant, job_key=json.dumps({"grid": "select", "action_horizon": 8, "ema": 0.999}))]
    assert benchmark_report._horizon_choice_section(rows) == []


def test_a_new_task_cache_gets_its_own_section_with_the_same_figures(cached_rows, tmp_path, monkeypatch):
    """A cell run with --out-dir (a task nothing was tuned on) is reported from its own cache, never counted above."""
    cell = {"task": "pointmaze-umaze", "num_steps": 10_000}
    rows = [r for r in cached_rows if r["cell"] == cell and r["grid"] in ("main", "select")
            and (r["grid"] == "main" or r.get("input_norm") == "none" and r.get("val_scheme") == "per_seed"
                 and not any(r.get(k) for k in ("val_rounds", "action_horizon", "ema", "holdout_criterion")))
            and "criterion" not in json.dumps(r.get("key", ""))]
    assert {r["grid"] for r in rows} == {"main", "select"}
    folder = tmp_path / "new_tasks"
    folder.mkdir()
    assert benchmark_report._new_tasks_section(folder, "none") == []  # no cache yet: no section
    (folder / "grid.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    lines = benchmark_report._new_tasks_section(folder, "none")
    text = "\n".join(lines)
    assert lines[0] == "## Tasks no setting was tuned on"
    assert "### Main grid" in text and "\n## Main grid" not in text  # headings one level down
    assert "Cells complete (every method, 3 training seeds): **1 of 1**." in text
    assert "Cells done: **1 of 1**." in text
    assert "--tasks pointmaze-umaze --num-steps 10000" in text
    # the 1-NN row's figure is the one computed from the rows themselves
    nn1 = np.concatenate([r["normalized_per_episode"] for r in rows if r["method"] == "nn1"])
    line = next(x for x in lines if x.startswith("| pointmaze-umaze | 10k steps | 1-NN |"))
    assert float(re.search(r"\| ([-\d.]+) ± ", line).group(1)) == pytest.approx(nn1.mean(), abs=0.051)
    # the project report includes the section; a report of the folder itself (--out-dir) leaves out the project's
    monkeypatch.setattr(benchmark_report, "NEW_TASKS_DIR", folder)
    out = tmp_path / "results.md"
    benchmark_report.write_report(cached_rows, out, "python recipes/benchmark.py --report-only", None)
    assert "## Tasks no setting was tuned on" in out.read_text()
    benchmark.main(["--report-only", "--tasks", "pointmaze-umaze", "--num-steps", "10000", "--out-dir", str(folder)])
    own_text = (folder / "results.md").read_text()
    assert f"rebuilt from its cache (`{folder / 'grid.jsonl'}`)" in own_text
    assert "Cells complete (every method, 3 training seeds): **1 of 1**." in own_text
    assert "## Tasks no setting was tuned on" not in own_text and "## MLP-BC against the peer's BC" not in own_text


def test_planned_cells_follow_the_command_line():
    args = benchmark.build_parser().parse_args(["--tasks", "pointmaze-large", "--num-steps", "10000", "100000"])
    assert benchmark_report._planned_cells("select", args) == [
        {"task": "pointmaze-large", "num_steps": 10_000}, {"task": "pointmaze-large", "num_steps": 100_000}]
    assert benchmark_report._planned_cells("select", None) == benchmark_report._cells("select", False)
    assert len(benchmark_report._planned_cells("main", benchmark.build_parser().parse_args([]))) == 15
    # a report of another folder without --tasks expects the cells its rows hold
    rows = [{"grid": "main", "cell": {"task": "pointmaze-large", "num_steps": 100_000}},
            {"grid": "select", "cell": {"task": "pointmaze-large", "num_steps": 10_000}}]
    folder = benchmark.build_parser().parse_args(["--out-dir", "elsewhere"])
    assert benchmark_report._planned_cells("main", folder, rows) == [{"task": "pointmaze-large", "num_steps": 100_000}]
    assert benchmark_report._planned_cells("select", folder, rows) == [{"task": "pointmaze-large", "num_steps": 10_000}]


@pytest.mark.parametrize("offset, within", [(0.1, 1), (5.0, 0)])
def test_select_targets_count_the_misses_within_one_paired_standard_error(cached_rows, offset, within):
    """A baseline `offset` points above the variant on average, +-3 per episode: within one paired SE at 0.1 only."""
    cell = {"task": "pointmaze-medium", "num_steps": 10_000}  # a cell where the rollout variant leads every baseline
    sel = [r for r in cached_rows if r["grid"] == "select" and r["cell"] == cell and r.get("input_norm") == "none"
           and r.get("val_scheme") == "per_seed" and "criterion" not in r["key"]
           and not any(r.get(k) for k in ("val_rounds", "action_horizon", "ema"))]
    if not sel:
        pytest.skip("no select rows for pointmaze-medium 10k in the cache")
    main_by = benchmark_report._group(benchmark_report._main_parts([r for r in cached_rows if r["grid"] == "main"])[0][1])[1]
    variant = [r for r in sel if r["method"] == "mcnn_interp_rollout"]
    assert len(variant) == 3
    def shifted(r):
        eps = [x + offset + (3.0 if i % 2 else -3.0) for i, x in enumerate(r["normalized_per_episode"])]
        return {**r, "grid": "norms", "method": "mlp_bc", "input_norm": "zscore", "normalized_per_episode": eps,
                "normalized_mean": float(np.mean(eps))}
    text = "\n".join(benchmark_report._select_section(sel, main_by, [shifted(r) for r in variant]))
    line = next(x for x in text.splitlines() if x.startswith("- Variant (rollout selection)"))
    assert "in **0 of 1** cells" in line and "against mlp_bc_zscore" in line
    assert f"Within one paired standard error of that baseline: {within} of the 1 miss." in line


def test_main_grid_mlp_bc_is_labelled_by_the_input_its_rows_recorded():
    """Rows cached before they recorded an input were z-scored (the default then); later rows say theirs."""
    old = [{"cell": {"task": "door-expert", "num_episodes": 10}, "method": "mlp_bc"}]
    new = [{**old[0], "input_norm": "none"}]
    assert benchmark_report._mlp_bc_label(old, "MLP-BC (z-scored input)", "MLP-BC (input {norm})") == \
        "MLP-BC (z-scored input)"
    assert benchmark_report._mlp_bc_label(new, "MLP-BC (z-scored input)", "MLP-BC (input {norm})") == \
        "MLP-BC (input none)"
    with pytest.raises(ValueError, match=r"mix network inputs \['none', 'zscore'\].*--out-dir"):
        benchmark_report._main_input_norm(old + new)


def test_main_grid_jobs_name_their_network_input_in_the_key():
    """A main-grid MLP-BC job at today's default (none) is not taken for the z-scored rows cached before."""
    parse = benchmark.build_parser().parse_args
    cell = ["--grid", "main", "--tasks", "door-expert", "--num-episodes", "10", "--seeds", "0"]
    default = {j["method"]: j for j in benchmark._jobs(parse(cell))}
    zscore = {j["method"]: j for j in benchmark._jobs(parse([*cell, "--input-norm", "zscore"]))}
    assert set(default) == set(zscore) == {"nn1", "vinn", "mlp_bc", "mcnn"}
    assert json.loads(default["mlp_bc"]["key"])["input_norm"] == "none"
    assert "input_norm" not in json.loads(zscore["mlp_bc"]["key"])  # the keys of the z-scored rows stay valid
    for method in ("nn1", "vinn", "mcnn"):  # no network input (the paper's mcnn z-scores with its bank): one key
        assert default[method]["key"] == zscore[method]["key"]
    assert benchmark._job_cfg(default["mlp_bc"])["network"]["input_norm"] == "none"
    assert benchmark._job_cfg(zscore["mlp_bc"])["network"]["input_norm"] == "zscore"
    es = benchmark._jobs(parse(["--grid", "early_stop", "--tasks", "door-expert", "--num-episodes", "10",
                                "--seeds", "0", "--input-norm", "isotropic"]))
    assert {json.loads(j["key"]).get("input_norm") for j in es} == {"isotropic", None}  # mlp_bc, mcnn
    with pytest.raises(SystemExit, match="--input-norm auto is for the select grid"):
        benchmark._jobs(parse([*cell, "--input-norm", "auto"]))


def test_a_row_that_recorded_its_input_counts_for_the_key_that_names_it():
    """Rows cached before the key named the input: one that recorded `none` is done for the `none` job only."""
    parse = benchmark.build_parser().parse_args
    cell = ["--grid", "main", "--tasks", "door-expert", "--num-episodes", "10", "--seeds", "0"]
    none_job = next(j for j in benchmark._jobs(parse(cell)) if j["method"] == "mlp_bc")
    z_job = next(j for j in benchmark._jobs(parse([*cell, "--input-norm", "zscore"])) if j["method"] == "mlp_bc")
    old_key = z_job["key"]  # the key such a row was cached under
    recorded_none = [{"grid": "main", "key": old_key, "input_norm": "none"},
                     {"grid": "main", "key": old_key + "+interp", "input_norm": "none"}]
    assert none_job["key"] in benchmark._done_keys(recorded_none)
    recorded_nothing = [{"grid": "main", "key": old_key}]  # z-scored, the default then
    assert none_job["key"] not in benchmark._done_keys(recorded_nothing)
    assert z_job["key"] in benchmark._done_keys(recorded_nothing)


def test_main_grid_rows_of_two_network_inputs_get_a_table_each(cached_rows, tmp_path):
    """A `--grid main` run at today's input beside the z-scored rows: its own table and targets, never averaged."""
    cell = {"task": "door-expert", "num_episodes": 10}
    main = [r for r in cached_rows if r["grid"] == "main"]
    mine = [r for r in main if r["cell"] == cell and r["method"] in ("mlp_bc", "mcnn_interp")
            and r.get("input_norm") in (None, "zscore")]
    assert len(mine) == 6
    def moved(r):
        eps = [x + 7.0 for x in r["normalized_per_episode"]]
        return {**r, "input_norm": "isotropic", "key": r["key"] + "+isotropic", "normalized_per_episode": eps,
                "normalized_mean": float(np.mean(eps))}
    new = [moved(r) for r in mine]
    parts = benchmark_report._main_parts(main + new)
    names = [n for n, _ in parts]
    assert names[0] == "zscore" and "isotropic" in names  # z-scored first (the rows the later sections compare with)
    iso = dict(parts)["isotropic"]
    assert [r for r in iso if r["method"] in ("mlp_bc", "mcnn_interp")] == new
    assert {r["method"] for r in iso} == {"nn1", "vinn", "mcnn", "mlp_bc", "mcnn_interp"}
    assert {json.dumps(r["cell"]) for r in iso} == {json.dumps(cell)}  # only the cells it has network rows of
    out = tmp_path / "results.md"
    benchmark_report.write_report(cached_rows + new, out, "python recipes/benchmark.py --report-only", None)
    text = out.read_text()
    assert "## Main grid (network input isotropic)" in text and "## Targets, measured (network input isotropic)" in text
    old = np.concatenate([r["normalized_per_episode"] for r in mine if r["method"] == "mlp_bc"])
    moved_bc = np.concatenate([r["normalized_per_episode"] for r in new if r["method"] == "mlp_bc"])
    first = next(x for x in text.splitlines() if x.startswith("| door-expert | 10 demos | MLP-BC (z-scored input) |"))
    second = next(x for x in text.splitlines() if x.startswith("| door-expert | 10 demos | MLP-BC (input isotropic) |"))
    assert float(re.search(r"\| ([-\d.]+) ± ", first).group(1)) == pytest.approx(old.mean(), abs=0.051)
    assert float(re.search(r"\| ([-\d.]+) ± ", second).group(1)) == pytest.approx(moved_bc.mean(), abs=0.051)
    assert "| door-expert | 10 demos | MCNN-interp (variant, input isotropic)" in text


def test_early_stop_rows_of_another_input_get_their_own_section(cached_rows, tmp_path):
    """An `--grid early_stop` run at today's input is never averaged with the z-scored early-stopped rows."""
    cell = {"task": "door-expert", "num_episodes": 10}
    mine = [r for r in cached_rows if r["grid"] == "early_stop" and r["cell"] == cell
            and r["method"] in ("mlp_bc_es", "mcnn_interp_es") and r.get("input_norm") in (None, "zscore")]
    if not mine:
        pytest.skip("no early_stop rows for door-expert 10 in the cache")
    # an input the cache holds no early_stop rows of (its `none` rows are real and have their own section)
    new = [{**r, "input_norm": "isotropic", "key": r["key"] + "+isotropic",
            "normalized_per_episode": [x - 20.0 for x in r["normalized_per_episode"]],
            "normalized_mean": r["normalized_mean"] - 20.0} for r in mine]
    parts = benchmark_report._main_parts([r for r in cached_rows if r["grid"] == "early_stop"] + new,
                                         ("mlp_bc_es", "mcnn_interp_es"))
    assert [n for n, _ in parts][0] == "zscore" and "isotropic" in [n for n, _ in parts]
    out = tmp_path / "results.md"
    benchmark_report.write_report(cached_rows + new, out, "python recipes/benchmark.py --report-only", None)
    text = out.read_text()
    first, second = text.split("## The variant with an early-stopped network (network input isotropic)", 1)
    def es_mean(section):
        line = next(x for x in section.split("## The variant with an early-stopped network", 1)[-1].splitlines()
                    if x.startswith("| door-expert | 10 demos |"))
        return float(line.split(" | ")[5].split(" ± ")[0])  # the MLP-BC, early-stopped column
    old = np.concatenate([r["normalized_per_episode"] for r in mine if r["method"] == "mlp_bc_es"])
    assert es_mean(first) == pytest.approx(old.mean(), abs=0.051)
    assert es_mean("## The variant with an early-stopped network" + second) == pytest.approx(old.mean() - 20, abs=0.051)
    assert second.count("### The paper's MCNN, early-stopped") == 0  # shown once, under the first section


def test_ablation_rows_of_another_input_are_a_row_of_their_own(cached_rows, tmp_path):
    """Rows of another input (here isotropic, which no ablation row of the cache holds) are a row of their own; the
    z-scored rows keep theirs."""
    abl = [r for r in cached_rows if r["grid"] == "ablations" and r["method"] == "mlp_bc_oversample"
           and r["label"] == "k=1" and r.get("input_norm") in (None, "zscore")]
    if not abl:
        pytest.skip("no oversampling ablation rows in the cache")
    assert not any(r.get("input_norm") == "isotropic" for r in cached_rows if r["grid"] == "ablations")
    parse = benchmark.build_parser().parse_args
    job = next(j for j in benchmark._jobs(parse(["--grid", "ablations", "--seeds", "0", "--input-norm", "isotropic"]))
               if j["method"] == "mlp_bc_oversample")
    assert json.loads(job["key"])["input_norm"] == "isotropic"  # another input than z-scoring, named in the key
    new = [{**r, "key": job["key"], "input_norm": "isotropic", "normalized_per_episode": [0.0, 0.0],
            "normalized_mean": 0.0} for r in abl[:1]]
    out = tmp_path / "results.md"
    benchmark_report.write_report(cached_rows + new, out, "python recipes/benchmark.py --report-only", None)
    lines = out.read_text().splitlines()
    old = np.concatenate([r["normalized_per_episode"] for r in abl])
    line = next(x for x in lines if x.startswith("| k=1 |"))
    assert float(line.split(" | ")[1].split(" ± ")[0]) == pytest.approx(old.mean(), abs=0.051)
    assert any(x.startswith("| k=1 (network input isotropic) | 0.0 ± ") for x in lines)


def test_every_row_the_runner_writes_records_the_machine_it_ran_on(tmp_path, monkeypatch):
    """The runner's write loop stamps each new row (a job may give several) with the CPU and torch build; rows
    already in the cache are left as they are, and the report counts the rows of each machine."""
    for k in benchmark.ROUNDING_ENV:  # a shell that forces a kernel would add it to the name below
        monkeypatch.delenv(k, raising=False)
    old = {"key": "old", "grid": "norms", "method": "mlp_bc"}
    cache = tmp_path / "grid.jsonl"
    cache.write_text(json.dumps(old) + "\n")
    job = {"key": "new", "grid": "norms"}
    monkeypatch.setattr(benchmark, "_jobs", lambda args: [job])
    monkeypatch.setattr(benchmark, "_prebuild", lambda todo: None)
    monkeypatch.setattr(benchmark, "_run", lambda j: [{"key": j["key"], "grid": "norms", "method": m, "seed": 0,
                                                      "cell": {"task": "door-expert", "num_episodes": 10},
                                                      "normalized_mean": 1.0, "seconds": 0.0}
                                                     for m in ("mlp_bc", "mcnn_interp")])
    reports = []
    monkeypatch.setattr(benchmark, "write_report", lambda rows, out, command, args: reports.append(rows))
    benchmark.main(["--grid", "norms", "--cache", str(cache), "--out", str(tmp_path / "r.md")])
    written = [json.loads(line) for line in cache.read_text().splitlines()]
    assert written[0] == old and [r["method"] for r in written[1:]] == ["mlp_bc", "mcnn_interp"]
    import torch

    for r in written[1:]:
        assert r["machine"]["cpu"] and r["machine"]["cores"] >= 1
        assert r["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
        assert r["machine"]["torch"] == torch.__version__
    assert reports and all(r in reports[0] for r in written)  # the report reads them (and the project's cache)
    text = benchmark_report._machines(written)
    m = written[1]["machine"]
    assert text.startswith(f"{m['cpu']} ({m['cpu_capability']}, torch {m['torch']}): 2 rows; not recorded: 1 row.")


def test_the_machine_records_the_variables_that_change_its_rounding(monkeypatch):
    """MKL_CBWR and friends give another network on the same CPU: a row run under one names it, and the report
    counts its rows apart from the same CPU's default rounding."""
    for k in benchmark.ROUNDING_ENV:
        monkeypatch.delenv(k, raising=False)
    plain = benchmark._machine()
    assert "rounding_env" not in plain
    monkeypatch.setenv("MKL_CBWR", "COMPATIBLE")
    monkeypatch.setenv("MKL_ENABLE_INSTRUCTIONS", "")  # set but empty: the default, not recorded
    cbwr = benchmark._machine()
    assert cbwr["rounding_env"] == {"MKL_CBWR": "COMPATIBLE"}
    assert {k: v for k, v in cbwr.items() if k != "rounding_env"} == plain
    text = benchmark_report._machines([{"machine": cbwr}, {"machine": plain}, {"machine": plain}])
    name = f"{plain['cpu']} ({plain['cpu_capability']}, torch {plain['torch']}"
    assert text.startswith(f"{name}): 2 rows; {name}, MKL_CBWR=COMPATIBLE): 1 row.")


def test_early_stop_section_counts_the_cells_done_and_names_the_rest():
    """A cell counts once its early-stopped variant holds 3 training seeds; the others are named, in grid order."""
    planned = [{"task": "door-expert", "num_episodes": n} for n in (5, 10, 25)]
    es = [{"cell": planned[0], "method": "mcnn_interp_es", "seed": s} for s in (0, 1, 2)]
    es += [{"cell": planned[1], "method": "mcnn_interp_es", "seed": s} for s in (0, 1)]
    es += [{"cell": planned[1], "method": "mlp_bc_es", "seed": 2}]  # another method's seed does not count
    line = benchmark_report._es_cells_done(es, planned)[0]
    assert line.startswith("Cells done (3 training seeds): **1 of 3**.")
    assert "Not run or partial: door-expert 10 demos, door-expert 25 demos" in line
    assert benchmark_report._es_cells_done(es[:3], planned[:1]) == ["Cells done (3 training seeds): **1 of 1**.", ""]
    assert benchmark_report._es_cells_done(es, None) == []
