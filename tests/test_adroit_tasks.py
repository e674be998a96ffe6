"""All four Adroit tasks: D4RL horizons, success rule and references for hammer and relocate, their
envs and evaluation, and the expert-data builder for any task whose DAPG policy file is given.

The shared hand_dapg folder holds the door and pen policies only, so real builds use those two;
hammer and relocate are tested through their envs, ``evaluate`` and the builder's errors.
"""

from __future__ import annotations

import hashlib

import minari
import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from torchrl_mcnn.data.__main__ import main as data_cli
from torchrl_mcnn.data.adroit import (
    EXPERT_TASKS,
    build_expert_dataset,
    evaluate_dapg_policy,
    expert_policy_path,
)
from torchrl_mcnn.data.registry import DATASETS, build_dataset, dataset_id
from torchrl_mcnn.envs.factory import SUCCESS_KEY, make_env
from torchrl_mcnn.evaluation import episode_success, evaluate
from torchrl_mcnn.tasks import ADROIT_REF_SCORES, SHARED_DATA_ENV_VAR, TASKS, normalized_score

# (task, env id, D4RL horizon, success threshold, obs dim, action dim)
ADROIT = [
    ("door", "AdroitHandDoor-v1", 200, 25, 39, 28),
    ("pen", "AdroitHandPen-v1", 100, 20, 45, 24),
    ("hammer", "AdroitHandHammer-v1", 200, 25, 46, 26),
    ("relocate", "AdroitHandRelocate-v1", 200, 25, 39, 30),
]
# d4rl/infos.py: REF_MIN_SCORE / REF_MAX_SCORE of '<task>-human-v0', which the '-v1' datasets reuse
D4RL_REFS = {
    "door": (-56.512833, 2880.5693087298737),
    "pen": (96.262799, 3076.8331017826877),
    "hammer": (-274.856578, 12794.134825156867),
    "relocate": (-6.425911, 4233.877797728884),
}


@pytest.fixture()
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def _zeros(act_dim):
    return TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], act_dim), ["observation"], ["action"])


def _no_hdf5(root):
    return not root.exists() or not any(root.rglob("*.hdf5"))


# ----------------------------------------------------------------------------------------------
# task specs
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("task", "env_id", "horizon", "steps", "obs_dim", "act_dim"), ADROIT)
def test_expert_task_specs(task, env_id, horizon, steps, obs_dim, act_dim):
    spec = TASKS[f"{task}-expert"]
    assert EXPERT_TASKS[task] == spec.name
    assert (spec.family, spec.env_id, spec.horizon, spec.success_steps) == ("adroit", env_id, horizon, steps)
    assert (spec.ref_min_score, spec.ref_max_score) == D4RL_REFS[task] == ADROIT_REF_SCORES[task]
    assert spec.dataset_id == f"mcnn/{task}/expert-v0"
    lo, hi = D4RL_REFS[task]
    assert normalized_score(spec, lo) == 0.0 and normalized_score(spec, hi) == pytest.approx(100.0)


def test_hammer_and_relocate_expert_datasets_are_registered():
    for task in ("hammer", "relocate"):
        assert f"{task}-expert" in DATASETS and "--policy-path" in DATASETS[f"{task}-expert"]
        assert dataset_id(f"{task}-expert") == f"mcnn/{task}/expert-v0"


@pytest.mark.parametrize("task", ["hammer-expert", "relocate-expert"])
def test_success_rule_boundaries(task):
    assert episode_success(task, [True] * 24 + [False] * 176) == (False, 24)
    assert episode_success(task, [True] * 25 + [False] * 175) == (True, 25)


# ----------------------------------------------------------------------------------------------
# envs and evaluate()
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("task", "env_id", "horizon", "steps", "obs_dim", "act_dim"), ADROIT[2:])
def test_hammer_relocate_envs_and_zero_policy_evaluation(task, env_id, horizon, steps, obs_dim, act_dim):
    env = make_env(f"{task}-expert", seed=0)
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (obs_dim,)
    assert env.action_spec.shape == (act_dim,)
    r = evaluate(_zeros(act_dim), f"{task}-expert", episodes=2, seed=4, env=env, return_rollouts=True)
    env.close()
    assert r.seeds == [4, 5] and r.lengths == [horizon, horizon]
    lo, hi = D4RL_REFS[task]
    for ret, norm, rollout, n, ok in zip(
        r.returns, r.normalized, r.rollouts, r.success_steps, r.successes, strict=True
    ):
        assert ret == pytest.approx(float(rollout["next", "reward"].double().sum()))
        assert norm == pytest.approx(100 * (ret - lo) / (hi - lo))
        assert n == int(rollout["next", SUCCESS_KEY].sum()) and ok == (n >= steps)
    # a hand that does nothing scores near the random policy and solves nothing
    assert r.successes == [False, False] and abs(r.normalized_mean) < 5
    assert r.subtasks_completed is None and r.score == r.normalized_mean


class _TargetOnBall(torch.nn.Module):
    """Zero actions; moves relocate's target site onto the ball before every step, so the env's own
    goal flag (ball within 0.1 of the target) is set on every step."""

    def __init__(self, env):
        super().__init__()
        self.relocate = env.base_env._env.unwrapped

    def forward(self, observation):
        hand = self.relocate
        hand.model.site_pos[hand.target_obj_site_id] = hand.data.xpos[hand.obj_body_id]
        return torch.zeros(*observation.shape[:-1], 30)


def test_relocate_success_counts_the_envs_goal_flag():
    env = make_env("relocate-expert")
    policy = TensorDictModule(_TargetOnBall(env), ["observation"], ["action"])
    r = evaluate(policy, "relocate-expert", episodes=1, seed=0, env=env, return_rollouts=True)
    env.close()
    flags = r.rollouts[0]["next", SUCCESS_KEY]
    assert r.success_steps[0] == int(flags.sum()) >= 190  # the goal flag comes from the env
    assert r.successes == [True]
    assert r.returns[0] > 150 * 10  # relocate pays +10 a step with the ball at the target


# ----------------------------------------------------------------------------------------------
# the builder: policy_path and its errors
# ----------------------------------------------------------------------------------------------
def test_missing_policy_path_is_a_clear_error(tmp_path, minari_root):
    missing = tmp_path / "hammer-v0.pickle"
    with pytest.raises(FileNotFoundError) as err:
        build_expert_dataset("hammer", num_episodes=1, policy_path=missing, progress=False)
    msg = str(err.value)
    assert str(missing) in msg and "policy_path" in msg and "--policy-path" in msg and "hammer" in msg
    with pytest.raises(FileNotFoundError, match="--policy-path"):
        evaluate_dapg_policy(
            "relocate", episodes=1, policy_path=tmp_path / "relocate-v0.pickle", progress=False
        )
    assert _no_hdf5(minari_root)


def test_default_policy_path_names_the_shared_folder(shared_dir, minari_root):
    assert expert_policy_path("door", shared_data=shared_dir) == shared_dir / "policies" / "door-v0.pickle"
    with pytest.raises(FileNotFoundError) as err:
        build_expert_dataset("relocate", num_episodes=1, shared_data=shared_dir, progress=False)
    msg = str(err.value)
    assert str(shared_dir / "policies" / "relocate-v0.pickle") in msg
    assert "['door', 'pen']" in msg and "--policy-path" in msg and SHARED_DATA_ENV_VAR in msg
    assert _no_hdf5(minari_root)


def test_unknown_task_is_refused(shared_dir):
    with pytest.raises(ValueError, match=r"'walker'.*\['door', 'hammer', 'pen', 'relocate'\]"):
        build_expert_dataset("walker", shared_data=shared_dir)


def test_another_tasks_policy_is_refused_before_anything_is_deleted(shared_dir, minari_root):
    door_policy = shared_dir / "policies" / "door-v0.pickle"
    existing = build_expert_dataset(
        "pen", num_episodes=1, shared_data=shared_dir, dataset_id="t/keep/pen-v0", progress=False
    )
    with pytest.raises(
        ValueError, match=r"39-d observations to 28-d actions.*AdroitHandHammer-v1.*46-d.*26-d"
    ):
        build_expert_dataset("hammer", num_episodes=1, policy_path=door_policy, dataset_id="t/keep/pen-v0",
                             force=True, progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="not a relocate policy"):  # same 39-d input, 28 vs 30 actions
        evaluate_dapg_policy("relocate", episodes=1, policy_path=door_policy, progress=False)
    assert (minari_root / "t" / "keep" / "pen-v0" / "data" / "metadata.json").is_file()
    assert existing.total_steps == 100


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_explicit_policy_path_builds_the_same_data_as_the_default(shared_dir, minari_root):
    door_policy = shared_dir / "policies" / "door-v0.pickle"
    default = build_expert_dataset("door", num_episodes=1, seed=3, shared_data=shared_dir,
                                   dataset_id="t/door/default-v0", progress=False)  # fmt: skip
    # no shared folder at all: the file is enough
    explicit = build_expert_dataset("door", num_episodes=1, seed=3, shared_data=minari_root / "nowhere",
                                    policy_path=door_policy, dataset_id="t/door/explicit-v0", progress=False)  # fmt: skip
    (a,), (b,) = list(default.iterate_episodes()), list(explicit.iterate_episodes())
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.observations, b.observations)
    assert len(b.actions) == TASKS["door-expert"].horizon
    meta_a, meta_b = default.storage.metadata, explicit.storage.metadata
    assert meta_a["source_sha256"] == meta_b["source_sha256"] == _sha(door_policy)
    assert meta_a["source_file"] == "policies/door-v0.pickle" and meta_b["source_file"] == "door-v0.pickle"


def test_registry_and_cli_pass_the_policy_path(shared_dir, tmp_path, minari_root):
    missing = tmp_path / "hammer-v0.pickle"
    with pytest.raises(FileNotFoundError, match="--policy-path"):
        build_dataset("hammer-expert", num_episodes=1, policy_path=missing, progress=False)
    with pytest.raises(FileNotFoundError, match=str(missing)):
        data_cli(["build", "hammer-expert", "--policy-path", str(missing), "--no-progress"])
    with pytest.raises(SystemExit, match="--policy-path"):
        data_cli(["build", "door-human", "--policy-path", str(missing)])
    with pytest.raises(SystemExit, match="--policy-path"):
        data_cli(["build", "pointmaze-umaze", "--policy-path", str(missing)])
    assert _no_hdf5(minari_root)
    pen_policy = shared_dir / "policies" / "pen-v0.pickle"
    assert data_cli(["build", "pen-expert", "--episodes", "1", "--policy-path", str(pen_policy),
                     "--dataset-id", "t/pen/cli-v0", "--no-progress"]) == 0  # fmt: skip
    ds = minari.load_dataset("t/pen/cli-v0")
    assert ds.total_steps == TASKS["pen-expert"].horizon and ds.storage.metadata["source_sha256"] == _sha(
        pen_policy
    )
