"""Locating the entry into the goal inside one integration step.

Within a step from ``(x0, f0)`` to ``(x1, f1)`` of size ``h`` the trajectory is approximated by
its cubic Hermite interpolant (third-order accurate). The goal event ``g`` is sampled at the
step's middle and end, so a trajectory that grazes the goal inside a step is caught too; the
first sign change is then refined by bisection followed by false-position steps on the
interpolant. Everything is branch-free over lanes, so it can run inside ``torch.compile``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

#: bisections of the bracket, then false-position steps on the (nearly linear) remainder
BISECTIONS = 10
SECANTS = 4


@dataclass
class IntervalResult:
    """What integrating one decision interval returns (lanes first)."""

    x: torch.Tensor  # (N, n) state at the interval end, or at the goal entry for hit lanes
    hit: torch.Tensor  # (N,) bool: entered the goal inside the interval
    hit_time: torch.Tensor  # (N,) entry time from the interval start (duration if no hit)
    attempts: int  # number of (batched) step attempts, for cost reporting (0 where counted inside a graph)


def hermite(x0, f0, x1, f1, h, s):
    """Cubic Hermite interpolant at fractions ``s`` (shape ``(N, 1)``) of a step.

    The states may be ``(N, n)`` tensors or tuples of ``(N, 1)`` columns (the result matches).
    """
    if isinstance(x0, tuple):
        return tuple(hermite(a, b, c, d, h, s) for a, b, c, d in zip(x0, f0, x1, f1))
    s2 = s * s
    s3 = s2 * s
    return ((2 * s3 - 3 * s2 + 1) * x0 + (s3 - 2 * s2 + s) * h * f0
            + (3 * s2 - 2 * s3) * x1 + (s3 - s2) * h * f1)


def detect_entry(event: Callable, x0, f0, x1, f1, h, g0):
    """Cheap test: ``(N, 1)`` bool, the step enters the goal at its middle, end or start."""
    g_mid = event(hermite(x0, f0, x1, f1, h, torch.full_like(h, 0.5))).unsqueeze(-1)
    return (g_mid <= 0) | (event(x1).unsqueeze(-1) <= 0) | (g0 <= 0)


def first_crossing(event: Callable, x0, f0, x1, f1, h, g0):
    """Where each lane's step first enters the goal.

    Args:
        event: ``(N, n) -> (N,)``, ``≤ 0`` inside the goal.
        x0, f0, x1, f1: step start/end states and vector fields, ``(N, n)``.
        h: step sizes ``(N, 1)``.
        g0: event at ``x0``, ``(N, 1)``; lanes with ``g0 ≤ 0`` count as entering at ``s = 0``.

    Returns:
        ``(inside, s, x_at)``: ``(N, 1)`` bool whether the step enters the goal, the fraction of
        the step at the entry ``(N, 1)``, and the state there ``(N, n)``.
    """
    half = torch.full_like(h, 0.5)
    g_mid = event(hermite(x0, f0, x1, f1, h, half)).unsqueeze(-1)
    g_end = event(x1).unsqueeze(-1)
    in_first = g_mid <= 0
    inside = in_first | (g_end <= 0) | (g0 <= 0)
    # bracket [a, b] with g(a) > 0 ≥ g(b): first half if the midpoint is inside
    a = torch.where(in_first, torch.zeros_like(h), half)
    b = torch.where(in_first, half, torch.ones_like(h))
    ga = torch.where(in_first, g0, g_mid)
    gb = torch.where(in_first, g_mid, g_end)
    for i in range(BISECTIONS + SECANTS):
        if i < BISECTIONS:
            s = 0.5 * (a + b)
        else:  # false position on the (now nearly linear) bracket
            denom = torch.where(ga - gb == 0, torch.ones_like(ga), ga - gb)
            s = (a + (b - a) * ga / denom).clamp(0.0, 1.0)
        gs = event(hermite(x0, f0, x1, f1, h, s)).unsqueeze(-1)
        left = gs <= 0  # the root lies in [a, s]
        a, ga = torch.where(left, a, s), torch.where(left, ga, gs)
        b, gb = torch.where(left, s, b), torch.where(left, gs, gb)
    s_hit = torch.where(g0 <= 0, torch.zeros_like(h), b)
    return inside, s_hit, hermite(x0, f0, x1, f1, h, s_hit)
