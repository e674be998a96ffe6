"""Search backends (torchrl_mcnn.memories.search): exactness, recall against the exact search, errors, caching."""

from __future__ import annotations

import copy
import doctest
import pickle
import sys

import pytest
import torch

from torchrl_mcnn.memories import search
from torchrl_mcnn.memories.bank import nearest_neighbors
from torchrl_mcnn.memories.search import (
    AUTO_EXACT_MAX_POINTS,
    ExactIndex,
    FaissIndex,
    IndexCache,
    TorchIVFIndex,
    exact_knn,
    exact_nearest,
    faiss_available,
    make_index,
    recall_at_1,
)

needs_faiss = pytest.mark.skipif(not faiss_available(), reason="faiss not installed (pip install faiss-cpu)")
APPROX = [pytest.param("faiss", marks=needs_faiss), "ivf"]


def _z(x: torch.Tensor) -> torch.Tensor:
    return (x - x.mean(0)) / x.std(0, unbiased=False).clamp_min(1e-3)


@pytest.fixture(scope="module")
def door_split(door_pairs):
    """The 6729 z-scored human door observations: 10% as memories, the other 90% as queries."""
    z = _z(door_pairs[0])
    perm = torch.randperm(z.shape[0], generator=torch.Generator().manual_seed(0))
    m = z.shape[0] // 10
    return z, z[perm[:m]].contiguous(), z[perm[m:]].contiguous()


def _brute(q: torch.Tensor, base: torch.Tensor, k: int):
    """Brute force in float64 with direct differences (no |a|^2 - 2ab + |b|^2 expansion)."""
    d = torch.cdist(q.double(), base.double(), compute_mode="donot_use_mm_for_euclid_dist")
    dist, idx = d.topk(k, dim=1, largest=False, sorted=True)
    return idx, dist.to(q.dtype)


# ------------------------------------------------------------------------------------------ exact
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("k", [1, 5])
def test_exact_index_matches_brute_force_cdist(dtype, k):
    g = torch.Generator().manual_seed(0)
    base = torch.randn(3000, 12, generator=g, dtype=dtype)
    q = torch.randn(700, 12, generator=g, dtype=dtype)
    index = ExactIndex()
    index.build(base)
    idx, dist = index.search(q, k)
    ref_idx, ref_dist = _brute(q, base, k)
    assert idx.dtype == torch.long and dist.dtype == dtype
    assert torch.equal(idx, ref_idx)
    torch.testing.assert_close(dist, ref_dist, rtol=1e-5, atol=1e-5)
    # distances are recomputed on the returned rows: exact, and 0 on a base point
    torch.testing.assert_close(dist, (q.unsqueeze(1) - base[idx]).norm(dim=-1), rtol=0, atol=0)
    _, d0 = index.search(base[:4], 1)
    assert torch.equal(d0, torch.zeros(4, 1, dtype=dtype))


@pytest.fixture(scope="module")
def exact_case():
    g = torch.Generator().manual_seed(1)
    base, q = torch.randn(10_000, 45, generator=g), torch.randn(1024, 45, generator=g)
    sq = (base * base).sum(-1)
    ref = nearest_neighbors(q, base, 1, sq)[0].squeeze(1)
    assert torch.equal(ref, _brute(q, base, 1)[0].squeeze(1))
    return base, q, sq, ref


@pytest.mark.parametrize(
    ("opts", "n"),
    [({}, n) for n in (1, 2, 333, 1024)]
    + [
        ({"tile_elements": 1 << 18, "block_rows": 256, "group": 128}, 333),  # 2 row x 10 column tiles
        ({"tile_elements": 1 << 22, "block_rows": 419, "group": 64}, 1024),  # one column tile, ragged rows
        ({"tile_elements": 1 << 14, "block_rows": 7, "group": 100}, 20),  # ragged groups and tiles
        ({"tile_elements": 1 << 20, "block_rows": 64, "group": 10_001}, 100),  # a group wider than the tile
    ],
)
def test_exact_nearest_gives_nearest_neighbors_indices(opts, n, exact_case):
    base, q, sq, ref = exact_case
    assert torch.equal(exact_nearest(q[:n], base, sq, **opts), ref[:n])
    assert torch.equal(exact_nearest(q[:n], base, **opts), ref[:n])


def test_exact_nearest_one_element_tiles():
    g = torch.Generator().manual_seed(12)
    base, q = torch.randn(40, 3, generator=g), torch.randn(9, 3, generator=g)
    ref = nearest_neighbors(q, base, 1)[0].squeeze(1)
    assert torch.equal(exact_nearest(q, base, tile_elements=1, block_rows=1, group=1), ref)
    assert torch.equal(exact_knn(q, base, 3, tile_elements=1, block_rows=1), nearest_neighbors(q, base, 3)[0])


def test_exact_nearest_ties_resolve_to_the_first_index():
    """Duplicated base rows (as in demos with repeated states): the first one, as Tensor.min does."""
    g = torch.Generator().manual_seed(11)
    base = torch.randn(3000, 5, generator=g)
    base[2500:] = base[:500]  # rows 2500+ duplicate rows 0..499
    base[1000:1100] = base[900:1000]
    q = torch.cat([base[:500] + 1e-4 * torch.randn(500, 5, generator=g), base[900:1000]])
    sq = (base * base).sum(-1)
    ref = nearest_neighbors(q, base, 1, sq)[0].squeeze(1)
    assert torch.equal(exact_nearest(q, base, sq), ref)
    small = {"tile_elements": 1 << 12, "block_rows": 64, "group": 32}
    assert torch.equal(exact_nearest(q[::6], base, sq, **small), ref[::6])
    assert int((ref >= 2500).sum()) == 0 and int(((ref >= 1000) & (ref < 1100)).sum()) == 0


def test_exact_nearest_empty_base_raises():
    with pytest.raises(ValueError, match="empty"):
        exact_nearest(torch.zeros(2, 3), torch.zeros(0, 3))


def test_exact_index_on_door_data_matches_cdist(door_split):
    _, base, q = door_split
    index = make_index("exact")
    index.build(base)
    idx, dist = index.search(q, 1)
    ref_idx, ref_dist = _brute(q, base, 1)
    # demos can hold repeated states: compare distances (ties), and indices where no tie
    torch.testing.assert_close(dist, ref_dist, rtol=1e-5, atol=1e-5)
    assert float((idx == ref_idx).float().mean()) > 0.999


# ------------------------------------------------------------------------------------------ recall
@pytest.mark.parametrize("backend", APPROX)
def test_recall_on_door_memories(backend, door_split):
    """10% of the door observations as memories, the other 90% as queries: recall >= 0.99."""
    _, base, q = door_split
    index = make_index(backend)
    index.build(base)
    assert index.tuned_recall >= 0.99
    idx, dist = index.search(q, 1)
    exact_idx, exact_dist = nearest_neighbors(q, base, 1)
    r = recall_at_1(dist, exact_dist)
    assert r >= 0.99, f"{backend}: recall {r:.4f} with effort {index.effort}"
    # the rows an approximate index returns are real rows at their exact distance
    torch.testing.assert_close(dist[:, 0], (q - base[idx[:, 0]]).norm(dim=-1), rtol=0, atol=0)
    # and it is never closer than the exact nearest
    assert bool((dist >= exact_dist - 1e-5).all())


@pytest.mark.parametrize("backend", APPROX)
def test_recall_on_all_door_points_k5(backend, door_split):
    z, _, _ = door_split
    g = torch.Generator().manual_seed(2)
    q = z[torch.randperm(z.shape[0], generator=g)[:1000]] + 0.05 * torch.randn(1000, z.shape[1], generator=g)
    index = make_index(backend)
    index.build(z)
    idx, dist = index.search(q, 5)
    _, exact_dist = nearest_neighbors(q, z, 5)
    assert recall_at_1(dist, exact_dist) >= 0.99
    assert bool((dist[:, 1:] >= dist[:, :-1]).all()), "sorted by distance"
    # recall of the 5 neighbours as a set (by distance: the 5th exact distance bounds them)
    within = (dist <= exact_dist[:, -1:] * (1 + 1e-5) + 1e-6).float().mean()
    assert float(within) >= 0.97


@pytest.mark.parametrize("backend", APPROX)
def test_recall_at_scale_100k(backend):
    """A synthetic 100k x 8 Gaussian base (the scale test): leave-one-out tuning carries to new queries."""
    g = torch.Generator().manual_seed(3)
    base, q = torch.randn(100_000, 8, generator=g), torch.randn(2000, 8, generator=g)
    # the torch IVF with builders' own default of ~2 sqrt(M) cells: its k-means is 4x cheaper
    index = make_index(backend, **({"nlist": 632} if backend == "ivf" else {}))
    index.build(base)
    _, dist = index.search(q, 1)
    _, exact_dist = nearest_neighbors(q, base, 1)
    assert recall_at_1(dist, exact_dist) >= 0.98
    assert index.effort < index._efforts()[-1] / 4, "tuning should not probe most of the index"


@pytest.mark.parametrize("backend", APPROX)
def test_tune_on_given_queries_reaches_target(backend, door_split):
    _, base, q = door_split
    index = make_index(backend, nprobe=1)
    index.build(base)
    assert index.effort == 1
    reached = index.tune(q[:1000], target_recall=0.995)
    assert reached >= 0.995
    _, dist = index.search(q[:1000], 1)
    assert recall_at_1(dist, nearest_neighbors(q[:1000], base, 1)[1]) == pytest.approx(reached)


@pytest.mark.parametrize("backend", APPROX)
def test_calibration_queries_tune_at_build(backend, door_split):
    """Dense trajectories: leave-one-out finds each point's temporal neighbour; held-out queries need more."""
    z, _, _ = door_split
    base, held = z[:5000], z[5000:]  # the first demos' every step; the last demos as queries
    loo = make_index(backend)
    loo.build(base)
    cal = make_index(backend, calibration_queries=held[::2], calibration_size=2000)
    cal.build(base)
    assert cal.effort >= loo.effort and cal.tuned_recall >= 0.99
    exact_d = nearest_neighbors(held[1::2], base, 1)[1]
    assert recall_at_1(cal.search(held[1::2], 1)[1], exact_d) >= 0.98


@pytest.mark.parametrize("backend", APPROX)
def test_warmup_answers_the_first_queries_exactly_then_tunes_on_them(backend, door_split):
    """The first demos' every step as the base, the last demos' states as the real queries (a rollout's states
    are not memories): leave-one-out tunes on the base's own temporal neighbours, the warm-up on the queries."""
    z, _, _ = door_split
    base, held = z[:5000], z[5000:]
    loo = make_index(backend)
    loo.build(base)
    warm = make_index(backend, warmup_queries=600, target_recall=0.995)
    warm.build(base)
    assert warm.warming_up and warm.tuned_recall is None  # no build-time tuning
    first, rest = held[:600], held[600:]
    exact_idx, exact_d = nearest_neighbors(first, base, 1)
    for chunk in first.split(250):  # queries arrive in batches; the one that completes the warm-up included
        assert warm.warming_up
        idx, _ = warm.search(chunk, 1)
        assert torch.equal(idx, nearest_neighbors(chunk, base, 1)[0])  # answered by the exact search
    assert not warm.warming_up
    assert warm.tuned_recall >= 0.995 and warm.effort > loo.effort
    exact_rest = nearest_neighbors(rest, base, 1)[1]
    assert recall_at_1(warm.search(rest, 1)[1], exact_rest) > recall_at_1(loo.search(rest, 1)[1], exact_rest)
    assert recall_at_1(warm.search(rest, 1)[1], exact_rest) >= 0.97
    warm.build(base)  # a rebuild warms up again
    assert warm.warming_up


@pytest.mark.parametrize("backend", APPROX)
def test_warmup_keeps_a_given_effort(backend, door_split):
    _, base, q = door_split
    index = make_index(backend, nprobe=2, warmup_queries=10)
    index.build(base)
    assert not index.warming_up and index.effort == 2
    index.search(q[:20], 1)
    assert index.effort == 2


@pytest.mark.parametrize("bad", [-1, 1.5, True, "10"])
def test_warmup_queries_must_be_a_non_negative_int(bad):
    with pytest.raises(ValueError, match=r"warmup_queries must be an int >= 0"):
        TorchIVFIndex(warmup_queries=bad)


def test_bank_searching_with_options_keeps_one_index_per_setting():
    from torchrl_mcnn.memories.bank import MemoryBank

    g = torch.Generator().manual_seed(0)
    obs = torch.randn(4000, 6, generator=g)
    bank = MemoryBank.from_tensors(obs, torch.rand(4000, 2, generator=g))
    queries = obs[:40] + 0.3 * torch.randn(40, 6, generator=g)
    with bank.searching_with("ivf", warmup_queries=40, target_recall=0.999):
        index = bank._search_cache.index_for(bank._search_tensors()[1])
        assert index.warming_up
        inside = bank.lookup(queries).index
        assert not index.warming_up
    assert torch.equal(inside, bank.lookup(queries).index)  # the warm-up queries were answered exactly
    with bank.searching_with("ivf", warmup_queries=40, target_recall=0.999):  # the same setting: the same index
        assert bank._search_cache.index_for(bank._search_tensors()[1]) is index
    with bank.searching_with("ivf"):  # another setting: another index
        assert bank._search_cache.index_for(bank._search_tensors()[1]) is not index
    with pytest.raises(ValueError, match="warmup_queries must be an int >= 0"):
        with bank.searching_with("ivf", warmup_queries=-3):
            pass
    assert bank.search_backend == "exact"


@needs_faiss
def test_faiss_hnsw_recall(door_split):
    _, base, q = door_split
    index = FaissIndex("hnsw", hnsw_m=16)
    index.build(base)
    _, dist = index.search(q, 1)
    assert recall_at_1(dist, nearest_neighbors(q, base, 1)[1]) >= 0.99


@pytest.mark.parametrize("backend", APPROX)
def test_too_few_candidates_fall_back_to_exact(backend):
    """With one cell probed and k = M, the cells hold fewer than k rows: those queries are answered exactly."""
    g = torch.Generator().manual_seed(4)
    base, q = torch.randn(400, 3, generator=g), torch.randn(20, 3, generator=g)
    index = make_index(backend, nlist=10, nprobe=1)
    index.build(base)
    idx, dist = index.search(q, 400)
    ref_idx, ref_dist = _brute(q, base, 400)
    torch.testing.assert_close(dist, ref_dist, rtol=1e-5, atol=1e-5)
    assert torch.equal(idx.sort(1).values, torch.arange(400).expand(20, 400))


@needs_faiss
def test_faiss_float64_base_keeps_its_dtype():
    g = torch.Generator().manual_seed(5)
    base = torch.randn(5000, 6, generator=g, dtype=torch.float64)
    q = torch.randn(300, 6, generator=g, dtype=torch.float64)
    index = FaissIndex(nprobe=64)
    index.build(base)
    idx, dist = index.search(q, 2)
    assert dist.dtype == torch.float64 and idx.dtype == torch.long
    torch.testing.assert_close(dist, (q.unsqueeze(1) - base[idx]).norm(dim=-1), rtol=0, atol=0)
    assert recall_at_1(dist, nearest_neighbors(q, base, 1)[1]) >= 0.99


@needs_faiss
def test_faiss_index_pickles():
    g = torch.Generator().manual_seed(6)
    base, q = torch.randn(3000, 5, generator=g), torch.randn(100, 5, generator=g)
    index = FaissIndex()
    index.build(base)
    clone = pickle.loads(pickle.dumps(index))
    assert clone.effort == index.effort
    assert torch.equal(clone.search(q, 3)[0], index.search(q, 3)[0])


# ------------------------------------------------------------------------------------------ errors
def test_unknown_backend_is_a_clear_error():
    with pytest.raises(ValueError, match=r"unknown search backend 'annoy'.*'exact', 'faiss', 'ivf', 'auto'"):
        make_index("annoy")
    with pytest.raises(ValueError, match="unknown search backend"):
        IndexCache("flat")


def test_auto_needs_num_points_and_picks_by_size():
    with pytest.raises(ValueError, match="num_points"):
        make_index("auto")
    assert isinstance(make_index("auto", num_points=AUTO_EXACT_MAX_POINTS - 1, nprobe=3), ExactIndex)
    big = make_index("auto", num_points=AUTO_EXACT_MAX_POINTS)
    assert isinstance(big, FaissIndex if faiss_available() else ExactIndex)


@pytest.fixture
def no_faiss(monkeypatch):
    """Makes `import faiss` fail, as on a machine without faiss-cpu."""
    monkeypatch.setitem(sys.modules, "faiss", None)


def test_faiss_missing_names_the_package(no_faiss):
    assert not faiss_available()
    for make in (lambda: FaissIndex(), lambda: make_index("faiss"), lambda: IndexCache("faiss")):
        with pytest.raises(ImportError, match=r"pip install faiss-cpu.*torchrl-mcnn\[fast\]"):
            make()
    # "auto" falls back to the exact search at any size
    assert isinstance(make_index("auto", num_points=10**7), ExactIndex)
    base = torch.randn(AUTO_EXACT_MAX_POINTS, 2)
    cache = IndexCache("auto")
    idx, _ = cache.search(base[:3], base)
    assert idx.squeeze(1).tolist() == [0, 1, 2] and len(cache) == 0


@pytest.mark.parametrize("backend", ["exact", *APPROX])
def test_k_larger_than_m_and_bad_k(backend):
    index = make_index(backend) if backend == "exact" else make_index(backend, nprobe=1)
    index.build(torch.randn(50, 3))
    with pytest.raises(ValueError, match=r"k=51 is larger than the number of indexed points \(50\)"):
        index.search(torch.randn(4, 3), 51)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="k must be a positive int"):
            index.search(torch.randn(4, 3), bad)
    idx, dist = index.search(torch.randn(4, 3), 50)  # k = M is fine
    assert idx.shape == dist.shape == (4, 50)
    assert torch.equal(idx.sort(1).values, torch.arange(50).expand(4, 50))


def test_k_larger_than_m_in_the_cache():
    with pytest.raises(ValueError, match=r"k must be an int in \[1, 3\].*got 4"):
        IndexCache("exact").search(torch.randn(2, 3), torch.randn(3, 3), k=4)
    with pytest.raises(ValueError, match="k=4 is larger than the number of base points"):
        search.exact_knn(torch.randn(2, 3), torch.randn(3, 3), 4)


@pytest.mark.parametrize("k", [2, 7, 64])
@pytest.mark.parametrize(("opts", "n"), [({}, 200), ({"tile_elements": 1 << 16, "block_rows": 64}, 100)])
def test_exact_knn_matches_nearest_neighbors(k, opts, n, exact_case):
    base, q, sq, _ = exact_case
    q = q[:n]
    ref = nearest_neighbors(q, base, k, sq)[0]
    got = exact_knn(q, base, k, sq, **opts)
    # same neighbour sets; ordered by score (ties aside, which random data has none of)
    assert torch.equal(got.sort(1).values, ref.sort(1).values)
    assert torch.equal(search._finish(q, base, got)[0], ref)


@pytest.mark.parametrize("backend", ["exact", *APPROX])
def test_bad_inputs(backend):
    index = make_index(backend) if backend == "exact" else make_index(backend, nprobe=1)
    with pytest.raises(RuntimeError, match="not built"):
        index.search(torch.randn(2, 3), 1)
    with pytest.raises(ValueError, match="empty"):
        index.build(torch.zeros(0, 3))
    with pytest.raises(ValueError, match="2-D"):
        index.build(torch.zeros(5))
    with pytest.raises(ValueError, match="floating"):
        index.build(torch.zeros(5, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="NaN"):
        index.build(torch.tensor([[0.0, float("nan")]]))
    with pytest.raises(TypeError, match="torch.Tensor"):
        index.build([[0.0, 1.0]])
    index.build(torch.randn(30, 3))
    with pytest.raises(ValueError, match=r"shape \(N, 3\), got \(2, 4\)"):
        index.search(torch.randn(2, 4), 1)
    with pytest.raises(ValueError, match=r"shape \(N, 3\), got \(3,\)"):
        index.search(torch.randn(3), 1)
    with pytest.raises(ValueError, match="float64"):
        index.search(torch.randn(2, 3, dtype=torch.float64), 1)
    idx, dist = index.search(torch.zeros(0, 3), 2)
    assert idx.shape == (0, 2) and dist.shape == (0, 2) and idx.dtype == torch.long


def test_bad_index_options():
    with pytest.raises(ValueError, match="target_recall"):
        TorchIVFIndex(target_recall=1.5)
    with pytest.raises(ValueError, match="calibration_queries must be a 2-D"):
        TorchIVFIndex(calibration_queries=torch.zeros(3))
    with pytest.raises(ValueError, match="calibration_queries have 4 features, the base 3"):
        TorchIVFIndex(calibration_queries=torch.zeros(5, 4)).build(torch.randn(100, 3))
    if faiss_available():
        with pytest.raises(ValueError, match="kind must be 'ivf' or 'hnsw'"):
            FaissIndex("pq")


# ------------------------------------------------------------------------------------------ cache
def test_index_cache_rebuilds_when_the_base_changes():
    g = torch.Generator().manual_seed(7)
    base = torch.randn(2000, 4, generator=g)
    cache = IndexCache("ivf", nprobe=8)
    first = cache.index_for(base)
    assert cache.index_for(base) is first and len(cache) == 1
    # in place: same object, new version -> rebuilt, and the stale entry is dropped
    with torch.no_grad():
        base[0] = 100.0
    second = cache.index_for(base)
    assert second is not first and len(cache) == 1
    idx, dist = cache.search(torch.full((1, 4), 100.0), base)
    assert idx.item() == 0 and dist.item() == 0.0
    # another tensor (a to_module swap): kept beside, up to maxsize, most recent first
    other = base.clone()
    third = cache.index_for(other)
    assert len(cache) == 2 and cache.index_for(base) is second and cache.index_for(other) is third
    cache.index_for(base.double())
    assert len(cache) == 2
    cache.clear()
    assert len(cache) == 0


def test_index_cache_sees_a_data_write_that_replaces_the_base():
    """A weight sync writes through .data (no version bump): the sampled rows change, the index is rebuilt."""
    g = torch.Generator().manual_seed(10)
    base = torch.randn(3000, 4, generator=g)
    new = torch.randn(3000, 4, generator=g)
    cache = IndexCache("ivf", nprobe=8)
    first = cache.index_for(base)
    version = base._version
    base.data.copy_(new)
    assert base._version == version
    assert cache.index_for(base) is not first
    assert torch.equal(cache.nearest(new[:50], base), torch.arange(50))


def test_index_cache_exact_keeps_nothing_and_matches():
    g = torch.Generator().manual_seed(8)
    base, q = torch.randn(500, 6, generator=g), torch.randn(64, 6, generator=g)
    cache = IndexCache("exact")
    assert torch.equal(cache.nearest(q, base), _brute(q, base, 1)[0].squeeze(1))
    for k in (1, 3):
        idx, dist = cache.search(q, base, k)
        ref_idx, ref_dist = _brute(q, base, k)
        assert torch.equal(idx, ref_idx)
        torch.testing.assert_close(dist, ref_dist, rtol=1e-5, atol=1e-5)
    assert len(cache) == 0


@pytest.mark.parametrize("backend", APPROX)
def test_index_cache_copies_and_pickles_drop_indices(backend):
    base = torch.randn(3000, 4, generator=torch.Generator().manual_seed(9))
    cache = IndexCache(backend, nprobe=16)
    idx, _ = cache.search(base[:10], base)
    assert len(cache) == 1
    for clone in (copy.deepcopy(cache), pickle.loads(pickle.dumps(cache))):
        assert len(clone) == 0 and clone.backend == backend and clone.options == {"nprobe": 16}
        assert torch.equal(clone.search(base[:10], base)[0], idx)


def test_module_docstring_examples_run():
    result = doctest.testmod(search, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 10 and result.failed == 0


def test_bank_searching_with_uses_the_backend_inside_the_block_only():
    from torchrl_mcnn.memories.bank import MemoryBank

    g = torch.Generator().manual_seed(0)
    obs = torch.randn(4000, 6, generator=g)
    bank = MemoryBank.from_tensors(obs, torch.rand(4000, 2, generator=g))
    queries = obs[:50] + 1e-3 * torch.randn(50, 6, generator=g)
    exact = bank.lookup(queries).index
    own = bank._search_cache
    with bank.searching_with("ivf") as b:
        assert b is bank and bank.search_backend == "ivf"
        inside = bank.lookup(queries).index
        index = bank._search_cache.index_for(bank._search_tensors()[1])
    assert bank.search_backend == "exact" and bank._search_cache is own
    assert (inside == exact).float().mean() >= 0.95  # approximate, on near-duplicates of the memories
    with bank.searching_with("ivf"):  # the index is kept between blocks while the memories are unchanged
        assert bank._search_cache.index_for(bank._search_tensors()[1]) is index
    with torch.no_grad():
        bank.observations.mul_(2.0)
    with bank.searching_with("ivf"):  # ... and rebuilt when they change
        assert bank._search_cache.index_for(bank._search_tensors()[1]) is not index
    with bank.searching_with("exact"):
        assert bank._search_cache is own
    with pytest.raises(ValueError, match="unknown search backend 'annoy'"):
        with bank.searching_with("annoy"):
            pass
    assert bank.search_backend == "exact" and bank._search_cache is own


def test_bank_searching_with_faiss_missing_names_the_package(no_faiss):
    from torchrl_mcnn.memories.bank import MemoryBank

    bank = MemoryBank.from_tensors(torch.randn(10, 2), torch.rand(10, 1))
    with pytest.raises(ImportError, match="pip install faiss-cpu"):
        with bank.searching_with("faiss"):
            pass
    assert bank.search_backend == "exact"


@pytest.mark.parametrize("width", [1, 63, 64, 200, 2000])
def test_row_min_first_numpy_path_equals_the_two_level_reduction_and_min(width):
    """The CPU path (numpy argmin) and the other devices' path (two-level amin/min, run here on a tensor that
    requires grad) both give ``min(dim=1)``: values and the first index of a tie."""
    from torchrl_mcnn.memories.search import _row_min_first

    g = torch.Generator().manual_seed(width)
    scores = torch.randint(0, 5, (37, width), generator=g).float()  # many ties
    ref_v, ref_i = scores.min(dim=1)
    for s in (scores, scores.double(), scores.clone().requires_grad_(True)):
        v, i = _row_min_first(s, 64)
        assert torch.equal(i, ref_i) and torch.equal(v.detach().float(), ref_v)


def test_index_cache_resolves_to_names_the_search_a_base_gets():
    assert IndexCache("exact").resolves_to(10**7) == "exact" and IndexCache("ivf").resolves_to(10) == "ivf"
    auto = IndexCache("auto")
    assert auto.resolves_to(AUTO_EXACT_MAX_POINTS - 1) == "exact"
    assert auto.resolves_to(AUTO_EXACT_MAX_POINTS) == ("faiss" if faiss_available() else "exact")
