"""The offline recipe with the diffusion and BeT backbones: every method end to end, resume, config errors."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest
import torch
import yaml

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "mcnn_offline"
sys.path.insert(0, str(RECIPE))
import train  # noqa: E402
import utils  # noqa: E402

TINY_BET = {"n_layer": 1, "n_head": 2, "n_embd": 16, "window": 3, "num_bins": 8, "kmeans_iters": 5}


def _cfg(tmp_path, method: str, **over) -> dict:
    cfg = yaml.safe_load((RECIPE / "config.yaml").read_text())
    cfg.pop("hydra")
    cfg.pop("defaults")
    utils.apply_backbone(cfg, utils.method_backbone(method))
    cfg.update(
        task="door-human", num_episodes=3, method=method, run_dir=str(tmp_path / method), progress=False,
        eval={"interval": 0, "episodes": 1, "seed": 1000, "final_episodes": 1},
        checkpoint={"interval": 10, "resume": True}, logger={"backend": ""},
    )
    cfg["optim"].update(steps=24, batch_size=32)
    cfg["select"].update(interval=12, val_episodes=1)
    cfg["interp"]["lambdas"] = [0.0, 1.0e9]
    if method in utils.BET_METHODS:
        cfg["backbone"].update(TINY_BET)
        cfg["optim"]["lr"] = 1e-3
    if method in ("torchrl_diffusion", "torchrl_diffusion_interp"):
        cfg["backbone"]["torchrl_num_steps"] = 5  # its 100 shipped steps cost ~7 s per door episode
    cfg.update(over)
    return cfg


# two in the default suite (the diffusion blend; BeT's windows, window env and variant selection), every method with
# -m slow: each run is 10-20 s on an idle 2-core machine and 50-90 s on a loaded one
FAST = ("mcnn_diffusion", "bet_interp")


@pytest.mark.parametrize("method", [m if m in FAST else pytest.param(m, marks=pytest.mark.slow)
                                    for m in utils.BACKBONE_METHODS])
def test_every_backbone_method_runs_end_to_end(datasets_path, tmp_path, method):
    final = train.run(_cfg(tmp_path, method))
    saved = json.loads((tmp_path / method / "final.json").read_text())
    assert saved["seeds"] == [1000] and math.isfinite(saved["normalized_mean"])
    assert saved["normalized_mean"] == pytest.approx(final["normalized_mean"])
    assert saved["selection"]["chosen"]["step"] in (12, 24)  # early stopping on the validation seeds
    if method in ("mcnn_diffusion", "mcnn_bet") or method in utils.INTERP_BACKBONE_METHODS:
        assert {"w_eval_mean", "w_eval_gt_001", "w_eval_gt_05", "d_eval_median"} <= set(saved)
        assert 0.0 <= saved["w_eval_mean"] <= 1.0
    if method in utils.INTERP_BACKBONE_METHODS:
        table = saved["selection"]["validation_variant"]
        # interp.ks [1, 10]: the k-nearest kernel around every backbone (lambda 1e9 is the backbone whatever k is)
        assert set(table) == {"k=1,lamda=0", "k=1,lamda=1e+09", "k=10,lamda=0"}
        assert saved["selection"]["chosen"]["lamda"] in (0.0, 1e9)
        if saved["selection"]["chosen"]["lamda"] == 0.0:  # lambda 0: every action is the nearest data point's
            assert saved["w_eval_mean"] == 1.0 and saved["w_eval_gt_05"] == 1.0


def test_a_backbone_variant_races_its_candidates_over_later_validation_episodes(datasets_path, tmp_path, monkeypatch):
    """select.val_rounds for a backbone (BeT: its window env serves every candidate): round r plays validation seed
    val_seed + r (one episode a round); the eval seeds only for the final score."""
    cfg = _cfg(tmp_path, "bet_interp", checkpoint={"interval": 0, "resume": False})
    cfg["select"].update(val_rounds=2)
    seeds = []
    real = utils.run_eval
    monkeypatch.setattr(utils, "run_eval", lambda p, ds, n, seed, **kw: (seeds.append(seed), real(p, ds, n, seed,
                                                                                                    **kw))[1])
    saved = train.run(cfg)["selection"]
    race = saved["validation_race"]
    assert set(race["episodes"]) == set(saved["validation_variant"]) == {"k=1,lamda=0", "k=1,lamda=1e+09",
                                                                          "k=10,lamda=0"}
    assert all(n == race["dropped"].get(c, race["rounds"] - 1) + 1 for c, n in race["episodes"].items())
    val = cfg["select"]["val_seed"]
    assert set(seeds) - {1000} <= {val, val + 1} and seeds[-1] == 1000
    assert seeds.count(val + 1) == (race["rounds"] == 2) * (3 - len(race["dropped"]))


def _holdout_run(tmp_path, method: str, monkeypatch):
    """A recipe run with select.mode=holdout (3 folds); returns its config, final.json and the seeds evaluated."""
    cfg = _cfg(tmp_path, method, checkpoint={"interval": 0, "resume": False})
    cfg["select"].update(mode="holdout", folds=3)
    seeds = []
    real = utils.run_eval
    monkeypatch.setattr(utils, "run_eval", lambda p, ds, n, seed, **kw: (seeds.append(seed), real(p, ds, n, seed,
                                                                                                    **kw))[1])
    return cfg, train.run(cfg), seeds


@pytest.mark.parametrize("method", ["mcnn_bet", pytest.param("mcnn_diffusion", marks=pytest.mark.slow)])
def test_holdout_selection_of_a_backbone_scores_its_own_held_out_actions(datasets_path, tmp_path, method,
                                                                          monkeypatch):
    """select.mode=holdout stops a backbone at its lowest held-out action error (BeT reading the windows of the
    held-out episodes), with no rollout but the final evaluation's; it used to fail with an AttributeError."""
    cfg, final, seeds = _holdout_run(tmp_path, method, monkeypatch)
    sel = final["selection"]
    errors = {int(k): v for k, v in sel["holdout_errors"].items()}
    assert seeds == [1000] and set(errors) == {12, 24} and all(0 < v < 4 for v in errors.values())
    assert sel["chosen"] == {"step": min(errors, key=errors.get)}


@pytest.mark.parametrize("method", ["diffusion_bc_interp", pytest.param("bet_interp", marks=pytest.mark.slow)])
def test_holdout_selection_of_a_backbone_variant_chooses_k_lambda_and_step(datasets_path, tmp_path, method,
                                                                          monkeypatch):
    """select.mode=holdout for a backbone's variant: every (k, lambda, step) scored by the held-out action error of
    the fold's backbone with the fold's training points as memories; no rollout but the final evaluation's."""
    banks = []
    real_bank = utils.all_points_bank
    monkeypatch.setattr(utils, "all_points_bank", lambda ds: (banks.append(ds.obs.shape[0]), real_bank(ds))[1])
    cfg, final, seeds = _holdout_run(tmp_path, method, monkeypatch)
    sel = final["selection"]
    errors = sel["holdout_errors"]
    n = utils.make_dataset(cfg).obs.shape[0]
    assert len(banks) == 4 and all(b < n for b in banks[:3]) and banks[3] == n  # once per fold, then the final
    want = {utils.candidate_key(k, lam, st) for st in (12, 24) for k, lam in utils.variant_candidates(cfg)}
    assert seeds == [1000] and set(errors) == want and all(0 <= v < 4 for v in errors.values())
    best = min(errors, key=errors.get)
    assert sel["chosen"] == utils.parse_candidate(best)
    # lambda 0 (the memories alone) is the same 1-NN / VINN action at every step: the network does not enter it
    assert errors["k=1,lamda=0,step=12"] == pytest.approx(errors["k=1,lamda=0,step=24"])


def test_held_out_action_error_of_bet_runs_it_in_eval_mode(datasets_path, tmp_path):
    """No dropout in the score: two calls on a BeT left in training mode agree, and the mode is put back."""
    cfg = _cfg(tmp_path, "bet")
    cfg["backbone"]["dropout"] = 0.5
    ds = utils.make_dataset(cfg)
    bet, _, _ = utils.make_policy("bet", ds, cfg, seed=0)
    low, high = utils._action_bounds(ds)
    rows = torch.arange(0, ds.obs.shape[0], 5)
    bet.train()
    first = utils.policy_action_error(bet, ds, rows, low, high)
    assert utils.policy_action_error(bet, ds, rows, low, high) == first and bet.training


def test_variant_at_lambda_zero_is_one_nn_and_at_1e9_the_backbone(datasets_path, tmp_path):
    cfg = _cfg(tmp_path, "bet_interp")
    ds = utils.make_dataset(cfg)
    bet, _, _ = utils.make_policy("bet_interp", ds, cfg, seed=0)
    nn1, _, _ = utils.make_policy("nn1", ds, cfg, seed=0)
    from tensordict import TensorDict

    from torchrl_mcnn.data.windows import EpisodeWindows

    batch = EpisodeWindows(ds.data, TINY_BET["window"])[torch.arange(0, 300, 7)]
    zero = utils.backbone_variant(bet, ds, cfg, lamda=0.0)
    td = TensorDict({"observation_window": batch["observation_window"]}, batch.batch_size)
    want = nn1(TensorDict({"observation": batch["observation_window"][:, -1]}, batch.batch_size))["action"]
    torch.testing.assert_close(zero(td.clone())["action"], want.clamp(-1, 1))
    far = utils.backbone_variant(bet, ds, cfg, lamda=1e9)
    off_data = td.clone()
    off_data["observation_window"] = off_data["observation_window"] + 0.05  # not exactly at a memory: w = 0
    bet.eval()  # no dropout: the variant is built in eval mode
    bet.set_seed(3)
    far.set_seed(3)
    torch.testing.assert_close(far(off_data.clone())["action"], bet(off_data.clone())["action"])


@pytest.mark.parametrize("method", ["diffusion_bc_interp", "torchrl_diffusion_interp"])
def test_action_blended_variant_at_lambda_zero_is_one_nn_and_at_1e9_the_backbone(datasets_path, tmp_path, method):
    """The variants of Diffusion-BC (eps) and TorchRL's DiffusionActor: the trained policy is the baseline's own
    network, its action blended with every data point's by an MCNNPolicyWrapper."""
    from tensordict import TensorDict

    from torchrl_mcnn.modules import MCNNPolicyWrapper

    cfg = _cfg(tmp_path, method)
    ds = utils.make_dataset(cfg)
    policy, _, _ = utils.make_policy(method, ds, cfg, seed=0)
    base, _, _ = utils.make_policy(utils.VARIANT_OF[method], ds, cfg, seed=0)
    assert type(policy) is type(base)  # the same network and loss as the baseline: one training serves both rows
    nn1, _, _ = utils.make_policy("nn1", ds, cfg, seed=0)
    obs = ds.obs[torch.arange(0, 300, 7)] + 0.01  # off every data point
    zero = utils.backbone_variant(policy, ds, cfg, lamda=0.0)
    assert isinstance(zero, MCNNPolicyWrapper) and zero.policy is policy
    torch.testing.assert_close(zero(TensorDict({"observation": obs}, obs.shape[:1]))["action"],
                               nn1(TensorDict({"observation": obs}, obs.shape[:1]))["action"].clamp(-1, 1))
    far = utils.backbone_variant(policy, ds, cfg, lamda=1e9)
    utils.reseed_policy(far)  # reseeds the policy inside (the stochastic samplers draw the same noise)
    torch.manual_seed(5)
    got = far(TensorDict({"observation": obs}, obs.shape[:1]))["action"]
    utils.reseed_policy(policy)
    torch.manual_seed(5)
    want = policy(TensorDict({"observation": obs}, obs.shape[:1]))["action"].clamp(-1, 1)
    torch.testing.assert_close(got, want)


@pytest.mark.parametrize("method", ["diffusion_interp", "diffusion_bc_interp", "bet_interp"])
def test_backbone_variant_with_k_nearest_memories_is_vinn_at_lambda_zero(datasets_path, tmp_path, method):
    """k > 1 around every backbone: lambda 0 gives VINN's action (the kernel over the 10 nearest points), and a
    large lambda the backbone's own (diffusion_interp: a copy of the trained actor looking up 10 memories)."""
    from tensordict import TensorDict

    cfg = _cfg(tmp_path, method)
    ds = utils.make_dataset(cfg)
    torch.manual_seed(0)
    policy, _, _ = utils.make_policy(method, ds, cfg, seed=0)
    vinn, _, _ = utils.make_policy("vinn", ds, cfg, seed=0)
    rows = torch.arange(0, 300, 7)
    obs = ds.obs[rows] + 0.01
    if method == "bet_interp":
        from torchrl_mcnn.data.windows import EpisodeWindows

        window = EpisodeWindows(ds.data, TINY_BET["window"])[rows]["observation_window"] + 0.01
        td = TensorDict({"observation_window": window}, rows.shape)
        obs = window[:, -1]
    else:
        td = TensorDict({"observation": obs}, rows.shape)
    want = vinn(TensorDict({"observation": obs}, rows.shape))["action"].clamp(-1, 1)
    zero = utils.backbone_variant(policy, ds, cfg, lamda=0.0, k=10)
    torch.testing.assert_close(zero(td.clone())["action"], want)
    assert zero.blend.k == 10 and zero is not policy
    far = utils.backbone_variant(policy, ds, cfg, lamda=1e9, k=10)
    near = utils.backbone_variant(policy, ds, cfg, lamda=1e9, k=1)
    utils.reseed_policy(far)
    torch.manual_seed(1)
    got = far(td.clone())["action"]
    utils.reseed_policy(near)
    torch.manual_seed(1)
    torch.testing.assert_close(got, near(td.clone())["action"])


def test_wrapper_variant_errors_equal_each_candidate_scored_alone_with_one_policy_call(datasets_path, tmp_path):
    """Holdout scoring of an action-blended variant: every (k, lambda) from one run of the wrapped policy, with the
    errors policy_action_error gives each candidate scored on its own (a reseeded Diffusion-BC eps policy)."""
    cfg = _cfg(tmp_path, "diffusion_bc_interp")
    cfg["interp"].update(ks=[1, 4], lambdas=[0.0, 0.3, 3.0, 1.0e9])
    ds = utils.make_dataset(cfg)
    torch.manual_seed(0)
    policy, _, _ = utils.make_policy("diffusion_bc_interp", ds, cfg, seed=0)
    low, high = utils._action_bounds(ds)
    _, _, _, _, sub, rows = next(utils._holdout_folds(ds, cfg, seed=0))  # memories: the other episodes' points
    rows = rows[::5]
    candidates = utils.variant_candidates(cfg)
    variants = {k: utils.backbone_variant(policy, sub, cfg, lamda=0.0, k=k) for k, _ in candidates}
    want = {}
    for k, lam in candidates:
        utils._set_lamda(variants[k], lam)
        want[utils.candidate_key(k, lam, 7)] = utils.policy_action_error(variants[k], ds, rows, low, high, batch=50)
    calls = []
    policy.register_forward_hook(lambda *a: calls.append(1))
    got = utils.wrapper_variant_errors(variants, candidates, ds, rows, low, high, step=7, batch=50)
    assert len(calls) == math.ceil(rows.numel() / 50)  # once per batch of rows, not once per candidate
    assert got.keys() == want.keys() and len(got) == len(candidates) == 7  # one k at 1e9
    for key in want:
        assert got[key] == pytest.approx(want[key], rel=1e-6, abs=1e-9), key
    assert len(set(round(v, 9) for v in got.values())) > 2  # the candidates do differ
    other, _, _ = utils.make_policy("diffusion_bc_interp", ds, cfg, seed=1)
    mixed = {1: variants[1], 4: utils.backbone_variant(other, sub, cfg, lamda=0.0, k=4)}
    with pytest.raises(ValueError, match="must wrap one policy"):
        utils.wrapper_variant_errors(mixed, candidates, ds, rows, low, high, step=7)


@pytest.mark.parametrize("method", ["mcnn_diffusion", "bet"])
def test_resume_gives_the_same_weights(datasets_path, tmp_path, method):
    cfg = _cfg(tmp_path, method)
    ds = utils.make_dataset(cfg)

    def fresh():
        torch.manual_seed(0)
        policy, loss, _ = utils.make_policy(method, ds, cfg, seed=0)
        return policy, loss, utils.make_replay_buffer(ds, cfg, method)

    kw = dict(steps=12, lr=1e-3, checkpoint_interval=5, progress=False, **utils.backbone_optimizer(cfg, method))
    policy_a, loss_a, rb_a = fresh()
    torch.manual_seed(123)
    utils.train_policy(policy_a, loss_a, rb_a, run_dir=tmp_path / "a", **kw)
    policy_b, loss_b, rb_b = fresh()
    torch.manual_seed(123)
    utils.train_policy(policy_b, loss_b, rb_b, run_dir=tmp_path / "b", max_steps_this_call=7, **kw)
    saved = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert saved["step"] == 7
    torch.manual_seed(999)  # the checkpoint restores the RNG
    policy_c, loss_c, rb_c = fresh()
    utils.train_policy(policy_c, loss_c, rb_c, run_dir=tmp_path / "b", **kw)
    state_a, state_c, state_0 = policy_a.state_dict(), policy_c.state_dict(), fresh()[0].state_dict()
    assert state_a.keys() == state_c.keys()
    moved = False
    for k, a in state_a.items():
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, state_c[k]), k
            moved |= a.is_floating_point() and not torch.equal(a, state_0[k])
    assert moved  # training changed the weights, so the comparison is not between two initial networks


def test_loss_total_sums_every_loss_entry_and_refuses_none():
    from tensordict import TensorDict

    out = TensorDict({"loss_bin": torch.tensor(2.0), "loss_offset": torch.tensor(0.5), "offset_mse": torch.tensor(9.0)})
    assert float(utils.loss_total(out)) == 2.5
    with pytest.raises(KeyError, match="no 'loss_\\*' entry.*offset_mse"):
        utils.loss_total(TensorDict({"offset_mse": torch.tensor(1.0)}))


def test_backbone_config_errors_name_the_key(tmp_path):
    cfg = _cfg(tmp_path, "bet")
    cfg["backbone"]["n_layers"] = 2  # a typo of n_layer
    with pytest.raises(ValueError, match="'backbone.n_layers' is not a setting of backbone 'bet'.*n_layer"):
        utils.validate_config(cfg)
    cfg = _cfg(tmp_path, "mcnn_diffusion")
    with pytest.raises(ValueError, match="'backbone' is 'diffusion', but method=bet needs backbone=bet"):
        utils.validate_config({**cfg, "method": "bet"})
    cfg["backbone"]["num_steps"] = 0
    with pytest.raises(ValueError, match="'backbone.num_steps' must be a positive integer"):
        utils.validate_config(cfg)
    cfg = _cfg(tmp_path, "bet", backbone={**_cfg(tmp_path, "bet")["backbone"], "n_embd": 30, "n_head": 4})
    with pytest.raises(ValueError, match="'backbone.n_embd'.*multiple of the number of heads"):
        utils.validate_config(cfg)
    cfg = _cfg(tmp_path, "bet")
    cfg["backbone"]["lamda"] = -1.0
    with pytest.raises(ValueError, match="'backbone.lamda' must be a finite number >= 0"):
        utils.validate_config(cfg)
    cfg = _cfg(tmp_path, "bet_interp")
    cfg["select"].update(mode="holdout", criterion="closed_loop")
    with pytest.raises(ValueError, match="'select.criterion' is 'closed_loop'.*bet_interp.*select.criterion=action_error"):
        utils.validate_config(cfg)
    cfg["select"]["criterion"] = "action_error"
    utils.validate_config(cfg)  # holdout selection of a backbone variant: (k, lambda, step) by held-out action error
    with pytest.raises(ValueError, match="Config key 'backbone' is 'gpt'; the groups are bet, diffusion, mlp"):
        utils.apply_backbone({}, "gpt")
    plain = _cfg(tmp_path, "bet")
    plain.pop("backbone")  # a config from before the groups
    with pytest.raises(ValueError, match="'backbone' is missing: method=bet needs backbone=bet"):
        utils.validate_config(plain)


def test_hydra_groups_compose_and_the_default_is_unchanged():
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(RECIPE), version_base=None):
        default = OmegaConf.to_container(compose(config_name="config"), resolve=True)
        bet = OmegaConf.to_container(compose(config_name="config", overrides=["method=bet", "backbone=bet"]))
        diff = OmegaConf.to_container(compose(config_name="config", overrides=[
            "method=mcnn_diffusion", "backbone=diffusion", "backbone.num_steps=3"]))
        typo = OmegaConf.to_container(compose(config_name="config", overrides=[
            "method=bet", "backbone=bet", "+backbone.windows=4"]))
    plain = yaml.safe_load((RECIPE / "config.yaml").read_text())
    assert default["backbone"] == {"name": "mlp"} and default["optim"] == plain["optim"]
    assert default["interp"]["lambdas"][-1] == 1e9 == plain["interp"]["lambdas"][-1]
    assert (bet["backbone"]["n_layer"], bet["backbone"]["n_head"], bet["backbone"]["n_embd"]) == (6, 6, 120)
    assert bet["backbone"]["window"] == 10 and bet["backbone"]["num_bins"] == 64 and bet["backbone"]["gamma"] == 2.0
    assert bet["optim"]["lr"] == 5.5e-5 and bet["optim"]["steps"] == plain["optim"]["steps"]
    assert diff["backbone"]["num_steps"] == 3 and diff["backbone"]["lamda"] == 10.0
    for cfg in (default, bet, diff):
        utils.validate_config(cfg)
    with pytest.raises(ValueError, match="'backbone.windows' is not a setting of backbone 'bet'"):
        utils.validate_config(typo)


def test_bet_and_bet_interp_train_the_same_network(datasets_path, tmp_path):
    """What lets the benchmark train one BeT for both rows: the same seed gives the same weights after training."""
    cfg = _cfg(tmp_path, "bet")
    ds = utils.make_dataset(cfg)
    weights = []
    for method in ("bet", "bet_interp"):
        torch.manual_seed(0)
        policy, loss, _ = utils.make_policy(method, ds, {**cfg, "method": method}, seed=0)
        utils.train_policy(policy, loss, utils.make_replay_buffer(ds, cfg, method), steps=6, lr=1e-3, progress=False,
                           **utils.backbone_optimizer(cfg, method))
        weights.append(policy.state_dict())
    assert weights[0].keys() == weights[1].keys()
    for k in weights[0]:
        assert torch.equal(weights[0][k], weights[1][k]), k


def test_bet_sampling_setting_reaches_the_actor_and_bad_values_name_the_key(datasets_path, tmp_path):
    cfg = _cfg(tmp_path, "bet")
    assert cfg["backbone"]["sampling"] == "sample"  # the official multinomial draw is the default
    ds = utils.make_dataset(cfg)
    obs = ds.obs[:3 * 4].reshape(4, 3, -1)
    from tensordict import TensorDict

    actions = {}
    for mode in ("sample", "argmax"):
        for seed in (0, 1):
            c = {**cfg, "backbone": {**cfg["backbone"], "sampling": mode}}
            utils.validate_config(c)
            torch.manual_seed(0)
            policy, _, _ = utils.make_policy("bet", ds, c, seed=0)
            assert policy.sampler.sampling == mode
            policy.eval().set_seed(seed)
            td = TensorDict({policy.network.window_key: obs}, [4])
            actions[(mode, seed)] = policy(td)["action"]
            logits, offsets = policy.network.tokens(td)
            if mode == "argmax":  # the most likely bin's centre plus its offset, whatever the sampler's seed
                k = logits[:, -1].argmax(-1)
                action = policy.sampler.centers[k] + offsets[:, -1][torch.arange(4), k]
                expected = policy.sampler._bounded(policy.sampler.action_scaler.unnormalize(action))
                torch.testing.assert_close(actions[(mode, seed)], expected)
    torch.testing.assert_close(actions[("argmax", 0)], actions[("argmax", 1)])
    assert not torch.equal(actions[("sample", 0)], actions[("sample", 1)])
    # a checkpoint written before the setting existed resumes under the default (rollouts only: like eval.*)
    before = {**cfg, "backbone": {k: v for k, v in cfg["backbone"].items() if k != "sampling"}}
    assert utils.config_differences(before, cfg) == {}
    bad = {**cfg, "backbone": {**cfg["backbone"], "sampling": "greedy"}}
    with pytest.raises(ValueError, match="'backbone.sampling' is 'greedy'; use 'sample'.*or 'argmax'"):
        utils.validate_config(bad)
