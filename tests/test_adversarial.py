"""Adversarial safety: every system × mode × adversary, from the start and from certified states.

The claim under test: in parameter mode every action keeps ``L`` from rising (beyond the audit's
tolerance) from any state of the start's level set, and in filtered torque mode wherever the filter
is feasible. A small budget runs in the quick suite; the ``long`` checks run a larger one and the
largest. Every combination is one the claim covers (the cart-pole's default force bound is proved
to leave no state of its level set without an admissible force,
:mod:`safe_rl.systems.cart_pole_feasibility`). Counts of violations and of ``filter_infeasible``
steps are printed (``-s``).
"""

from __future__ import annotations

import math
import zlib

import pytest
import torch

import safe_rl
from safe_rl.integration.integrator import IntegratorConfig

SYSTEMS = ["pendulum", "double_integrator", "cart_pole"]
ADVERSARIES = ["nan", "inf", "huge", "subnormal", "alternating", "uniform"]
CASES = [pytest.param(system, mode, start, id=f"{system}-{mode}-{start}",
                      # (the cart-pole's torque cases integrate eagerly for a while: in the full suite)
                      marks=[pytest.mark.slow] if (system, mode) == ("cart_pole", "torque") else [])
         for system in SYSTEMS for mode in ("parameter", "torque") for start in ("start", "level_set")]


def _actions(adversary: str, lanes: int, step: int, low: float, high: float, gen: torch.Generator):
    if adversary == "nan":
        return torch.full((lanes, 1), math.nan, dtype=torch.float64)
    if adversary == "inf":
        return torch.full((lanes, 1), math.inf if step % 2 else -math.inf, dtype=torch.float64)
    if adversary == "huge":
        return torch.full((lanes, 1), 1e300 if step % 3 else -1e300, dtype=torch.float64)
    if adversary == "subnormal":
        return torch.full((lanes, 1), 5e-324 if step % 2 else -5e-324, dtype=torch.float64)
    if adversary == "alternating":
        return torch.full((lanes, 1), high if step % 2 else low, dtype=torch.float64)
    return low + (high - low) * torch.rand(lanes, 1, dtype=torch.float64, generator=gen)


def _level_set_states(env, lanes: int, gen: torch.Generator) -> torch.Tensor:
    """States with ``L ≤ L(start)`` by rejection sampling: for the cart-pole from the box proved to
    hold its whole level set, otherwise from the feature box (the pendulum's level set is every
    state, so a box samples part of it)."""
    from safe_rl.systems import CartPole
    from safe_rl.systems.cart_pole_feasibility import enclosing_box

    system = env.base_env.system
    inner = getattr(system, "system", system)
    level = inner.certified_level
    if isinstance(inner, CartPole):
        low, high = enclosing_box(inner, level)
    else:
        low = torch.tensor([lo for lo, _ in inner.feature_box], dtype=torch.float64)
        high = torch.tensor([hi for _, hi in inner.feature_box], dtype=torch.float64)
    found = []
    while sum(len(f) for f in found) < lanes:
        x = low + (high - low) * torch.rand(4096, len(low), dtype=torch.float64, generator=gen)
        found.append(x[inner.lyapunov(x) <= level])
    return torch.cat(found)[:lanes]


def _run(system: str, mode: str, start: str, adversary: str, lanes: int, steps: int) -> tuple[int, int, int]:
    """(violations, infeasible steps, lane-steps)."""
    integrator = IntegratorConfig(method="rk4", substeps=40, chunk=40, native=system == "pendulum")
    if (system, mode) == ("cart_pole", "torque"):  # the env's default: the blended filter is C¹, dopri5 resolves it
        integrator = IntegratorConfig()
    kwargs = {"action": "torque", "safety_filter": 0.0} if mode == "torque" else {}
    env = safe_rl.make_env(system, num_envs=lanes, integrator=integrator, **kwargs)
    base = env.base_env.system
    low, high = base.param_low, base.param_high
    gen = torch.Generator().manual_seed(zlib.crc32(f"{system}/{mode}/{start}/{adversary}".encode()))
    td = env.reset()
    if start == "level_set":
        td["observation"] = _level_set_states(env, lanes, gen)
    violations = infeasible = 0
    for k in range(steps):
        td["action"] = _actions(adversary, lanes, k, low, high, gen)
        td, td_next = env.step_and_maybe_reset(td)
        nxt = td["next"]
        violations += int(nxt["lyapunov_violation"].sum())
        assert not nxt["outside_certified_set"].any()  # every state sampled lies in the certified set
        if "filter_infeasible" in nxt.keys():
            infeasible += int(nxt["filter_infeasible"].sum())
        assert torch.isfinite(nxt["observation"]).all()
        td = td_next
    return violations, infeasible, lanes * steps


@pytest.mark.parametrize("system,mode,start", CASES)
def test_no_lyapunov_rise_under_any_adversary(system, mode, start):
    steps = 5 if (system, mode) == ("cart_pole", "torque") else 8  # (eager dopri5: its cost is its attempts)
    totals = [_run(system, mode, start, a, lanes=8, steps=steps) for a in ADVERSARIES]
    violations, infeasible, lane_steps = (sum(t[i] for t in totals) for i in range(3))
    print(f"{system} {mode} {start}: {violations} violations, {infeasible} infeasible in {lane_steps} lane-steps")
    assert infeasible == 0  # the pendulum's and double integrator's filters are feasible everywhere
    assert violations == 0


@pytest.mark.long  # (a larger budget per case: with the long checks, which CI runs too)
@pytest.mark.parametrize("system,mode,start", CASES)
def test_no_lyapunov_rise_under_any_adversary_long(system, mode, start):
    # the cart-pole's filtered torque runs the eager dopri5, whose cost is its step attempts, not its
    # lanes: fewer steps there (the long check has more of everything)
    lanes, steps = (96, 6) if (system, mode) == ("cart_pole", "torque") else (128, 15)
    totals = [_run(system, mode, start, a, lanes=lanes, steps=steps) for a in ADVERSARIES]
    violations, infeasible, lane_steps = (sum(t[i] for t in totals) for i in range(3))
    print(f"{system} {mode} {start}: {violations} violations, {infeasible} infeasible in {lane_steps} lane-steps")
    assert violations == 0 and infeasible == 0


#: lanes and steps per adversary of the long check: 6 adversaries x the 12 cases (3 systems x 2
#: modes x 2 starts) x 2048 lanes x 42 steps = 6.2 M lane-steps
LONG_LANES, LONG_STEPS = 2048, 42


@pytest.mark.long
def test_five_million_adversarial_lane_steps_without_a_rise():
    """Every system x mode x start, every adversary: ≥ 5 million lane-steps, 0 rises."""
    lane_steps = 0
    for case in CASES:
        system, mode, start = case.values
        totals = [_run(system, mode, start, a, lanes=LONG_LANES, steps=LONG_STEPS) for a in ADVERSARIES]
        violations, infeasible, steps = (sum(t[i] for t in totals) for i in range(3))
        print(f"{system} {mode} {start}: {violations} violations, {infeasible} infeasible in {steps} lane-steps")
        lane_steps += steps
        assert violations == 0 and infeasible == 0, (system, mode, start)
    assert lane_steps >= 5_000_000
