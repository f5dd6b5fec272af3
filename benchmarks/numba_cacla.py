"""A hand-written, numba-compiled one-lane CACLA loop on the pendulum: the benchmark's fast rival.

What a performance-minded user would write instead of safe_rl: one run at a time, every step in
one compiled function — the MEA feedback law with the G2 taper (as ``tests/reference.py``), the
interval either RK4 with 40 substeps per 0.25 s and the goal-entry test after each substep, or
Table 1's integrator: adaptive Dormand–Prince at rtol 1e-6, atol 1e-9 (the same step controller,
the goal entry located on the step's Hermite interpolant, and a step accepted only if ``L``
stays within the same allowance as ``safe_rl.integration.clf``), the 34 × 31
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
RTOL, ATOL, SLACK = 1e-6, 1e-9, 2.5e-5
# Dormand & Prince (1980): stages, 5th-order weights and error weights
A21 = 1 / 5
A31, A32 = 3 / 40, 9 / 40
A41, A42, A43 = 44 / 45, -56 / 15, 32 / 9
A51, A52, A53, A54 = 19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729
A61, A62, A63, A64, A65 = 9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656
B1, B3, B4, B5, B6 = 35 / 384, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84
E1, E3, E4, E5, E6, E7 = 71 / 57600, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525, -1 / 40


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
def _rhs(x0, x1, w, phi, eps):
    return x1, math.sin(x0) + _feedback(x0, x1, w, phi, eps)


@njit(cache=True)
def _hermite(a0, a1, f0, f1, b0, b1, g0, g1, h, s):
    s2, s3 = s * s, s * s * s
    ca, cb, cc, cd = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, 3 * s2 - 2 * s3, s3 - s2
    return ca * a0 + cb * h * f0 + cc * b0 + cd * h * g0, ca * a1 + cb * h * f1 + cc * b1 + cd * h * g1


@njit(cache=True)
def _goal(x0, x1):
    t = _wrap(x0)
    return t * t + x1 * x1 - GOAL_RADIUS * GOAL_RADIUS


@njit(cache=True)
def _interval_dopri5(x0, x1, w):
    """Adaptive Dormand–Prince over 0.25 s with the goal entry located: returns (θ, θ̇, hit)."""
    duration = 0.25
    ws = min(w, 1.0)
    phi = math.asin(ws)
    eps = 0.5 * (math.asin(ws) - math.asin(0.5 * ws))
    l_floor = max(2.0 - (1.0 + math.cos(x0) + 0.5 * x1 * x1), 0.0)
    t, h = 0.0, duration / 4
    k1a, k1b = _rhs(x0, x1, w, phi, eps)
    g_start = _goal(x0, x1)
    for _ in range(1000):
        h = max(min(h, duration - t), 1e-12)
        k2a, k2b = _rhs(x0 + h * A21 * k1a, x1 + h * A21 * k1b, w, phi, eps)
        k3a, k3b = _rhs(x0 + h * (A31 * k1a + A32 * k2a), x1 + h * (A31 * k1b + A32 * k2b), w, phi, eps)
        k4a, k4b = _rhs(x0 + h * (A41 * k1a + A42 * k2a + A43 * k3a), x1 + h * (A41 * k1b + A42 * k2b + A43 * k3b),
                        w, phi, eps)
        k5a, k5b = _rhs(x0 + h * (A51 * k1a + A52 * k2a + A53 * k3a + A54 * k4a),
                        x1 + h * (A51 * k1b + A52 * k2b + A53 * k3b + A54 * k4b), w, phi, eps)
        k6a, k6b = _rhs(x0 + h * (A61 * k1a + A62 * k2a + A63 * k3a + A64 * k4a + A65 * k5a),
                        x1 + h * (A61 * k1b + A62 * k2b + A63 * k3b + A64 * k4b + A65 * k5b), w, phi, eps)
        y0 = x0 + h * (B1 * k1a + B3 * k3a + B4 * k4a + B5 * k5a + B6 * k6a)
        y1 = x1 + h * (B1 * k1b + B3 * k3b + B4 * k4b + B5 * k5b + B6 * k6b)
        k7a, k7b = _rhs(y0, y1, w, phi, eps)
        e0 = h * (E1 * k1a + E3 * k3a + E4 * k4a + E5 * k5a + E6 * k6a + E7 * k7a)
        e1 = h * (E1 * k1b + E3 * k3b + E4 * k4b + E5 * k5b + E6 * k6b + E7 * k7b)
        r0 = e0 / (ATOL + RTOL * max(abs(x0), abs(y0)))
        r1 = e1 / (ATOL + RTOL * max(abs(x1), abs(y1)))
        err = math.sqrt(0.5 * (r0 * r0 + r1 * r1))
        clf_reject = False
        if err <= 1.0:
            g_end = _goal(y0, y1)
            m0, m1 = _hermite(x0, x1, k1a, k1b, y0, y1, k7a, k7b, h, 0.5)
            if g_start <= 0.0 or g_end <= 0.0 or _goal(m0, m1) <= 0.0:  # enters: locate the entry
                lo, hi = 0.0, 1.0
                for _ in range(14):
                    mid = 0.5 * (lo + hi)
                    m0, m1 = _hermite(x0, x1, k1a, k1b, y0, y1, k7a, k7b, h, mid)
                    if _goal(m0, m1) <= 0.0:
                        hi = mid
                    else:
                        lo = mid
                s_hit = 0.0 if g_start <= 0.0 else hi
                z0, z1 = _hermite(x0, x1, k1a, k1b, y0, y1, k7a, k7b, h, s_hit)
                if 2.0 - (1.0 + math.cos(z0) + 0.5 * z1 * z1) <= l_floor + SLACK * ((t + s_hit * h) / duration):
                    return _wrap(z0), z1, True
                clf_reject = True
            elif 2.0 - (1.0 + math.cos(y0) + 0.5 * y1 * y1) <= l_floor + SLACK * ((t + h) / duration):
                x0, x1, k1a, k1b, g_start, t = y0, y1, k7a, k7b, g_end, t + h
                if t >= duration * (1 - 1e-12):
                    return _wrap(x0), x1, False
            else:
                clf_reject = True
        factor = min(max(0.9 * max(err, 1e-10) ** -0.2, 0.2), 5.0)
        h = h * (min(factor, 0.5) if clf_reject else factor)
    return math.nan, math.nan, False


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
def train_steps(steps, sigma, seed, dopri5=False):
    """``steps`` CACLA steps of one run (RK4 × 40, or Table 1's Dormand–Prince); returns the number
    of trials finished."""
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
        if dopri5:
            y0, y1, hit = _interval_dopri5(x0, x1, w)
        else:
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


def lane_steps_per_second(steps: int = 20_000, seed: int = 0, dopri5: bool = False) -> tuple[float, float]:
    """``(lane-steps/s, first-call seconds)``: the compile (or cache load) is timed separately."""
    t0 = time.perf_counter()
    train_steps(10, 0.225, seed, dopri5)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    train_steps(steps, 0.225, seed, dopri5)
    return steps / (time.perf_counter() - t0), first


if __name__ == "__main__":
    for name, dopri5 in (("RK4 x 40", False), ("Dormand-Prince", True)):
        rate, first = lane_steps_per_second(dopri5=dopri5)
        print(f"numba one-lane CACLA loop, {name}: {rate:.0f} lane-steps/s (first call {first:.1f} s)")
