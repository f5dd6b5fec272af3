"""CACLA and SARSA loss modules: the paper's update rules by hand, gradients, keys, lanes."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from safe_rl.modules import RBFNetwork
from safe_rl.objectives import CACLALoss, SARSALoss

GRID = dict(low=[-math.pi, -3.0], high=[math.pi, 3.0], num_centers=[34, 31], periods=[2 * math.pi, None])


def rbf(**kw):
    return RBFNetwork(**GRID, **kw)


def random_weights(net, seed):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        net.weight.copy_(torch.randn(net.weight.shape, generator=g, dtype=net.weight.dtype) * 0.3)
    return net


def transitions(n, seed=0, k=None):
    g = torch.Generator().manual_seed(seed)
    obs = torch.stack([torch.rand(n, generator=g) * 2 * math.pi - math.pi, torch.rand(n, generator=g) * 4 - 2], -1)
    nxt = obs + 0.1 * torch.randn(n, 2, generator=g)
    td = TensorDict({
        "observation": obs.double(),
        "action": (torch.rand(n, 1, generator=g) * 0.4).double() if k is None else torch.randint(0, k, (n,), generator=g),
        "next": {"observation": nxt.double(), "reward": -torch.ones(n, 1, dtype=torch.float64),
                 "terminated": torch.rand(n, 1, generator=g) < 0.3},
    }, batch_size=[n])
    if k is not None:
        td["next", "action"] = torch.randint(0, k, (n,), generator=g)
    return td


def cacla(lanes=None, seed=0):
    actor = random_weights(rbf(num_lanes=lanes), seed)
    critic = random_weights(rbf(num_lanes=lanes), seed + 1)
    return CACLALoss(TensorDictModule(actor, ["observation"], ["param_mean"]),
                     TensorDictModule(critic, ["observation"], ["state_value"]), gamma=0.5), actor, critic


def sgd(params, lr, loss):
    opt = torch.optim.SGD(params, lr=lr)
    opt.zero_grad()
    loss.backward()
    opt.step()


# ---- by hand -----------------------------------------------------------------------------------
def test_cacla_step_equals_paper_rule_by_hand():
    loss_fn, actor, critic = cacla()
    td = transitions(1, seed=3)
    s, s2 = td["observation"], td["next", "observation"]
    phi, phi2 = critic.features(s)[0], critic.features(s2)[0]
    v, v2 = float(critic.weight[0].detach() @ phi), float(critic.weight[0].detach() @ phi2)
    r, term = -1.0, bool(td["next", "terminated"])
    delta = r + 0.5 * (0.0 if term else v2) - v  # eq. 4
    a, mean = float(td["action"]), float(actor.weight[0].detach() @ phi)
    expected_critic = critic.weight.detach() + 0.3 * delta * phi  # eq. 6
    expected_actor = actor.weight.detach() + (0.1 * (a - mean) * phi if delta > 0 else 0.0)  # eq. 9
    out = loss_fn(td)
    assert float(out["td_error"]) == pytest.approx(delta, abs=1e-12)
    sgd([critic.weight], 0.3, out["loss_value"])
    sgd([actor.weight], 0.1, out["loss_actor"])
    assert torch.allclose(critic.weight, expected_critic, atol=1e-12)
    assert torch.allclose(actor.weight, expected_actor, atol=1e-12)


@pytest.mark.parametrize("positive", [True, False])
def test_cacla_actor_moves_only_when_delta_positive(positive):
    loss_fn, actor, critic = cacla()
    td = transitions(1, seed=5)
    td["next", "terminated"] = torch.ones(1, 1, dtype=torch.bool)
    with torch.no_grad():  # set V(s) so that δ = -1 - V(s) has the wanted sign
        critic.weight.zero_()
        critic.weight.add_((-3.0 if positive else 1.0) * critic.features(td["observation"]) /
                           critic.features(td["observation"]).pow(2).sum())
    before = actor.weight.detach().clone()
    out = loss_fn(td)
    assert (float(out["td_error"]) > 0) == positive
    sgd([actor.weight], 0.1, out["loss_actor"])
    assert (not torch.equal(actor.weight, before)) == positive


def test_sarsa_step_equals_paper_rule_by_hand():
    q = random_weights(rbf(num_outputs=2), 7)
    loss_fn = SARSALoss(TensorDictModule(q, ["observation"], ["action_value"]), gamma=0.5)
    td = transitions(1, seed=2, k=2)
    phi, phi2 = q.features(td["observation"])[0], q.features(td["next", "observation"])[0]
    a, a2 = int(td["action"]), int(td["next", "action"])
    q_sa, q_next = float(q.weight[a].detach() @ phi), float(q.weight[a2].detach() @ phi2)
    term = bool(td["next", "terminated"])
    delta = -1.0 + 0.5 * (0.0 if term else q_next) - q_sa  # eq. 3
    expected = q.weight.detach().clone()
    expected[a] += 0.3 * delta * phi
    out = loss_fn(td)
    assert float(out["td_error"]) == pytest.approx(delta, abs=1e-12)
    sgd([q.weight], 0.3, out["loss_qvalue"])
    assert torch.allclose(q.weight, expected, atol=1e-12)


# ---- gradients reach only what they should -----------------------------------------------------
def test_gradients_reach_only_intended_parameters():
    loss_fn, actor, critic = cacla()
    out = loss_fn(transitions(8))
    ga = torch.autograd.grad(out["loss_value"], [actor.weight, critic.weight], allow_unused=True)
    assert ga[0] is None and ga[1].abs().sum() > 0  # critic loss: critic only
    with torch.no_grad():
        critic.weight.fill_(-2.0)  # V ≪ r/(1-γ): δ > 0 on every transition, so the actor learns
    gb = torch.autograd.grad(loss_fn(transitions(8))["loss_actor"], [actor.weight, critic.weight], allow_unused=True)
    assert gb[1] is None and gb[0].abs().sum() > 0  # actor loss: actor only
    q = random_weights(rbf(num_outputs=2), 1)
    sl = SARSALoss(TensorDictModule(q, ["observation"], ["action_value"]), gamma=0.5)
    td = transitions(1, k=2)
    td["action"] = torch.tensor([1])
    (g,) = torch.autograd.grad(sl(td)["loss_qvalue"], [q.weight])
    assert g[0].abs().sum() == 0 and g[1].abs().sum() > 0  # only the taken action's weights


# ---- closed-form update = autograd step of the loss ------------------------------------------------------------------
@pytest.mark.parametrize("lanes", [None, 6])
def test_cacla_closed_form_step_equals_autograd_step(lanes):
    plain, pa, pc = cacla(lanes, seed=11)
    fast, fa, fc = cacla(lanes, seed=11)
    td = transitions(6, seed=4)
    td["learn"] = torch.tensor([True, True, False, True, True, True]).unsqueeze(-1)
    out = plain(td)
    sgd([pc.weight], 0.3, out["loss_value"])
    sgd([pa.weight], 0.1, out["loss_actor"])
    delta = fast.sgd_step(td, 0.3, 0.1)
    assert torch.allclose(delta, out["td_error"], atol=1e-13)
    assert torch.allclose(fc.weight, pc.weight, atol=1e-13) and torch.allclose(fa.weight, pa.weight, atol=1e-13)


@pytest.mark.parametrize("lanes", [None, 5])
def test_sarsa_closed_form_step_equals_autograd_step(lanes):
    qp, qf = random_weights(rbf(num_outputs=2, num_lanes=lanes), 3), random_weights(rbf(num_outputs=2, num_lanes=lanes), 3)
    plain = SARSALoss(TensorDictModule(qp, ["observation"], ["action_value"]), gamma=0.5)
    fast = SARSALoss(TensorDictModule(qf, ["observation"], ["action_value"]), gamma=0.5)
    td = transitions(5, seed=9, k=2)
    sgd([qp.weight], 0.3, plain(td)["loss_qvalue"])
    fast.sgd_step(td, 0.3)
    assert torch.allclose(qf.weight, qp.weight, atol=1e-13)


def test_a_batch_of_lanes_equals_single_lane_runs():
    k = 4
    batched, ba, bc = cacla(lanes=k, seed=21)
    td = transitions(k, seed=8)
    batched.sgd_step(td, 0.3, 0.1)
    for i in range(k):
        single, sa, sc = cacla(seed=0)
        with torch.no_grad():
            sa.weight.copy_(random_weights(rbf(num_lanes=k), 21).weight[i])
            sc.weight.copy_(random_weights(rbf(num_lanes=k), 22).weight[i])
        out = single(td[i:i + 1])
        sgd([sc.weight], 0.3, out["loss_value"])
        sgd([sa.weight], 0.1, out["loss_actor"])
        assert torch.allclose(bc.weight[i], sc.weight, atol=1e-13)
        assert torch.allclose(ba.weight[i], sa.weight, atol=1e-13)


# ---- keys, errors ------------------------------------------------------------------------------
def test_set_keys():
    actor, critic = rbf(), rbf()
    loss_fn = CACLALoss(TensorDictModule(actor, ["obs"], ["mu"]), TensorDictModule(critic, ["obs"], ["v"]), gamma=0.5)
    loss_fn.set_keys(observation="obs", param_mean="mu", state_value="v", action="taken")
    td = transitions(3).rename_key_("observation", "obs").rename_key_("action", "taken")
    td["next"].rename_key_("observation", "obs")
    out = loss_fn(td)
    assert out["loss_value"].ndim == 0 and loss_fn.tensor_keys.action == "taken"
    with pytest.raises(ValueError):
        loss_fn.set_keys(not_a_key="x")


def test_reductions_and_bad_arguments():
    loss_fn, _, _ = cacla()
    loss_fn.reduction = "none"
    assert loss_fn(transitions(4))["loss_value"].shape == (4, 1)
    with pytest.raises(ValueError, match="gamma"):
        SARSALoss(TensorDictModule(rbf(num_outputs=2), ["observation"], ["action_value"]), gamma=1.5)
    with pytest.raises(ValueError, match="reduction"):
        CACLALoss(TensorDictModule(rbf(), ["observation"], ["param_mean"]),
                  TensorDictModule(rbf(), ["observation"], ["state_value"]), gamma=0.5, reduction="max")
