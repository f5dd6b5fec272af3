"""The pendulum's maths on plain tensors: CLF, gradient, MEA, bounds, arguments."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import reference
from safe_rl.systems import Pendulum, make_system

U_MAX = 0.225
angles = st.floats(-math.pi, math.pi - 1e-9, allow_nan=False)
speeds = st.floats(-3.0, 3.0, allow_nan=False)
params = st.floats(0.05 * U_MAX, 2 * U_MAX, allow_nan=False)


def _x(theta, theta_dot):
    return torch.tensor([[theta, theta_dot]], dtype=torch.float64)


def test_paper_constants():
    p = Pendulum()
    x0 = p.start_state(3)
    assert x0.shape == (3, 2)
    assert torch.allclose(x0[:, 0], torch.full((3,), -math.pi, dtype=torch.float64))
    assert p.lyapunov(x0).tolist() == pytest.approx([2.0] * 3)  # L = 2 − M, M(bottom) = 0
    assert float(p.lyapunov(torch.zeros(1, 2, dtype=torch.float64))) == 0.0
    assert p.param_high == pytest.approx(2 * U_MAX)
    assert p.param_fallback == pytest.approx(U_MAX)
    assert p.control_high.item() == U_MAX and p.control_low.item() == -U_MAX


@settings(max_examples=60, deadline=None)
@given(angles, speeds)
def test_lyapunov_gradient_matches_autograd_and_finite_differences(theta, theta_dot):
    p = Pendulum()
    x = _x(theta, theta_dot).requires_grad_(True)
    (auto,) = torch.autograd.grad(p.lyapunov(x).sum(), x)
    analytic = p.lyapunov_grad(x.detach())
    assert torch.allclose(analytic, auto, atol=1e-12)
    eps = 1e-6
    fd = torch.stack([(p.lyapunov(x.detach() + eps * e) - p.lyapunov(x.detach() - eps * e)) / (2 * eps)
                      for e in torch.eye(2, dtype=torch.float64)], -1)
    assert torch.allclose(analytic, fd, atol=1e-7)


@settings(max_examples=60, deadline=None)
@given(angles, speeds, st.floats(-0.5, 0.5))
def test_lie_derivative_equals_simulated_rate(theta, theta_dot, u):
    """L_f L + L_g L·u equals dL/dt measured along a tiny step of the open loop."""
    p = Pendulum()
    x = _x(theta, theta_dot)
    u_t = torch.tensor([[u]], dtype=torch.float64)
    lf, lg = p.lie_derivatives(x)
    predicted = lf + (lg * u_t).sum(-1)
    h = 1e-6
    rate = (p.lyapunov(x + h * p.dynamics(x, u_t)) - p.lyapunov(x - h * p.dynamics(x, u_t))) / (2 * h)
    assert torch.allclose(predicted, rate, atol=1e-6)
    assert float(predicted) == pytest.approx(-theta_dot * u, abs=1e-9)  # dM/dt = θ̇·u


@settings(max_examples=200, deadline=None)
@given(angles, speeds, params)
def test_base_controller_descends_and_respects_bounds(theta, theta_dot, w):
    p = Pendulum()
    x = _x(theta, theta_dot)
    u = p.controller(x, torch.tensor([[w]], dtype=torch.float64))
    assert -U_MAX <= float(u) <= U_MAX
    _, lg = p.lie_derivatives(x)
    l_dot = float((lg * u).sum())  # L_f L = 0 for the pendulum's energy
    assert p.lie_derivatives(x)[0].abs().item() < 1e-12
    if float(p.lyapunov(x)) > 0:
        assert l_dot <= 0.0  # L never rises outside G2
        # and strictly falls while the pendulum moves (|θ̇| > 1e-9: a subnormal θ̇ makes θ̇·u underflow to 0)
        if abs(theta_dot) > 1e-9 and float(p.lyapunov(x)) > 2 * U_MAX / 100:
            assert l_dot < 0.0


@settings(max_examples=300, deadline=None)
@given(angles, speeds, params, st.booleans())
def test_controller_matches_independent_reference(theta, theta_dot, w, taper):
    """The batched law equals the one-state numpy implementation written separately."""
    p = Pendulum(taper=taper)
    u = float(p.controller(_x(theta, theta_dot), torch.tensor([[w]], dtype=torch.float64)))
    assert u == pytest.approx(reference.feedback(theta, theta_dot, w, taper=taper), abs=1e-12)


def test_mea_half_torque_sets_and_zero_velocity():
    p = Pendulum(taper=False)
    w = 0.2
    phi = math.asin(w)
    eps = 0.5 * (math.asin(w) - math.asin(0.5 * w))
    wt = torch.tensor([[w]], dtype=torch.float64)
    # slow and inside E1 (around -φ) moving positively: half torque
    assert float(p.controller(_x(-phi, 0.05), wt)) == pytest.approx(0.5 * w)
    # just outside E1: full torque
    assert float(p.controller(_x(-phi + 1.5 * eps, 0.05), wt)) == pytest.approx(w)
    # fast: full torque even inside E1
    assert float(p.controller(_x(-phi, 0.2), wt)) == pytest.approx(w)
    # slow, negative, inside E2 (around φ): half torque in the negative direction
    assert float(p.controller(_x(phi, -0.05), wt)) == pytest.approx(-0.5 * w)
    # θ̇ = 0: u = sgn(θ)·w, deterministic at the start state (-π, 0)
    assert float(p.controller(_x(1.0, 0.0), wt)) == pytest.approx(w)
    assert float(p.controller(p.start_state(1), wt)) == pytest.approx(-w)


def test_torque_is_clipped_on_both_sides_and_dissipation_inside_g2():
    p = Pendulum()
    big = torch.tensor([[0.45]], dtype=torch.float64)
    assert float(p.controller(_x(2.0, 0.5), big)) == pytest.approx(U_MAX)
    assert float(p.controller(_x(2.0, -0.5), big)) == pytest.approx(-U_MAX)
    # inside G2 (M > 2): u = -100·sgn(θ̇)(M − 2), clipped
    x = _x(0.0, 0.01)  # M = 2 + 5e-5
    assert float(p.controller(x, big)) == pytest.approx(-100 * 0.5 * 0.01**2)
    assert float(p.controller(_x(0.0, 1.0), big)) == pytest.approx(-U_MAX)


@pytest.mark.parametrize("kwargs, name", [
    ({"u_max": 0.0}, "u_max"), ({"u_max": -1.0}, "u_max"), ({"decision_interval": 0.0}, "decision_interval"),
    ({"decision_interval": -0.25}, "decision_interval"), ({"mass": 0.0}, "mass"), ({"max_steps": 0}, "max_steps"),
    ({"param_low_fraction": 0.0}, "param_low_fraction"), ({"u_max": float("nan")}, "u_max"),
])
def test_bad_parameters_raise_value_error_naming_them(kwargs, name):
    with pytest.raises(ValueError, match=name):
        Pendulum(**kwargs)


def test_registry():
    assert isinstance(make_system("pendulum"), Pendulum)
    with pytest.raises(ValueError, match="unknown system 'nope'"):
        make_system("nope")


def test_batched_shapes_and_wrap():
    p = Pendulum()
    x = torch.tensor([[3.5, 0.0], [-3.5, 1.0], [math.pi, 0.0]], dtype=torch.float64)
    wrapped = p.wrap(x)
    assert ((wrapped[:, 0] >= -math.pi) & (wrapped[:, 0] < math.pi)).all()
    assert np.allclose(np.cos(wrapped[:, 0].numpy()), np.cos(x[:, 0].numpy()))
    assert p.controller(x, torch.full((3, 1), 0.2, dtype=torch.float64)).shape == (3, 1)
    assert p.closed_loop(x, torch.full((3, 1), 0.2, dtype=torch.float64)).shape == (3, 2)
    # the generic f + g·u path and the fast closed loop agree
    w = torch.full((3, 1), 0.2, dtype=torch.float64)
    assert torch.allclose(p.dynamics(x, p.controller(x, w)), p.closed_loop(x, w))


def test_damped_pendulum_keeps_the_guarantee():
    """With friction c > 0 the compensated MEA still raises M below G2, for every w in range."""
    from safe_rl.evaluation import rollout_constant

    p = Pendulum(damping=0.05, mass=1.3, length=0.8)
    gen = torch.Generator().manual_seed(2)
    x = torch.stack([torch.rand(4000, generator=gen) * 2 * math.pi - math.pi,
                     torch.rand(4000, generator=gen) * 6 - 3], -1).double()
    below = p.lyapunov(x) > 0  # outside G2: the energy must rise (L descend)
    x = x[below]
    lf, lg = p.lie_derivatives(x)
    moving = x[:, 1].abs() > 1e-3
    for w in (p.param_low, 0.5 * p.params.u_max, p.params.u_max, p.param_high):
        u = p.controller(x, torch.full((x.shape[0], 1), w, dtype=torch.float64))
        assert (u.abs() <= p.params.u_max + 1e-15).all()
        rate = lf + (lg * u).sum(-1)
        assert (rate <= 1e-12).all(), f"w = {w}"
        # strict wherever MEA pumps at full level (away from the taper band just below G2)
        full = moving & (p.lyapunov(x) > 0.01)
        assert (rate[full] < 0).all()
    # the fast path integrates what f + g·κ says
    w = torch.full((x.shape[0], 1), 0.2, dtype=torch.float64)
    assert torch.allclose(p.closed_loop(x, w), p.dynamics(x, p.controller(x, w)), atol=1e-14)
    # and a damped swing-up reaches the goal without a violation (registered kwargs reach the system)
    s = rollout_constant("pendulum", 0.225, damping=0.05)
    assert s.violations == 0 and not s.truncated


def test_defaults_are_the_papers_undamped_pendulum_and_too_much_damping_is_refused():
    assert Pendulum().params.damping == 0.0
    x = torch.tensor([[1.0, 0.5]], dtype=torch.float64)
    assert torch.equal(Pendulum().f(x), torch.tensor([[0.5, math.sin(1.0)]], dtype=torch.float64))
    with pytest.raises(ValueError, match="damping"):
        Pendulum(damping=0.2)  # 0.2·2 > u_max = 0.225
    with pytest.raises(ValueError, match="damping"):
        Pendulum(damping=-0.1)
