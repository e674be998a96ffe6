from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_mcnn.functional import beta_schedule, clip_beta, mcnn_blend, squash

floats = st.floats(-50, 50, allow_nan=False, width=32)


@given(x=floats, beta=st.floats(0, 1))
def test_clip_beta_is_identity_inside_and_slope_beta_outside(x, beta):
    y = float(clip_beta(torch.tensor(x, dtype=torch.float64), beta))
    if abs(x) <= 1:
        assert y == pytest.approx(x)
    else:
        assert y == pytest.approx(math.copysign(1 + beta * (abs(x) - 1), x), abs=1e-9)


@given(x=floats, beta=st.floats(0, 1))
def test_clip_beta_matches_official_shifted_crazy_relu(x, beta):
    # official: 2 * crazy_relu(0.5 * (x + 1), beta) - 1 with crazy_relu = leaky_relu(beta) - (1-beta) relu(. - 1)
    t = torch.tensor(x, dtype=torch.float64)
    z = 0.5 * (t + 1)
    crazy = torch.nn.functional.leaky_relu(z, beta) - (1 - beta) * torch.relu(z - 1)
    assert float(clip_beta(t, beta)) == pytest.approx(float(2 * crazy - 1), abs=1e-9)


def test_beta_schedule_official_values():
    assert beta_schedule(0) == pytest.approx(0.99)
    assert beta_schedule(9) == pytest.approx(0.99)
    assert beta_schedule(10) == pytest.approx(0.99 * 0.9)
    assert beta_schedule(99) == pytest.approx(0.99 * 0.1)
    assert beta_schedule(100) == 0.0
    assert beta_schedule(10**6) == 0.0
    with pytest.raises(ValueError, match="step must be >= 0"):
        beta_schedule(-1)


@settings(max_examples=200, deadline=None)
@given(
    a_m=st.lists(st.floats(-1, 1, width=32), min_size=1, max_size=6),
    g_scale=st.floats(0, 20),
    d=st.floats(0, 5, width=32),
    lamda=st.sampled_from([0.3, 1.0, 10.0, 100.0]),
    lipschitz=st.floats(0.05, 1.0),
    seed=st.integers(0, 2**16),
)
def test_deviation_bound(a_m, g_scale, d, lamda, lipschitz, seed):
    """|a - a_m| <= 2 L (1 - exp(-lambda d)) elementwise in normalized units (beta = 0, L <= 1)."""
    a_m = torch.tensor(a_m, dtype=torch.float64) * lipschitz  # demonstrated actions within [-L, L]
    g = torch.randn(a_m.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * g_scale
    a, w = mcnn_blend(a_m, torch.tensor(d, dtype=torch.float64), g, lamda=lamda, lipschitz=lipschitz)
    bound = 2 * lipschitz * (1 - math.exp(-lamda * d))
    assert torch.all((a - a_m).abs() <= bound + 1e-9)
    assert float(w) == pytest.approx(math.exp(-lamda * d))
    assert torch.all(a.abs() <= lipschitz + 1e-9)


def test_blend_at_memory_and_far_away():
    a_m = torch.tensor([[0.25, -0.5]])
    g = torch.tensor([[3.0, 0.2]])
    a, w = mcnn_blend(a_m, torch.zeros(1), g)
    assert torch.equal(a, a_m) and float(w) == 1.0
    a, w = mcnn_blend(a_m, torch.full((1,), 100.0), g, lipschitz=1.0)
    assert torch.allclose(a, torch.tensor([[1.0, 0.2]])) and float(w) == 0.0


def test_blend_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match=r"network output has shape \(3, 2\) but memory_action has \(3, 4\)"):
        mcnn_blend(torch.zeros(3, 4), torch.zeros(3), torch.zeros(3, 2))
    with pytest.raises(ValueError, match=r"distance has shape \(2,\)"):
        mcnn_blend(torch.zeros(3, 4), torch.zeros(2), torch.zeros(3, 4))


def test_squash_kinds():
    x = torch.tensor([-3.0, 0.5, 3.0])
    assert torch.equal(squash(x, "hard"), torch.tensor([-1.0, 0.5, 1.0]))
    assert torch.allclose(squash(x, "tanh"), torch.tanh(x))
    assert torch.allclose(squash(x, "leaky", 0.5), torch.tensor([-2.0, 0.5, 2.0]))
    with pytest.raises(ValueError, match="Unknown squash 'relu'"):
        squash(x, "relu")
