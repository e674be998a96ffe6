"""PointMaze dataset builder, planner, registry and CLI, on small real datasets."""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pytest

from torchrl_mcnn.data import build_dataset, build_pointmaze_dataset, load_minari_tensordict
from torchrl_mcnn.data.__main__ import main as cli_main
from torchrl_mcnn.data.pointmaze import (
    ACTION_NOISE,
    PointMazePlanner,
    evaluate_policy,
    make_pointmaze_env,
    make_pointmaze_eval_env,
)
from torchrl_mcnn.tasks import TASKS

STEPS = 2000


@pytest.fixture()
def root(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    return tmp_path


@pytest.fixture(scope="module")
def umaze(tmp_path_factory):
    """A 2000-step UMaze dataset (seed 3) in a private MINARI_DATASETS_PATH."""
    path = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(path))
        yield build_pointmaze_dataset("umaze", total_steps=STEPS, seed=3, eval_episodes=3, progress=False)


def _episodes(dataset):
    return list(dataset.iterate_episodes())


def test_metadata(umaze):
    md = umaze.storage.metadata
    assert md["dataset_id"] == TASKS["pointmaze-umaze"].dataset_id == "mcnn/pointmaze/umaze-v0"
    assert md["total_steps"] == STEPS
    env_spec = json.loads(md["env_spec"])
    assert env_spec["id"] == "PointMaze_UMaze-v3"
    assert env_spec["kwargs"]["continuing_task"] is True and env_spec["kwargs"]["reset_target"] is True
    eval_spec = json.loads(md["eval_env_spec"])
    assert eval_spec["kwargs"]["continuing_task"] is True and eval_spec["kwargs"]["reset_target"] is False
    assert eval_spec["max_episode_steps"] == TASKS["pointmaze-umaze"].horizon == 300
    goal_cells = [c for row in eval_spec["kwargs"]["maze_map"] for c in row if c == "g"]
    assert goal_cells == ["g"]  # a single goal
    assert md["num_episodes_average_score"] == 3
    assert 0 <= md["ref_min_score"] < md["ref_max_score"] <= 300
    assert 0 <= md["planner_success_rate"] <= 1
    for phrase in (
        "continuing_task=True",
        "reset_target=True",
        "sigma=0.5",
        "ref_max_score: the noiseless planner",
    ):
        assert phrase in md["description"]


def test_eval_env_recovers_with_single_goal(umaze):
    env = umaze.recover_environment(eval_env=True)
    goals = set()
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        goals.add(tuple(np.round(env.unwrapped.maze.cell_xy_to_rowcol(obs["desired_goal"]), 0)))
    assert goals == {(1, 1)}
    assert env.spec.max_episode_steps == 300


def test_episode_structure(umaze):
    episodes = _episodes(umaze)
    assert sum(len(ep.rewards) for ep in episodes) == STEPS
    assert len(episodes) > 5  # UMaze goals are reached every ~100 steps
    for k, ep in enumerate(episodes):
        assert not ep.terminations.any()
        assert ep.truncations[-1] and not ep.truncations[:-1].any()
        success = ep.infos["success"]
        assert len(success) == len(ep.rewards) + 1
        if k < len(episodes) - 1:  # all but the stream's last episode end at a goal
            assert success[-1] and not success[1:-1].any()
        # sparse reward = within 0.45 of the goal
        dist = np.linalg.norm(
            ep.observations["achieved_goal"][1:] - ep.observations["desired_goal"][1:], axis=-1
        )
        np.testing.assert_array_equal(ep.rewards, (dist <= 0.45).astype(np.float64))
        assert np.all(np.abs(ep.actions) <= 1)
        # the goal is constant within an episode
        assert np.all(ep.observations["desired_goal"][1:] == ep.observations["desired_goal"][0])
    for prev, nxt in zip(episodes[:-1], episodes[1:], strict=True):
        # the stream continues from the same state, with the new goal
        np.testing.assert_array_equal(
            prev.observations["observation"][-1], nxt.observations["observation"][0]
        )
        np.testing.assert_array_equal(
            prev.observations["achieved_goal"][-1], nxt.observations["achieved_goal"][0]
        )
        assert not np.array_equal(prev.observations["desired_goal"][-1], nxt.observations["desired_goal"][0])


def test_actions_are_the_noisy_planner(umaze):
    """Replays the planner and the seeded noise: every stored action is reproduced exactly."""
    planner = PointMazePlanner(make_pointmaze_env("umaze").unwrapped.maze)
    rng = np.random.default_rng(3)
    residuals = []
    for ep in _episodes(umaze):
        for t in range(len(ep.rewards)):
            obs = {k: v[t] for k, v in ep.observations.items()}
            clean = planner(obs)
            expected = np.clip(clean + ACTION_NOISE * rng.standard_normal(2), -1, 1).astype(np.float32)
            np.testing.assert_array_equal(ep.actions[t], expected)
            residuals.append(ep.actions[t] - clean)
    assert np.abs(np.concatenate(residuals)).mean() > 0.1  # the noise is really there


def test_deterministic_under_seed(root):
    a = build_pointmaze_dataset(
        "umaze", total_steps=600, seed=7, dataset_id="test/seed-a-v0", eval_episodes=1, progress=False
    )
    b = build_pointmaze_dataset(
        "umaze", total_steps=600, seed=7, dataset_id="test/seed-b-v0", eval_episodes=1, progress=False
    )
    c = build_pointmaze_dataset(
        "umaze", total_steps=600, seed=8, dataset_id="test/seed-c-v0", eval_episodes=1, progress=False
    )
    ta, tb, tc = (load_minari_tensordict(i) for i in ("test/seed-a-v0", "test/seed-b-v0", "test/seed-c-v0"))
    assert (ta == tb).all()
    assert a.storage.metadata["ref_min_score"] == b.storage.metadata["ref_min_score"]
    assert a.storage.metadata["ref_max_score"] == b.storage.metadata["ref_max_score"]
    assert not np.array_equal(ta["action"].numpy(), tc["action"].numpy())
    assert c.total_steps == 600


def test_planner_success_rate_umaze():
    env = make_pointmaze_eval_env("umaze")
    planner = PointMazePlanner(env.unwrapped.maze)
    returns, successes = evaluate_policy(env, planner, 20, seed=0, reset_fn=planner.reset)
    assert successes.mean() >= 0.95
    # the random policy is far worse
    env.action_space.seed(0)
    rand_returns, _ = evaluate_policy(env, lambda obs: env.action_space.sample(), 20, seed=0)
    assert returns.mean() > rand_returns.mean() + 100


def test_planner_random_goals_medium():
    """With random goals (data env) the noiseless planner reaches many goals in a row."""
    env = make_pointmaze_env("medium", max_episode_steps=3000)
    planner = PointMazePlanner(env.unwrapped.maze)
    obs, _ = env.reset(seed=0)
    reached = 0
    for _ in range(3000):
        obs, _, _, _, info = env.step(planner(obs))
        reached += info["success"]
    assert reached >= 10


def test_shortest_path():
    planner = PointMazePlanner(make_pointmaze_env("umaze").unwrapped.maze)
    # UMaze: from the top-left free cell round the U to the bottom-left one
    assert planner.shortest_path((1, 1), (3, 1)) == [(1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]
    assert planner.shortest_path((1, 1), (1, 1)) == [(1, 1)]
    with pytest.raises(ValueError, match="not reachable"):
        planner.shortest_path((1, 1), (0, 0))


@pytest.mark.parametrize("size", ["medium", "large"])
def test_planner_success_rate_big_mazes(size):
    env = make_pointmaze_eval_env(size)
    planner = PointMazePlanner(env.unwrapped.maze)
    _, successes = evaluate_policy(env, planner, 20, seed=0, reset_fn=planner.reset)
    assert successes.mean() >= 0.95


@pytest.mark.slow
def test_large_dataset_loads_like_minari(root):
    """A 50k-step Large maze dataset: every loaded value equals minari's iterate_episodes."""
    ds = build_pointmaze_dataset("large", total_steps=50_000, eval_episodes=5, progress=False)
    td = load_minari_tensordict("mcnn/pointmaze/large-v0")
    rows = 0
    for ep in ds.iterate_episodes():
        n = len(ep.rewards)
        obs = np.concatenate([ep.observations[k] for k in sorted(ep.observations)], axis=-1).astype(
            np.float32
        )
        part = td[rows : rows + n]
        np.testing.assert_array_equal(part["observation"].numpy(), obs[:-1])
        np.testing.assert_array_equal(part["next", "observation"].numpy(), obs[1:])
        np.testing.assert_array_equal(part["action"].numpy(), ep.actions)
        np.testing.assert_array_equal(part["next", "reward"].numpy()[:, 0], ep.rewards.astype(np.float32))
        np.testing.assert_array_equal(part["next", "truncated"].numpy()[:, 0], ep.truncations)
        np.testing.assert_array_equal(part["next", "terminated"].numpy()[:, 0], ep.terminations)
        assert (part["episode"] == ep.id).all()
        rows += n
    assert rows == td.shape[0] == 50_000
    assert ds.storage.metadata["planner_success_rate"] >= 0.9


# ------------------------------------------------------------------------------------ errors and CLI


def test_builder_errors(root):
    with pytest.raises(ValueError, match=r"Unknown PointMaze size 'huge'"):
        build_pointmaze_dataset("huge", total_steps=10)
    with pytest.raises(ValueError, match="total_steps"):
        build_pointmaze_dataset("umaze", total_steps=0)
    with pytest.raises(ValueError, match="eval_episodes"):
        build_pointmaze_dataset("umaze", total_steps=10, eval_episodes=0)
    build_pointmaze_dataset("umaze", total_steps=200, eval_episodes=1, progress=False)
    with pytest.raises(ValueError, match=r"already exists .* force=True"):
        build_pointmaze_dataset("umaze", total_steps=200, eval_episodes=1, progress=False)
    ds = build_pointmaze_dataset("umaze", total_steps=250, eval_episodes=1, progress=False, force=True)
    assert ds.total_steps == 250


def test_registry(root, monkeypatch):
    with pytest.raises(ValueError, match=r"Unknown dataset 'door-cloned'. Known datasets: \['door-expert'"):
        build_dataset("door-cloned")
    ds = build_dataset("pointmaze-medium", total_steps=300, eval_episodes=1, progress=False)
    assert ds.spec.dataset_id == "mcnn/pointmaze/medium-v0"
    assert json.loads(ds.storage.metadata["env_spec"])["id"] == "PointMaze_Medium-v3"

    # Adroit datasets go to torchrl_mcnn.data.adroit, imported only then.
    calls = []
    fake = types.ModuleType("torchrl_mcnn.data.adroit")
    fake.build_door_human_dataset = lambda **kw: calls.append(("door-human", kw)) or "human"
    fake.build_expert_dataset = lambda task, **kw: calls.append((task, kw)) or "expert"
    monkeypatch.setitem(sys.modules, "torchrl_mcnn.data.adroit", fake)
    assert build_dataset("door-human", seed=1) == "human"
    assert build_dataset("pen-expert", num_episodes=5) == "expert"
    assert build_dataset("door-expert") == "expert"
    assert calls == [("door-human", {"seed": 1}), ("pen", {"num_episodes": 5}), ("door", {})]


def test_package_import_does_not_import_adroit():
    import subprocess

    code = "import sys, torchrl_mcnn.data; print('torchrl_mcnn.data.adroit' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_cli(root, capsys):
    assert cli_main(["list"]) == 0
    out = capsys.readouterr().out
    assert "pointmaze-umaze" in out and "not built" in out and "door-human" in out
    assert (
        cli_main(
            [
                "build",
                "pointmaze-umaze",
                "--steps",
                "300",
                "--eval-episodes",
                "1",
                "--seed",
                "2",
                "--no-progress",
            ]
        )
        == 0
    )
    td = load_minari_tensordict("mcnn/pointmaze/umaze-v0")
    assert td.shape[0] == 300
    capsys.readouterr()
    cli_main(["list"])
    assert any(
        line.startswith("pointmaze-umaze") and " built " in line
        for line in capsys.readouterr().out.splitlines()
    )
    with pytest.raises(ValueError, match="already exists"):
        cli_main(["build", "pointmaze-umaze", "--steps", "300", "--eval-episodes", "1", "--no-progress"])
    assert (
        cli_main(
            ["build", "pointmaze-umaze", "--steps", "350", "--eval-episodes", "1", "--no-progress", "--force"]
        )
        == 0
    )
    assert load_minari_tensordict("mcnn/pointmaze/umaze-v0").shape[0] == 350
    with pytest.raises(SystemExit):
        cli_main(["build", "pointmaze-umaze", "--episodes", "3"])
    with pytest.raises(SystemExit):
        cli_main(["build", "no-such-dataset"])
