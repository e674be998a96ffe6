from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs.utils import check_env_specs

from torchrl_mcnn import MCNNActor, MCNNLoss, MemoryTransform, build_memories
from torchrl_mcnn.envs.factory import make_env


@pytest.fixture(scope="module")
def door_data(door_pairs):
    obs, act = door_pairs
    return TensorDict({"observation": obs, "action": act}, [obs.shape[0]])


def test_init_memories_from_tensordict_and_replay_buffer(door_data):
    t = MemoryTransform()
    assert not t.initialized
    bank = t.init_memories(door_data, method="random", fraction=0.1, seed=0)
    assert t.initialized and bank.num_memories == round(0.1 * door_data.shape[0])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(door_data.shape[0]), batch_size=64)
    rb.extend(door_data)
    t2 = MemoryTransform()
    bank2 = t2.init_memories(rb, method="random", fraction=0.1, seed=0)
    assert torch.equal(bank2.indices, bank.indices)
    assert torch.equal(bank2.observations, door_data["observation"][bank.indices])


def test_transform_on_replay_buffer_writes_exact_memory_keys(door_data):
    t = MemoryTransform()
    t.init_memories(door_data, method="kmeans", fraction=0.05, seed=0)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(door_data.shape[0]), batch_size=128, transform=t)
    rb.extend(door_data)
    batch = rb.sample()
    match = t.memory_bank.lookup(batch["observation"])
    assert torch.equal(batch["memory", "index"], match.index)
    assert torch.equal(batch["memory", "distance"], match.distance.unsqueeze(-1))
    assert torch.equal(batch["memory", "action"], match.action)
    # a memory's own point has distance 0
    mem_idx = t.memory_bank.indices[:5]
    out = t(door_data[mem_idx].clone())
    assert torch.all(out["memory", "distance"] == 0)


def test_loss_reuses_transform_keys_and_matches_direct_lookup(door_data):
    actor = MCNNActor(build_memories(door_data["observation"], door_data["action"], method="random", seed=0))
    t = MemoryTransform(actor.memory_bank)
    rb = ReplayBuffer(storage=LazyTensorStorage(door_data.shape[0]), batch_size=32, transform=t)
    rb.extend(door_data)
    batch = rb.sample()
    with torch.no_grad():
        reused = MCNNLoss(actor, reuse_memory_keys=True)(batch.clone())["loss_bc"]
        direct = MCNNLoss(actor)(batch.exclude("memory"))["loss_bc"]
    assert torch.allclose(reused, direct)
    # the reuse really skips the search: fake keys (w = 1 at the expert action) give a zero loss
    fake = batch.clone()
    fake["memory", "action"] = fake["action"]
    fake["memory", "distance"] = torch.zeros(32, 1)
    with torch.no_grad():
        assert float(MCNNLoss(actor, reuse_memory_keys=True)(fake)["loss_bc"]) == pytest.approx(0.0, abs=1e-10)
    assert actor.lookup.reuse is False  # only inside the loss


def test_actor_rollout_never_reuses_stale_memory_keys(door_env_bank):
    actor = MCNNActor(door_env_bank)
    env = make_env("door-human", seed=0)
    td = env.rollout(15, actor)
    match = door_env_bank.lookup(td["observation"])
    assert torch.equal(td["memory", "index"], match.index)
    env.close()


@pytest.fixture(scope="module")
def door_env_bank(door_pairs):
    obs, act = door_pairs
    return build_memories(obs, act, method="random", fraction=0.1, seed=0)


def _door_env(bank):
    env = make_env("door-human")
    env.append_transform(MemoryTransform(bank))
    return env


def test_transform_in_env_passes_check_env_specs_and_rolls_out(door_env_bank):
    env = _door_env(door_env_bank)
    env.set_seed(0)
    check_env_specs(env)
    td = env.rollout(10)
    assert td["memory", "index"].shape == (10,) and td["next", "memory", "distance"].shape == (10, 1)
    match = door_env_bank.lookup(td["next", "observation"])
    assert torch.equal(td["next", "memory", "index"], match.index)
    env.close()


def test_transform_errors():
    t = MemoryTransform()
    with pytest.raises(RuntimeError, match="MemoryBank is empty"):
        t(TensorDict({"observation": torch.zeros(2, 3)}, [2]))
    env = make_env("door-human")
    with pytest.raises(RuntimeError, match="Call `transform.init_memories"):
        env.append_transform(MemoryTransform())
        env.observation_spec  # noqa: B018
    env.close()
    with pytest.raises(KeyError, match="no 'obs' entry in the data"):
        MemoryTransform().init_memories(TensorDict({"observation": torch.zeros(3, 2)}, [3]), action_key="obs")
    with pytest.raises(ValueError, match="exactly one observation key"):
        MemoryTransform(in_keys=["a", "b"])
    with pytest.raises(TypeError, match="Expected a TensorDict or a ReplayBuffer"):
        MemoryTransform().init_memories([1, 2, 3])


def test_actor_in_env_rollout_and_collector(door_env_bank):
    actor = MCNNActor(door_env_bank)
    env = make_env("door-human", seed=0)
    td = env.rollout(20, actor)
    assert td["action"].shape == (20, 28) and td["memory", "weight"].shape == (20, 1)
    assert td["action"].abs().max() <= 1.0
    collector = Collector(env, actor, frames_per_batch=25, total_frames=50)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0]["action"].shape == (25, 28)
    assert ("memory", "weight") in batches[0].keys(True)
    env.close()
