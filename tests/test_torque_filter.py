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


def _filtered_env_rollout(name: str, alpha: float | None, lanes: int = 16, steps: int = 40):
    env = make_env(name, num_envs=lanes, action="torque", safety_filter=alpha)
    high = env.base_env.system.param_high
    gen = torch.Generator().manual_seed(4)
    td = env.reset()
    violations, rows = 0, []
    for k in range(steps):
        action = (torch.rand(lanes, 1, generator=gen, dtype=torch.float64) * 2 - 1) * 2 * high  # half out of range
        if k == 0:
            action[0], action[1] = float("nan"), float("-inf")
        td["action"] = action
        out = env.step(td)
        nxt = out["next"]
        violations += int(nxt["lyapunov_violation"].sum())
        if alpha is not None:
            rows.append((td["observation"].clone(), nxt["filter_nominal"], nxt["filter_applied"], nxt["filter_intervened"],
                         nxt["filter_size"], nxt["filter_infeasible"]))
        td = env.step_mdp(out)
    return env, violations, rows


@pytest.mark.parametrize("name, alpha", [("double_integrator", 0.25), ("pendulum", 0.0)])
def test_filter_transform_logs_every_intervention_and_keeps_the_clf(name, alpha):
    _, raw_violations, _ = _filtered_env_rollout(name, None)
    env, violations, rows = _filtered_env_rollout(name, alpha)
    assert raw_violations > 0 and violations == 0
    flt = env.transform[-1]
    assert type(env.base_env.system) is RawTorque and isinstance(flt.filtered_system, CLFFilteredTorque) \
        and flt.filtered_system.alpha == alpha
    safe = CLFFilteredTorque(env.base_env.system.system, alpha)
    low, high = safe.param_low, safe.param_high
    interventions = 0
    for x, nominal, applied, intervened, size, infeasible in rows:
        assert ((nominal >= low) & (nominal <= high)).all()  # NaN and ±inf were mapped into the bounds first
        assert torch.equal(applied, safe.controller(x, nominal))  # the log is what the integrator applies at t
        assert torch.equal(size, (applied - nominal).abs()) and torch.equal(intervened, size > 0)
        assert not infeasible.any()
        interventions += int(intervened.sum())
    assert interventions > 0
    assert flt.totals["interventions"] == interventions and flt.totals["lane_steps"] == 16 * 40


def test_filter_transform_refuses_an_env_without_raw_torque_actions():
    from torchrl.envs import TransformedEnv

    from safe_rl.envs import CLFEnv
    from safe_rl.transforms import CLFSafetyFilter

    env = TransformedEnv(CLFEnv(Pendulum(), num_envs=1), CLFSafetyFilter(0.0))
    with pytest.raises(TypeError, match="action='torque'"):
        env.reset()
    with pytest.raises(ValueError, match="use action='torque'"):
        make_env("pendulum", safety_filter=0.0)
    with pytest.raises(ValueError, match="alpha must be >= 0"):
        CLFSafetyFilter(-0.1)


def test_inside_the_goal_region_the_clf_may_rise_toward_zero_only():
    """Above the upright energy (L = −0.5 here) braking is allowed as long as L̇ ≤ −β·L."""
    p = Pendulum()
    x = torch.tensor([[0.0, 1.0]], dtype=torch.float64)  # M = 2.5, L = −0.5, L̇ = −θ̇·u = −u
    brake = torch.full((1, 1), -0.225, dtype=torch.float64)
    assert p.lyapunov(x).item() == pytest.approx(-0.5)
    assert CLFFilteredTorque(p, 0.0, inside_rate=1.0).controller(x, brake).item() == -0.225  # −u ≤ 0.5
    assert CLFFilteredTorque(p, 0.0, inside_rate=0.1).controller(x, brake).item() == pytest.approx(-0.05)
    with pytest.raises(ValueError, match="inside_rate"):
        CLFFilteredTorque(p, 0.0, inside_rate=0.0)


def _cart_pole_level_set(n: int, seed: int = 0):
    from safe_rl.systems import CartPole

    from safe_rl.systems.cart_pole_feasibility import enclosing_box

    cp = CartPole()
    gen = torch.Generator().manual_seed(seed)
    low, high = enclosing_box(cp, cp.certified_level)  # holds the whole level set (|θ̇| beyond the RBF box too)
    x = low + (high - low) * torch.rand(60 * n, 4, dtype=torch.float64, generator=gen)
    x = x[cp.lyapunov(x) <= cp.certified_level][:n]
    assert len(x) == n
    return cp, x


def test_the_blended_filter_is_admissible_on_the_whole_level_set():
    """L̇ ≤ 0 at every sampled state of the cart-pole's level set, for any nominal force (the proofs, sampled)."""
    cp, x = _cart_pole_level_set(4000)
    flt = CLFFilteredTorque(cp, alpha=0.0, band=cp.filter_band)
    gen = torch.Generator().manual_seed(1)
    for nominal in (torch.full((len(x), 1), 20.0), torch.full((len(x), 1), -20.0),
                    (torch.rand(len(x), 1, generator=gen) * 80 - 40)):
        info = flt.intervention(x, nominal.to(torch.float64))
        lf, lg = cp.lie_derivatives(x)
        rate = lf.unsqueeze(-1) + lg * info["applied"]
        assert info["feasible"].all()  # the force bound is proved sufficient on the level set
        assert (rate <= 1e-12).all()
        assert (info["applied"].abs() <= cp.params.force_max + 1e-12).all()


def test_the_blended_filter_is_continuous_where_the_cart_turns():
    """Across ẋ = 0 (L_g L changes sign) the exact projection jumps; the blended filter does not."""
    from safe_rl.systems import CartPole

    cp = CartPole()
    # (not through ẋ = 0 itself, where L_g L = 0 and the nominal force is applied: L̇ = 0 there whatever it is)
    v = torch.linspace(-1e-3, 1e-3, 200, dtype=torch.float64)
    x = torch.stack([torch.full_like(v, 0.1), v, torch.full_like(v, 1.0), torch.full_like(v, 0.5)], -1)
    nominal = torch.full((len(v), 1), 15.0, dtype=torch.float64)
    exact = CLFFilteredTorque(cp, band=0.0).controller(x, nominal).squeeze(-1)
    blended = CLFFilteredTorque(cp, band=cp.filter_band).controller(x, nominal).squeeze(-1)
    assert exact.diff().abs().max() > 1.0  # the jump
    assert blended.diff().abs().max() < 0.05


@pytest.mark.long  # (tens of seconds: the long checks, which CI runs too)
def test_filtered_cart_pole_under_random_forces_keeps_the_clf_with_dopri5():
    """The measurement the docs quote: uniform random forces, 32 lanes x 60 steps, the env's dopri5."""
    env = make_env("cart_pole", num_envs=32, action="torque", safety_filter=0.0)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    lo, hi = env.base_env.system.param_low, env.base_env.system.param_high
    violations = 0
    for _ in range(60):
        td["action"] = lo + (hi - lo) * torch.rand(32, 1, dtype=torch.float64, generator=gen)
        td, root = env.step_and_maybe_reset(td)
        violations += int(td["next", "lyapunov_violation"].sum())
        td = root
    totals = [t for t in env.transform if hasattr(t, "totals")][0].totals
    assert violations == 0 and totals["infeasible"] == 0 and totals["interventions"] > 1000
