"""Reliability of the data tools and the evaluation: dataset ids that cannot escape the datasets
root, the loader's checks of real files (NaN, data/metadata shape mismatches), out-of-bounds
actions and unavailable devices in ``evaluate``."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_mcnn.data import (
    build_pointmaze_dataset,
    load_minari_replay_buffer,
    load_minari_tensordict,
    loading,
)
from torchrl_mcnn.data.__main__ import main as cli_main
from torchrl_mcnn.data.loading import delete_local_dataset, validate_dataset_id
from torchrl_mcnn.envs.factory import make_env
from torchrl_mcnn.evaluation import check_policy_output, evaluate, evaluate_many

OBS_SPACE = gym.spaces.Box(-10.0, 10.0, (4,), np.float32)
ACT_SPACE = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


def _buffer(i: int, steps: int, obs_dim: int = 4, act_dim: int = 2, seed: int = 0):
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(seed + i)
    truncations = np.zeros(steps, dtype=bool)
    truncations[-1] = True
    return EpisodeBuffer(
        id=i,
        observations=rng.uniform(-1, 1, (steps + 1, obs_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, (steps, act_dim)).astype(np.float32),
        rewards=rng.standard_normal(steps),
        terminations=np.zeros(steps, dtype=bool),
        truncations=truncations,
    )


def _write(dataset_id: str, buffers, observation_space=OBS_SPACE, action_space=ACT_SPACE):
    """A small real Minari dataset written with minari's own writer (no env needed)."""
    import minari

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # minari warns about the missing env / scores
        return minari.create_dataset_from_buffers(
            dataset_id,
            buffers,
            observation_space=observation_space,
            action_space=action_space,
            algorithm_name="test",
            author="test",
            author_email="test@example.com",
            code_permalink="tests/test_reliability_data.py",
        )


def _tree(path: Path) -> set[str]:
    return {str(p.relative_to(path)) for p in path.rglob("*")}


@pytest.fixture()
def layout(tmp_path, monkeypatch):
    """``tmp/root`` is MINARI_DATASETS_PATH, holding a real dataset ``mcnn/tiny-v0``; ``tmp/outside-v0``
    is a sibling folder outside the root with a sentinel file."""
    root = tmp_path / "root"
    root.mkdir()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    outside = tmp_path / "outside-v0"
    outside.mkdir()
    (outside / "sentinel.txt").write_text("keep me")
    _write("mcnn/tiny-v0", [_buffer(0, 5), _buffer(1, 7)])
    return root, outside


def _no_collection(monkeypatch):
    """Any data collection fails loudly: errors must come before the builder does any work."""
    from torchrl_mcnn.data import pointmaze

    def collect(*args, **kwargs):
        raise AssertionError("the builder started collecting data")

    monkeypatch.setattr(pointmaze, "_collect_stream", collect)


# --------------------------------------------------------------------------- dataset ids


@pytest.mark.parametrize(
    "bad",
    ["../outside-v0", "/tmp/outside-v0", "mcnn", "mcnn/", "a//b-v0", "ns/../../x-v0", "x-v", "x y-v0", ""],
)
def test_validate_dataset_id_refuses(layout, bad):
    root, _ = layout
    with pytest.raises(ValueError) as info:
        validate_dataset_id(bad)
    msg = str(info.value)
    assert repr(bad) in msg and str(root) in msg
    assert "[namespace/]name-vN" in msg


def test_validate_dataset_id_accepts_minari_ids(layout):
    root, _ = layout
    assert (
        validate_dataset_id("mcnn/pointmaze/umaze-v0") == root.resolve() / "mcnn" / "pointmaze" / "umaze-v0"
    )
    assert validate_dataset_id("x-v12") == root.resolve() / "x-v12"


def test_validate_dataset_id_refuses_a_link_out_of_the_root(layout):
    root, outside = layout
    (root / "link-v0").symlink_to(outside, target_is_directory=True)
    with pytest.raises(ValueError, match=r"'link-v0'.*resolves to .*outside-v0.*outside the datasets root"):
        validate_dataset_id("link-v0")
    with pytest.raises(ValueError, match="'link-v0'"):
        delete_local_dataset("link-v0")
    assert (outside / "sentinel.txt").read_text() == "keep me"


@pytest.mark.parametrize("kind", ["relative", "absolute", "namespace"])
def test_cli_force_never_deletes_outside_the_root_or_a_namespace(layout, monkeypatch, kind):
    root, outside = layout
    dataset_id = {"relative": "../outside-v0", "absolute": str(outside), "namespace": "mcnn"}[kind]
    _no_collection(monkeypatch)
    before = _tree(root.parent)
    argv = ["build", "pointmaze-umaze", "--steps", "50", "--eval-episodes", "1", "--no-progress", "--force"]
    with pytest.raises(ValueError) as info:
        cli_main([*argv, "--dataset-id", dataset_id])
    msg = str(info.value)
    assert f"Invalid Minari dataset id {dataset_id!r}" in msg and str(root) in msg
    assert _tree(root.parent) == before  # nothing deleted, nothing created
    assert (outside / "sentinel.txt").read_text() == "keep me"
    assert load_minari_tensordict("mcnn/tiny-v0").shape[0] == 12


@pytest.mark.parametrize("name", ["door-expert", "door-human", "pen-expert"])
def test_cli_force_adroit_checks_the_id_first(layout, monkeypatch, name):
    root, outside = layout
    before = _tree(root.parent)
    with pytest.raises(ValueError, match=r"Invalid Minari dataset id '\.\./outside-v0'"):
        cli_main(["build", name, "--no-progress", "--force", "--dataset-id", "../outside-v0"])
    assert _tree(root.parent) == before


def test_adroit_builders_check_the_id_first(layout):
    from torchrl_mcnn.data.adroit import build_door_human_dataset, build_expert_dataset

    root, outside = layout
    before = _tree(root.parent)
    # no shared data is needed to refuse: the id is checked before anything else
    with pytest.raises(ValueError, match=r"Invalid Minari dataset id '\.\./outside-v0'"):
        build_expert_dataset("door", dataset_id="../outside-v0", force=True, shared_data=root / "nowhere")
    with pytest.raises(ValueError, match="Invalid Minari dataset id 'mcnn'"):
        build_door_human_dataset(dataset_id="mcnn", force=True, shared_data=root / "nowhere")
    assert _tree(root.parent) == before


def test_pointmaze_builder_checks_the_id_before_collecting(layout, monkeypatch):
    root, outside = layout
    _no_collection(monkeypatch)
    before = _tree(root.parent)
    for dataset_id, force in [
        ("../outside-v0", True),
        ("../fresh-v0", False),
        (str(outside), True),
        ("mcnn", True),
    ]:
        with pytest.raises(ValueError, match="Invalid Minari dataset id"):
            build_pointmaze_dataset("umaze", total_steps=50, eval_episodes=1, progress=False,
                                    dataset_id=dataset_id, force=force)  # fmt: skip
    assert _tree(root.parent) == before  # in particular no ../fresh-v0 and no empty folder


def test_force_refuses_a_folder_that_is_not_a_dataset(layout, monkeypatch):
    root, _ = layout
    folder = root / "ns" / "notes-v0"
    folder.mkdir(parents=True)
    (folder / "sentinel.txt").write_text("keep me")
    _no_collection(monkeypatch)
    with pytest.raises(ValueError, match=r"Refusing to delete .*'ns/notes-v0'.*no data/metadata.json"):
        cli_main(["build", "pointmaze-umaze", "--no-progress", "--force", "--dataset-id", "ns/notes-v0"])
    assert (folder / "sentinel.txt").read_text() == "keep me"


def test_delete_local_dataset(layout):
    root, _ = layout
    assert delete_local_dataset("mcnn/other-v0") is False
    with pytest.raises(FileNotFoundError, match="'mcnn/other-v0'"):
        delete_local_dataset("mcnn/other-v0", missing_ok=False)
    assert delete_local_dataset("mcnn/tiny-v0") is True
    assert not (root / "mcnn" / "tiny-v0").exists() and (root / "mcnn").is_dir()


def test_force_rebuilds_a_real_dataset_under_a_custom_id(layout):
    root, _ = layout
    argv = ["build", "pointmaze-umaze", "--steps", "120", "--eval-episodes", "1", "--no-progress"]
    assert cli_main([*argv, "--dataset-id", "test/maze-v0"]) == 0
    assert cli_main([*argv[:2], "--steps", "150", *argv[4:], "--force", "--dataset-id", "test/maze-v0"]) == 0
    assert load_minari_tensordict("test/maze-v0").shape[0] == 150


# --------------------------------------------------------------------------- loader checks


def test_clean_dataset_loads_its_values(layout):
    import minari

    td = load_minari_tensordict("mcnn/tiny-v0")
    episodes = list(minari.load_dataset("mcnn/tiny-v0").iterate_episodes())
    np.testing.assert_array_equal(
        td["observation"].numpy(), np.concatenate([e.observations[:-1] for e in episodes])
    )
    np.testing.assert_array_equal(td["action"].numpy(), np.concatenate([e.actions for e in episodes]))


def _with(i, steps, field, index, value, **kw):
    buf = _buffer(i, steps, **kw)
    getattr(buf, field)[index] = value
    return buf


@pytest.mark.parametrize("fallback", [False, True], ids=["h5py", "iterate_episodes"])
@pytest.mark.parametrize(
    ("field", "index", "value", "key", "step"),
    [
        ("observations", (3, 2), np.nan, "observation", 3),
        ("observations", (6, 0), -np.inf, "observation", 6),
        ("actions", (4, 1), np.nan, "action", 4),
        ("rewards", 2, np.inf, "reward", 2),
    ],
)
def test_non_finite_values_name_dataset_episode_key_and_step(
    layout, monkeypatch, fallback, field, index, value, key, step
):
    _write("test/bad-v0", [_buffer(0, 5), _with(1, 8, field, index, value)])
    if fallback:
        monkeypatch.setattr(loading, "_plain_space", lambda space: False)
    with pytest.raises(ValueError) as info:
        load_minari_tensordict("test/bad-v0")
    msg = str(info.value)
    assert f"Minari dataset 'test/bad-v0', episode 1, key '{key}'" in msg
    assert "NaN/inf" in msg and f"first at step {step}" in msg
    # the other episode alone is fine
    assert load_minari_tensordict("test/bad-v0", episode_indices=[0]).shape[0] == 5


def test_nan_in_a_dict_observation_names_the_leaf(layout):
    space = gym.spaces.Dict(
        {
            "achieved_goal": gym.spaces.Box(-5, 5, (2,), np.float64),
            "observation": gym.spaces.Box(-5, 5, (4,), np.float64),
        }
    )
    from minari.data_collector import EpisodeBuffer

    obs = {"achieved_goal": np.zeros((6, 2)), "observation": np.zeros((6, 4))}
    obs["achieved_goal"][2, 1] = np.nan
    buf = EpisodeBuffer(id=0, observations=obs, actions=np.zeros((5, 2), np.float32), rewards=np.zeros(5),
                        terminations=np.zeros(5, bool), truncations=np.r_[np.zeros(4, bool), True])  # fmt: skip
    _write("test/dict-v0", [buf], observation_space=space)
    with pytest.raises(
        ValueError, match=r"'test/dict-v0', episode 0, key 'observation/achieved_goal'.*first at step 2"
    ):
        load_minari_tensordict("test/dict-v0")


@pytest.mark.parametrize(
    ("kwargs", "key", "found", "expected"),
    [
        ({"obs_dim": 5}, "observation", "(8, 5)", "(4,)"),
        ({"act_dim": 3}, "action", "(7, 3)", "(2,)"),
    ],
)
def test_data_shape_disagreeing_with_the_metadata_space(layout, kwargs, key, found, expected):
    # minari 0.5.4 writes such a dataset without complaint; the loader used to return [N, 5] observations.
    _write("test/shape-v0", [_buffer(0, 7, **kwargs)])
    with pytest.raises(ValueError) as info:
        load_minari_tensordict("test/shape-v0")
    msg = str(info.value)
    assert f"Minari dataset 'test/shape-v0', episode 0, key '{key}'" in msg
    assert f"shape {found}" in msg and f"says {expected} per step" in msg and "rebuild" in msg


def test_shape_mismatch_in_a_built_dataset_edited_with_h5py(layout):
    """A real built PointMaze file whose observation leaf was rewritten with a wrong width."""
    import h5py

    root, _ = layout
    ds = build_pointmaze_dataset(
        "umaze", total_steps=120, eval_episodes=1, dataset_id="test/maze-v0", progress=False
    )
    with h5py.File(Path(ds.storage.data_path) / "main_data.hdf5", "r+") as f:
        group = f["episode_0"]["observations"]
        data = group["desired_goal"][()]
        del group["desired_goal"]
        group["desired_goal"] = np.concatenate([data, data[:, :1]], axis=1)
    with pytest.raises(
        ValueError, match=r"'test/maze-v0', episode 0, key 'observation/desired_goal'.*says \(2,\)"
    ):
        load_minari_tensordict("test/maze-v0")


# --------------------------------------------------------------------------- evaluate: action bounds


def _policy(fn, extra_keys=()):
    return TensorDictModule(fn, in_keys=["observation", *extra_keys], out_keys=["action"])


def test_out_of_bounds_action_raises_naming_bounds_value_and_step():
    def act(obs, step):  # in bounds for 5 steps, then 1.5 on the second entry
        a = torch.zeros(*obs.shape[:-1], 2)
        a[..., 1] = torch.where(step >= 5, 1.5, 0.0).reshape(a[..., 1].shape)
        return a

    with pytest.raises(ValueError) as info:
        evaluate(_policy(act, ["step_count"]), "pointmaze-umaze", episodes=1, seed=4)
    msg = str(info.value)
    assert "outside the env's action bounds at step 5 of episode 0 (seed 4)" in msg
    assert "action[1] = 1.5 is not in [-1, 1]" in msg and "low=-1, high=1" in msg


def test_below_the_lower_bound_on_adroit():
    with pytest.raises(ValueError, match=r"action\[0\] = -1.01 is not in \[-1, 1\].*1 of 28 entries"):
        evaluate(_policy(lambda o: torch.cat([torch.full((*o.shape[:-1], 1), -1.01), torch.zeros(*o.shape[:-1], 27)], -1)),
                 "door-human", episodes=1)  # fmt: skip


def test_bounds_tolerance_accepts_rounding_only():
    env = make_env("pointmaze-umaze")
    check_policy_output(TensorDict(action=torch.tensor([1.0, -1.0])), env)
    check_policy_output(TensorDict(action=torch.tensor([1.0 + 5e-7, -1.0 - 5e-7])), env)
    with pytest.raises(ValueError, match="outside the env's action bounds"):
        check_policy_output(TensorDict(action=torch.tensor([1.0 + 1e-5, 0.0])), env)
    with pytest.raises(ValueError, match="action_bounds must be"):
        check_policy_output(TensorDict(action=torch.zeros(2)), env, action_bounds="clip")
    env.close()


def test_out_of_bounds_warn_once_per_episode_and_ignore():
    big = _policy(lambda o: torch.full((*o.shape[:-1], 2), 2.0))
    with pytest.warns(UserWarning, match="outside the env's action bounds at step 0") as record:
        result = evaluate(big, "pointmaze-umaze", episodes=2, seed=0, action_bounds="warn")
    assert result.lengths == [300, 300]
    assert len([w for w in record if "action bounds" in str(w.message)]) == 2  # one per episode
    with warnings.catch_warnings(record=True) as quiet:
        warnings.simplefilter("always")
        assert evaluate(big, "pointmaze-umaze", episodes=1, action_bounds="ignore").lengths == [300]
    assert not [w for w in quiet if "action bounds" in str(w.message)]
    with pytest.raises(ValueError, match="action_bounds must be"):
        evaluate(big, "pointmaze-umaze", episodes=1, action_bounds="clip")


# --------------------------------------------------------------------------- devices


@pytest.fixture()
def no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_cuda_without_cuda_is_a_clear_error(no_cuda, layout):
    zero = _policy(lambda o: torch.zeros(*o.shape[:-1], 2))
    for call in (
        lambda: evaluate(zero, "pointmaze-umaze", episodes=1, device="cuda"),
        lambda: evaluate_many({"zero": zero}, "pointmaze-umaze", episodes=1, device="cuda:0"),
        lambda: load_minari_replay_buffer("mcnn/tiny-v0", device="cuda"),
    ):
        with pytest.raises(ValueError, match=r"CUDA is not available on this machine; pass device='cpu'"):
            call()
    with pytest.raises(ValueError, match="Invalid device 'gpu0'"):
        evaluate(zero, "pointmaze-umaze", episodes=1, device="gpu0")
    assert os.environ["MINARI_DATASETS_PATH"]  # the layout fixture only provides the dataset
