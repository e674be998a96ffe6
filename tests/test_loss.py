from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import BCLoss

from torchrl_mcnn import MCNNActor, MCNNLoss, build_memories
from torchrl_mcnn.memories.bank import MemoryBank


def _train(loss_module, params, obs, act, steps=300, seed=0):
    torch.manual_seed(seed)
    opt = torch.optim.Adam(params, lr=3e-4)
    g = torch.Generator().manual_seed(seed)
    losses = []
    for _ in range(steps):
        idx = torch.randint(0, obs.shape[0], (256,), generator=g)
        out = loss_module(TensorDict({"observation": obs[idx], "action": act[idx]}, [256]))
        opt.zero_grad()
        out["loss_bc"].backward()
        opt.step()
        losses.append(out["loss_bc"].item())
    return losses


@pytest.mark.parametrize("which", ["bcloss", "mcnnloss"])
def test_training_on_door_demos_lowers_the_loss(door_pairs, which):
    obs, act = door_pairs
    torch.manual_seed(0)
    bank = build_memories(obs, act, method="kmeans", fraction=0.1, seed=0)
    actor = MCNNActor(bank)
    loss = BCLoss(actor, loss_function="mse") if which == "bcloss" else MCNNLoss(actor)
    with torch.no_grad():
        held = torch.arange(0, obs.shape[0], 7)
        before = float(loss(TensorDict({"observation": obs[held], "action": act[held]}, [held.numel()]))["loss_bc"])
    losses = _train(loss, actor.parameters(), obs, act, steps=300)
    with torch.no_grad():
        after = float(loss(TensorDict({"observation": obs[held], "action": act[held]}, [held.numel()]))["loss_bc"])
    assert sum(losses[-20:]) / 20 < 0.5 * sum(losses[:20]) / 20
    assert after < 0.5 * before


def test_mcnn_loss_steps_beta_schedule_and_diagnostics():
    obs, act = torch.randn(64, 3), torch.rand(64, 2) * 2 - 1
    actor = MCNNActor(MemoryBank.from_tensors(obs[:8], act[:8]))
    loss = MCNNLoss(actor)
    td = TensorDict({"observation": obs, "action": act}, [64])
    betas = [float(loss(td)["beta"]) for _ in range(101)]
    assert betas[0] == pytest.approx(0.99) and betas[10] == pytest.approx(0.891) and betas[100] == 0.0
    assert int(loss.step) == 101
    assert actor.blend.beta == 0.0  # outside the loss: hard clip
    with torch.no_grad():
        out = loss(td)
    assert float(out["beta"]) == 0.0 and int(loss.step) == 101  # evaluation does not step
    # diagnostics equal the actor's own keys
    full = actor(td.clone())
    assert float(out["memory_weight"]) == pytest.approx(float(full["memory", "weight"].mean()))
    assert float(out["memory_distance"]) == pytest.approx(float(full["memory", "distance"].mean()))
    # the step is in the state dict (resume continues the schedule)
    other = MCNNLoss(MCNNActor(MemoryBank.from_tensors(obs[:8], act[:8])))
    other.load_state_dict(loss.state_dict())
    assert int(other.step) == 101


def test_mcnn_loss_value_and_reduction():
    obs, act = torch.randn(32, 3), torch.rand(32, 2) * 4 - 2
    actor = MCNNActor(MemoryBank.from_tensors(obs[:4], act[:4]), action_low=-2.0, action_high=2.0)
    td = TensorDict({"observation": obs, "action": act}, [32])
    with torch.no_grad():
        pred = actor(td.clone())["action"]
        expected = ((pred / 2 - act / 2) ** 2).mean()
        assert float(MCNNLoss(actor)(td)["loss_bc"]) == pytest.approx(float(expected), rel=1e-5)
        none = MCNNLoss(actor, reduction="none")(td)["loss_bc"]
        assert none.shape == (32, 2)
        s = MCNNLoss(actor, reduction="sum")(td)["loss_bc"]
        assert float(s) == pytest.approx(float(none.sum()), rel=1e-5)


@pytest.mark.parametrize("which", ["bcloss", "mcnnloss"])
@pytest.mark.parametrize("new_size", [20, 50])
def test_rebuilt_memories_are_visible_to_an_existing_loss(which, new_size):
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(200, 4, generator=g), torch.rand(200, 2, generator=g) * 2 - 1
    actor = MCNNActor(build_memories(obs, act, method="random", num_memories=20, seed=0))
    loss = BCLoss(actor, loss_function="mse") if which == "bcloss" else MCNNLoss(actor)
    rebuilt = build_memories(obs, act, method="random", num_memories=new_size, seed=1)
    fresh = [i for i in rebuilt.indices.tolist() if i not in set(actor.memory_bank.indices.tolist())]
    td = TensorDict({"observation": obs[fresh], "action": act[fresh]}, [len(fresh)])
    with torch.no_grad():
        before = float(loss(td.clone())["loss_bc"])
    actor.set_memories(rebuilt)
    if which == "bcloss" and new_size != 20:
        # BCLoss keeps the tensors of the old 20 memories: the lookup through them refuses to run
        with pytest.raises(RuntimeError, match="holds 20 memories but the bank was rebuilt with 50"):
            loss(td.clone())
        return
    with torch.no_grad():
        after = float(loss(td.clone())["loss_bc"])
    # the new memories sit exactly at these observations: w = 1 and the loss is 0
    assert before > 1e-3
    assert after == pytest.approx(0.0, abs=1e-10)
    if which == "mcnnloss":  # the loss's own state follows the actor's resized bank
        assert loss.state_dict()["actor_network_params.module.0.memory_bank.observations"].shape[0] == new_size


def test_mcnn_loss_errors():
    obs, act = torch.randn(8, 3), torch.rand(8, 2)
    actor = MCNNActor(MemoryBank.from_tensors(obs, act))
    with pytest.raises(TypeError, match="needs an MCNNActor"):
        MCNNLoss(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="Unknown beta_schedule"):
        MCNNLoss(actor, beta_schedule="cosine")
    with pytest.raises(ValueError, match="Unknown reduction"):
        MCNNLoss(actor, reduction="max")
    loss = MCNNLoss(actor)
    with pytest.raises(KeyError, match="no expert action at 'action'"):
        loss(TensorDict({"observation": obs}, [8]))
    with pytest.raises(ValueError, match=r"expert action 'action' has shape \(8, 3\)"):
        loss(TensorDict({"observation": obs, "action": torch.zeros(8, 3)}, [8]))
    loss.set_keys(action="expert")
    assert "expert" in loss.in_keys


def test_train_on_network_fits_the_bounded_network_alone():
    obs, act = torch.randn(64, 3), torch.rand(64, 2) * 2 - 1
    actor = MCNNActor(MemoryBank.from_tensors(obs, act), squash="tanh")  # every point is a memory
    td = TensorDict({"observation": obs, "action": act}, [64])
    with torch.no_grad():
        blend_loss = float(MCNNLoss(actor)(td.clone())["loss_bc"])
        net_loss = float(MCNNLoss(actor, train_on="network")(td.clone())["loss_bc"])
        raw = actor(td.clone())["mcnn", "raw_action"]
    assert blend_loss == pytest.approx(0.0, abs=1e-10)  # w = 1 at every point
    assert net_loss == pytest.approx(float(((torch.tanh(raw) - act) ** 2).mean()), rel=1e-5)
    with pytest.raises(ValueError, match="Unknown train_on"):
        MCNNLoss(actor, train_on="memories")
