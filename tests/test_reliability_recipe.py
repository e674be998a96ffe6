"""Reliability and security of the offline recipe (issue 8), on small real local Minari datasets.

Safe checkpoints (weights-only loading, no code runs from a tampered file), a default run folder
that stays inside ``outputs/``, the "any Minari id" path for ids the project does not know (dict and
flat observations), refusing to resume with a changed config, a second Ctrl-C that cannot lose the
checkpoint, and config/data validation with errors that name the key.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "mcnn_offline"
sys.path.insert(0, str(RECIPE))
import train  # noqa: E402
import utils  # noqa: E402

MAZE_ID = "user/maze/umaze-v0"  # dict observations, stores an eval_env_spec and reference scores
FLAT_ID = "user/pendulum/random-v0"  # flat observations, a family the project has no task for, no eval_env_spec


def _record_pendulum(dataset_id: str, *, episodes: int = 2, steps: int = 60, nan_at: tuple[int, int] | None = None):
    """A real Minari dataset of uniform-random Pendulum-v1 episodes; ``nan_at=(episode, t)`` poisons one observation."""
    import gymnasium as gym
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(0)
    buffers = []
    for ep in range(episodes):
        obs = [env.reset(seed=ep)[0]]
        acts, rews, terms, truncs = [], [], [], []
        for t in range(steps):
            a = rng.uniform(-2, 2, size=(1,)).astype(np.float32)
            o, r, term, _, _ = env.step(a)
            obs.append(o)
            acts.append(a)
            rews.append(r)
            terms.append(term)
            truncs.append(t == steps - 1)
        obs = np.stack(obs)
        if nan_at is not None and nan_at[0] == ep:
            obs[nan_at[1], 1] = np.nan
        buffers.append(EpisodeBuffer(id=ep, seed=ep, observations=obs, actions=np.stack(acts), rewards=np.array(rews),
                                     terminations=np.array(terms), truncations=np.array(truncs), infos={}))
    minari.create_dataset_from_buffers(
        dataset_id=dataset_id, buffer=buffers, env=env.spec, algorithm_name="uniform random",  # no eval_env
        action_space=env.action_space, observation_space=env.observation_space,
    )
    env.close()
    return dataset_id


@pytest.fixture(scope="module")
def maze_id(datasets_path):
    from torchrl_mcnn.data import build_pointmaze_dataset

    build_pointmaze_dataset("umaze", total_steps=300, eval_episodes=1, progress=False, dataset_id=MAZE_ID)
    return MAZE_ID


@pytest.fixture(scope="module")
def maze_task(datasets_path):
    """A project task, so that the tests of checkpoints, resume and validation do not go through the Minari-id path."""
    from torchrl_mcnn.data import build_pointmaze_dataset

    build_pointmaze_dataset("umaze", total_steps=300, eval_episodes=1, progress=False)
    return "pointmaze-umaze"


@pytest.fixture(scope="module")
def flat_id(datasets_path):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # minari: no eval_env given (it is the data env)
        return _record_pendulum(FLAT_ID)


def _cfg(tmp_path, task, **over):
    """A small config; ``over`` keys may be dotted (``optim.lr``)."""
    cfg = yaml.safe_load((RECIPE / "config.yaml").read_text())
    cfg.pop("hydra")
    cfg.update(task=task, method="mcnn", run_dir=str(tmp_path / "run"), progress=False)
    cfg["optim"].update(batch_size=32, steps=20)
    cfg["network"]["num_cells"] = [32, 32]
    cfg["memory"]["builder"] = "kmeans"
    cfg["eval"].update(interval=0, episodes=1, final_episodes=1)
    cfg["checkpoint"]["interval"] = 10
    cfg["logger"]["backend"] = ""
    cfg["select"]["early_stop"] = False  # the fixed-step path; early stopping's resume has its own tests
    for key, value in over.items():
        *parents, leaf = key.split(".")
        node = cfg
        for p in parents:
            node = node[p]
        node[leaf] = value
    return cfg


def _weights(path: Path) -> dict:
    state = torch.load(path, weights_only=True)
    return {"policy": state["policy"], "optim": state["optim"], "loss": state["loss"], "step": state["step"]}


def _assert_same(a, b, where="") -> None:
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


# ----------------------------------------------------------------------------- 1. checkpoints load weights-only
class _Payload:
    """Unpickling this runs ``touch <path>``."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return os.system, (f"touch {self.path}",)


@pytest.mark.parametrize("writer", ["torch.save", "pickle.dump"])
def test_a_tampered_checkpoint_is_refused_and_runs_nothing(maze_task, tmp_path, writer):
    pwned = tmp_path / "pwned"
    ckpt = tmp_path / "run" / "checkpoint.pt"
    ckpt.parent.mkdir()
    state = {"step": 3, "policy": _Payload(pwned), "history": []}
    if writer == "torch.save":
        torch.save(state, ckpt)
    else:
        ckpt.write_bytes(pickle.dumps(state))
    with pytest.raises(RuntimeError, match=r"Refusing to load checkpoint .*checkpoint\.pt.*could run code"
                                           r".*checkpoint\.resume=false") as err:
        train.run(_cfg(tmp_path, maze_task))
    assert not pwned.exists()
    assert writer != "torch.save" or "GLOBAL posix.system" in str(err.value)  # says what it refused
    # the payload is live: an unsafe load would have run it
    torch.load(ckpt, weights_only=False) if writer == "torch.save" else pickle.loads(ckpt.read_bytes())
    assert pwned.exists()


def test_damaged_foreign_and_old_checkpoints_get_clear_errors(tmp_path):
    import io

    good = io.BytesIO()
    torch.save({"step": 1, "policy": {"w": torch.zeros(3)}}, good)
    cases = {
        "truncated": (good.getvalue()[: len(good.getvalue()) // 2], r"damaged or not a torch file"),
        "empty": (b"", r"damaged or not a torch file"),
        "garbage": (b"hello, not a checkpoint", r"damaged or not a torch file"),
        "foreign": (good.getvalue(), r"is not a checkpoint of this recipe .*it has \['policy', 'step'\]"),
    }
    old = io.BytesIO()  # what the recipe wrote before: numpy's RNG state as a numpy array
    torch.save({"step": 1, "numpy_rng": np.random.get_state()}, old)
    cases["old format"] = (old.getvalue(), r"Refusing to load .*older version of this recipe")
    for name, (data, match) in cases.items():
        path = tmp_path / f"{name}.pt"
        path.write_bytes(data)
        with pytest.raises(RuntimeError, match=match):
            utils.read_checkpoint(path)


def test_a_checkpoint_without_a_config_is_checked_against_config_json(tmp_path):
    run_dir = tmp_path / "run"
    policy = torch.nn.Linear(2, 1)
    utils.save_checkpoint(run_dir / "checkpoint.pt", step=4, policy=policy, loss=None, optim=None, history=[])
    cfg = {"task": "t", "method": "mcnn", "optim": {"lr": 3e-4, "steps": 10}, "progress": True}
    (run_dir / "config.json").write_text(json.dumps(cfg))
    utils.check_resume_config(run_dir / "checkpoint.pt", {**cfg, "optim": {"lr": 3e-4, "steps": 20}, "progress": False})
    with pytest.raises(ValueError, match=r"optim\.lr: 0\.0003 in the checkpoint, 0\.1 now; seed: '<not set>' in the "
                                         r"checkpoint, 0 now"):
        utils.check_resume_config(run_dir / "checkpoint.pt", {**cfg, "optim": {"lr": 0.1, "steps": 10}, "seed": 0})


def test_checkpoints_hold_only_plain_values_and_a_resumed_run_is_bit_identical(maze_task, tmp_path):
    train.run(_cfg(tmp_path, maze_task, run_dir=str(tmp_path / "a"), **{"optim.steps": 30}))
    train.run(_cfg(tmp_path, maze_task, run_dir=str(tmp_path / "b"), **{"optim.steps": 15}))
    # extend the run, evaluating (and logging) on the way: keys that may change on resume
    train.run(_cfg(tmp_path, maze_task, run_dir=str(tmp_path / "b"), progress=True, **{
        "optim.steps": 30, "eval.interval": 10, "logger.backend": "csv", "checkpoint.interval": 7}))
    a, b = _weights(tmp_path / "a" / "checkpoint.pt"), _weights(tmp_path / "b" / "checkpoint.pt")
    assert a["step"] == b["step"] == 30
    _assert_same(a, b)
    state = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert isinstance(state["rng"]["numpy"][1], torch.Tensor) and state["config"]["optim"]["steps"] == 30
    assert [h["step"] for h in state["history"]] == [20, 30]
    assert not list((tmp_path / "b").glob("*.tmp"))


# ----------------------------------------------------------------------------- 2. the default run folder
def test_the_default_run_dir_stays_inside_outputs(tmp_path, monkeypatch):
    cfg = {"task": "mcnn/pointmaze/umaze-v0", "method": "mcnn", "seed": 0}
    assert utils.default_run_dir(cfg) == Path("outputs/mcnn__pointmaze__umaze-v0/mcnn/seed0")
    assert utils.default_run_dir({**cfg, "task": "door-human"}) == Path("outputs/door-human/mcnn/seed0")
    for bad in ("../escape", "../../etc", "a/../../b", "..", "/tmp/abs", "a//b", "a\\..\\b", "", "a/.", "x y"):
        with pytest.raises(ValueError, match=r"Config key 'task' is .*cannot name a folder under outputs/"):
            utils.default_run_dir({**cfg, "task": bad})
    with pytest.raises(ValueError, match=r"'method'"):
        utils.default_run_dir({**cfg, "method": "../mcnn"})
    # through the recipe: nothing is created outside outputs/
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    with pytest.raises(ValueError, match=r"'task'"):
        train.run(_cfg(tmp_path, "../../escape", run_dir=None))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["work"] and not list(work.iterdir())


# ----------------------------------------------------------------------------- 3. any Minari id
@pytest.mark.parametrize("which", ["maze", "flat"])
def test_a_minari_id_the_project_does_not_know_trains_and_evaluates(request, tmp_path, monkeypatch, which):
    dataset_id = request.getfixturevalue(f"{which}_id")
    monkeypatch.chdir(tmp_path)
    cfg = _cfg(tmp_path, dataset_id, run_dir=None, **{"eval.interval": 10})
    task = utils.make_dataset(cfg).task
    final = train.run(cfg)
    run_dir = tmp_path / "outputs" / dataset_id.replace("/", "__") / "mcnn" / "seed0"
    saved = json.loads((run_dir / "final.json").read_text())
    assert saved["episodes"] == 1 and saved["seeds"] == [1000] and [h["step"] for h in saved["history"]] == [10, 20]
    assert 0 < saved["w_train_mean"] <= 1 and "w_eval_mean" in saved
    if which == "maze":  # evaluated in the dataset's eval env: the fixed-goal map, with its reference scores
        assert (task.family, task.env_id, task.horizon) == ("pointmaze", "PointMaze_UMaze-v3", 300)
        assert task.env_kwargs["reset_target"] is False and task.env_kwargs["maze_map"][1][1] == "g"
        assert task.ref_max_score > task.ref_min_score and np.isfinite(final["normalized_mean"])
    else:  # no eval_env_spec: the data env; no reference scores
        assert (task.family, task.env_id, task.horizon, task.success_steps) == ("generic", "Pendulum-v1", 200, None)
        assert np.isnan(final["normalized_mean"]) and final["success_rate"] == 0.0


def test_the_benchmark_runner_plans_eval_episodes_by_the_env_of_any_minari_id(maze_id, flat_id):
    """A PointMaze dataset under any id gets ``--maze-episodes``; other envs ``--adroit-episodes``; a missing id raises."""
    sys.path.insert(0, str(RECIPE.parent))
    import benchmark

    args = benchmark.build_parser().parse_args(["--adroit-episodes", "7", "--maze-episodes", "3"])
    assert [benchmark._eval_episodes(args, t) for t in (maze_id, "pointmaze-medium", flat_id, "door-human")] == [3, 3, 7, 7]
    with pytest.raises(FileNotFoundError, match="user/none/missing-v0"):
        benchmark._eval_episodes(args, "user/none/missing-v0")


def test_a_minari_id_whose_env_is_unknown_or_does_not_match_the_data(flat_id, tmp_path):
    import minari

    ds = minari.load_dataset(flat_id)
    meta = dict(ds.storage.metadata)
    assert "eval_env_spec" not in meta  # the other test evaluated it in its env_spec

    class _Storage:
        metadata = meta

    class _Fake:
        storage = _Storage()

    spec = json.loads(meta["env_spec"])
    meta["eval_env_spec"] = json.dumps({**spec, "id": "NoSuchEnv-v0", "entry_point": "os:system"})
    with pytest.raises(ValueError, match=r"'NoSuchEnv-v0', which is not a registered gymnasium env"):
        utils._task_for_minari_id(flat_id, _Fake())
    meta["eval_env_spec"] = json.dumps({**spec, "id": "MountainCarContinuous-v0", "max_episode_steps": 999})
    task = utils._task_for_minari_id(flat_id, _Fake())
    data = utils.make_dataset(_cfg(tmp_path, flat_id))
    data.task = task
    with pytest.raises(ValueError, match=r"observations of shape \(3,\), but its evaluation env "
                                         r"'MountainCarContinuous-v0' has observations of shape \(2,\)"):
        utils.make_policy("mcnn", data, _cfg(tmp_path, flat_id), seed=0)


# ----------------------------------------------------------------------------- 4. resume with a changed config
@pytest.fixture(scope="module")
def base_run(maze_task, tmp_path_factory):
    """A finished 10-step MCNN run (with its checkpoint), copied by each test that resumes it."""
    tmp = tmp_path_factory.mktemp("base")
    train.run(_cfg(tmp, maze_task, **{"optim.steps": 10}))
    return tmp / "run"


@pytest.mark.parametrize(("key", "value"), [
    ("optim.lr", 1e-3), ("memory.fraction", 0.2), ("network.num_cells", [16]), ("method", "mlp_bc"),
    ("optim.batch_size", 16), ("seed", 1),
])
def test_resuming_with_a_changed_config_is_refused_naming_the_keys(maze_task, base_run, tmp_path, key, value):
    run_dir = tmp_path / "run"
    shutil.copytree(base_run, run_dir)
    before = (run_dir / "config.json").read_text()
    cfg = _cfg(tmp_path, maze_task, **{key: value, "optim.steps": 20})
    now = re.escape(repr(value))
    with pytest.raises(ValueError, match=rf"Cannot resume .*{re.escape(key)}: .* in the checkpoint, {now} now"
                                         r".*checkpoint\.resume=false.*run_dir") as err:
        train.run(cfg)
    assert "optim.steps" not in str(err.value).split("(keys that may")[0]  # extending a run is allowed
    assert (run_dir / "config.json").read_text() == before  # config.json still describes the checkpoint
    assert _weights(run_dir / "checkpoint.pt")["step"] == 10


def test_a_changed_config_starts_over_with_resume_false(maze_task, base_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(base_run, run_dir)
    train.run(_cfg(tmp_path, maze_task, **{"optim.lr": 1e-3, "optim.steps": 5, "checkpoint.resume": False}))
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert state["step"] == 5 and state["config"]["optim"]["lr"] == 1e-3
    assert json.loads((run_dir / "config.json").read_text())["optim"]["lr"] == 1e-3


def test_a_fresh_start_in_a_used_run_dir_chooses_only_among_its_own_snapshots(maze_task, tmp_path):
    """checkpoint.resume=false (or no checkpoint) trains from step 0: the earlier run's snapshots are removed, so
    the early stopping neither fails on them nor picks one; other files in the folder stay."""
    run_dir = tmp_path / "run"
    over = {"select.early_stop": True, "select.interval": 10, "select.val_episodes": 1}
    train.run(_cfg(tmp_path, maze_task, **over, **{"optim.steps": 30}))
    assert sorted(p.name for p in (run_dir / "snapshots").iterdir()) == ["step10.pt", "step20.pt", "step30.pt"]
    (run_dir / "snapshots" / "notes.txt").write_text("mine")
    final = train.run(_cfg(tmp_path, maze_task, **over, **{"optim.steps": 15, "checkpoint.resume": False}))
    assert sorted(p.name for p in (run_dir / "snapshots").iterdir()) == ["notes.txt", "step10.pt", "step15.pt"]
    assert set(final["selection"]["validation_snapshots"]) == {"10", "15"}
    assert final["selection"]["chosen"]["step"] in (10, 15)


# ----------------------------------------------------------------------------- 5. a second Ctrl-C
def test_signals_during_a_step_and_during_the_save_do_not_lose_the_checkpoint(maze_task, tmp_path, monkeypatch):
    cfg = _cfg(tmp_path, maze_task)
    ds = utils.make_dataset(cfg)

    def fresh():
        torch.manual_seed(0)
        policy, loss, _ = utils.make_policy("mlp_bc", ds, cfg, seed=0)
        return policy, loss, utils.make_replay_buffer(ds, cfg, "mlp_bc")

    kw = dict(steps=15, lr=3e-4, checkpoint_interval=0, progress=False)
    policy_a, loss_a, rb_a = fresh()
    torch.manual_seed(7)
    utils.train_policy(policy_a, loss_a, rb_a, run_dir=tmp_path / "a", **kw)

    policy_b, loss_b, rb_b = fresh()
    calls = {"sample": 0, "save": 0}
    sample, save = rb_b.sample, torch.save

    def sample_with_two_signals(*args, **kwargs):  # Ctrl-C twice inside the 7th step
        calls["sample"] += 1
        if calls["sample"] == 7:
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
        return sample(*args, **kwargs)

    def save_with_a_signal(*args, **kwargs):  # and once more while the checkpoint is written
        calls["save"] += 1
        os.kill(os.getpid(), signal.SIGINT)
        return save(*args, **kwargs)

    rb_b.sample = sample_with_two_signals
    monkeypatch.setattr(torch, "save", save_with_a_signal)
    torch.manual_seed(7)
    handler = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        utils.train_policy(policy_b, loss_b, rb_b, run_dir=tmp_path / "b", **kw)
    monkeypatch.undo()
    assert calls["save"] == 1 and _weights(tmp_path / "b" / "checkpoint.pt")["step"] == 7  # the 7th step completed
    assert signal.getsignal(signal.SIGINT) is handler  # restored afterwards

    torch.manual_seed(999)  # the checkpoint restores the RNG
    policy_c, loss_c, rb_c = fresh()
    with pytest.raises(ValueError, match=r"lr=0\.001: it was trained with lr=0\.0003 \(optim\.lr\)"):
        utils.train_policy(policy_c, loss_c, rb_c, run_dir=tmp_path / "b", **{**kw, "lr": 1e-3})
    utils.train_policy(policy_c, loss_c, rb_c, run_dir=tmp_path / "b", **kw)
    _assert_same(_weights(tmp_path / "a" / "checkpoint.pt"), _weights(tmp_path / "b" / "checkpoint.pt"))


def test_a_signal_during_evaluation_stops_it_at_once_and_the_resumed_run_evaluates_that_step(maze_task, tmp_path):
    # CI caught this: a signal during the evaluation at a snapshot step left the snapshot without its validation
    # score, and the resumed run's selection failed with KeyError. The resumed run now evaluates that step first.
    cfg = _cfg(tmp_path, maze_task)
    ds = utils.make_dataset(cfg)

    def fresh():
        torch.manual_seed(0)
        policy, loss, _ = utils.make_policy("mlp_bc", ds, cfg, seed=0)
        return policy, loss, utils.make_replay_buffer(ds, cfg, "mlp_bc")

    def eval_fn(step):  # uses the global RNG, as rollouts may: the resumed run must draw the same numbers
        with torch.no_grad():
            total = float(sum(p.sum() for p in policy.parameters()))
        return {"normalized_mean": total, "draw": torch.rand(()).item()}

    kw = dict(steps=30, lr=3e-4, eval_interval=5, progress=False)
    policy, loss, rb = fresh()
    torch.manual_seed(7)
    expected = utils.train_policy(policy, loss, rb, run_dir=tmp_path / "a", eval_fn=eval_fn, **kw)

    def slow_eval(step):  # an evaluation that would take a minute
        record = eval_fn(step)
        if step == 10:
            torch.rand(5)  # half-way through: RNG drawn that the resumed run must not skip
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(60)
        return record

    policy, loss, rb = fresh()
    torch.manual_seed(7)
    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        utils.train_policy(policy, loss, rb, run_dir=tmp_path / "b", eval_fn=slow_eval, **kw)
    assert time.perf_counter() - t0 < 30
    state = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert state["step"] == 10 and [h["step"] for h in state["history"]] == [5] and state["eval_pending"]

    policy, loss, rb = fresh()
    torch.manual_seed(999)  # the checkpoint restores the RNG from before the interrupted evaluation
    resumed = utils.train_policy(policy, loss, rb, run_dir=tmp_path / "b", eval_fn=eval_fn, **kw)
    assert [h["step"] for h in resumed] == [5, 10, 15, 20, 25, 30]
    for got, want in zip(resumed, expected, strict=True):
        assert (got["normalized_mean"], got["draw"]) == (want["normalized_mean"], want["draw"]), got["step"]
    _assert_same(_weights(tmp_path / "a" / "checkpoint.pt"), _weights(tmp_path / "b" / "checkpoint.pt"))
    assert not torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["eval_pending"]


def test_two_quick_ctrl_c_keep_the_checkpoint_and_the_resumed_run_matches(maze_task, datasets_path, tmp_path):
    run_dir, ref_dir = tmp_path / "run", tmp_path / "ref"
    base = [sys.executable, str(RECIPE / "train.py"), f"task={maze_task}", "method=mlp_bc", "eval.interval=0",
            "progress=false", "logger.backend=csv", "eval.final_episodes=1", "optim.batch_size=64"]
    env = {**os.environ, "MINARI_DATASETS_PATH": str(datasets_path)}
    log_path = tmp_path / "log.txt"
    with open(log_path, "w") as log_file:
        proc = subprocess.Popen(base + [f"run_dir={run_dir}", "optim.steps=1000000", "checkpoint.interval=1000000"],
                                env=env, stdout=log_file, stderr=subprocess.STDOUT, text=True)
        deadline = time.time() + 120
        while "training from step 0" not in log_path.read_text() and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(1)
        proc.send_signal(signal.SIGINT)
        time.sleep(0.002)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    out = log_path.read_text()
    assert proc.returncode != 0 and "interrupted at step" in out, out
    # 130 and a one-line note, unless the second signal lands after the checkpoint, while the process exits
    assert proc.returncode != 130 or "run the same command again to resume" in out, out
    assert "RuntimeError" not in out, out
    step = _weights(run_dir / "checkpoint.pt")["step"]
    assert step > 0
    # the same command resumes; an uninterrupted run of as many steps runs beside it
    procs = {d: subprocess.Popen(base + [f"run_dir={d}", f"optim.steps={step + 5}"], env=env, text=True,
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT) for d in (run_dir, ref_dir)}
    outs = {d: p.communicate(timeout=180)[0] for d, p in procs.items()}
    assert all(p.returncode == 0 for p in procs.values()), outs
    assert f"training from step {step} to {step + 5}" in outs[run_dir]
    assert f"training from step 0 to {step + 5}" in outs[ref_dir]
    _assert_same(_weights(ref_dir / "checkpoint.pt"), _weights(run_dir / "checkpoint.pt"))


# ----------------------------------------------------------------------------- 6. config and data validation
@pytest.mark.parametrize(("key", "value", "match"), [
    ("optim.steps", 0, r"'optim\.steps' must be a positive integer"),
    ("optim.steps", -5, r"'optim\.steps' must be a positive integer"),
    ("optim.steps", 2.5, r"'optim\.steps' must be a positive integer"),
    ("optim.batch_size", 0, r"'optim\.batch_size' must be a positive integer"),
    ("optim.lr", 0.0, r"'optim\.lr' must be a positive finite number"),
    ("optim.lr", float("nan"), r"'optim\.lr' must be a positive finite number"),
    ("checkpoint.interval", -1, r"'checkpoint\.interval' must be an integer >= 0"),
    ("eval.final_episodes", 0, r"'eval\.final_episodes' must be a positive integer"),
    ("num_steps", 0, r"'num_steps' must be a positive integer or null"),
    ("network.num_cells", [64, 0], r"'network\.num_cells' must be a list of positive integers"),
    ("method", "gail", r"'method' is 'gail'; known methods: mcnn"),
    ("device", "banana", r"Config key 'device': Invalid device 'banana'"),
    pytest.param("device", "cuda", r"Config key 'device': device='cuda': CUDA is not available.*device='cpu'",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")),
])
def test_bad_config_values_fail_up_front_naming_the_key(maze_task, tmp_path, key, value, match):
    with pytest.raises(ValueError, match=match):
        train.run(_cfg(tmp_path, maze_task, **{key: value}))
    assert not (tmp_path / "run").exists()


def test_the_command_line_exits_nonzero_on_a_bad_value(maze_task, datasets_path, tmp_path):
    out = subprocess.run([sys.executable, str(RECIPE / "train.py"), f"task={maze_task}", "optim.steps=0",
                          f"run_dir={tmp_path / 'run'}"],
                         env={**os.environ, "MINARI_DATASETS_PATH": str(datasets_path)},
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "'optim.steps' must be a positive integer" in out.stdout + out.stderr


def test_nan_or_inf_training_data_is_refused_naming_the_key_and_row(flat_id, tmp_path):
    from torchrl_mcnn.data import load_minari_tensordict

    td = load_minari_tensordict(flat_id).select("observation", "action", "episode")
    utils.check_finite_data(td, flat_id)  # the real data is fine
    bad = td.clone()
    bad["observation"][37, 1] = float("nan")
    bad["observation"][50, 0] = float("nan")
    with pytest.raises(ValueError, match=r"'observation' holds 2 NaN/inf value\(s\); the first is in row 37 "
                                         r"\(episode 0\), column 1 \(nan\)"):
        utils.check_finite_data(bad, flat_id)
    bad = td.clone()
    bad["action"][75, 0] = float("inf")
    with pytest.raises(ValueError, match=r"'action' holds 1 NaN/inf .* row 75 \(episode 1\), column 0 \(inf\)"):
        utils.check_finite_data(bad, flat_id)
    # a dataset recorded with a NaN: MLP-BC stops before training, naming the key
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        nan_id = _record_pendulum("user/pendulum/nan-v0", nan_at=(0, 12))
    with pytest.raises(ValueError, match=r"'observation'.*(NaN|non-finite)"):
        train.run(_cfg(tmp_path, nan_id, method="mlp_bc"))
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
