"""Tests of the memory builders (neural gas, k-means, random) and their search helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchrl_mcnn.memories._utils import quantization_error
from torchrl_mcnn.memories.bank import MemoryBank, nearest_neighbors
from torchrl_mcnn.memories.builders import build_memories
from torchrl_mcnn.memories.ivf import IVFIndex
from torchrl_mcnn.memories.kmeans import kmeans, kmeans_plusplus
from torchrl_mcnn.memories.neural_gas import _aggregate_pulls, _EdgeGraph, neural_gas
from torchrl_mcnn.memories.snapping import snap_to_data


# ----------------------------------------------------------------------------- data
def gaussian_mixture(n: int = 2000, dim: int = 5, clusters: int = 12, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centers = torch.randn(clusters, dim, generator=g) * 4.0
    which = torch.randint(clusters, (n,), generator=g)
    scales = torch.rand(clusters, generator=g) * 0.8 + 0.2
    return centers[which] + torch.randn(n, dim, generator=g) * scales[which].unsqueeze(1)


def trajectory(n: int = 2000, dim: int = 6, seed: int = 0) -> torch.Tensor:
    """A smooth curve (several episodes of sinusoids), like robot states."""
    g = torch.Generator().manual_seed(seed)
    episodes = 4
    t = torch.linspace(0, 1, n // episodes).view(1, -1, 1)
    freq = torch.rand(episodes, 1, dim, generator=g) * 4 + 1
    phase = torch.rand(episodes, 1, dim, generator=g) * 6.28
    x = torch.sin(2 * math.pi * freq * t + phase) + 0.01 * torch.randn(
        episodes, n // episodes, dim, generator=g
    )
    return x.reshape(-1, dim)


def actions_of(obs: torch.Tensor, a_dim: int = 3) -> torch.Tensor:
    g = torch.Generator().manual_seed(123)
    return torch.tanh(obs @ torch.randn(obs.shape[1], a_dim, generator=g))


def zscore(x: torch.Tensor) -> torch.Tensor:
    return (x - x.mean(0)) / x.std(0, unbiased=False).clamp_min(1e-3)


# ----------------------------------------------------------------------------- sequential reference
def reference_gng(x, start, order, step=0.2, nstep=0.05, max_age=100, decay=0.995):
    """neupy ``GrowingNeuralGas.train_epoch`` with ``n_start_nodes = max_nodes`` (no insertion), no node deletion."""
    w = x[start].double().numpy().copy()
    xs = x.double().numpy()
    ages: dict[tuple[int, int], int] = {}
    nbrs: list[set[int]] = [set() for _ in range(w.shape[0])]
    err = np.zeros(w.shape[0])
    for i in order.tolist():
        s = xs[i]
        d = np.linalg.norm(w - s, axis=1)
        a, b = (int(v) for v in np.argsort(d, kind="stable")[:2])
        err[a] += d[a]
        w[a] += step * (s - w[a])
        ages[(min(a, b), max(a, b))] = 0
        nbrs[a].add(b)
        nbrs[b].add(a)
        for nb in list(nbrs[a]):
            e = (min(a, nb), max(a, nb))
            if ages[e] >= max_age:
                del ages[e]
                nbrs[a].discard(nb)
                nbrs[nb].discard(a)
            else:
                ages[e] += 1
                w[nb] += nstep * (s - w[nb])
        err *= decay
    return torch.from_numpy(w).float(), err


@pytest.mark.parametrize("max_age", [100, 4, 1])
def test_neural_gas_chunk_1_matches_sequential_reference(max_age):
    x = gaussian_mixture(600, 3, seed=1)
    k = 12
    nodes, info = neural_gas(
        x, k, seed=3, chunk_size=1, search="exact", max_edge_age=max_age, return_info=True
    )
    gen = torch.Generator().manual_seed(3)
    start = torch.randperm(x.shape[0], generator=gen)[:k]
    order = torch.randperm(x.shape[0], generator=gen)
    ref_w, ref_err = reference_gng(x, start, order, max_age=max_age)
    torch.testing.assert_close(nodes, ref_w, atol=1e-4, rtol=0)
    np.testing.assert_allclose(info["error"].double().numpy(), ref_err, atol=1e-4)


@pytest.mark.parametrize("chunk", [1, 3, 17, 400])
def test_edge_graph_chunked_matches_per_sample(chunk):
    rng = np.random.default_rng(chunk)
    k, steps, max_age = 7, 400, 6
    a = rng.integers(0, k, steps)
    b = (a + rng.integers(1, k, steps)) % k
    ages: dict[tuple[int, int], int] = {}
    nbrs: list[set[int]] = [set() for _ in range(k)]
    expected = []
    for i, (u, v) in enumerate(zip(a.tolist(), b.tolist(), strict=True)):
        ages[(min(u, v), max(u, v))] = 0
        nbrs[u].add(v)
        nbrs[v].add(u)
        for nb in sorted(nbrs[u]):
            e = (min(u, nb), max(u, nb))
            if ages[e] >= max_age:
                del ages[e]
                nbrs[u].discard(nb)
                nbrs[nb].discard(u)
            else:
                ages[e] += 1
                expected.append((i, nb))
    graph = _EdgeGraph(k, max_age)
    got = []
    for s in range(0, steps, chunk):
        ps, pn = graph.chunk(a[s : s + chunk], b[s : s + chunk])
        got += [(int(p) + s, int(q)) for p, q in zip(ps, pn, strict=True)]
    assert sorted(got) == sorted(expected)
    alive_ref = sum(1 for age in ages.values() if age < max_age)
    assert graph.num_edges == alive_ref


def test_aggregate_pulls_is_the_ordered_sequential_update():
    nodes = torch.tensor([[0.0, 0.0], [1.0, 1.0], [5.0, 5.0]])
    xs = torch.tensor([[1.0, 0.0], [0.0, 2.0], [3.0, 3.0]])
    # sample 0: winner 0, neighbour 1; sample 1: winner 0, neighbour 2; sample 2: winner 1, neighbour 0
    s1 = torch.tensor([0, 0, 1])
    nb_s, nb_n = torch.tensor([0, 1, 2]), torch.tensor([1, 2, 0])
    new, touched = _aggregate_pulls(nodes.clone(), xs, s1, nb_s, nb_n, math.log1p(-0.2), math.log1p(-0.05))
    ref = nodes.clone()
    for i, (w, n) in enumerate(zip(s1.tolist(), nb_n.tolist(), strict=True)):
        ref[w] += 0.2 * (xs[i] - ref[w])
        ref[n] += 0.05 * (xs[i] - ref[n])
    assert touched.tolist() == [0, 1, 2]
    torch.testing.assert_close(new, ref)


# ----------------------------------------------------------------------------- build_memories
@pytest.mark.parametrize("method", ["neural_gas", "kmeans", "random"])
def test_memories_are_dataset_points_with_their_actions(method):
    obs = gaussian_mixture(1200, 4)
    act = actions_of(obs)
    bank = build_memories(obs, act, method=method, fraction=0.05, seed=0)
    assert isinstance(bank, MemoryBank)
    assert bank.num_memories == 60
    assert torch.equal(bank.observations, obs[bank.indices])
    assert torch.equal(bank.actions, act[bank.indices])
    assert bank.indices.unique().numel() == 60
    torch.testing.assert_close(bank.loc, obs.mean(0))
    torch.testing.assert_close(bank.scale, obs.std(0, unbiased=False))


@pytest.mark.parametrize("method", ["neural_gas", "kmeans", "random"])
def test_deterministic_under_seed(method):
    obs = trajectory(1200, 5)
    act = actions_of(obs)
    a = build_memories(obs, act, method=method, num_memories=40, seed=7)
    b = build_memories(obs, act, method=method, num_memories=40, seed=7)
    c = build_memories(obs, act, method=method, num_memories=40, seed=8)
    assert torch.equal(a.indices, b.indices)
    assert not torch.equal(a.indices, c.indices)


def test_counts_fraction_and_num_memories():
    obs = gaussian_mixture(333, 3)
    act = actions_of(obs)
    assert build_memories(obs, act, method="random", fraction=0.1).num_memories == 33
    assert build_memories(obs, act, method="random", fraction=1e-6).num_memories == 1
    assert build_memories(obs, act, method="random", fraction=1.0).num_memories == 333
    # num_memories wins over fraction
    assert build_memories(obs, act, method="neural_gas", fraction=0.5, num_memories=17).num_memories == 17
    assert build_memories(obs, act, method="kmeans", fraction=None, num_memories=5).num_memories == 5
    bank = build_memories(obs, act, method="neural_gas", num_memories=333)  # K = N: every point once
    assert sorted(bank.indices.tolist()) == list(range(333))
    assert build_memories(obs, act, method="neural_gas", num_memories=1).num_memories == 1


def test_numpy_inputs_and_distance_space():
    obs = gaussian_mixture(400, 3).numpy()
    act = actions_of(torch.from_numpy(obs)).numpy()
    bank = build_memories(obs, act, num_memories=20, distance_space="raw")
    assert bank.distance_space == "raw"
    np.testing.assert_array_equal(bank.observations.numpy(), obs[bank.indices.numpy()])


def test_progress_bar_runs():
    obs = gaussian_mixture(300, 3)
    bank = build_memories(obs, actions_of(obs), num_memories=30, progress=True)
    assert bank.num_memories == 30
    bank = build_memories(obs, actions_of(obs), method="kmeans", num_memories=30, progress=True)
    assert bank.num_memories == 30


def _structured(data: str) -> torch.Tensor:
    return zscore(gaussian_mixture(3000, 2) if data == "mixture" else trajectory(3000, 6))


@pytest.mark.parametrize("data, k", [("mixture", 100), ("trajectory", 300)])
def test_neural_gas_lowers_quantization_error(data, k):
    # One epoch of GNG with step 0.2 gives a modest gain (and none on isotropic high-D noise):
    # measured ratios are ~0.84 (2-D mixture) and ~0.75 (trajectory) for seeds 0 and 1.
    x = _structured(data)
    nodes = neural_gas(x, k, seed=0)
    start = x[torch.randperm(x.shape[0], generator=torch.Generator().manual_seed(0))[:k]]
    q_start, q_nodes = quantization_error(x, start), quantization_error(x, nodes)
    assert q_nodes < 0.9 * q_start, (q_nodes, q_start)
    # the snapped memories keep most of the gain
    bank = build_memories(x, actions_of(x), num_memories=k, seed=0)
    assert quantization_error(x, x[bank.indices]) < 0.95 * q_start


@pytest.mark.parametrize("data, k", [("mixture", 100), ("trajectory", 300)])
def test_kmeans_lowers_quantization_error(data, k):
    x = _structured(data)
    centers, info = kmeans(x, k, seed=0, return_info=True)
    rand = x[torch.randperm(x.shape[0], generator=torch.Generator().manual_seed(0))[:k]]
    assert quantization_error(x, centers) < 0.8 * quantization_error(x, rand)
    assert 1 <= info["iterations"] <= 10
    bank = build_memories(x, actions_of(x), method="kmeans", num_memories=k, seed=0)
    assert quantization_error(x, x[bank.indices]) < 0.9 * quantization_error(x, rand)


def test_kmeans_plusplus_distinct_and_batched():
    x = gaussian_mixture(2000, 4)
    for k, rounds in ((10, 64), (300, 16)):
        idx = kmeans_plusplus(x, k, generator=torch.Generator().manual_seed(0), rounds=rounds)
        assert idx.numel() == k and idx.unique().numel() == k
    # seeding on duplicated data (all distances zero after the first pick) still gives distinct points
    idx = kmeans_plusplus(torch.zeros(50, 2), 10, generator=torch.Generator().manual_seed(0))
    assert idx.unique().numel() == 10


def test_quantization_error_value():
    x = torch.tensor([[0.0, 0.0], [3.0, 4.0], [6.0, 8.0]])
    assert quantization_error(x, torch.tensor([[0.0, 0.0], [6.0, 8.0]])) == pytest.approx(5.0 / 3.0)


# ----------------------------------------------------------------------------- snapping and IVF
def test_snap_resolves_collisions_greedily():
    data = torch.tensor([[0.0], [1.0], [2.0], [3.0], [10.0]])
    centers = torch.tensor([[0.0], [0.1], [0.2], [9.0]])  # three centers want point 0
    idx = snap_to_data(centers, data, candidates=1)
    # 0.0 keeps point 0; of the two losers, 0.2 is closer to point 1 (0.8 < 0.9), so it gets it first
    assert idx.tolist() == [0, 2, 1, 4]
    dup = torch.zeros(40, 2)  # all points identical: any 40 distinct rows
    assert snap_to_data(torch.zeros(40, 2), dup, candidates=2).unique().numel() == 40


def test_ivf_recall_against_exact():
    base = zscore(gaussian_mixture(20000, 8, clusters=30))
    g = torch.Generator().manual_seed(1)
    queries = base[torch.randperm(base.shape[0], generator=g)[:1000]] + 0.05 * torch.randn(
        1000, 8, generator=g
    )
    index = IVFIndex(base.clone(), generator=g)
    idx, dist = index.search(queries, k=2, nprobe=8)
    eidx, edist = nearest_neighbors(queries, base, 2)
    recall1 = (idx[:, 0] == eidx[:, 0]).float().mean().item()
    recall2 = (idx[:, 1] == eidx[:, 1]).float().mean().item()
    assert recall1 >= 0.9 and recall2 >= 0.85, (recall1, recall2)
    # distances are exact for the rows returned, and sorted
    torch.testing.assert_close(dist, (queries.unsqueeze(1) - base[idx]).norm(dim=-1))
    assert bool((dist[:, 0] <= dist[:, 1]).all())
    # moving points keeps the index consistent
    ids = torch.arange(100)
    index.update(ids, queries[:100])
    idx, dist = index.search(queries[:100], k=1, nprobe=8)
    assert (idx.squeeze(1) == ids).float().mean() >= 0.95
    assert float(dist.max()) < 1e-5 or (idx.squeeze(1) != ids).any()


def test_ivf_falls_back_to_exact_when_probed_cells_are_too_small():
    base = torch.tensor([[0.0], [10.0], [20.0]])
    index = IVFIndex(base.clone(), nlist=3)
    idx, dist = index.search(torch.tensor([[0.1]]), k=3, nprobe=1)
    assert idx.tolist() == [[0, 1, 2]]
    torch.testing.assert_close(dist, torch.tensor([[0.1, 9.9, 19.9]]))


def test_neural_gas_and_kmeans_with_ivf_search():
    x = zscore(trajectory(4000, 6))
    k = 200
    start = x[torch.randperm(x.shape[0], generator=torch.Generator().manual_seed(0))[:k]]
    nodes = neural_gas(x, k, seed=0, search="ivf", chunk_size=50)
    assert quantization_error(x, nodes) < 0.9 * quantization_error(x, start)
    centers = kmeans(x, k, seed=0, search="ivf", n_iter=5)
    assert quantization_error(x, centers) < 0.8 * quantization_error(x, start)
    bank = build_memories(x, actions_of(x), num_memories=k, search="ivf", chunk_size=50)
    assert bank.indices.unique().numel() == k


# ----------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"fraction": 0.0}, r"fraction=0.0 must be in \(0, 1\]"),
        ({"fraction": 1.5}, r"fraction=1.5 must be in \(0, 1\]"),
        ({"fraction": -0.1}, r"fraction=-0.1"),
        ({"num_memories": 0}, r"num_memories=0 must be in \[1, N=50\]"),
        ({"num_memories": 51}, r"num_memories=51 must be in \[1, N=50\]"),
        ({"num_memories": 2.5}, r"num_memories must be an integer, got 2.5"),
        ({"fraction": None}, r"give fraction or num_memories"),
        ({"method": "gng"}, r"unknown method 'gng'; known methods: neural_gas, kmeans, random"),
    ],
)
def test_bad_arguments(kwargs, match):
    obs = torch.randn(50, 3)
    with pytest.raises(ValueError, match=match):
        build_memories(obs, torch.randn(50, 2), **kwargs)


def test_bad_inputs():
    obs, act = torch.randn(50, 3), torch.randn(50, 2)
    with pytest.raises(ValueError, match=r"50 observations but 49 actions"):
        build_memories(obs, act[:49])
    with pytest.raises(ValueError, match=r"observations must be 2-D .* got shape \(50,\)"):
        build_memories(obs[:, 0], act)
    with pytest.raises(ValueError, match=r"actions must be 2-D .* got shape \(50, 2, 1\)"):
        build_memories(obs, act.unsqueeze(-1))
    bad = obs.clone()
    bad[7, 1] = float("nan")
    with pytest.raises(ValueError, match=r"observations contain NaN or inf \(first at index \[7, 1\]\)"):
        build_memories(bad, act)
    bad = act.clone()
    bad[3, 0] = float("inf")
    with pytest.raises(ValueError, match=r"actions contain NaN or inf \(first at index \[3, 0\]\)"):
        build_memories(obs, bad)
    with pytest.raises(ValueError, match=r"dataset is empty"):
        build_memories(torch.zeros(0, 3), torch.zeros(0, 2))
    with pytest.raises(TypeError, match=r"must be a torch.Tensor or numpy array, got list"):
        build_memories([[0.0]], act)
    with pytest.raises(TypeError, match=r"method 'random' takes no extra arguments, got \['chunk_size'\]"):
        build_memories(obs, act, method="random", chunk_size=4)


def test_builder_argument_errors():
    x = torch.randn(20, 2)
    with pytest.raises(ValueError, match=r"num_nodes=21 must be in \[1, N=20\]"):
        neural_gas(x, 21)
    with pytest.raises(ValueError, match=r"step=1.0 must be in \(0, 1\)"):
        neural_gas(x, 5, step=1.0)
    with pytest.raises(ValueError, match=r"neighbour_step=-0.1"):
        neural_gas(x, 5, neighbour_step=-0.1)
    with pytest.raises(ValueError, match=r"max_edge_age=0 must be >= 1"):
        neural_gas(x, 5, max_edge_age=0)
    with pytest.raises(ValueError, match=r"chunk_size=0 must be >= 1"):
        neural_gas(x, 5, chunk_size=0)
    with pytest.raises(ValueError, match=r"search must be 'auto', 'exact' or 'ivf', got 'fast'"):
        neural_gas(x, 5, search="fast")
    with pytest.raises(ValueError, match=r"kmeans: num_centers=0"):
        kmeans(x, 0)
    with pytest.raises(ValueError, match=r"n_iter=-1 must be >= 0"):
        kmeans(x, 3, n_iter=-1)
    with pytest.raises(ValueError, match=r"kmeans_plusplus: num_centers=30 must be in \[1, N=20\]"):
        kmeans_plusplus(x, 30)
    with pytest.raises(ValueError, match=r"4 centers but only 3 data points"):
        snap_to_data(torch.zeros(4, 2), torch.zeros(3, 2))
    with pytest.raises(ValueError, match=r"IVFIndex: the base is empty"):
        IVFIndex(torch.zeros(0, 2))
    with pytest.raises(ValueError, match=r"k=5 is larger than the number of base points \(3\)"):
        IVFIndex(torch.zeros(3, 2)).search(torch.zeros(1, 2), k=5)
    with pytest.raises(ValueError, match=r"quantization_error: x is empty"):
        quantization_error(torch.zeros(0, 2), torch.zeros(1, 2))


# ----------------------------------------------------------------------------- slow
@pytest.mark.slow
def test_neural_gas_200k_points_with_ivf():
    g = torch.Generator().manual_seed(0)
    n, dim, k = 200_000, 20, 20_000
    t = torch.linspace(0, 1, 1000).view(1, -1, 1)
    freq = torch.rand(200, 1, dim, generator=g) * 5 + 0.5
    phase = torch.rand(200, 1, dim, generator=g) * 6.28
    x = zscore((torch.sin(2 * math.pi * freq * t + phase)).reshape(n, dim))
    act = actions_of(x)
    bank = build_memories(x, act, num_memories=k, seed=0)
    assert bank.num_memories == k and bank.indices.unique().numel() == k
    assert torch.equal(bank.observations, x[bank.indices])
    probe = x[torch.randperm(n, generator=g)[:20_000]]
    start = x[torch.randperm(n, generator=torch.Generator().manual_seed(0))[:k]]
    assert quantization_error(probe, x[bank.indices]) < 0.95 * quantization_error(probe, start)
