"""A straightforward one-lane numpy/scipy implementation of the pendulum task.

It is written independently of the batched torch code and serves two purposes: the tests
validate the batched integrator against it (``scipy.integrate.solve_ivp``), and the benchmark
uses it as the plain reference the fast training loop is compared with.

Examples:
    >>> from reference import constant_w_end_time
    >>> round(constant_w_end_time(0.225), 2)
    19.08
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

U_MAX = 0.225
EPS_DOT = 0.1
GOAL_RADIUS = 0.01
GAIN = 100.0


def wrap(theta: float) -> float:
    """θ into ``[-π, π)``."""
    return (theta + math.pi) % (2 * math.pi) - math.pi


def feedback(theta: float, theta_dot: float, w: float, u_max: float = U_MAX, taper: bool = True) -> float:
    """The feedback law for one state: MEA, or the dissipation law inside G2.

    With ``taper`` the pump is capped by the dissipation law just below G2 as well
    (``|u| ≤ k·(2 − M)``), which makes the law continuous at ``M = 2``.
    """
    theta = wrap(theta)
    energy = 1.0 + math.cos(theta) + 0.5 * theta_dot**2
    if energy >= 2.0:
        return float(np.clip(-GAIN * np.sign(theta_dot) * (energy - 2.0), -u_max, u_max))
    u = mea_torque(theta, theta_dot, w, u_max)
    if taper:
        u = math.copysign(min(abs(u), GAIN * (2.0 - energy)), u)
    return u


def mea_torque(theta: float, theta_dot: float, w: float, u_max: float = U_MAX) -> float:
    """MEA (eq. 13–14) for one state, clipped to ``±u_max``."""
    theta = wrap(theta)
    if theta_dot == 0.0:
        return float(np.clip(np.sign(theta) * w, -u_max, u_max))
    phi = math.asin(w)
    eps = 0.5 * (math.asin(w) - math.asin(0.5 * w))
    in_e1 = (-math.pi + phi - eps <= theta <= -math.pi + phi + eps) or (-phi - eps <= theta <= -phi + eps)
    in_e2 = (phi - eps < theta <= phi + eps) or (math.pi - phi - eps < theta <= math.pi - phi + eps)
    scale = 1.0
    if 0 < theta_dot < EPS_DOT and in_e1:
        scale = 0.5
    if -EPS_DOT < theta_dot < 0 and in_e2:
        scale = 0.5
    return float(np.clip(np.sign(theta_dot) * w * scale, -u_max, u_max))


def closed_loop(_t: float, y: np.ndarray, w: float, taper: bool = True) -> list[float]:
    """``(θ̇, sin θ + u)`` with ``u`` the feedback law at this state."""
    return [y[1], math.sin(y[0]) + feedback(y[0], y[1], w, taper=taper)]


def _goal(_t: float, y: np.ndarray, *_args) -> float:
    return wrap(y[0]) ** 2 + y[1] ** 2 - GOAL_RADIUS**2


_goal.terminal = True  # type: ignore[attr-defined]
_goal.direction = -1  # type: ignore[attr-defined]


def integrate_interval(y0: np.ndarray, w: float, duration: float = 0.25, *, rtol: float = 1e-6,
                       atol: float = 1e-9) -> tuple[np.ndarray, float | None]:
    """One decision interval with ``w`` held; returns ``(y1, hit_time or None)``."""
    sol = solve_ivp(closed_loop, (0.0, duration), y0, method="RK45", args=(w,), events=_goal,
                    rtol=rtol, atol=atol)
    if sol.t_events[0].size:
        return sol.y_events[0][0], float(sol.t_events[0][0])
    return sol.y[:, -1], None


def constant_w_end_time(w: float, *, t_max: float = 1000.0, rtol: float = 1e-10, atol: float = 1e-12,
                        taper: bool = True) -> float:
    """End-time of the constant-``w`` closed loop from ``(π, 0)``, integrated in one go."""
    sol = solve_ivp(closed_loop, (0.0, t_max), [-math.pi, 0.0], method="RK45", args=(w, taper),
                    events=_goal, rtol=rtol, atol=atol)
    if not sol.t_events[0].size:
        return math.inf
    return float(sol.t_events[0][0])
