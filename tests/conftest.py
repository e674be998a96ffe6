"""Shared fixtures: real data from ../shared/data/hand_dapg when it is there."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_mcnn.tasks import shared_data_dir


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """The demos pickle is a list of dicts of numpy arrays: allow numpy's reconstructors only."""

    def find_class(self, module, name):
        if module.split(".")[0] == "numpy":
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing global {module}.{name}")


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    try:
        return shared_data_dir()
    except FileNotFoundError as e:
        pytest.skip(str(e))


@pytest.fixture(scope="session")
def door_demos(shared_dir) -> list[dict]:
    path = shared_dir / "door-v0_demos.pickle"
    if not path.exists():
        pytest.skip(f"{path} not found")
    with open(path, "rb") as f:
        return _NumpyOnlyUnpickler(f).load()


@pytest.fixture(scope="session")
def door_pairs(door_demos) -> tuple[torch.Tensor, torch.Tensor]:
    """All 6729 (observation, action) pairs of the human door demos, actions clipped to [-1, 1] as D4RL did."""
    obs = np.concatenate([d["observations"] for d in door_demos]).astype(np.float32)
    act = np.clip(np.concatenate([d["actions"] for d in door_demos]), -1, 1).astype(np.float32)
    return torch.from_numpy(obs), torch.from_numpy(act)


@pytest.fixture(scope="module")
def datasets_path(tmp_path_factory, shared_dir):
    """A fresh MINARI_DATASETS_PATH for the module: datasets built in it are real files that vanish afterwards."""
    import os

    path = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    yield path
    if old is None:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    else:
        os.environ["MINARI_DATASETS_PATH"] = old
