"""TorchRL's own test templates, run on ``MemoryTransform``, ``MCNNActor`` + ``MCNNLoss`` and ``MCNNActor`` + ``BCLoss``.

These follow the templates a TorchRL maintainer would hold a transform and a loss to (pytorch/rl,
torchrl 0.14 layout), written anew for this library:

* ``test/transforms/_transforms_common.py``: ``TransformBase``, every abstract method
  (``test_single_trans_env_check`` ... ``test_transform_inverse``), in :class:`TestMemoryTransformTemplate`.
* ``test/transforms/test_observation_transforms.py``: ``TestObservationNorm``, the bodies for a
  transform fitted on data (nested in-keys/out-keys, the spec of an appended transform,
  ``test_transform_env_clone``, ``init_stats`` on a single and a batched env, errors before
  init), in :class:`TestMemoryTransformTemplate` and :class:`TestMemoryTransformInit`.
* ``test/objectives/_objectives_common.py``: ``LossModuleTestBase`` (``tensordict_keys_test``,
  ``reset_parameters_recursive_test``, ``_check_td_steady``), and ``test/objectives/test_ddpg.py``
  ``TestTD3BC`` (``reduction`` in ``[None, "none", "mean", "sum"]``, calls without a
  tensordict, ``state_dict``), in :class:`TestMCNNLossTemplate` and :class:`TestBCLossWithMCNNActor`.
* ``test/objectives/test_bc.py``: ``TestBCLoss``, ``TestBCLossMaskAware`` (the
  ``("collector", "mask")`` validity mask) and the ``pad_mask`` tests, for both losses.

Everything runs on a real env (gymnasium ``Pendulum-v1`` through torchrl's ``GymEnv``, and the
project's ``make_env("pointmaze-umaze")``) with memories fitted on a random-policy rollout of
it. Values are compared with an independent brute-force nearest-memory search and with
hand-computed losses, not only shapes.
"""

from __future__ import annotations

import functools
from copy import deepcopy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Composite, LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer, Unbounded
from torchrl.envs import Compose, GymEnv, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.objectives import BCLoss

from torchrl_mcnn import MCNNActor, MCNNLoss, MemoryTransform, build_memories

ENV_ID = "Pendulum-v1"
ROLLOUT_STEPS = 200
NUM_CELLS = (32, 32)


# --------------------------------------------------------------------------- helpers
def _pendulum() -> GymEnv:
    return GymEnv(ENV_ID)


def _transformed_pendulum(transform: MemoryTransform) -> TransformedEnv:
    # a module-level function (wrapped in functools.partial) so ParallelEnv needs no lambda
    return TransformedEnv(_pendulum(), transform.clone())


def _prefix(key) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def reference_match(bank, obs: torch.Tensor):
    """Nearest memory by brute force in float64 z-scored space, independent of ``MemoryBank.lookup``."""
    lead = obs.shape[:-1]
    flat = obs.reshape(-1, obs.shape[-1]).double()
    loc, scale = bank.loc.double(), bank.scale.double()
    dist = torch.cdist((flat - loc) / scale, (bank.observations.double() - loc) / scale)
    d, idx = dist.min(-1)
    return idx.reshape(lead), d.reshape(lead), bank.actions[idx].reshape(*lead, bank.actions.shape[-1])


def assert_memory_keys(td, bank, obs_key="observation", memory_key="memory") -> None:
    """The memory keys of ``td`` are those of the nearest memory of ``td[obs_key]``."""
    idx, dist, act = reference_match(bank, td.get(obs_key))
    prefix = _prefix(memory_key)
    torch.testing.assert_close(td.get((*prefix, "index")), idx)
    torch.testing.assert_close(td.get((*prefix, "distance")).double(), dist.unsqueeze(-1), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(td.get((*prefix, "action")), act.to(td.get((*prefix, "action")).dtype))


def fitted_transform(data, **kwargs) -> MemoryTransform:
    t = MemoryTransform(**kwargs)
    t.init_memories(data, method="kmeans", fraction=0.1, seed=0)
    return t


def make_actor(bank, action_spec, seed: int = 0, **kwargs) -> MCNNActor:
    torch.manual_seed(seed)
    return MCNNActor(bank, action_spec=action_spec, num_cells=NUM_CELLS, **kwargs)


class check_td_steady:
    """Asserts that a block leaves the entries of ``td`` unchanged and adds none (LossModuleTestBase's check)."""

    def __init__(self, td):
        self.td, self.before = td, td.clone()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if exc[0] is None:
            assert set(self.td.keys(True, True)) == set(self.before.keys(True, True)), "keys were added/removed"
            for k in self.before.keys(True, True):
                assert torch.equal(self.td.get(k), self.before.get(k)), f"{k!r} was modified in the input"


# --------------------------------------------------------------------------- data
@pytest.fixture(scope="module")
def pendulum():
    """``(action_spec, rollout)``: a 200-step random-policy rollout of Pendulum-v1 (seed 0)."""
    env = _pendulum()
    env.set_seed(0)
    torch.manual_seed(0)
    data = env.rollout(ROLLOUT_STEPS)
    return env.action_spec, data


@pytest.fixture
def data(pendulum):
    return pendulum[1]


@pytest.fixture
def action_spec(pendulum):
    return pendulum[0]


@pytest.fixture
def transform(data):
    return fitted_transform(data)


# =========================================================================== TransformBase
class TestMemoryTransformTemplate:
    """``TransformBase``'s abstract methods, with ``TestObservationNorm``'s bodies."""

    @pytest.mark.parametrize("memory_key", ["memory", ("some_other", "nested_key")])
    def test_single_trans_env_check(self, data, memory_key):
        t = fitted_transform(data, memory_key=memory_key)
        env = TransformedEnv(_pendulum(), t)
        check_env_specs(env)
        prefix = _prefix(memory_key)
        spec = env.observation_spec
        assert spec[(*prefix, "index")].shape == torch.Size([]) and spec[(*prefix, "index")].dtype == torch.long
        assert spec[(*prefix, "distance")].shape == torch.Size([1])
        assert spec[(*prefix, "action")].shape == torch.Size([1])
        assert spec[(*prefix, "action")].dtype == t.memory_bank.actions.dtype
        # the observation itself is untouched by the transform
        assert spec["observation"] == env.base_env.observation_spec["observation"]
        td = env.rollout(10)
        assert_memory_keys(td, t.memory_bank, memory_key=memory_key)
        assert_memory_keys(td["next"], t.memory_bank, memory_key=memory_key)

    def test_serial_trans_env_check(self, transform):
        env = SerialEnv(2, functools.partial(_transformed_pendulum, transform))
        check_env_specs(env)
        assert env.observation_spec["memory", "index"].shape == torch.Size([2])
        td = env.rollout(5)
        assert td.shape == torch.Size([2, 5])
        assert_memory_keys(td, transform.memory_bank)
        assert_memory_keys(td["next"], transform.memory_bank)

    def test_parallel_trans_env_check(self, transform):
        env = ParallelEnv(2, functools.partial(_transformed_pendulum, transform), mp_start_method="fork")
        try:
            check_env_specs(env)
            td = env.rollout(5)
            # the lookup ran in the workers, on their copies of the bank
            assert_memory_keys(td, transform.memory_bank)
            assert_memory_keys(td["next"], transform.memory_bank)
        finally:
            try:
                env.close()
            except RuntimeError:
                pass

    def test_trans_serial_env_check(self, transform):
        env = TransformedEnv(SerialEnv(2, _pendulum), transform)
        check_env_specs(env)
        assert env.observation_spec["memory", "distance"].shape == torch.Size([2, 1])
        td = env.rollout(5)
        assert_memory_keys(td, transform.memory_bank)
        assert_memory_keys(td["next"], transform.memory_bank)

    def test_trans_parallel_env_check(self, transform):
        env = TransformedEnv(ParallelEnv(2, _pendulum, mp_start_method="fork"), transform)
        try:
            check_env_specs(env)
            td = env.rollout(5)
            assert_memory_keys(td, transform.memory_bank)
            assert_memory_keys(td["next"], transform.memory_bank)
        finally:
            try:
                env.close()
            except RuntimeError:
                pass

    @pytest.mark.parametrize("in_key", ["observation", ("some_other", "observation")])
    @pytest.mark.parametrize("memory_key", ["memory", ("some_other", "nested_key")])
    @pytest.mark.parametrize("batch", [[], [5], [3, 4]])
    def test_transform_no_env(self, data, in_key, memory_key, batch):
        fit = TensorDict({in_key: data["observation"], "action": data["action"]}, data.shape)
        t = MemoryTransform(in_keys=[in_key], memory_key=memory_key)
        with pytest.raises(RuntimeError, match="init_memories"):  # not fitted yet
            t(TensorDict({in_key: data["observation"][0]}, []))
        t.init_memories(fit, method="kmeans", fraction=0.1, seed=0)
        n = int(torch.Size(batch).numel())
        obs = data["observation"][torch.arange(n) * 7 % ROLLOUT_STEPS].reshape(*batch, 3)
        dont_touch = torch.randn(*batch, 3)
        td = TensorDict({in_key: obs.clone(), "dont touch": dont_touch.clone()}, batch)
        t(td)
        assert_memory_keys(td, t.memory_bank, obs_key=in_key, memory_key=memory_key)
        assert torch.equal(td["dont touch"], dont_touch) and torch.equal(td[in_key], obs)
        # the observation spec it announces, on a batched spec
        spec = Composite({in_key: Unbounded((*batch, 3))}, shape=batch)
        spec = t.transform_observation_spec(spec.clone())
        prefix = _prefix(memory_key)
        assert spec[(*prefix, "index")].shape == torch.Size(batch)
        assert spec[(*prefix, "index")].dtype == torch.long
        assert spec[(*prefix, "distance")].shape == torch.Size([*batch, 1])
        assert spec[(*prefix, "action")].shape == torch.Size([*batch, 1])
        assert spec.is_in(td.select(*spec.keys(True, True)))

    def test_transform_compose(self, data):
        with pytest.raises(RuntimeError, match="init_memories"):
            Compose(MemoryTransform())(TensorDict({"observation": data["observation"][:4]}, [4]))
        t = Compose(fitted_transform(data))
        td = TensorDict({"observation": data["observation"][::10].clone()}, [20])
        t(td)
        assert_memory_keys(td, t[0].memory_bank)
        spec = t.transform_observation_spec(Composite(observation=Unbounded((3,))))
        assert spec["memory", "action"].shape == torch.Size([1])

    def test_transform_env(self):
        """On the project's PointMaze env: reset and step each write the keys of their own observation."""
        from torchrl_mcnn.envs.factory import make_env

        torch.manual_seed(0)
        data = make_env("pointmaze-umaze", seed=0).rollout(ROLLOUT_STEPS)
        t = MemoryTransform()
        t.init_memories(data, method="kmeans", fraction=0.1, seed=0)
        env = make_env("pointmaze-umaze", seed=1)
        env.append_transform(t)
        check_env_specs(env)
        reset = env.reset()
        assert ("memory", "index") in reset.keys(True, True)
        assert_memory_keys(reset, t.memory_bank)
        step = env.rand_step(reset.clone())
        assert_memory_keys(step["next"], t.memory_bank)
        td = env.rollout(30)
        # step_mdp carries ("next", "memory", ...) to the root: it matches the root observation
        assert_memory_keys(td, t.memory_bank)
        assert_memory_keys(td["next"], t.memory_bank)
        # at a memory (a dataset point) the distance is exactly 0 and the action is the memory's
        mem = t(TensorDict({"observation": t.memory_bank.observations.clone()}, [t.memory_bank.num_memories]))
        assert torch.all(mem["memory", "distance"] == 0)
        assert torch.equal(mem["memory", "index"], torch.arange(t.memory_bank.num_memories))
        assert torch.equal(mem["memory", "action"], t.memory_bank.actions)

    def test_transform_env_clone(self, data):
        """As ``ObservationNorm``: a clone shares the fitted state, so refitting one refits both."""
        env = TransformedEnv(_pendulum(), fitted_transform(data))
        cloned = env.transform.clone()
        assert cloned.memory_bank is env.transform.memory_bank
        env.transform.init_memories(data, method="random", num_memories=7, seed=3)
        assert cloned.memory_bank.num_memories == 7
        td = cloned(TensorDict({"observation": data["observation"][:50].clone()}, [50]))
        assert_memory_keys(td, env.transform.memory_bank)
        assert int(td["memory", "index"].max()) < 7

    def test_transform_model(self, data, transform):
        """Before an ``nn.Module`` that reads its output."""
        lamda = 10.0
        head = TensorDictModule(
            lambda a, d: a * torch.exp(-lamda * d),
            in_keys=[("memory", "action"), ("memory", "distance")],
            out_keys=["memory_part"],
        )
        model = nn.Sequential(transform, head)
        td = TensorDict({"observation": data["observation"][::5].clone()}, [40])
        model(td)
        _, dist, act = reference_match(transform.memory_bank, td["observation"])
        torch.testing.assert_close(
            td["memory_part"].double(), act.double() * torch.exp(-lamda * dist.unsqueeze(-1)), atol=1e-5, rtol=1e-4
        )

    @pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
    def test_transform_rb(self, data, transform, rbclass):
        rb = rbclass(storage=LazyTensorStorage(ROLLOUT_STEPS))
        rb.append_transform(transform)
        rb.extend(data.select("observation", "action"))
        batch = rb.sample(64)
        assert_memory_keys(batch, transform.memory_bank)
        # the transform runs at sampling time: the storage holds the raw data only
        assert "memory" not in rb.storage[:ROLLOUT_STEPS].keys()

    def test_transform_inverse(self, data, transform):
        """No inverse: ``inv`` is the identity and the action/state specs are those of the base env."""
        base = _pendulum()
        env = TransformedEnv(_pendulum(), transform)
        assert env.full_action_spec == base.full_action_spec
        assert env.full_state_spec == base.full_state_spec
        td = data[:10].clone()
        before = td.clone()
        out = transform.inv(td)
        assert set(out.keys(True, True)) == set(before.keys(True, True))
        for k in before.keys(True, True):
            assert torch.equal(out.get(k), before.get(k))


# =========================================================================== fitted on data
class TestMemoryTransformInit:
    """``ObservationNorm.init_stats``'s tests, for :meth:`MemoryTransform.init_memories`."""

    @pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
    def test_init_on_tensordict_and_replay_buffer(self, data, rbclass):
        t_td = MemoryTransform()
        assert not t_td.initialized
        bank = t_td.init_memories(data, fraction=0.1, seed=0)  # the default builder (neural gas)
        assert t_td.initialized and bank is t_td.memory_bank
        assert bank.num_memories == round(0.1 * ROLLOUT_STEPS)
        rb = rbclass(storage=LazyTensorStorage(ROLLOUT_STEPS))
        rb.extend(data)
        t_rb = MemoryTransform()
        t_rb.init_memories(rb, fraction=0.1, seed=0)
        assert torch.equal(t_rb.memory_bank.indices, bank.indices)
        # memories are snapped to real dataset points, with their own actions
        assert torch.equal(bank.observations, data["observation"][bank.indices])
        assert torch.equal(bank.actions, data["action"][bank.indices])
        for name in ("observations", "actions", "loc", "scale"):
            assert torch.equal(getattr(t_rb.memory_bank, name), getattr(bank, name)), name

    def test_init_on_batched_env_rollout(self, data):
        """As ``test_observationnorm_init_stats`` with a SerialEnv: a ``[2, T]`` rollout is pooled."""
        env = SerialEnv(2, _pendulum)
        env.set_seed(0)
        torch.manual_seed(0)
        rollout = env.rollout(50)
        assert rollout.shape == torch.Size([2, 50])
        t = MemoryTransform()
        bank = t.init_memories(rollout, method="kmeans", fraction=0.1, seed=0)
        flat = MemoryTransform().init_memories(rollout.reshape(-1), method="kmeans", fraction=0.1, seed=0)
        assert torch.equal(bank.indices, flat.indices) and bank.num_memories == 10
        obs = rollout["observation"].reshape(-1, 3)
        spec = env.observation_spec["observation"]
        # loc/scale as ObservationNorm's: the observation's feature shape, dtype and device
        assert bank.loc.shape == spec.shape[len(env.batch_size):]
        assert bank.loc.dtype == spec.dtype and bank.loc.device == spec.device
        torch.testing.assert_close(bank.loc, obs.mean(0))
        torch.testing.assert_close(bank.scale, obs.std(0, unbiased=False).clamp_min(1e-3))
        t_env = TransformedEnv(env, t)
        check_env_specs(t_env)
        assert_memory_keys(t_env.rollout(5), bank)

    def test_errors_before_init(self, data):
        t = MemoryTransform()
        with pytest.raises(RuntimeError, match="init_memories"):
            t(data[:4].clone())
        env = TransformedEnv(_pendulum(), MemoryTransform())
        with pytest.raises(RuntimeError, match="init_memories"):
            _ = env.observation_spec
        rb = ReplayBuffer(storage=LazyTensorStorage(10), transform=MemoryTransform())
        rb.extend(data[:10].select("observation", "action"))
        with pytest.raises(RuntimeError, match="init_memories"):
            rb.sample(4)
        with pytest.raises(RuntimeError, match="init_memories"):
            MCNNActor(MemoryTransform().memory_bank)

    def test_append_then_init(self, data):
        """As ``env.transform.init_stats()``: append the transform unfitted, fit it in place."""
        env = TransformedEnv(_pendulum(), MemoryTransform())
        env.transform.init_memories(data, method="kmeans", fraction=0.1, seed=0)
        check_env_specs(env)
        assert_memory_keys(env.rollout(10), env.transform.memory_bank)

    def test_reinit_updates_in_place(self, data, action_spec):
        """Refitting is allowed (unlike ``ObservationNorm``): the bank is updated in place for its sharers."""
        t = fitted_transform(data)
        bank = t.memory_bank
        env = TransformedEnv(_pendulum(), t)
        check_env_specs(env)
        actor = make_actor(bank, action_spec)
        loss = MCNNLoss(actor)
        refit = t.init_memories(data, method="random", fraction=0.25, seed=1)
        assert refit is bank and bank.num_memories == 50
        check_env_specs(env)  # same spec, the sizes of the memory keys do not depend on M
        assert_memory_keys(env.rollout(10), bank)
        # actor and loss built before the refit see the new memories
        at_memories = TensorDict({"observation": bank.observations.clone(), "action": bank.actions.clone()}, [50])
        with torch.no_grad():
            assert torch.equal(actor(at_memories.clone())["memory", "index"], torch.arange(50))
            torch.testing.assert_close(actor(at_memories.clone())["action"], bank.actions)
            assert float(loss(at_memories.clone())["loss_bc"]) == pytest.approx(0.0, abs=1e-10)

    def test_init_errors(self, data):
        t = MemoryTransform()
        with pytest.raises(ValueError, match="empty"):
            t.init_memories(ReplayBuffer(storage=LazyTensorStorage(10)))
        with pytest.raises(KeyError, match="expert_action"):
            t.init_memories(data, action_key="expert_action")
        with pytest.raises(TypeError, match="TensorDict or a ReplayBuffer"):
            t.init_memories(data["observation"])
        with pytest.raises(ValueError, match="exactly one observation key"):
            MemoryTransform(in_keys=["observation", "pixels"])
        fit = TensorDict({"pixels": data["observation"], "action": data["action"]}, data.shape)
        env = TransformedEnv(_pendulum(), fitted_transform(fit, in_keys=["pixels"]))
        with pytest.raises(KeyError, match="pixels"):
            _ = env.observation_spec
        assert not t.initialized


# =========================================================================== losses
def _batch(data, n: int = 32, start: int = 0) -> TensorDict:
    return data.select("observation", "action")[start : start + n].clone()


def _padded_batch(data, valid_len: int = 15, trajs: int = 8, horizon: int = 25):
    """``[trajs, horizon]`` slices of the rollout, as ``SliceSampler(pad_output=True)`` gives.

    Positions past ``valid_len`` are padding (``("collector", "mask")`` False); their expert
    actions are set far off so that any leak into the loss shows.
    """
    td = data.select("observation", "action")[: trajs * horizon].clone().reshape(trajs, horizon)
    valid = torch.zeros(trajs, horizon, dtype=torch.bool)
    valid[:, :valid_len] = True
    td["action"][~valid] = 1e3
    return td, valid


def _normalized(a: torch.Tensor, action_spec) -> torch.Tensor:
    low, high = action_spec.space.low, action_spec.space.high
    return 2.0 * (a - low) / (high - low) - 1.0


def _elementwise_mcnn_loss(actor, batch, action_spec) -> torch.Tensor:
    """The MCNN BC loss by hand: squared error of the (beta = 0) actor in normalized action units."""
    with torch.no_grad():
        pred = actor(batch.clone())["action"]
    return (_normalized(pred, action_spec) - _normalized(batch["action"], action_spec)).pow(2)


def _reset_parameters_recursive_check(loss_fn) -> None:
    """LossModuleTestBase.reset_parameters_recursive_test, with a check that the memories survive."""
    params = loss_fn.actor_network_params
    learnable = [k for k, v in params.items(True, True) if v.requires_grad]
    assert learnable, "the actor has no learnable parameters"
    buffers = {k: v.clone() for k, v in params.items(True, True) if not v.requires_grad}
    with torch.no_grad():
        for k in learnable:
            params.get(k).add_(1000)
    bumped = {k: params.get(k).clone() for k in learnable}
    loss_fn.reset_parameters_recursive()
    for k in learnable:
        assert (params.get(k) != bumped[k]).any(), f"{k} was not reset"
        assert params.get(k).abs().max() < 100, f"{k} was not reinitialized"
    for k, v in buffers.items():  # memories, normalization and action bounds are data, not weights
        assert torch.equal(params.get(k), v), f"buffer {k} changed on reset"


def _assert_keys_template(loss_fn, default_keys: dict) -> None:
    """LossModuleTestBase.tensordict_keys_test."""
    with pytest.raises(ValueError):
        deepcopy(loss_fn).set_keys(unknown_key="test2")
    for key, value in default_keys.items():
        assert getattr(loss_fn.tensor_keys, key) == value
    for key in default_keys:
        fn = deepcopy(loss_fn)
        fn.set_keys(**{key: "test1"})
        assert getattr(fn.tensor_keys, key) == "test1"
    fn = deepcopy(loss_fn)
    fn.set_keys(**{key: "test1" for key in default_keys})
    for key in default_keys:
        assert getattr(fn.tensor_keys, key) == "test1"


class TestMCNNLossTemplate:
    """``LossModuleTestBase`` + ``TestBCLoss`` / ``TestBCLossMaskAware`` + ``TestTD3BC`` for :class:`MCNNLoss`."""

    DEFAULT_KEYS = {"action": "action", "memory_weight": ("memory", "weight"), "memory_distance": ("memory", "distance")}

    @pytest.fixture
    def actor(self, transform, action_spec):
        return make_actor(transform.memory_bank, action_spec)

    def test_reset_parameters_recursive(self, actor):
        _reset_parameters_recursive_check(MCNNLoss(actor))

    def test_tensordict_keys(self, actor):
        _assert_keys_template(MCNNLoss(actor), self.DEFAULT_KEYS)

    def test_in_keys_out_keys(self, actor, data):
        loss = MCNNLoss(actor)
        assert "observation" in loss.in_keys and "action" in loss.in_keys
        assert "loss_bc" in loss.out_keys
        # the in_keys are all the loss reads: a batch reduced to them gives the same loss
        loss.eval()
        batch = _batch(data).set("other", torch.randn(32, 2))
        torch.testing.assert_close(loss(batch.select(*loss.in_keys))["loss_bc"], loss(batch)["loss_bc"])
        loss.set_keys(action="expert_action")
        assert "expert_action" in loss.in_keys and "action" not in loss.in_keys

    def test_custom_keys(self, actor, transform, action_spec, data):
        loss = MCNNLoss(actor).eval()
        batch = _batch(data)
        expected = loss(batch.clone())
        custom = MCNNLoss(actor).eval()
        custom.set_keys(action="expert_action")
        out = custom(TensorDict({"observation": batch["observation"], "expert_action": batch["action"]}, [32]))
        torch.testing.assert_close(out["loss_bc"], expected["loss_bc"])
        # an actor writing its memory keys elsewhere, with the loss told where
        other = make_actor(transform.memory_bank, action_spec, memory_key="mem")
        other.load_state_dict(actor.state_dict())
        loss_mem = MCNNLoss(other).eval()
        loss_mem.set_keys(memory_weight=("mem", "weight"), memory_distance=("mem", "distance"))
        out = loss_mem(batch.clone())
        for k in ("loss_bc", "memory_weight", "memory_distance"):
            torch.testing.assert_close(out[k], expected[k])

    def test_td_steady(self, actor, data):
        batch = _batch(data)
        with check_td_steady(batch):
            MCNNLoss(actor)(batch)

    @pytest.mark.parametrize("reduction", [None, "none", "mean", "sum"])
    def test_reduction(self, actor, action_spec, data, reduction):
        batch = _batch(data)
        ref = _elementwise_mcnn_loss(actor, batch, action_spec)
        loss = MCNNLoss(actor, reduction=reduction).eval()
        out = loss(batch.clone())["loss_bc"]
        if reduction == "none":
            assert out.shape == batch["action"].shape  # elementwise, as BCLoss
            torch.testing.assert_close(out, ref)
        else:
            assert out.shape == torch.Size([])
            torch.testing.assert_close(out, ref.sum() if reduction == "sum" else ref.mean())
        # the same numbers as torchrl's BCLoss on env-unit actions (Pendulum: [-2, 2] -> [-1, 1] is /2)
        bc = BCLoss(actor, loss_function="l2", reduction=reduction).eval()
        torch.testing.assert_close(bc(batch.clone())["loss_bc"] / 4.0, out)
        raw = MCNNLoss(actor, reduction=reduction, normalize_actions=False).eval()
        torch.testing.assert_close(raw(batch.clone())["loss_bc"], bc(batch.clone())["loss_bc"])

    @pytest.mark.parametrize("loss_function", ["l1", "l2", "smooth_l1"])
    def test_loss_functions_match_bcloss(self, actor, data, loss_function):
        """``TestBCLoss.test_loss_functions_deterministic``: in env units, each matches torchrl's BCLoss."""
        batch = _batch(data)
        mcnn = MCNNLoss(actor, loss_function=loss_function, normalize_actions=False).eval()
        bc = BCLoss(actor, loss_function=loss_function).eval()
        out = mcnn(batch.clone())["loss_bc"]
        assert torch.isfinite(out) and out > 0
        torch.testing.assert_close(out, bc(batch.clone())["loss_bc"])

    @pytest.mark.parametrize("batch_size", [1, 4, 16])
    def test_batch_sizes(self, actor, action_spec, data, batch_size):
        batch = _batch(data, batch_size, start=17)
        out = MCNNLoss(actor).eval()(batch.clone())["loss_bc"]
        assert out.shape == torch.Size([])
        torch.testing.assert_close(out, _elementwise_mcnn_loss(actor, batch, action_spec).mean())

    def test_notensordict(self, actor, data):
        loss = MCNNLoss(actor).eval()
        batch = _batch(data)
        expected = loss(batch.clone())
        values = loss(observation=batch["observation"], action=batch["action"])
        got = TensorDict(dict(zip(loss.out_keys, values, strict=True)), [])
        for k in loss.out_keys:
            torch.testing.assert_close(got[k], expected[k])
        loss.select_out_keys("loss_bc")
        torch.testing.assert_close(loss(observation=batch["observation"], action=batch["action"]), expected["loss_bc"])

    def test_backward_reaches_the_backbone_only(self, actor, data):
        loss = MCNNLoss(actor)
        loss(_batch(data))["loss_bc"].backward()
        for name, p in loss.actor_network_params.items(True, True):
            if p.requires_grad:
                assert p.grad is not None and p.grad.abs().sum() > 0, name
            else:
                assert p.grad is None, name

    def test_loss_decreases_with_training(self, actor, data):
        loss = MCNNLoss(actor, beta_schedule="zero")
        opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
        batch = _batch(data, 64)
        with torch.no_grad():
            initial = float(loss(batch.clone())["loss_bc"])
        for _ in range(20):
            opt.zero_grad()
            loss(batch.clone())["loss_bc"].backward()
            opt.step()
        with torch.no_grad():
            assert float(loss(batch.clone())["loss_bc"]) < initial

    # ----------------------------------------------------------- ("collector", "mask")
    def test_all_true_collector_mask_equals_unmasked(self, actor, data):
        loss = MCNNLoss(actor).eval()
        batch = _batch(data)
        masked = batch.clone().set(("collector", "mask"), torch.ones(32, dtype=torch.bool))
        torch.testing.assert_close(loss(masked)["loss_bc"], loss(batch.clone())["loss_bc"])

    @pytest.mark.parametrize("reduction", ["mean", "sum"])
    def test_collector_mask_equals_loss_over_valid_rows(self, actor, data, reduction):
        """``TestBCLossMaskAware.test_partial_mask_matches_manual_subset_loss``, on ``[B, T]`` slices."""
        loss = MCNNLoss(actor, reduction=reduction).eval()
        td, valid = _padded_batch(data)
        masked = td.clone().set(("collector", "mask"), valid)
        expected = loss(td[valid].clone())["loss_bc"]
        torch.testing.assert_close(loss(masked)["loss_bc"], expected, rtol=1e-5, atol=1e-6)
        # a trailing-singleton mask ([B, T, 1], the shape collectors write) means the same
        masked1 = td.clone().set(("collector", "mask"), valid.unsqueeze(-1))
        torch.testing.assert_close(loss(masked1)["loss_bc"], expected, rtol=1e-5, atol=1e-6)

    def test_collector_mask_gradient_equals_valid_rows(self, actor, data):
        actor_b = deepcopy(actor)
        loss_a, loss_b = MCNNLoss(actor), MCNNLoss(actor_b)
        td, valid = _padded_batch(data)
        loss_a(td.clone().set(("collector", "mask"), valid))["loss_bc"].backward()
        loss_b(td[valid].clone())["loss_bc"].backward()
        for (name, p_a), p_b in zip(loss_a.named_parameters(), loss_b.parameters(), strict=True):
            if p_a.requires_grad:
                torch.testing.assert_close(p_a.grad, p_b.grad, rtol=1e-5, atol=1e-6, msg=name)

    def test_collector_mask_reduction_none_keeps_shape(self, actor, action_spec, data):
        """TorchRL's convention for a mask read from the input: same shape, zeros where masked."""
        td, valid = _padded_batch(data)
        out = MCNNLoss(actor, reduction="none").eval()(td.clone().set(("collector", "mask"), valid))["loss_bc"]
        ref = _elementwise_mcnn_loss(actor, td, action_spec)
        assert out.shape == td["action"].shape
        torch.testing.assert_close(out[valid], ref[valid])
        assert torch.all(out[~valid] == 0)

    def test_all_false_collector_mask_gives_zero(self, actor, data):
        batch = _batch(data, 8).set(("collector", "mask"), torch.zeros(8, dtype=torch.bool))
        out = MCNNLoss(actor).eval()(batch)["loss_bc"]
        torch.testing.assert_close(out, torch.zeros_like(out))

    def test_loss_mask_key_none_disables_masking(self, actor, data):
        td, valid = _padded_batch(data)
        loss = MCNNLoss(actor).eval()
        loss.loss_mask_key = None
        torch.testing.assert_close(
            loss(td.clone().set(("collector", "mask"), valid))["loss_bc"], loss(td.clone())["loss_bc"]
        )

    def test_collector_mask_diagnostics_over_valid_rows(self, actor, data):
        """The memory weight/distance diagnostics are means over real steps too, not over padding."""
        loss = MCNNLoss(actor).eval()
        td, valid = _padded_batch(data)
        td["observation"][~valid] = td["observation"][~valid] + 50.0  # padding far from every memory
        out = loss(td.clone().set(("collector", "mask"), valid))
        expected = loss(td[valid].clone())
        torch.testing.assert_close(out["memory_weight"], expected["memory_weight"])
        torch.testing.assert_close(out["memory_distance"], expected["memory_distance"])

    # ----------------------------------------------------------- pad_mask (as BCLoss)
    def test_pad_mask(self, actor, data):
        loss = MCNNLoss(actor).eval()
        assert loss.tensor_keys.pad_mask is None
        loss.set_keys(pad_mask="is_pad")
        assert "is_pad" in loss.in_keys
        td, valid = _padded_batch(data)
        with_pad = td.clone().set("is_pad", ~valid)
        expected = loss(td[valid].clone())["loss_bc"]
        torch.testing.assert_close(loss(with_pad)["loss_bc"], expected, rtol=1e-5, atol=1e-6)
        # a missing mask entry behaves as a loss with no pad_mask
        plain = MCNNLoss(actor).eval()
        torch.testing.assert_close(loss(td.clone())["loss_bc"], plain(td.clone())["loss_bc"])
        # set_keys(pad_mask=None) resets the key and disables masking
        loss.set_keys(pad_mask=None)
        assert "is_pad" not in loss.in_keys
        torch.testing.assert_close(loss(with_pad)["loss_bc"], plain(td.clone())["loss_bc"])

    def test_pad_mask_nested_key_and_collector_mask(self, actor, data):
        loss = MCNNLoss(actor).eval()
        loss.set_keys(pad_mask=("masks", "pad"))
        td, valid = _padded_batch(data)
        pad = ~valid
        collector = torch.ones_like(valid)
        collector[:, 0] = False  # the collector mask drops the first step as well
        both = td.clone().set(("masks", "pad"), pad).set(("collector", "mask"), collector)
        expected = loss(td[valid & collector].clone())["loss_bc"]
        torch.testing.assert_close(loss(both)["loss_bc"], expected, rtol=1e-5, atol=1e-6)

    def test_pad_mask_reduction_none(self, actor, action_spec, data):
        """As BCLoss: with a pad mask, ``"none"`` gives the flat tensor of the unpadded elements."""
        loss = MCNNLoss(actor, reduction="none").eval()
        loss.set_keys(pad_mask="is_pad")
        td, valid = _padded_batch(data)
        out = loss(td.clone().set("is_pad", ~valid))["loss_bc"]
        ref = _elementwise_mcnn_loss(actor, td, action_spec)
        torch.testing.assert_close(out, ref[valid].reshape(-1))

    # ----------------------------------------------------------- state_dict / dtype
    def test_state_dict_round_trip(self, actor, action_spec, data):
        loss = MCNNLoss(actor)
        batch = _batch(data)
        for _ in range(3):  # three training forwards: the beta schedule is at step 3
            loss(batch.clone())
        sd = loss.state_dict()
        other_bank = build_memories(data["observation"], data["action"], method="random", num_memories=20, seed=5)
        loss2 = MCNNLoss(make_actor(other_bank, action_spec, seed=1))
        loss2.load_state_dict(sd)
        assert int(loss2.step) == int(loss.step) == 3
        assert loss2.current_beta() == loss.current_beta()
        loss.eval()
        loss2.eval()
        a, b = loss(batch.clone()), loss2(batch.clone())
        for k in ("loss_bc", "memory_weight", "memory_distance"):
            torch.testing.assert_close(a[k], b[k])
        # the loaded memories are the ones searched
        out = loss2.actor_network(batch.clone())
        assert_memory_keys(out, actor.memory_bank)

    def test_to_float64(self, actor, data):
        loss = MCNNLoss(actor).eval()
        batch = _batch(data)
        expected = loss(batch.clone())
        loss64 = deepcopy(loss).to(torch.float64)
        for name, p in loss64.actor_network_params.items(True, True):
            if p.is_floating_point():
                assert p.dtype == torch.float64, name
        out = loss64(batch.clone().to(torch.float64))
        for k in ("loss_bc", "memory_weight", "memory_distance"):
            assert out[k].dtype == torch.float64, k
            torch.testing.assert_close(out[k], expected[k].double(), rtol=1e-4, atol=1e-6)


class TestBCLossWithMCNNActor:
    """torchrl's own ``BCLoss`` driving an ``MCNNActor``, through the same templates."""

    @pytest.fixture
    def actor(self, transform, action_spec):
        return make_actor(transform.memory_bank, action_spec)

    @staticmethod
    def _elementwise(actor, batch) -> torch.Tensor:
        with torch.no_grad():
            pred = actor(batch.clone())["action"]
        return (pred - batch["action"]).pow(2)

    def test_reset_parameters_recursive(self, actor):
        _reset_parameters_recursive_check(BCLoss(actor, loss_function="l2"))

    def test_tensordict_keys(self, actor):
        _assert_keys_template(BCLoss(actor, loss_function="l2"), {"action": "action", "pad_mask": None})

    def test_in_keys_out_keys(self, actor):
        loss = BCLoss(actor, loss_function="l2")
        assert "observation" in loss.in_keys and "action" in loss.in_keys
        assert "loss_bc" in loss.out_keys

    def test_custom_action_key(self, transform, action_spec, data):
        actor = make_actor(transform.memory_bank, action_spec, out_key="demo_action")
        loss = BCLoss(actor, loss_function="l2")
        loss.set_keys(action="demo_action")
        assert "demo_action" in loss.in_keys
        batch = _batch(data)
        out = loss(TensorDict({"observation": batch["observation"], "demo_action": batch["action"]}, [32]))
        ref = self._elementwise(make_actor(transform.memory_bank, action_spec), batch)
        torch.testing.assert_close(out["loss_bc"], ref.mean())

    @pytest.mark.parametrize("reduction", [None, "none", "mean", "sum"])
    def test_reduction(self, actor, data, reduction):
        batch = _batch(data)
        ref = self._elementwise(actor, batch)
        out = BCLoss(actor, loss_function="l2", reduction=reduction)(batch.clone())["loss_bc"]
        if reduction == "none":
            torch.testing.assert_close(out, ref)
        else:
            torch.testing.assert_close(out, ref.sum() if reduction == "sum" else ref.mean())

    def test_td_steady_and_backward(self, actor, data):
        batch = _batch(data)
        loss = BCLoss(actor, loss_function="l2")
        with check_td_steady(batch):
            out = loss(batch)
        out["loss_bc"].backward()
        grads = [p.grad for p in actor.parameters() if p.requires_grad]
        assert grads and all(g is not None and g.abs().sum() > 0 for g in grads)

    def test_collector_mask_equals_loss_over_valid_rows(self, actor, data):
        loss = BCLoss(actor, loss_function="l2")
        td, valid = _padded_batch(data)
        out = loss(td.clone().set(("collector", "mask"), valid))["loss_bc"]
        torch.testing.assert_close(out, loss(td[valid].clone())["loss_bc"], rtol=1e-5, atol=1e-6)

    def test_pad_mask(self, actor, data):
        loss = BCLoss(actor, loss_function="l2")
        loss.set_keys(pad_mask="is_pad")
        assert "is_pad" in loss.in_keys
        td, valid = _padded_batch(data)
        out = loss(td.clone().set("is_pad", ~valid))["loss_bc"]
        torch.testing.assert_close(out, loss(td[valid].clone())["loss_bc"], rtol=1e-5, atol=1e-6)
        none = BCLoss(actor, loss_function="l2", reduction="none")
        none.set_keys(pad_mask="is_pad")
        flat = none(td.clone().set("is_pad", ~valid))["loss_bc"]
        torch.testing.assert_close(flat, self._elementwise(actor, td)[valid].reshape(-1))

    def test_state_dict_round_trip(self, actor, action_spec, data):
        loss = BCLoss(actor, loss_function="l2")
        sd = loss.state_dict()
        other_bank = build_memories(data["observation"], data["action"], method="random", num_memories=20, seed=5)
        loss2 = BCLoss(make_actor(other_bank, action_spec, seed=1), loss_function="l2")
        loss2.load_state_dict(sd)
        batch = _batch(data)
        torch.testing.assert_close(loss2(batch.clone())["loss_bc"], loss(batch.clone())["loss_bc"])
        assert_memory_keys(loss2.actor_network(batch.clone()), actor.memory_bank)

    def test_to_float64(self, actor, data):
        loss = BCLoss(actor, loss_function="l2")
        batch = _batch(data)
        expected = loss(batch.clone())["loss_bc"]
        loss64 = deepcopy(loss).to(torch.float64)
        out = loss64(batch.clone().to(torch.float64))["loss_bc"]
        assert out.dtype == torch.float64
        torch.testing.assert_close(out, expected.double(), rtol=1e-4, atol=1e-6)
