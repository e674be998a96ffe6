"""Franka Kitchen: task specs, dict-observation flattening shared by the loader and the env, and the
sub-task metric of ``evaluate`` on real ``FrankaKitchen-v1`` rollouts.

Minari's ``D4RL/kitchen/*-v2`` datasets cannot be downloaded here, so the loader is tested on a small
dataset recorded in ``FrankaKitchen-v1`` (random actions) and written with
``minari.create_dataset_from_buffers``, with the observation layout of Minari's kitchen datasets
(``achieved_goal`` and ``desired_goal`` over the four target sub-tasks, and the 59-d ``observation``).
"""

from __future__ import annotations

import copy
import dataclasses

import gymnasium as gym
import gymnasium_robotics
import minari
import numpy as np
import pytest
import torch
from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES
from minari.data_collector.episode_buffer import EpisodeBuffer
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from torchrl_mcnn.data import load_minari_tensordict
from torchrl_mcnn.envs.factory import SUBTASKS_KEY, SUCCESS_KEY, SubtaskInfoReader, make_env
from torchrl_mcnn.evaluation import episode_success, evaluate
from torchrl_mcnn.tasks import KITCHEN_REF_SCORES, KITCHEN_SUBTASKS, TASKS, get_task, normalized_score

gym.register_envs(gymnasium_robotics)

EPISODE_STEPS = 25
LOCAL_ID = "test/kitchen/random-v0"


# ----------------------------------------------------------------------------------------------
# task specs
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "subtasks"),
    [
        ("complete", ["microwave", "kettle", "light switch", "slide cabinet"]),
        ("partial", ["microwave", "kettle", "light switch", "slide cabinet"]),
        ("mixed", ["microwave", "kettle", "bottom burner", "light switch"]),
    ],
)
def test_kitchen_task_specs(name, subtasks):
    task = get_task(f"kitchen-{name}")
    assert task.family == "kitchen" and task.env_id == "FrankaKitchen-v1"
    assert task.dataset_id == f"D4RL/kitchen/{name}-v2"
    assert task.horizon == 280 == gym.spec("FrankaKitchen-v1").max_episode_steps
    assert task.env_kwargs == {"tasks_to_complete": subtasks} and list(KITCHEN_SUBTASKS[name]) == subtasks
    assert (task.ref_min_score, task.ref_max_score) == KITCHEN_REF_SCORES == (0.0, 4.0)
    assert [normalized_score(task, n) for n in range(5)] == [0.0, 25.0, 50.0, 75.0, 100.0]


def test_minari_kitchen_ids_are_kept_for_download():
    # the real datasets are Minari's; offline the loader says how to get them
    with pytest.raises(FileNotFoundError, match="download"):
        load_minari_tensordict(TASKS["kitchen-complete"].dataset_id)


def test_subtask_reader_counts_distinct_completions_either_way():
    reader = SubtaskInfoReader()
    # remove_task_when_completed=True: completed tasks leave tasks_to_complete
    td = reader({"episode_task_completions": ["kettle"], "tasks_to_complete": ["microwave"]}, TensorDict())
    assert td[SUBTASKS_KEY].tolist() == [1] and td[SUCCESS_KEY].tolist() == [False]
    # remove_task_when_completed=False: tasks_to_complete keeps them all
    td = reader({"episode_task_completions": ["kettle", "microwave"], "tasks_to_complete": ["microwave", "kettle"]},
                TensorDict())  # fmt: skip
    assert td[SUBTASKS_KEY].tolist() == [2] and td[SUCCESS_KEY].tolist() == [True]
    td = reader({}, TensorDict())
    assert td[SUBTASKS_KEY].tolist() == [0] and td[SUCCESS_KEY].tolist() == [False]


# ----------------------------------------------------------------------------------------------
# a small recorded dataset: loader vs env, key by key
# ----------------------------------------------------------------------------------------------
def _record(num_episodes: int, seed: int):
    env = gym.make(
        "FrankaKitchen-v1",
        tasks_to_complete=list(KITCHEN_SUBTASKS["complete"]),
        max_episode_steps=EPISODE_STEPS,
    )
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(num_episodes):
        obs, _ = env.reset(seed=seed + i)
        observations = [copy.deepcopy(obs)]  # the env hands out the same goal dict every step
        actions, rewards, terms, truncs = [], [], [], []
        for _ in range(EPISODE_STEPS):
            action = rng.uniform(-1, 1, size=env.action_space.shape).astype(env.action_space.dtype)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(copy.deepcopy(obs))
            actions.append(action)
            rewards.append(reward)
            terms.append(terminated)
            truncs.append(truncated)
            if terminated or truncated:
                break
        episodes.append(
            {
                "seed": seed + i,
                "observations": observations,
                "actions": np.asarray(actions),
                "rewards": np.asarray(rewards, dtype=np.float64),
                "terminations": np.asarray(terms),
                "truncations": np.asarray(truncs),
            }
        )
    return env, episodes


def _stack(dicts):
    """List of (nested) observation dicts -> dict of stacked arrays, as Minari stores an episode."""
    first = dicts[0]
    if isinstance(first, dict):
        return {k: _stack([d[k] for d in dicts]) for k in first}
    return np.stack(dicts)


def _hand_flat(obs: dict) -> np.ndarray:
    """The documented layout written out by hand: sorted top-level keys, sorted sub-task keys."""
    goals = ["kettle", "light switch", "microwave", "slide cabinet"]
    parts = [obs["achieved_goal"][g] for g in goals] + [obs["desired_goal"][g] for g in goals]
    return np.concatenate([*parts, obs["observation"]])


@pytest.fixture(scope="module")
def kitchen_dataset(datasets_path):
    env, episodes = _record(num_episodes=2, seed=11)
    buffers = [
        EpisodeBuffer(
            id=i,
            seed=ep["seed"],
            observations=_stack(ep["observations"]),
            actions=ep["actions"],
            rewards=ep["rewards"],
            terminations=ep["terminations"],
            truncations=ep["truncations"],
            infos={},
        )
        for i, ep in enumerate(episodes)
    ]
    dataset = minari.create_dataset_from_buffers(
        dataset_id=LOCAL_ID,
        buffer=buffers,
        env=env.spec,
        eval_env=env.spec,
        algorithm_name="uniform random actions",
        author="torchrl-mcnn tests",
        author_email="torchrl-mcnn tests",
        code_permalink="tests/test_kitchen.py",
        description="FrankaKitchen-v1 (complete-v2 sub-tasks), uniform random actions: a loader test fixture",
        observation_space=env.observation_space,
        action_space=env.action_space,
        ref_min_score=KITCHEN_REF_SCORES[0],
        ref_max_score=KITCHEN_REF_SCORES[1],
    )
    env.close()
    return dataset, episodes


def test_loader_flattens_kitchen_dicts_in_the_documented_order(kitchen_dataset):
    dataset, episodes = kitchen_dataset
    assert set(dataset.observation_space.spaces) == {"achieved_goal", "desired_goal", "observation"}
    td = load_minari_tensordict(LOCAL_ID)
    n = sum(len(ep["actions"]) for ep in episodes)
    assert td.batch_size == (n,) and td["observation"].shape == (n, 11 + 11 + 59)
    expected = np.concatenate([np.stack([_hand_flat(o) for o in ep["observations"][:-1]]) for ep in episodes])
    expected_next = np.concatenate(
        [np.stack([_hand_flat(o) for o in ep["observations"][1:]]) for ep in episodes]
    )
    np.testing.assert_array_equal(td["observation"].numpy(), expected.astype(np.float32))
    np.testing.assert_array_equal(td["next", "observation"].numpy(), expected_next.astype(np.float32))
    np.testing.assert_array_equal(
        td["action"].numpy(), np.concatenate([ep["actions"] for ep in episodes]).astype(np.float32)
    )
    # the desired goal is the env's constant goal, in the same order
    goal = np.concatenate(
        [OBS_ELEMENT_GOALS[g] for g in ["kettle", "light switch", "microwave", "slide cabinet"]]
    )
    np.testing.assert_allclose(
        td["observation"][:, 11:22].numpy(), np.broadcast_to(goal, (n, 11)).astype(np.float32)
    )


def test_eval_env_observation_equals_the_dataset_row_for_the_same_state(kitchen_dataset):
    """Replaying a recorded episode in make_env("kitchen-complete") gives the loader's rows exactly."""
    _, episodes = kitchen_dataset
    td = load_minari_tensordict(LOCAL_ID)
    ep = episodes[0]
    rows = td[td["episode"] == 0]
    env = make_env("kitchen-complete")
    assert env.observation_spec["observation"].shape == (81,)
    actions = torch.as_tensor(ep["actions"], dtype=env.action_spec.dtype)

    def replay(step_count):
        return actions[int(step_count.reshape(-1)[0])]

    policy = TensorDictModule(replay, in_keys=["step_count"], out_keys=["action"])
    rollout = env.rollout(len(actions), policy, tensordict=env.reset(seed=ep["seed"]), auto_reset=False)
    env.close()
    assert rollout.shape == (len(actions),)
    torch.testing.assert_close(rollout["observation"], rows["observation"], rtol=0, atol=0)
    torch.testing.assert_close(rollout["next", "observation"], rows["next", "observation"], rtol=0, atol=0)
    torch.testing.assert_close(rollout["next", "reward"], rows["next", "reward"])


def test_kitchen_env_specs():
    env = make_env("kitchen-mixed", seed=0)
    check_env_specs(env)
    # bottom burner (2), kettle (7), light switch (2), microwave (1), twice, then the 59-d observation
    assert env.observation_spec["observation"].shape == (12 + 12 + 59,)
    keys = env.observation_spec.keys(True, True)
    assert {"observation", SUBTASKS_KEY, SUCCESS_KEY} <= set(keys)
    assert "achieved_goal" not in keys and "desired_goal" not in keys
    env.close()


# ----------------------------------------------------------------------------------------------
# evaluate(): the sub-task metric
# ----------------------------------------------------------------------------------------------
def _zeros():
    return TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 9), ["observation"], ["action"])


class _Teleport(torch.nn.Module):
    """Outputs zero actions and moves the named kitchen objects to their goal configuration before
    every step, so the env's own completion check fires (what a perfect policy would achieve)."""

    def __init__(self, env, subtasks):
        super().__init__()
        self.kitchen = env.base_env._env.unwrapped
        self.subtasks = list(subtasks)

    def forward(self, observation):
        data = self.kitchen.data
        for task in self.subtasks:
            data.qpos[OBS_ELEMENT_INDICES[task]] = OBS_ELEMENT_GOALS[task]
        return torch.zeros(*observation.shape[:-1], 9, dtype=torch.float64)


def _short(task_name: str, horizon: int = 20, **changes):
    return dataclasses.replace(get_task(task_name), horizon=horizon, **changes)


def test_evaluate_zero_policy_completes_no_subtask():
    r = evaluate(_zeros(), _short("kitchen-complete"), episodes=1, seed=0)
    assert r.lengths == [20] and r.subtasks_completed == [0] and r.successes == [False]
    assert r.score_name == "subtasks_completed" and r.score == 0.0 and r.normalized == [0.0]
    d = r.as_dict()
    assert d["subtasks_completed"] == [0] and d["score"] == 0.0 and d["mean_subtasks_completed"] == 0.0


def test_evaluate_counts_completed_subtasks_and_success_is_all_four():
    task = _short("kitchen-complete")
    env = make_env(task)
    two = TensorDictModule(_Teleport(env, ["microwave", "kettle"]), ["observation"], ["action"])
    r = evaluate(two, task, episodes=1, env=env, return_rollouts=True)
    assert r.subtasks_completed == [2] and r.successes == [False] and r.lengths == [20]
    assert r.returns == [2.0] and r.normalized == [50.0] and r.score == 2.0  # D4RL's return is the same count
    counts = r.rollouts[0]["next", SUBTASKS_KEY].reshape(-1)
    assert counts[0] == 2 and bool((counts == 2).all())

    four = TensorDictModule(_Teleport(env, KITCHEN_SUBTASKS["complete"]), ["observation"], ["action"])
    r = evaluate(four, task, episodes=1, env=env, return_rollouts=True)
    env.close()
    assert (
        r.subtasks_completed == [4] and r.successes == [True] and r.score == 4.0 and r.normalized == [100.0]
    )
    # all four done on the first step: the env terminates the episode there
    assert r.lengths == [1] and bool(r.rollouts[0]["next", "terminated"][-1])
    assert episode_success(task, r.rollouts[0]["next", SUCCESS_KEY]) == (True, 1)


def test_another_kitchen_task_set_goes_through_the_same_path():
    """A two-sub-task kitchen spec (not one of TASKS): success means both, the score counts them."""
    task = _short("kitchen-complete", name="local/kitchen/two-v0", dataset_id="local/kitchen/two-v0",
                  env_kwargs={"tasks_to_complete": ["microwave", "light switch"]})  # fmt: skip
    env = make_env(task)
    assert env.observation_spec["observation"].shape == (1 + 2 + 1 + 2 + 59,)
    one = TensorDictModule(_Teleport(env, ["microwave"]), ["observation"], ["action"])
    r = evaluate(one, task, episodes=1, env=env)
    assert r.subtasks_completed == [1] and r.successes == [False]
    both = TensorDictModule(_Teleport(env, ["microwave", "light switch"]), ["observation"], ["action"])
    r = evaluate(both, task, episodes=1, env=env)
    env.close()
    assert r.subtasks_completed == [2] and r.successes == [True] and r.lengths == [1]


def test_non_kitchen_results_have_no_subtasks():
    door = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 28), ["observation"], ["action"])
    r = evaluate(door, _short("door-human", horizon=5), episodes=1)
    assert r.subtasks_completed is None and r.mean_subtasks_completed is None
    assert r.score_name == "normalized" and r.score == r.normalized_mean


def test_recipe_reports_and_selects_on_the_subtask_score(monkeypatch):
    """The offline recipe's figures carry Kitchen's metric (sub-tasks completed, out of 4) as its headline score,
    and rollout selection ranks candidates by it."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes" / "mcnn_offline"))
    import utils

    task = _short("kitchen-complete")
    env = make_env(task)
    two = TensorDictModule(_Teleport(env, ["microwave", "kettle"]), ["observation"], ["action"])
    r = evaluate(two, task, episodes=1, env=env)
    s = utils.summarize(r)
    assert s["score_name"] == "subtasks_completed" and s["score"] == 2.0 and s["subtasks_completed_mean"] == 2.0
    assert s["normalized_mean"] == 50.0

    calls = []

    def fake_eval(policy, ds, episodes, seed, env=None, diagnostics=True):
        calls.append((episodes, seed))
        return r, {}

    monkeypatch.setattr(utils, "run_eval", fake_eval)
    cfg = {"select": {"val_episodes": 3, "val_seed": 50_000}}
    assert utils.rollout_scores(two, None, cfg) == 2.0  # the sub-task count, not the normalized 50
    assert calls == [(3, 50_000)]  # the validation seeds
    env.close()

    door = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 28), ["observation"], ["action"])
    s = utils.summarize(evaluate(door, _short("door-human", horizon=5), episodes=1))
    assert s["score_name"] == "normalized" and s["score"] == s["normalized_mean"] and s["subtasks_completed_mean"] is None
