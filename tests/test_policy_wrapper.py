"""MCNNPolicyWrapper: memories around any policy's action (the variant of Diffusion-BC eps and TorchRL's DiffusionActor)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Unbounded

from torchrl_mcnn.memories.bank import MemoryBank
from torchrl_mcnn.modules import MCNNPolicyWrapper
from torchrl_mcnn.modules.diffusion import DiffusionPolicyActor, make_torchrl_diffusion_actor


def _setup(scale: float = 1.0, seed: int = 0, n: int = 40, d: int = 3, a: int = 2):
    g = torch.Generator().manual_seed(seed)
    obs, act = torch.randn(n, d, generator=g), torch.rand(n, a, generator=g) * 1.6 - 0.8
    net = torch.nn.Linear(d, a)
    with torch.no_grad():
        net.weight.mul_(scale)
    policy = TensorDictModule(net, in_keys=["observation"], out_keys=["action"])
    return obs, act, policy


def _wrapped(obs, act, policy, lamda=10.0, **kw):
    return MCNNPolicyWrapper(policy, MemoryBank.from_tensors(obs, act), action_spec=Bounded(-1.0, 1.0, shape=(2,)),
                             lamda=lamda, **kw)


@settings(max_examples=40, deadline=None)
@given(scale=st.floats(0.1, 50.0), lamda=st.floats(0.0, 30.0), shift=st.floats(0.0, 2.0), seed=st.integers(0, 50))
def test_action_is_the_blend_and_its_deviation_is_bounded(scale, lamda, shift, seed):
    obs, act, policy = _setup(scale, seed)
    wrapped = _wrapped(obs, act, policy, lamda=lamda)
    query = obs[:10] + shift * torch.randn(10, 3, generator=torch.Generator().manual_seed(seed))
    td = wrapped(TensorDict({"observation": query}, [10]))
    match = wrapped.memory_bank.lookup(query)
    w = torch.exp(-lamda * match.distance).unsqueeze(-1)
    pi = policy(TensorDict({"observation": query}, [10]))["action"].clamp(-1, 1)
    torch.testing.assert_close(td["action"], match.action * w + (1 - w) * pi)
    torch.testing.assert_close(td["memory", "weight"], w)
    # |a - a_m| <= 2 L (1 - w) with L = 1 on [-1, 1], and the action inside the bounds, however large the policy's
    assert bool(((td["action"] - match.action).abs() <= 2 * (1 - w) + 1e-6).all())
    assert bool((td["action"].abs() <= 1 + 1e-6).all())


@settings(max_examples=20, deadline=None)
@given(scale=st.floats(0.1, 100.0), seed=st.integers(0, 50))
def test_at_a_memory_the_action_is_exactly_the_memory_action(scale, seed):
    obs, act, policy = _setup(scale, seed)
    td = _wrapped(obs, act, policy)(TensorDict({"observation": obs}, [obs.shape[0]]))
    assert torch.equal(td["action"], act)


def test_lambda_zero_is_one_nn_and_a_large_lambda_the_policy():
    obs, act, policy = _setup()
    wrapped = _wrapped(obs, act, policy, lamda=0.0)
    query = obs[:8] + 0.3
    torch.testing.assert_close(wrapped(TensorDict({"observation": query}, [8]))["action"],
                               act[wrapped.memory_bank.lookup(query).index])
    wrapped.blend.lamda = 1e9
    torch.testing.assert_close(wrapped(TensorDict({"observation": query}, [8]))["action"],
                               policy(TensorDict({"observation": query}, [8]))["action"].clamp(-1, 1))
    torch.testing.assert_close(wrapped.policy_action(TensorDict({"observation": query}, [8])),
                               policy(TensorDict({"observation": query}, [8]))["action"].clamp(-1, 1))


def test_k_nearest_memories_give_the_vinn_action_at_lambda_zero():
    obs, act, policy = _setup()
    wrapped = _wrapped(obs, act, policy, lamda=0.0, k=5)
    query = obs[:6] + 0.2
    idx, dist = wrapped.memory_bank.knn(query, 5)
    kappa = torch.softmax(-dist, -1)
    torch.testing.assert_close(wrapped(TensorDict({"observation": query}, [6]))["action"],
                               (kappa.unsqueeze(-1) * act[idx]).sum(-2))


def test_lambda_travels_with_the_state_dict_and_the_bank_after_load():
    obs, act, policy = _setup()
    a = _wrapped(obs, act, policy, lamda=3.0)
    obs2, act2, policy2 = _setup(seed=1)
    b = _wrapped(obs2, act2, policy2, lamda=0.5)
    b.load_state_dict(a.state_dict())
    assert float(b.blend.lamda) == 3.0
    query = obs[:5] + 0.1
    # the loaded bank searches its new memories (no stale search structure): the same actions as the source
    torch.testing.assert_close(b(TensorDict({"observation": query}, [5]))["action"],
                               a(TensorDict({"observation": query}, [5]))["action"])


def test_a_loaded_bank_with_actions_outside_the_bounds_is_refused_and_nothing_changes():
    obs, act, policy = _setup()
    wrapped = _wrapped(obs, act, policy, lamda=3.0)
    before = {k: v.clone() for k, v in wrapped.state_dict().items() if isinstance(v, torch.Tensor)}
    bad = wrapped.state_dict()
    key = next(k for k in bad if k.endswith("memory_bank.actions"))
    bad[key] = bad[key] * 5  # memory actions far outside [-1, 1]
    with pytest.raises(ValueError, match="MCNNPolicyWrapper: .* memory actions lie outside the action bounds"):
        wrapped.load_state_dict(bad)
    after = wrapped.state_dict()
    assert all(torch.equal(after[k], v) for k, v in before.items())


def test_a_seeded_diffusion_policy_inside_gives_its_own_actions_far_from_memories():
    """The variant of Diffusion-BC (eps) at lambda 1e9: the policy's sampled action, the same noise draw."""
    obs, act, _ = _setup()
    spec = Bounded(-1.0, 1.0, shape=(2,))
    diff = DiffusionPolicyActor.from_data(obs, spec, prediction="epsilon", num_steps=3, seed=0, hidden=16, depth=1)
    wrapped = _wrapped(obs, act, diff, lamda=1e9)
    query = TensorDict({"observation": obs[:4] + 0.5}, [4])
    diff.sampler.reseed()
    want = diff(query.clone())["action"]
    diff.sampler.reseed()
    torch.testing.assert_close(wrapped(query.clone())["action"], want.clamp(-1, 1))
    diff.sampler.reseed()
    at_memory = wrapped(TensorDict({"observation": obs[:4]}, [4]))["action"]
    assert torch.equal(at_memory, act[:4])


def test_torchrl_diffusion_actor_inside_is_bounded():
    """TorchRL's DiffusionActor does not clamp its action; inside the wrapper the action is within the bounds."""
    obs, act, _ = _setup()
    actor, _ = make_torchrl_diffusion_actor(3, Bounded(-1.0, 1.0, shape=(2,)), num_steps=3)
    wrapped = _wrapped(obs, act, actor, lamda=1e9)
    td = wrapped(TensorDict({"observation": obs[:16] * 3}, [16]))
    assert bool((td["action"].abs() <= 1.0).all()) and torch.isfinite(td["action"]).all()


def test_errors_name_what_is_wrong():
    obs, act, policy = _setup()
    bank = MemoryBank.from_tensors(obs, act)
    spec = Bounded(-1.0, 1.0, shape=(2,))
    with pytest.raises(TypeError, match="TensorDictModule policy"):
        MCNNPolicyWrapper(torch.nn.Linear(3, 2), bank, action_spec=spec)
    with pytest.raises(TypeError, match="MemoryBank"):
        MCNNPolicyWrapper(policy, (obs, act), action_spec=spec)
    with pytest.raises(RuntimeError, match="MCNNPolicyWrapper: the memory bank is empty"):
        MCNNPolicyWrapper(policy, MemoryBank(3, 2), action_spec=spec)
    with pytest.raises(ValueError, match="k=41 but the bank holds 40"):
        MCNNPolicyWrapper(policy, bank, action_spec=spec, k=41)
    with pytest.raises(ValueError, match="size 2"):
        MCNNPolicyWrapper(policy, bank, action_spec=Bounded(-1.0, 1.0, shape=(3,)))
    with pytest.raises(ValueError, match="outside the action bounds"):
        MCNNPolicyWrapper(policy, bank, action_spec=Bounded(-0.5, 0.5, shape=(2,)))
    with pytest.raises((TypeError, ValueError), match="[Bb]ounded|bounds"):
        MCNNPolicyWrapper(policy, bank, action_spec=Unbounded(shape=(2,)))
    wrong_key = MCNNPolicyWrapper(policy, bank, action_spec=spec, policy_out_key="act")
    with pytest.raises(KeyError, match="wrote no 'act' entry"):
        wrong_key(TensorDict({"observation": obs[:2]}, [2]))
    wide = TensorDictModule(torch.nn.Linear(3, 3), in_keys=["observation"], out_keys=["action"])
    with pytest.raises(ValueError, match=r"shape \(2, 3\).*\(2, 2\).*broadcast"):
        MCNNPolicyWrapper(wide, bank, action_spec=spec)(TensorDict({"observation": obs[:2]}, [2]))
    with pytest.raises(ValueError, match="lamda"):
        MCNNPolicyWrapper(policy, bank, action_spec=spec, lamda=-1.0)
    assert math.isfinite(float(MCNNPolicyWrapper(policy, bank, action_spec=spec).blend.lamda))
