"""The recipe's moving average of the weights (optim.ema): its rule, what evaluation sees, resume, errors."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "mcnn_offline"
sys.path.insert(0, str(RECIPE))
import train  # noqa: E402
import utils  # noqa: E402


def _cfg(tmp_path, **over):
    cfg = yaml.safe_load((RECIPE / "config.yaml").read_text())
    cfg.pop("hydra")
    cfg.update(
        task="door-human", run_dir=str(tmp_path / "run"), progress=False, num_episodes=4, method="mlp_bc",
        optim={"lr": 1e-3, "batch_size": 64, "steps": 40, "ema": 0.9},
        eval={"interval": 0, "episodes": 1, "seed": 1000, "final_episodes": 1},
        checkpoint={"interval": 0, "resume": True},
        logger={"backend": "", "exp_name": "t"},
    )
    cfg["select"].update(interval=20, val_episodes=1)
    cfg.update(over)
    return cfg


@settings(max_examples=25, deadline=None)
@given(decay=st.floats(0.5, 0.999), steps=st.integers(1, 6), seed=st.integers(0, 1000))
def test_the_average_follows_torchs_ema_rule(decay, steps, seed):
    """Against torch's AveragedModel with get_ema_multi_avg_fn, over random weight moves."""
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 2))
    ref = torch.optim.swa_utils.AveragedModel(net, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(decay))
    avg = utils.WeightAverage(net, decay)
    for _ in range(steps):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        avg.update()
        ref.update_parameters(net)
    trained = [p.clone() for p in net.parameters()]
    with avg.applied():
        for p, q in zip(net.parameters(), ref.module.parameters(), strict=True):
            assert torch.allclose(p, q, atol=1e-6)
    for p, t in zip(net.parameters(), trained, strict=True):  # the training weights are back, exactly
        assert torch.equal(p, t)


def test_before_any_update_the_weights_are_used(tmp_path):
    net = torch.nn.Linear(2, 2)
    before = net.weight.clone()
    avg = utils.WeightAverage(net, 0.9)
    with avg.applied():
        assert torch.equal(net.weight, before)
    avg.keep()
    assert torch.equal(net.weight, before)


@pytest.mark.parametrize("decay", [0.0, 1.0, -0.5])
def test_a_decay_outside_the_open_interval_is_refused(decay):
    with pytest.raises(ValueError, match=r"decay must lie in \(0, 1\)"):
        utils.WeightAverage(torch.nn.Linear(2, 2), decay)


def test_training_moves_the_weights_evaluation_sees_their_average_and_resume_keeps_it(datasets_path, tmp_path):
    """Three runs of the recipe's training loop from the same start: without the average, stepped one step a call
    (the weights after every step); with it (decay 0.9); with it, interrupted and resumed. The average changes
    nothing in training, the evaluations and the trained policy see the average of the recorded weights, and the
    resumed run ends where the uninterrupted one does."""
    cfg = _cfg(tmp_path)
    ds = utils.make_dataset(cfg)

    def fresh():
        torch.manual_seed(0)
        policy, loss, _ = utils.make_policy("mlp_bc", ds, cfg, seed=0)
        return policy, loss, utils.make_replay_buffer(ds, cfg, "mlp_bc")

    steps, decay = 8, 0.9
    kw = dict(steps=steps, lr=1e-3, progress=False)
    policy, loss, rb = fresh()
    torch.manual_seed(5)
    weights = []
    for _ in range(steps):  # the plain weights after each step (resume is exact, so this is one run's trajectory)
        utils.train_policy(policy, loss, rb, run_dir=tmp_path / "plain", max_steps_this_call=1, **kw)
        weights.append([p.detach().clone() for p in policy.parameters()])
    expected = [w.clone() for w in weights[0]]
    for w in weights[1:]:
        expected = [decay * e + (1 - decay) * x for e, x in zip(expected, w, strict=True)]

    seen = {}

    def eval_fn(step):
        seen[step] = [p.detach().clone() for p in policy_a.parameters()]
        return {}

    policy_a, loss_a, rb_a = fresh()
    torch.manual_seed(5)
    utils.train_policy(policy_a, loss_a, rb_a, run_dir=tmp_path / "a", ema_decay=decay, eval_fn=eval_fn,
                       eval_interval=steps, **kw)
    for got, want in zip(seen[steps], expected, strict=True):  # the last evaluation: the average
        assert torch.allclose(got, want, atol=1e-6)
    for got, want in zip(policy_a.parameters(), expected, strict=True):  # the trained policy: the average
        assert torch.allclose(got, want, atol=1e-6)
    saved = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)
    trained = [saved["policy"][n] for n, _ in policy_a.named_parameters()]
    for got, want in zip(trained, weights[-1], strict=True):  # the checkpoint trains on from the weights themselves
        assert torch.equal(got, want)

    policy_b, loss_b, rb_b = fresh()
    torch.manual_seed(5)
    utils.train_policy(policy_b, loss_b, rb_b, run_dir=tmp_path / "b", ema_decay=decay, max_steps_this_call=3, **kw)
    policy_c, loss_c, rb_c = fresh()
    torch.manual_seed(77)
    utils.train_policy(policy_c, loss_c, rb_c, run_dir=tmp_path / "b", ema_decay=decay, **kw)
    for got, want in zip(policy_c.parameters(), policy_a.parameters(), strict=True):
        assert torch.equal(got, want)


def test_a_checkpoint_without_the_average_does_not_resume_with_it(datasets_path, tmp_path):
    cfg = _cfg(tmp_path)
    ds = utils.make_dataset(cfg)
    policy, loss, _ = utils.make_policy("mlp_bc", ds, cfg, seed=0)
    rb = utils.make_replay_buffer(ds, cfg, "mlp_bc")
    utils.train_policy(policy, loss, rb, run_dir=tmp_path / "r", steps=2, lr=1e-3, progress=False)
    with pytest.raises(RuntimeError, match="holds no moving average of the weights"):
        utils.train_policy(policy, loss, rb, run_dir=tmp_path / "r", steps=4, lr=1e-3, progress=False,
                           ema_decay=0.9)


def test_the_recipe_refuses_to_resume_with_another_decay(datasets_path, tmp_path):
    cfg = _cfg(tmp_path, optim={"lr": 1e-3, "batch_size": 64, "steps": 20, "ema": 0.9})
    train.run(cfg)
    cfg["optim"]["ema"] = 0.99
    with pytest.raises(ValueError, match="optim.ema"):
        train.run(cfg)


@pytest.mark.parametrize("ema", [1.0, -0.1, True, "0.9"])
def test_optim_ema_config_errors(tmp_path, ema):
    cfg = _cfg(tmp_path)
    cfg["optim"]["ema"] = ema
    with pytest.raises(ValueError, match=r"'optim.ema' must be a number in \[0, 1\)"):
        utils.validate_config(cfg)
