"""The recipe's action chunks (network.action_horizon): data, bounds, evaluation with the ensemble, errors."""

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

from torchrl_mcnn.data import action_chunks, load_minari_tensordict  # noqa: E402
from torchrl_mcnn.modules.chunking import ActionChunkPolicy  # noqa: E402


def _cfg(tmp_path, method="mcnn_interp", horizon=3, **over):
    cfg = yaml.safe_load((RECIPE / "config.yaml").read_text())
    cfg.pop("hydra")
    cfg.update(
        task="door-human", run_dir=str(tmp_path / "run"), progress=False, num_episodes=4, method=method,
        optim={"lr": 3e-4, "batch_size": 64, "steps": 40},
        eval={"interval": 0, "episodes": 1, "seed": 1000, "final_episodes": 2},
        checkpoint={"interval": 0, "resume": False},
        logger={"backend": "", "exp_name": "t"},
    )
    cfg["select"].update(interval=20, val_episodes=1, folds=2)
    cfg["interp"].update(ks=[1, 3], lambdas=[0.0, 1e9])
    cfg["network"]["action_horizon"] = horizon
    cfg.update(over)
    return cfg


def test_the_data_holds_each_rows_next_actions_and_the_bounds_repeat(datasets_path, tmp_path):
    ds = utils.make_dataset(_cfg(tmp_path, horizon=4))
    raw = load_minari_tensordict("mcnn/door/human-v0", num_episodes=4)
    assert ds.action_horizon == 4 and ds.action_dim == 28 and ds.act.shape == (raw.shape[0], 4 * 28)
    assert torch.equal(ds.act, action_chunks(raw["action"], raw["episode"], 4).flatten(1))
    low, high = utils._action_bounds(ds)
    assert low.shape == (4 * 28,) and torch.equal(low.reshape(4, 28), low[:28].expand(4, 28))
    plain = utils.make_dataset(_cfg(tmp_path, horizon=1))  # the default: the data as loaded
    assert plain.action_horizon == 1 and torch.equal(plain.act, raw["action"])


def test_chunked_1nn_plays_the_demonstrated_actions_through_the_ensemble(datasets_path, tmp_path, monkeypatch):
    """At a demonstrated state, chunked 1-NN predicts that state's own next actions; the rollout runs the ensemble."""
    ds = utils.make_dataset(_cfg(tmp_path, method="nn1", horizon=3))
    policy, _, _ = utils.make_policy("nn1", ds, _cfg(tmp_path, method="nn1"), seed=0)
    td = policy(TensorDict({"observation": ds.obs[:5]}, [5]))
    assert torch.equal(td["action"], ds.act[:5])  # the 84-value chunk of each row
    seen = []
    real = utils.evaluate

    def spy(p, *a, **k):
        seen.append((p, k["env"]))
        return real(p, *a, **k)

    monkeypatch.setattr(utils, "evaluate", spy)
    result, _ = utils.run_eval(policy, ds, 2, 1000)
    (wrapped, env), = seen
    assert isinstance(wrapped, ActionChunkPolicy) and wrapped.actor is policy and wrapped.horizon == 3
    assert ("ensemble", "sum") in env.observation_spec.keys(True, True)  # the primer, on the env run_eval built
    assert result.episodes == 2


def test_a_shared_env_without_the_primer_is_refused(datasets_path, tmp_path):
    ds = utils.make_dataset(_cfg(tmp_path, method="nn1", horizon=2))
    policy, _, _ = utils.make_policy("nn1", ds, _cfg(tmp_path, method="nn1"), seed=0)
    env = utils.make_env(ds.task)
    try:
        with pytest.raises(ValueError, match="needs the temporal ensemble's state in the env: build it with "
                                             "make_eval_env"):
            utils.run_eval(policy, ds, 1, 1000, env=env)
    finally:
        env.close()
    env = utils.make_eval_env(policy, ds)
    try:
        assert utils.run_eval(policy, ds, 1, 1000, env=env)[0].episodes == 1
    finally:
        env.close()


@pytest.mark.parametrize("mode", ["rollout", "holdout"])
def test_the_variant_trains_selects_and_scores_on_chunks(datasets_path, tmp_path, mode):
    cfg = _cfg(tmp_path, horizon=3)
    cfg["select"]["mode"] = mode
    final = train.run(cfg)
    chosen = final["selection"]["chosen"]
    assert chosen["step"] in (20, 40) and chosen["k"] in (1, 3)
    assert final["episodes"] == 2
    if mode == "holdout":  # the held-out error of the chunk each candidate predicts: 2 steps x 2 ks x 2 lambdas
        errors = final["selection"]["holdout_errors"]
        assert len(errors) == 2 * 2 * 2
        for step in (20, 40):  # lambda 1e9 is the network alone, whatever k is
            assert errors[utils.candidate_key(1, 1e9, step)] == errors[utils.candidate_key(3, 1e9, step)]


@pytest.mark.parametrize(
    ("over", "message"),
    [
        ({"network.action_horizon": 0}, "'network.action_horizon' must be a positive integer"),
        ({"network.action_horizon": 2.5}, "'network.action_horizon' must be a positive integer"),
        ({"network.ensemble_decay": -0.1}, "'network.ensemble_decay' must be a finite number >= 0"),
        ({"network.ensemble_decay": float("nan")}, "'network.ensemble_decay' must be a finite number >= 0"),
        ({"select.mode": "holdout", "select.criterion": "closed_loop"},
         "its dynamics model steps one action at a time"),
        # a list of horizons to choose from
        ({"network.action_horizon": [8]}, "needs at least two distinct positive integers"),
        ({"network.action_horizon": [1, 1]}, "needs at least two distinct positive integers"),
        ({"network.action_horizon": [1, 0]}, "'network.action_horizon' must be a positive integer"),
        ({"network.action_horizon": [1, 8], "select.mode": "holdout"},
         "chosen by validation rollouts, but select.mode is 'holdout'"),
    ],
)
def test_action_horizon_config_errors(tmp_path, over, message):
    cfg = _cfg(tmp_path, horizon=4)
    for key, value in over.items():
        section, name = key.split(".")
        cfg[section][name] = value
    with pytest.raises(ValueError, match=message):
        utils.validate_config(cfg)


def test_a_backbone_method_refuses_chunks(tmp_path):
    cfg = _cfg(tmp_path, method="diffusion_bc", horizon=4)
    utils.apply_backbone(cfg, "diffusion")
    with pytest.raises(ValueError, match="diffusion_bc does not take action chunks; use network.action_horizon=1"):
        utils.validate_config(cfg)
    cfg["network"]["action_horizon"] = 1
    utils.validate_config(cfg)


def test_the_paper_mcnn_remembers_chunks_and_returns_them_at_its_memories(datasets_path, tmp_path):
    cfg = _cfg(tmp_path, method="mcnn", horizon=2)
    ds = utils.make_dataset(cfg)
    policy, loss, bank = utils.make_policy("mcnn", ds, cfg, seed=0)
    assert bank.actions.shape[-1] == 2 * 28  # each memory holds its state's next 2 demonstrated actions
    rows = [int((ds.obs == s).all(-1).nonzero()[0]) for s in bank.observations[:4]]  # memories are dataset points
    td = policy(TensorDict({"observation": bank.observations[:4]}, [4]))
    assert torch.allclose(td["action"], ds.act[rows], atol=1e-5)  # w = 1 at a memory: its chunk, whatever g says
    assert torch.isfinite(utils.loss_total(loss(utils.make_replay_buffer(ds, cfg, "mcnn", bank).sample())))
    _, diag = utils.run_eval(policy, ds, 1, 1000)  # the memory figures of the actor itself, under the ensemble
    assert {"w_train_mean", "w_eval_mean", "raw_beyond_clip_train"} <= set(diag)


def test_a_list_of_horizons_is_chosen_on_validation_and_only_the_choice_meets_the_eval_seeds(
        datasets_path, tmp_path, monkeypatch):
    """network.action_horizon=[1, 3]: each horizon trained and selected in its own folder, scored on the validation
    seeds, the best kept; the eval seeds are played once, by the chosen policy, and give what that horizon's own run
    gives."""
    cfg = _cfg(tmp_path, method="mlp_bc", horizon=[1, 3])
    cfg["select"].update(val_episodes=2, val_seed=50000)
    played = []
    real = utils.run_eval

    def spy(policy, ds, episodes, seed, *a, **k):
        played.append((ds.action_horizon, seed, episodes))
        return real(policy, ds, episodes, seed, *a, **k)

    monkeypatch.setattr(utils, "run_eval", spy)
    final = train.run(cfg)
    choice = final["action_horizon_selection"]
    scores = {int(h): v for h, v in choice["validation_scores"].items()}
    assert set(scores) == {1, 3} and choice["chosen"] == final["action_horizon"]
    best = max(scores.values())
    assert choice["chosen"] == min(h for h, v in scores.items() if v == best)  # the best, a tie: the shorter
    eval_plays = [p for p in played if p[1] == 1000]
    assert eval_plays == [(choice["chosen"], 1000, 2)]  # the eval seeds: once, by the choice
    assert all(seed == 50000 for _, seed, _ in played if seed != 1000)  # everything else: validation seeds
    for h in (1, 3):
        assert json.loads((tmp_path / "run" / f"horizon{h}" / "config.json").read_text())["network"][
            "action_horizon"] == h
    assert json.loads((tmp_path / "run" / "final.json").read_text())["score"] == final["score"]
    # the chosen horizon run on its own (same seed, same data) scores what the choice scored
    alone = _cfg(tmp_path, method="mlp_bc", horizon=choice["chosen"], run_dir=str(tmp_path / "alone"))
    alone["select"].update(val_episodes=2, val_seed=50000)
    monkeypatch.setattr(utils, "run_eval", real)
    solo = train.run(alone)
    assert solo["score"] == pytest.approx(final["score"], abs=1e-6)
    assert solo["selection"]["chosen"] == final["selection"]["chosen"]


def test_a_backbone_refuses_a_horizon_list_with_chunks(tmp_path):
    cfg = _cfg(tmp_path, method="diffusion_bc", horizon=[1, 4])
    utils.apply_backbone(cfg, "diffusion")
    with pytest.raises(ValueError, match="diffusion_bc does not take action chunks"):
        utils.validate_config(cfg)


def test_the_horizons_are_tried_shortest_first_whatever_their_order():
    assert utils.horizon_candidates({"network": {"action_horizon": [8, 1, 4]}}) == [1, 4, 8]
    assert utils.horizon_candidates({"network": {"action_horizon": 8}}) is None


def test_one_run_takes_one_horizon(datasets_path, tmp_path):
    with pytest.raises(ValueError, match=r"'network.action_horizon' is a list \[1, 8\]: one training run takes one"):
        utils.make_dataset(_cfg(tmp_path, horizon=[1, 8]))
