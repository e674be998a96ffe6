"""BeT and MCNN+BeT: the offset blend at memories, its deviation bound, episode windows against CatFrames,
the losses, seeded sampling, saving, every error path."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import Bounded, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_mcnn.data.windows import EpisodeWindows
from torchrl_mcnn.memories.builders import build_memories
from torchrl_mcnn.modules.bet import (
    BeTActor,
    MCNNBeTActor,
    MCNNBeTBlend,
    MinGPT,
    fit_action_bins,
    make_bet_env_transform,
)
from torchrl_mcnn.modules.normalization import ActionScaler
from torchrl_mcnn.objectives.bet import BeTLoss, MCNNBeTLoss, focal_loss

SMALL = dict(n_layer=1, n_head=2, n_embd=16, output_dim=32)


def _data(n=400, d=4, a=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, d, generator=g), torch.rand(n, a, generator=g) * 2 - 1


def _windows_td(obs, act, window):
    b = obs.shape[0] // window
    return TensorDict(
        {"observation_window": obs[: b * window].reshape(b, window, -1), "action": act[: b * window].reshape(b, window, -1)},
        [b],
    )


def _mcnn_actor(obs, act, window=3, **kw):
    bank = build_memories(obs, act, method="random", fraction=0.2, seed=0)
    return MCNNBeTActor.from_data(bank, obs, act, num_bins=8, window=window, **SMALL, **kw)


# ------------------------------------------------------------------------------------------ blend math
@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    scale=st.floats(0.1, 1e3),
    lipschitz=st.floats(0.1, 3.0),
    clamp=st.booleans(),
)
def test_mcnn_bet_blend_returns_the_memory_action_at_w1_for_any_bin(seed, scale, lipschitz, clamp):
    g = torch.Generator().manual_seed(seed)
    low, high = torch.tensor([-2.0, 0.0, 3.0]), torch.tensor([1.0, 0.5, 7.0])
    scaler = ActionScaler(low, high)
    centers = torch.rand(5, 3, generator=g) * 2 - 1
    blend = MCNNBeTBlend(centers, scaler, lamda=1.0, lipschitz=lipschitz, clamp=clamp, seed=seed)
    b = 16
    mem = low + torch.rand(b, 3, generator=g) * (high - low)
    td = TensorDict(
        {
            ("bet", "logits"): torch.randn(b, 5, generator=g) * scale,
            ("bet", "offsets"): torch.randn(b, 5, 3, generator=g) * scale,
            ("memory", "action"): mem,
            ("memory", "distance"): torch.zeros(b, 1),
        },
        [b],
    )
    out = blend(td)
    assert torch.equal(out["action"], mem)  # bit for bit, whatever bin was drawn
    assert torch.equal(out["memory", "weight"], torch.ones(b, 1))


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    scale=st.floats(0.01, 100.0),
    lipschitz=st.floats(0.1, 3.0),
    lamda=st.floats(0.0, 20.0),
    clamp=st.booleans(),
)
def test_mcnn_bet_deviation_bound(seed, scale, lipschitz, lamda, clamp):
    """|a - a_m| <= (1 - w) * (2 if clamped else 2 + 2L), per dim in normalized units."""
    g = torch.Generator().manual_seed(seed)
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([1.0, 4.0])
    scaler = ActionScaler(low, high)
    centers = torch.rand(6, 2, generator=g) * 2 - 1  # k-means centres are means of in-bound actions
    blend = MCNNBeTBlend(centers, scaler, lamda=lamda, lipschitz=lipschitz, clamp=clamp, seed=seed)
    b = 64
    mem = low + torch.rand(b, 2, generator=g) * (high - low)
    td = TensorDict(
        {
            ("bet", "logits"): torch.randn(b, 6, generator=g),
            ("bet", "offsets"): torch.randn(b, 6, 2, generator=g) * scale,
            ("memory", "action"): mem,
            ("memory", "distance"): torch.rand(b, 1, generator=g) * 3,
        },
        [b],
    )
    out = blend(td)
    w = out["memory", "weight"]
    dev = (scaler.normalize(out["action"]) - scaler.normalize(mem)).abs()
    bound = (1 - w) * (2.0 if clamp else 2.0 + 2.0 * lipschitz)
    assert (dev <= bound + 1e-5).all(), (dev - bound).max()
    if clamp:
        assert ((out["action"] >= low - 1e-6) & (out["action"] <= high + 1e-6)).all()


def test_mcnn_bet_actor_returns_memory_action_at_a_memory():
    obs, act = _data()
    actor = _mcnn_actor(obs, act, window=3)
    bank = actor.memory_bank
    window = torch.randn(bank.num_memories, 3, 4)
    window[:, -1] = bank.observations  # the last observation is a memory
    for seed in range(5):  # different bins drawn each time
        actor.set_seed(seed)
        out = actor(TensorDict({"observation_window": window}, [bank.num_memories]))
        assert torch.equal(out["action"], bank.actions)
        assert torch.equal(out["memory", "index"], torch.arange(bank.num_memories))
    assert set(out.keys(True, True)) >= {("memory", "index"), ("memory", "distance"), ("memory", "action"),
                                        ("memory", "weight"), ("bet", "bin")}


def test_mcnn_bet_k_nearest_memory_term_matches_knn_memory_term():
    from torchrl_mcnn.modules.mcnn import knn_memory_term

    obs, act = _data()
    actor = _mcnn_actor(obs, act, k=3, clamp=False)
    q = torch.randn(7, 3, 4)
    out = actor(TensorDict({"observation_window": q}, [7]))
    a_m, w = knn_memory_term(out["memory", "neighbors", "action"], out["memory", "neighbors", "distance"], 1.0)
    assert torch.allclose(out["memory", "weight"], w)
    c = actor.sampler.centers[out["bet", "bin"]]
    o = out["bet", "offsets"].gather(1, out["bet", "bin"][:, None, None].expand(7, 1, 2)).squeeze(1)
    net = actor.sampler.action_scaler.unnormalize(c + 2 * o.div(2).clamp(-1, 1))
    assert torch.allclose(out["action"], a_m * w + (1 - w) * net, atol=1e-6)


# ------------------------------------------------------------------------------------------ BeT actor
def test_bet_action_is_center_plus_offset_of_the_drawn_bin_from_the_last_token():
    obs, act = _data()
    actor = BeTActor.from_data(obs, act, num_bins=8, window=3, clamp=False, **SMALL)
    actor.eval()
    w = torch.randn(5, 3, 4)
    out = actor(TensorDict({"observation_window": w}, [5]))
    logits, offsets = actor.network.tokens(TensorDict({"observation_window": w}, [5]))
    assert torch.allclose(out["bet", "logits"], logits[:, -1])
    k = out["bet", "bin"]
    expected = actor.sampler.centers[k] + offsets[torch.arange(5), -1, k]
    assert torch.allclose(out["action"], expected, atol=1e-6)  # bounds [-1, 1]: normalized = env units
    # causal: changing the last observation leaves earlier tokens unchanged
    w2 = w.clone()
    w2[:, -1] += 1.0
    logits2, _ = actor.network.tokens(TensorDict({"observation_window": w2}, [5]))
    assert torch.allclose(logits2[:, :-1], logits[:, :-1], atol=1e-6)
    assert not torch.allclose(logits2[:, -1], logits[:, -1])


def test_sampling_is_seeded_and_argmax_is_deterministic():
    obs, act = _data()
    actor = BeTActor.from_data(obs, act, num_bins=8, window=3, **SMALL)
    actor.eval()
    td = TensorDict({"observation_window": torch.randn(64, 3, 4)}, [64])
    actor.set_seed(3)
    a1 = actor(td.clone())["bet", "bin"]
    actor.set_seed(3)
    a2 = actor(td.clone())["bet", "bin"]
    actor.set_seed(4)
    a3 = actor(td.clone())["bet", "bin"]
    assert torch.equal(a1, a2) and not torch.equal(a1, a3)
    actor.sampler.sampling = "argmax"
    assert torch.equal(actor(td.clone())["bet", "bin"], actor(td.clone())["bet", "logits"].argmax(-1))
    actor.sampler.sampling = "exploration"
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(td.clone())
        assert torch.equal(out["bet", "bin"], out["bet", "logits"].argmax(-1))


def test_state_dict_saves_lamda_lipschitz_k_and_round_trips():
    obs, act = _data()
    actor = _mcnn_actor(obs, act, lamda=2.5, lipschitz=0.5, k=2, sampling="argmax")
    sd = actor.state_dict()
    assert float(sd["module.3.lamda"]) == 2.5 and float(sd["module.3.lipschitz"]) == 0.5
    assert sd["module.3._extra_state"]["k"] == 2
    clone = _mcnn_actor(obs, act, k=2, sampling="argmax")
    clone.load_state_dict(sd)
    assert float(clone.sampler.lamda) == 2.5 and float(clone.sampler.lipschitz) == 0.5
    actor.eval(), clone.eval()
    td = TensorDict({"observation_window": torch.randn(6, 3, 4)}, [6])
    assert torch.equal(actor(td.clone())["action"], clone(td.clone())["action"])
    with pytest.raises(ValueError, match="k=2 memories, this one k=1"):
        _mcnn_actor(obs, act, k=1).load_state_dict(sd)


def test_a_loaded_bank_with_actions_outside_the_bounds_is_refused_and_nothing_changes():
    """MCNNBeTActor loads as the other memory actors do: the loaded memory actions are checked against the bounds
    (at a memory the actor returns its action) and a refused load leaves every tensor as it was."""
    obs, act = _data()
    actor = _mcnn_actor(obs, act, lamda=2.0)
    before = {k: v.clone() for k, v in actor.state_dict().items() if isinstance(v, torch.Tensor)}
    bad = _mcnn_actor(*_data(seed=1), lamda=7.0).state_dict()  # other weights, bins, memories and lamda ...
    key = next(k for k in bad if k.endswith("memory_bank.actions"))
    bad[key] = bad[key] * 5  # ... and memory actions far outside [-1, 1]
    with pytest.raises(ValueError, match="MCNNBeTActor: .* memory actions lie outside the action bounds"):
        actor.load_state_dict(bad)
    after = actor.state_dict()
    assert all(torch.equal(after[k], v) for k, v in before.items())
    bad[key] = bad[key] / 5
    actor.load_state_dict(bad)
    assert float(actor.sampler.lamda) == 7.0 and torch.equal(actor.memory_bank.actions, bad[key])


# ------------------------------------------------------------------------------------------ losses
def test_fit_action_bins_finds_the_clusters():
    g = torch.Generator().manual_seed(0)
    means = torch.tensor([[-0.8, -0.8], [0.0, 0.5], [0.8, -0.5]])
    act = (means.repeat_interleave(100, 0) + 0.02 * torch.randn(300, 2, generator=g)).clamp(-1, 1)
    centers = fit_action_bins(act, 3, seed=0)
    assert torch.allclose(centers[torch.cdist(means, centers).argmin(-1)], means, atol=0.01)


def test_focal_loss_is_cross_entropy_at_gamma_0_and_down_weights_easy_examples():
    g = torch.Generator().manual_seed(0)
    logits, target = torch.randn(50, 7, generator=g), torch.randint(7, (50,), generator=g)
    ce = torch.nn.functional.cross_entropy(logits, target, reduction="none")
    assert torch.allclose(focal_loss(logits, target, 0.0), ce)
    p = torch.softmax(logits, -1)[torch.arange(50), target]
    assert torch.allclose(focal_loss(logits, target, 2.0), (1 - p) ** 2 * ce, atol=1e-6)


def test_bet_loss_values_and_padding():
    obs, act = _data()
    actor = BeTActor.from_data(obs, act, num_bins=8, window=3, dropout=0.0, **SMALL)
    batch = _windows_td(obs, act, 3)
    loss = BeTLoss(actor, gamma=0.0, reduction="none")
    out = loss(batch)
    logits, offsets = actor.network.tokens(batch)
    bins = torch.cdist(batch["action"].reshape(-1, 2), actor.sampler.centers).argmin(-1).reshape(-1, 3)
    ce = torch.nn.functional.cross_entropy(logits.reshape(-1, 8), bins.reshape(-1), reduction="none")
    assert torch.allclose(out["loss_bin"], ce.reshape(-1, 3), atol=1e-5)
    true_off = batch["action"] - actor.sampler.centers[bins]
    pred = offsets.gather(-2, bins[..., None, None].expand(*bins.shape, 1, 2)).squeeze(-2)
    assert torch.allclose(out["loss_offset"], 1000 * (pred - true_off) ** 2, atol=1e-3)
    # padded tokens do not count
    padded = torch.zeros(batch.shape[0], 3, dtype=torch.bool)
    padded[:, 0] = True
    batch["window", "padded"] = padded
    mean = BeTLoss(actor, gamma=0.0)(batch)
    assert torch.allclose(mean["loss_bin"], ce.reshape(-1, 3)[:, 1:].mean(), atol=1e-5)


def test_mcnn_bet_loss_uses_the_official_blended_offset_per_token():
    obs, act = _data()
    actor = _mcnn_actor(obs, act, dropout=0.0, lamda=1.0)
    batch = _windows_td(obs, act, 3)
    loss = MCNNBeTLoss(actor, reduction="none", beta_schedule="zero")
    out = loss(batch)
    _, offsets = actor.network.tokens(batch)
    c_all = actor.sampler.centers
    bins = torch.cdist(batch["action"].reshape(-1, 2), c_all).argmin(-1).reshape(-1, 3)
    match = actor.memory_bank.lookup(batch["observation_window"])
    w = torch.exp(-match.distance).unsqueeze(-1)
    o = offsets.gather(-2, bins[..., None, None].expand(*bins.shape, 1, 2)).squeeze(-2)
    c = c_all[bins]
    pred = (match.action - c) * w + 2 * (1 - w) * (o / 2).clamp(-1, 1)
    assert torch.allclose(out["loss_offset"], 1000 * (pred - (batch["action"] - c)) ** 2, atol=1e-3)
    # beta follows the official schedule during training, and the loss steps it
    loss = MCNNBeTLoss(actor)
    assert float(loss(batch)["beta"]) == pytest.approx(0.99)
    for _ in range(9):
        loss(batch)
    assert float(loss(batch)["beta"]) == pytest.approx(0.891)
    out = loss(batch)
    (out["loss_bin"] + out["loss_offset"]).backward()
    assert all(p.grad is not None for p in actor.network.parameters() if p.requires_grad)


# ------------------------------------------------------------------------------------------ windows
def _flat(episode_lengths, d=2):
    n = sum(episode_lengths)
    ep = torch.repeat_interleave(torch.arange(len(episode_lengths)), torch.tensor(episode_lengths))
    return TensorDict({"observation": torch.arange(n * d, dtype=torch.float32).reshape(n, d),
                       "action": torch.zeros(n, 1), "episode": ep}, [n])


@settings(max_examples=40, deadline=None)
@given(lengths=st.lists(st.integers(1, 12), min_size=1, max_size=6), window=st.integers(1, 6))
def test_windows_never_cross_episodes(lengths, window):
    data = _flat(lengths)
    win = EpisodeWindows(data, window)
    assert len(win) == sum(lengths)  # one window ending at every step
    out = win[torch.arange(len(win))]
    ep = out["episode"]
    assert (ep == ep[:, -1:]).all()
    assert torch.equal(out["observation"][:, -1], data["observation"])
    # padded positions repeat the episode's first step, and only lead the window
    first = out["observation"][:, :1].expand_as(out["observation"])
    pad = out["window", "padded"]
    assert torch.equal(out["observation"][pad], first[pad])
    assert (pad[:, 1:] <= pad[:, :-1]).all()
    if max(lengths) >= window:
        full = EpisodeWindows(data, window, pad="none", short_episodes="drop")
        out = full[torch.arange(len(full))]
        assert len(full) == sum(max(n - window + 1, 0) for n in lengths)
        assert (out["episode"] == out["episode"][:, -1:]).all()
        assert (torch.diff(out["observation"][..., 0], dim=-1) == 2).all()  # consecutive steps


def test_windows_equal_catframes_in_a_real_env_rollout():
    from torchrl_mcnn.envs import make_env

    env = make_env("pointmaze-umaze", seed=0, max_episode_steps=7)
    env.append_transform(make_bet_env_transform(4))
    roll = env.rollout(20, break_when_any_done=False)  # auto-resets: episodes of 7, 7, 6 steps
    starts = (roll["step_count"].squeeze(-1) == 0).long()
    data = TensorDict({"observation": roll["observation"], "action": roll["action"],
                       "episode": torch.cumsum(starts, 0) - 1}, [20])
    assert data["episode"].tolist() == [0] * 7 + [1] * 7 + [2] * 6
    win = EpisodeWindows(data, 4)[torch.arange(20)]
    assert torch.equal(win["observation_window"], roll["observation_window"])
    assert torch.equal(roll["observation_window"][7], roll["observation"][7].expand(4, -1))  # reset pads


def test_bet_actor_rolls_out_with_catframes_and_matches_batched_windows():
    from torchrl_mcnn.envs import make_env

    env = make_env("pointmaze-umaze", seed=0, max_episode_steps=6)
    env.append_transform(make_bet_env_transform(3))
    obs, act = _data(d=8)
    actor = _mcnn_actor(obs, act, window=3, sampling="argmax", action_spec=env.action_spec)
    actor.eval()
    roll = env.rollout(6, actor)
    assert roll["action"].shape == (6, 2) and roll["memory", "weight"].shape == (6, 1)
    again = actor(TensorDict({"observation_window": roll["observation_window"]}, [6]))
    assert torch.allclose(again["action"], roll["action"], atol=1e-6)


# ------------------------------------------------------------------------------------------ errors
def test_errors():
    obs, act = _data()
    # K larger than the distinct training actions
    few = torch.tensor([[0.1, 0.2], [0.3, 0.4]]).repeat(50, 1)
    with pytest.raises(ValueError, match="only 2 distinct"):
        BeTActor.from_data(torch.randn(100, 4), few, num_bins=3, window=2, **SMALL)
    # an unbounded action spec
    with pytest.raises(ValueError, match="bounded action spec"):
        BeTActor.from_data(obs, act, num_bins=4, window=2, action_spec=Unbounded(shape=(2,)), **SMALL)
    # actions outside the bounds
    with pytest.raises(ValueError, match="outside the action bounds"):
        BeTActor.from_data(obs, act * 3, num_bins=4, window=2, **SMALL)
    actor = BeTActor.from_data(obs, act, num_bins=4, window=3, action_spec=Bounded(-1.0, 1.0, shape=(2,)), **SMALL)
    # missing observation history: a (B, D) observation where a window is expected
    with pytest.raises(ValueError, match="observation history is missing"):
        actor(TensorDict({"observation_window": torch.randn(5, 4)}, [5]))
    with pytest.raises(KeyError, match="make_bet_env_transform"):
        actor(TensorDict({"observation": torch.randn(5, 4)}, [5]))
    # a window longer than the transformer was built for
    with pytest.raises(ValueError, match="window=3"):
        actor(TensorDict({"observation_window": torch.randn(5, 4, 4)}, [5]))
    with pytest.raises(ValueError, match=r"expected \(\*B, T, 4\)"):
        actor(TensorDict({"observation_window": torch.randn(5, 3, 5)}, [5]))
    # the loss needs one action per token
    bad = TensorDict({"observation_window": torch.randn(5, 3, 4), "action": torch.zeros(5, 2)}, [5])
    with pytest.raises(ValueError, match="one action per token"):
        BeTLoss(actor)(bad)
    with pytest.raises(TypeError, match="needs a MCNNBeTActor"):
        MCNNBeTLoss(actor)
    with pytest.raises(ValueError, match="multiple of n_head"):
        MinGPT(4, n_embd=10, n_head=3)
    with pytest.raises(ValueError, match="Unknown sampling"):
        BeTActor.from_data(obs, act, num_bins=4, window=2, sampling="greedy", **SMALL)
    with pytest.raises(ValueError, match="window"):
        make_bet_env_transform(0)
    # memory actions outside the bounds
    bank = build_memories(obs, act, method="random", fraction=0.2, seed=0)
    with pytest.raises(ValueError, match="memory actions lie outside"):
        MCNNBeTActor(bank, torch.zeros(3, 2), action_low=-0.5, action_high=0.5, **SMALL)


def test_window_errors():
    data = _flat([3, 8])
    with pytest.raises(ValueError, match="shorter than window=5.*short_episodes='drop'"):
        EpisodeWindows(data, 5, pad="none")
    assert len(EpisodeWindows(data, 5, pad="none", short_episodes="drop")) == 4
    with pytest.raises(ValueError, match="no full window exists"):
        EpisodeWindows(data, 9, pad="none", short_episodes="drop")
    with pytest.raises(KeyError, match="no episode key"):
        EpisodeWindows(data.exclude("episode"), 3)
    shuffled = data[torch.tensor([0, 3, 1, 4, 2, 5, 6, 7, 8, 9, 10])]
    with pytest.raises(ValueError, match="not contiguous"):
        EpisodeWindows(shuffled, 3)
    with pytest.raises(ValueError, match="window must be an int"):
        EpisodeWindows(data, 0)



# ---------------------------------------------------------------------------------------------- training
@pytest.fixture(scope="module")
def umaze_3000(tmp_path_factory):
    """A 3000-step UMaze dataset built here (seed 3) in a private MINARI_DATASETS_PATH."""
    from torchrl_mcnn.data import build_pointmaze_dataset, load_minari_tensordict

    path = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(path))
        build_pointmaze_dataset("umaze", total_steps=3000, seed=3, eval_episodes=3, progress=False)
        td = load_minari_tensordict("mcnn/pointmaze/umaze-v0")
    return td


class _UniformRandom(torch.nn.Module):
    def __init__(self, action_dim: int, seed: int = 0):
        super().__init__()
        self.action_dim, self.generator = action_dim, torch.Generator().manual_seed(seed)

    def forward(self, observation):
        return torch.rand((*observation.shape[:-1], self.action_dim), generator=self.generator) * 2 - 1


def _train_bet(method, obs, act, data, env, seed, steps):
    kw = dict(action_spec=env.action_spec, num_bins=16, window=3, n_layer=2, n_head=2, n_embd=32, seed=seed)
    torch.manual_seed(seed)
    if method == "bet":
        actor = BeTActor.from_data(obs, act, **kw)
        loss = BeTLoss(actor)
    else:
        bank = build_memories(obs, act, method="random", fraction=0.1, seed=seed)
        # lambda 10 (the MLP's): at the official 1, w is about 0.7 on these 8-D z-scored states, so a random
        # memory's noisy action makes most of every action (training action error 0.36 against 0.54 for the
        # mean action; 0 of 10 goals reached after 1000 steps)
        actor = MCNNBeTActor.from_data(bank, obs, act, lamda=10.0, **kw)
        loss = MCNNBeTLoss(actor)
    opt = torch.optim.AdamW(actor.parameters(), lr=1e-3, weight_decay=2e-4)
    windows = EpisodeWindows(data, 3)
    g = torch.Generator().manual_seed(seed)
    first = last = None
    for _ in range(steps):
        out = loss(windows.sample(256, g))
        total = out["loss_bin"] + out["loss_offset"]
        opt.zero_grad()
        total.backward()
        opt.step()
        first = total.item() if first is None else first
        last = total.item()
    assert last < first
    return actor.eval()


@pytest.mark.slow
@pytest.mark.parametrize("method", ["bet", "mcnn_bet"])
def test_short_training_beats_random_on_pointmaze_umaze(method, umaze_3000):
    """3000 steps of a small trunk on 3000 UMaze steps, 2 training seeds: goals reached more often than at random.

    Averaged over 2 seeds because BeT at this budget varies a lot with its initialisation (measured: 27% to 67%
    of goals for the same data). On door-expert BeT needs far more steps than this suite can afford: its k-means
    bins in 28 dimensions reach a training action error like MLP-BC's, but its rollouts drift off the demos.
    """
    from tensordict.nn import TensorDictModule

    from torchrl_mcnn.envs.factory import make_env
    from torchrl_mcnn.evaluation import evaluate
    from torchrl_mcnn.modules.bet import make_bet_env_transform
    from torchrl_mcnn.tasks import get_task

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    task = get_task("pointmaze-umaze")
    env, window_env = make_env(task), make_env(task)
    window_env.append_transform(make_bet_env_transform(3))
    try:
        td = umaze_3000
        obs, act = td["observation"], td["action"].clamp(-1, 1)
        data = TensorDict({"observation": obs, "action": act, "episode": td["episode"]}, obs.shape[:1])
        rates = []
        for seed in (0, 1):
            actor = _train_bet(method, obs, act, data, env, seed, steps=3000)
            rates.append(evaluate(actor, task, episodes=20, seed=0, env=window_env).success_rate)
        ran = evaluate(TensorDictModule(_UniformRandom(2), ["observation"], ["action"]), task, episodes=20,
                       seed=0, env=env)
        assert sum(rates) / 2 >= ran.success_rate + 0.2, (method, rates, ran.success_rate)
    finally:
        window_env.close()
        env.close()
        torch.set_num_threads(before)
