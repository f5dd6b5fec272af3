"""The price-of-safety table of ``safe-rl bound``: every bound of :mod:`safe_rl.bounds` for one system.

:func:`price_of_safety` computes, in order: the closed-form rows (double integrator) and the
energy bound (pendulum); the best constant parameter of the safe family; the global
time-optimal swing-up by the extremal scan; its multiple-shooting cross-check (best of several
starts); the zero-order-hold optimum at the system's decision rate; and the best state-dependent
policy of the safe family by rollout. Each expensive row is cached (see :mod:`safe_rl.bounds`).

Examples:
    >>> import os, tempfile
    >>> os.environ["SAFE_RL_CACHE"] = tempfile.mkdtemp()
    >>> from safe_rl.price_of_safety import price_of_safety
    >>> rows = price_of_safety("pendulum", time_optimal=False)  # the cheap rows only
    >>> [r.key for r in rows]
    ['energy_lower_bound', 'best_constant', 'safe_family']
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np

from safe_rl.bounds import Bound, best_constant_parameter, time_optimal_bounds
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.result_cache import ResultCache, computation_key
from safe_rl.systems.base import ControlAffineSystem

def default_integrator(system: ControlAffineSystem) -> IntegratorConfig:
    """What training uses: RK4, 40 substeps per decision, in C where the system supplies it."""
    return IntegratorConfig(method="rk4", substeps=40, chunk=40, native=system.native_system() is not None)


def _key(system: ControlAffineSystem, row: str, **settings) -> dict | None:
    """Everything ``row`` runs through: this module and what it imports, the system, the settings
    (see :func:`~safe_rl.result_cache.computation_key`)."""
    return computation_key(row, system, modules=(__name__,), **settings)


def _extremal_row(system, cache, use_cache, horizon, directions) -> tuple[Bound, dict]:
    from safe_rl.extremals import time_optimal_by_extremals

    def compute():
        return dataclasses.asdict(time_optimal_by_extremals(system, directions=directions, horizon=horizon))

    r = cache.get_or_compute(_key(system, "extremals", horizon=horizon, directions=directions), compute, use_cache)
    if not math.isfinite(r["end_time"]):
        return Bound("time-optimal, |u| ≤ u_max only, extremal scan", math.inf, "failed",
                     f"no extremal of {r['directions']} entered the goal within {horizon:.4g} s", "time_optimal"), r
    confirmed = abs(r["replayed_time"] - r["end_time"]) <= 0.01 * r["end_time"]
    kind = ("global optimum" if r["exhaustive"] else "achieved") if confirmed else "unconfirmed"
    fan = (f"dense fan of {r['directions']} costate directions" if r["exhaustive"]
           else f"{r['directions']} sampled costate directions (not exhaustive)")
    detail = (f"Pontryagin extremals, {fan}, {r['entered']} entered; bang-bang, {len(r['switch_times'])} switches;"
              f" solve_ivp replay of the arcs {r['replayed_time']:.4f} s"
              + ("" if confirmed else " (the replay does not confirm the scan's entry)"))
    return Bound("time-optimal, |u| ≤ u_max only, extremal scan", r["end_time"], kind, detail, "time_optimal"), r


def _cross_check_row(system, cache, use_cache, extremal: dict, w_best: float, intervals: int | None) -> Bound:
    from safe_rl.time_optimal import bang_bang_seed, minimum_time_solve

    n = intervals or max(100, int(round(extremal["end_time"] / system.decision_interval)))

    def compute():
        starts = {}
        seed = bang_bang_seed(system, extremal["switch_times"], extremal["torques"], extremal["end_time"], n)
        starts["fastest extremal"] = minimum_time_solve(system, seed=seed, max_iterations=500)
        starts[f"safe controller w = {w_best:.4g}"] = minimum_time_solve(system, w_best, intervals=n,
                                                                         max_iterations=500)
        return {name: dataclasses.asdict(r) for name, r in starts.items()}

    results = cache.get_or_compute(_key(system, "shooting", intervals=n, w=w_best, extremal=extremal["end_time"]),
                                   compute, use_cache)
    done = {k: v for k, v in results.items() if v["converged"]}
    if not done:
        return Bound("time-optimal, |u| ≤ u_max only, multiple shooting", math.nan, "failed",
                     "no start converged: " + "; ".join(f"{k}: {v['message']}" for k, v in results.items()),
                     "time_optimal_cross_check")
    name = min(done, key=lambda k: done[k]["end_time"])
    t = done[name]["end_time"]
    gap = (t - extremal["end_time"]) / extremal["end_time"]
    each = ", ".join(f"{k}: {v['end_time']:.4f} s" if v["converged"] else f"{k}: failed" for k, v in results.items())
    return Bound("time-optimal, |u| ≤ u_max only, multiple shooting", t, "achieved",
                 f"SLSQP, {n} torque intervals, best of {len(results)} starts ({each}); "
                 f"{100 * gap:+.3f} % against the extremal scan", "time_optimal_cross_check")


def _hold_row(system, cache, use_cache, extremal: dict) -> Bound:
    from safe_rl.time_optimal import zero_order_hold_solve

    hz = 1 / system.decision_interval

    def compute():
        return dataclasses.asdict(zero_order_hold_solve(system, extremal["switch_times"], extremal["torques"],
                                                        extremal["end_time"]))

    r = cache.get_or_compute(_key(system, "hold", extremal=extremal["end_time"]), compute, use_cache)
    label = f"time-optimal at {hz:g} Hz (torque held per decision), |u| ≤ u_max only"
    if not r["converged"]:
        return Bound(label, math.nan, "failed", r["message"], "zero_order_hold")
    return Bound(label, r["end_time"], "achieved",
                 f"multiple shooting on {r['intervals']} held torques, seeded by the extremal; a local optimum, "
                 f"never below the time-optimal row", "zero_order_hold")


def _family_row(system, cache, use_cache, integrator, w_best: float, values: int) -> Bound:
    from safe_rl.safe_family import best_family_policy

    bases = sorted(set(np.linspace(system.param_low, system.param_high, 7).tolist()) | {w_best})

    def compute():
        return dataclasses.asdict(best_family_policy(system, values=values, bases=bases, integrator=integrator))

    r = cache.get_or_compute(_key(system, "family", values=values, bases=bases,
                                  integrator=integrator), compute, use_cache)
    changed = sum(1 for w in r["params"] if abs(w - r["base_param"]) > 1e-12)
    return Bound("best policy of the safe family found (w chosen per decision)", r["end_time"], "achieved",
                 f"rollout over {r['values']} values with {len(bases)} constant base policies "
                 f"(never slower than the best of them); {len(r['params'])} decisions, {changed} differ from "
                 f"w = {r['base_param']:.4g}", "safe_family")


def price_of_safety(system_name: str, *, grid: int = 16, integrator: IntegratorConfig | None = None,
                    device: str = "cpu", shooting: bool | None = None, intervals: int | None = None,
                    directions: int | None = None, family_values: int = 17, time_optimal: bool = True,
                    cache: bool = True,
                    progress: Callable[[str], None] | None = None, **system_kwargs) -> list[Bound]:
    """The rows ``safe-rl bound`` prints (see the module docstring).

    Args:
        system_name: a registered system.
        grid: constant parameters scanned before refinement.
        integrator: the env's integrator for the safe-family rows (default: :func:`default_integrator`).
        shooting: add the multiple-shooting cross-check and the zero-order-hold optimum (default:
            for two-dimensional states; the four-dimensional cart-pole takes minutes).
        intervals: torque intervals of the cross-check (default: at least 100).
        directions: costate directions of the extremal scan (default: 20000 in 2-D, else 4096).
        family_values: candidate values per decision of the rollout.
        time_optimal: compute the extremal scan and its checks (``False``: only the cheap rows).
        cache: reuse cached rows (``False``: recompute and overwrite them).
        progress: called with a short message before each stage.
    """
    from safe_rl.systems.registry import make_system

    say = progress or (lambda _msg: None)
    sys_ = make_system(system_name, **system_kwargs)
    integrator = integrator or default_integrator(sys_)
    store = ResultCache("bounds")
    rows = time_optimal_bounds(sys_)
    say("best constant parameter")
    w, t = best_constant_parameter(system_name, grid=grid, integrator=integrator, device=device, **system_kwargs)
    rows.append(Bound(f"best constant parameter of the safe family (w = {w:.4g})", t, "achieved",
                      f"grid of {grid} over [{sys_.param_low:.4g}, {sys_.param_high:.4g}], refined", "best_constant"))
    if time_optimal and sys_.control_dim == 1:
        n_dirs = directions or (20000 if sys_.state_dim == 2 else 4096)
        horizon = (t if math.isfinite(t) else sys_.max_steps * sys_.decision_interval) + 1.0
        say(f"time-optimal: extremal scan ({n_dirs} directions)")
        row, extremal = _extremal_row(sys_, store, cache, round(horizon, 6), n_dirs)
        rows.append(row)
        if (shooting if shooting is not None else sys_.state_dim == 2) and math.isfinite(extremal["end_time"]):
            say("time-optimal: multiple-shooting cross-check")
            rows.append(_cross_check_row(sys_, store, cache, extremal, w, intervals))
            say("time-optimal with the torque held per decision")
            rows.append(_hold_row(sys_, store, cache, extremal))
    say("best policy of the safe family (rollout)")
    rows.append(_family_row(sys_, store, cache, integrator, w, family_values))
    return rows
