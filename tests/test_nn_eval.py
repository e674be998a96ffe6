"""End-to-end: 1-NN on small real datasets beats a random policy on the same evaluation seeds.

Each test builds a small dataset with the project's builders (in a temporary
``MINARI_DATASETS_PATH``), loads it with :func:`load_minari_tensordict`, wraps all its
(observation, action) pairs in a :class:`NearestNeighborActor` and evaluates it, and a uniform random
policy, with :func:`torchrl_mcnn.evaluation.evaluate` on the same episode seeds.

Measured on the development machine (8 episodes, seeds 0/100/200; see ``docs/data.md``):

* door-expert, 5 demos: 1-NN normalized 84.0 / 81.5 / 101.6 (success 0.75 / 0.75 / 1.0);
  random 0.4 (success 0).
* pointmaze-umaze, 20k steps: 1-NN normalized 43.8 / 39.3 / 39.2 (success 1.0); random -3.2 / 3.0 / 2.4
  (success 0.125-0.25).

The thresholds below leave a wide margin under those figures.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from torchrl_mcnn.data import build_dataset, load_minari_tensordict
from torchrl_mcnn.evaluation import evaluate, evaluate_many
from torchrl_mcnn.modules.nonparametric import NearestNeighborActor
from torchrl_mcnn.tasks import get_task, normalized_score

EPISODES = 8


class _UniformRandom(torch.nn.Module):
    """Uniform actions in [-1, 1] from its own seeded generator (reproducible, ignores the observation)."""

    def __init__(self, action_dim: int, seed: int = 0):
        super().__init__()
        self.action_dim = action_dim
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        shape = (*observation.shape[:-1], self.action_dim)
        return torch.rand(shape, generator=self.generator) * 2 - 1


def _random_policy(action_dim: int) -> TensorDictModule:
    return TensorDictModule(_UniformRandom(action_dim), in_keys=["observation"], out_keys=["action"])


@pytest.fixture(autouse=True)
def _one_thread():
    """One intra-op thread while rolling out.

    On the shared 2-core machine, torch's 2-thread OpenMP kernels for the (N, D) matvec of a
    lookup (N*D above torch's grain size) run ~100x slower than one thread under load (e.g. 6 ms
    vs 0.06 ms per step for 20k x 8), which would make these tests take minutes.
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture()
def minari_root(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


def test_nearest_neighbor_beats_random_on_door_expert(shared_dir, minari_root):
    build_dataset("door-expert", num_episodes=5, seed=0, shared_data=shared_dir, progress=False)
    td = load_minari_tensordict("mcnn/door/expert-v0")
    assert td.shape == (5 * 200,)
    nn1 = NearestNeighborActor(td["observation"], td["action"])

    res = evaluate_many({"nn": nn1, "random": _random_policy(28)}, "door-expert", episodes=EPISODES, seed=0)
    nn_res, rnd = res["nn"], res["random"]
    assert nn_res.seeds == rnd.seeds == list(range(EPISODES))
    assert nn_res.lengths == rnd.lengths == [200] * EPISODES
    # D4RL's door references (tasks.ADROIT_REF_SCORES) normalize each episode's return.
    np.testing.assert_allclose(nn_res.normalized, normalized_score("door-expert", np.array(nn_res.returns)))

    assert nn_res.normalized_mean > 40.0, nn_res.as_dict()
    assert nn_res.success_rate >= 0.5, nn_res.as_dict()
    assert rnd.normalized_mean < 5.0, rnd.as_dict()
    assert rnd.success_rate == 0.0, rnd.as_dict()
    # paired on the same initial states: 1-NN opens the door on most of them, random on none
    wins = sum(a > b + 10 for a, b in zip(nn_res.normalized, rnd.normalized, strict=True))
    assert wins >= EPISODES // 2, (nn_res.normalized, rnd.normalized)


def test_nearest_neighbor_beats_random_on_pointmaze_umaze(minari_root):
    ds = build_dataset("pointmaze-umaze", total_steps=20_000, seed=0, eval_episodes=20, progress=False)
    meta = ds.storage.metadata
    lo, hi = meta["ref_min_score"], meta["ref_max_score"]
    assert hi > lo
    assert get_task("pointmaze-umaze").ref_min_score is None  # PointMaze refs come from the dataset
    td = load_minari_tensordict("mcnn/pointmaze/umaze-v0")
    assert td.shape == (20_000,) and td["observation"].shape == (20_000, 8)
    nn1 = NearestNeighborActor(td["observation"], td["action"])

    nn_res = evaluate(nn1, "pointmaze-umaze", episodes=EPISODES, seed=0, ref_min=lo, ref_max=hi)
    rnd = evaluate(_random_policy(2), "pointmaze-umaze", episodes=EPISODES, seed=0, ref_min=lo, ref_max=hi)
    assert nn_res.seeds == rnd.seeds
    np.testing.assert_allclose(nn_res.normalized, 100 * (np.array(nn_res.returns) - lo) / (hi - lo))

    assert nn_res.success_rate >= 0.75, nn_res.as_dict()
    assert nn_res.normalized_mean > 20.0, nn_res.as_dict()
    assert rnd.normalized_mean < 15.0, rnd.as_dict()
    assert nn_res.normalized_mean > rnd.normalized_mean + 15.0
