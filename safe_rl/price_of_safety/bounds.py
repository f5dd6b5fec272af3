"""The price of safety: how fast any controller could be, against the safe families.

From the start state to the goal, per system (:func:`price_of_safety`, ``safe-rl bound``):

* **time-optimal** under the torque bound alone (no CLF), to the *global* optimum: the scan of
  Pontryagin extremals in :mod:`safe_rl.price_of_safety.extremals` (every extremal from the start is fixed by
  one costate direction; for a two-dimensional state a dense fan of them covers every
  candidate), cross-checked by a multi-start multiple-shooting solve
  (:mod:`safe_rl.price_of_safety.time_optimal`, seeded by the fastest extremals and by the safe controller);
  for the double integrator also the closed form; for the pendulum also a rigorous energy
  lower bound (:func:`pendulum_energy_lower_bound`);
* the same with the torque held for each **decision interval** (the agent decides at 4 Hz):
  :func:`safe_rl.price_of_safety.time_optimal.zero_order_hold_solve`;
* the **best policy of the safe family**: state-dependent ``w`` per decision, by rollout
  (:mod:`safe_rl.price_of_safety.safe_family`), the ceiling for every learner;
* the **best constant parameter** of the family (a batched scan of ``w``, then refinement);
* the learners' last-trial end-times from training records (``safe-rl bound --records``).

The expensive rows are cached as JSON under ``~/.cache/safe_rl/bounds``
(:mod:`safe_rl.price_of_safety.result_cache`; ``$SAFE_RL_CACHE`` moves it), keyed by everything a row
runs through (the system, the settings, the code and C sources, the versions).

Examples:
    >>> from safe_rl.price_of_safety.bounds import double_integrator_time_optimal
    >>> from safe_rl.systems import DoubleIntegrator
    >>> b = double_integrator_time_optimal(DoubleIntegrator(goal_radius=1e-9))
    >>> round(b["to_origin"], 6), round(b["to_goal"], 6)
    (2.0, 2.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import minimize_scalar

from safe_rl.envs.factory import make_env
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems.base import ControlAffineSystem
from safe_rl.systems.double_integrator import DoubleIntegrator, minimum_time_to_origin
from safe_rl.systems.pendulum import Pendulum


@dataclass
class Bound:
    """One row of the price-of-safety table."""

    label: str
    end_time: float  # seconds
    kind: str  # "exact", "global optimum", "lower bound", "achieved", "failed"
    detail: str = ""
    #: what the row is, for programs: time_optimal, time_optimal_cross_check, time_optimal_closed_form,
    #: energy_lower_bound, zero_order_hold, safe_family, best_constant, learner
    key: str = ""


# ---- double integrator: bang-bang with one switch, exactly ----------------------------------------
def _first_entry(p: float, v: float, u: float, radius: float, horizon: float) -> float:
    """Earliest ``τ ∈ [0, horizon]`` with ``p(τ)² + v(τ)² ≤ r²`` on the arc ``p̈ = u`` (inf if none)."""
    if p * p + v * v <= radius * radius:
        return 0.0
    # p(τ) = p + vτ + uτ²/2, v(τ) = v + uτ: the squared distance is a quartic in τ
    pos = np.polynomial.Polynomial([p, v, 0.5 * u])
    vel = np.polynomial.Polynomial([v, u])
    quartic = pos**2 + vel**2 - radius**2
    roots = quartic.roots()
    real = sorted(r.real for r in roots if abs(r.imag) < 1e-9 and -1e-12 <= r.real <= horizon)
    return max(real[0], 0.0) if real else math.inf


def double_integrator_time_optimal(system: DoubleIntegrator) -> dict:
    """Minimum times from the start state under ``|u| ≤ u_max``: to the origin and to the goal ball.

    To the origin the closed form applies. To the ball ``‖x‖ ≤ r`` the optimal control is
    still bang-bang with at most one switch (a linear system with real eigenvalues and a
    convex target), so the minimum is taken over the switch time: for each switch the entry
    time is the earliest root of a quartic, and the best switch is refined by a bounded
    scalar search. As ``r → 0`` it tends to the closed form (tested).
    """
    prm = system.params
    p0, v0, u_max, r = prm.start_position, 0.0, prm.u_max, prm.goal_radius
    t_origin = minimum_time_to_origin(p0, v0, u_max)
    first = -u_max if p0 + v0 * abs(v0) / (2 * u_max) > 0 else u_max
    horizon = 2 * t_origin + 1.0

    def total(t1: float) -> float:  # finite everywhere (a switch that never arrives costs 10 horizons)
        early = _first_entry(p0, v0, first, r, t1)
        if early < math.inf:
            return early
        p1, v1 = p0 + v0 * t1 + 0.5 * first * t1 * t1, v0 + first * t1
        return min(t1 + _first_entry(p1, v1, -first, r, horizon), 10 * horizon)

    grid = np.linspace(0.0, t_origin, 2001)
    values = np.array([total(t) for t in grid])
    k = int(np.argmin(values))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    res = minimize_scalar(total, bounds=(lo, hi), method="bounded", options={"xatol": 1e-12})
    best = min(float(values[k]), float(res.fun))
    return {"to_origin": t_origin, "to_goal": best}


# ---- pendulum: an energy lower bound ------------------------------------------------------------
def pendulum_energy_lower_bound(system: Pendulum) -> float:
    """A time no controller with ``|u| ≤ u_max`` can beat, from rest at the bottom to ``M_top``.

    With ``M = (g/l)(1 + cos θ) + ½θ̇²`` and ``b = 1/(m l²)``, ``dM/dt = b·θ̇·u ≤ b·u_max·|θ̇|``
    and ``|θ̇| ≤ √(2M)``, so ``d√M/dt ≤ b·u_max/√2`` and ``T ≥ √(2·M_top) / (b·u_max)``
    (the goal ball's energy deficit is neglected, which only lowers the bound further by a
    negligible ``O(r²)``; we subtract it to stay rigorous). It ignores that ``|θ̇|`` is far
    below ``√(2M)`` near the bottom of each swing, so it is loose: the best safe controller
    takes about twice as long.
    """
    prm = system.params
    b = 1.0 / (prm.mass * prm.length**2)
    a = prm.gravity / prm.length
    r = prm.goal_radius
    # least energy inside the goal ball: M ≥ a(1 + cos r) ≥ M_top − a r²/2
    m_goal = max(system.energy_top - 0.5 * a * r * r, 0.0)
    return math.sqrt(2 * m_goal) / (b * prm.u_max)


# ---- best constant parameter -------------------------------------------------------------------
def constant_parameter_end_times(system: str, values: list[float], *, integrator: IntegratorConfig | None = None,
                                 device: str = "cpu", until_first: bool = False, **system_kwargs) -> list[float]:
    """End-time of one trial per ``w`` in ``values``, all as lanes of one env (NaN if truncated).

    ``until_first``: stop at the first decision in which some lane arrives (the others are NaN):
    enough to find the fastest.
    """
    from safe_rl.evaluation import parameter_steps, trial_end_times

    env = make_env(system, num_envs=len(values), integrator=integrator, device=device, **system_kwargs)
    action = torch.tensor(values, dtype=env.base_env.dtype, device=device).unsqueeze(-1)
    end, _ = trial_end_times(parameter_steps(env, action), until_first=until_first)
    return end.tolist()


def best_constant_parameter(system: str, *, grid: int = 16, integrator: IntegratorConfig | None = None,
                            device: str = "cpu", **system_kwargs) -> tuple[float, float]:
    """``(w*, end_time)``: the fastest constant parameter (grid scan, then bounded refinement)."""
    from safe_rl.systems.registry import make_system

    sys_ = make_system(system, **system_kwargs)

    def fastest(values: list[float]) -> tuple[float, float]:  # truncated trials count as infinitely slow
        times = np.array(constant_parameter_end_times(system, values, integrator=integrator, device=device,
                                                      until_first=True, **system_kwargs))
        times = np.where(np.isnan(times), np.inf, times)
        k = int(np.argmin(times))
        return values[k], float(times[k])

    values = np.linspace(sys_.param_low, sys_.param_high, grid).tolist()
    w, t = fastest(values)
    k = values.index(w)
    w_fine, t_fine = fastest(np.linspace(values[max(k - 1, 0)], values[min(k + 1, grid - 1)], grid).tolist())
    return (float(w_fine), t_fine) if t_fine <= t else (float(w), t)


def time_optimal_bounds(system: ControlAffineSystem) -> list[Bound]:
    """The torque-bound-only rows this package knows how to compute for ``system``."""
    if isinstance(system, DoubleIntegrator):
        b = double_integrator_time_optimal(system)
        return [Bound("time-optimal, |u| ≤ u_max only (to the goal ball, closed form)", b["to_goal"], "exact",
                      "bang-bang, one switch", "time_optimal_closed_form"),
                Bound("time-optimal, |u| ≤ u_max only (to the origin, closed form)", b["to_origin"], "exact",
                      "(v + 2·√(u·p + v²/2)) / u", "time_optimal_to_origin")]
    if isinstance(system, Pendulum):
        return [Bound("any controller, |u| ≤ u_max only, energy bound", pendulum_energy_lower_bound(system),
                      "lower bound", "energy: d√M/dt ≤ u_max/√2", "energy_lower_bound")]
    return []


