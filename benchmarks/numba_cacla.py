"""A hand-written, numba-compiled one-lane CACLA loop on the pendulum: the benchmark's fast rival.

What a performance-minded user would write instead of safe_rl: one run at a time, every step in
one compiled function — the MEA feedback law with the G2 taper (as ``tests/reference.py``), RK4
with 40 substeps per 0.25 s interval and the goal-entry test after each substep, the 34 × 31
Gaussian RBF features (θ periodic), Gaussian exploration, the safety clip of ``w`` and CACLA's
critic and actor updates (γ = 0.5, α_V = 0.3, α_π = 0.1, actor toward the applied ``w``). It
is a benchmark, not a second implementation the package uses: it lives here, needs the ``bench``
extra (``pip install -e .[bench]``) and is not held to safe_rl's records, only timed.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

U_MAX, EPS_DOT, GOAL_RADIUS, GAIN = 0.225, 0.1, 0.01, 100.0
N_THETA, N_DOT = 34, 31


@njit(cache=True, fastmath=False)
def _wrap(theta):
    return (theta + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def _feedback(theta, theta_dot, w, phi, eps):
    theta = _wrap(theta)
    energy = 1.0 + math.cos(theta) + 0.5 * theta_dot * theta_dot
    if energy >= 2.0:
        u = -GAIN * np.sign(theta_dot) * (energy - 2.0)
        return min(max(u, -U_MAX), U_MAX)
    if theta_dot == 0.0:
        u = np.sign(theta) * w
    else:
        in_e1 = (-math.pi + phi - eps <= theta <= -math.pi + phi + eps) or (-phi - eps <= theta <= -phi + eps)
        in_e2 = (phi - eps < theta <= phi + eps) or (math.pi - phi - eps < theta <= math.pi - phi + eps)
        scale = 1.0
        if 0.0 < theta_dot < EPS_DOT and in_e1:
            scale = 0.5
        if -EPS_DOT < theta_dot < 0.0 and in_e2:
            scale = 0.5
        u = np.sign(theta_dot) * w * scale
    u = min(max(u, -U_MAX), U_MAX)
    return math.copysign(min(abs(u), GAIN * (2.0 - energy)), u)


@njit(cache=True)
def _interval(x0, x1, w, substeps):
    """RK4 over 0.25 s; returns (θ, θ̇, hit) with the first substep end inside the goal."""
    h = 0.25 / substeps
    ws = min(w, 1.0)
    phi = math.asin(ws)
    eps = 0.5 * (math.asin(ws) - math.asin(0.5 * ws))
    for _ in range(substeps):
        k1a, k1b = x1, math.sin(x0) + _feedback(x0, x1, w, phi, eps)
        a, b = x0 + 0.5 * h * k1a, x1 + 0.5 * h * k1b
        k2a, k2b = b, math.sin(a) + _feedback(a, b, w, phi, eps)
        a, b = x0 + 0.5 * h * k2a, x1 + 0.5 * h * k2b
        k3a, k3b = b, math.sin(a) + _feedback(a, b, w, phi, eps)
        a, b = x0 + h * k3a, x1 + h * k3b
        k4a, k4b = b, math.sin(a) + _feedback(a, b, w, phi, eps)
        x0 += h / 6.0 * (k1a + 2.0 * k2a + 2.0 * k3a + k4a)
        x1 += h / 6.0 * (k1b + 2.0 * k2b + 2.0 * k3b + k4b)
        t = _wrap(x0)
        if t * t + x1 * x1 <= GOAL_RADIUS * GOAL_RADIUS:
            return _wrap(x0), x1, True
    return _wrap(x0), x1, False


@njit(cache=True)
def _features(theta, theta_dot, out):
    s0 = 2.0 * math.pi / N_THETA
    s1 = 6.0 / (N_DOT - 1)
    g0 = np.empty(N_THETA)
    g1 = np.empty(N_DOT)
    for i in range(N_THETA):
        d = _wrap(theta - (-math.pi + s0 * i))
        g0[i] = math.exp(-d * d / (s0 * s0))
    for j in range(N_DOT):
        d = theta_dot - (-3.0 + s1 * j)
        g1[j] = math.exp(-d * d / (s1 * s1))
    for i in range(N_THETA):
        for j in range(N_DOT):
            out[i * N_DOT + j] = g0[i] * g1[j]


@njit(cache=True)
def train_steps(steps, sigma, seed):
    """``steps`` CACLA steps of one run; returns the number of trials finished."""
    np.random.seed(seed)
    units = N_THETA * N_DOT
    critic = np.zeros(units)
    phi = np.empty(units)
    phi_next = np.empty(units)
    _features(0.0, 0.0, phi)
    actor = np.full(units, 0.5 * U_MAX / max(phi.sum(), 1e-12))
    x0, x1 = -math.pi, 0.0
    _features(x0, x1, phi)
    trials = 0
    for _ in range(steps):
        mean = 0.0
        for k in range(units):
            mean += actor[k] * phi[k]
        a = mean + sigma * np.random.standard_normal()
        w = U_MAX if not math.isfinite(a) else min(max(a, 0.05 * U_MAX), 2.0 * U_MAX)
        y0, y1, hit = _interval(x0, x1, w, 40)
        v, v_next = 0.0, 0.0
        for k in range(units):
            v += critic[k] * phi[k]
        if not hit:
            _features(y0, y1, phi_next)
            for k in range(units):
                v_next += critic[k] * phi_next[k]
        delta = -1.0 + 0.5 * v_next - v
        for k in range(units):
            critic[k] += 0.3 * delta * phi[k]
        if delta > 0.0:
            err = w - mean
            for k in range(units):
                actor[k] += 0.1 * err * phi[k]
        if hit:
            trials += 1
            x0, x1 = -math.pi, 0.0
            _features(x0, x1, phi)
        else:
            x0, x1 = y0, y1
            phi, phi_next = phi_next, phi
    return trials


def lane_steps_per_second(steps: int = 20_000, seed: int = 0) -> tuple[float, float]:
    """``(lane-steps/s, first-call seconds)``: the compile (or cache load) is timed separately."""
    t0 = time.perf_counter()
    train_steps(10, 0.225, seed)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    train_steps(steps, 0.225, seed)
    return steps / (time.perf_counter() - t0), first


if __name__ == "__main__":
    rate, first = lane_steps_per_second()
    print(f"numba one-lane CACLA loop: {rate:.0f} lane-steps/s (first call {first:.1f} s)")
