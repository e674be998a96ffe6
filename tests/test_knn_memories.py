"""The k-nearest-memory term and the network's input normalization (issue 9, items 0 and 1), on the real door demos."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_mcnn import MCNNActor, MCNNLoss, MemoryTransform, VINNActor, build_memories
from torchrl_mcnn.functional import mcnn_blend
from torchrl_mcnn.modules.mcnn import knn_memory_term
from torchrl_mcnn.modules.mlp import MLPBCActor
from torchrl_mcnn.modules.normalization import INPUT_NORMS, input_normalization


@pytest.fixture(scope="module")
def data(door_pairs):
    obs, act = door_pairs
    return obs[:2000], act[:2000], obs[4000:4200]


def _bank(data, n=200, seed=0):
    obs, act, _ = data
    return build_memories(obs, act, method="random", num_memories=n, seed=seed)


def test_k1_is_exactly_the_paper_blend(data):
    obs, act, q = data
    bank = _bank(data)
    torch.manual_seed(0)
    actor = MCNNActor(bank, lamda=3.0)
    out = actor(TensorDict({"observation": q}, [len(q)]))
    a, w = mcnn_blend(out["memory", "action"], out["memory", "distance"], out["mcnn", "raw_action"], lamda=3.0)
    torch.testing.assert_close(out["action"], a, rtol=0, atol=1e-6)
    torch.testing.assert_close(out["memory", "weight"], w, rtol=0, atol=0)
    # and k = 1 through the k-NN code path gives the same numbers
    a1, w1 = knn_memory_term(out["memory", "action"].unsqueeze(-2), out["memory", "distance"], 3.0)
    torch.testing.assert_close(w1, w, rtol=0, atol=1e-7)
    torch.testing.assert_close(a1, out["memory", "action"], rtol=0, atol=0)


def test_knn_actor_at_lambda_zero_is_vinn(data):
    obs, act, q = data
    vinn = VINNActor(obs, act, k=10)
    from torchrl_mcnn.memories.bank import MemoryBank

    bank = MemoryBank.from_tensors(obs, act, loc=vinn.memory_bank.loc, scale=vinn.memory_bank.scale)
    actor = MCNNActor(bank, lamda=0.0, k=10)
    out = actor(TensorDict({"observation": q}, [len(q)]))
    ref = vinn(TensorDict({"observation": q}, [len(q)]))
    torch.testing.assert_close(out["action"], ref["action"], rtol=0, atol=1e-6)
    assert out["memory", "neighbors", "index"].shape == (len(q), 10)
    assert torch.equal(out["memory", "index"], out["memory", "neighbors", "index"][:, 0])


def test_knn_keys_through_the_transform_and_the_loss(data):
    obs, act, q = data
    bank = _bank(data)
    t = MemoryTransform(bank, k=4)
    stored = t(TensorDict({"observation": obs[:256], "action": act[:256]}, [256]))
    actor = MCNNActor(bank, k=4, lamda=1.0)
    loss = MCNNLoss(actor, reuse_memory_keys=True)
    fresh = MCNNLoss(actor)
    with torch.no_grad():
        torch.testing.assert_close(loss(stored.clone())["loss_bc"],
                                   fresh(TensorDict({"observation": obs[:256], "action": act[:256]}, [256]))["loss_bc"])
    out = loss(stored.clone())
    out["loss_bc"].backward()
    assert actor.backbone.module[0].weight.grad is not None


def test_knn_transform_spec_in_an_env(door_pairs):
    from torchrl_mcnn.envs.factory import make_env

    obs, act = door_pairs
    env = make_env("door-human", seed=0)
    t = MemoryTransform(k=3)
    t.init_memories(TensorDict({"observation": obs[:1000], "action": act[:1000]}, [1000]), method="random",
                    fraction=0.1, seed=0)
    env.append_transform(t)
    check_env_specs(env)
    td = env.rollout(3, MCNNActor(t.memory_bank, k=3))
    assert td["memory", "neighbors", "action"].shape == (3, 3, 28)
    env.close()


def test_k_is_saved_and_checked(data, tmp_path):
    bank = _bank(data)
    a = MCNNActor(bank, k=5, kernel_temperature=0.5)
    b = MCNNActor.from_state_dict(a.state_dict())
    assert b.blend.k == 5 and b.lookup.k == 5 and b.blend.temperature == 0.5
    q = data[2]
    torch.testing.assert_close(b(TensorDict({"observation": q}, [len(q)]))["action"],
                               a(TensorDict({"observation": q}, [len(q)]))["action"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="k=5 memories, this one k=1"):
        MCNNActor(bank).load_state_dict(a.state_dict())


def test_k_errors(data):
    bank = _bank(data, n=20)
    with pytest.raises(ValueError, match="k=21 but the bank holds 20"):
        MCNNActor(bank, k=21)
    for bad in (0, -1, 2.5, "3", True):
        with pytest.raises(ValueError, match="k \\(the number of nearest memories\\) must be an int"):
            MCNNActor(bank, k=bad)
    with pytest.raises(ValueError, match="temperature must be > 0"):
        MCNNActor(bank, k=2, kernel_temperature=0.0)
    with pytest.raises(ValueError, match="distances have shape"):
        knn_memory_term(torch.zeros(4, 3, 2), torch.zeros(4, 2), 1.0)


@settings(max_examples=40, deadline=None)
@given(k=st.integers(1, 12), lam=st.floats(0.0, 30.0), temp=st.floats(0.05, 5.0), seed=st.integers(0, 1000))
def test_knn_deviation_bound(door_pairs, k, lam, temp, seed):
    """For any k: |a - a_m| <= 2 L (1 - w) in normalized units, with a_m the kernel-weighted memory action."""
    obs, act = door_pairs
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, obs.shape[0], (16, k), generator=g)
    actions = act[idx]
    dist = (torch.rand(16, k, generator=g) * 3).sort(-1).values
    a_m, w = knn_memory_term(actions, dist, lam, temp)
    assert ((w >= 0) & (w <= 1 + 1e-6)).all() and (a_m.abs() <= 1 + 1e-6).all()
    raw = torch.randn(16, 28, generator=g) * 4
    a = a_m * w + (1 - w) * raw.clamp(-1, 1)
    assert ((a - a_m).abs() <= 2 * (1 - w) + 1e-6).all()


# ----------------------------------------------------------------------------- input normalization
def test_input_normalizations_values(data):
    obs = data[0]
    loc, scale, clip = input_normalization(obs, "none")
    assert torch.equal(loc, torch.zeros(39)) and torch.equal(scale, torch.ones(39)) and clip is None
    loc, scale, _ = input_normalization(obs, "zscore")
    torch.testing.assert_close(loc, obs.mean(0))
    torch.testing.assert_close(scale, obs.std(0, unbiased=False).clamp_min(1e-3))
    _, iso, _ = input_normalization(obs, "isotropic")
    assert torch.allclose(iso, iso[0].expand(39))
    _, _, clip = input_normalization(obs, "zscore_clip", clip=5.0)
    actor = MLPBCActor(*input_normalization(obs, "zscore_clip")[:2], 28, input_clip=clip)
    out = actor(TensorDict({"observation": obs[:10] * 100}, [10]))
    assert out["mcnn", "observation"].abs().max() <= 5.0
    with pytest.raises(ValueError, match="Unknown input normalization 'pca'"):
        input_normalization(obs, "pca")
    assert set(INPUT_NORMS) == {"none", "zscore", "zscore_clip", "isotropic"}


def test_network_input_is_separate_from_the_search_space(data):
    obs, act, q = data
    bank = _bank(data)
    loc, scale, _ = input_normalization(obs, "none")
    actor = MCNNActor(bank, input_loc=loc, input_scale=scale)
    out = actor(TensorDict({"observation": q}, [len(q)]))
    torch.testing.assert_close(out["mcnn", "observation"], q)  # the network sees raw observations
    ref = MCNNActor(bank)(TensorDict({"observation": q}, [len(q)]))  # the memories are searched as before
    assert torch.equal(out["memory", "index"], ref["memory", "index"])
    restored = MCNNActor.from_state_dict(actor.state_dict())
    torch.testing.assert_close(restored(TensorDict({"observation": q}, [len(q)]))["action"], out["action"])


# ----------------------------------------------------------------------------- selection from the data alone
def test_leave_episodes_out_and_errors(door_demos):
    from torchrl_mcnn.selection import leave_episodes_out

    episodes = torch.cat([torch.full((len(d["actions"]),), i) for i, d in enumerate(door_demos[:5])])
    folds = leave_episodes_out(episodes, num_folds=3, seed=1)
    held_sets = [set(episodes[h].tolist()) for _, h in folds]
    assert sorted(i for s in held_sets for i in s) == [0, 1, 2, 3, 4]  # each episode held out exactly once
    for train, held in folds:
        assert not (set(episodes[train].tolist()) & set(episodes[held].tolist()))  # no episode on both sides
    with pytest.raises(ValueError, match="holding episodes out needs at least 2"):
        leave_episodes_out(torch.zeros(10, dtype=torch.long))
    with pytest.raises(ValueError, match="num_folds must be >= 2"):
        leave_episodes_out(episodes, num_folds=1)


def test_variant_action_errors_match_the_actor(data):
    """The vectorised held-out errors equal those of the actor built for each candidate."""
    from torchrl_mcnn.memories.bank import MemoryBank
    from torchrl_mcnn.selection import choose_candidate, variant_action_errors

    obs, act, q = data
    torch.manual_seed(0)
    base = MCNNActor(MemoryBank.from_tensors(obs, act), squash="tanh")
    held_act = act[:200] * 0.5
    errors = variant_action_errors(base, obs[200:], act[200:], q, held_act, ks=(1, 4), lambdas=(0.0, 1.0, 1e9))
    for (k, lam), err in errors.items():
        bank = MemoryBank.from_tensors(obs[200:], act[200:], loc=base.memory_bank.loc, scale=base.memory_bank.scale,
                                       eps=0.0)
        cand = MCNNActor(bank, k=k, lamda=lam, squash="tanh")
        cand.backbone.load_state_dict(base.backbone.state_dict())
        pred = cand(TensorDict({"observation": q}, [len(q)]))["action"]
        assert err == pytest.approx(float((pred - held_act).pow(2).mean()), rel=1e-4, abs=1e-7)
        mae = variant_action_errors(base, obs[200:], act[200:], q, held_act, ks=(k,), lambdas=(lam,), metric="mae")
        assert mae[(k, lam)] == pytest.approx(float((pred - held_act).abs().mean()), rel=1e-4, abs=1e-7)
    with pytest.raises(ValueError, match="metric must be one of mse, mae, got 'rmse'"):
        variant_action_errors(base, obs[200:], act[200:], q, held_act, metric="rmse")
    assert choose_candidate(errors, higher_is_better=False) == min(errors, key=errors.get)
    assert choose_candidate({"a": 1.0, "b": 1.0}, higher_is_better=True) == "a"
    # a search done once (nearest_memories) gives exactly the same errors; a wrong-shaped one is refused
    from torchrl_mcnn.selection import nearest_memories

    found = nearest_memories(base, obs[200:], q, 4)
    again = variant_action_errors(base, obs[200:], act[200:], q, held_act, ks=(1, 4), lambdas=(0.0, 1.0, 1e9),
                                  neighbours=found)
    assert again == errors
    with pytest.raises(ValueError, match=r"neighbours have shapes .*expected \(200, >= 4\)"):
        variant_action_errors(base, obs[200:], act[200:], q, held_act, ks=(1, 4), neighbours=(found[0][:, :1],
                                                                                               found[1][:, :1]))
    with pytest.raises(ValueError, match="neighbour indices span .* the search was made among other memories"):
        variant_action_errors(base, obs[200:210], act[200:210], q, held_act, ks=(1, 4), neighbours=found)


# ----------------------------------------------------------------------------- a fast search backend in the bank
def test_bank_with_an_ivf_backend_matches_exact_and_follows_changes(door_pairs):
    from torchrl_mcnn.memories.bank import MemoryBank

    obs, act = door_pairs
    exact = MemoryBank.from_tensors(obs, act)
    fast = MemoryBank.from_tensors(obs, act)
    q = obs[::7] + 0.01 * torch.randn(obs[::7].shape, generator=torch.Generator().manual_seed(0))
    fast.set_search_backend("ivf", calibration_queries=fast.normalize(q[:500]))
    recall = (fast.lookup(q).index == exact.lookup(q).index).float().mean()
    assert recall >= 0.99
    # derived state: after loading other memories, the index is rebuilt (no stale answers)
    other = MemoryBank.from_tensors(obs[:3000].flip(0), act[:3000].flip(0))
    fast.load_state_dict(other.state_dict())
    assert fast.search_backend == "exact"  # the saved bank's backend comes with its state
    fast.set_search_backend("ivf")
    recall = (fast.lookup(q).index == other.lookup(q).index).float().mean()
    assert recall >= 0.95
    assert MemoryBank.from_state_dict(fast.state_dict()).search_backend == "ivf"


def test_unknown_or_missing_backend(monkeypatch):
    import sys

    from torchrl_mcnn.memories.bank import MemoryBank

    with pytest.raises(ValueError, match="unknown search backend 'annoy'"):
        MemoryBank(3, 1, search_backend="annoy")
    monkeypatch.setitem(sys.modules, "faiss", None)
    with pytest.raises(ImportError, match="pip install faiss-cpu"):
        MemoryBank(3, 1, search_backend="faiss")


def test_knn_weight_never_exceeds_one_in_float32():
    """w is a convex combination of values in [0, 1]; summed in float32 it can round above 1 (lambda 0, k > 1),
    which would make the bound 2 L (1 - w) negative: the term clamps it."""
    from torchrl_mcnn.modules.mcnn import knn_memory_term

    g = torch.Generator().manual_seed(0)
    d = torch.rand(4096, 11, generator=g) * 3
    kappa = torch.softmax(-d / 0.2556, -1)
    assert (kappa.sum(-1) > 1).any()  # the rounding this guards against happens on these inputs
    _, w = knn_memory_term(torch.zeros(4096, 11, 2), d, 0.0, temperature=0.2556)
    assert (w <= 1).all() and (w >= 1 - 1e-6).all()
