"""Flattening of dict observations (PointMaze and other goal-conditioned envs).

The documented order: **the dict's keys sorted by name**, each value flattened (C order) and
concatenated. For PointMaze that is ``achieved_goal (2), desired_goal (2), observation (4)``:
8 numbers. The dataset loader and the evaluation env transform both use :func:`flatten_obs_dict`
and :func:`obs_key_order`, so training and evaluation see the same layout.

Examples:
    >>> import numpy as np
    >>> from torchrl_mcnn.data.flatten import flatten_obs_dict
    >>> obs = {"observation": np.arange(4.0), "desired_goal": np.array([8.0, 9.0]), "achieved_goal": np.array([6.0, 7.0])}
    >>> flatten_obs_dict(obs).tolist()
    [6.0, 7.0, 8.0, 9.0, 0.0, 1.0, 2.0, 3.0]
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

__all__ = ["obs_key_order", "flatten_obs_dict"]


def obs_key_order(keys: Iterable[str]) -> list[str]:
    """The order in which dict-observation entries are concatenated: sorted by name."""
    return sorted(keys)


def flatten_obs_dict(obs: Mapping[str, np.ndarray] | np.ndarray, batch_dims: int = 0) -> np.ndarray:
    """Concatenates a (possibly nested) dict observation in :func:`obs_key_order`.

    Args:
        obs: a dict of arrays (nested dicts are flattened recursively, same rule), or an array
            (returned unchanged).
        batch_dims: leading dimensions to keep (1 for an episode's ``(T, ...)`` arrays).

    Raises:
        ValueError: if the entries disagree on their leading (batch) shape.
    """
    if not isinstance(obs, Mapping):
        return np.asarray(obs)
    parts = []
    lead = None
    for key in obs_key_order(obs.keys()):
        value = flatten_obs_dict(obs[key], batch_dims)
        shape = value.shape[:batch_dims]
        if lead is None:
            lead = shape
        elif shape != lead:
            raise ValueError(
                f"flatten_obs_dict: entry {key!r} has leading shape {shape}, others have {lead}."
            )
        parts.append(value.reshape(*shape, -1))
    return np.concatenate(parts, axis=-1)
