from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded

from torchrl_mcnn import MCNNActor, MLPBCActor, NearestNeighborActor, VINNActor
from torchrl_mcnn.memories.bank import MemoryBank


@pytest.fixture
def bank():
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(40, 6, generator=g)
    act = torch.rand(40, 2, generator=g) * 4 - 2  # env units in [-2, 2]
    return MemoryBank.from_tensors(obs, act)


SPEC = Bounded(-2.0, 2.0, shape=(2,))


class Constant(nn.Module):
    def __init__(self, value):
        super().__init__()
        self.value = nn.Parameter(torch.as_tensor(value, dtype=torch.float32))

    def forward(self, x):
        return self.value.expand(*x.shape[:-1], -1)


def test_actor_returns_memory_action_at_memory(bank):
    actor = MCNNActor(bank, action_spec=SPEC)
    out = actor(TensorDict({"observation": bank.observations.clone()}, [40]))
    assert torch.equal(out["action"], bank.actions)  # exactly, not up to a round trip through [-1, 1]
    assert torch.equal(out["memory", "weight"], torch.ones(40, 1))
    assert torch.equal(out["memory", "index"], torch.arange(40))
    assert torch.equal(out["memory", "distance"], torch.zeros(40, 1))
    assert torch.equal(out["memory", "action"], bank.actions)


def test_actor_far_from_memories_is_clipped_network(bank):
    raw = torch.tensor([3.0, -0.4])
    actor = MCNNActor(bank, Constant(raw), action_spec=SPEC, lipschitz=1.0)
    far = torch.full((5, 6), 1e3)
    out = actor(TensorDict({"observation": far}, [5]))
    expected_normalized = torch.tensor([1.0, -0.4])  # L * clip(g)
    assert torch.allclose(out["action"], (expected_normalized * 2).expand(5, 2))  # env units: [-2, 2]
    assert torch.all(out["memory", "weight"] == 0)


def test_actor_intermediate_weight_matches_formula(bank):
    raw = torch.tensor([0.5, -0.5])
    actor = MCNNActor(bank, Constant(raw), action_spec=SPEC, lamda=2.0, lipschitz=0.8)
    q = bank.observations[:3] + 0.05
    out = actor(TensorDict({"observation": q}, [3]))
    d = (bank.normalize(q) - bank.normalize(bank.observations[:3])).norm(dim=-1, keepdim=True)
    w = torch.exp(-2.0 * d)
    a_m = bank.actions[:3] / 2
    expected = (a_m * w + 0.8 * (1 - w) * raw) * 2
    assert torch.allclose(out["memory", "weight"], w, atol=1e-6)
    assert torch.allclose(out["action"], expected, atol=1e-5)


def test_actor_equals_mcnn_blend_in_normalized_units(bank):
    from torchrl_mcnn.functional import mcnn_blend

    torch.manual_seed(0)
    actor = MCNNActor(bank, action_spec=SPEC, lamda=3.0, lipschitz=0.7)
    q = bank.observations[:10] + 0.1 * torch.randn(10, 6)
    out = actor(TensorDict({"observation": q}, [10]))
    normalized, w = mcnn_blend(
        out["memory", "action"] / 2, out["memory", "distance"], out["mcnn", "raw_action"], lamda=3.0, lipschitz=0.7
    )
    assert torch.allclose(out["action"], normalized * 2, atol=1e-6)
    assert torch.equal(out["memory", "weight"], w)


def test_network_action_is_the_action_where_w_is_zero_and_ignores_the_memories(bank):
    raw = torch.tensor([3.0, -0.4])
    actor = MCNNActor(bank, Constant(raw), action_spec=SPEC, lipschitz=0.5, squash="tanh")
    at_memory = TensorDict({"observation": bank.observations[:4].clone()}, [4])
    net = actor.network_action(at_memory)
    assert list(at_memory.keys()) == ["observation"]  # nothing written
    expected = (0.5 * torch.tanh(raw) * 2).expand(4, 2)
    torch.testing.assert_close(net, expected)
    assert torch.equal(actor(at_memory.clone())["action"], bank.actions[:4])  # the blend returns the memory there
    far = TensorDict({"observation": torch.full((3, 6), 1e3)}, [3])
    torch.testing.assert_close(actor.network_action(far), actor(far.clone())["action"])
    # its gradient reaches the network at a memory, where the blended action's does not
    actor.network_action(at_memory).sum().backward()
    assert actor.backbone.module.value.grad.abs().sum() > 0


def test_actor_batch_shapes_and_backbone_module(bank):
    actor = MCNNActor(bank, nn.Linear(6, 2), action_spec=SPEC)
    out = actor(TensorDict({"observation": torch.randn(3, 4, 6)}, [3, 4]))
    assert out["action"].shape == (3, 4, 2) and out["memory", "weight"].shape == (3, 4, 1)


def test_actor_state_dict_gives_identical_actions(bank, tmp_path):
    actor = MCNNActor(bank, action_spec=SPEC)
    q = TensorDict({"observation": torch.randn(16, 6)}, [16])
    a = actor(q.clone())["action"]
    torch.save(actor.state_dict(), tmp_path / "actor.pt")
    other_bank = MemoryBank.from_tensors(torch.randn(7, 6), torch.rand(7, 2) * 4 - 2)
    fresh = MCNNActor(other_bank, action_spec=SPEC)
    fresh.load_state_dict(torch.load(tmp_path / "actor.pt"))
    assert torch.equal(fresh(q.clone())["action"], a)
    assert fresh.memory_bank.num_memories == 40


def test_actor_errors(bank):
    with pytest.raises(RuntimeError, match="the memory bank is empty"):
        MCNNActor(MemoryBank(6, 2))
    with pytest.raises(TypeError, match="needs a MemoryBank"):
        MCNNActor(torch.zeros(3))
    with pytest.raises(ValueError, match="finite action bounds"):
        MCNNActor(bank, action_low=float("-inf"), action_high=1.0)
    with pytest.raises(ValueError, match=r"action bounds have shape \(3,\)"):
        MCNNActor(bank, action_spec=Bounded(-1.0, 1.0, shape=(3,)))
    with pytest.raises(ValueError, match="lipschitz"):
        MCNNActor(bank, lipschitz=0.0)
    # the bank's actions span [-2, 2]: with the default bounds [-1, 1] the actor would return them anyway
    with pytest.raises(ValueError, match=r"memory actions lie outside the action bounds .* not in \[-1, 1\]"):
        MCNNActor(bank)
    actor = MCNNActor(bank, action_spec=SPEC)
    with pytest.raises(ValueError, match=r"'observation' has shape \(2, 5\)"):
        actor(TensorDict({"observation": torch.zeros(2, 5)}, [2]))
    with pytest.raises(KeyError, match="no 'observation' entry"):
        actor(TensorDict({"obs": torch.zeros(2, 6)}, [2]))
    with pytest.raises(ValueError, match="network output has shape"):
        MCNNActor(bank, nn.Linear(6, 3), action_spec=SPEC)(TensorDict({"observation": torch.zeros(2, 6)}, [2]))
    with pytest.raises(ValueError, match="new bank has obs/action sizes"):
        actor.set_memories(MemoryBank.from_tensors(torch.zeros(3, 4), torch.zeros(3, 2)))


def test_baselines_values():
    g = torch.Generator().manual_seed(3)
    obs, act = torch.randn(30, 4, generator=g), torch.rand(30, 2, generator=g)
    nn1 = NearestNeighborActor(obs, act)
    q = obs[:6] + 0.01
    out = nn1(TensorDict({"observation": q}, [6]))
    assert torch.equal(out["action"], act[:6])
    vinn = VINNActor(obs, act, k=10)
    out = vinn(TensorDict({"observation": q}, [6]))
    idx, dist = vinn.memory_bank.knn(q, 10)
    expected = (torch.softmax(-dist, -1).unsqueeze(-1) * act[idx]).sum(1)
    assert torch.allclose(out["action"], expected, atol=1e-6)
    # with k=1 VINN is 1-NN
    assert torch.equal(VINNActor(obs, act, k=1)(TensorDict({"observation": q}, [6]))["action"], act[:6])
    with pytest.raises(ValueError, match="k must be >= 1"):
        VINNActor(obs, act, k=0)
    with pytest.raises(ValueError, match="same N"):
        NearestNeighborActor(obs, act[:5])


def test_mlp_bc_actor_is_bounded_tanh():
    actor = MLPBCActor(torch.zeros(4), torch.ones(4), action_dim=3, action_low=0.0, action_high=2.0)
    out = actor(TensorDict({"observation": torch.randn(50, 4) * 100}, [50]))
    assert out["action"].min() >= 0 and out["action"].max() <= 2
    raw = out["mcnn", "raw_action"]
    assert torch.allclose(out["action"], 1 + torch.tanh(raw))
