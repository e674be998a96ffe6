"""The closed-loop holdout criterion: the dynamics model and ``closed_loop_errors`` (values, bounds, errors)."""

from __future__ import annotations

import pytest
import torch

from torchrl_mcnn.memories import MemoryBank
from torchrl_mcnn.modules import MCNNActor
from torchrl_mcnn.modules.dynamics import DynamicsModel, consecutive_pairs, fit_dynamics_model, one_step_error
from torchrl_mcnn.selection import closed_loop_errors


def _linear_episodes(n_episodes=6, length=40, seed=0):
    """s' = s + 0.1 a from a random s_0 per episode, a random: a system an MLP learns, with known true dynamics (no
    two states equal, so no nearest-memory tie)."""
    g = torch.Generator().manual_seed(seed)
    episodes = torch.arange(n_episodes * length) // length
    act = torch.rand(n_episodes * length, 2, generator=g) * 2 - 1
    starts = torch.rand(n_episodes, 2, generator=g) * 2 - 1
    obs = torch.zeros(n_episodes * length, 2)
    obs[0] = starts[0]
    for t in range(1, obs.shape[0]):
        obs[t] = starts[episodes[t]] if episodes[t] != episodes[t - 1] else obs[t - 1] + 0.1 * act[t - 1]
    return obs, act, episodes


class _TrueModel(DynamicsModel):
    """The exact dynamics s' = s + 0.1 a (the fitted scales, no network)."""

    def forward(self, observation, action):
        return observation + 0.1 * action


def test_consecutive_pairs_never_cross_an_episode():
    obs = torch.arange(5.0).unsqueeze(1)
    s, a, s2 = consecutive_pairs(obs, obs, torch.tensor([0, 0, 0, 1, 1]))
    assert s.squeeze(1).tolist() == [0.0, 1.0, 3.0] and s2.squeeze(1).tolist() == [1.0, 2.0, 4.0]


def test_rows_of_an_episode_must_be_contiguous():
    obs = torch.zeros(4, 2)
    with pytest.raises(ValueError, match="contiguous and in time order"):
        consecutive_pairs(obs, obs, torch.tensor([0, 1, 0, 1]))
    with pytest.raises(ValueError, match="same number of rows"):
        consecutive_pairs(obs, obs[:3], torch.tensor([0, 0, 1, 1]))


def test_fitted_model_predicts_held_out_episodes_and_a_constant_model_scores_one():
    obs, act, episodes = _linear_episodes()
    train = episodes < 4
    model = fit_dynamics_model(obs[train], act[train], episodes[train], steps=800, seed=0)
    assert one_step_error(model, obs[~train], act[~train], episodes[~train]) < 0.05
    # an untrained net that outputs 0 predicts the mean change: error about 1 on the training data
    s, a, s2 = consecutive_pairs(obs[train], act[train], episodes[train])
    mean_model = DynamicsModel(s, a, s2)
    torch.nn.init.zeros_(mean_model.net[-1].weight)
    torch.nn.init.zeros_(mean_model.net[-1].bias)
    assert one_step_error(mean_model, obs[train], act[train], episodes[train]) == pytest.approx(1.0, rel=0.02)


def test_fit_is_seeded_and_leaves_the_global_rng_alone():
    obs, act, episodes = _linear_episodes()
    torch.manual_seed(123)
    expected = torch.rand(1)
    torch.manual_seed(123)
    m1 = fit_dynamics_model(obs, act, episodes, steps=5, seed=3)
    assert torch.equal(torch.rand(1), expected)
    m2 = fit_dynamics_model(obs, act, episodes, steps=5, seed=3)
    for p1, p2 in zip(m1.parameters(), m2.parameters(), strict=True):
        assert torch.equal(p1, p2)


def test_fit_errors():
    obs = torch.zeros(3, 2)
    with pytest.raises(ValueError, match="consecutive pair"):
        fit_dynamics_model(obs, obs, torch.tensor([0, 1, 2]), steps=1)
    with pytest.raises(ValueError, match="steps and batch_size"):
        fit_dynamics_model(obs, obs, torch.tensor([0, 0, 0]), steps=0)
    with pytest.raises(ValueError, match="no consecutive pair"):
        one_step_error(fit_dynamics_model(obs, obs, torch.tensor([0, 0, 0]), steps=1), obs, obs,
                       torch.tensor([0, 1, 2]))


def _actor(obs, act):
    return MCNNActor(MemoryBank.from_tensors(obs, act), torch.nn.Linear(2, 2), lamda=1.0)


def test_replaying_the_demonstrated_actions_in_the_true_model_tracks_exactly():
    """At lambda 0 with the held-out episodes' own points as memories, 1-NN returns the demonstrated action at every
    demonstrated state; in the true dynamics it then retraces the demonstration: error 0 (and so does lambda 1e9,
    which is the memory action exactly at a memory). With the other episodes as memories the network alone (an
    untrained linear layer) drifts away: error > 0."""
    obs, act, episodes = _linear_episodes()
    held = episodes >= 4
    s, a, s2 = consecutive_pairs(obs, act, episodes)
    true = _TrueModel(s, a, s2)
    actor = _actor(obs[held], act[held])
    errors = closed_loop_errors(actor, obs[held], act[held], true, obs[held], episodes[held], ks=[1],
                                lambdas=[0.0, 1e9])
    assert errors[(1, 0.0)] == pytest.approx(0.0, abs=1e-10) and errors[(1, 1e9)] == pytest.approx(0.0, abs=1e-10)
    other = closed_loop_errors(_actor(obs[~held], act[~held]), obs[~held], act[~held], true, obs[held],
                               episodes[held], ks=[1], lambdas=[1e9])
    assert other[(1, 1e9)] > 1e-3


def test_closed_loop_error_equals_a_direct_simulation():
    """The batched loop over candidates gives what simulating one candidate through the actor itself gives."""
    from tensordict import TensorDict

    obs, act, episodes = _linear_episodes()
    train, held = episodes < 4, episodes >= 4
    s, a, s2 = consecutive_pairs(obs, act, episodes)
    true = _TrueModel(s, a, s2)
    torch.manual_seed(0)
    net = torch.nn.Linear(2, 2)
    bank = MemoryBank.from_tensors(obs[train], act[train])
    base = MCNNActor(bank, net, lamda=1.0)
    errors = closed_loop_errors(base, obs[train], act[train], true, obs[held], episodes[held], ks=[1, 3],
                                lambdas=[0.3, 3.0])
    assert set(errors) == {(1, 0.3), (1, 3.0), (3, 0.3), (3, 3.0)}
    scale = bank.scale
    for k, lam in errors:
        actor = MCNNActor(bank, net, lamda=lam, k=k)
        total, n = 0.0, 0
        with torch.no_grad():
            for e in (4, 5):
                demo = obs[episodes == e]
                state = demo[0]
                for t in range(1, demo.shape[0]):
                    action = actor(TensorDict({"observation": state.unsqueeze(0)}, [1]))["action"][0]
                    state = true(state, action)
                    total += float(((state - demo[t]) / scale).pow(2).mean())
                    n += 1
        assert errors[(k, lam)] == pytest.approx(total / n, rel=1e-4)


def test_closed_loop_errors_bad_input():
    obs, act, episodes = _linear_episodes(n_episodes=2, length=3)
    s, a, s2 = consecutive_pairs(obs, act, episodes)
    model = _TrueModel(s, a, s2)
    actor = _actor(obs, act)
    with pytest.raises(ValueError, match="k=10 but only 6 memories"):
        closed_loop_errors(actor, obs, act, model, obs, episodes, ks=[10], lambdas=[0.0])
    with pytest.raises(ValueError, match="no held-out episode has two steps"):
        closed_loop_errors(actor, obs, act, model, obs[:2], torch.tensor([0, 1]), ks=[1], lambdas=[0.0])
    with pytest.raises(ValueError, match="max_episodes"):
        closed_loop_errors(actor, obs, act, model, obs, episodes, ks=[1], lambdas=[0.0], max_episodes=0)
    with pytest.raises(ValueError, match="contiguous"):
        closed_loop_errors(actor, obs, act, model, obs, torch.tensor([0, 1, 0, 1, 0, 1]), ks=[1], lambdas=[0.0])


def test_a_diverging_model_gives_a_large_finite_error():
    obs, act, episodes = _linear_episodes(n_episodes=2, length=30)
    s, a, s2 = consecutive_pairs(obs, act, episodes)

    class Exploding(DynamicsModel):
        def forward(self, observation, action):
            return observation * 10 + 1

    errors = closed_loop_errors(_actor(obs, act), obs, act, Exploding(s, a, s2), obs, episodes, ks=[1],
                                lambdas=[0.0], bound=50.0)
    assert torch.isfinite(torch.tensor(errors[(1, 0.0)])) and errors[(1, 0.0)] > 100
