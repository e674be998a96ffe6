"""The parts TorchRL, minari and gymnasium ship, used in place of our own copies: checked equal on real data.

* ``ObservationScaler`` is torchrl's ``ObservationNorm(standard_normal=True)`` plus a clip;
* ``MLPBCActor``'s tanh head is torchrl's ``TanhModule`` (the ``"hard"`` head stays ours);
* ``normalized_score(..., dataset=ds)`` is ``minari.get_normalized_score``;
* ``make_env`` flattens dict observations with gymnasium's ``FlattenObservation`` wrapper;
* the recipe keeps its own single-file checkpoint: torchrl.checkpoint's save can lose the previous one.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from unittest import mock

import gymnasium
import minari
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ObservationNorm
from torchrl.modules import TanhModule

from torchrl_mcnn import MCNNActor, MCNNLoss, MLPBCActor, build_memories
from torchrl_mcnn.data.flatten import flatten_obs_dict
from torchrl_mcnn.data.loading import load_minari_tensordict
from torchrl_mcnn.data.pointmaze import build_pointmaze_dataset
from torchrl_mcnn.envs.factory import make_env
from torchrl_mcnn.functional import squash
from torchrl_mcnn.modules.normalization import ActionScaler, ObservationScaler, input_normalization
from torchrl_mcnn.tasks import get_task, normalized_score

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes" / "mcnn_offline"))
import utils  # noqa: E402  (the recipe's helpers, imported as tests/test_reliability_recipe.py does)

NORM_KEY = ("mcnn", "observation")


def _shipped_norm(loc, scale):
    return ObservationNorm(loc, scale, in_keys=["observation"], out_keys=[NORM_KEY], standard_normal=True)


# ----------------------------------------------------------------------------- 1. ObservationNorm
def test_observation_scaler_equals_observation_norm_on_door_data(door_pairs):
    obs, _ = door_pairs
    loc, scale, clip = input_normalization(obs, "zscore_clip")
    td = TensorDict(observation=obs, batch_size=[obs.shape[0]])
    shipped = _shipped_norm(loc, scale)(td.clone())[NORM_KEY]
    ours = ObservationScaler(loc, scale)(td.clone())[NORM_KEY]
    assert isinstance(ObservationScaler(loc, scale), ObservationNorm)
    assert torch.equal(ours, shipped)
    assert torch.equal(shipped, (obs - loc) / scale)
    # with the clip of "zscore_clip" (what ObservationNorm lacks): the clip bites on the door demos
    clipped = ObservationScaler(loc, scale, clip=clip)(td.clone())[NORM_KEY]
    assert torch.equal(clipped, shipped.clamp(-clip, clip))
    assert (shipped.abs() > clip).any() and clipped.abs().max() == clip


def test_observation_scaler_inside_an_mcnn_actor_and_seen_by_the_loss(door_pairs):
    obs, act = door_pairs
    bank = build_memories(obs, act, method="random", num_memories=50, seed=0)
    actor = MCNNActor(bank)
    td = actor(TensorDict(observation=obs[:500], batch_size=[500]))
    assert torch.equal(td[NORM_KEY], _shipped_norm(bank.loc, bank.scale)(td.clone())[NORM_KEY])
    # set_stats writes in place: the loss's functional copy of the actor sees the new stats
    loss = MCNNLoss(actor)
    new_loc, new_scale = obs[:100].mean(0), obs[:100].std(0).clamp_min(1e-3)
    actor.observation_scaler.set_stats(new_loc, new_scale)
    assert torch.equal(loss.actor_network_params["module", "1", "loc"], new_loc)
    assert torch.equal(loss.actor_network_params["module", "1", "scale"], new_scale)
    with pytest.raises(ValueError, match=r"new loc/scale have shapes \(3,\)/\(3,\).*built for \(39,\)"):
        actor.observation_scaler.set_stats(torch.zeros(3), torch.ones(3))


def test_observation_scaler_state_dict_keys_are_unchanged_and_bad_shapes_name_the_key(door_pairs):
    obs, _ = door_pairs
    loc, scale, _ = input_normalization(obs, "zscore")
    scaler = ObservationScaler(loc, scale, clip=5.0)
    assert list(scaler.state_dict()) == ["loc", "scale", "clip"]  # standard_normal is not saved
    old = {"loc": loc + 1.0, "scale": scale * 2.0, "clip": torch.tensor(3.0)}  # as written before the switch
    scaler.load_state_dict(old)
    assert torch.equal(scaler.loc, loc + 1.0) and float(scaler.clip) == 3.0 and bool(scaler.standard_normal)
    with pytest.raises(ValueError, match=r"'observation' has shape \(2, 5\), expected \(\*batch, 39\)"):
        scaler(TensorDict(observation=torch.zeros(2, 5), batch_size=[2]))
    with pytest.raises(ValueError, match=r"loc and scale must both be \(D,\)"):
        ObservationScaler(loc, scale[:3])


# ----------------------------------------------------------------------------- 2. TanhModule
@pytest.fixture(scope="module")
def door_bounds(door_pairs):
    """Asymmetric bounds from the door actions (per-dimension min and max, widened a little)."""
    _, act = door_pairs
    return act.min(0).values - 0.1, act.max(0).values + 0.2


def test_tanh_head_is_torchrl_tanh_module_equal_to_ours_on_door_data(door_pairs, door_bounds):
    obs, _ = door_pairs
    low, high = door_bounds
    loc, scale, _ = input_normalization(obs, "zscore")
    torch.manual_seed(0)
    actor = MLPBCActor(loc, scale, action_dim=low.shape[0], action_low=low, action_high=high)
    assert isinstance(actor.module[2], TanhModule)
    assert torch.equal(actor.action_low, low) and torch.equal(actor.action_high, high)
    with torch.no_grad():
        td = actor(TensorDict(observation=obs, batch_size=[obs.shape[0]]))
        raw = td["mcnn", "raw_action"] * 3.0  # also the saturated range of tanh
        shipped = actor.module[2](TensorDict({("mcnn", "raw_action"): raw}, [obs.shape[0]]))["action"]
    ours = ActionScaler(low, high).unnormalize(squash(raw, "tanh"))
    assert (shipped - ours).abs().max() <= 1e-6
    assert torch.equal(td["action"], TanhModule([("mcnn", "raw_action")], ["action"], low=low, high=high)(
        td.clone())["action"])


def test_checkpoints_of_the_old_tanh_head_load_and_act_the_same(door_pairs, door_bounds):
    obs, _ = door_pairs
    low, high = door_bounds
    loc, scale, _ = input_normalization(obs, "zscore")
    torch.manual_seed(1)
    actor = MLPBCActor(loc, scale, action_dim=low.shape[0], action_low=low, action_high=high)
    old = actor.state_dict()
    for bound in ("low", "high"):  # the keys of the head before it was TanhModule
        old[f"module.2.action_scaler.{bound}"] = old.pop(f"module.2.action_{bound}")
    fresh = MLPBCActor(torch.zeros_like(loc), torch.ones_like(scale), action_dim=low.shape[0])
    fresh.load_state_dict(old)
    td = TensorDict(observation=obs[:300], batch_size=[300])
    with torch.no_grad():
        assert torch.equal(fresh(td.clone())["action"], actor(td.clone())["action"])
    assert torch.equal(fresh.action_low, low)


def test_hard_head_stays_ours_a_clamp_tanh_module_lacks(door_pairs, door_bounds):
    obs, _ = door_pairs
    low, high = door_bounds
    actor = MLPBCActor(torch.zeros(obs.shape[1]), torch.ones(obs.shape[1]), action_dim=low.shape[0],
                       action_low=low, action_high=high, head="hard")
    assert not isinstance(actor.module[2], TanhModule)
    with torch.no_grad():
        td = actor(TensorDict(observation=obs[:300] * 50, batch_size=[300]))
    expected = ActionScaler(low, high).unnormalize(td["mcnn", "raw_action"].clamp(-1, 1))
    assert torch.equal(td["action"], expected)
    assert torch.equal(actor.action_high, high)
    with pytest.raises(ValueError, match="head must be 'tanh' or 'hard'"):
        MLPBCActor(torch.zeros(3), torch.ones(3), action_dim=2, head="leaky")


# ----------------------------------------------------------------------------- 3. minari.get_normalized_score
@pytest.fixture(scope="module")
def maze(datasets_path):
    return build_pointmaze_dataset("umaze", total_steps=600, eval_episodes=2, progress=False)


def _episode_returns(dataset) -> np.ndarray:
    return np.array([float(np.sum(ep.rewards)) for ep in dataset.iterate_episodes()])


def test_normalized_score_goes_through_minari_with_a_dataset(maze):
    returns = _episode_returns(maze)
    meta = maze.storage.metadata
    task = get_task("pointmaze-umaze")
    ours = normalized_score(task, returns, dataset=maze)
    np.testing.assert_array_equal(ours, 100.0 * minari.get_normalized_score(maze, returns))
    by_refs = normalized_score(task, returns, ref_min=meta["ref_min_score"], ref_max=meta["ref_max_score"])
    np.testing.assert_allclose(ours, by_refs, rtol=0, atol=1e-9)
    assert np.ptp(ours) > 0  # distinct values, not one constant
    with pytest.raises(ValueError, match=r"ref_max=1\.0 but dataset 'mcnn/pointmaze/umaze-v0' stores"):
        normalized_score(task, returns, ref_max=1.0, dataset=maze)
    with pytest.raises(ValueError, match="'pointmaze-umaze' has no reference scores.*or the dataset"):
        normalized_score(task, returns)


@pytest.mark.slow
def test_door_constants_equal_minari_on_the_built_door_dataset(datasets_path):
    from torchrl_mcnn.data.adroit import build_door_human_dataset

    ds = build_door_human_dataset(progress=False)
    returns = _episode_returns(ds)
    ours = normalized_score("door-human", returns)  # D4RL's constants, the path without a dataset
    np.testing.assert_allclose(ours, 100.0 * minari.get_normalized_score(ds, returns), rtol=0, atol=1e-9)
    assert np.ptp(ours) > 0


# ----------------------------------------------------------------------------- 4. gymnasium FlattenObservation
def test_gymnasium_flatten_equals_the_stored_pointmaze_rows(maze):
    td = load_minari_tensordict(maze.spec.dataset_id)
    rows = []
    for ep in maze.iterate_episodes():
        n = len(ep.actions)
        for t in range(n):
            rows.append(gymnasium.spaces.flatten(maze.observation_space, {k: v[t] for k, v in ep.observations.items()}))
    assert td["observation"].shape == (len(rows), 8)
    np.testing.assert_array_equal(td["observation"].numpy(), np.stack(rows).astype(np.float32))


def test_make_env_flattens_with_gymnasium_in_the_dataset_order():
    task = get_task("pointmaze-umaze")
    env = make_env(task)
    assert isinstance(env.base_env._env, gymnasium.wrappers.FlattenObservation)
    raw = gymnasium.make(task.env_id, **task.env_kwargs)
    obs, _ = raw.reset(seed=4)
    np.testing.assert_array_equal(env.reset(seed=4)["observation"].numpy(), flatten_obs_dict(obs).astype(np.float32))
    raw.close()
    env.close()
    # Franka Kitchen's nested dict (sub-task goals): gymnasium's order is flatten_obs_dict's (sorted, depth-first)
    kitchen = gymnasium.make("FrankaKitchen-v1", tasks_to_complete=get_task("kitchen-complete").env_kwargs[
        "tasks_to_complete"])
    space = kitchen.observation_space
    space.seed(0)
    for _ in range(3):
        sample = space.sample()
        np.testing.assert_array_equal(gymnasium.spaces.flatten(space, sample), flatten_obs_dict(sample))
    kitchen.close()


# ----------------------------------------------------------------------------- 5. checkpoints
def _replace_failing_on(call: int):
    real, calls = os.replace, []

    def replace(a, b):
        calls.append((a, b))
        if len(calls) == call:
            raise KeyboardInterrupt
        return real(a, b)

    return replace


def test_an_interrupted_save_keeps_the_previous_checkpoint_which_torchrl_checkpoint_loses(tmp_path):
    import torchrl.checkpoint._checkpoint as tc
    from torchrl.checkpoint import Checkpoint

    net = torch.nn.Linear(3, 2)
    ours = tmp_path / "ours" / "checkpoint.pt"
    utils.save_checkpoint(ours, step=1, policy=net, loss=None, optim=None, history=[])
    with mock.patch.object(utils.os, "replace", _replace_failing_on(1)), pytest.raises(KeyboardInterrupt):
        utils.save_checkpoint(ours, step=2, policy=net, loss=None, optim=None, history=[])
    assert utils.read_checkpoint(ours)["step"] == 1 and sorted(p.name for p in ours.parent.iterdir()) == [ours.name]
    # the reason the recipe keeps its own: torchrl 0.14.1's Checkpoint loses it (if this fails, switch)
    theirs = tmp_path / "theirs" / "checkpoint.pt"
    Checkpoint(format="archive", policy=net).save(theirs)
    with mock.patch.object(tc.os, "replace", _replace_failing_on(2)), pytest.raises(KeyboardInterrupt):
        Checkpoint(format="archive", policy=net).save(theirs)
    assert not theirs.exists()


def test_action_scaler_refuses_unbounded_specs():
    """An Unbounded spec's box is +-float max (finite), which would turn normalized actions into NaN."""
    from torchrl.data import Bounded, Unbounded

    from torchrl_mcnn.modules.normalization import ActionScaler

    with pytest.raises(ValueError, match="bounded action spec"):
        ActionScaler.from_spec(Unbounded(shape=(3,)))
    with pytest.raises(ValueError, match="finite action bounds"):
        ActionScaler(torch.full((2,), -3e38), torch.full((2,), 3e38))
    scaler = ActionScaler.from_spec(Bounded(-2.0, 2.0, shape=(3,)))
    assert torch.equal(scaler.normalize(torch.tensor([2.0, 0.0, -2.0])), torch.tensor([1.0, 0.0, -1.0]))


def test_mlp_bc_under_torchrl_bcloss_takes_the_same_steps_as_a_bare_mse_loop():
    """Our MLP-BC (input none) under torchrl's BCLoss is d3rlpy's BC step for step: tanh(MLP(s)), MSE, Adam."""
    import copy

    from torchrl.objectives import BCLoss

    torch.manual_seed(0)
    obs, act = torch.randn(256, 39), torch.rand(256, 28) * 2 - 1
    ours = MLPBCActor(torch.zeros(39), torch.ones(39), 28)
    bare = copy.deepcopy(ours)
    loss = BCLoss(ours, loss_function="mse")
    opt_ours, opt_bare = torch.optim.Adam(ours.parameters(), lr=3e-4), torch.optim.Adam(bare.parameters(), lr=3e-4)
    mlp = bare.module[1].module  # the plain torch MLP, called directly as d3rlpy calls its policy
    for _ in range(5):
        l_ours = loss(TensorDict({"observation": obs, "action": act}, [256]))["loss_bc"]
        opt_ours.zero_grad()
        l_ours.backward()
        opt_ours.step()
        l_bare = torch.nn.functional.mse_loss(torch.tanh(mlp(obs)), act)
        opt_bare.zero_grad()
        l_bare.backward()
        opt_bare.step()
        torch.testing.assert_close(l_ours, l_bare)
    for p, q in zip(ours.parameters(), bare.parameters(), strict=True):
        torch.testing.assert_close(p, q)
