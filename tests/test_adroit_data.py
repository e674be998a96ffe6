"""Adroit Minari datasets built from the hand_dapg files: door-human replay and DAPG expert sampling."""

from __future__ import annotations

import json

import gymnasium as gym
import minari
import numpy as np
import pytest

from torchrl_mcnn.data.adroit import (
    build_door_human_dataset,
    build_expert_dataset,
    episode_success,
    evaluate_dapg_policy,
    load_door_demos,
    make_adroit_env,
)
from torchrl_mcnn.data.mjrl_policy import load_dapg_policy
from torchrl_mcnn.tasks import ADROIT_REF_SCORES, SHARED_DATA_ENV_VAR, TASKS


@pytest.fixture()
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


@pytest.fixture(scope="module")
def door_human(shared_dir, tmp_path_factory):
    """The door-human dataset, built once in a temporary MINARI_DATASETS_PATH."""
    root = tmp_path_factory.mktemp("minari_door_human")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root))
        dataset = build_door_human_dataset(shared_data=shared_dir, progress=False)
        episodes = list(dataset.iterate_episodes())
        yield dataset, episodes


@pytest.fixture(scope="module")
def demos(shared_dir):
    return load_door_demos(shared_dir)


# ----------------------------------------------------------------------------------------------
# door-human
# ----------------------------------------------------------------------------------------------
def test_door_human_counts_and_actions(door_human, demos):
    dataset, episodes = door_human
    assert dataset.spec.dataset_id == TASKS["door-human"].dataset_id
    assert dataset.total_episodes == 25
    assert dataset.total_steps == 6729
    assert [len(ep.actions) for ep in episodes] == [len(d["actions"]) for d in demos]
    for ep, demo in zip(episodes, demos, strict=True):
        assert ep.observations.shape == (len(demo["actions"]) + 1, 39)
        assert np.abs(ep.actions).max() <= 1.0
        np.testing.assert_allclose(ep.actions, np.clip(demo["actions"], -1, 1), atol=1e-6)
        assert ep.truncations[-1] and not ep.truncations[:-1].any() and not ep.terminations.any()
    # the raw demos do exceed the bounds: the clip did something
    assert max(np.abs(d["actions"]).max() for d in demos) > 1.3


def test_door_human_metadata(door_human):
    dataset, _ = door_human
    meta = dataset.storage.metadata
    lo, hi = ADROIT_REF_SCORES["door"]
    assert meta["ref_min_score"] == pytest.approx(lo) and meta["ref_max_score"] == pytest.approx(hi)
    assert json.loads(meta["eval_env_spec"])["max_episode_steps"] == TASKS["door-human"].horizon
    assert dataset.recover_environment(eval_env=True).spec.id == "AdroitHandDoor-v1"
    assert "replayed open loop" in meta["description"] and "clipped to [-1, 1]" in meta["description"]
    assert meta["algorithm_name"] and meta["author"]
    assert meta["source_sha256"].startswith("d6ec9a09")
    np.testing.assert_allclose(minari.get_normalized_score(dataset, np.array([lo, hi])), [0.0, 1.0])


def test_door_human_replay_fidelity_is_measured_and_small(door_human, demos):
    dataset, episodes = door_human
    fid = dataset.storage.metadata["replay_fidelity"]
    # recompute independently from the stored episodes
    t1 = np.mean(
        [
            np.abs(ep.observations[1] - d["observations"][1]).max()
            for ep, d in zip(episodes, demos, strict=True)
        ]
    )
    settled = np.mean(
        [
            np.abs(ep.observations[50 : len(d["observations"])] - d["observations"][50:]).mean()
            for ep, d in zip(episodes, demos, strict=True)
        ]
    )
    assert fid["t1_max_abs"] == pytest.approx(t1)
    assert fid["settled_mean_abs"] == pytest.approx(settled, rel=0.05)  # mean of per-demo means
    # the replay tracks the demos: the error shrinks as the actuators take the arm to the demo pose
    assert 0.1 < fid["t1_max_abs"] < 0.6
    assert fid["settled_mean_abs"] < 0.05
    assert fid["max_abs_by_step"]["30"] < 0.1 < fid["max_abs_by_step"]["1"]


def test_door_human_rewards_come_from_the_env(door_human, demos):
    _, episodes = door_human
    env = make_adroit_env("AdroitHandDoor-v1", 300)
    ep, demo = episodes[3], demos[3]
    env.reset(seed=0, options={"initial_state_dict": demo["init_state_dict"]})
    rewards = [env.step(a)[1] for a in ep.actions[:40]]
    np.testing.assert_allclose(ep.rewards[:40], rewards)
    # about a quarter of the human demos keep the door open for 25 steps
    successes = [episode_success(e.infos["success"][1:], "door-human") for e in episodes]
    assert 3 <= sum(successes) <= 10
    assert len(episodes[0].infos["success"]) == len(episodes[0].actions) + 1


def test_existing_dataset_id_is_refused(door_human, shared_dir):
    dataset, _ = door_human
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(dataset.storage.data_path.parent.parent.parent.parent))
        with pytest.raises(FileExistsError, match="delete_dataset"):
            build_door_human_dataset(shared_data=shared_dir, progress=False)


# ----------------------------------------------------------------------------------------------
# expert datasets
# ----------------------------------------------------------------------------------------------
def _arrays(dataset):
    eps = list(dataset.iterate_episodes())
    return [np.concatenate([getattr(e, k).reshape(len(e.observations) if k == "observations" else len(e.actions), -1)
                            for e in eps]) for k in ("observations", "actions", "rewards")]  # fmt: skip


def test_expert_dataset_is_reproducible_from_its_seed(shared_dir, minari_root):
    a = build_expert_dataset(
        "pen", num_episodes=3, seed=7, shared_data=shared_dir, dataset_id="t/pen/a-v0", progress=False
    )
    b = build_expert_dataset(
        "pen", num_episodes=3, seed=7, shared_data=shared_dir, dataset_id="t/pen/b-v0", progress=False
    )
    c = build_expert_dataset(
        "pen", num_episodes=3, seed=8, shared_data=shared_dir, dataset_id="t/pen/c-v0", progress=False
    )
    for x, y in zip(_arrays(a), _arrays(b), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(_arrays(a)[1], _arrays(c)[1])
    horizon = TASKS["pen-expert"].horizon
    assert horizon == 100
    assert a.total_episodes == 3 and a.total_steps == 3 * horizon
    for ep in a.iterate_episodes():
        assert len(ep.actions) == horizon and ep.observations.shape == (horizon + 1, 45)
        assert ep.truncations[-1] and not ep.terminations.any()
        assert np.abs(ep.actions).max() <= 1.0
    meta = a.storage.metadata
    assert meta["seed"] == 7 and meta["horizon"] == horizon
    assert json.loads(meta["env_spec"])["max_episode_steps"] == horizon
    assert meta["ref_max_score"] == pytest.approx(ADROIT_REF_SCORES["pen"][1])


def test_door_expert_actions_carry_the_policy_noise_and_score_like_the_expert(shared_dir, minari_root):
    ds = build_expert_dataset("door", num_episodes=3, seed=0, shared_data=shared_dir, progress=False)
    assert ds.spec.dataset_id == TASKS["door-expert"].dataset_id
    assert ds.total_steps == 3 * 200
    meta = ds.storage.metadata
    assert meta["dataset_normalized_score"] > 80 and meta["dataset_success_rate"] >= 2 / 3
    policy = load_dapg_policy("door", shared_dir)
    resid = []
    for ep in ds.iterate_episodes():
        mean = policy.mean_action(ep.observations[:-1])
        inside_bounds = np.abs(mean) < 0.9  # away from the clip
        resid.append(np.where(inside_bounds, ep.actions - mean, np.nan))
    resid = np.concatenate(resid)
    enough = (~np.isnan(resid)).sum(axis=0) >= 50  # action dims seen often enough away from the clip
    assert enough.sum() >= 10
    ratio = np.nanstd(resid[:, enough], axis=0) / policy.std.numpy()[enough]
    assert np.median(ratio) == pytest.approx(1.0, abs=0.15)


def test_evaluate_dapg_door_mean_actions(shared_dir):
    res = evaluate_dapg_policy("door", episodes=2, mode="mean", shared_data=shared_dir, progress=False)
    assert res["success_rate"] == 1.0 and res["normalized_score"] > 95
    assert res["horizon"] == 200 and len(res["returns"]) == 2


@pytest.mark.slow
@pytest.mark.parametrize(("task", "min_success"), [("door", 0.95), ("pen", 0.5)])
def test_expert_success_rates_over_20_episodes(shared_dir, task, min_success):
    for mode in ("mean", "sample"):
        res = evaluate_dapg_policy(task, episodes=20, mode=mode, shared_data=shared_dir, progress=False)
        assert res["success_rate"] >= min_success, (mode, res["success_rate"])
        assert res["normalized_score"] > 80, (mode, res["normalized_score"])


# ----------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------
def test_missing_shared_folder_error(tmp_path, minari_root, monkeypatch):
    missing = tmp_path / "no_such_hand_dapg"
    with pytest.raises(FileNotFoundError, match=SHARED_DATA_ENV_VAR) as err:
        build_door_human_dataset(shared_data=missing, progress=False)
    assert str(missing) in str(err.value)
    monkeypatch.setenv(SHARED_DATA_ENV_VAR, str(missing))
    with pytest.raises(FileNotFoundError, match="no_such_hand_dapg"):
        build_expert_dataset("door", num_episodes=1, progress=False)
    assert not minari_root.exists() or not any(minari_root.rglob("*.hdf5"))


def test_missing_file_inside_the_shared_folder(tmp_path, minari_root):
    (tmp_path / "policies").mkdir()
    with pytest.raises(FileNotFoundError, match="door-v0_demos.pickle") as err:
        build_door_human_dataset(shared_data=tmp_path, progress=False)
    assert "incomplete" in str(err.value) and SHARED_DATA_ENV_VAR in str(err.value)
    with pytest.raises(FileNotFoundError, match="pen-v0.pickle"):
        build_expert_dataset("pen", num_episodes=1, shared_data=tmp_path, progress=False)


def test_bad_expert_arguments(shared_dir, minari_root):
    with pytest.raises(ValueError, match="walker"):
        build_expert_dataset("walker", shared_data=shared_dir)
    with pytest.raises(ValueError, match="num_episodes"):
        build_expert_dataset("pen", num_episodes=0, shared_data=shared_dir)
    with pytest.raises(ValueError, match="mode"):
        evaluate_dapg_policy("pen", episodes=1, mode="greedy", shared_data=shared_dir, progress=False)


def test_success_rule():
    assert episode_success(np.r_[np.ones(25), np.zeros(175)].astype(bool), "door-expert")
    assert not episode_success(np.r_[np.ones(24), np.zeros(176)].astype(bool), "door-expert")
    assert episode_success(np.ones(20, dtype=bool), "pen-expert")
    with pytest.raises(ValueError, match="success_steps"):
        episode_success([True], "pointmaze-umaze")


def test_gym_env_is_registered():
    assert gym.spec("AdroitHandPen-v1").max_episode_steps == 200  # the env default; we use D4RL's 100
