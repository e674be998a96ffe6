"""Approximate indices follow a growing bank in place (``SearchIndex.update_rows``), with no rebuild."""

from __future__ import annotations

import pytest
import torch

from torchrl_mcnn.memories.bank import MemoryBank
from torchrl_mcnn.memories.search import IndexCache, TorchIVFIndex, exact_knn, faiss_available

BACKENDS = ["ivf", pytest.param("faiss", marks=pytest.mark.skipif(not faiss_available(), reason="faiss-cpu not installed"))]


def _bank(backend: str, n: int = 3000, d: int = 6, capacity: int = 4000) -> MemoryBank:
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(n, d, generator=g), torch.rand(n, 2, generator=g) * 2 - 1
    bank = MemoryBank.from_tensors(obs, act)
    bank.set_search_backend(backend, nprobe=64) if backend == "ivf" else bank.set_search_backend(backend)
    bank.set_capacity(capacity)
    return bank


@pytest.mark.parametrize("backend", BACKENDS)
def test_growth_updates_the_index_in_place_and_stays_exact(backend):
    bank = _bank(backend)
    g = torch.Generator().manual_seed(1)
    bank.lookup(torch.randn(8, 6, generator=g))  # builds the index
    index = bank._search_cache._entries[0][3]
    for _ in range(3):  # appends, then (FIFO) overwrites online rows once the bank is full
        new = torch.randn(400, 6, generator=g) * 0.3 + 4.0  # a region the offline memories do not cover
        slots = bank.add(new, torch.rand(400, 2, generator=g) * 2 - 1)
        queries = new[:50] + 0.001 * torch.randn(50, 6, generator=g)
        match = bank.lookup(queries)
        assert bank._search_cache._entries[0][3] is index, "the index was rebuilt instead of updated"
        _, search, _ = bank._search_tensors()
        expected = exact_knn(bank.normalize(queries), search, 1).squeeze(1)
        assert torch.equal(match.index, expected)  # the new memories are found at once
        assert torch.equal(match.index, slots[:50])
    assert bank.num_memories == 4000


def test_update_rows_equals_a_fresh_index_on_the_same_base():
    g = torch.Generator().manual_seed(2)
    base = torch.randn(2000, 5, generator=g)
    grown = torch.cat([base, torch.randn(300, 5, generator=g)])
    grown[:100] = torch.randn(100, 5, generator=g)
    rows = torch.cat([torch.arange(100), torch.arange(2000, 2300)])
    index = TorchIVFIndex(nprobe=1000)  # every cell probed: the search is exact whatever the cells
    index.build(base)
    assert index.update_rows(grown, rows)
    queries = torch.randn(64, 5, generator=g)
    assert torch.equal(index.search(queries, 3)[0], exact_knn(queries, grown, 3))


def test_update_rows_errors_name_what_is_wrong():
    index = TorchIVFIndex(nprobe=4)
    base = torch.randn(500, 3)
    index.build(base)
    with pytest.raises(ValueError, match=r"base must be \(M', 3\) with M' >= 500"):
        index.update_rows(torch.randn(400, 3), torch.arange(3))
    with pytest.raises(ValueError, match="rows must lie in"):
        index.update_rows(torch.randn(500, 3), torch.tensor([500]))
    with pytest.raises(ValueError, match="appended but are not all in `rows`"):
        index.update_rows(torch.randn(510, 3), torch.arange(505, 510))
    nan = base.clone()
    nan[7] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        index.update_rows(nan, torch.tensor([7]))


def test_cache_update_drops_what_it_cannot_update():
    cache = IndexCache("ivf", nprobe=4)
    base = torch.randn(800, 4)
    cache.index_for(base)
    assert not cache.update(torch.randn(800, 4), base, torch.arange(2))  # no entry for that tensor
    assert len(cache) == 1
    assert cache.update(base, base, torch.arange(2))
    assert cache.index_for(base) is cache._entries[0][3]
