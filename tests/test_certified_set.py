"""The bounded certified set, and integration that ends a hopeless lane instead of hanging.

Claims under test:

* every system's certified set is bounded: far states (``θ̇ = ±1e60`` for the pendulum, whose
  ``L = M_top − M`` falls without bound) are never called certified, in the env, the training step
  and ``in_certified_set`` alike;
* the pendulum's energy cap is invariant: from states between ``M_top`` and the cap, every member
  of the family keeps the state in the set (the dissipation law lowers ``M``);
* a state no step size can integrate ends its lane NaN within a bounded number of attempts, lane
  by lane, for the torch and the native Dormand–Prince alike (equal to each other), and the other
  lanes of the batch are integrated as they are alone (to rounding).
"""

from __future__ import annotations

import math
import time

import pytest
import torch

import safe_rl
from safe_rl.integration import Integrator
from safe_rl.integration.dopri5 import MAX_ATTEMPTS, MIN_FACTOR, MIN_STEP, PACE_START, behind_pace, integrate_dopri5
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.integration.native import NativeDopri5
from safe_rl.systems import CartPole, DoubleIntegrator, Pendulum
from safe_rl.transforms.lyapunov_constraint import uncovered_step

SYSTEMS = {"pendulum": Pendulum, "double_integrator": DoubleIntegrator, "cart_pole": CartPole}
F64 = torch.float64


def _far_states(system, magnitude: float) -> torch.Tensor:
    """States with one non-periodic coordinate at ``±magnitude`` (the rest at the start)."""
    start = system.start_state(1, dtype=F64, device="cpu")[0]
    rows = []
    for i, period in enumerate(system.periods):
        if period is None:
            for sign in (1.0, -1.0):
                x = start.clone()
                x[i] = sign * magnitude
                rows.append(x)
    return torch.stack(rows)


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_the_certified_set_holds_the_start_and_no_far_or_non_finite_state(name):
    system = SYSTEMS[name]()
    assert bool(system.in_certified_set(system.start_state(3, dtype=F64, device="cpu")).all())
    for magnitude in (1e3, 1e60, 1e300):
        assert not bool(system.in_certified_set(_far_states(system, magnitude)).any()), magnitude
    bad = system.start_state(2, dtype=F64, device="cpu")
    bad[0, 0], bad[1, -1] = math.nan, math.inf
    assert not bool(system.in_certified_set(bad).any())
    assert system.certified_floor < system.certified_level


@pytest.mark.parametrize("name", list(SYSTEMS))
@pytest.mark.parametrize("mode", ["parameter", "torque"])
def test_a_step_from_a_far_state_is_flagged_and_counted(name, mode):
    """θ̇ = 1e60 used to pass both the audit and ``outside_certified_set`` (L = −5e119)."""
    kwargs = {"action": "torque", "safety_filter": 0.0} if mode == "torque" else {}
    env = safe_rl.make_env(name, num_envs=1, **kwargs)
    system = env.base_env.system
    far = _far_states(getattr(system, "system", system), 1e60)
    env = safe_rl.make_env(name, num_envs=len(far), **kwargs)
    td = env.reset()
    td["observation"] = far
    td["action"] = torch.full((len(far), 1), system.param_high, dtype=F64)
    started = time.monotonic()
    out = env.step(td)["next"]
    assert time.monotonic() - started < 30  # a hang would take minutes; the cost is bounded by attempts
    assert bool(out["outside_certified_set"].all())
    assert bool(uncovered_step(out).all())


def test_the_training_step_counts_a_far_state_as_uncovered():
    from safe_rl.envs.tensor_step import ConstrainedStep

    env = safe_rl.make_env("pendulum", num_envs=3)
    step = ConstrainedStep(env)
    x = torch.tensor([[-math.pi, 0.0], [0.0, 1e60], [0.0, -1e60]], dtype=F64)
    out = step(x, torch.zeros(3, 1, dtype=F64), torch.full((3, 1), 0.225, dtype=F64))
    assert out["outside_certified_set"].squeeze(-1).tolist() == [False, True, True]


@pytest.mark.parametrize("integrator", [IntegratorConfig(method="rk4", substeps=40, chunk=40, native=True),
                                        IntegratorConfig(method="dopri5", native=True)], ids=["rk4x40", "dopri5"])
def test_the_pendulums_energy_cap_is_invariant_under_every_w(integrator):
    p = Pendulum()
    gen = torch.Generator().manual_seed(7)
    n = 2000
    # energies spread over (M_top, cap]: the band just above the top and the cap itself included
    excess = torch.rand(n, generator=gen, dtype=F64) * (-p.certified_floor)
    excess[:200] = torch.rand(200, generator=gen, dtype=F64) * 1e-3
    excess[200:300] = -p.certified_floor
    theta = torch.rand(n, generator=gen, dtype=F64) * 2 * math.pi - math.pi
    potential = 1.0 + torch.cos(theta)  # g/l = 1
    speed = torch.sqrt(2 * (p.energy_top + excess - potential))
    sign = torch.where(torch.rand(n, generator=gen) < 0.5, -1.0, 1.0).to(F64)
    x = torch.stack((theta, sign * speed), -1)
    assert bool(p.in_certified_set(x, 1e-9).all())
    env = safe_rl.make_env("pendulum", num_envs=n, integrator=integrator)
    for w in (p.param_low, p.param_high, None):
        td = env.reset()
        td["observation"] = x
        action = torch.rand(n, 1, generator=gen, dtype=F64) * (p.param_high - p.param_low) + p.param_low
        td["action"] = action if w is None else torch.full((n, 1), w, dtype=F64)
        out = env.step(td)["next"]
        assert not bool(out["lyapunov_violation"].any())
        assert bool(p.in_certified_set(out["observation"], env.transform[0].tolerance).all())


# ---- integration that cannot proceed ends the lane, not the batch -----------------------------
def _pendulum_dopri5(p: Pendulum, max_attempts: int = MAX_ATTEMPTS, rtol: float = 1e-6, atol: float = 1e-9):
    def torch_fn(x, w):
        return integrate_dopri5(p.closed_loop_prepared, x, w, 0.25, event=p.goal_event, rtol=rtol, atol=atol,
                                max_attempts=max_attempts)
    return torch_fn, NativeDopri5(p.native_system(), 0.25, rtol=rtol, atol=atol, max_attempts=max_attempts)


def _equal_with_nan(a: torch.Tensor, b: torch.Tensor) -> bool:
    return bool(((a == b) | (torch.isnan(a) & torch.isnan(b))).all())


def test_an_error_no_step_can_meet_ends_the_lane_nan_in_torch_and_native_alike():
    """Tolerances of 1e-300 cannot be met by any step: the step shrinks to MIN_STEP and the lane ends."""
    p = Pendulum()
    x = torch.tensor([[-math.pi, 0.0], [1.0, 0.5]], dtype=F64)
    w = p.prepare_param(torch.full((2, 1), 0.225, dtype=F64))
    for fn in _pendulum_dopri5(p, rtol=1e-300, atol=1e-300):
        out = fn(x, w)
        assert bool(torch.isnan(out.x).all()) and not bool(out.hit.any())
        # the shrinks from duration/4 down to MIN_STEP (and the few first attempts), no more
        assert out.attempts <= math.ceil(math.log(0.25 / 4 / MIN_STEP, 1 / MIN_FACTOR)) + 3


def test_a_lane_that_spends_its_attempts_ends_nan_in_torch_and_native_alike():
    p = Pendulum()
    x = torch.tensor([[-math.pi, 0.0], [0.5, 0.1], [-2.0, 2.9]], dtype=F64)
    w = p.prepare_param(torch.full((3, 1), 0.225, dtype=F64))
    full = integrate_dopri5(p.closed_loop_prepared, x, w, 0.25, event=p.goal_event)
    torch_fn, native = _pendulum_dopri5(p, max_attempts=full.attempts - 1)  # the slowest lane runs out
    a, b = torch_fn(x, w), native(x, w)
    ended = torch.isnan(a.x).any(-1)
    # the slowest lane runs out (a lane that needs nearly all of a small budget also falls behind pace)
    assert bool(ended.any()) and torch.equal(torch.isnan(b.x).any(-1), ended)
    assert torch.equal(a.x[~ended], full.x[~ended])  # the others exactly as with the whole budget
    assert torch.allclose(a.x[~ended], b.x[~ended], atol=1e-12, rtol=0)


def test_the_pace_rule_spares_a_lane_that_advances_and_ends_one_that_crawls():
    t = torch.tensor([[0.0], [0.05], [0.2], [0.249]], dtype=F64)
    start = MAX_ATTEMPTS // PACE_START
    spent = torch.tensor([[start], [start + 1], [start * 9], [MAX_ATTEMPTS]])
    # at a tenth of the budget nothing is behind yet; past it a lane needs its share of the interval
    assert behind_pace(t, spent, 0.25, MAX_ATTEMPTS).squeeze(-1).tolist() == [False, False, True, True]
    assert not bool(behind_pace(torch.full((1, 1), 0.25, dtype=F64), torch.tensor([[MAX_ATTEMPTS]]), 0.25,
                                MAX_ATTEMPTS))


@pytest.mark.parametrize("magnitude", [1e3, 1e6, 1e10])
def test_a_crawling_lane_ends_after_a_tenth_of_the_budget(magnitude):
    """A cart-pole pole spinning at ω = ±magnitude admits only minute steps: it used to spend every
    attempt (seconds of a step); a lane beside it is integrated as alone."""
    cp = CartPole()
    start = cp.start_state(1, dtype=F64, device="cpu")
    x = start.repeat(3, 1)
    x[0, 3], x[1, 3] = magnitude, -magnitude
    w = cp.prepare_param(torch.full((3, 1), cp.param_high, dtype=F64))
    out = integrate_dopri5(cp.closed_loop_prepared, x, w, cp.decision_interval, event=cp.goal_event)
    alone = integrate_dopri5(cp.closed_loop_prepared, x[2:], w[2:], cp.decision_interval, event=cp.goal_event)
    assert bool(torch.isnan(out.x[:2]).all()) and torch.allclose(out.x[2:], alone.x, atol=1e-13, rtol=0)
    assert out.attempts <= MAX_ATTEMPTS // PACE_START + 1


@pytest.mark.parametrize(("tolerance", "ends"), [(1e-20, False), (1e-25, True)])
def test_pace_in_torch_and_native_alike(tolerance, ends):
    """Tolerances this tight make the pendulum's steps minute: at 1e-20 the lanes need most of the
    budget but keep pace and finish; at 1e-25 they crawl and end after a tenth of it."""
    p = Pendulum()
    x = torch.tensor([[0.5, 0.1], [-2.0, 2.9]], dtype=F64)
    w = p.prepare_param(torch.full((2, 1), 0.225, dtype=F64))
    a, b = (fn(x, w) for fn in _pendulum_dopri5(p, rtol=tolerance, atol=tolerance))
    assert abs(a.attempts - b.attempts) <= 2  # over hundreds of steps a rounding may move one
    if ends:
        assert bool(torch.isnan(a.x).all()) and bool(torch.isnan(b.x).all())
        assert a.attempts == MAX_ATTEMPTS // PACE_START + 1
    else:
        assert MAX_ATTEMPTS // 2 < a.attempts < MAX_ATTEMPTS  # far past the pace check's start
        assert torch.allclose(a.x, b.x, atol=1e-12, rtol=0) and bool(torch.isfinite(a.x).all())


def test_a_hopeless_lane_changes_nothing_for_the_others():
    """Cart-pole states of 1e60 used to run a step for minutes, then dopri5 raised for the whole batch."""
    cp = CartPole()
    start = cp.start_state(1, dtype=F64, device="cpu")
    x = torch.cat((start, _far_states(cp, 1e60), start + 0.1))
    w = cp.prepare_param(torch.full((len(x), 1), cp.param_high, dtype=F64))
    keep = torch.tensor([0, len(x) - 1])
    together = integrate_dopri5(cp.closed_loop_prepared, x, w, cp.decision_interval, event=cp.goal_event)
    alone = integrate_dopri5(cp.closed_loop_prepared, x[keep], w[keep], cp.decision_interval, event=cp.goal_event)
    assert torch.allclose(together.x[keep], alone.x, atol=1e-13, rtol=0)  # (batched rounding)
    assert bool(torch.isfinite(together.x[keep]).all()) and together.attempts <= MAX_ATTEMPTS


@pytest.mark.parametrize("name", list(SYSTEMS))
@pytest.mark.parametrize("mode", ["parameter", "torque"])
def test_the_shipped_systems_intervals_stay_well_inside_the_attempt_budget(name, mode, monkeypatch):
    """The budget is ten times what an interval spends: random w (or torques) from the start, with
    the torch dopri5 (the one whose cost is its attempts)."""
    import safe_rl.integration.integrator as integrator_module

    most = [0]
    original = integrator_module.integrate_dopri5

    def counting(*args, **kw):
        out = original(*args, **kw)
        most[0] = max(most[0], out.attempts)
        return out

    monkeypatch.setattr(integrator_module, "integrate_dopri5", counting)
    kwargs = {"action": "torque", "safety_filter": 0.0} if mode == "torque" else {}
    env = safe_rl.make_env(name, num_envs=8, integrator=IntegratorConfig(), **kwargs)
    system = env.base_env.system
    gen = torch.Generator().manual_seed(3)
    td = env.reset()
    for _ in range(12):
        td["action"] = system.param_low + (system.param_high - system.param_low) * torch.rand(
            8, 1, generator=gen, dtype=F64)
        td = env.step_and_maybe_reset(td)[1]
    assert 0 < most[0] and most[0] * 10 <= MAX_ATTEMPTS, most[0]
