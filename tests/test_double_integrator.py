"""The double integrator: Riccati CLF, descent of the whole controller family, the closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from safe_rl import make_env
from safe_rl.evaluation import rollout_constant
from safe_rl.systems import DoubleIntegrator, make_system, minimum_time_to_origin


def _states_in_level_set(di: DoubleIntegrator, n: int, seed: int = 0) -> torch.Tensor:
    """Uniform samples of the invariant ellipse {L ≤ safe_level} (rejection from its box)."""
    gen = torch.Generator().manual_seed(seed)
    half = math.sqrt(di.safe_level * float(torch.linalg.inv(di.P).diagonal().max()))
    x = (torch.rand(4 * n, 2, generator=gen, dtype=torch.float64) * 2 - 1) * half
    return x[di.lyapunov(x) <= di.safe_level][:n]


def test_riccati_solution_and_gain():
    di = DoubleIntegrator()
    A = torch.tensor([[0.0, 1.0], [0.0, 0.0]], dtype=torch.float64)
    B = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
    P = di.P
    residual = A.T @ P + P @ A - P @ B @ B.T @ P + torch.eye(2, dtype=torch.float64)
    assert residual.abs().max() < 1e-12
    # the textbook solution for Q = I, r = 1
    assert torch.allclose(P, torch.tensor([[math.sqrt(3), 1.0], [1.0, math.sqrt(3)]], dtype=torch.float64))
    assert di.safe_level == pytest.approx(4 / math.sqrt(3))


def test_lyapunov_gradient_matches_autograd():
    di = DoubleIntegrator()
    x = _states_in_level_set(di, 50).requires_grad_(True)
    (grad,) = torch.autograd.grad(di.lyapunov(x).sum(), x)
    assert torch.allclose(di.lyapunov_grad(x.detach()), grad, atol=1e-12)


def test_every_parameter_descends_at_the_required_rate_inside_the_level_set():
    """L̇ = L_f L + L_g L·κ(x, w) ≤ −α·L for every w in [0, 1] (the module's feasibility proof)."""
    di = DoubleIntegrator()
    x = _states_in_level_set(di, 2000)
    assert x.shape[0] > 1000
    lf, lg = di.lie_derivatives(x)
    for w in (0.0, 0.3, 0.5, 0.9, 1.0):
        u = di.controller(x, torch.full((x.shape[0], 1), w, dtype=torch.float64))
        assert (u.abs() <= di.params.u_max + 1e-15).all()
        rate = lf + (lg * u).sum(-1)
        assert (rate <= -di.params.descent_rate * di.lyapunov(x) + 1e-12).all(), f"w = {w}"
    # the extremes are the two bangs wherever those are admissible, e.g. at the start state
    x0 = di.start_state(1)
    assert float(di.controller(x0, torch.zeros(1, 1, dtype=torch.float64))) == -1.0


def test_admissible_interval_closed_form():
    from safe_rl.systems.clf_interval import admissible_interval

    t = lambda *v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    # lf, lg, L = (1, 2, 1), α = 0.5: 1 + 2u ≤ −0.5 ⇔ u ≤ −0.75; lg < 0 flips it; lg = 0 all or nothing
    lo, hi, ok = admissible_interval(t(1.0, 1.0, -1.0, 1.0, 5.0), t(2.0, -2.0, 0.0, 0.0, 2.0), t(1.0, 1.0, 1.0, 1.0, 1.0),
                                     0.5, -1.0, 1.0)
    assert lo.tolist() == [-1.0, 0.75, -1.0, -1.0, -1.0]
    assert hi.tolist() == [-0.75, 1.0, 1.0, -1.0, -1.0]
    assert ok.tolist() == [True, True, True, False, False]  # the last: 5 + 2u ≤ −0.5 needs u ≤ −2.75
    # brute force on a grid of torques
    gen = torch.Generator().manual_seed(0)
    lf, lg, L = (torch.randn(500, generator=gen, dtype=torch.float64) for _ in range(3))
    lo, hi, ok = admissible_interval(lf, lg, L.abs(), 0.3, -1.0, 1.0)
    u = torch.linspace(-1, 1, 2001, dtype=torch.float64)
    good = (lf[:, None] + lg[:, None] * u[None]) <= -0.3 * L.abs()[:, None]
    assert torch.equal(good.any(1), ok)
    inside = (u[None] >= lo[:, None] - 1e-12) & (u[None] <= hi[:, None] + 1e-12)
    assert torch.equal(good[ok], inside[ok])
    # empty: both ends on the torque that decreases L the most
    assert torch.equal(lo[~ok], hi[~ok])
    assert torch.equal(lo[~ok], torch.where(lg[~ok] > 0, -1.0, 1.0).to(lo))


def test_column_form_equals_tensor_form():
    di = DoubleIntegrator()
    x = _states_in_level_set(di, 30)
    w = torch.linspace(0.0, 1.0, 30, dtype=torch.float64).unsqueeze(-1)
    cols = tuple(x.split(1, -1))
    assert torch.equal(torch.cat(di.closed_loop_columns(cols, w), -1), di.dynamics(x, di.controller(x, w)))
    assert torch.equal(di.goal_event_columns(cols), di.goal_event(x))


@pytest.mark.parametrize("p, v", [(1.0, 0.0), (0.3, 0.8), (-0.5, 0.2), (0.4, -1.1), (-0.2, -0.3)])
def test_minimum_time_closed_form_against_simulated_bang_bang(p, v):
    """Integrate the bang-bang law with its one switch located exactly; it lands on the origin."""
    u_max = 1.0
    t_star = minimum_time_to_origin(p, v, u_max)
    first = -u_max if p + v * abs(v) / (2 * u_max) > 0 else u_max
    # switch time: the first arc meets the switching curve (solve the quadratic numerically)
    sol1 = solve_ivp(lambda t, x: [x[1], first], (0, t_star), [p, v], dense_output=True, rtol=1e-12, atol=1e-14,
                     events=lambda t, x: x[0] + x[1] * abs(x[1]) / (2 * u_max))
    t_switch = sol1.t_events[0][0] if sol1.t_events[0].size else 0.0
    x_switch = sol1.sol(t_switch)
    sol2 = solve_ivp(lambda t, x: [x[1], -first], (t_switch, t_star), x_switch, rtol=1e-12, atol=1e-14)
    assert np.abs(sol2.y[:, -1]).max() < 1e-6


def test_minimum_time_examples_and_symmetry():
    assert minimum_time_to_origin(1.0, 0.0) == 2.0
    assert minimum_time_to_origin(4.0, 0.0, u_max=2.0) == pytest.approx(2 * math.sqrt(2))
    assert minimum_time_to_origin(-0.7, 0.4) == pytest.approx(minimum_time_to_origin(0.7, -0.4))
    assert minimum_time_to_origin(-0.5, 1.0) == pytest.approx(1.0)  # on the switching curve: one arc


def test_registered_env_is_safe_and_reaches_the_goal():
    assert isinstance(make_system("double_integrator"), DoubleIntegrator)
    env = make_env("double_integrator", num_envs=3)
    td = env.reset()
    td["action"] = torch.tensor([[float("nan")], [-5.0], [1e6]], dtype=torch.float64)
    out = env.step(td)["next"]
    assert out["action_corrected"].all() and not out["lyapunov_violation"].any()
    times = []
    for w in (0.0, 0.3, 0.5, 1.0):
        s = rollout_constant("double_integrator", w)
        assert s.violations == 0 and not s.truncated
        times.append(s.end_time)
    assert min(times) > 2.0  # no constant w matches the time-optimal 2 s of minimum_time_to_origin(1, 0)


def test_start_outside_the_invariant_set_is_rejected():
    with pytest.raises(ValueError, match="start_position"):
        DoubleIntegrator(start_position=1.5)
    with pytest.raises(ValueError, match="descent_rate"):
        DoubleIntegrator(descent_rate=0.5)


def test_random_bang_actions_never_raise_lyapunov_under_the_configured_integrator():
    """The config's integrator resolves the torque jumps of w ∈ {0, 1}: the audit sees no rise of L."""
    from safe_rl.training import load_experiment

    cfg = load_experiment("configs/double_integrator.yaml")
    env = make_env("double_integrator", num_envs=16, integrator=cfg.integrator)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    for _ in range(120):
        td["action"] = (torch.rand(16, 1, generator=gen, dtype=torch.float64) > 0.5).double()
        out = env.step(td)["next"]
        assert not out["lyapunov_violation"].any()
        assert (out["lyapunov"] <= out["lyapunov_before"]).all()
        td = out.exclude("reward", "done", "terminated", "truncated")
        if out["done"].any():
            td = env.reset(td.set("_reset", out["done"]))
