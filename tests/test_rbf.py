"""The RBF network: the paper's grid, periodic distances, lanes, TensorDictModule use."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from safe_rl.modules import EpsilonGreedy, GaussianNoise, RBFNetwork

GRID = dict(low=[-math.pi, -3.0], high=[math.pi, 3.0], num_centers=[34, 31], periods=[2 * math.pi, None])


def test_paper_grid_and_widths():
    net = RBFNetwork(**GRID)
    assert net.num_units == 1054
    assert torch.allclose(net.centers_1[1] - net.centers_1[0], torch.tensor(0.2, dtype=torch.float64))
    assert net.centers_1[0] == -3.0 and net.centers_1[-1] == 3.0
    assert net.inv_width_1 == pytest.approx(1 / 0.2**2)
    assert net.inv_width_0 == pytest.approx(1 / (2 * math.pi / 34) ** 2)


def test_activation_is_the_product_of_gaussians():
    net = RBFNetwork(**GRID)
    x = torch.tensor([[0.3, -1.1]], dtype=torch.float64)
    phi = net.features(x)[0].reshape(34, 31)
    i, j = 5, 7
    c0, c1 = net.centers_0[i], net.centers_1[j]
    d0 = (0.3 - c0 + math.pi) % (2 * math.pi) - math.pi
    expected = torch.exp(-d0**2 * net.inv_width_0) * torch.exp(-(-1.1 - c1) ** 2 * net.inv_width_1)
    assert phi[i, j].item() == pytest.approx(expected.item(), rel=1e-12)


def test_periodic_dimension_wraps():
    net = RBFNetwork(**GRID)
    a = net.features(torch.tensor([[math.pi - 1e-9, 0.5]], dtype=torch.float64))
    b = net.features(torch.tensor([[-math.pi + 1e-9, 0.5]], dtype=torch.float64))
    assert torch.allclose(a, b, atol=1e-7)
    flat = RBFNetwork(**{**GRID, "periods": [None, None]})
    fa = flat.features(torch.tensor([[math.pi - 1e-9, 0.5]], dtype=torch.float64))
    fb = flat.features(torch.tensor([[-math.pi + 1e-9, 0.5]], dtype=torch.float64))
    assert not torch.allclose(fa, fb, atol=1e-3)


def test_far_units_are_exactly_zero_not_denormal():
    net = RBFNetwork(**GRID)
    phi = net.features(torch.tensor([[0.0, 3.0]], dtype=torch.float64))
    tiny = phi[(phi > 0) & (phi < 1e-300)]  # denormals start below 2.2e-308
    assert tiny.numel() == 0 and (phi == 0).any()


def test_lanes_equal_separate_networks():
    lanes = RBFNetwork(**GRID, num_outputs=2, num_lanes=3)
    with torch.no_grad():
        lanes.weight.normal_()
    x = torch.randn(3, 2, dtype=torch.float64)
    out = lanes(x)
    for i in range(3):
        single = RBFNetwork(**GRID, num_outputs=2)
        with torch.no_grad():
            single.weight.copy_(lanes.weight[i])
        assert torch.allclose(out[i], single(x[i:i + 1])[0], atol=1e-13)
    with pytest.raises(ValueError, match="lanes"):
        lanes(torch.zeros(4, 2, dtype=torch.float64))


def test_ordinary_network_in_a_tensordict_module():
    net = TensorDictModule(RBFNetwork(**GRID, normalize=True, init=1.0), ["observation"], ["state_value"])
    td = net(TensorDict(observation=torch.randn(7, 5, 2, dtype=torch.float64), batch_size=[7, 5]))
    assert td["state_value"].shape == (7, 5, 1)
    assert torch.allclose(td["state_value"], torch.ones_like(td["state_value"]))  # normalized: sums to 1


@pytest.mark.parametrize("kwargs, name", [({"num_centers": [0, 31]}, "num_centers"),
                                          ({"high": [-math.pi, 3.0]}, "high"),
                                          ({"width_scale": 0.0}, "width_scale"),
                                          ({"num_outputs": 0}, "num_outputs")])
def test_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        RBFNetwork(**{**GRID, **kwargs})


def test_exploration_modules_follow_their_per_lane_levels():
    g = torch.Generator().manual_seed(0)
    noise = GaussianNoise(generator=g)
    td = TensorDict(param_mean=torch.zeros(2000, 1, dtype=torch.float64),
                    exploration_sigma=torch.tensor([[0.0], [0.5]], dtype=torch.float64).repeat(1000, 1),
                    batch_size=[2000])
    a = noise(td)["action"].reshape(1000, 2)
    assert (a[:, 0] == 0).all() and a[:, 1].std().item() == pytest.approx(0.5, rel=0.1)
    pick = EpsilonGreedy(generator=g)
    q = torch.tensor([[0.0, 1.0]], dtype=torch.float64).repeat(4000, 1)
    eps = torch.tensor([[0.0], [0.5]], dtype=torch.float64).repeat(2000, 1)
    idx = pick(TensorDict(action_value=q, exploration_epsilon=eps, batch_size=[4000]))["action"].reshape(2000, 2)
    assert (idx[:, 0] == 1).all()  # greedy lane
    assert (idx[:, 1] == 0).float().mean().item() == pytest.approx(0.25, abs=0.04)  # ε/2 picks the other
    ties = pick(TensorDict(action_value=torch.zeros(4000, 2, dtype=torch.float64),
                           exploration_epsilon=torch.zeros(4000, 1, dtype=torch.float64), batch_size=[4000]))
    assert ties["action"].float().mean().item() == pytest.approx(0.5, abs=0.04)  # ties broken at random


def test_exploration_tensor_methods_draw_what_forward_draws():
    """``sample``/``select`` (the training loop's fast path) equal the modules' ``forward``."""
    q = torch.randn(7, 3, dtype=torch.float64)
    q[0, 1] = q[0, 0] = q[0].max() + 1  # a tie
    eps = torch.linspace(0, 1, 7, dtype=torch.float64).unsqueeze(-1)
    for tie_break in ("random", "first"):
        a, b = (EpsilonGreedy(generator=torch.Generator().manual_seed(3), tie_break=tie_break) for _ in range(2))
        via_td = [a(TensorDict(action_value=q, exploration_epsilon=eps, batch_size=[7]))["action"] for _ in range(5)]
        direct = [b.select(q, eps) for _ in range(5)]
        assert all(torch.equal(x, y) for x, y in zip(via_td, direct))
    loc, sigma = torch.randn(7, 1, dtype=torch.float64), eps
    a, b = (GaussianNoise(generator=torch.Generator().manual_seed(4)) for _ in range(2))
    via_td = [a(TensorDict(param_mean=loc, exploration_sigma=sigma, batch_size=[7]))["action"] for _ in range(3)]
    assert all(torch.equal(x, b.sample(loc, sigma)) for x in via_td)
    assert not torch.equal(via_td[0], via_td[1])


def test_features_differentiate_in_the_input_and_match_the_no_grad_values():
    """Activations are computed in place when no gradient is needed: the same numbers either way."""
    net = RBFNetwork(**GRID)
    x = torch.tensor([[0.3, -1.2], [3.0, 2.9]], dtype=torch.float64, requires_grad=True)
    phi = net.features(x)
    with torch.no_grad():
        assert torch.equal(net.features(x.detach()), phi.detach())
    phi.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_periodic_offset_moves_the_angle_centres_by_a_fraction_of_the_spacing():
    import math

    import torch

    from safe_rl.modules import RBFNetwork

    base = RBFNetwork([-math.pi, -3], [math.pi, 3], [34, 31], [2 * math.pi, None])
    half = RBFNetwork([-math.pi, -3], [math.pi, 3], [34, 31], [2 * math.pi, None], periodic_offset=0.5)
    spacing = 2 * math.pi / 34
    assert torch.allclose(half.centers_0 - base.centers_0, torch.full((34,), 0.5 * spacing, dtype=torch.float64))
    assert torch.equal(half.centers_1, base.centers_1)  # the non-periodic dimension is unchanged
    # a state on a default centre is now halfway between two: its largest activation falls to e^{-1/4}
    x = base.centers_0[5:6].reshape(1, 1)
    x = torch.cat([x, torch.zeros(1, 1, dtype=torch.float64)], -1)
    assert float(base.features(x).max()) == pytest.approx(1.0)
    assert float(half.features(x).max()) == pytest.approx(math.exp(-0.25))
    with pytest.raises(ValueError, match="periodic_offset"):
        RBFNetwork([0.0], [1.0], [3], [1.0], periodic_offset=1.0)


def test_q_init_starts_every_action_at_that_mean_value_and_keeps_ties():
    import torch

    from safe_rl.systems import Pendulum
    from safe_rl.training import ExperimentConfig
    from safe_rl.training.agents import _grid_states, build_agent

    cfg = ExperimentConfig(algorithm="sarsa", runs=2)
    cfg.sarsa.q_init = -2.0
    agent = build_agent(cfg, Pendulum(), torch.Generator().manual_seed(0), "cpu")
    q = agent.networks["qvalue"]
    grid = _grid_states(Pendulum(), "cpu").expand(2, -1, -1)
    values = q(grid)
    assert float(values.detach().mean()) == pytest.approx(-2.0)
    assert torch.equal(values[..., 0], values[..., 1])  # equal weights: the greedy choice is still a tie
