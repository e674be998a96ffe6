"""Loading Minari datasets: values against minari's own reader, subsets, replay buffer, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_mcnn.data import (
    build_pointmaze_dataset,
    load_minari_replay_buffer,
    load_minari_tensordict,
    loading,
)
from torchrl_mcnn.data.flatten import flatten_obs_dict

DATASET_ID = "mcnn/pointmaze/umaze-v0"


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory):
    """A private MINARI_DATASETS_PATH holding a 3000-step UMaze dataset, for this module."""
    root = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root))
        build_pointmaze_dataset("umaze", total_steps=3000, seed=1, eval_episodes=2, progress=False)
        yield root


@pytest.fixture(scope="module")
def td(minari_root):
    return load_minari_tensordict(DATASET_ID)


def _minari_columns(episode_ids=None):
    """The same layout built from ``MinariDataset.iterate_episodes`` (minari's own reader)."""
    import minari

    dataset = minari.load_dataset(DATASET_ID)
    cols = {k: [] for k in ("obs", "next_obs", "act", "rew", "term", "trunc", "ep")}
    for ep in dataset.iterate_episodes(episode_ids):
        obs = np.concatenate([ep.observations[k] for k in sorted(ep.observations)], axis=-1)
        cols["obs"].append(obs[:-1])
        cols["next_obs"].append(obs[1:])
        cols["act"].append(ep.actions)
        cols["rew"].append(ep.rewards[:, None])
        cols["term"].append(ep.terminations[:, None])
        cols["trunc"].append(ep.truncations[:, None])
        cols["ep"].append(np.full(len(ep.rewards), ep.id))
    return {k: np.concatenate(v) for k, v in cols.items()}


def _assert_matches(td, ref):
    pairs = {
        "obs": td["observation"],
        "next_obs": td["next", "observation"],
        "act": td["action"],
        "rew": td["next", "reward"],
        "term": td["next", "terminated"],
        "trunc": td["next", "truncated"],
        "ep": td["episode"],
    }
    for name, value in pairs.items():
        expected = ref[name]
        if np.issubdtype(expected.dtype, np.floating):
            expected = expected.astype(np.float32)
        np.testing.assert_array_equal(value.numpy(), expected, err_msg=name)
    np.testing.assert_array_equal(td["next", "done"].numpy(), ref["term"] | ref["trunc"])


def test_every_value_matches_iterate_episodes(td):
    ref = _minari_columns()
    assert td.batch_size == torch.Size([3000])
    _assert_matches(td, ref)
    assert td["observation"].dtype == torch.float32 and td["next", "reward"].dtype == torch.float32
    assert td["episode"].dtype == torch.int64 and td["next", "done"].dtype == torch.bool
    assert td["observation"].shape == (3000, 8) and td["next", "reward"].shape == (3000, 1)


def test_keys_are_those_gymenv_produces(td):
    keys = set(td.keys(include_nested=True, leaves_only=True))
    assert keys == {
        "observation",
        "action",
        "episode",
        ("next", "observation"),
        ("next", "reward"),
        ("next", "done"),
        ("next", "terminated"),
        ("next", "truncated"),
    }


def test_dict_observation_layout_is_sorted_keys(minari_root, td):
    import minari

    ep = minari.load_dataset(DATASET_ID)[0]
    n = len(ep.rewards)
    obs = td["observation"][:n].numpy()
    np.testing.assert_array_equal(obs[:, 0:2], ep.observations["achieved_goal"][:-1].astype(np.float32))
    np.testing.assert_array_equal(obs[:, 2:4], ep.observations["desired_goal"][:-1].astype(np.float32))
    np.testing.assert_array_equal(obs[:, 4:8], ep.observations["observation"][:-1].astype(np.float32))
    flat = flatten_obs_dict(ep.observations, batch_dims=1)[1:].astype(np.float32)
    np.testing.assert_array_equal(td["next", "observation"][:n].numpy(), flat)


def test_iterate_episodes_fallback_gives_the_same(minari_root, td, monkeypatch):
    monkeypatch.setattr(loading, "_plain_space", lambda space: False)
    slow = load_minari_tensordict(DATASET_ID)
    assert (slow == td).all()


def test_episode_selection(minari_root, td):
    first = load_minari_tensordict(DATASET_ID, num_episodes=3)
    assert first["episode"].unique().tolist() == [0, 1, 2]
    _assert_matches(first, _minari_columns([0, 1, 2]))
    assert (first == td[: first.shape[0]]).all()

    picked = load_minari_tensordict(DATASET_ID, episode_indices=[5, 2])
    _assert_matches(picked, _minari_columns([5, 2]))
    assert picked["episode"][0] == 5


def test_replay_buffer_holds_the_data(minari_root, td):
    rb = load_minari_replay_buffer(DATASET_ID, batch_size=64)
    assert len(rb) == td.shape[0]
    stored = rb.storage.get(torch.arange(len(rb)))
    for key in td.keys(include_nested=True, leaves_only=True):
        torch.testing.assert_close(stored[key], td[key], rtol=0, atol=0)
    batch = rb.sample()
    assert batch.batch_size == torch.Size([64])
    # every sampled row is a real row of the dataset
    rows = td[batch["index"]]
    torch.testing.assert_close(batch["observation"], rows["observation"], rtol=0, atol=0)
    torch.testing.assert_close(batch["action"], rows["action"], rtol=0, atol=0)


def test_replay_buffer_subset_and_prefetch(minari_root):
    rb = load_minari_replay_buffer(DATASET_ID, batch_size=8, num_episodes=2, prefetch=2)
    n = load_minari_tensordict(DATASET_ID, num_episodes=2).shape[0]
    assert len(rb) == n
    assert rb.sample()["episode"].max() <= 1


# ---------------------------------------------------------------------------------------------- errors


def test_unknown_dataset_id(minari_root):
    with pytest.raises(FileNotFoundError) as info:
        load_minari_tensordict("someone/unknown/dataset-v0")
    msg = str(info.value)
    assert "someone/unknown/dataset-v0" in msg and str(minari_root) in msg
    assert "python -m torchrl_mcnn.data build" in msg and "download=True" in msg


def test_missing_project_dataset_names_the_build_command(minari_root):
    with pytest.raises(FileNotFoundError, match=r"python -m torchrl_mcnn.data build pointmaze-large"):
        load_minari_replay_buffer("mcnn/pointmaze/large-v0")


def test_bad_selection(minari_root, td):
    total = int(td["episode"].max()) + 1
    with pytest.raises(
        ValueError, match=rf"num_episodes={total + 1} but dataset .* has only {total} episodes"
    ):
        load_minari_tensordict(DATASET_ID, num_episodes=total + 1)
    with pytest.raises(ValueError, match="positive integer"):
        load_minari_tensordict(DATASET_ID, num_episodes=0)
    with pytest.raises(ValueError, match="not both"):
        load_minari_tensordict(DATASET_ID, num_episodes=1, episode_indices=[0])
    with pytest.raises(ValueError, match=rf"\[{total}\] out of range"):
        load_minari_tensordict(DATASET_ID, episode_indices=[0, total])
    with pytest.raises(ValueError, match="batch_size"):
        load_minari_replay_buffer(DATASET_ID, batch_size=0)


@pytest.fixture()
def damaged_root(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    ds = build_pointmaze_dataset(
        "umaze", total_steps=300, eval_episodes=1, dataset_id="test/damaged-v0", progress=False
    )
    return tmp_path / "test" / "damaged-v0" / "data", ds


def test_corrupt_hdf5_file(damaged_root):
    data_dir, _ = damaged_root
    h5 = data_dir / "main_data.hdf5"
    h5.write_bytes(b"this is not an HDF5 file" * 100)
    with pytest.raises(RuntimeError) as info:
        load_minari_tensordict("test/damaged-v0")
    msg = str(info.value)
    assert str(h5) in msg and "damaged" in msg and "rebuild" in msg


def test_truncated_hdf5_file(damaged_root):
    data_dir, _ = damaged_root
    h5 = data_dir / "main_data.hdf5"
    h5.write_bytes(h5.read_bytes()[:2048])
    with pytest.raises(RuntimeError, match="main_data.hdf5"):
        load_minari_replay_buffer("test/damaged-v0")


def test_missing_metadata(damaged_root):
    data_dir, _ = damaged_root
    (data_dir / "metadata.json").unlink()
    with pytest.raises(RuntimeError, match=r"metadata of Minari dataset 'test/damaged-v0'"):
        load_minari_tensordict("test/damaged-v0")


def test_empty_dataset_id():
    with pytest.raises(ValueError, match="non-empty string"):
        load_minari_tensordict("")


def test_failed_download_says_what_to_do(minari_root, monkeypatch):
    from minari.storage import hosting

    def offline(dataset_id, *args, **kwargs):
        raise ConnectionError(f"cannot reach the Minari server for {dataset_id}")

    monkeypatch.setattr(hosting, "download_dataset", offline)
    with pytest.raises(RuntimeError) as info:
        load_minari_tensordict("mcnn/pointmaze/medium-v0", download=True)
    msg = str(info.value)
    assert "Could not download Minari dataset 'mcnn/pointmaze/medium-v0'" in msg and "ConnectionError" in msg
    assert "python -m torchrl_mcnn.data build pointmaze-medium" in msg
