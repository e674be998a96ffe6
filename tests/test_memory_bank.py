from __future__ import annotations

import pytest
import torch

from torchrl_mcnn.memories.bank import MemoryBank, nearest_neighbors


def _bank(m=64, d=5, a=3, seed=0, **kw):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(m, d, generator=g) * torch.linspace(0.1, 10, d)
    act = torch.rand(m, a, generator=g) * 2 - 1
    return MemoryBank.from_tensors(obs, act, **kw), obs, act


def _brute(bank, q):
    qn = bank.normalize(q)
    mn = bank.normalize(bank.observations)
    d = torch.cdist(qn.reshape(-1, qn.shape[-1]).double(), mn.double())
    return d.argmin(1), d.min(1).values


@pytest.mark.parametrize("batch", [(), (1,), (7,), (3, 4), (2, 1, 5)])
def test_lookup_is_exact_over_any_batch_shape(batch):
    bank, obs, act = _bank()
    q = torch.randn(*batch, 5) * 3
    match = bank.lookup(q)
    idx, dist = _brute(bank, q)
    assert match.index.shape == batch and match.distance.shape == batch
    assert match.observation.shape == (*batch, 5) and match.action.shape == (*batch, 3)
    assert torch.equal(match.index.reshape(-1), idx)
    assert torch.allclose(match.distance.reshape(-1).double(), dist, atol=1e-4)
    assert torch.equal(match.action.reshape(-1, 3), act[idx])
    assert torch.equal(match.observation.reshape(-1, 5), obs[idx])


def test_lookup_at_memories_has_zero_distance():
    bank, obs, act = _bank(m=500)
    match = bank.lookup(obs)
    assert torch.equal(match.index, torch.arange(500))
    assert torch.all(match.distance == 0)


def test_nearest_neighbors_k_sorted_and_exact():
    g = torch.Generator().manual_seed(1)
    base, q = torch.randn(300, 8, generator=g), torch.randn(40, 8, generator=g)
    idx, dist = nearest_neighbors(q, base, k=5)
    ref = torch.cdist(q, base).topk(5, largest=False)
    assert torch.equal(idx, ref.indices)
    assert torch.allclose(dist, ref.values, atol=1e-5)
    assert torch.all(dist[:, 1:] >= dist[:, :-1])


def test_raw_distance_space_picks_on_raw_observations_but_weights_by_normalized_distance():
    obs = torch.tensor([[0.0, 0.0], [3.0, 1.0]])
    act = torch.tensor([[-1.0], [1.0]])
    loc, scale = torch.zeros(2), torch.tensor([10.0, 0.1])
    q = torch.tensor([[2.9, 0.0]])
    norm = MemoryBank.from_tensors(obs, act, loc=loc, scale=scale, distance_space="normalized")
    raw = MemoryBank.from_tensors(obs, act, loc=loc, scale=scale, distance_space="raw")
    m_norm, m_raw = norm.lookup(q), raw.lookup(q)
    # z-scored: q=(0.29, 0), memories (0, 0) and (0.3, 10): the first is nearest
    assert int(m_norm.index) == 0 and float(m_norm.distance) == pytest.approx(0.29, abs=1e-5)
    # raw: |q - m| = 2.9 and 1.005: the second is nearest, its z-scored distance is ~10
    assert int(m_raw.index) == 1 and float(m_raw.distance) == pytest.approx(10.0, abs=1e-3)


def test_bank_follows_dtype_and_device_and_state_dict_round_trip():
    bank, obs, act = _bank()
    q = torch.randn(10, 5)
    before = bank.lookup(q)
    bank64 = bank.double()
    assert bank64.observations.dtype == torch.float64 and bank64.indices.dtype == torch.long
    m64 = bank64.lookup(q.double())
    assert torch.equal(m64.index, before.index)
    empty = MemoryBank()
    empty.load_state_dict(bank.float().state_dict())
    after = empty.lookup(q)
    assert torch.equal(after.index, before.index) and torch.equal(after.distance, before.distance)
    assert empty.num_memories == 64 and empty.obs_dim == 5 and empty.action_dim == 3


def test_set_memories_is_seen_by_lookup():
    bank, obs, act = _bank()
    bank.set_memories(obs[:10] + 100, act[:10])
    assert bank.num_memories == 10
    assert torch.equal(bank.lookup(obs[:10] + 100).index, torch.arange(10))


# ------------------------------------------------------------------ errors
def test_error_empty_bank():
    with pytest.raises(RuntimeError, match="MemoryBank is empty: build it first"):
        MemoryBank(obs_dim=3, action_dim=2).lookup(torch.zeros(1, 3))


def test_error_wrong_last_dimension():
    bank, _, _ = _bank()
    with pytest.raises(ValueError, match=r"'observation' has shape \(4, 6\) .* size 5: expected shape \(\*batch, 5\)"):
        bank.lookup(torch.zeros(4, 6))
    with pytest.raises(ValueError, match=r"has shape \(\)"):
        bank.lookup(torch.tensor(1.0))


def test_error_nan_and_inf():
    bank, _, _ = _bank()
    q = torch.zeros(3, 5)
    q[1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"'observation' contains NaN or inf \(first at index \[1, 2\]\)"):
        bank.lookup(q)
    q[1, 2] = float("inf")
    with pytest.raises(ValueError, match="NaN or inf"):
        bank.lookup(q)


def test_error_dtype_mismatch():
    bank, _, _ = _bank()
    with pytest.raises(ValueError, match=r"dtype torch.float64 but the memory bank is torch.float32"):
        bank.lookup(torch.zeros(2, 5, dtype=torch.float64))


def test_error_device_mismatch():
    bank, _, _ = _bank()
    q = torch.zeros(2, 5, device="meta")
    with pytest.raises(ValueError, match=r"is on meta but the memory bank is on cpu"):
        bank.lookup(q)


def test_error_bad_memories():
    with pytest.raises(ValueError, match="0 memories"):
        MemoryBank.from_tensors(torch.zeros(0, 3), torch.zeros(0, 2))
    with pytest.raises(ValueError, match="5 observations but 4 actions"):
        MemoryBank.from_tensors(torch.zeros(5, 3), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="actions contain NaN"):
        MemoryBank.from_tensors(torch.zeros(2, 3), torch.tensor([[0.0], [float("nan")]]))
    with pytest.raises(ValueError, match="distance_space must be"):
        MemoryBank(distance_space="cosine")
    bank, _, _ = _bank()
    with pytest.raises(ValueError, match=r"knn: k must be in \[1, 64\]"):
        bank.knn(torch.zeros(1, 5), 65)
