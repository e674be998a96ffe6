"""Issue 8, core: memory state that never goes stale, policy-defining state that is saved, masks, bad input.

Every case here failed before the fix (stale search tensors after a weight transfer, lamda not saved,
MCNNLoss ignoring masks, NaN lamda accepted, ...). The data are the real human door demos.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.objectives import BCLoss

from torchrl_mcnn import MCNNActor, MCNNLoss, MemoryBank, MemoryTransform, build_memories
from torchrl_mcnn.functional import mcnn_blend


@pytest.fixture(scope="module")
def pairs(door_pairs):
    obs, act = door_pairs
    return obs[:3000], act[:3000]


def _actor(pairs, seed: int, n: int = 300, **kwargs) -> MCNNActor:
    obs, act = pairs
    torch.manual_seed(seed)
    return MCNNActor(build_memories(obs, act, method="random", num_memories=n, seed=seed), **kwargs)


def _exact(actor: MCNNActor, obs: torch.Tensor) -> torch.Tensor:
    """The nearest memory by a fresh, cache-free search over the actor's current buffers."""
    bank = actor.memory_bank
    normed = (bank.observations - bank.loc) / bank.scale
    q = (obs - bank.loc) / bank.scale
    return torch.cdist(q, normed).argmin(-1)


def _check_fresh(actor: MCNNActor, reference: MCNNActor, obs: torch.Tensor) -> None:
    """``actor`` looks up and acts exactly like ``reference`` (whose state it should now hold)."""
    td = actor(TensorDict({"observation": obs}, [obs.shape[0]]))
    ref = reference(TensorDict({"observation": obs}, [obs.shape[0]]))
    assert torch.equal(td["memory", "index"], _exact(actor, obs))
    assert torch.equal(td["memory", "index"], ref["memory", "index"])
    torch.testing.assert_close(td["action"], ref["action"], rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def queries(door_pairs):
    obs, _ = door_pairs
    return obs[3000:3400]


# ----------------------------------------------------------------------------- 3. weight transfer paths
def test_loss_load_state_dict_updates_the_actor_lookup(pairs, queries):
    a, b = _actor(pairs, 0), _actor(pairs, 1)
    loss_a, loss_b = MCNNLoss(a), MCNNLoss(b)
    a(TensorDict({"observation": queries}, [len(queries)]))  # warm the search tensors
    loss_a.load_state_dict(loss_b.state_dict())
    _check_fresh(a, b, queries)


def test_loss_load_state_dict_with_a_bank_of_another_size(pairs, queries):
    a, b = _actor(pairs, 0, n=300), _actor(pairs, 1, n=120)
    loss_a, loss_b = MCNNLoss(a), MCNNLoss(b)
    loss_a.load_state_dict(loss_b.state_dict())
    assert a.memory_bank.num_memories == 120
    _check_fresh(a, b, queries)
    td = TensorDict({"observation": queries, "action": pairs[1][:400]}, [400])
    torch.testing.assert_close(loss_a(td.clone())["loss_bc"], loss_b(td.clone())["loss_bc"])


def test_torchrl_checkpoint_of_the_loss_alone(pairs, queries, tmp_path):
    from torchrl.checkpoint import Checkpoint

    a, b = _actor(pairs, 0), _actor(pairs, 1, n=200)
    a(TensorDict({"observation": queries}, [len(queries)]))
    Checkpoint(loss=MCNNLoss(b)).save(str(tmp_path / "ckpt"))
    Checkpoint(loss=MCNNLoss(a)).load(str(tmp_path / "ckpt"))
    _check_fresh(a, b, queries)


def test_from_module_data_update_(pairs, queries):
    a, b = _actor(pairs, 0), _actor(pairs, 1)
    a(TensorDict({"observation": queries}, [len(queries)]))
    TensorDict.from_module(a).data.update_(TensorDict.from_module(b).data)
    _check_fresh(a, b, queries)


def test_in_place_copy_of_one_buffer_is_detected(pairs, queries):
    a, b = _actor(pairs, 0), _actor(pairs, 1)
    a(TensorDict({"observation": queries}, [len(queries)]))
    with torch.no_grad():
        a.memory_bank.observations.copy_(b.memory_bank.observations)
        a.memory_bank.actions.copy_(b.memory_bank.actions)
    assert torch.equal(a.lookup(TensorDict({"observation": queries}, [400]))["memory", "index"], _exact(a, queries))


def test_to_module_swaps_in_another_bank(pairs, queries):
    a, b = _actor(pairs, 0), _actor(pairs, 1, n=150)
    before = a(TensorDict({"observation": queries}, [400]))["action"]
    with TensorDict.from_module(b).to_module(a):
        _check_fresh(a, b, queries)
    # and back: a's own memories again
    torch.testing.assert_close(a(TensorDict({"observation": queries}, [400]))["action"], before, rtol=0, atol=0)


def test_loss_double_and_float64_batches(pairs, queries):
    a = _actor(pairs, 0)
    loss = MCNNLoss(a).double()
    td = TensorDict({"observation": queries.double(), "action": pairs[1][:400].double()}, [400])
    out = loss(td)
    assert out["loss_bc"].dtype == torch.float64 and torch.isfinite(out["loss_bc"])
    ref = MCNNLoss(_actor(pairs, 0))(td.float())["loss_bc"]
    torch.testing.assert_close(out["loss_bc"].float(), ref, rtol=1e-4, atol=1e-6)


def test_actor_double_and_device_move(pairs, queries):
    a = _actor(pairs, 0)
    ref = a(TensorDict({"observation": queries}, [400]))
    a.double()
    out = a(TensorDict({"observation": queries.double()}, [400]))
    assert torch.equal(out["memory", "index"], ref["memory", "index"])
    a.to("cpu")  # a device move reallocates nothing here, and must leave the lookup right
    assert torch.equal(a(TensorDict({"observation": queries.double()}, [400]))["memory", "index"], ref["memory", "index"])


def test_bcloss_sees_same_size_rebuild_and_refuses_a_stale_resized_copy(pairs):
    obs, act = pairs
    a = _actor(pairs, 0)
    loss = BCLoss(a, loss_function="mse")
    td = TensorDict({"observation": obs[:64], "action": act[:64]}, [64])
    loss(td.clone())
    a.set_memories(build_memories(obs, act, method="random", num_memories=300, seed=5))
    assert torch.isfinite(loss(td.clone())["loss_bc"])
    a.set_memories(build_memories(obs, act, method="random", num_memories=100, seed=5))
    with pytest.raises(RuntimeError, match="holds 300 memories but the bank was rebuilt with 100"):
        loss(td.clone())


def test_transform_shares_the_actor_bank_after_a_load(pairs, queries):
    a, b = _actor(pairs, 0), _actor(pairs, 1, n=200)
    t = MemoryTransform(a.memory_bank)
    t(TensorDict({"observation": queries}, [400]))
    a.load_state_dict(b.state_dict())
    out = t(TensorDict({"observation": queries}, [400]))
    assert torch.equal(out["memory", "index"], _exact(b, queries))


def test_collector_weight_sync_in_process_and_multiprocess(pairs):
    from torchrl.collectors import Collector, MultiSyncCollector

    from torchrl_mcnn.envs.factory import make_env

    a, b = _actor(pairs, 0), _actor(pairs, 1)

    def check(batch):
        obs = batch["observation"]
        expected = b(TensorDict({"observation": obs}, [obs.shape[0]]))
        assert torch.equal(batch["memory", "index"], expected["memory", "index"])
        torch.testing.assert_close(batch["action"], expected["action"], rtol=0, atol=1e-6)

    collector = Collector(make_env("door-human", seed=0), a, frames_per_batch=20, total_frames=40)
    it = iter(collector)
    next(it)
    TensorDict.from_module(a).data.update_(TensorDict.from_module(b).data)
    collector.update_policy_weights_()
    check(next(it))
    collector.shutdown()

    a = _actor(pairs, 0)
    multi = MultiSyncCollector(
        [lambda: make_env("door-human", seed=0)], a, frames_per_batch=20, total_frames=60
    )
    try:
        it = iter(multi)
        next(it)
        TensorDict.from_module(a).data.update_(TensorDict.from_module(b).data)
        multi.update_policy_weights_()
        next(it)  # a batch may already be in flight with the old weights
        check(next(it))
        # the workers' weights live in fixed-size shared memory: a resized bank cannot be synced,
        # and the sync says so instead of running the old memories
        a.load_state_dict(_actor(pairs, 2, n=100).state_dict())
        with pytest.raises(RuntimeError, match="300.*100|100.*300"):
            multi.update_policy_weights_()
    finally:
        multi.shutdown()


# ----------------------------------------------------------------------------- 4. what defines the policy is saved
def test_lamda_lipschitz_squash_are_saved_and_loaded(pairs, queries, tmp_path):
    a = _actor(pairs, 0, lamda=0.5, lipschitz=0.8, squash="tanh")
    path = tmp_path / "actor.pt"
    torch.save(a.state_dict(), path)
    other = _actor(pairs, 1)  # lamda 10, L 1, hard clip
    other.load_state_dict(torch.load(path, weights_only=True))
    assert float(other.blend.lamda) == 0.5 and float(other.blend.lipschitz) == pytest.approx(0.8)
    assert other.blend.squash == "tanh"
    _check_fresh(other, a, queries)


def test_from_state_dict_needs_no_dummy_bank(pairs, queries, tmp_path):
    a = _actor(pairs, 0, lamda=2.0, num_cells=(64, 32))
    torch.save(a.state_dict(), tmp_path / "a.pt")
    b = MCNNActor.from_state_dict(torch.load(tmp_path / "a.pt", weights_only=True))
    assert [m.out_features for m in b.backbone.module if hasattr(m, "out_features")] == [64, 32, 28]
    _check_fresh(b, a, queries)
    bank = MemoryBank.from_state_dict(a.state_dict(), prefix="module.0.memory_bank.")
    assert torch.equal(bank.observations, a.memory_bank.observations)
    with pytest.raises(KeyError, match="module.0.memory_bank.observations"):
        MCNNActor.from_state_dict({"foo": torch.zeros(1)})


def test_failed_load_leaves_the_actor_unchanged(pairs, queries):
    a = _actor(pairs, 0, n=300)
    b = _actor(pairs, 1, n=100, num_cells=(64, 64))  # another bank size and another backbone
    before = {k: v.clone() for k, v in a.state_dict().items() if isinstance(v, torch.Tensor)}
    ref = a(TensorDict({"observation": queries}, [400]))["action"]
    with pytest.raises(RuntimeError, match="size mismatch"):
        a.load_state_dict(b.state_dict())
    after = a.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert a.memory_bank.num_memories == 300
    assert torch.equal(a(TensorDict({"observation": queries}, [400]))["action"], ref)


def test_failed_loss_load_leaves_loss_and_actor_unchanged(pairs):
    a, b = _actor(pairs, 0, n=300), _actor(pairs, 1, n=100, num_cells=(64, 64))
    loss = MCNNLoss(a)
    before = {k: v.clone() for k, v in loss.state_dict().items()}
    with pytest.raises((RuntimeError, ValueError), match="size|Failed to update"):
        loss.load_state_dict(MCNNLoss(b).state_dict())
    assert all(torch.equal(before[k], v) for k, v in loss.state_dict().items())
    assert a.memory_bank.num_memories == 300
    assert loss.state_dict()["actor_network_params.module.0.memory_bank.observations"].shape[0] == 300


def test_loaded_banks_are_validated(pairs):
    a = _actor(pairs, 0)
    good = a.state_dict()
    cases = {
        "NaN memories": ("module.0.memory_bank.observations", lambda t: t.index_fill(0, torch.tensor([3]), math.nan),
                         "observations contain NaN"),
        "scale 0": ("module.0.memory_bank.scale", lambda t: t.index_fill(0, torch.tensor([2]), 0.0), "scale must be > 0"),
        "indices length": ("module.0.memory_bank.indices", lambda t: t[:-1], r"indices have shape \(299,\)"),
        "actions length": ("module.0.memory_bank.actions", lambda t: t[:-2], "300 observations but 298 actions"),
        "actions out of bounds": ("module.0.memory_bank.actions", lambda t: t * 12, "outside the action bounds"),
        "lamda NaN": ("module.3.lamda", lambda t: torch.tensor(math.nan), "lamda must be finite"),
        "lipschitz 0": ("module.3.lipschitz", lambda t: torch.tensor(0.0), "lipschitz must be > 0"),
    }
    for name, (key, edit, message) in cases.items():
        bad = dict(good)
        bad[key] = edit(good[key].clone())
        with pytest.raises((RuntimeError, ValueError), match=message):
            a.load_state_dict(bad)
        assert torch.equal(a.state_dict()[key], good[key]), name
    bad = dict(good)
    bad["module.3._extra_state"] = {"squash": "cubic"}
    with pytest.raises(ValueError, match="Unknown squash 'cubic'"):
        a.load_state_dict(bad)
    assert a.blend.squash == "hard"


# ----------------------------------------------------------------------------- 7. masks
def test_mcnn_loss_honours_collector_mask_and_pad_mask(pairs):
    obs, act = pairs
    a = _actor(pairs, 0)
    n = 64
    valid = torch.zeros(n, dtype=torch.bool)
    valid[:40] = True
    expert = act[:n].clone()
    expert[~valid] = 1000.0  # padded rows: huge errors that must not count
    td = TensorDict({"observation": obs[:n], "action": expert, ("collector", "mask"): valid}, [n])
    with torch.no_grad():
        masked = MCNNLoss(a)(td.clone())["loss_bc"]
        ref = MCNNLoss(a)(TensorDict({"observation": obs[:40], "action": act[:40]}, [40]))["loss_bc"]
        torch.testing.assert_close(masked, ref)
        bc = BCLoss(a, loss_function="mse")(td.clone())["loss_bc"]
        assert masked < 1.0 and bc < 1.0  # both honour the collector mask
        loss = MCNNLoss(a)
        loss.set_keys(pad_mask="is_pad")
        padded = TensorDict({"observation": obs[:n], "action": expert, "is_pad": ~valid}, [n])
        torch.testing.assert_close(loss(padded.clone())["loss_bc"], ref)
        none = MCNNLoss(a, reduction="none")(td.clone())["loss_bc"]
        assert none.shape == (n, 28) and (none[~valid] == 0).all()
        summed = MCNNLoss(a, reduction="sum")(td.clone())["loss_bc"]
        torch.testing.assert_close(summed, none.sum())
    assert MCNNLoss(a, reduction=None).reduction == "mean"
    assert "is_pad" in loss.in_keys
    with pytest.raises(TypeError, match="must be boolean"):
        loss(TensorDict({"observation": obs[:4], "action": act[:4], "is_pad": torch.zeros(4)}, [4]))


def test_slice_sampler_pad_output_batches(pairs):
    """A padded SliceSampler batch (what behaviour-transformer windows use) trains on its real rows only."""
    from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

    obs, act = pairs
    n = 600
    episode = torch.arange(n) // 25  # 24 episodes of 25 steps
    data = TensorDict({"observation": obs[:n], "action": act[:n], "episode": episode}, [n])
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(n), sampler=SliceSampler(slice_len=40, traj_key="episode", pad_output=True,
                                                           strict_length=False), batch_size=80,
    )
    rb.extend(data)
    batch = rb.sample()
    mask = batch["mask"] if "mask" in batch.keys() else batch["collector", "mask"]
    assert (~mask).any()  # slices of 40 from 25-step episodes are padded
    a = _actor(pairs, 0)
    loss = MCNNLoss(a)
    loss.set_keys(pad_mask="is_pad")
    batch["is_pad"] = ~mask.reshape(batch.shape)
    batch["action"][~mask.reshape(batch.shape)] = 1e3
    with torch.no_grad():
        value = loss(batch)["loss_bc"]
    real = batch[mask.reshape(batch.shape)]
    with torch.no_grad():
        ref = MCNNLoss(a)(TensorDict({"observation": real["observation"], "action": real["action"]},
                                     real.shape))["loss_bc"]
    torch.testing.assert_close(value, ref)


# ----------------------------------------------------------------------------- should-fix: clear errors
@pytest.mark.parametrize(
    "kwargs, exc, message",
    [
        ({"lamda": math.nan}, ValueError, "lamda must be finite"),
        ({"lamda": math.inf}, ValueError, "large finite lamda"),
        ({"lamda": -1.0}, ValueError, "lamda must be >= 0"),
        ({"lamda": "10"}, TypeError, "lamda must be a real number, got str"),
        ({"lipschitz": math.inf}, ValueError, "lipschitz must be finite"),
        ({"lipschitz": "1"}, TypeError, "lipschitz must be a real number"),
        ({"squash": "cubic"}, ValueError, "Unknown squash"),
    ],
)
def test_bad_blend_settings(pairs, kwargs, exc, message):
    with pytest.raises(exc, match=message):
        _actor(pairs, 0, **kwargs)


def test_setting_lamda_is_checked_and_reaches_the_loss(pairs):
    obs, act = pairs
    a = _actor(pairs, 0)
    loss = MCNNLoss(a)
    with pytest.raises(ValueError, match="lamda must be finite"):
        a.blend.lamda = math.nan
    a.blend.lamda = 1e9  # network only
    assert loss.state_dict()["actor_network_params.module.3.lamda"] == 1e9
    with torch.no_grad():
        out = loss(TensorDict({"observation": obs[:8], "action": act[:8]}, [8]))
    d = a(TensorDict({"observation": obs[:8]}, [8]))["memory", "distance"]
    # w = exp(-1e9 d): 1 at the rows that are memories, 0 elsewhere (with lamda 10 it would not be)
    torch.testing.assert_close(out["memory_weight"], (d == 0).float().mean())
    assert 0 < float(out["memory_weight"]) < 1


def test_nan_expert_actions_raise(pairs):
    obs, act = pairs
    bad = act[:8].clone()
    bad[5, 3] = math.nan
    with pytest.raises(ValueError, match=r"expert action 'action' contains NaN or inf \(first at index \[5, 3\]\)"):
        MCNNLoss(_actor(pairs, 0))(TensorDict({"observation": obs[:8], "action": bad}, [8]))


def test_empty_batch(pairs):
    a = _actor(pairs, 0)
    out = a(TensorDict({"observation": torch.zeros(0, 39)}, [0]))
    assert out["action"].shape == (0, 28) and out["memory", "index"].shape == (0,)


def test_integer_observation_hint(pairs):
    with pytest.raises(ValueError, match=r"cast the observation to the bank's dtype \(`obs.to\(torch.float32\)`\)"):
        _actor(pairs, 0).memory_bank.lookup(torch.zeros(2, 39, dtype=torch.int64))


def test_float64_data_gives_a_float64_bank(pairs):
    obs, act = pairs
    data = TensorDict({"observation": obs[:500].double(), "action": act[:500].double()}, [500])
    t = MemoryTransform()
    bank = t.init_memories(data, method="random", fraction=0.1, seed=0)
    assert bank.observations.dtype == torch.float64
    out = t(data[:10].clone())
    assert torch.equal(out["memory", "distance"].squeeze(-1)[:0], torch.zeros(0, dtype=torch.float64))
    actor = MCNNActor(bank)
    assert actor(data[:10].select("observation").clone())["action"].dtype == torch.float64


# ----------------------------------------------------------------------------- the bound, on real memories
@settings(max_examples=40, deadline=None)
@given(lam=st.floats(0.0, 50.0), lip=st.floats(0.05, 1.0), scale=st.floats(0.0, 3.0), seed=st.integers(0, 10_000))
def test_deviation_bound_on_real_memories(door_pairs, lam, lip, scale, seed):
    obs, act = door_pairs
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, obs.shape[0], (32,), generator=g)
    mem_action = act[idx]
    distance = torch.rand(32, 1, generator=g) * scale
    raw = torch.randn(32, 28, generator=g) * 5
    a, w = mcnn_blend(mem_action, distance, raw, lamda=lam, lipschitz=lip)
    assert torch.isfinite(a).all()
    assert ((a - mem_action).abs() <= 2 * (1 - w) + 1e-6).all()


def test_a_loss_state_with_memory_actions_outside_the_bounds_is_refused_and_nothing_changes(pairs):
    """The loss loads the bank into its actor first, then checks the memory actions: a state that loads but whose
    actions lie outside the bounds is refused, and the loss and the actor keep what they had."""
    a = _actor(pairs, 0, n=300)
    loss = MCNNLoss(a)
    good = loss.state_dict()
    key = "actor_network_params.module.0.memory_bank.actions"
    bad = {**good, key: good[key] * 12}
    with pytest.raises(ValueError, match="outside the action bounds"):
        loss.load_state_dict(bad)
    assert all(torch.equal(good[k], v) for k, v in loss.state_dict().items())
    assert torch.equal(a.memory_bank.actions, good[key])
