"""Tests of the evaluation envs, :func:`evaluate` and rollout recording, on real MuJoCo envs."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from torchrl_mcnn.data.flatten import flatten_obs_dict
from torchrl_mcnn.envs.factory import SUCCESS_KEY, FlattenObservation, make_env
from torchrl_mcnn.evaluation import EvalResult, episode_success, evaluate, evaluate_many
from torchrl_mcnn.tasks import TASKS, get_task, normalized_score

ACTION_DIMS = {"door-human": 28, "pen-human": 24, "pointmaze-umaze": 2}

# D4RL reference returns as printed in ../shared/data/hand_dapg/README.md (typed in, not imported).
README_REFS = {
    "pen": (96.262799, 3076.8331017826877),
    "door": (-56.512833, 2880.5693087298737),
    "hammer": (-274.856578, 12794.134825156867),
    "relocate": (-6.425911, 4233.877797728884),
}


def constant_policy(dim: int, value: float = 0.0) -> TensorDictModule:
    return TensorDictModule(
        lambda obs: torch.full((*obs.shape[:-1], dim), value), in_keys=["observation"], out_keys=["action"]
    )


def random_policy(dim: int, seed: int = 0) -> TensorDictModule:
    gen = torch.Generator().manual_seed(seed)
    return TensorDictModule(
        lambda obs: torch.rand((*obs.shape[:-1], dim), generator=gen) * 2 - 1,
        in_keys=["observation"],
        out_keys=["action"],
    )


def mlp_policy(obs_dim: int, act_dim: int, seed: int = 0) -> TensorDictModule:
    torch.manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(obs_dim, 32), torch.nn.Tanh(), torch.nn.Linear(32, act_dim), torch.nn.Tanh()
    )
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"])


def maze_controller() -> TensorDictModule:
    """A PD controller towards the goal: observation = achieved_goal, desired_goal, position, velocity."""

    def act(obs: torch.Tensor) -> torch.Tensor:
        return (5.0 * (obs[..., 2:4] - obs[..., 0:2]) - obs[..., 6:8]).clamp(-1, 1)

    return TensorDictModule(act, in_keys=["observation"], out_keys=["action"])


# --------------------------------------------------------------------------- envs


@pytest.mark.parametrize("task", ["door-human", "pen-human", "pointmaze-umaze"])
def test_check_env_specs(task):
    env = make_env(task, seed=0)
    check_env_specs(env, seed=0)
    assert env.observation_spec["observation"].dtype == torch.float32
    assert env.observation_spec[SUCCESS_KEY].dtype == torch.bool
    assert env.action_spec.shape == (ACTION_DIMS[task],)
    env.close()


@pytest.mark.parametrize("task, horizon", [("pen-human", 100), ("door-human", 200), ("pointmaze-umaze", 300)])
def test_rollout_length_is_d4rl_horizon(task, horizon):
    assert get_task(task).horizon == horizon
    env = make_env(task, seed=0)
    td = env.rollout(10_000, constant_policy(ACTION_DIMS[task]))
    assert td.shape == (horizon,)
    assert td["next", "step_count"][-1].item() == horizon
    assert td["next", "truncated"][-1].item() and not td["next", "truncated"][:-1].any()
    env.close()


def test_pointmaze_observation_is_sorted_key_flattening():
    """The env's flat observation equals flatten_obs_dict of the raw gymnasium dict, same seed."""
    task = get_task("pointmaze-umaze")
    env = make_env(task)
    raw = gym.make(task.env_id, **task.env_kwargs)
    for seed in (0, 7):
        obs, _ = raw.reset(seed=seed)
        td = env.reset(seed=seed)
        expected = flatten_obs_dict(obs).astype(np.float32)
        np.testing.assert_array_equal(td["observation"].numpy(), expected)
        # the documented layout: achieved_goal (2), desired_goal (2), observation (4)
        np.testing.assert_array_equal(td["observation"][:2].numpy(), obs["achieved_goal"].astype(np.float32))
        np.testing.assert_array_equal(td["observation"][2:4].numpy(), obs["desired_goal"].astype(np.float32))
        assert "desired_goal" not in td.keys() and "achieved_goal" not in td.keys()
    # single goal for the whole episode (reset_target=False)
    roll = env.rollout(50, maze_controller(), tensordict=env.reset(seed=0), auto_reset=False)
    goals = roll["next", "observation"][:, 2:4]
    assert torch.equal(goals, goals[:1].expand_as(goals))
    raw.close()
    env.close()


def test_flatten_observation_offline_batched_and_nested():
    t = FlattenObservation([("goal", "a"), ("goal", "b"), "observation"])
    td = TensorDict(
        {
            "goal": {"a": torch.ones(5, 2, dtype=torch.float64), "b": torch.full((5, 1, 2), 2.0)},
            "observation": torch.zeros(5, 3),
        },
        batch_size=[5],
    )
    out = t(td)
    assert out["observation"].shape == (5, 7) and out["observation"].dtype == torch.float32
    assert out["observation"][0].tolist() == [1, 1, 2, 2, 0, 0, 0]
    assert "goal" not in out.keys()
    with pytest.raises(KeyError, match="'missing'"):
        FlattenObservation(["missing"])(TensorDict(observation=torch.zeros(3)))


def test_unknown_task_lists_known_tasks():
    with pytest.raises(ValueError, match="Unknown task 'door-humane'") as err:
        make_env("door-humane")
    assert all(name in str(err.value) for name in TASKS)
    with pytest.raises(ValueError, match="pointmaze-umaze"):
        evaluate(constant_policy(28), "nope")


# --------------------------------------------------------------------------- evaluation


def test_random_policy_on_door_scores_near_zero():
    result = evaluate(random_policy(28), "door-human", episodes=5, seed=0)
    assert result.success_rate == 0.0
    assert result.lengths == [200] * 5
    # D4RL's min reference is the return of a random policy: about 0 normalized
    assert abs(result.normalized_mean) < 5.0, result.as_dict()
    assert all(abs(n) < 10.0 for n in result.normalized)


def test_adroit_success_counting_matches_hand_computation():
    """Pen with a do-nothing policy: goal_achieved recomputed from the observations, success > 20 steps."""
    result = evaluate(constant_policy(24), "pen-human", episodes=20, seed=0, return_rollouts=True)
    assert len(result.rollouts) == 20
    by_hand = []
    for rollout, n_flagged in zip(result.rollouts, result.success_steps, strict=True):
        obs = rollout["next", "observation"].double()
        # AdroitHandPen: goal_achieved = |obj_pos - desired_pos| < 0.075 and obj_orien . desired_orien > 0.95
        achieved = (obs[:, 39:42].norm(dim=-1) < 0.075) & ((obs[:, 33:36] * obs[:, 36:39]).sum(-1) > 0.95)
        assert torch.equal(achieved, rollout["next", SUCCESS_KEY].squeeze(-1))
        assert int(achieved.sum()) == n_flagged
        by_hand.append(bool(achieved.sum() >= 20))
    assert result.successes == by_hand
    # the sample has both outcomes, so the rule is exercised (seeds 1, 8, 12 and 19 succeed)
    assert 0 < sum(by_hand) < 20
    assert math.isclose(result.success_rate, sum(by_hand) / 20)


def test_pointmaze_success_is_goal_reached_at_any_step():
    result = evaluate(maze_controller(), "pointmaze-umaze", episodes=4, seed=0, return_rollouts=True)
    for rollout, ok, n in zip(result.rollouts, result.successes, result.success_steps, strict=True):
        obs = rollout["next", "observation"].double()
        reached = (obs[:, 0:2] - obs[:, 2:4]).norm(dim=-1) <= 0.45
        assert int(reached.sum()) == n
        assert ok == bool(reached.any())
    assert sum(result.successes) > 0
    assert result.normalized is None  # PointMaze references come from the dataset metadata


def test_episode_success_rule_boundaries():
    assert episode_success("door-human", torch.tensor([True] * 24 + [False] * 176)) == (False, 24)
    assert episode_success("door-human", torch.tensor([True] * 25)) == (True, 25)
    assert episode_success("pen-human", np.array([True] * 20)) == (True, 20)
    assert episode_success("pen-human", np.array([True] * 19)) == (False, 19)
    assert episode_success("pointmaze-umaze", [False] * 10) == (False, 0)
    assert episode_success("pointmaze-umaze", [False] * 9 + [True]) == (True, 1)


def test_normalized_score_against_readme_references():
    for kind, (lo, hi) in README_REFS.items():
        task = next(t for t in TASKS.values() if t.name.startswith(kind))
        assert (task.ref_min_score, task.ref_max_score) == (lo, hi)
        assert math.isclose(normalized_score(task, lo), 0.0, abs_tol=1e-9)
        assert math.isclose(normalized_score(task, hi), 100.0)
        assert math.isclose(normalized_score(task, (lo + hi) / 2), 50.0)
    # door: a return of 1000 is 100 * (1000 + 56.512833) / (2880.5693087298737 + 56.512833)
    assert math.isclose(normalized_score("door-human", 1000.0), 35.971511, rel_tol=1e-6)


def test_evaluate_normalized_scores_and_overrides():
    policy = constant_policy(28)
    result = evaluate(policy, "door-human", episodes=2, seed=0)
    lo, hi = README_REFS["door"]
    for ret, norm in zip(result.returns, result.normalized, strict=True):
        assert math.isclose(norm, 100 * (ret - lo) / (hi - lo), rel_tol=1e-9)
    assert math.isclose(result.normalized_mean, float(np.mean(result.normalized)))
    maze = evaluate(constant_policy(2), "pointmaze-umaze", episodes=1, seed=0, ref_min=-10.0, ref_max=30.0)
    assert maze.normalized == [100 * (maze.returns[0] + 10.0) / 40.0]


def test_same_seed_same_returns_and_paired_seeds():
    policy = mlp_policy(39, 28, seed=1)
    a = evaluate(policy, "door-human", episodes=3, seed=11)
    b = evaluate(policy, "door-human", episodes=3, seed=11)
    c = evaluate(policy, "door-human", episodes=3, seed=12)
    assert a.seeds == [11, 12, 13]
    assert a.returns == b.returns and a.successes == b.successes
    assert a.returns[1:] == c.returns[:2]  # episode seeds are seed + i
    assert a.returns[0] != a.returns[1]
    many = evaluate_many({"mlp": policy, "zero": constant_policy(28)}, "door-human", episodes=3, seed=11)
    assert many["mlp"].seeds == many["zero"].seeds == a.seeds
    assert many["mlp"].returns == a.returns


def test_eval_result_as_dict_and_rollout_keys():
    def act(obs):
        return torch.zeros(*obs.shape[:-1], 2), obs[..., :1].abs()

    policy = TensorDictModule(act, in_keys=["observation"], out_keys=["action", ("memory", "weight")])
    policy.train()
    result = evaluate(policy, "pointmaze-umaze", episodes=2, seed=3, return_rollouts=True)
    assert policy.training  # the training flag is restored
    assert isinstance(result, EvalResult)
    assert result.rollouts[0]["memory", "weight"].shape == (300, 1)
    d = result.as_dict()
    assert "rollouts" not in d
    assert d["seeds"] == [3, 4] and d["lengths"] == [300, 300] and d["episodes"] == 2
    assert d["mean_return"] == float(np.mean(result.returns)) and d["std_return"] == float(
        np.std(result.returns)
    )
    assert result.rollouts is not None and evaluate(policy, "pointmaze-umaze", episodes=1).rollouts is None


def test_policy_without_action_key():
    policy = TensorDictModule(lambda obs: obs * 2, in_keys=["observation"], out_keys=["act"])
    with pytest.raises(KeyError, match=r"no 'action' entry.*'act'"):
        evaluate(policy, "door-human", episodes=1)


def test_wrong_action_shape():
    with pytest.raises(ValueError, match=r"shape \(27,\).*expects shape \(28,\)"):
        evaluate(constant_policy(27), "door-human", episodes=1)
    batched = TensorDictModule(lambda obs: torch.zeros(4, 28), in_keys=["observation"], out_keys=["action"])
    with pytest.raises(ValueError, match=r"shape \(4, 28\)"):
        evaluate(batched, "door-human", episodes=1)


def test_non_finite_actions_and_bad_arguments():
    with pytest.raises(ValueError, match="not finite"):
        evaluate(constant_policy(28, float("nan")), "door-human", episodes=1)
    calls = {"n": 0}

    def late_nan(obs):
        calls["n"] += 1
        return torch.full((*obs.shape[:-1], 2), float("nan") if calls["n"] > 5 else 0.0)

    policy = TensorDictModule(late_nan, in_keys=["observation"], out_keys=["action"])
    with pytest.raises(ValueError, match=r"not finite at step 5 of episode 0 \(seed 0\)"):
        evaluate(policy, "pointmaze-umaze", episodes=1)
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        evaluate(constant_policy(28), "door-human", episodes=0)


# --------------------------------------------------------------------------- rendering


def test_record_gif_has_expected_frames(tmp_path):
    import imageio.v3 as iio

    from torchrl_mcnn.rendering import record_rollout

    path, n = record_rollout(
        random_policy(28), "door-human", tmp_path / "door.gif", seed=0, max_steps=8, width=80, height=64
    )
    assert path == tmp_path / "door.gif" and path.stat().st_size > 0
    assert n == 9  # reset frame + one per step
    frames = iio.imread(path, index=None)
    assert frames.shape == (9, 64, 80, 3)
    assert frames.std() > 0


def test_record_errors(tmp_path):
    import importlib.util

    from torchrl_mcnn.rendering import record_rollout

    with pytest.raises(ValueError, match=r"supported video formats are \['.gif', '.mp4'\]"):
        record_rollout(constant_policy(28), "door-human", tmp_path / "door.avi", max_steps=2)
    with pytest.raises(ValueError, match="max_steps must be >= 1"):
        record_rollout(constant_policy(28), "door-human", tmp_path / "door.gif", max_steps=0)
    if importlib.util.find_spec("imageio_ffmpeg") is None:
        with pytest.raises(RuntimeError, match="imageio-ffmpeg"):
            record_rollout(constant_policy(28), "door-human", tmp_path / "door.mp4", max_steps=2)
        assert not (tmp_path / "door.mp4").exists()


def test_record_mp4(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    import imageio.v2 as imageio

    from torchrl_mcnn.rendering import record_rollout

    path, n = record_rollout(
        random_policy(2), "pointmaze-umaze", tmp_path / "maze.mp4", max_steps=5, width=64, height=64
    )
    assert n == 6
    assert sum(1 for _ in imageio.get_reader(path)) == 6


@pytest.mark.slow
def test_mlp_policy_door_50_episodes_is_deterministic():
    policy = mlp_policy(39, 28, seed=0)
    a = evaluate(policy, "door-human", episodes=50, seed=100)
    b = evaluate(policy, "door-human", episodes=50, seed=100)
    assert a.returns == b.returns
    assert a.success_rate == 0.0 and len(set(a.returns)) == 50
