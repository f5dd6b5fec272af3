"""The CLF torque filter: closest admissible torque, inside the integrator, for any policy."""

from __future__ import annotations

import pytest
import torch

from safe_rl import make_env
from safe_rl.systems import DoubleIntegrator, Pendulum
from safe_rl.systems.torque_filter import CLFFilteredTorque, RawTorque


def _random_torque_rollout(system, lanes: int = 24, steps: int = 50, seed: int = 0) -> tuple[int, int]:
    """Violations and lane-steps when uniform random torques drive ``system`` through make_env."""
    env = make_env(system, num_envs=lanes)
    gen = torch.Generator().manual_seed(seed)
    td = env.reset()
    violations = 0
    for _ in range(steps):
        td["action"] = (torch.rand(lanes, 1, generator=gen, dtype=torch.float64) * 2 - 1) * system.param_high
        out = env.step(td)["next"]
        violations += int(out["lyapunov_violation"].sum())
        td = out.exclude("reward", "done", "terminated", "truncated")
        if out["done"].any():
            td = env.reset(td.set("_reset", out["done"]))
    return violations, lanes * steps


@pytest.mark.parametrize("base, alpha", [(DoubleIntegrator(), 0.25), (Pendulum(), 0.0)], ids=["double_integrator", "pendulum"])
def test_random_torques_violate_without_the_filter_and_never_with_it(base, alpha):
    raw_violations, n = _random_torque_rollout(RawTorque(base))
    safe_violations, _ = _random_torque_rollout(CLFFilteredTorque(base, alpha))
    assert raw_violations > n // 5  # the unprotected baseline breaks the CLF often
    assert safe_violations == 0


def test_filter_is_the_closest_admissible_torque():
    di = DoubleIntegrator()
    safe = CLFFilteredTorque(di, alpha=0.25)
    gen = torch.Generator().manual_seed(1)
    x = (torch.rand(300, 2, generator=gen, dtype=torch.float64) * 2 - 1) * 1.2
    x = x[di.lyapunov(x) <= di.safe_level]
    w = (torch.rand(x.shape[0], 1, generator=gen, dtype=torch.float64) * 4 - 2)
    u = safe.controller(x, w)
    lf, lg = di.lie_derivatives(x)
    grid = torch.linspace(-1, 1, 4001, dtype=torch.float64)
    ok = lf[:, None] + lg * grid[None] <= -0.25 * di.lyapunov(x)[:, None] + 1e-12
    assert ok.any(1).all()  # feasible everywhere on the invariant set
    # u is admissible, and no admissible grid torque is closer to the (clipped) nominal one
    assert (lf + lg[:, 0] * u[:, 0] <= -0.25 * di.lyapunov(x) + 1e-12).all()
    target = w.clamp(-1, 1)
    best = torch.where(ok, (grid[None] - target).abs(), torch.inf).min(1).values
    assert ((u - target).abs()[:, 0] <= best + 1e-3).all()
    info = safe.intervention(x, w)
    assert torch.equal(info["intervened"][:, 0], (u != target)[:, 0])
    assert torch.allclose(info["size"], (u - target).abs()) and info["feasible"].all()


def test_infeasible_states_get_the_maximal_descent_torque():
    p = Pendulum()
    safe = CLFFilteredTorque(p, alpha=0.5)  # at rest below G2 no torque makes L fall at a rate
    x = p.start_state(1)
    info = safe.intervention(x, torch.zeros(1, 1, dtype=torch.float64))
    assert not info["feasible"].any()
    # θ̇ = 0.8: L_g L = −0.8 < 0 and α·L ≈ 0.55 would need u ≥ 0.685 > u_max: infeasible, so the
    # torque that decreases L the most, +u_max, whatever the nominal one
    moving = torch.tensor([[-2.0, 0.8]], dtype=torch.float64)
    nominal = torch.full((1, 1), -0.2, dtype=torch.float64)
    assert not safe.intervention(moving, nominal)["feasible"].any()
    assert safe.controller(moving, nominal).item() == p.params.u_max


def test_wrappers_need_one_input_and_a_valid_alpha():
    with pytest.raises(ValueError, match="alpha"):
        CLFFilteredTorque(Pendulum(), alpha=-1.0)
    raw = RawTorque(Pendulum())
    assert (raw.param_low, raw.param_high, raw.param_fallback) == (-0.225, 0.225, 0.0)
