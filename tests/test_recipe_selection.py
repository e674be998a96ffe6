"""Issue 9: the recipe's variant (mcnn_interp) and early stopping, chosen by rollout or by held-out episodes."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch
import yaml
from tensordict import TensorDict

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "mcnn_offline"
sys.path.insert(0, str(RECIPE))
import train  # noqa: E402
import utils  # noqa: E402


def _cfg(tmp_path, **over):
    cfg = yaml.safe_load((RECIPE / "config.yaml").read_text())
    cfg.pop("hydra")
    cfg.update(
        task="door-human", run_dir=str(tmp_path / "run"), progress=False, num_episodes=4,
        optim={"lr": 3e-4, "batch_size": 64, "steps": 60},
        eval={"interval": 0, "episodes": 1, "seed": 1000, "final_episodes": 2},
        checkpoint={"interval": 0, "resume": False},
        logger={"backend": "", "exp_name": "t"},
    )
    cfg["select"].update(interval=30, val_episodes=1, folds=2)
    cfg["interp"].update(ks=[1, 3], lambdas=[0.0, 1.0, 1e9])
    for k, v in over.items():
        cfg[k] = v
    return cfg


def _spy_eval_seeds(monkeypatch) -> list[int]:
    """The episode seeds every ``utils.run_eval`` call of the test runs (filled as they run)."""
    seen_seeds = []
    real_run_eval = utils.run_eval

    def spy(policy, ds, episodes, seed, env=None, diagnostics=True):
        seen_seeds.append(seed)
        return real_run_eval(policy, ds, episodes, seed, env=env, diagnostics=diagnostics)

    monkeypatch.setattr(utils, "run_eval", spy)
    return seen_seeds


@pytest.mark.parametrize("mode", ["rollout", "holdout"])
def test_variant_selected_by_each_mode(datasets_path, tmp_path, mode, monkeypatch):
    cfg = _cfg(tmp_path, method="mcnn_interp")
    cfg["select"]["mode"] = mode
    seen_seeds = _spy_eval_seeds(monkeypatch)
    final = train.run(cfg)
    sel = final["selection"]
    assert sel["select"] == mode and set(sel["chosen"]) == {"step", "k", "lamda"}
    assert sel["chosen"]["step"] in (30, 60) and sel["chosen"]["k"] in (1, 3)
    if mode == "holdout":
        # no rollout before the final evaluation: the only seeds run are the final eval's
        assert set(seen_seeds) == {1000}
        errors = sel["holdout_errors"]
        assert len(errors) == 2 * 2 * 3  # steps x ks x lambdas (lambda 1e9 at k = 1 is also MLP-BC's own error)
        chosen = utils.candidate_key(sel["chosen"]["k"], sel["chosen"]["lamda"], sel["chosen"]["step"])
        candidates = [utils.candidate_key(k, lam, st) for st in (30, 60) for k, lam in utils.variant_candidates(cfg)]
        assert errors[chosen] == min(errors[c] for c in candidates)
    else:
        # validation seeds (50000, ...) for the choices, eval seeds (1000, ...) only for the final score
        assert set(seen_seeds) == {50_000, 1000} and seen_seeds[-1] == 1000
        # lamda 1e9 turns the memory term off whatever k is: one such candidate, not one per k
        assert set(sel["validation_variant"]) == {utils.candidate_key(k, lam) for k in (1, 3) for lam in (0, 1)} | {
            utils.candidate_key(1, 1e9)}
    saved = json.loads((tmp_path / "run" / "final.json").read_text())
    assert saved["selection"]["chosen"] == sel["chosen"]


def test_variant_race_plays_later_validation_episodes_only_for_candidates_still_in_it(datasets_path, tmp_path,
                                                                                       monkeypatch):
    """select.val_rounds > 1: round r plays validation seeds val_seed + r * val_episodes, ...; the choice is the
    best mean of the candidates left; the eval seeds are read only by the final evaluation."""
    cfg = _cfg(tmp_path, method="mcnn_interp")
    cfg["select"].update(val_rounds=3, race_z=2.0)
    seen_seeds = _spy_eval_seeds(monkeypatch)
    final = train.run(cfg)
    sel = final["selection"]
    race = sel["validation_race"]
    cands = [utils.candidate_key(k, lam) for k, lam in utils.variant_candidates(cfg)]
    assert set(race["episodes"]) == set(cands) and 1 <= race["rounds"] <= 3
    assert all(race["episodes"][c] == race["dropped"].get(c, race["rounds"] - 1) + 1 for c in cands)
    validation = [s for s in seen_seeds if s != 1000]
    snapshots = len(sel["validation_snapshots"])  # the network alone at each snapshot step, on the first seed
    assert snapshots == 2 and set(validation) <= {50_000, 50_001, 50_002}
    assert validation.count(50_000) == len(cands) + snapshots
    assert sum(race["episodes"].values()) == len(validation) - snapshots  # one episode per candidate and round
    left = {c: sel["validation_variant"][c] for c in cands if c not in race["dropped"]}
    chosen = utils.candidate_key(sel["chosen"]["k"], sel["chosen"]["lamda"])
    assert chosen == max(left, key=lambda c: (left[c], -cands.index(c)))
    assert seen_seeds[-1] == 1000


def test_one_round_of_the_race_is_the_pooled_variant_table(datasets_path, tmp_path):
    cfg = _cfg(tmp_path, method="mcnn_interp")
    cfg["select"].update(val_episodes=2)
    ds = utils.make_dataset(cfg)
    nets = [utils.make_policy("mlp_bc", ds, cfg, seed=s)[0] for s in (0, 1)]
    tables = []
    for net, first in zip(nets, (50_000, 51_000), strict=True):
        cfg["select"]["val_seed"] = first
        tables.append(utils.rollout_variant_table(net, ds, cfg))
    chosen, race = utils.rollout_variant_race(nets, ds, cfg, [50_000, 51_000])
    for c, v in race["validation_variant"].items():
        assert v == pytest.approx((tables[0][c] + tables[1][c]) / 2)
        assert race["per_seed"][0][c] == pytest.approx(tables[0][c])
    assert race["rounds"] == 1 and race["dropped"] == {}
    pooled = {c: (tables[0][c] + tables[1][c]) / 2 for c in tables[0]}
    assert utils.candidate_key(chosen["k"], chosen["lamda"]) == max(pooled, key=lambda c: (pooled[c], -list(pooled).index(c)))
    with pytest.raises(ValueError, match="2 policies but 1 validation seeds"):
        utils.rollout_variant_race(nets, ds, cfg, [50_000])


def test_holdout_never_reads_heldout_rollouts_or_eval_seeds(datasets_path, tmp_path, monkeypatch):
    cfg = _cfg(tmp_path, method="mlp_bc")
    cfg["select"]["mode"] = "holdout"
    ds = utils.make_dataset(cfg)

    def no_rollouts(*args, **kwargs):
        raise AssertionError("holdout selection ran a rollout")

    monkeypatch.setattr(utils, "run_eval", no_rollouts)
    monkeypatch.setattr(utils, "evaluate", no_rollouts)
    table = utils.holdout_table(ds, cfg, seed=0)
    assert all(v >= 0 for v in table.values())


def test_early_stopped_bc_restores_the_chosen_snapshot(datasets_path, tmp_path):
    cfg = _cfg(tmp_path, method="mlp_bc")
    ds = utils.make_dataset(cfg)
    policy, loss, _ = utils.make_policy("mlp_bc", ds, cfg, seed=0)
    snaps = utils.Snapshots(tmp_path / "snaps")
    rb = utils.make_replay_buffer(ds, cfg, "mlp_bc")

    def snap(step):
        snaps.save(step, policy)
        return {}

    utils.train_policy(policy, loss, rb, steps=60, lr=3e-4, eval_fn=snap, eval_interval=30, progress=False,
                       resume=False)
    at30 = torch.load(tmp_path / "snaps" / "step30.pt", weights_only=True)
    chosen, info = utils.select_policy("mlp_bc", policy, ds, cfg, 0, snaps, {30: 5.0, 60: 1.0})
    assert info["chosen"] == {"step": 30}
    assert all(torch.equal(chosen.state_dict()[k], v) for k, v in at30.items())
    with pytest.raises(RuntimeError, match=r"Snapshot steps \[30\] in .*snaps' have no validation score.*"
                                           r"checkpoint\.resume=false"):
        utils.select_policy("mlp_bc", policy, ds, cfg, 0, snaps, {60: 1.0})


def test_make_variant_spans_1nn_vinn_and_bc(datasets_path, tmp_path):
    from torchrl_mcnn import NearestNeighborActor, VINNActor

    cfg = _cfg(tmp_path, method="mlp_bc")
    ds = utils.make_dataset(cfg)
    bc, _, _ = utils.make_policy("mlp_bc", ds, cfg, seed=0)
    q = TensorDict({"observation": ds.obs[::50] + 0.01}, [ds.obs[::50].shape[0]])
    one = utils.make_variant(bc, ds.obs, ds.act, k=1, lamda=0.0)
    torch.testing.assert_close(one(q.clone())["action"], NearestNeighborActor(ds.obs, ds.act)(q.clone())["action"])
    ten = utils.make_variant(bc, ds.obs, ds.act, k=10, lamda=0.0)
    torch.testing.assert_close(ten(q.clone())["action"], VINNActor(ds.obs, ds.act, k=10)(q.clone())["action"],
                               rtol=0, atol=1e-6)
    net = utils.make_variant(bc, ds.obs, ds.act, k=1, lamda=1e9)
    torch.testing.assert_close(net(q.clone())["action"], bc(q.clone())["action"], rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("select.mode", "oracle", "select.mode' is 'oracle'"),
        ("select.folds", 1, "select.folds"),
        ("select.val_rounds", 0, "select.val_rounds"),
        ("select.race_z", 0, "select.race_z"),
        ("select.race_z", float("nan"), "select.race_z"),
        ("select.holdout_max_rows", 0, "select.holdout_max_rows"),
        ("select.criterion", "oracle", "select.criterion' is 'oracle'"),
        ("select.model_max_error", 0, "select.model_max_error"),
        ("select.closed_loop_max_episodes", 0, "select.closed_loop_max_episodes"),
        ("select.model_steps", 0, "select.model_steps"),
        ("interp.ks", [0], "interp.ks"),
        ("interp.lambdas", [float("nan")], "interp.lambdas"),
        ("network.input_norm", "pca", "network.input_norm' is 'pca'"),
    ],
)
def test_selection_config_errors(tmp_path, key, value, message):
    cfg = _cfg(tmp_path, method="mcnn_interp")
    if key.startswith("select.") and key not in ("select.mode", "select.val_rounds", "select.race_z"):
        cfg["select"]["mode"] = "holdout"
    if key in ("select.model_max_error", "select.closed_loop_max_episodes", "select.model_steps"):
        cfg["select"]["criterion"] = "auto"
    section, name = key.split(".")
    cfg[section][name] = value
    with pytest.raises(ValueError, match=message):
        utils.validate_config(cfg)


def test_holdout_table_caps_the_rows_it_scores_with_a_seeded_sample(datasets_path, tmp_path, monkeypatch):
    """select.holdout_max_rows: each fold scores a seeded uniform sample of its held-out rows (the same sample on
    every call), and a cap above the row count is the full table; one search serves every snapshot of a fold."""
    from torchrl_mcnn import selection

    cfg = _cfg(tmp_path, method="mcnn_interp")
    cfg["select"].update(mode="holdout", interval=10, folds=3)
    cfg["optim"]["steps"] = 20
    ds = utils.make_dataset(cfg)
    searches = []
    real = selection.nearest_memories

    def counted(actor, memory_observations, observations, k):
        searches.append(observations.shape[0])
        return real(actor, memory_observations, observations, k)

    monkeypatch.setattr(selection, "nearest_memories", counted)
    full = utils.holdout_table(ds, {**cfg, "select": {**cfg["select"], "holdout_max_rows": None}}, 0)
    assert len(searches) == 3 and sum(searches) == ds.obs.shape[0]  # 3 folds, 2 snapshots each, one search per fold
    above = utils.holdout_table(ds, {**cfg, "select": {**cfg["select"], "holdout_max_rows": 10**6}}, 0)
    assert above == full
    searches.clear()
    capped = utils.holdout_table(ds, {**cfg, "select": {**cfg["select"], "holdout_max_rows": 50}}, 0)
    assert searches == [50, 50, 50]
    assert utils.holdout_table(ds, {**cfg, "select": {**cfg["select"], "holdout_max_rows": 50}}, 0) == capped
    assert set(capped) == set(full) and capped != full


def test_too_few_episodes_to_hold_out(datasets_path, tmp_path):
    cfg = _cfg(tmp_path, method="mcnn_interp", num_episodes=1)
    cfg["select"]["mode"] = "holdout"
    with pytest.raises(ValueError, match="holding episodes out needs at least 2"):
        train.run(cfg)


def test_search_backend_is_validated_and_used_by_every_evaluation(tmp_path, monkeypatch):
    cfg = _cfg(tmp_path)
    cfg["search"] = {"backend": "annoy"}
    with pytest.raises(ValueError, match=r"'search.backend' is 'annoy'.*'exact', 'faiss', 'ivf', 'auto'"):
        utils.validate_config(cfg)
    monkeypatch.setitem(sys.modules, "faiss", None)  # as on a machine without faiss-cpu
    cfg["search"] = {"backend": "faiss"}
    with pytest.raises(ImportError, match=r"'search.backend' is 'faiss'.*pip install faiss-cpu"):
        utils.validate_config(cfg)
    monkeypatch.delitem(sys.modules, "faiss")
    for key, bad, msg in (("target_recall", 1.5, r"'search.target_recall' must be a number in \(0, 1\], got 1.5"),
                          ("target_recall", "high", r"'search.target_recall' must be a number in \(0, 1\]"),
                          ("warmup_queries", -1, r"'search.warmup_queries' must be an integer >= 0"),
                          ("warmup_queries", 2.5, r"'search.warmup_queries' must be an integer >= 0")):
        cfg["search"] = {"backend": "ivf", key: bad}
        with pytest.raises(ValueError, match=msg):
            utils.validate_config(cfg)

    from torchrl_mcnn import MCNNActor
    from torchrl_mcnn.memories.bank import MemoryBank

    g = torch.Generator().manual_seed(0)
    bank = MemoryBank.from_tensors(torch.randn(300, 4, generator=g), torch.rand(300, 2, generator=g) * 2 - 1)
    actor = MCNNActor(bank)
    seen = []

    def fake_evaluate(policy, task, **kwargs):
        seen.append(policy.memory_bank.search_backend)
        raise RuntimeError("stop here")

    monkeypatch.setattr(utils, "evaluate", fake_evaluate)
    ds = utils.Dataset("x", None, None, None, None, 1, eval_search="ivf")
    with pytest.raises(RuntimeError, match="stop here"):
        utils.run_eval(actor, ds, 1, 0, env=object(), diagnostics=False)
    assert seen == ["ivf"] and bank.search_backend == "exact"  # restored, even when the evaluation fails

    # search.warmup_queries and search.target_recall reach the evaluation's index
    cfg["search"] = {"backend": "ivf", "warmup_queries": 7.0, "target_recall": 0.95}  # 7.0: a yaml float
    utils.validate_config(cfg)
    assert utils.search_options(cfg) == {"warmup_queries": 7, "target_recall": 0.95}
    assert isinstance(utils.search_options(cfg)["warmup_queries"], int)
    assert utils.search_options({"search": {"backend": "auto"}}) == {}  # unset: the index's own defaults
    indices = []

    def fake_evaluate_2(policy, task, **kwargs):
        b = policy.memory_bank
        indices.append(b._search_cache.index_for(b._search_tensors()[1]))
        raise RuntimeError("stop here")

    monkeypatch.setattr(utils, "evaluate", fake_evaluate_2)
    ds = utils.Dataset("x", None, None, None, None, 1, eval_search="ivf", eval_search_options=utils.search_options(cfg))
    with pytest.raises(RuntimeError, match="stop here"):
        utils.run_eval(actor, ds, 1, 0, env=object(), diagnostics=False)
    assert indices[0].warmup_queries == 7 and indices[0].target_recall == 0.95 and indices[0].warming_up
    ds.eval_search = "exact"  # the options are for an approximate index; the exact search ignores them
    with pytest.raises(RuntimeError, match="stop here"):
        utils.run_eval(actor, ds, 1, 0, env=object(), diagnostics=False)
    assert type(indices[1]).__name__ == "ExactIndex"


def test_input_norm_auto_picks_the_lowest_heldout_error_and_never_rolls_out(datasets_path, tmp_path, monkeypatch):
    cfg = _cfg(tmp_path, method="mlp_bc")
    cfg["network"]["input_norm"] = "auto"
    cfg["select"]["early_stop"] = False  # (rollout early stopping would read validation seeds of its own)
    utils.validate_config(cfg)  # "auto" is a valid setting
    seen_seeds = _spy_eval_seeds(monkeypatch)
    final = train.run(cfg)
    record = final["input_norm_selection"]
    assert set(record["heldout_mse"]) == set(utils.AUTO_INPUT_NORMS)
    assert all(torch.isfinite(torch.tensor(e)) for e in record["heldout_mse"].values())
    assert record["chosen"] == min(record["heldout_mse"], key=record["heldout_mse"].get)
    assert final["input_norm"] == record["chosen"]
    assert set(seen_seeds) == {1000}  # the choice ran no rollout: only the final evaluation's seeds
    # the trained actor's input statistics are those of the chosen normalization
    run_dir = Path(cfg["run_dir"])
    assert json.loads((run_dir / "input_norm.json").read_text())["chosen"] == record["chosen"]
    # resolving again (a resumed run) reads the cached choice instead of training the folds again
    monkeypatch.setattr(utils, "holdout_table", lambda *a, **k: pytest.fail("the folds were trained again"))
    ds = utils.make_dataset(cfg)
    again, rec2 = utils.resolve_input_norm(ds, cfg, cfg["seed"], run_dir=run_dir)
    assert again["network"]["input_norm"] == record["chosen"] and rec2 == record
    assert cfg["network"]["input_norm"] == "auto"  # the given config (saved in checkpoints) is left as it was


def test_input_norm_auto_leaves_methods_without_a_network_input_alone(datasets_path, tmp_path):
    for method in ("nn1", "mcnn"):
        cfg = _cfg(tmp_path, method=method)
        cfg["network"]["input_norm"] = "auto"
        out, record = utils.resolve_input_norm(None, cfg, 0)
        assert record is None and out["network"]["input_norm"] == "auto"


def test_unknown_input_norm_names_auto_as_an_option(tmp_path):
    cfg = _cfg(tmp_path, method="mlp_bc")
    cfg["network"]["input_norm"] = "pca"
    with pytest.raises(ValueError, match="or 'auto'"):
        utils.validate_config(cfg)


def test_make_policy_refuses_an_unresolved_auto(datasets_path, tmp_path):
    cfg = _cfg(tmp_path, method="mlp_bc")
    cfg["network"]["input_norm"] = "auto"
    ds = utils.make_dataset(cfg)
    with pytest.raises(ValueError, match="call resolve_input_norm"):
        utils.make_policy("mlp_bc", ds, cfg, seed=0)


def test_input_norm_auto_cache_is_not_reused_for_another_config(datasets_path, tmp_path, monkeypatch):
    cfg = _cfg(tmp_path, method="mlp_bc")
    cfg["network"]["input_norm"] = "auto"
    run_dir = tmp_path / "run"
    ds = utils.make_dataset(cfg)
    _, record = utils.resolve_input_norm(ds, cfg, 0, run_dir=run_dir)
    other = {**cfg, "num_episodes": 3}  # other data in the same folder: the cached choice is stale
    calls = []
    real = utils.holdout_table
    monkeypatch.setattr(utils, "holdout_table", lambda *a, **k: calls.append(1) or real(*a, **k))
    utils.resolve_input_norm(utils.make_dataset(other), other, 0, run_dir=run_dir)
    assert len(calls) == len(utils.AUTO_INPUT_NORMS)  # chosen again


def test_closed_loop_criterion_never_rolls_out_and_records_its_models(datasets_path, tmp_path, monkeypatch):
    """select.criterion=closed_loop: the candidates run in each fold's dynamics model, never in the simulator; the
    choice minimises the closed-loop table, and the selection records the criterion and the models' errors."""
    cfg = _cfg(tmp_path, method="mcnn_interp")
    cfg["select"].update(mode="holdout", criterion="closed_loop", model_steps=50, closed_loop_max_episodes=1)
    seen_seeds = _spy_eval_seeds(monkeypatch)
    final = train.run(cfg)
    sel = final["selection"]
    assert set(seen_seeds) == {1000}  # the final evaluation only
    assert sel["criterion"] == "closed_loop" and len(sel["model_one_step_error"]) == 2  # one model per fold
    assert all(e > 0 for e in sel["model_one_step_error"])
    errors = sel["holdout_errors"]
    chosen = utils.candidate_key(sel["chosen"]["k"], sel["chosen"]["lamda"], sel["chosen"]["step"])
    candidates = [utils.candidate_key(k, lam, st) for st in (30, 60) for k, lam in utils.variant_candidates(cfg)]
    assert errors[chosen] == min(errors[c] for c in candidates)


def test_auto_criterion_trusts_the_model_only_below_its_error_bar(datasets_path, tmp_path):
    """select.criterion=auto gives the closed-loop table when the models' held-out one-step error is below
    select.model_max_error and the action-error table otherwise, each equal to asking for it by name."""
    cfg = _cfg(tmp_path, method="mlp_bc")
    cfg["select"].update(mode="holdout", model_steps=30, closed_loop_max_episodes=1)
    ds = utils.make_dataset(cfg)

    def table(**sel):
        info = {}
        return utils.holdout_table(ds, {**cfg, "select": {**cfg["select"], **sel}}, 0, info=info), info

    closed, info_c = table(criterion="closed_loop")
    action, info_a = table(criterion="action_error")
    assert info_c["criterion"] == "closed_loop" and info_a == {"criterion": "action_error"}
    assert set(closed) == set(action) and closed != action
    trusted, info = table(criterion="auto", model_max_error=1e9)
    assert info["criterion"] == "closed_loop" and trusted == closed
    assert info["model_one_step_error"] == info_c["model_one_step_error"]
    refused, info = table(criterion="auto", model_max_error=1e-12)
    assert info["criterion"] == "action_error" and refused == action


def test_input_norm_auto_scores_by_action_error_whatever_the_holdout_criterion(datasets_path, tmp_path, monkeypatch):
    """network.input_norm=auto is documented (and measured) as the held-out action error: a run whose own selection
    uses select.criterion=closed_loop still chooses its input normalization by the action error."""
    cfg = _cfg(tmp_path, method="mlp_bc")
    cfg["network"]["input_norm"] = "auto"
    cfg["select"].update(mode="holdout", criterion="closed_loop")
    ds = utils.make_dataset(cfg)
    seen = []
    real = utils.holdout_table
    monkeypatch.setattr(utils, "holdout_table",
                        lambda ds, c, seed, **k: seen.append(c["select"]["criterion"]) or real(ds, c, seed, **k))
    resolved, record = utils.resolve_input_norm(ds, cfg, 0)
    assert seen == ["action_error"] * len(utils.AUTO_INPUT_NORMS)
    assert resolved["select"]["criterion"] == "closed_loop" and record["chosen"] in utils.AUTO_INPUT_NORMS


# ----------------------------------------------------------------------------- the paper's MCNN and the backbones
def test_policy_action_error_is_the_mse_of_the_policys_own_actions(datasets_path, tmp_path):
    """In the env's [-1, 1] units: 0 for a policy that returns the data's actions, and the hand-computed value
    for the MLP-BC network."""
    from torchrl_mcnn import NearestNeighborActor

    cfg = _cfg(tmp_path, method="mlp_bc")
    ds = utils.make_dataset(cfg)
    low, high = utils._action_bounds(ds)
    rows = torch.arange(0, ds.obs.shape[0], 7)
    assert utils.policy_action_error(NearestNeighborActor(ds.obs, ds.act), ds, rows, low, high) == 0.0
    bc, _, _ = utils.make_policy("mlp_bc", ds, cfg, seed=0)
    with torch.no_grad():
        action = bc(TensorDict({"observation": ds.obs[rows]}, [rows.numel()]))["action"]
    half = (high - low) / 2
    expected = float((((action - ds.act[rows]) / half) ** 2).mean())
    bc.train()
    got = utils.policy_action_error(bc, ds, rows, low, high, batch=5)  # chunks of 5 rows give the same mean
    assert got == pytest.approx(expected, rel=1e-5)
    assert bc.training  # scored in eval mode, then put back as it was


@pytest.mark.parametrize("mode", ["rollout", "holdout"])
def test_paper_mcnn_is_early_stopped_by_each_mode(datasets_path, tmp_path, mode, monkeypatch):
    """method=mcnn (the paper's fixed setting) takes select.early_stop like MLP-BC: the best snapshot on
    validation rollouts, or the lowest held-out action error of the MCNN policy itself, never the eval seeds."""
    cfg = _cfg(tmp_path, method="mcnn")
    cfg["select"]["mode"] = mode
    seen_seeds = _spy_eval_seeds(monkeypatch)
    final = train.run(cfg)
    sel = final["selection"]
    assert sel["select"] == mode and set(sel["chosen"]) == {"step"}
    if mode == "holdout":
        assert set(seen_seeds) == {1000}  # only the final evaluation ran a rollout
        errors = {int(k): v for k, v in sel["holdout_errors"].items()}
        assert set(errors) == {30, 60} and all(v > 0 for v in errors.values())
        assert sel["chosen"]["step"] == min(errors, key=errors.get)
    else:
        assert set(seen_seeds) == {50_000, 1000} and seen_seeds[-1] == 1000
        scores = {int(k): v for k, v in sel["validation_snapshots"].items()}
        assert set(scores) == {30, 60}
        assert sel["chosen"]["step"] == max(scores, key=lambda s: (scores[s], -s))


def test_holdout_step_errors_train_the_folds_memories_on_their_own_episodes(datasets_path, tmp_path, monkeypatch):
    """Each fold's MCNN memories come from its training episodes only, so no held-out state is a memory."""
    cfg = _cfg(tmp_path, method="mcnn")
    cfg["select"]["mode"] = "holdout"
    ds = utils.make_dataset(cfg)
    banks = []
    real = utils.make_policy

    def spy(method, sub, cfg, seed):
        out = real(method, sub, cfg, seed=seed)
        banks.append((sub, out[2]))
        return out

    monkeypatch.setattr(utils, "make_policy", spy)
    monkeypatch.setattr(utils, "run_eval", lambda *a, **k: (_ for _ in ()).throw(AssertionError("a rollout ran")))
    errors = utils.holdout_step_errors(ds, cfg, seed=0, method="mcnn")
    assert set(errors) == {30, 60} and len(banks) == 2
    for sub, bank in banks:
        assert sub.obs.shape[0] < ds.obs.shape[0]
        dist = torch.cdist(bank.memories()[0].double(), sub.obs.double()).min(-1).values
        assert float(dist.max()) < 1e-5  # every memory is a point of the fold's own training episodes


def test_holdout_of_a_policy_scored_as_it_stands_takes_the_action_error_only(tmp_path):
    cfg = _cfg(tmp_path, method="mcnn")
    cfg["select"].update(mode="holdout", criterion="closed_loop")
    with pytest.raises(ValueError, match=r"select\.criterion' is 'closed_loop', but holdout selection of mcnn "
                                         r"scores the policy's own held-out action error only"):
        utils.validate_config(cfg)
