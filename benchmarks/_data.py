"""Synthetic trajectory-like observation sets for the benchmarks (smooth curves plus noise)."""

from __future__ import annotations

import math

import torch


def trajectory_dataset(
    n: int, dim: int = 45, action_dim: int = 6, episode_len: int = 1000, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` observations from smooth random trajectories, like a robot dataset's states.

    Each episode is a sum of 3 random sinusoids per dimension (random frequencies, phases and
    amplitudes, a per-episode offset) plus small Gaussian noise; actions are a smooth function
    of the observation. Returns ``(observations (n, dim), actions (n, action_dim))`` in float32.
    """
    g = torch.Generator().manual_seed(seed)
    n_ep = math.ceil(n / episode_len)
    t = torch.linspace(0.0, 1.0, episode_len).view(1, episode_len, 1, 1)
    out = torch.empty(n_ep * episode_len, dim)
    per = max(1, 64 // max(1, episode_len // 1000))
    for s in range(0, n_ep, per):
        e = min(n_ep, s + per)
        b = e - s
        freq = torch.rand(b, 1, dim, 3, generator=g) * 6.0 + 0.5
        phase = torch.rand(b, 1, dim, 3, generator=g) * 2 * math.pi
        amp = torch.rand(b, 1, dim, 3, generator=g)
        offset = torch.randn(b, 1, dim, generator=g) * 0.5
        x = (amp * torch.sin(2 * math.pi * freq * t + phase)).sum(-1) + offset
        x += 0.02 * torch.randn(x.shape, generator=g)
        out[s * episode_len : e * episode_len] = x.reshape(-1, dim)
    obs = out[:n].contiguous()
    w = torch.randn(dim, action_dim, generator=g) / math.sqrt(dim)
    act = torch.tanh(obs @ w)
    return obs, act
