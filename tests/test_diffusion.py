"""Diffusion-BC, MCNN+Diffusion and TorchRL's DiffusionActor: schedule, sampler, blend bounds, losses, errors, training.

The references below re-derive the official ``diffusion_BC`` code (kaustubhsridhar/MCNN:
``agents/helpers.py``, ``mcnn_diffusion.py``, ``mcnn_model.py``) in numpy/plain torch, so the
library's schedule, embedding and reverse chain are compared with it numerically.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Unbounded

from torchrl_mcnn.envs.transforms import MemoryTransform
from torchrl_mcnn.memories.builders import build_memories
from torchrl_mcnn.modules.diffusion import (
    DDPMSchedule,
    DiffusionDenoiser,
    DiffusionPolicyActor,
    MCNNDiffusionActor,
    SinusoidalPosEmb,
    make_torchrl_diffusion_actor,
    vp_beta_schedule,
)
from torchrl_mcnn.modules.mcnn import MCNNActor, knn_memory_term
from torchrl_mcnn.objectives.diffusion import DiffusionPolicyLoss, MCNNDiffusionLoss

SPEC = Bounded(-1.0, 1.0, shape=(2,))


def _data(n=120, d=4, a=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, d, generator=g), torch.rand(n, a, generator=g) * 2 - 1


def _bank(n=120, d=4, seed=0, fraction=0.2):
    obs, act = _data(n, d, seed=seed)
    return build_memories(obs, act, method="random", fraction=fraction, seed=seed)


# ------------------------------------------------------------------------------------------ the official schedule
def _official_buffers(T: int, kind: str = "vp") -> dict[str, np.ndarray]:
    """``MCNN_Diffusion.__init__``'s buffers, in float64 (the official float32 pipeline loses digits at small betas)."""
    if kind == "vp":
        t = np.arange(1, T + 1)
        alpha = np.exp(-0.1 / T - 0.5 * (10.0 - 0.1) * (2 * t - 1) / T**2)
        betas = torch.tensor(1 - alpha, dtype=torch.float64)
    elif kind == "linear":
        betas = torch.tensor(np.linspace(1e-4, 2e-2, T), dtype=torch.float64)
    else:
        x = np.linspace(0, T + 1, T + 1)
        ac = np.cos(((x / (T + 1)) + 0.008) / 1.008 * np.pi * 0.5) ** 2
        ac = ac / ac[0]
        betas = torch.tensor(np.clip(1 - ac[1:] / ac[:-1], 0, 0.999), dtype=torch.float64)
    alphas = 1.0 - betas
    ac = torch.cumprod(alphas, axis=0)
    ac_prev = torch.cat([torch.ones(1, dtype=ac.dtype), ac[:-1]])
    post_var = betas * (1.0 - ac_prev) / (1.0 - ac)
    return {
        "betas": betas,
        "alphas_cumprod": ac,
        "alphas_cumprod_prev": ac_prev,
        "sqrt_alphas_cumprod": torch.sqrt(ac),
        "sqrt_one_minus_alphas_cumprod": torch.sqrt(1.0 - ac),
        "sqrt_recip_alphas_cumprod": torch.sqrt(1.0 / ac),
        "sqrt_recipm1_alphas_cumprod": torch.sqrt(1.0 / ac - 1),
        "posterior_variance": post_var,
        "posterior_log_variance_clipped": torch.log(torch.clamp(post_var, min=1e-20)),
        "posterior_mean_coef1": betas * np.sqrt(ac_prev) / (1.0 - ac),
        "posterior_mean_coef2": (1.0 - ac_prev) * np.sqrt(alphas) / (1.0 - ac),
    }


@pytest.mark.parametrize("kind", ["vp", "linear", "cosine"])
@pytest.mark.parametrize("T", [1, 2, 5, 20, 100])
def test_schedule_matches_official_formulas(kind, T):
    sched = DDPMSchedule(T, kind)
    ref = _official_buffers(T, kind)
    assert sched.num_steps == T
    for name, value in ref.items():
        ours = getattr(sched, name)
        assert ours.shape == (T,), name
        assert ours.dtype == torch.float32
        np.testing.assert_allclose(ours.numpy(), value.numpy(), rtol=1e-6, atol=1e-7, err_msg=name)
    # the betas are the official float32 betas exactly
    assert torch.equal(sched.betas, ref["betas"].float())


def test_vp_schedule_values_T5():
    # official T = 5: beta_1 = 1 - exp(-0.02 - 4.95 / 25)
    betas = vp_beta_schedule(5, dtype=torch.float64)
    assert betas[0].item() == pytest.approx(1 - math.exp(-0.1 / 5 - 0.5 * 9.9 * 1 / 25), abs=1e-15)
    sched = DDPMSchedule(5)
    # posterior at t = 0: mean is x0 itself (coef1 = 1, coef2 = 0), no variance
    assert sched.posterior_mean_coef1[0].item() == pytest.approx(1.0, abs=1e-6)
    assert sched.posterior_mean_coef2[0].item() == 0.0 and sched.posterior_variance[0].item() == 0.0


def test_sinusoidal_embedding_and_denoiser_match_official():
    t = torch.arange(5)
    half = 8
    freq = torch.exp(torch.arange(half) * -(math.log(10000) / (half - 1)))
    emb = t[:, None] * freq[None, :]
    torch.testing.assert_close(SinusoidalPosEmb(16)(t), torch.cat((emb.sin(), emb.cos()), dim=-1))
    net = DiffusionDenoiser(obs_dim=7, action_dim=3)
    linears = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [
        (16, 32), (32, 16), (3 + 16 + 7, 256), (256, 256), (256, 256), (256, 3),
    ]
    assert sum(isinstance(m, torch.nn.Mish) for m in net.modules()) == 4
    x, s = torch.randn(5, 3), torch.randn(5, 7)
    # input order [x_t, t-embedding, s]
    manual = net.final_layer(net.mid_layer(torch.cat([x, net.time_mlp(t), s], -1)))
    torch.testing.assert_close(net(x, t, s), manual)


# ------------------------------------------------------------------------------------------ the reverse chain
def _official_chain(actor: DiffusionPolicyActor, obs: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """``p_sample_loop`` + ``sample`` of the official code, with noise from ``gen`` (same draw order as ours)."""
    sched, net = actor.schedule, actor.denoiser
    s = actor.observation_scaler(TensorDict({"observation": obs}, obs.shape[:1]))["diffusion", "observation"]
    x = torch.randn(obs.shape[0], 2, generator=gen)
    for i in reversed(range(sched.num_steps)):
        t = torch.full((obs.shape[0],), i, dtype=torch.long)
        out = net(x, t, s)
        if actor.sampler.prediction == "epsilon":
            x_recon = sched.sqrt_recip_alphas_cumprod[i] * x - sched.sqrt_recipm1_alphas_cumprod[i] * out
        else:
            x_recon = out
        x_recon = x_recon.clamp(-1, 1)
        mean = sched.posterior_mean_coef1[i] * x_recon + sched.posterior_mean_coef2[i] * x
        if i > 0:
            x = mean + (0.5 * sched.posterior_log_variance_clipped[i]).exp() * torch.randn(x.shape, generator=gen)
        else:
            x = mean
    return x.clamp(-1, 1)


@pytest.mark.parametrize("prediction", ["epsilon", "x0"])
@pytest.mark.parametrize("T", [1, 5])
def test_sampler_matches_official_chain(prediction, T):
    torch.manual_seed(0)
    obs, _ = _data()
    actor = DiffusionPolicyActor.from_data(obs, SPEC, input_norm="zscore", prediction=prediction, num_steps=T, seed=3)
    ours = actor(TensorDict({"observation": obs[:16]}, [16]))["action"]
    ref = _official_chain(actor, obs[:16], torch.Generator().manual_seed(3))
    torch.testing.assert_close(ours, ref, atol=1e-5, rtol=0)
    assert ours.abs().max() <= 1.0


def test_env_units_and_batch_shapes():
    obs, _ = _data()
    spec = Bounded(torch.tensor([0.0, -2.0]), torch.tensor([1.0, 2.0]), shape=(2,))
    actor = DiffusionPolicyActor.from_data(obs, spec, prediction="x0", seed=0)
    for shape in [(), (3,), (2, 5)]:
        out = actor(TensorDict({"observation": torch.randn(*shape, 4)}, list(shape)))["action"]
        assert out.shape == (*shape, 2)
        assert (out[..., 0] >= 0).all() and (out[..., 0] <= 1).all() and (out[..., 1].abs() <= 2).all()


def test_modes_and_seeds_reproducible():
    obs, _ = _data()
    td = TensorDict({"observation": obs[:8]}, [8])
    det = DiffusionPolicyActor.from_data(obs, SPEC, mode="deterministic", seed=None)
    a1, a2 = det(td.clone())["action"], det(td.clone())["action"]
    assert torch.equal(a1, a2)
    torch.manual_seed(123)
    assert torch.equal(det(td.clone())["action"], a1)  # no randomness at all
    sto = DiffusionPolicyActor.from_data(obs, SPEC, mode="stochastic", seed=7)
    sto.load_state_dict(det.state_dict() | {"module.1._extra_state": sto.sampler.get_extra_state()})
    b1 = sto(td.clone())["action"]
    assert not torch.equal(b1, a1)
    sto.sampler.reseed()
    assert torch.equal(sto(td.clone())["action"], b1)  # the same seed replays the same draws
    sto.sampler.reseed(8)
    assert not torch.equal(sto(td.clone())["action"], b1)
    with sto.sampler.mode_context("deterministic"):
        assert torch.equal(sto(td.clone())["action"], a1)
    assert sto.sampler.mode == "stochastic"


@pytest.mark.parametrize("kind", ["epsilon", "x0", "mcnn"])
def test_state_dict_round_trip_gives_identical_actions(kind, tmp_path):
    torch.manual_seed(1)
    obs, act = _data()
    if kind == "mcnn":
        actor = MCNNDiffusionActor(_bank(), action_spec=SPEC, lamda=3.0, lipschitz=0.5, k=2, num_steps=4, seed=11,
                                   input_clip=4.0, hidden=64, depth=2)
    else:
        actor = DiffusionPolicyActor.from_data(obs, SPEC, input_norm="zscore_clip", prediction=kind, num_steps=4,
                                               beta_schedule="cosine", seed=11, hidden=64, depth=2)
    path = tmp_path / "actor.pt"
    torch.save(actor.state_dict(), path)
    sd = torch.load(path, weights_only=True)
    clone = type(actor).from_state_dict(sd)
    td = TensorDict({"observation": torch.randn(9, 4)}, [9])
    a = actor(td.clone())
    b = clone(td.clone())
    assert torch.equal(a["action"], b["action"])
    if kind == "mcnn":
        assert float(clone.blend.lamda) == 3.0 and float(clone.blend.lipschitz) == 0.5 and clone.blend.k == 2
        assert torch.equal(a["memory", "weight"], b["memory", "weight"])
    assert clone.schedule.num_steps == 4 and clone.sampler.seed == 11
    # a policy saved with another T is a clear error, not a silent shape mismatch
    other = (MCNNDiffusionActor(_bank(), action_spec=SPEC, k=2, num_steps=5, hidden=64, depth=2) if kind == "mcnn"
             else DiffusionPolicyActor.from_data(obs, SPEC, prediction=kind, num_steps=5, beta_schedule="cosine",
                                                 hidden=64, depth=2))
    with pytest.raises(ValueError, match="T=4"):
        other.load_state_dict(sd)


def test_prediction_mismatch_on_load_is_an_error():
    obs, _ = _data()
    eps = DiffusionPolicyActor.from_data(obs, SPEC, prediction="epsilon")
    x0 = DiffusionPolicyActor.from_data(obs, SPEC, prediction="x0")
    with pytest.raises(ValueError, match="predicts 'epsilon'"):
        x0.load_state_dict(eps.state_dict())


# ------------------------------------------------------------------------------------------ MCNN+Diffusion
@settings(max_examples=40, deadline=None)
@given(
    T=st.integers(1, 8),
    seed=st.integers(0, 2**31 - 1),
    net_seed=st.integers(0, 1000),
    lamda=st.floats(0.0, 50.0),
    mode=st.sampled_from(["stochastic", "deterministic"]),
    scale=st.floats(0.1, 30.0),
)
def test_memory_action_exact_at_a_memory(T, seed, net_seed, lamda, mode, scale):
    bank = _bank(seed=1)
    torch.manual_seed(net_seed)
    actor = MCNNDiffusionActor(bank, action_spec=SPEC, lamda=lamda, num_steps=T, mode=mode, seed=seed, hidden=32)
    with torch.no_grad():  # a network of any output scale: the memory still wins exactly
        actor.denoiser.final_layer.weight.mul_(scale)
    td = actor(TensorDict({"observation": bank.observations.clone()}, [bank.num_memories]))
    assert torch.equal(td["memory", "weight"], torch.ones(bank.num_memories, 1))
    assert torch.equal(td["action"], bank.actions)
    traj = actor.sampler.x0_trajectory(td.select("diffusion", "memory"))
    torch.testing.assert_close(traj, bank.actions.expand(T, -1, -1), atol=1e-6, rtol=0)


@settings(max_examples=40, deadline=None)
@given(
    T=st.integers(1, 6),
    seed=st.integers(0, 2**31 - 1),
    lamda=st.floats(0.0, 20.0),
    lipschitz=st.floats(0.05, 1.0),
    k=st.sampled_from([1, 3]),
    scale=st.floats(0.1, 30.0),
    noise=st.floats(0.0, 3.0),
)
def test_deviation_bound_at_every_denoising_step(T, seed, lamda, lipschitz, k, scale, noise):
    bank = _bank(seed=2)
    torch.manual_seed(seed % 1000)
    actor = MCNNDiffusionActor(bank, action_spec=SPEC, lamda=lamda, lipschitz=lipschitz, k=k, num_steps=T, seed=seed,
                               hidden=32)
    with torch.no_grad():
        actor.denoiser.final_layer.weight.mul_(scale)
    g = torch.Generator().manual_seed(seed)
    obs = bank.observations[torch.randint(0, bank.num_memories, (32,), generator=g)]
    obs = obs + noise * torch.randn(obs.shape, generator=g)
    td = actor(TensorDict({"observation": obs}, [32]))
    w = td["memory", "weight"]
    if k == 1:
        a_m = td["memory", "action"]
    else:
        a_m, w_ref = knn_memory_term(td["memory", "neighbors", "action"], td["memory", "neighbors", "distance"], lamda)
        torch.testing.assert_close(w, w_ref)
    # |x0_hat - a_m| = (1 - w) |L clip(f) - a_m| <= (1 - w) (L + |a_m|) <= 2 max(L, 1) (1 - w); 2 L (1 - w) at L = 1
    # (1 - w) clamped at 0: a sum of k softmax weights can round to 1 + 1e-7, and a negative slack flips the check
    slack = (1 - w).clamp_min(0.0)
    bound = slack * (lipschitz + a_m.abs()) + 1e-5
    assert (bound <= 2 * max(lipschitz, 1.0) * slack + 1e-5 * (1 + 1e-3)).all()
    traj = actor.sampler.x0_trajectory(td.select("diffusion", "memory"))  # normalized = env units for [-1, 1]
    assert ((traj - a_m).abs() <= bound).all()
    assert ((td["action"] - a_m).abs() <= bound).all()


def test_writes_the_same_memory_keys_as_mcnn_actor():
    bank = _bank()
    obs = torch.randn(10, 4)
    mlp = MCNNActor(bank, action_spec=SPEC, lamda=2.0)(TensorDict({"observation": obs}, [10]))
    diff = MCNNDiffusionActor(bank, action_spec=SPEC, lamda=2.0)(TensorDict({"observation": obs}, [10]))
    for name in ("index", "distance", "action", "weight"):
        assert torch.equal(mlp["memory", name], diff["memory", name]), name


def test_mcnn_settings_are_buffers_and_checked():
    actor = MCNNDiffusionActor(_bank(), action_spec=SPEC)
    assert float(actor.blend.lamda) == 10.0 and float(actor.blend.lipschitz) == 1.0  # official lamda * 10, L = 1
    sd = actor.state_dict()
    assert "module.2.blend.lamda" in sd and "module.2.blend.lipschitz" in sd
    assert not any("betas" in k for k in sd)  # the schedule is derived from (kind, T), never loaded
    with pytest.raises(ValueError, match="lamda"):
        MCNNDiffusionActor(_bank(), action_spec=SPEC, lamda=-1.0)
    with pytest.raises(ValueError, match="outside the"):
        MCNNDiffusionActor(_bank(), action_spec=Bounded(0.0, 1.0, shape=(2,)))


# ------------------------------------------------------------------------------------------ losses
def _batch(obs, act):
    return TensorDict({"observation": obs, "action": act}, [obs.shape[0]])


@pytest.mark.parametrize("prediction", ["epsilon", "x0"])
def test_diffusion_bc_loss_value(prediction):
    obs, act = _data()
    actor = DiffusionPolicyActor.from_data(obs, SPEC, input_norm="zscore", prediction=prediction)
    loss = DiffusionPolicyLoss(actor)
    torch.manual_seed(5)
    out = loss(_batch(obs, act))
    torch.manual_seed(5)
    t = torch.randint(0, 5, (obs.shape[0],))
    noise = torch.randn_like(act)
    sched = actor.schedule
    x_t = sched.sqrt_alphas_cumprod[t, None] * act + sched.sqrt_one_minus_alphas_cumprod[t, None] * noise
    s = (obs - actor.observation_scaler.loc) / actor.observation_scaler.scale
    pred = actor.denoiser(x_t, t, s)
    expected = ((pred - (noise if prediction == "epsilon" else act)) ** 2).mean()
    torch.testing.assert_close(out["loss_diffusion"], expected)
    out["loss_diffusion"].backward()
    assert actor.denoiser.final_layer.weight.grad is not None
    assert DiffusionPolicyLoss(actor, reduction="none")(_batch(obs, act))["loss_diffusion"].shape == act.shape


def test_mcnn_diffusion_loss_zero_at_memories_and_masks():
    bank = _bank()
    actor = MCNNDiffusionActor(bank, action_spec=SPEC)
    loss = MCNNDiffusionLoss(actor)
    out = loss(_batch(bank.observations, bank.actions))
    assert out["loss_diffusion"].item() == 0.0  # x0_hat = a_m = a wherever w = 1
    assert out["memory_weight"].item() == 1.0 and out["beta"].item() == 0.0
    out["loss_diffusion"].backward()
    assert actor.denoiser.final_layer.weight.grad.abs().max() == 0.0
    # a padded row does not count
    obs, act = _data(seed=3)
    batch = _batch(obs, act)
    batch["pad"] = torch.zeros(obs.shape[0], dtype=torch.bool)
    batch["pad"][0] = True
    masked = MCNNDiffusionLoss(actor, reduction="none")
    masked.set_keys(pad_mask="pad")
    assert masked.in_keys[-1] == "pad"
    torch.manual_seed(0)
    per_row = masked(batch)["loss_diffusion"]
    assert per_row.shape == ((obs.shape[0] - 1) * 2,)  # torchrl's contract for a caller mask: the valid elements


def test_mcnn_diffusion_loss_value_and_network_variant():
    obs, act = _data(seed=4)
    actor = MCNNDiffusionActor(_bank(), action_spec=SPEC, lamda=1.0)
    for train_on in ("blend", "network"):
        loss = MCNNDiffusionLoss(actor, train_on=train_on)
        torch.manual_seed(9)
        got = loss(_batch(obs, act))["loss_diffusion"]
        torch.manual_seed(9)
        td = actor.lookup(TensorDict({"observation": obs}, [obs.shape[0]]))
        t = torch.randint(0, 5, (obs.shape[0],))
        noise = torch.randn_like(act)
        sched = actor.schedule
        x_t = sched.sqrt_alphas_cumprod[t, None] * act + sched.sqrt_one_minus_alphas_cumprod[t, None] * noise
        raw = actor.denoiser(x_t, t, (obs - actor.observation_scaler.loc) / actor.observation_scaler.scale)
        w = torch.exp(-1.0 * td["memory", "distance"])
        pred = td["memory", "action"] * w + (1 - w) * raw.clamp(-1, 1) if train_on == "blend" else raw.clamp(-1, 1)
        torch.testing.assert_close(got, ((pred - act) ** 2).mean())


def test_mcnn_diffusion_loss_beta_schedules():
    actor = MCNNDiffusionActor(_bank(), action_spec=SPEC)
    obs, act = _data()
    loss = MCNNDiffusionLoss(actor, beta_schedule="official", beta_warmup_steps=20)
    betas = [loss(_batch(obs, act))["beta"].item() for _ in range(25)]
    assert betas[0] == pytest.approx(0.99) and betas[2] == pytest.approx(0.891) and betas[-1] == 0.0
    assert int(loss.step) == 25
    with torch.no_grad():
        assert loss(_batch(obs, act))["beta"].item() == 0.0  # never outside training
    assert MCNNDiffusionLoss(actor).current_beta() == 0.0  # official diffusion code: beta = 0 throughout


def test_mcnn_diffusion_loss_reuses_memory_keys_from_the_buffer():
    bank = _bank()
    obs, act = _data(seed=6)
    batch = MemoryTransform(bank)(_batch(obs, act))
    assert ("memory", "index") in batch.keys(True)
    actor = MCNNDiffusionActor(bank, action_spec=SPEC)
    torch.manual_seed(2)
    looked = MCNNDiffusionLoss(actor)(_batch(obs, act))["loss_diffusion"]
    torch.manual_seed(2)
    reused = MCNNDiffusionLoss(actor, reuse_memory_keys=True)(batch)["loss_diffusion"]
    torch.testing.assert_close(looked, reused)
    assert not actor.lookup.reuse  # only inside the loss


# ------------------------------------------------------------------------------------------ TorchRL's actor
def test_torchrl_diffusion_actor_as_shipped():
    from torchrl.modules import DiffusionActor
    from torchrl.objectives import DiffusionBCLoss as TorchRLDiffusionBCLoss

    actor, loss = make_torchrl_diffusion_actor(4, SPEC, num_steps=10)
    assert isinstance(actor, DiffusionActor) and isinstance(loss, TorchRLDiffusionBCLoss)
    obs, act = _data()
    out = loss(_batch(obs, act))
    out["loss_diffusion_bc"].backward()
    with torch.no_grad():
        actor.module.score_network[-1].bias.fill_(50.0)  # far out of bounds: safe=True projects into the spec
    a = actor(TensorDict({"observation": obs[:5]}, [5]))["action"]
    assert torch.equal(a.abs(), torch.ones(5, 2))
    raw, _ = make_torchrl_diffusion_actor(4, SPEC, num_steps=10, safe=False)
    with torch.no_grad():
        raw.module.score_network[-1].bias.fill_(-50.0)
    assert raw(TensorDict({"observation": obs[:5]}, [5]))["action"].abs().max() > 1  # as shipped: no clamp


# ------------------------------------------------------------------------------------------ errors
@pytest.mark.parametrize("T", [0, -1, 2.5, True])
def test_num_steps_below_one_is_an_error(T):
    obs, _ = _data()
    with pytest.raises(ValueError, match="denoising steps T must be an int >= 1"):
        DiffusionPolicyActor.from_data(obs, SPEC, num_steps=T)
    with pytest.raises(ValueError, match="denoising steps T"):
        MCNNDiffusionActor(_bank(), action_spec=SPEC, num_steps=T)
    with pytest.raises(ValueError, match="denoising steps T"):
        make_torchrl_diffusion_actor(4, SPEC, num_steps=T)


def test_unbounded_action_spec_is_an_error():
    obs, _ = _data()
    spec = Unbounded(shape=(2,))
    for build in (
        lambda: DiffusionPolicyActor.from_data(obs, spec),
        lambda: MCNNDiffusionActor(_bank(), action_spec=spec),
        lambda: make_torchrl_diffusion_actor(4, spec),
    ):
        with pytest.raises(ValueError, match="bounded action spec .torchrl Bounded.; got Unbounded"):
            build()
    with pytest.raises(ValueError, match="action_spec"):
        DiffusionPolicyActor(4)  # no bounds and no action size


def test_wrong_observation_shape_is_an_error():
    obs, act = _data()
    actor = DiffusionPolicyActor.from_data(obs, SPEC)
    with pytest.raises(ValueError, match=r"'observation' has shape \(3, 5\), expected \(\*batch, 4\)"):
        actor(TensorDict({"observation": torch.randn(3, 5)}, [3]))
    mcnn = MCNNDiffusionActor(_bank(), action_spec=SPEC)
    with pytest.raises(ValueError, match="observation"):
        mcnn(TensorDict({"observation": torch.randn(3, 5)}, [3]))
    with pytest.raises(KeyError, match="observation"):
        mcnn(TensorDict({"obs": torch.randn(3, 4)}, [3]))


def test_loss_input_errors():
    obs, act = _data()
    actor = DiffusionPolicyActor.from_data(obs, SPEC)
    loss = DiffusionPolicyLoss(actor)
    with pytest.raises(KeyError, match="'action'"):
        loss(TensorDict({"observation": obs}, [obs.shape[0]]))
    with pytest.raises(ValueError, match="expert action 'action' has shape"):
        loss(_batch(obs, act[:, :1]))
    bad = act.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match=r"NaN or inf \(first at index \[3, 1\]\)"):
        loss(_batch(obs, bad))
    with pytest.raises(TypeError, match="DiffusionPolicyActor"):
        DiffusionPolicyLoss(MCNNDiffusionActor(_bank(), action_spec=SPEC))
    with pytest.raises(TypeError, match="MCNNDiffusionActor"):
        MCNNDiffusionLoss(actor)
    with pytest.raises(ValueError, match="beta_schedule"):
        MCNNDiffusionLoss(MCNNDiffusionActor(_bank(), action_spec=SPEC), beta_schedule="cosine")
    with pytest.raises(ValueError, match="prediction"):
        DiffusionPolicyActor.from_data(obs, SPEC, prediction="v")
    with pytest.raises(ValueError, match="mode"):
        DiffusionPolicyActor.from_data(obs, SPEC, mode="greedy")


# ------------------------------------------------------------------------------------------ real training
class _UniformRandom(torch.nn.Module):
    def __init__(self, action_dim: int, seed: int = 0):
        super().__init__()
        self.action_dim = action_dim
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.rand((*observation.shape[:-1], self.action_dim), generator=self.generator) * 2 - 1


@pytest.fixture(scope="module")
def door_expert_5(shared_dir, tmp_path_factory):
    """The first 5 door-expert demos as a real Minari dataset (a temporary MINARI_DATASETS_PATH)."""
    import os

    from torchrl_mcnn.data import build_dataset, load_minari_tensordict

    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path_factory.mktemp("minari"))
    try:
        build_dataset("door-expert", num_episodes=5, seed=0, shared_data=shared_dir, progress=False)
        td = load_minari_tensordict("mcnn/door/expert-v0")
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
    return td["observation"], td["action"].clamp(-1, 1)


def _train(loss, obs, act, steps, lr=1e-3, seed=0):
    torch.manual_seed(seed)
    opt = torch.optim.Adam(loss.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    first = last = None
    for _ in range(steps):
        idx = torch.randint(0, obs.shape[0], (256,), generator=g)
        out = loss(_batch(obs[idx], act[idx]))
        value = next(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad()
        value.backward()
        opt.step()
        first = value.item() if first is None else first
        last = value.item()
    return first, last


@pytest.fixture(autouse=False)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


EPISODES = 4


@pytest.mark.slow
@pytest.mark.parametrize("method", ["epsilon", "x0", "mcnn_diffusion", "torchrl", "epsilon_wrapped"])
def test_short_training_beats_random_on_door_expert(method, door_expert_5, one_thread):
    from torchrl_mcnn.envs.factory import make_env
    from torchrl_mcnn.evaluation import evaluate_many

    obs, act = door_expert_5
    env = make_env("door-expert")
    spec = env.action_spec
    steps = 600
    if method in ("epsilon", "x0", "epsilon_wrapped"):
        prediction = "x0" if method == "x0" else "epsilon"
        actor = DiffusionPolicyActor.from_data(obs, spec, input_norm="zscore", prediction=prediction, seed=0)
        loss = DiffusionPolicyLoss(actor)
        steps = 600 if method == "x0" else 2000
    elif method == "mcnn_diffusion":
        actor = MCNNDiffusionActor(build_memories(obs, act, method="random", fraction=0.1, seed=0), action_spec=spec,
                                   seed=0)
        loss = MCNNDiffusionLoss(actor)
    else:
        actor, loss = make_torchrl_diffusion_actor(obs.shape[-1], spec)
        steps = 2000
    first, last = _train(loss, obs, act, steps)
    assert last < first
    if method == "epsilon_wrapped":  # the variant of Diffusion-BC (eps): every point a memory around the policy
        from torchrl_mcnn.memories.bank import MemoryBank
        from torchrl_mcnn.modules.wrapper import MCNNPolicyWrapper

        low, high = spec.space.low, spec.space.high
        actor = MCNNPolicyWrapper(actor, MemoryBank.from_tensors(obs, act.clamp(low, high)), action_spec=spec,
                                  lamda=1.0)
    rnd = TensorDictModule(_UniformRandom(act.shape[-1]), in_keys=["observation"], out_keys=["action"])
    try:
        res = evaluate_many({"policy": actor, "random": rnd}, "door-expert", episodes=EPISODES, seed=0, env=env)
    finally:
        env.close()
    pol, ran = res["policy"], res["random"]
    assert pol.seeds == ran.seeds
    assert pol.normalized_mean > ran.normalized_mean + 20.0, (method, pol.as_dict(), ran.as_dict())
