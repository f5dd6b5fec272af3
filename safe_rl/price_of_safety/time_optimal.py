"""Time-optimal control under the torque bound alone, by direct multiple shooting (scipy SLSQP).

The question the price of safety asks: how fast could *any* controller bring the system from
the start to the goal if only ``low ≤ u ≤ high`` had to hold (no CLF)? :func:`minimum_time_solve`
transcribes it: ``N`` intervals of equal length ``T/N`` with a constant torque ``u_k`` each,
the states ``x_k`` at the nodes as free variables, RK4 substeps inside an interval (the env's
:func:`~safe_rl.integration.rk4.integrate_rk4`) as the continuity constraints
``x_{k+1} = Φ(x_k, u_k, T/N)``, the goal as the terminal constraint
``goal_event(x_N) ≤ 0``, and ``T`` as the objective. The first guess is the system's own safe
controller ``κ(·, w)``: its trial through the package's env gives the nodes and torques, so the
solve starts from a swing-up that already works and only has to make it faster.

The returned time is then checked independently: the piecewise-constant torque found is
replayed with ``solve_ivp`` (DOP853, tight tolerances) and the first entry into the goal is
reported. So ``end_time`` is achieved by a real torque-bounded controller (an upper bound on
the true minimum), and being a local solve it need not be the global optimum; with a lower
bound (the pendulum's energy argument in :mod:`safe_rl.price_of_safety.bounds`) it brackets the optimum.

Examples:
    >>> from safe_rl.systems import DoubleIntegrator
    >>> from safe_rl.price_of_safety.time_optimal import minimum_time_solve
    >>> r = minimum_time_solve(DoubleIntegrator(), w=0.311, intervals=10)  # a couple of seconds
    >>> r.converged, round(r.end_time, 2)  # exact (bang-bang, one switch): 1.9296 s
    (True, 1.93)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from scipy.integrate import solve_ivp
from scipy.optimize import minimize

from safe_rl.envs.factory import make_env
from safe_rl.evaluation import parameter_steps
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.integration.rk4 import integrate_rk4
from safe_rl.systems.base import ControlAffineSystem

#: fixed-step RK4 for the safe trial that seeds the guess: robust where a safe law chatters
SEED_INTEGRATOR = IntegratorConfig(method="rk4", substeps=20, chunk=20, compile=False)


@dataclass
class MinimumTimeResult:
    """A piecewise-constant torque and the time it takes to reach the goal."""

    end_time: float  # first entry into the goal when the torque is replayed (NaN if it never enters)
    transcribed_time: float  # T of the transcription (the replayed entry may come slightly earlier)
    torques: list[float]  # u_k on the N intervals of length transcribed_time / N
    converged: bool  # SLSQP succeeded and the replay enters the goal
    message: str
    seed_time: float  # the safe controller's own end-time, where the guess came from
    intervals: int


def _unwrap(states: np.ndarray, periods: tuple[float | None, ...]) -> np.ndarray:
    out = states.copy()
    for i, period in enumerate(periods):
        if period is not None:
            out[:, i] = np.unwrap(states[:, i], period=period)
    return out


def safe_seed(system: ControlAffineSystem, w: float, *, integrator: IntegratorConfig | None = None):
    """``(nodes, torques, end_time)`` of the safe trial ``κ(·, w)``, one node per decision (angles
    unwrapped), by :func:`safe_rl.evaluation.parameter_steps`; each torque is ``κ`` at its node
    under the parameter the env applied."""
    env = make_env(system, num_envs=1, integrator=integrator or SEED_INTEGRATOR)
    state = env.base_env.reset_tensors()["observation"]
    nodes, torques = [state[0].numpy().copy()], []
    for nxt in parameter_steps(env, torch.full((1, 1), float(w), dtype=env.base_env.dtype)):
        torques.append(float(system.controller(state, nxt["applied_param"])[0, 0]))
        state = nxt["observation"]
        nodes.append(state[0].numpy().copy())
    if bool(nxt["truncated"].any()):
        raise ValueError(f"the safe controller with w = {w} does not reach the goal within {len(torques)} decisions")
    return _unwrap(np.array(nodes), system.periods), np.array(torques), float(nxt["time"])


#: the forward-difference step of SLSQP's Jacobians (its default ``eps``)
SLSQP_STEP = float(np.sqrt(np.finfo(float).eps))


class _Transcription:
    """Variables ``z = (τ, u_0…u_{N−1}, x_1…x_N)``; continuity by RK4 substeps, batched over intervals.

    With ``hold=None`` the ``N`` intervals share the free total time ``τ = T`` equally; with a
    fixed ``hold`` (the agent's decision interval, a zero-order hold) the first ``N − 1`` last
    ``hold`` each and ``τ ∈ (0, hold]`` is the length of the last, so ``T = (N − 1)·hold + τ``.
    """

    def __init__(self, system: ControlAffineSystem, x0: np.ndarray, intervals: int, substeps: int,
                 hold: float | None = None) -> None:
        self.system, self.x0, self.n, self.substeps, self.hold = system, x0, intervals, substeps, hold
        self.dim = system.state_dim

    def split(self, z: np.ndarray):
        n, d = self.n, self.dim
        return z[0], z[1:1 + n], z[1 + n:].reshape(n, d)

    def durations(self, tau: float) -> np.ndarray:
        """The length of every interval, ``(N,)``."""
        if self.hold is None:
            return np.full(self.n, tau / self.n)
        return np.append(np.full(self.n - 1, self.hold), tau)

    def total_time(self, tau: float) -> float:
        return float(tau) if self.hold is None else (self.n - 1) * self.hold + float(tau)

    def flow(self, x: np.ndarray, u: np.ndarray, h: np.ndarray) -> np.ndarray:
        """RK4 (:func:`~safe_rl.integration.rk4.integrate_rk4`) over every interval at once,
        interval ``k`` of length ``h[k]``: its dynamics scaled by ``h[k]`` over a unit of time, so
        that the one fixed step ``1 / substeps`` is ``h[k] / substeps`` for each."""
        sys_ = self.system
        u_h = torch.from_numpy(np.stack((u, h), -1))  # (N, 2): each interval's torque and length

        def scaled(xt: torch.Tensor, uh: torch.Tensor) -> torch.Tensor:
            return uh[:, 1:] * sys_.dynamics(xt, uh[:, :1])

        return integrate_rk4(scaled, torch.from_numpy(x), u_h, 1.0, substeps=self.substeps,
                             chunk=self.substeps).x.numpy()

    def continuity(self, z: np.ndarray) -> np.ndarray:
        tau, u, xs = self.split(z)
        starts = np.vstack((self.x0[None], xs[:-1]))
        return (self.flow(starts, u, self.durations(tau)) - xs).reshape(-1)

    def continuity_structure(self):
        """Which variables each continuity row depends on (a ``scipy.sparse`` matrix): interval
        ``k``'s rows on ``τ``, ``u_k``, every coordinate of its start ``x_k`` and their own
        coordinate of its end ``x_{k+1}``."""
        from scipy.sparse import lil_matrix

        n, d = self.n, self.dim
        structure = lil_matrix((n * d, 1 + n + n * d), dtype=bool)
        for k in range(n):
            rows = slice(k * d, (k + 1) * d)
            structure[rows, 0] = True
            structure[rows, 1 + k] = True
            if k > 0:
                structure[rows, 1 + n + (k - 1) * d:1 + n + k * d] = True
            for j in range(d):
                structure[k * d + j, 1 + n + k * d + j] = True
        return structure.tocsr()

    def continuity_jacobian(self, bounds: tuple[np.ndarray, np.ndarray]) -> Callable[[np.ndarray], np.ndarray]:
        """The Jacobian SLSQP would take of :meth:`continuity` by forward differences, bit for bit,
        at a few calls of it rather than one per variable.

        SLSQP differences a constraint without a Jacobian one variable at a time (step
        ``sqrt(eps)``, turned back at a bound). The intervals are independent rows of one batched
        RK4, so variables that share no row are perturbed together (scipy's grouped differences
        over :meth:`continuity_structure`): every quotient is the one the one-at-a-time scheme
        computes (``tests/test_price_of_safety.py`` checks the two are equal).
        """
        from scipy.optimize._numdiff import approx_derivative, group_columns

        structure = self.continuity_structure()
        groups = group_columns(structure)
        low, high = bounds

        def jacobian(z: np.ndarray) -> np.ndarray:
            z = np.clip(z, low, high)  # as SLSQP clips before it differences
            return approx_derivative(self.continuity, z, method="2-point", abs_step=SLSQP_STEP, bounds=bounds,
                                     sparsity=(structure, groups)).toarray()

        return jacobian

    def terminal(self, z: np.ndarray) -> float:
        x_end = torch.from_numpy(self.split(z)[2][-1:].copy())
        return -float(self.system.goal_event(self.system.wrap(x_end))[0])  # ≥ 0 inside the goal


def replay_arcs(system: ControlAffineSystem, edges, torques, *, rtol: float = 1e-10, atol: float = 1e-12,
                max_step: float = math.inf) -> float:
    """First goal entry (inf if none) under ``torques[k]`` held on ``[edges[k], edges[k+1]]``, by ``solve_ivp``.

    ``max_step`` keeps a small goal from being stepped over (the event is found by a sign change
    of the goal function between solver steps).
    """

    def goal(_t, x):
        return float(system.goal_event(system.wrap(torch.from_numpy(x).unsqueeze(0)))[0])

    goal.terminal, goal.direction = True, -1
    x = system.start_state(1, dtype=torch.float64)[0].numpy()
    for t0, t1, u in zip(edges[:-1], edges[1:], torques):
        u_t = torch.tensor([[float(u)]], dtype=torch.float64)

        def field(_t, y, u_t=u_t):
            return system.dynamics(torch.from_numpy(y).unsqueeze(0), u_t)[0].numpy()

        sol = solve_ivp(field, (float(t0), float(t1)), x, method="DOP853", rtol=rtol, atol=atol, events=goal,
                        max_step=max_step)
        if sol.t_events[0].size:
            return float(sol.t_events[0][0])
        x = sol.y[:, -1]
    return math.inf


def replay_entry_time(system: ControlAffineSystem, torques: np.ndarray, duration: float, *,
                      rtol: float = 1e-10, atol: float = 1e-12) -> float:
    """First entry into the goal under ``torques`` on equal intervals of ``duration`` (NaN if none)."""
    entry = replay_arcs(system, np.linspace(0.0, duration, len(torques) + 1), torques, rtol=rtol, atol=atol)
    return entry if math.isfinite(entry) else math.nan


def _resample(nodes: np.ndarray, torques: np.ndarray, intervals: int) -> tuple[np.ndarray, np.ndarray]:
    """The seed on ``intervals`` equal intervals: nodes interpolated linearly, torques averaged."""
    old = np.linspace(0.0, 1.0, len(nodes))
    new = np.linspace(0.0, 1.0, intervals + 1)
    x = np.stack([np.interp(new, old, nodes[:, i]) for i in range(nodes.shape[1])], -1)
    edges = np.searchsorted(old[1:], new[1:], side="left")
    u = np.array([torques[min(e, len(torques) - 1)] for e in edges])
    return x, u


def bang_bang_seed(system: ControlAffineSystem, switch_times: list[float], torques: list[float], duration: float,
                   intervals: int) -> tuple[np.ndarray, np.ndarray, float]:
    """``(nodes, torques, duration)`` of a bang-bang control on ``intervals`` equal intervals.

    The arcs are integrated by ``solve_ivp`` and sampled at the interval edges (angles
    unwrapped); each interval's torque is the time average of the arcs inside it.
    """
    edges = np.linspace(0.0, duration, intervals + 1)
    arcs = np.array([0.0, *switch_times, math.inf])
    u_arc = np.asarray(torques, dtype=np.float64)
    averaged = np.array([sum(u * max(0.0, min(b, arcs[k + 1]) - max(a, arcs[k])) for k, u in enumerate(u_arc))
                         / (b - a) for a, b in zip(edges[:-1], edges[1:])])
    x = system.start_state(1, dtype=torch.float64)[0].numpy()
    nodes = [x]
    for a, b in zip(edges[:-1], edges[1:]):
        for k, u in enumerate(u_arc):  # the arcs inside [a, b], one by one
            lo, hi = max(a, arcs[k]), min(b, arcs[k + 1])
            if hi <= lo:
                continue
            u_t = torch.tensor([[u]], dtype=torch.float64)
            sol = solve_ivp(lambda _t, y, u_t=u_t: system.dynamics(torch.from_numpy(y).unsqueeze(0), u_t)[0].numpy(),
                            (lo, hi), x, method="DOP853", rtol=1e-10, atol=1e-12)
            x = sol.y[:, -1]
        nodes.append(x)
    return _unwrap(np.array(nodes), system.periods), averaged, float(duration)


def minimum_time_solve(system: ControlAffineSystem, w: float | None = None, *,
                       seed: tuple[np.ndarray, np.ndarray, float] | None = None, substeps: int = 4,
                       max_iterations: int = 300, intervals: int | None = None,
                       integrator: IntegratorConfig | None = None) -> MinimumTimeResult:
    """Minimise the time to the goal under the torque bound alone.

    The first guess is either the safe controller ``κ(·, w)``'s own trial or ``seed =
    (nodes, torques, duration)`` (e.g. :func:`bang_bang_seed` of an extremal).
    ``intervals``: how many torque intervals (default: one per decision of the safe trial, or
    the seed's own count).
    """
    if system.control_dim != 1:
        raise ValueError(f"minimum_time_solve handles one control input, got {system.control_dim}")
    if (w is None) == (seed is None):
        raise ValueError("give the safe controller's parameter w or a seed, not both")
    nodes, torques, seed_time = safe_seed(system, w, integrator=integrator) if seed is None else seed
    if intervals is not None:
        if intervals < 1:
            raise ValueError(f"intervals must be >= 1, got {intervals!r}")
        nodes, torques = _resample(nodes, torques, intervals)
    return _solve(system, nodes, torques, seed_time, substeps=substeps, max_iterations=max_iterations)


def _solve(system: ControlAffineSystem, nodes: np.ndarray, torques: np.ndarray, seed_time: float, *,
           substeps: int, max_iterations: int, hold: float | None = None) -> MinimumTimeResult:
    """SLSQP on the transcription from the guess ``(nodes, torques, seed_time)``; replayed by scipy."""
    n = len(torques)
    low = float(system.control_low.reshape(-1)[0])
    high = float(system.control_high.reshape(-1)[0])
    tr = _Transcription(system, nodes[0], n, substeps, hold)
    if hold is None:
        tau0, tau_bounds = seed_time, (1e-3 * seed_time, 2 * seed_time)
    else:
        tau0, tau_bounds = min(max(seed_time - (n - 1) * hold, 1e-3 * hold), hold), (1e-6 * hold, hold)
    z0 = np.concatenate(([tau0], np.clip(torques, low, high), nodes[1:].reshape(-1)))
    bounds = [tau_bounds] + [(low, high)] * n + [(None, None)] * (n * tr.dim)
    box = (np.array([-np.inf if b[0] is None else b[0] for b in bounds]),
           np.array([np.inf if b[1] is None else b[1] for b in bounds]))
    res = minimize(lambda z: float(z[0]), z0, jac=lambda z: np.eye(len(z))[0], method="SLSQP", bounds=bounds,
                   constraints=[{"type": "eq", "fun": tr.continuity, "jac": tr.continuity_jacobian(box)},
                                {"type": "ineq", "fun": tr.terminal}],
                   options={"maxiter": max_iterations, "ftol": 1e-10, "eps": SLSQP_STEP})
    tau, u_opt, _ = tr.split(res.x)
    u_opt = np.clip(u_opt, low, high)
    t_opt = tr.total_time(tau)
    # equal intervals of the solve's length (the hold's last torque simply goes on past τ)
    entry = replay_entry_time(system, u_opt, (float(tau) * (1 + 1e-6)) if hold is None else n * hold)
    return MinimumTimeResult(end_time=entry, transcribed_time=t_opt, torques=u_opt.tolist(),
                             converged=bool(res.success and math.isfinite(entry)), message=str(res.message),
                             seed_time=seed_time, intervals=n)


def zero_order_hold_solve(system: ControlAffineSystem, switch_times: list[float], torques: list[float],
                          continuous_time: float, *, hold: float | None = None, substeps: int = 8,
                          max_iterations: int = 500, tries: int = 4) -> MinimumTimeResult:
    """The fastest piecewise-constant torque held for ``hold`` seconds per decision (default: the
    system's decision interval), seeded by the continuous-time optimum's bang-bang arcs.

    The hold can only be slower than the continuous optimum, so the count of decisions starts
    at ``⌊continuous_time / hold⌋ + 1`` and grows until a solve converges (``tries`` counts).
    """
    hold = float(system.decision_interval if hold is None else hold)
    first = int(math.floor(continuous_time / hold)) + 1
    result = None
    for k in range(first, first + tries):
        nodes, u, _ = bang_bang_seed(system, switch_times, torques, k * hold, k)
        result = _solve(system, nodes, u, continuous_time, substeps=substeps, max_iterations=max_iterations,
                        hold=hold)
        if result.converged:
            return result
    return result
