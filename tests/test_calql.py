"""Cal-QL (``torchrl_mcnn.objectives.calql``): the return-to-go floor on real demos, and the penalty against CQL's."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import CQLLoss

from torchrl_mcnn.objectives.calql import CalQLLoss, mc_return


def test_mc_return_is_each_demo_s_discounted_return_to_go(door_demos):
    rewards = [np.asarray(d["rewards"], dtype=np.float64) for d in door_demos[:5]]
    done = torch.cat([torch.arange(len(r)) == len(r) - 1 for r in rewards]).unsqueeze(-1)
    got = mc_return(torch.from_numpy(np.concatenate(rewards)).float().unsqueeze(-1), done, 0.99)
    want = []
    for r in rewards:  # the definition, one episode at a time, backwards
        g, out = 0.0, []
        for x in r[::-1]:
            g = x + 0.99 * g
            out.append(g)
        want.extend(out[::-1])
    torch.testing.assert_close(got.flatten().double(), torch.tensor(want), rtol=1e-5, atol=1e-3)
    assert got.shape == (done.shape[0], 1)


def test_mc_return_errors_name_what_is_wrong():
    r, d = torch.ones(4, 1), torch.zeros(4, 1, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"reward \(4, 1\) and done \(3, 1\)"):
        mc_return(r, d[:3], 0.99)
    with pytest.raises(ValueError, match=r"gamma must be in \(0, 1\], got 1.5"):
        mc_return(r, d, 1.5)
    with pytest.raises(ValueError, match="1 rewards are not finite"):
        mc_return(torch.tensor([[1.0], [math.nan], [0.0], [0.0]]), d, 0.99)


class _Q(torch.nn.Module):
    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.net = MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=[64, 64])

    def forward(self, obs, act):
        return self.net(torch.cat([obs, act], -1))


def _losses(obs_dim, act_dim, min_q_weight=1.0):
    torch.manual_seed(0)
    spec = Bounded(-1.0, 1.0, shape=(act_dim,))
    net = torch.nn.Sequential(MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=[64]),
                              NormalParamExtractor())
    actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                               spec=spec, distribution_class=TanhNormal, return_log_prob=True)
    qvalue = ValueOperator(_Q(obs_dim, act_dim), in_keys=["observation", "action"])
    out = []
    for cls in (CQLLoss, CalQLLoss):
        torch.manual_seed(1)  # the losses initialise their second critic: the same draw for both
        loss = cls(actor, qvalue, action_spec=spec, min_q_weight=min_q_weight)
        loss.make_value_estimator(gamma=0.99)
        out.append(loss)
    return out


def _batch(door_pairs, floor):
    obs, act = door_pairs
    idx = torch.arange(0, 640, 10)
    n = idx.numel()
    return TensorDict({
        "observation": obs[idx], "action": act[idx], "mc_return": torch.full((n, 1), float(floor)),
        "next": {"observation": obs[idx + 1], "reward": torch.linspace(-1, 1, n).unsqueeze(-1),
                 "done": torch.zeros(n, 1, dtype=torch.bool), "terminated": torch.zeros(n, 1, dtype=torch.bool)},
    }, [n])


def _terms(loss, batch, seed=3):
    torch.manual_seed(seed)
    return loss(batch.clone())


def test_a_floor_below_every_q_is_exactly_cql_and_a_higher_floor_only_raises_the_penalty(door_pairs):
    cql, calql = _losses(door_pairs[0].shape[-1], door_pairs[1].shape[-1])
    base = _terms(cql, _batch(door_pairs, 0.0))
    low = _terms(calql, _batch(door_pairs, -1e9))
    for key in ("loss_cql", "loss_qvalue", "loss_actor", "loss_alpha"):
        torch.testing.assert_close(low[key], base[key], rtol=0, atol=0, msg=key)
    penalties = [float(_terms(calql, _batch(door_pairs, f))["loss_cql"]) for f in (-1e9, -1.0, 0.0, 1.0, 10.0)]
    assert penalties == sorted(penalties) and penalties[-1] > penalties[0] + 5, penalties
    # a floor of c on 2 x num_random of the 3 x num_random logsumexp terms: the penalty is at least c + log(2R) - Q(data)
    high = _terms(calql, _batch(door_pairs, 100.0))
    assert float(high["loss_cql"]) > 2 * (100.0 + math.log(2 * calql.num_random)) - 10


def test_the_floor_gives_no_gradient_where_it_binds(door_pairs):
    """With the floor far above every policy-action Q, the penalty's gradient on the critics is the data term's,
    ``-min_q_weight * Q(s, a_data)``, alone (the random-action terms carry ~exp(-1e4) of the logsumexp's weight);
    CQL's is not."""
    cql, calql = _losses(door_pairs[0].shape[-1], door_pairs[1].shape[-1])

    def grads(loss, floor):
        td = _batch(door_pairs, floor)
        torch.manual_seed(3)
        out = loss(td)
        params = list(loss.qvalue_network_params.values(True, True))
        penalty = torch.autograd.grad(out["loss_cql"], params, retain_graph=True)
        data = -loss.min_q_weight * (td["pred_q1"] + td["pred_q2"]).mean()
        return penalty, torch.autograd.grad(data, params)

    penalty, data = grads(calql, 1e4)
    for g, want in zip(penalty, data, strict=True):
        torch.testing.assert_close(g, want, rtol=1e-4, atol=1e-6)
    penalty, data = grads(cql, 0.0)
    assert any(not torch.allclose(g, want, rtol=1e-2, atol=1e-4) for g, want in zip(penalty, data, strict=True))


def test_missing_or_misshapen_floor_is_named(door_pairs):
    _, calql = _losses(door_pairs[0].shape[-1], door_pairs[1].shape[-1])
    batch = _batch(door_pairs, 0.0)
    with pytest.raises(KeyError, match="CalQLLoss: the batch has no 'mc_return'.*mc_return"):
        calql(batch.exclude("mc_return"))
    bad = batch.exclude("mc_return")
    bad["mc_return"] = torch.zeros(batch.shape[0], 2)
    with pytest.raises(ValueError, match=r"'mc_return' has shape \(64, 2\).*one value per transition"):
        calql(bad)
    calql.set_keys(mc_return="floor")
    assert "floor" in calql.in_keys
    renamed = batch.rename_key_("mc_return", "floor")
    assert torch.isfinite(calql(renamed)["loss_cql"])
