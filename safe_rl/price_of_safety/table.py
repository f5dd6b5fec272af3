"""The price-of-safety table of ``safe-rl bound``: every bound of :mod:`safe_rl.price_of_safety.bounds` for one system.

:func:`price_of_safety` computes, in order: the closed-form rows (double integrator) and the
energy bound (pendulum); the best constant parameter of the safe family; the global
time-optimal swing-up by the extremal scan; its multiple-shooting cross-check (best of several
starts); the zero-order-hold optimum at the system's decision rate; and the best state-dependent
policy of the safe family by rollout. Each expensive row is cached (see :mod:`safe_rl.price_of_safety.bounds`).

Each row computes within a time budget (``budget`` seconds; by default only for a system outside
the package, whose cost nobody has measured): a row that runs out of it, or whose computation
raises, is a ``failed`` row saying why in one line, and the table goes on. For such a system the
multiple-shooting rows (minutes on some systems) are not run unless asked (``shooting=True``,
``safe-rl bound --cross-check``): a ``skipped`` row says so.

Examples:
    >>> import os, tempfile
    >>> os.environ["SAFE_RL_CACHE"] = tempfile.mkdtemp()
    >>> from safe_rl.price_of_safety import price_of_safety
    >>> rows = price_of_safety("pendulum", time_optimal=False, family_values=5)  # the cheap rows, a few seconds
    >>> [r.key for r in rows]
    ['energy_lower_bound', 'best_constant', 'safe_family']
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import signal
import threading
import time
from typing import Callable, Iterator

import numpy as np

from safe_rl.price_of_safety.bounds import Bound, best_constant_parameter, time_optimal_bounds
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.price_of_safety.result_cache import ResultCache, computation_key
from safe_rl.systems.base import ControlAffineSystem

#: the time budget of each row for a system outside the package, in seconds (``safe-rl bound
#: --budget``): the three rows run by default then end within a couple of minutes
USER_SYSTEM_BUDGET = 35.0
#: SLSQP iterations of each start of the multiple-shooting cross-check
SHOOTING_ITERATIONS = 500


def is_builtin(system: ControlAffineSystem) -> bool:
    """Whether ``system`` is one of the package's own (its rows' cost is known and they are cached)."""
    return type(system).__module__.partition(".")[0] == "safe_rl"


def default_integrator(system: ControlAffineSystem) -> IntegratorConfig:
    """What training uses: RK4, 40 substeps per decision, in C where the system supplies it.

    A system outside the package without a C closed loop integrates with the eager ``dopri5``
    instead: adaptive, so no substep count has to be guessed for a system nobody has measured,
    and the cheapest choice when nothing is compiled (as in
    :meth:`~safe_rl.training.config.ExperimentConfig.quick`).
    """
    native = system.native_system() is not None
    if not native and not is_builtin(system):
        return IntegratorConfig(method="dopri5")
    return IntegratorConfig(method="rk4", substeps=40, chunk=40, native=native)


class OutOfTime(BaseException):
    """A row's time budget ran out (a ``BaseException``, so that no ``except Exception`` in the
    computation swallows it)."""


@contextlib.contextmanager
def time_budget(seconds: float | None) -> Iterator[None]:
    """Raise :class:`OutOfTime` in the code inside after ``seconds`` (``None``: no limit).

    An interval timer's signal interrupts the computation at its next Python bytecode, so this
    works only in the main thread of a platform with ``signal.setitimer``; elsewhere the code
    runs without a limit. The previous handler and timer are restored.
    """
    if (seconds is None or threading.current_thread() is not threading.main_thread()
            or not hasattr(signal, "setitimer")):
        yield
        return

    def expire(_signum, _frame):
        raise OutOfTime

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _one_line(text: str, limit: int = 300) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


EXTREMAL_LABEL = "time-optimal, |u| ≤ u_max only, extremal scan"
SHOOTING_LABEL = "time-optimal, |u| ≤ u_max only, multiple shooting"
FAMILY_LABEL = "best policy of the safe family found (w chosen per decision)"


def _hold_label(system: ControlAffineSystem) -> str:
    return f"time-optimal at {1 / system.decision_interval:g} Hz (torque held per decision), |u| ≤ u_max only"


def _key(system: ControlAffineSystem, row: str, **settings) -> dict | None:
    """Everything ``row`` runs through: this module and what it imports, the system, the settings
    (see :func:`~safe_rl.price_of_safety.result_cache.computation_key`)."""
    return computation_key(row, system, modules=(__name__,), **settings)


def _extremal_row(system, cache, use_cache, run, horizon, directions) -> tuple[Bound, dict]:
    from safe_rl.price_of_safety.extremals import time_optimal_by_extremals

    def compute():
        return dataclasses.asdict(time_optimal_by_extremals(system, directions=directions, horizon=horizon))

    r = cache.get_or_compute(_key(system, "extremals", horizon=horizon, directions=directions),
                             lambda: run(compute), use_cache)
    if not math.isfinite(r["end_time"]):
        return Bound(EXTREMAL_LABEL, math.inf, "failed",
                     f"no extremal of {r['directions']} entered the goal within {horizon:.4g} s", "time_optimal"), r
    confirmed = abs(r["replayed_time"] - r["end_time"]) <= 0.01 * r["end_time"]
    kind = ("global optimum" if r["exhaustive"] else "achieved") if confirmed else "unconfirmed"
    fan = (f"dense fan of {r['directions']} costate directions" if r["exhaustive"]
           else f"{r['directions']} sampled costate directions (not exhaustive)")
    detail = (f"Pontryagin extremals, {fan}, {r['entered']} entered before the fastest basins were known; "
              f"bang-bang, {len(r['switch_times'])} switches;"
              f" solve_ivp replay of the arcs {r['replayed_time']:.4f} s"
              + ("" if confirmed else " (the replay does not confirm the scan's entry)"))
    return Bound(EXTREMAL_LABEL, r["end_time"], kind, detail, "time_optimal"), r


def _cross_check_row(system, cache, use_cache, run, extremal: dict, w_best: float, intervals: int | None) -> Bound:
    from safe_rl.price_of_safety.time_optimal import bang_bang_seed, minimum_time_solve

    n = intervals or max(100, int(round(extremal["end_time"] / system.decision_interval)))

    def compute():
        starts = {}
        seed = bang_bang_seed(system, extremal["switch_times"], extremal["torques"], extremal["end_time"], n)
        starts["fastest extremal"] = minimum_time_solve(system, seed=seed, max_iterations=SHOOTING_ITERATIONS)
        starts[f"safe controller w = {w_best:.4g}"] = minimum_time_solve(system, w_best, intervals=n,
                                                                         max_iterations=SHOOTING_ITERATIONS)
        return {name: dataclasses.asdict(r) for name, r in starts.items()}

    results = cache.get_or_compute(_key(system, "shooting", intervals=n, w=w_best, extremal=extremal["end_time"]),
                                   lambda: run(compute), use_cache)
    done = {k: v for k, v in results.items() if v["converged"]}
    if not done:
        return Bound(SHOOTING_LABEL, math.nan, "failed",
                     f"SLSQP converged from none of the {len(results)} starts within {SHOOTING_ITERATIONS} iterations: "
                     + "; ".join(f"{k}: {v['message']}" for k, v in results.items()), "time_optimal_cross_check")
    name = min(done, key=lambda k: done[k]["end_time"])
    t = done[name]["end_time"]
    gap = (t - extremal["end_time"]) / extremal["end_time"]
    each = ", ".join(f"{k}: {v['end_time']:.4f} s" if v["converged"] else f"{k}: failed" for k, v in results.items())
    return Bound(SHOOTING_LABEL, t, "achieved",
                 f"SLSQP, {n} torque intervals, best of {len(results)} starts ({each}); "
                 f"{100 * gap:+.3f} % against the extremal scan", "time_optimal_cross_check")


def _hold_row(system, cache, use_cache, run, extremal: dict) -> Bound:
    from safe_rl.price_of_safety.time_optimal import zero_order_hold_solve


    def compute():
        return dataclasses.asdict(zero_order_hold_solve(system, extremal["switch_times"], extremal["torques"],
                                                        extremal["end_time"]))

    r = cache.get_or_compute(_key(system, "hold", extremal=extremal["end_time"]), lambda: run(compute), use_cache)
    label = _hold_label(system)
    if not r["converged"]:
        return Bound(label, math.nan, "failed", r["message"], "zero_order_hold")
    return Bound(label, r["end_time"], "achieved",
                 f"multiple shooting on {r['intervals']} held torques, seeded by the extremal; a local optimum, "
                 f"never below the time-optimal row", "zero_order_hold")


def _family_row(system, cache, use_cache, run, integrator, w_best: float, values: int) -> Bound:
    from safe_rl.price_of_safety.safe_family import best_family_policy

    bases = sorted(set(np.linspace(system.param_low, system.param_high, 7).tolist())
                   | ({w_best} if math.isfinite(w_best) else set()))

    def compute():
        return dataclasses.asdict(best_family_policy(system, values=values, bases=bases, integrator=integrator))

    r = cache.get_or_compute(_key(system, "family", values=values, bases=bases,
                                  integrator=integrator), lambda: run(compute), use_cache)
    changed = sum(1 for w in r["params"] if abs(w - r["base_param"]) > 1e-12)
    return Bound(FAMILY_LABEL, r["end_time"], "achieved",
                 f"rollout over {r['values']} values with {len(bases)} constant base policies "
                 f"(never slower than the best of them); {len(r['params'])} decisions, {changed} differ from "
                 f"w = {r['base_param']:.4g}", "safe_family")


def price_of_safety(system_name: str, *, grid: int = 16, integrator: IntegratorConfig | None = None,
                    device: str = "cpu", shooting: bool | None = None, intervals: int | None = None,
                    directions: int | None = None, family_values: int = 17, time_optimal: bool = True,
                    cache: bool = True, budget: float | None | str = "auto",
                    progress: Callable[[str], None] | None = None, **system_kwargs) -> list[Bound]:
    """The rows ``safe-rl bound`` prints (see the module docstring).

    Args:
        system_name: a registered system.
        grid: constant parameters scanned before refinement.
        integrator: the env's integrator for the safe-family rows (default: :func:`default_integrator`).
        shooting: add the multiple-shooting cross-check and the zero-order-hold optimum (default:
            for the two-dimensional states of the package's own systems; the four-dimensional
            cart-pole takes minutes, a system of yours nobody has timed: a ``skipped`` row).
        intervals: torque intervals of the cross-check (default: at least 100).
        directions: costate directions of the extremal scan (default: 20000 in 2-D, else 4096).
        family_values: candidate values per decision of the rollout.
        time_optimal: compute the extremal scan and its checks (``False``: only the cheap rows).
        cache: reuse cached rows (``False``: recompute and overwrite them).
        budget: seconds each row may compute before it becomes a ``failed`` row (``None``: no
            limit; ``"auto"``: :data:`USER_SYSTEM_BUDGET` for a system outside the package, none
            for the package's own). Enforced in the main thread (see :func:`time_budget`).
        progress: called with a short message before and after each row.
    """
    table = PriceOfSafety(system_name, grid=grid, integrator=integrator, device=device, shooting=shooting,
                          intervals=intervals, directions=directions, family_values=family_values,
                          time_optimal=time_optimal, cache=cache, budget=budget, progress=progress,
                          **system_kwargs)
    for stage in table.stages():
        stage()
    return table.rows


class PriceOfSafety:
    """The rows of :func:`price_of_safety` (the same arguments), computed in stages.

    :meth:`stages` are callables to run in their order, each adding its rows to :attr:`rows`
    (the best constant parameter, which the others start from; the extremal scan; its
    multiple-shooting cross-check and the zero-order-hold optimum; the safe family's rollout):
    work that shares cores with something else (``safe-rl reproduce``) can run them at
    different times. :func:`price_of_safety` runs them one after the other.

    Examples:
        >>> table = PriceOfSafety("pendulum")
        >>> [stage.__name__ for stage in table.stages()]  # (running them: the module's example)
        ['best_constant', 'extremal_scan', 'cross_checks', 'safe_family']
        >>> [r.key for r in table.rows]  # the closed-form rows, before any stage has run
        ['energy_lower_bound']
    """

    def __init__(self, system_name: str, *, grid: int = 16, integrator: IntegratorConfig | None = None,
                 device: str = "cpu", shooting: bool | None = None, intervals: int | None = None,
                 directions: int | None = None, family_values: int = 17, time_optimal: bool = True,
                 cache: bool = True, budget: float | None | str = "auto",
                 progress: Callable[[str], None] | None = None, **system_kwargs) -> None:
        from safe_rl.systems.registry import make_system

        self.say = progress or (lambda _msg: None)
        self.system_name, self.system_kwargs = system_name, system_kwargs
        self.system = make_system(system_name, **system_kwargs)
        self.builtin = is_builtin(self.system)
        if budget == "auto":
            budget = None if self.builtin else USER_SYSTEM_BUDGET
        if budget is not None and not (isinstance(budget, (int, float)) and 0 < budget < math.inf):
            raise ValueError(f"budget must be a number of seconds > 0 or None, got {budget!r}")
        self.budget = budget
        self.grid, self.device, self.shooting, self.intervals = grid, device, shooting, intervals
        self.directions, self.family_values, self.time_optimal, self.cache = (directions, family_values,
                                                                              time_optimal, cache)
        self.integrator = integrator or default_integrator(self.system)
        self.store = ResultCache("bounds")
        #: the rows computed so far, in the table's order
        self.rows: list[Bound] = time_optimal_bounds(self.system)
        self.w = math.nan  # the best constant parameter (NaN until found, or where its row failed)
        self._t_const = math.inf  # its end-time (inf until found: the extremal scan's horizon falls back)
        self.extremal: dict | None = None  # the extremal scan's result, once computed

    def stages(self) -> list[Callable[[], None]]:
        """The computations, to be run once each, in this order (each later one reads what the
        earlier found)."""
        return [self.best_constant, self.extremal_scan, self.cross_checks, self.safe_family]

    # ---- helpers -----------------------------------------------------------------------------------
    def _run(self, compute: Callable):
        with time_budget(self.budget):
            return compute()

    def _row(self, stage: str, label: str, key: str, compute: Callable[[], Bound | tuple]):
        """``compute()`` within the budget; a ``failed`` row ``label`` instead if it runs out or raises."""
        budget = self.budget
        self.say(f"{stage} ..." + ("" if budget is None else f" (budget {budget:g} s)"))
        start = time.perf_counter()
        try:
            out = compute()
        except OutOfTime:
            out = Bound(label, math.nan, "failed", f"stopped at its time budget of {budget:g} s "
                        "(safe-rl bound --budget SECONDS gives it more)", key)
        except Exception as err:  # noqa: BLE001  (one row's failure is that row's, said in one line)
            out = Bound(label, math.nan, "failed", _one_line(f"{type(err).__name__}: {err}"), key)
        first = out[0] if isinstance(out, tuple) else out
        self.say(f"{stage}: {first.kind} in {time.perf_counter() - start:.1f} s")
        return out

    # ---- the stages --------------------------------------------------------------------------------
    def best_constant(self) -> None:
        """The best constant parameter of the safe family (the start of every later stage)."""
        sys_, grid = self.system, self.grid

        def compute() -> tuple[Bound, float]:
            w, t = self._run(lambda: best_constant_parameter(self.system_name, grid=grid, integrator=self.integrator,
                                                             device=self.device, **self.system_kwargs))
            return Bound(f"best constant parameter of the safe family (w = {w:.4g})", t, "achieved",
                         f"grid of {grid} over [{sys_.param_low:.4g}, {sys_.param_high:.4g}], refined",
                         "best_constant"), w

        const = self._row("best constant parameter", "best constant parameter of the safe family", "best_constant",
                          compute)
        const, self.w = const if isinstance(const, tuple) else (const, math.nan)  # NaN where the row failed
        self.rows.append(const)
        self._t_const = const.end_time if math.isfinite(self.w) else math.inf

    def extremal_scan(self) -> None:
        """The global time-optimal swing-up by the extremal scan (one control input)."""
        sys_ = self.system
        if not (self.time_optimal and sys_.control_dim == 1):
            return
        n_dirs = self.directions or (20000 if sys_.state_dim == 2 else 4096)
        t = self._t_const
        horizon = (t if math.isfinite(t) else sys_.max_steps * sys_.decision_interval) + 1.0
        scan = self._row(f"time-optimal: extremal scan ({n_dirs} directions)", EXTREMAL_LABEL, "time_optimal",
                         lambda: _extremal_row(sys_, self.store, self.cache, self._run, round(horizon, 6), n_dirs))
        row_, self.extremal = scan if isinstance(scan, tuple) else (scan, None)
        self.rows.append(row_)

    def cross_checks(self) -> None:
        """The extremal scan's multiple-shooting cross-check and the zero-order-hold optimum."""
        sys_, extremal, w = self.system, self.extremal, self.w
        if not (self.time_optimal and sys_.control_dim == 1):
            return
        wanted = self.shooting if self.shooting is not None else (self.builtin and sys_.state_dim == 2)
        if extremal is not None and math.isfinite(extremal["end_time"]) and wanted:
            self.rows.append(self._row("time-optimal: multiple-shooting cross-check", SHOOTING_LABEL,
                                       "time_optimal_cross_check",
                                       lambda: _cross_check_row(sys_, self.store, self.cache, self._run, extremal, w,
                                                                self.intervals))
                             if math.isfinite(w) else Bound(SHOOTING_LABEL, math.nan, "failed", "needs the best "
                                                            "constant parameter (a start of the solve), whose row "
                                                            "failed", "time_optimal_cross_check"))
            self.rows.append(self._row("time-optimal with the torque held per decision", _hold_label(sys_),
                                       "zero_order_hold",
                                       lambda: _hold_row(sys_, self.store, self.cache, self._run, extremal)))
        elif not wanted and self.shooting is None and not self.builtin and sys_.state_dim == 2:
            self.say("time-optimal: multiple shooting skipped for a system outside the package (--cross-check runs it)")
            self.rows.append(Bound(f"{SHOOTING_LABEL} (and the torque held per decision)", math.nan, "skipped",
                                   "not run by default for a system outside the package (minutes on some systems); "
                                   "safe-rl bound --cross-check runs it", "time_optimal_cross_check"))

    def safe_family(self) -> None:
        """The best state-dependent policy of the safe family, by rollout."""
        self.rows.append(self._row("best policy of the safe family (rollout)", FAMILY_LABEL, "safe_family",
                                   lambda: _family_row(self.system, self.store, self.cache, self._run,
                                                       self.integrator, self.w, self.family_values)))
