"""Interval arithmetic on batches of boxes: enclosures of a formula over every point of a box.

An :class:`Interval` holds elementwise lower and upper bounds (tensors of one shape, one entry per
box). Every operation returns an interval that contains the operation's value for every choice of
the operands inside their intervals, so a formula evaluated on intervals encloses its range over
the box (loosely: the same variable appearing twice is treated as two independent ones, which
bisection shrinks). Rounding is to nearest, not outward; callers that prove an inequality with it
keep a margin far above float64 rounding (see :mod:`safe_rl.systems.cart_pole_feasibility`).

Examples:
    >>> import torch
    >>> x = Interval(torch.tensor([-1.0]), torch.tensor([2.0]))
    >>> y = x * x + 1.0          # x appears twice: [-1, 2]·[-1, 2] = [-2, 4]
    >>> y.lo.item(), y.hi.item()
    (-1.0, 5.0)
    >>> z = x.square() + 1.0     # one appearance: exact
    >>> z.lo.item(), z.hi.item()
    (1.0, 5.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Interval:
    """Elementwise ``[lo, hi]``."""

    lo: torch.Tensor
    hi: torch.Tensor

    def __add__(self, other: Interval | float) -> Interval:
        if isinstance(other, Interval):
            return Interval(self.lo + other.lo, self.hi + other.hi)
        return Interval(self.lo + other, self.hi + other)

    __radd__ = __add__

    def __neg__(self) -> Interval:
        return Interval(-self.hi, -self.lo)

    def __sub__(self, other: Interval | float) -> Interval:
        return self + (-other)

    def __rsub__(self, other: float) -> Interval:
        return (-self) + other

    def __mul__(self, other: Interval | float) -> Interval:
        if isinstance(other, Interval):
            products = torch.stack((self.lo * other.lo, self.lo * other.hi, self.hi * other.lo, self.hi * other.hi))
            return Interval(products.amin(0), products.amax(0))
        if other >= 0:
            return Interval(self.lo * other, self.hi * other)
        return Interval(self.hi * other, self.lo * other)

    __rmul__ = __mul__

    def square(self) -> Interval:
        """``x²`` with one appearance of ``x`` (exact: ``0`` where the interval straddles 0)."""
        lo2, hi2 = self.lo * self.lo, self.hi * self.hi
        straddles = (self.lo <= 0) & (self.hi >= 0)
        return Interval(torch.where(straddles, torch.zeros_like(lo2), torch.minimum(lo2, hi2)),
                        torch.maximum(lo2, hi2))

    def reciprocal(self) -> Interval:
        """``1/x`` for an interval of positive numbers (raises otherwise)."""
        if not bool((self.lo > 0).all()):
            raise ValueError("reciprocal of an interval that is not strictly positive")
        return Interval(1.0 / self.hi, 1.0 / self.lo)


def _contains_phase(lo: torch.Tensor, hi: torch.Tensor, phase: float) -> torch.Tensor:
    """Whether ``[lo, hi]`` contains ``phase + 2πk`` for some integer ``k``."""
    k = torch.ceil((lo - phase) / (2 * math.pi))
    return phase + 2 * math.pi * k <= hi


def sin(x: Interval) -> Interval:
    """The range of ``sin`` over each interval (the endpoints, and ±1 where a peak lies inside)."""
    a, b = torch.sin(x.lo), torch.sin(x.hi)
    lo = torch.where(_contains_phase(x.lo, x.hi, -math.pi / 2), torch.full_like(a, -1.0), torch.minimum(a, b))
    hi = torch.where(_contains_phase(x.lo, x.hi, math.pi / 2), torch.full_like(a, 1.0), torch.maximum(a, b))
    return Interval(lo, hi)


def cos(x: Interval) -> Interval:
    """The range of ``cos`` over each interval."""
    return sin(x + math.pi / 2)
