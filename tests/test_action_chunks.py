"""Action chunks and ACT's temporal ensemble: the chunks, the ensemble's math, its state in real envs and collectors."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_mcnn.data.chunks import action_chunks
from torchrl_mcnn.modules.chunking import ActionChunkPolicy, TemporalEnsemble


def _brute_chunks(actions, episodes, horizon):
    out = []
    for t in range(actions.shape[0]):
        rows = []
        for j in range(horizon):
            u = t + j
            while u >= actions.shape[0] or episodes[u] != episodes[t]:
                u -= 1
            rows.append(actions[u])
        out.append(torch.stack(rows))
    return torch.stack(out)


@settings(max_examples=40, deadline=None)
@given(lengths=st.lists(st.integers(1, 7), min_size=1, max_size=5), horizon=st.integers(1, 9),
       dim=st.integers(1, 3), seed=st.integers(0, 10_000))
def test_chunks_are_the_next_actions_of_the_same_episode(lengths, horizon, dim, seed):
    episodes = torch.cat([torch.full((n,), e) for e, n in enumerate(lengths)])
    actions = torch.randn(episodes.numel(), dim, generator=torch.Generator().manual_seed(seed))
    chunks = action_chunks(actions, episodes, horizon)
    assert chunks.shape == (episodes.numel(), horizon, dim)
    assert torch.equal(chunks, _brute_chunks(actions, episodes, horizon))
    assert torch.equal(chunks[:, 0], actions)  # the first entry of every chunk is the row's own action


def test_chunk_errors_name_what_is_wrong():
    act, ep = torch.zeros(4, 2), torch.tensor([0, 0, 1, 1])
    with pytest.raises(ValueError, match="horizon must be an int >= 1, got 0"):
        action_chunks(act, ep, 0)
    with pytest.raises(ValueError, match=r"expected actions \(N, A\) and episodes \(N,\), got \(4, 2\) and \(3,\)"):
        action_chunks(act, ep[:3], 2)
    with pytest.raises(ValueError, match="not contiguous"):
        action_chunks(act, torch.tensor([0, 1, 0, 1]), 2)


def _brute_ensemble(chunks, decay):
    """ACT's rule, written as its paper states it: the predictions made for step t, oldest first, w_i = exp(-m i)."""
    horizon = chunks.shape[1]
    actions = []
    for t in range(chunks.shape[0]):
        preds = [chunks[s, t - s] for s in range(max(0, t - horizon + 1), t + 1)]  # oldest first
        w = torch.tensor([math.exp(-decay * i) for i in range(len(preds))], dtype=torch.float64)
        actions.append((w[:, None] * torch.stack(preds).double()).sum(0) / w.sum())
    return torch.stack(actions)


def _run_ensemble(ens, chunks):
    h, a = ens.horizon, ens.action_dim
    state = TensorDict({"sum": torch.zeros(1, h, a), "weight": torch.zeros(1, h)}, [1])
    out = []
    for t in range(chunks.shape[0]):
        td = ens(TensorDict({"action_chunk": chunks[t].reshape(1, h * a), "ensemble": state}, [1]))
        out.append(td["action"][0])
        state = td["next", "ensemble"]
    return torch.stack(out)


@settings(max_examples=40, deadline=None)
@given(horizon=st.integers(1, 8), steps=st.integers(1, 20), dim=st.integers(1, 3),
       decay=st.sampled_from([0.0, 0.01, 0.5, 2.0]), seed=st.integers(0, 10_000))
def test_the_ensemble_is_acts_weighted_mean_of_the_predictions_for_each_step(horizon, steps, dim, decay, seed):
    chunks = torch.rand(steps, horizon, dim, generator=torch.Generator().manual_seed(seed)) * 2 - 1
    got = _run_ensemble(TemporalEnsemble(horizon, dim, decay), chunks)
    assert torch.allclose(got.double(), _brute_ensemble(chunks, decay), atol=1e-5)
    assert torch.equal(got[0], chunks[0, 0])  # the first step has one prediction
    assert got.abs().max() <= 1 + 1e-6  # a convex combination of actions stays within their bounds
    if horizon == 1:
        assert torch.equal(got, chunks[:, 0])  # H = 1: the actor itself


def test_ensemble_errors_name_the_key_or_shape():
    with pytest.raises(ValueError, match="horizon must be an int >= 1"):
        TemporalEnsemble(0, 2)
    with pytest.raises(ValueError, match="action_dim must be an int >= 1"):
        TemporalEnsemble(2, 0)
    with pytest.raises(ValueError, match="decay must be finite and >= 0"):
        TemporalEnsemble(2, 2, decay=-1.0)
    ens = TemporalEnsemble(2, 3)
    with pytest.raises(KeyError, match=r"no \('ensemble', 'sum'\).*make_tensordict_primer"):
        ens(TensorDict({"action_chunk": torch.zeros(1, 6)}, [1]))
    state = {"sum": torch.zeros(1, 2, 3), "weight": torch.zeros(1, 2)}
    with pytest.raises(ValueError, match=r"'action_chunk' has shape \(1, 5\); expected \(\*batch, 6\)"):
        ens(TensorDict({"action_chunk": torch.zeros(1, 5), "ensemble": state}, [1]))
    with pytest.raises(ValueError, match="another horizon"):
        ens(TensorDict({"action_chunk": torch.zeros(1, 6),
                        "ensemble": {"sum": torch.zeros(1, 4, 3), "weight": torch.zeros(1, 4)}}, [1]))


@pytest.fixture(scope="module")
def door_env():
    from torchrl_mcnn.envs.factory import make_env

    env = make_env("door-human")
    yield env
    env.close()


def _chunk_actor(obs_dim, horizon, action_dim, seed=0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(obs_dim, horizon * action_dim), torch.nn.Tanh())
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"])


def test_the_primer_resets_the_state_in_a_real_env_and_the_env_specs_check(door_env):
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import check_env_specs

    obs_dim, a = door_env.observation_spec["observation"].shape[-1], door_env.action_spec.shape[-1]
    policy = ActionChunkPolicy(_chunk_actor(obs_dim, 4, a), horizon=4, action_dim=a)
    env = TransformedEnv(door_env, policy.make_tensordict_primer())
    check_env_specs(env)
    first = env.rollout(6, policy, tensordict=env.reset(seed=3))
    td = env.rollout(6, policy, tensordict=env.reset(seed=3))  # a new episode starts from a zero state again
    assert torch.equal(td["action"], first["action"])
    chunks = td["action_chunk"].unflatten(-1, (4, a))
    assert torch.equal(td["action"][0], chunks[0, 0])
    assert torch.allclose(td["action"][1], (math.exp(0.01) * chunks[0, 1] + chunks[1, 0]) / (math.exp(0.01) + 1))
    assert torch.count_nonzero(td["ensemble", "weight"][0]) == 0  # zero at the reset


def test_evaluate_and_a_collector_run_the_chunked_policy(door_env):
    from torchrl.collectors import Collector

    from torchrl_mcnn.envs.factory import make_env
    from torchrl_mcnn.evaluation import evaluate

    obs_dim, a = door_env.observation_spec["observation"].shape[-1], door_env.action_spec.shape[-1]
    policy = ActionChunkPolicy(_chunk_actor(obs_dim, 3, a), horizon=3, action_dim=a)
    env = make_env("door-human")
    env.append_transform(policy.make_tensordict_primer())
    try:
        result = evaluate(policy, "door-human", episodes=2, seed=7, env=env)
        assert result.episodes == 2 and all(n == 200 for n in result.lengths)
    finally:
        env.close()
    # torchrl's collector finds the policy's make_tensordict_primer() and appends the primer itself
    collector = Collector(lambda: make_env("door-human"), policy, frames_per_batch=210, total_frames=210,
                          auto_register_policy_transforms=True)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    batch = batch.reshape(-1)
    starts = (batch["step_count"].reshape(-1) == 0).nonzero().squeeze(-1)
    assert starts.numel() >= 2  # the collector reset the env after 200 steps
    for t in starts.tolist():  # every episode's first action is its first prediction alone
        assert torch.equal(batch["action"][t], batch["action_chunk"][t].unflatten(-1, (3, a))[0])
