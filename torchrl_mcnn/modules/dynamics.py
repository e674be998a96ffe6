"""A dynamics model fitted on demonstrations, for rollout-free closed-loop model selection.

:class:`DynamicsModel` predicts the next observation from the observation and the action,
``s' = s + d_loc + d_scale * f([z(s), a])``, with ``f`` a torchrl ``MLP`` (:func:`make_mlp`), ``z`` the
z-scoring of the training observations and ``d_loc``/``d_scale`` those of the state changes. Predicting the
change (not the state) keeps a model that has learned nothing at "the average change", not at "the average
state". :func:`fit_dynamics_model` fits it on the consecutive pairs of each episode, and
:func:`one_step_error` says how well it predicts the change on other episodes: the mean squared error of the
z-scored change, so 1.0 is no better than always predicting the mean change and 0.0 is exact.
:func:`torchrl_mcnn.selection.closed_loop_errors` runs candidate policies in it.

TorchRL's model-based envs (``ModelBasedEnvBase``) wrap a world model as an env; this model is used without
one because the selection steps every candidate of a grid at once, sharing one memory search per step, which an
env's per-policy rollout would not.

Examples:
    >>> import torch
    >>> from torchrl_mcnn.modules.dynamics import fit_dynamics_model, one_step_error
    >>> g = torch.Generator().manual_seed(0)
    >>> act = torch.rand(400, 2, generator=g) * 2 - 1
    >>> episodes = torch.arange(400) // 100                      # 4 episodes of 100 steps
    >>> obs = torch.zeros(400, 2)
    >>> for t in range(1, 400):                                  # s' = s + 0.1 a, restarted at 0 per episode
    ...     obs[t] = 0 if episodes[t] != episodes[t - 1] else obs[t - 1] + 0.1 * act[t - 1]
    >>> model = fit_dynamics_model(obs[:300], act[:300], episodes[:300], steps=500, seed=0)
    >>> one_step_error(model, obs[300:], act[300:], episodes[300:]) < 0.05   # held-out episode
    True
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from torchrl_mcnn.modules.mlp import make_mlp

__all__ = ["DynamicsModel", "consecutive_pairs", "fit_dynamics_model", "one_step_error"]


def _check(observations: torch.Tensor, actions: torch.Tensor, episodes: torch.Tensor, where: str) -> None:
    if observations.ndim != 2 or actions.ndim != 2 or episodes.ndim != 1:
        raise ValueError(
            f"{where}: expected observations (N, D), actions (N, A) and episodes (N,), got shapes "
            f"{tuple(observations.shape)}, {tuple(actions.shape)} and {tuple(episodes.shape)}."
        )
    if not observations.shape[0] == actions.shape[0] == episodes.shape[0]:
        raise ValueError(
            f"{where}: observations, actions and episodes must have the same number of rows, got "
            f"{observations.shape[0]}, {actions.shape[0]} and {episodes.shape[0]}."
        )
    if episodes.numel():
        starts = torch.ones_like(episodes, dtype=torch.bool)
        starts[1:] = episodes[1:] != episodes[:-1]
        if int(starts.sum()) != int(torch.unique(episodes).numel()):
            raise ValueError(
                f"{where}: the rows of each episode must be contiguous and in time order (an episode id appears in "
                "more than one run of rows); sort the data by episode first."
            )


def consecutive_pairs(
    observations: torch.Tensor, actions: torch.Tensor, episodes: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(s_t, a_t, s_{t+1})`` for every row whose next row belongs to the same episode.

    Rows must hold each episode's steps contiguously and in time order (as the library's datasets do).

    Raises:
        ValueError: on mismatched shapes, or an episode whose rows are not contiguous.
    """
    _check(observations, actions, episodes, "consecutive_pairs")
    same = episodes[1:] == episodes[:-1]
    return observations[:-1][same], actions[:-1][same], observations[1:][same]


class DynamicsModel(nn.Module):
    """``s' = s + d_loc + d_scale * f([(s - s_loc) / s_scale, a])``: the next observation from the observation and action.

    Args:
        observations: ``(N, D)`` the states its z-scoring is fitted on.
        actions: ``(N, A)`` the actions (used as given: the library's are already in ``[-1, 1]``).
        next_observations: ``(N, D)`` the states that followed.
        num_cells: the hidden layers of ``f``.
        eps: the floor of every scale (a constant coordinate keeps a finite z-score).
    """

    def __init__(
        self,
        observations: torch.Tensor,
        actions: torch.Tensor,
        next_observations: torch.Tensor,
        num_cells: Sequence[int] = (256, 256),
        eps: float = 1e-3,
    ):
        super().__init__()
        if observations.shape[0] < 2:
            raise ValueError(
                f"DynamicsModel needs at least 2 transitions to fit its scales, got {observations.shape[0]}."
            )
        delta = next_observations - observations
        self.register_buffer("s_loc", observations.mean(0))
        self.register_buffer("s_scale", observations.std(0).clamp_min(eps))
        self.register_buffer("d_loc", delta.mean(0))
        self.register_buffer("d_scale", delta.std(0).clamp_min(eps * 1e-3))
        self.net = make_mlp(observations.shape[1] + actions.shape[1], observations.shape[1], num_cells)

    def normalized_change(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``f``: the predicted state change in z-scored units."""
        return self.net(torch.cat([(observation - self.s_loc) / self.s_scale, action.to(observation.dtype)], -1))

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return observation + self.d_loc + self.d_scale * self.normalized_change(observation, action)


def fit_dynamics_model(
    observations: torch.Tensor,
    actions: torch.Tensor,
    episodes: torch.Tensor,
    *,
    steps: int = 5000,
    batch_size: int = 256,
    lr: float = 1e-3,
    num_cells: Sequence[int] = (256, 256),
    seed: int = 0,
) -> DynamicsModel:
    """Fits a :class:`DynamicsModel` on the consecutive pairs of each episode (Adam, mean squared z-scored change).

    Args:
        observations: ``(N, D)``; ``actions``: ``(N, A)``; ``episodes``: ``(N,)`` episode ids, rows contiguous
            per episode and in time order.
        steps: gradient steps. batch_size: pairs per step. lr: Adam's learning rate. num_cells: hidden layers.
        seed: the initialisation and the batches.

    Returns:
        The model, in ``eval()`` mode.

    Raises:
        ValueError: with fewer than 2 consecutive pairs, ``steps < 1`` or ``batch_size < 1``.
    """
    if steps < 1 or batch_size < 1:
        raise ValueError(f"fit_dynamics_model: steps and batch_size must be >= 1, got {steps} and {batch_size}.")
    s, a, s2 = consecutive_pairs(observations, actions, episodes)
    if s.shape[0] < 2:
        raise ValueError(
            f"fit_dynamics_model: the data hold {s.shape[0]} consecutive pair(s) within episodes; at least 2 are "
            "needed (episodes of one step have no next state)."
        )
    g = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = DynamicsModel(s, a, s2, num_cells=num_cells)
    target = ((s2 - s) - model.d_loc) / model.d_scale
    optim = torch.optim.Adam(model.net.parameters(), lr=lr)
    model.train()
    for _ in range(int(steps)):
        i = torch.randint(s.shape[0], (batch_size,), generator=g)
        loss = (model.normalized_change(s[i], a[i]) - target[i]).pow(2).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
    return model.eval()


def one_step_error(
    model: DynamicsModel, observations: torch.Tensor, actions: torch.Tensor, episodes: torch.Tensor
) -> float:
    """The model's mean squared error of the z-scored state change on these episodes' consecutive pairs.

    1.0 is no better than predicting the training data's mean change everywhere; 0.0 is exact.

    Raises:
        ValueError: as :func:`consecutive_pairs`, or when the episodes hold no consecutive pair.
    """
    s, a, s2 = consecutive_pairs(observations, actions, episodes)
    if s.shape[0] == 0:
        raise ValueError("one_step_error: the episodes hold no consecutive pair (every episode has one step).")
    with torch.no_grad():
        return float(((model(s, a) - s2) / model.d_scale).pow(2).mean())
