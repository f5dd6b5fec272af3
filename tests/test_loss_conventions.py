"""CACLA and SARSA losses as TorchRL users read them: ``in_keys``/``out_keys``, ``select_out_keys``,
``functional = False`` and what depends on it, a TorchRL data pipeline, one actor-target choice."""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.objectives import HardUpdate, SoftUpdate

import safe_rl
from safe_rl.modules import RBFNetwork
from safe_rl.objectives import CACLALoss, SARSALoss
from test_objectives import cacla, random_weights, rbf, transitions

APPLIED = ("next", "applied_param")


def sarsa(lanes=None, seed=3):
    q = random_weights(rbf(num_outputs=2, num_lanes=lanes), seed)
    return SARSALoss(TensorDictModule(q, ["observation"], ["action_value"]), gamma=0.5), q


def loss_and_data(algorithm):
    """A loss whose actor (CACLA) learns on every transition, and 6 transitions with a 0 in ``learn``."""
    if algorithm == "cacla":
        loss, _, critic = cacla(seed=2)
        with torch.no_grad():
            critic.weight.fill_(-2.0)  # V ≪ r/(1-γ): δ > 0 everywhere, so loss_actor depends on every entry
        td = transitions(6, seed=1)
    else:
        loss, _ = sarsa()
        td = transitions(6, seed=1, k=2)
    td["learn"] = torch.tensor([True, False, True, True, True, True]).unsqueeze(-1)
    return loss, td


def assert_same(a: TensorDict, b: TensorDict) -> None:
    assert set(a.keys()) == set(b.keys())
    for key in a.keys():
        assert torch.equal(a[key], b[key]), key


# ---- out_keys and select_out_keys --------------------------------------------------------------
@pytest.mark.parametrize("algorithm", ["cacla", "sarsa"])
def test_out_keys_name_the_output_and_select_out_keys_keeps_only_the_chosen(algorithm):
    loss, td = loss_and_data(algorithm)
    other, _ = loss_and_data(algorithm)
    full = loss(td)
    assert sorted(full.keys()) == sorted(loss.out_keys)  # out_keys is what forward writes
    chosen = loss.out_keys[1:]
    assert loss.select_out_keys(*chosen) is loss
    assert loss.out_keys == chosen and loss.out_keys_source == other.out_keys
    assert_same(loss(td), full.select(*chosen))
    assert other.out_keys == other.out_keys_source and sorted(other(td).keys()) == sorted(full.keys())  # per instance
    with pytest.raises(ValueError, match="not_a_loss"):
        loss.select_out_keys("not_a_loss")
    loss.reset_out_keys()
    assert_same(loss(td), full)


def test_the_out_keys_are_named_as_torchrl_names_losses():
    assert cacla()[0].out_keys == ["loss_value", "loss_actor", "td_error"]
    assert sarsa()[0].out_keys == ["loss_qvalue", "td_error"]


# ---- in_keys -----------------------------------------------------------------------------------
@pytest.mark.parametrize("algorithm", ["cacla", "sarsa"])
def test_in_keys_are_exactly_what_forward_reads(algorithm):
    loss, td = loss_and_data(algorithm)
    full = loss(td)
    assert_same(loss(td.select(*loss.in_keys)), full)  # enough: nothing outside in_keys is read
    for key in loss.in_keys:  # and each one is read
        if key == "learn":  # optional: without it every transition learns
            without = loss(td.exclude(key))
            assert not torch.equal(without[loss.out_keys[0]], full[loss.out_keys[0]])
            continue
        with pytest.raises(KeyError):
            loss(td.exclude(key))


def test_in_keys_follow_set_keys_and_the_networks_keys():
    actor = TensorDictModule(rbf(), ["obs"], ["mu"])
    critic = TensorDictModule(rbf(), ["obs"], ["v"])
    loss = CACLALoss(actor, critic, gamma=0.5)
    assert loss.in_keys == ["obs", ("next", "obs"), "action", ("next", "reward"), ("next", "terminated"), "learn"]
    loss.select_out_keys("loss_actor")
    loss.set_keys(action=APPLIED, reward=("stats", "r"), terminated="term", learn="mask", param_mean="mu",
                  state_value="v")
    assert loss.in_keys == ["obs", ("next", "obs"), APPLIED, ("next", "stats", "r"), ("next", "term"), "mask"]
    assert loss.out_keys == ["loss_actor"]  # a selection survives set_keys
    td = transitions(3).rename_key_("observation", "obs")
    td["next"].rename_key_("observation", "obs").rename_key_("terminated", "term")
    td["next", "stats", "r"] = td["next"].pop("reward")
    td[APPLIED] = td.pop("action")
    assert set(td.select(*loss.in_keys, strict=False).keys(True, True)) == set(loss.in_keys) - {"mask"}
    assert sorted(loss(td).keys()) == ["loss_actor"]
    loss.set_keys(action=None, reward=None)  # back to the defaults
    assert loss.in_keys == ["obs", ("next", "obs"), "action", ("next", "reward"), ("next", "term"), "mask"]

    q = SARSALoss(TensorDictModule(rbf(num_outputs=2), ["x"], ["qa"]), gamma=0.5)
    q.set_keys(action="index")
    assert q.in_keys == ["x", "index", ("next", "x"), ("next", "index"), ("next", "reward"), ("next", "terminated"),
                         "learn"]


def test_in_keys_cannot_be_assigned():
    loss, _ = sarsa()
    with pytest.raises(AttributeError):
        loss.in_keys = ["observation"]


# ---- functional = False and what depends on it -------------------------------------------------
@pytest.mark.parametrize("algorithm", ["cacla", "sarsa"])
def test_not_functional_the_parameters_are_the_networks_own(algorithm):
    loss, td = loss_and_data(algorithm)
    nets = ["actor_network", "value_network"] if algorithm == "cacla" else ["qvalue_network"]
    assert loss.functional is False
    weights = [getattr(loss, n).module.weight for n in nets]
    params = list(loss.parameters())
    assert len(params) == len(weights) and all(p is w for p, w in zip(params, weights))
    assert [n for n, _ in loss.named_parameters()] == [f"{n}.module.weight" for n in nets]
    for n in nets:
        assert not hasattr(loss, f"{n}_params")
        assert loss.get_stateful_net(n) is getattr(loss, n)  # no copy: the net itself
        with pytest.raises(RuntimeError, match="non-functional"):
            loss.get_stateful_net(n, copy=True)
    donor = random_weights(rbf(num_outputs=1 if algorithm == "cacla" else 2), 99)
    loss.from_stateful_net(nets[0], TensorDictModule(donor, ["observation"], ["out"]))
    assert torch.equal(weights[0], donor.weight) and weights[0] is getattr(loss, nets[0]).module.weight


@pytest.mark.parametrize("updater", [SoftUpdate, HardUpdate])
def test_target_net_updaters_refuse_a_loss_without_target_networks(updater):
    loss, td = loss_and_data("cacla")
    kwargs = {"tau": 0.5} if updater is SoftUpdate else {}
    with pytest.raises(RuntimeError, match="target parameters"):
        updater(loss, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # and no "no target network updater" warning on forward
        loss(td)


@pytest.mark.parametrize("algorithm", ["cacla", "sarsa"])
def test_functional_calls_reach_the_stateful_networks(algorithm):
    """``functional`` is ``False``, yet ``torch.func`` and ``vmap`` over parameter sets work."""
    loss, td = loss_and_data(algorithm)
    name = "value_network.module.weight" if algorithm == "cacla" else "qvalue_network.module.weight"
    key = loss.out_keys[0]
    weight = dict(loss.named_parameters())[name]
    before = weight.detach().clone()
    (expected,) = torch.autograd.grad(loss(td)[key], [weight])
    got = torch.func.grad(lambda w: torch.func.functional_call(loss, {name: w}, (td,))[key])(before)
    assert torch.equal(got, expected)
    params = TensorDict.from_module(loss)
    scaled = params.apply(lambda x: x * 1.5 if x.ndim == 2 else x)  # weights only, not the centres

    def call(p):
        with p.to_module(loss):
            return loss(td)[key]

    batched = torch.vmap(call)(torch.stack([params.detach(), scaled.detach()]))
    assert torch.allclose(batched, torch.stack([call(params), call(scaled)]).detach(), rtol=0, atol=1e-12)
    assert batched[0] != batched[1] and torch.equal(weight, before)  # the loss's own weights untouched


# ---- in a TorchRL pipeline ---------------------------------------------------------------------
def _rollout(env, policy, steps):
    with torch.no_grad():
        return env.rollout(steps, policy, break_when_any_done=False)


def test_cacla_on_replay_buffer_samples_of_a_torchrl_rollout():
    """A ``TensorDictModule`` policy on the env, its transitions in a ``ReplayBuffer``, a sample
    into the loss (toward the applied w): an SGD step on the loss's parameters (the two networks'
    weights, one learning rate each) is the closed-form step."""
    env = safe_rl.make_env("pendulum", num_envs=4)
    grid = dict(low=[-math.pi, -3.0], high=[math.pi, 3.0], num_centers=[9, 9], periods=[2 * math.pi, None])

    def build(seed):
        actor = random_weights(RBFNetwork(**grid), seed)
        critic = random_weights(RBFNetwork(**grid), seed + 1)
        loss = CACLALoss(TensorDictModule(actor, ["observation"], ["param_mean"]),
                         TensorDictModule(critic, ["observation"], ["state_value"]), gamma=0.5)
        loss.set_keys(action=APPLIED)
        return loss

    loss, twin = build(4), build(4)
    policy = TensorDictSequential(loss.actor_network,
                                  TensorDictModule(lambda m: 4 * m, ["param_mean"], ["action"]))  # some raw w > w_max
    data = _rollout(env, policy, 5).reshape(-1)
    rb = ReplayBuffer(storage=LazyTensorStorage(64), batch_size=12)
    rb.extend(data)
    sample = rb.sample()
    assert set(loss.in_keys) - set(sample.keys(True, True)) == {"learn"}  # the env writes the rest
    assert bool((sample["action"] != sample[APPLIED]).any())  # the two targets differ on this data
    loss.select_out_keys("loss_value", "loss_actor")
    out = loss(sample)
    assert sorted(out.keys()) == ["loss_actor", "loss_value"]
    opt = torch.optim.SGD([{"params": loss.value_network.parameters(), "lr": 0.3},
                           {"params": loss.actor_network.parameters(), "lr": 0.1}])
    opt.zero_grad()
    (out["loss_value"] + out["loss_actor"]).backward()
    opt.step()
    twin.sgd_step(sample, 0.3, 0.1)
    for (name, p), q in zip(loss.named_parameters(), twin.parameters()):
        assert torch.allclose(p, q, rtol=0, atol=1e-13), name


def test_sarsa_on_a_torchrl_rollout_with_the_next_action_taken():
    env = safe_rl.make_env("pendulum", num_envs=3, discrete_values=[0.1, 0.3])
    q = random_weights(RBFNetwork([-math.pi, -3.0], [math.pi, 3.0], [9, 9], [2 * math.pi, None], num_outputs=2), 5)
    loss = SARSALoss(TensorDictModule(q, ["observation"], ["action_value"]), gamma=0.9)
    policy = TensorDictSequential(loss.qvalue_network,
                                  TensorDictModule(lambda v: v.argmax(-1), ["action_value"], ["action"]))
    data = _rollout(env, policy, 4)
    data["next", "action"] = data["action"].roll(-1, dims=1)  # a' is the next step's action ...
    data = data[:, :-1].reshape(-1)  # ... which the last step lacks
    loss.select_out_keys("td_error")
    out = loss(data.select(*loss.in_keys, strict=False))
    q_sa = data["action_value"].gather(-1, data["action"].unsqueeze(-1))
    with torch.no_grad():
        q_next = q(data["next", "observation"]).gather(-1, data["next", "action"].unsqueeze(-1))
    expected = data["next", "reward"] + 0.9 * q_next * (~data["next", "terminated"]) - q_sa  # eq. 3's δ
    assert list(out.keys()) == ["td_error"] and torch.allclose(out["td_error"], expected, rtol=0, atol=1e-13)


# ---- one place for the actor-target choice -----------------------------------------------------
def test_the_actor_target_is_the_loss_action_key_alone():
    """``cacla.actor_target`` sets the loss's ``action`` key and nothing else: the agent's update
    follows that key, also after a ``set_keys`` on its loss."""
    from safe_rl.modules import LaneGenerators
    from safe_rl.systems.registry import make_system
    from safe_rl.training import ExperimentConfig
    from safe_rl.training.agents import build_agent

    system = make_system("double_integrator")

    def agent(target):
        cfg = ExperimentConfig(name="t", algorithm="cacla", system="double_integrator", runs=2, trials=3, seed=1)
        cfg.rbf.centers = [5, 5]
        cfg.cacla.actor_target = target
        return build_agent(cfg, system, LaneGenerators([torch.Generator().manual_seed(0)], [2]), "cpu")

    applied, sent, switched = agent("applied"), agent("sent"), agent("sent")
    assert applied.loss.tensor_keys.action == APPLIED and sent.loss.tensor_keys.action == "action"
    assert applied.target_is_applied and not sent.target_is_applied
    assert "target_is_applied" not in vars(applied)  # derived from the key, not stored beside it
    switched.loss.set_keys(action=APPLIED)
    assert switched.target_is_applied
    g = torch.Generator().manual_seed(2)
    obs, obs_next = torch.randn(2, 2, generator=g, dtype=torch.float64), torch.randn(2, 2, generator=g, dtype=torch.float64)
    reward, terminated = -torch.ones(2, 1, dtype=torch.float64), torch.zeros(2, 1, dtype=torch.bool)
    action, applied_w = torch.full((2, 1), 5.0, dtype=torch.float64), torch.full((2, 1), 0.3, dtype=torch.float64)
    for a in (applied, sent, switched):
        with torch.no_grad():
            a.networks["critic"].weight.fill_(-50.0)  # δ > 0: the actor learns on both lanes
        a.learn(obs, a.features(obs), obs_next, a.features(obs_next), reward, terminated, action, applied_w,
                torch.ones(2, 1, dtype=torch.float64))
    actor = {name: a.networks["actor"].weight for name, a in [("applied", applied), ("sent", sent),
                                                               ("switched", switched)]}
    assert torch.equal(actor["switched"], actor["applied"]) and not torch.equal(actor["sent"], actor["applied"])
