"""The cart-pole swing-up: energy identity, CLF descent of the family, the cart bound, scipy agreement."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from safe_rl import make_env
from safe_rl.evaluation import rollout_constant
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems import CartPole, make_system

RK4 = IntegratorConfig(method="rk4", substeps=10, chunk=10, compile=False)


def _states_in_level_set(cp: CartPole, n: int, seed: int = 0) -> torch.Tensor:
    """Samples of {L ≤ L(start)} (rejection from a box around it)."""
    from safe_rl.systems.cart_pole_feasibility import enclosing_box

    gen = torch.Generator().manual_seed(seed)
    level = cp.certified_level
    low, high = enclosing_box(cp, level)  # holds the whole level set
    x = low + torch.rand(60 * n, 4, generator=gen, dtype=torch.float64) * (high - low)
    return x[cp.lyapunov(x) <= level][:n]


def test_energy_changes_only_by_the_force_power_and_gradient_matches_autograd():
    cp = CartPole()
    x = _states_in_level_set(cp, 500).requires_grad_(True)
    assert x.shape[0] == 500
    (grad_e,) = torch.autograd.grad(cp.energy(x).sum(), x)
    (grad_l,) = torch.autograd.grad(cp.lyapunov(x).sum(), x)
    x = x.detach()
    # Ė = ∇E·(f + g F) = F·ẋ: no drift term, input gain ẋ
    assert (grad_e * cp.f(x)).sum(-1).abs().max() < 1e-12
    assert torch.allclose((grad_e.unsqueeze(-2) @ cp.g(x)).squeeze(-1).squeeze(-1), x[:, 1], atol=1e-12)
    assert torch.allclose(cp.lyapunov_grad(x), grad_l, atol=1e-12)


def test_every_gain_makes_the_clf_fall_as_minus_w_v_squared_within_the_force_bound():
    cp = CartPole()
    x = _states_in_level_set(cp, 3000, seed=1)
    lf, lg = cp.lie_derivatives(x)
    feasible = cp.descent_feasible(x)
    for w in (cp.param_low, 0.5, 1.0, cp.param_high):
        u = cp.controller(x, torch.full((x.shape[0], 1), w, dtype=torch.float64))
        assert (u.abs() <= cp.params.force_max + 1e-12).all()
        rate = lf + (lg * u).sum(-1)
        assert (rate[feasible] <= 1e-10).all(), f"w = {w}"
        unclipped = u.squeeze(-1).abs() < cp.params.force_max - 1e-9
        v = x[:, 1]
        assert torch.allclose(rate[unclipped], -w * v[unclipped] ** 2, atol=1e-10)
    # the force bound binds somewhere on the level set; there the controller still descends if it can
    assert feasible.float().mean() > 0.5


def test_column_form_equals_tensor_form():
    cp = CartPole()
    x = _states_in_level_set(cp, 64, seed=2)
    w = torch.linspace(cp.param_low, cp.param_high, 64, dtype=torch.float64).unsqueeze(-1)
    cols = cp.closed_loop_columns(tuple(x.split(1, -1)), w)
    expected = cp.dynamics(x, cp.controller(x, w))
    assert torch.allclose(torch.cat(cols, -1), expected, atol=1e-12)
    assert torch.allclose(cp.goal_event_columns(tuple(x.split(1, -1))), cp.goal_event(x), atol=1e-15)


def test_end_time_agrees_with_scipy():
    cp = CartPole()
    w = 1.0

    def rhs(_, s):
        x = torch.tensor(s, dtype=torch.float64).unsqueeze(0)
        return cp.closed_loop(x, torch.full((1, 1), w, dtype=torch.float64)).squeeze(0).numpy()

    def goal(_, s):
        return float(cp.goal_event(torch.tensor(s, dtype=torch.float64)))

    goal.terminal = True
    ref = solve_ivp(rhs, (0, 60), cp.start_state(1).squeeze(0).numpy(), events=goal, rtol=1e-10, atol=1e-12)
    assert ref.status == 1
    ours = rollout_constant("cart_pole", w, integrator=RK4)
    assert ours.end_time == pytest.approx(float(ref.t[-1]), abs=1e-3)
    assert ours.violations == 0


def test_random_gains_keep_the_cart_on_its_track_with_zero_violations():
    cp = make_system("cart_pole")
    assert cp.cart_bound < cp.params.track_half_length
    env = make_env("cart_pole", num_envs=16, integrator=RK4)
    td = env.reset()
    gen = torch.Generator().manual_seed(3)
    max_x, violations = 0.0, 0
    for _ in range(60):
        td["action"] = torch.rand(16, 1, generator=gen, dtype=torch.float64) * 5 - 0.5  # some out of range
        out = env.step(td)
        nxt = out["next"]
        max_x = max(max_x, float(nxt["observation"][:, 0].abs().max()))
        violations += int(nxt["lyapunov_violation"].sum())
        assert bool(cp.descent_feasible(nxt["observation"]).all())
        td = env.step_mdp(out)
    assert violations == 0
    assert max_x <= cp.cart_bound
    assert max_x > 0.05  # the cart does move


@pytest.mark.parametrize(("field", "value", "match"), [
    ("velocity_weight", 1.0, "velocity_weight must be > 1"),
    ("gain_low", 5.0, "gain_low must be below gain_high"),
    ("goal_level", 0.6, "goal_level must be below"),
    ("force_max", -1.0, "force_max must be a finite number > 0"),
])
def test_impossible_parameters_are_refused(field, value, match):
    with pytest.raises(ValueError, match=match):
        CartPole(**{field: value})


@pytest.mark.slow
def test_smaller_gains_swing_the_cart_wider():
    wide = rollout_constant("cart_pole", 0.1, integrator=RK4)
    narrow = rollout_constant("cart_pole", 4.0, integrator=RK4)
    assert max(np.abs(wide.trace["position"])) > 5 * max(np.abs(narrow.trace["position"]))
    assert wide.violations == narrow.violations == 0
