"""DAPG policies loaded without mjrl: the allow-list unpickler, the converted module, real rollouts."""

from __future__ import annotations

import io
import os
import pickle
import struct
import subprocess

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_mcnn.data.mjrl_policy import (
    DAPGPolicy,
    ForbiddenGlobalError,
    MjrlUnpickler,
    dapg_policy_path,
    load_dapg_policy,
    load_mjrl_pickle,
    make_dapg_actor,
)
from torchrl_mcnn.tasks import SHARED_DATA_ENV_VAR


def _getattr_pickle(name: str) -> bytes:
    """An old-torch style pickle of ``getattr(torch._C._VariableFunctions, name)``."""
    encoded = name.encode()
    return (
        b"\x80\x02cbuiltins\ngetattr\nctorch._C\n_VariableFunctions\nX"
        + struct.pack("<I", len(encoded))
        + encoded
        + b"\x86R."
    )


@pytest.fixture(scope="module")
def door_policy(shared_dir) -> DAPGPolicy:
    return load_dapg_policy("door", shared_dir)


@pytest.fixture(scope="module")
def pen_policy(shared_dir) -> DAPGPolicy:
    return load_dapg_policy("pen", shared_dir)


# ----------------------------------------------------------------------------------------------
# The allow-list
# ----------------------------------------------------------------------------------------------
def test_unpickler_refuses_os_system_and_names_it():
    payload = pickle.dumps(os.system)
    expected = f"{os.system.__module__}.system"  # posix.system on Linux
    with pytest.raises(pickle.UnpicklingError, match=expected.replace(".", r"\.")):
        MjrlUnpickler(io.BytesIO(payload)).load()


def test_unpickler_refuses_a_global_nested_in_data():
    payload = pickle.dumps({"model": [1, 2, {"x": subprocess.Popen}]})
    with pytest.raises(ForbiddenGlobalError, match=r"subprocess\.Popen"):
        load_mjrl_pickle(payload)


def test_unpickler_refuses_a_reduce_exploit():
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    with pytest.raises(ForbiddenGlobalError, match=r"system"):
        load_mjrl_pickle(pickle.dumps(Evil()))


def test_restricted_getattr_only_resolves_activations():
    assert load_mjrl_pickle(_getattr_pickle("tanh")) is torch.tanh
    assert load_mjrl_pickle(_getattr_pickle("relu")) is torch.relu
    with pytest.raises(ForbiddenGlobalError, match="'from_file'"):
        load_mjrl_pickle(_getattr_pickle("from_file"))


def test_unpickler_allows_plain_numpy_data():
    arrays = {"a": np.arange(3.0), "b": [np.float64(2.5), np.int64(3)]}
    out = load_mjrl_pickle(pickle.dumps(arrays))
    np.testing.assert_array_equal(out["a"], arrays["a"])
    assert out["b"] == [2.5, 3]


# ----------------------------------------------------------------------------------------------
# The converted policies
# ----------------------------------------------------------------------------------------------
def test_policy_shapes_and_log_std_match_the_pickle(shared_dir, door_policy, pen_policy):
    assert door_policy.layer_sizes == (39, 32, 32, 28)
    assert pen_policy.layer_sizes == (45, 64, 64, 24)
    raw = load_mjrl_pickle(dapg_policy_path("door", shared_dir))
    np.testing.assert_allclose(door_policy.log_std.numpy(), raw.log_std_val, rtol=0, atol=1e-6)
    np.testing.assert_allclose(door_policy.in_shift.numpy(), raw.model.transformations["in_shift"], atol=1e-6)
    assert raw.model.nonlinearity is torch.tanh


def test_forward_matches_a_numpy_reimplementation_of_fcnetwork(shared_dir, door_policy):
    raw = load_mjrl_pickle(dapg_policy_path("door", shared_dir))
    m = raw.model
    layers = list(m._modules["fc_layers"].state["_modules"].values())
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(5, 39))
    h = (obs - m.in_shift.numpy()) / (m.in_scale.numpy() + 1e-8)
    for i, layer in enumerate(layers):
        w = layer.state["_parameters"]["weight"].detach().numpy()
        b = layer.state["_parameters"]["bias"].detach().numpy()
        h = h @ w.T + b
        if i < len(layers) - 1:
            h = np.tanh(h)
    expected = h * m.out_scale.numpy() + m.out_shift.numpy()
    np.testing.assert_allclose(door_policy.mean_action(obs), expected, rtol=1e-4, atol=1e-5)
    # a single observation and a tensor give the same numbers
    np.testing.assert_allclose(
        door_policy(torch.from_numpy(obs[0])).numpy(), expected[0], rtol=1e-4, atol=1e-5
    )


def test_sampling_is_reproducible_and_has_the_policy_noise(door_policy):
    obs = np.zeros(39)
    a1 = door_policy.sample(obs, np.random.default_rng(3))
    a2 = door_policy.sample(obs, np.random.default_rng(3))
    np.testing.assert_array_equal(a1, a2)
    t1 = door_policy.sample(torch.zeros(39), torch.Generator().manual_seed(3))
    t2 = door_policy.sample(torch.zeros(39), torch.Generator().manual_seed(3))
    assert torch.equal(t1, t2)
    many = door_policy.sample(np.zeros((4000, 39)), np.random.default_rng(0))
    mean = door_policy.mean_action(np.zeros(39))
    np.testing.assert_allclose(many.mean(0), mean, atol=0.05)
    ratio = many.std(0) / door_policy.std.numpy()
    assert np.all(np.abs(ratio - 1) < 0.1), ratio


def test_bad_inputs_are_refused(door_policy):
    with pytest.raises(ValueError, match=r"\(\.\.\., 39\).*\(3, 40\)"):
        door_policy(torch.zeros(3, 40))
    obs = torch.zeros(39)
    obs[4] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        door_policy(obs)
    with pytest.raises(TypeError, match="generator"):
        door_policy.sample(torch.zeros(39), generator=42)
    with pytest.raises(ValueError, match="mode"):
        make_dapg_actor(door_policy, mode="greedy")


def test_missing_policy_file_error(tmp_path):
    (tmp_path / "policies").mkdir()
    with pytest.raises(FileNotFoundError, match=SHARED_DATA_ENV_VAR) as err:
        load_dapg_policy("door", tmp_path)
    assert str(tmp_path / "policies" / "door-v0.pickle") in str(err.value)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_dapg_policy("door", tmp_path / "nowhere")


# ----------------------------------------------------------------------------------------------
# Rollouts (real MuJoCo)
# ----------------------------------------------------------------------------------------------
def test_tensordict_actor_matches_policy(door_policy):
    obs = torch.randn(4, 39, dtype=torch.float64)
    td = make_dapg_actor(door_policy)(TensorDict({"observation": obs}, [4]))
    torch.testing.assert_close(td["action"], door_policy(obs))
    gen = torch.Generator().manual_seed(0)
    sampled = make_dapg_actor(door_policy, mode="sample", generator=gen)(
        TensorDict({"observation": obs}, [4])
    )
    assert not torch.allclose(sampled["action"], td["action"])


def test_door_mean_actions_open_the_door_in_a_torchrl_rollout(door_policy):
    import gymnasium as gym
    import gymnasium_robotics
    from torchrl.data import Categorical
    from torchrl.envs import GymEnv
    from torchrl.envs.libs.gym import default_info_dict_reader

    from torchrl_mcnn.tasks import TASKS, normalized_score

    gym.register_envs(gymnasium_robotics)
    spec = TASKS["door-expert"]
    env = GymEnv(spec.env_id, max_episode_steps=spec.horizon)
    success_spec = {"success": Categorical(2, shape=(), dtype=torch.bool)}
    env.set_info_dict_reader(default_info_dict_reader(["success"], spec=success_spec))
    actor = make_dapg_actor(door_policy)
    for seed in (0, 1):
        env.set_seed(seed)
        with torch.no_grad():
            td = env.rollout(spec.horizon, actor)
        assert td.batch_size == torch.Size([spec.horizon])
        ret = float(td["next", "reward"].sum())
        goal_steps = int(td["next", "success"].sum())
        assert goal_steps >= spec.success_steps, goal_steps
        assert normalized_score(spec, ret) > 90.0, ret
    env.close()
