"""The offline recipe end to end on real data, and its checkpoint/resume path."""

from __future__ import annotations

import json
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
        task="door-human", run_dir=str(tmp_path / "run"), progress=False,
        optim={"lr": 3e-4, "batch_size": 64, "steps": 60},
        eval={"interval": 30, "episodes": 1, "seed": 1000, "final_episodes": 2},
        checkpoint={"interval": 20, "resume": True},
        logger={"backend": "csv", "exp_name": "t"},
    )
    cfg["memory"]["builder"] = "kmeans"
    for k, v in over.items():
        cfg[k] = v
    return cfg


@pytest.mark.parametrize("method", ["mcnn", "mlp_bc", "nn1"])
def test_recipe_runs_end_to_end(datasets_path, tmp_path, method):
    final = train.run(_cfg(tmp_path, method=method))
    saved = json.loads((tmp_path / "run" / "final.json").read_text())
    assert saved["episodes"] == 2 and saved["seeds"] == [1000, 1001]
    assert saved["normalized_mean"] == pytest.approx(final["normalized_mean"])
    if method == "mcnn":
        # two evaluations (eval.interval 30); the early stopping's snapshot at step 60 is scored on validation seeds
        assert [h["step"] for h in saved["history"] if "score" in h] == [30, 60] and 0 < saved["w_train_mean"] <= 1
        assert saved["selection"]["chosen"] == {"step": 60}
        assert {"w_eval_mean", "w_eval_gt_001", "w_eval_gt_05", "d_eval_median"} <= set(saved)
        assert list((tmp_path / "run").rglob("*.csv"))  # the CSV logger wrote scalars


def test_resume_takes_exactly_the_same_steps(datasets_path, tmp_path):
    cfg = _cfg(tmp_path)
    ds = utils.make_dataset(cfg)

    def fresh():
        torch.manual_seed(0)
        policy, loss, bank = utils.make_policy("mcnn", ds, cfg, seed=0)
        return policy, loss, utils.make_replay_buffer(ds, cfg, "mcnn", bank=bank)

    kw = dict(steps=50, lr=3e-4, checkpoint_interval=10, progress=False)
    policy_a, loss_a, rb_a = fresh()
    torch.manual_seed(123)
    utils.train_policy(policy_a, loss_a, rb_a, run_dir=tmp_path / "a", **kw)

    policy_b, loss_b, rb_b = fresh()
    torch.manual_seed(123)
    utils.train_policy(policy_b, loss_b, rb_b, run_dir=tmp_path / "b", max_steps_this_call=23, **kw)
    assert torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["step"] == 23
    torch.manual_seed(999)  # whatever happens in between, the checkpoint restores the RNG
    policy_c, loss_c, rb_c = fresh()
    utils.train_policy(policy_c, loss_c, rb_c, run_dir=tmp_path / "b", **kw)
    assert int(loss_c.step) == int(loss_a.step) == 50
    for (k, a), (_, c) in zip(policy_a.state_dict().items(), policy_c.state_dict().items(), strict=True):
        assert torch.equal(a, c) if isinstance(a, torch.Tensor) else a == c, k  # extra state (squash) is a dict


def test_memory_diagnostics_on_a_sample_of_the_training_data(datasets_path, tmp_path):
    cfg = _cfg(tmp_path)
    ds = utils.make_dataset(cfg)
    torch.manual_seed(0)
    policy, _, _ = utils.make_policy("mcnn", ds, cfg, seed=0)
    lam = policy.blend.lamda
    full = utils.memory_diagnostics(None, policy, ds, sample=10**9)
    w_all = torch.exp(-lam * policy.memory_bank.lookup(ds.obs).distance)
    assert full["w_train_mean"] == pytest.approx(float(w_all.mean()), rel=1e-6)
    # 500 of the 6729 points, drawn with the fixed seed: the mean over exactly those points
    part = utils.memory_diagnostics(None, policy, ds, sample=500)
    idx = torch.randperm(ds.obs.shape[0], generator=torch.Generator().manual_seed(0))[:500]
    assert part["w_train_mean"] == pytest.approx(float(w_all[idx].mean()), rel=1e-5)
    assert part["w_train_mean"] != pytest.approx(full["w_train_mean"], rel=1e-9)
    # validation-only evaluations skip the figures
    _, diag = utils.run_eval(policy, ds, 1, 1000, diagnostics=False)
    assert diag == {}


def test_unknown_method_and_task(datasets_path, tmp_path):
    with pytest.raises(ValueError, match="Unknown method 'gail'"):
        utils.make_policy("gail", None, {}, seed=0)
    with pytest.raises(FileNotFoundError, match="nope/none-v0"):
        utils.make_dataset(_cfg(tmp_path, task="nope/none-v0"))
    # a task with no local builder points at Minari's D4RL dataset and says how to get it
    with pytest.raises(FileNotFoundError, match=r"D4RL/pen/human-v2.*download=True"):
        utils.make_dataset(_cfg(tmp_path, task="pen-human"))


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])  # Ctrl-C, and a kill
def test_ctrl_c_writes_a_checkpoint_and_the_same_command_resumes(datasets_path, tmp_path, signame):
    import os
    import signal
    import subprocess
    import time

    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(RECIPE / "train.py"), "task=door-human", "method=mlp_bc", f"run_dir={run_dir}",
           "optim.steps=1000000", "eval.interval=0", "checkpoint.interval=1000000", "progress=false",
           "logger.backend=csv", "eval.final_episodes=1"]
    env = {**os.environ, "MINARI_DATASETS_PATH": str(datasets_path)}
    log_path = tmp_path / "log.txt"
    with open(log_path, "w") as log_file:
        proc = subprocess.Popen(cmd, env=env, stdout=log_file, stderr=subprocess.STDOUT, text=True)
        deadline = time.time() + 180
        while "training from step 0" not in log_path.read_text() and time.time() < deadline:
            time.sleep(0.5)
        time.sleep(2)
        proc.send_signal(getattr(signal, signame))
        proc.wait(timeout=60)
    out = log_path.read_text()
    assert proc.returncode != 0, out
    assert "interrupted at step" in out
    step = torch.load(run_dir / "checkpoint.pt", weights_only=True)["step"]
    assert step > 0
    resumed = subprocess.run(cmd[:-4] + [f"optim.steps={step + 5}", "eval.interval=0", "progress=false",
                                         "eval.final_episodes=1"],
                             env=env, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert f"training from step {step} to {step + 5}" in resumed.stdout + resumed.stderr
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["step"] == step + 5

# ----------------------------------------------------------------------------- optim.ema: the moving average of the
# weights (its rule, what evaluation sees, resume, errors)
def _ema_cfg(tmp_path, **over):
    cfg = _cfg(tmp_path, method="mlp_bc", num_episodes=4, optim={"lr": 1e-3, "batch_size": 64, "steps": 40, "ema": 0.9},
               eval={"interval": 0, "episodes": 1, "seed": 1000, "final_episodes": 1},
               checkpoint={"interval": 0, "resume": True}, logger={"backend": "", "exp_name": "t"})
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
    cfg = _ema_cfg(tmp_path)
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
    cfg = _ema_cfg(tmp_path)
    ds = utils.make_dataset(cfg)
    policy, loss, _ = utils.make_policy("mlp_bc", ds, cfg, seed=0)
    rb = utils.make_replay_buffer(ds, cfg, "mlp_bc")
    utils.train_policy(policy, loss, rb, run_dir=tmp_path / "r", steps=2, lr=1e-3, progress=False)
    with pytest.raises(RuntimeError, match="holds no moving average of the weights"):
        utils.train_policy(policy, loss, rb, run_dir=tmp_path / "r", steps=4, lr=1e-3, progress=False,
                           ema_decay=0.9)


def test_the_recipe_refuses_to_resume_with_another_decay(datasets_path, tmp_path):
    cfg = _ema_cfg(tmp_path, optim={"lr": 1e-3, "batch_size": 64, "steps": 20, "ema": 0.9})
    train.run(cfg)
    cfg["optim"]["ema"] = 0.99
    with pytest.raises(ValueError, match="optim.ema"):
        train.run(cfg)


@pytest.mark.parametrize("ema", [1.0, -0.1, True, "0.9"])
def test_optim_ema_config_errors(tmp_path, ema):
    cfg = _ema_cfg(tmp_path)
    cfg["optim"]["ema"] = ema
    with pytest.raises(ValueError, match=r"'optim.ema' must be a number in \[0, 1\)"):
        utils.validate_config(cfg)
