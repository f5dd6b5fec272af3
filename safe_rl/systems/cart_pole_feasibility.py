"""A computer proof that the cart-pole's force bound suffices on the whole start level set.

On the cart-pole (:mod:`safe_rl.systems.cart_pole`) ``L̇ = ẋ·(a(x) + b(x)·F)``. Some force with
``|F| ≤ F_max`` keeps ``L̇ ≤ 0`` at ``x`` exactly when ``ẋ = 0``, or ``ẋ > 0`` and
``a − F_max·|b| ≤ 0``, or ``ẋ < 0`` and ``a + F_max·|b| ≥ 0``. If that holds at every state of
the level set ``Ω = {L ≤ L(start)}``, then the parameter-mode law and the filtered torque (with
``α = 0``) keep ``L̇ ≤ 0`` everywhere on ``Ω``: ``L`` cannot rise, so the system never leaves
``Ω``, where the condition holds again — the certified region is invariant.

:func:`certify_descent_feasible` proves it by branch and bound with interval arithmetic
(:mod:`safe_rl.systems.interval_arithmetic`):

1. **An enclosing box.** On ``Ω``: ``|x| ≤ x_max·√(2L₀)``, ``|ẋ| ≤ √(2L₀/k_v)`` and
   ``|E| ≤ E₀·√(2L₀)`` (each term of ``L`` is at most ``L₀``). The kinetic energy
   ``T = ½(M+m)ẋ² + m·l·ẋ·θ̇·cos θ + ½m·l²θ̇²``, minimised over ``ẋ``, is
   ``½m·l²θ̇²·(1 − m·cos²θ/(M+m)) ≥ ½m·l²θ̇²·M/(M+m)``, and ``T = E − m·g·l·(cos θ − 1) ≤
   E₀√(2L₀) + 2m·g·l``; so ``θ̇² ≤ 2(M+m)·(E₀√(2L₀) + 2m·g·l)/(M·m·l²)``. With ``θ ∈ [−π, π]``
   this box contains ``Ω``.
2. **Bisection.** On each box the enclosures of ``L``, ``a − F_max·b`` and ``a + F_max·b`` are
   evaluated. A box is *outside* when ``L``'s lower bound exceeds ``L₀``; *proved* when ``b > 0``
   on it and the condition above holds on it for the signs of ``ẋ`` it contains; otherwise it is
   halved along its widest side (relative to the first box). The proof is complete when no box
   is left. A box centre inside ``Ω`` where no admissible force exists is a counterexample and
   ends the search.
3. **Rounding.** Interval bounds are computed in float64 rounded to nearest, a chain of about
   ten operations per bound, each off by at most one half-ulp of its operands: every bound is
   within ``~1e-15`` of the magnitudes of the terms it sums. Each inequality is therefore required
   with a margin of ``1e-12`` times those magnitudes (:data:`RELATIVE_MARGIN`; the sum of the terms'
   largest absolute values), whatever the constants' scale, so rounding cannot turn a false
   inequality into a proved one. The enclosing box's own rounding (about one ulp) is covered the
   same way: the strict inequalities proved on it extend across that gap by continuity.

Examples:
    >>> from safe_rl.systems import CartPole
    >>> from safe_rl.systems.cart_pole_feasibility import certify_descent_feasible
    >>> certify_descent_feasible(CartPole(), force=40.0).proved
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from safe_rl.systems import interval_arithmetic as intervals
from safe_rl.systems.interval_arithmetic import Interval

#: each inequality is required with this margin relative to its terms' magnitudes (module docstring, step 3)
RELATIVE_MARGIN = 1e-12


@dataclass(frozen=True)
class FeasibilityCertificate:
    """The outcome of :func:`certify_descent_feasible`."""

    #: the force bound that was checked
    force: float
    #: the level ``L₀`` of the set that was covered
    level: float
    #: True: at every state with ``L ≤ level`` some ``|F| ≤ force`` gives ``L̇ ≤ 0``
    proved: bool
    #: boxes evaluated
    boxes: int
    #: boxes proved / left out as outside the level set, at the end of the search
    proved_boxes: int
    outside_boxes: int
    #: the largest ``sign(ẋ)·a/b`` at the centres (inside the set) of the boxes that had to be
    #: split: the force the worst state found needs, a lower bound of the exact requirement
    largest_need: float
    #: a state of the set where no admissible force exists, if one was found
    counterexample: tuple[float, ...] | None = None

    @property
    def verdict(self) -> str:
        """``proved``, ``refuted`` (a counterexample was found) or ``undecided`` (the work bound was reached)."""
        return "proved" if self.proved else ("refuted" if self.counterexample else "undecided")

    def __str__(self) -> str:
        need = f"{self.largest_need:.4f} N" if math.isfinite(self.largest_need) else "none"
        return (f"|F| <= {self.force:g} N keeps L from rising on L <= {self.level:.6g}: {self.verdict} "
                f"({self.boxes} boxes; largest need found {need})")


def enclosing_box(system, level: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The box of step 1 of the module docstring: ``(low, high)``, each of shape ``(4,)``."""
    p = system.params
    if not 0 < level < 0.5:
        raise ValueError(f"level must lie in (0, 0.5) (where b > 0 is proved), got {level!r}")
    root = math.sqrt(2 * level)
    energy_max = system.e0 * root
    rate = math.sqrt(2 * (p.cart_mass + p.pole_mass) * (energy_max + 2 * p.pole_mass * p.gravity * p.pole_length)
                     / (p.cart_mass * p.pole_mass * p.pole_length**2))
    high = torch.tensor([root / math.sqrt(system.k_position), math.sqrt(2 * level / system.k_velocity), math.pi, rate],
                        dtype=torch.float64)
    return -high, high


def _magnitude(iv: Interval) -> torch.Tensor:
    return torch.maximum(iv.lo.abs(), iv.hi.abs())


def _enclosures(system, force: float, lo: torch.Tensor, hi: torch.Tensor):
    """Over boxes ``[lo, hi]`` of shape ``(N, 4)``: interval enclosures of ``(L, b, a − F·b, a + F·b)``
    and, for each, the sum of its terms' largest magnitudes (the scale of its rounding error)."""
    p = system.params
    pos, v, th, om = (Interval(lo[:, i], hi[:, i]) for i in range(4))
    s, c = intervals.sin(th), intervals.cos(th)
    ml = p.pole_mass * p.pole_length
    inv_d = (s.square() * p.pole_mass + p.cart_mass).reciprocal()
    q = s * (om.square() * p.pole_length - c * p.gravity) * p.pole_mass
    e_terms = (v.square() * (0.5 * (p.cart_mass + p.pole_mass)), v * om * c * ml,
               om.square() * (0.5 * ml * p.pole_length), (c - 1.0) * (ml * p.gravity))
    energy = e_terms[0] + e_terms[1] + e_terms[2] + e_terms[3]
    e_scale = sum(_magnitude(t) for t in e_terms)
    l_terms = (energy.square() * (0.5 * system.k_energy), v.square() * (0.5 * system.k_velocity),
               pos.square() * (0.5 * system.k_position))
    lyapunov = l_terms[0] + l_terms[1] + l_terms[2]
    l_scale = sum(_magnitude(t) for t in l_terms) + e_scale * _magnitude(energy) * system.k_energy
    b_terms = (energy * system.k_energy, inv_d * system.k_velocity)
    b = b_terms[0] + b_terms[1]
    b_scale = _magnitude(b_terms[0]) + _magnitude(b_terms[1]) + e_scale * system.k_energy
    cart = pos * system.k_position
    # a ∓ F·b = k_v·(q ∓ F)/D + k_x·x ∓ F·k_E·E  (q and 1/D kept together: tighter)
    push = energy * (force * system.k_energy)
    minus_q, plus_q = (q - force) * inv_d * system.k_velocity, (q + force) * inv_d * system.k_velocity
    minus, plus = minus_q + cart - push, plus_q + cart + push
    ab_scale = (torch.maximum(_magnitude(minus_q), _magnitude(plus_q)) + _magnitude(cart) + _magnitude(push)
                + e_scale * force * system.k_energy)
    return (lyapunov, l_scale), (b, b_scale), minus, plus, ab_scale


def certify_descent_feasible(system, force: float | None = None, *, level: float | None = None,
                             max_boxes: int = 20_000_000, batch: int = 65_536) -> FeasibilityCertificate:
    """Prove (or refute) that ``|F| ≤ force`` can keep ``L̇ ≤ 0`` everywhere on ``{L ≤ level}``.

    Args:
        system: a :class:`~safe_rl.systems.CartPole`.
        force: the force bound to check (default: the system's ``force_max``).
        level: the level set (default: ``L(start)``).
        max_boxes: bound on the work; the result is ``undecided`` (``proved`` False, no
            counterexample) if the search needs more.
        batch: boxes evaluated at once (memory: about 2 KB per box).
    """
    force = float(system.params.force_max if force is None else force)
    if not (math.isfinite(force) and force > 0):
        raise ValueError(f"force must be a finite number > 0, got {force!r}")
    level = float(system.lyapunov(system.start_state(1)) if level is None else level)
    box_lo, box_hi = enclosing_box(system, level)
    scale = box_hi - box_lo
    pending = [(box_lo.unsqueeze(0), box_hi.unsqueeze(0))]
    boxes = proved_boxes = outside_boxes = 0
    largest = -math.inf
    while pending:
        lo, hi = pending.pop()
        if lo.shape[0] > batch:
            pending.append((lo[batch:], hi[batch:]))
            lo, hi = lo[:batch], hi[:batch]
        if boxes + lo.shape[0] > max_boxes:
            return FeasibilityCertificate(force, level, False, boxes, proved_boxes, outside_boxes, largest)
        boxes += lo.shape[0]
        (lyapunov, l_scale), (b, b_scale), minus, plus, ab_scale = _enclosures(system, force, lo, hi)
        outside = lyapunov.lo > level + RELATIVE_MARGIN * (l_scale + level)
        margin = RELATIVE_MARGIN * ab_scale
        positive_v, negative_v = hi[:, 1] > 0, lo[:, 1] < 0
        ok = ((b.lo > RELATIVE_MARGIN * b_scale) & (~positive_v | (minus.hi < -margin))
              & (~negative_v | (plus.lo > margin)))
        proved_boxes += int((ok & ~outside).sum())
        outside_boxes += int(outside.sum())
        left = ~outside & ~ok
        if not bool(left.any()):
            continue
        lo, hi = lo[left], hi[left]
        centre = 0.5 * (lo + hi)
        pos, v, th, om = centre.unbind(-1)
        inside = system.lyapunov(centre) <= level
        a_c, b_c, *_ = system._affine_terms(pos, v, th, om)
        need = torch.where(inside & (v != 0), torch.sign(v) * a_c / b_c, torch.full_like(v, -math.inf))
        largest = max(largest, float(need.max()))
        bad = inside & ~system._interval(v, a_c, b_c, force)[2]
        if bool(bad.any()):
            witness = tuple(float(z) for z in centre[bad][0])
            return FeasibilityCertificate(force, level, False, boxes, proved_boxes, outside_boxes, largest, witness)
        widest = ((hi - lo) / scale).argmax(-1)
        rows = torch.arange(lo.shape[0])
        mid = centre[rows, widest]
        left_hi, right_lo = hi.clone(), lo.clone()
        left_hi[rows, widest] = mid
        right_lo[rows, widest] = mid
        pending.append((torch.cat((lo, right_lo)), torch.cat((left_hi, hi))))
    return FeasibilityCertificate(force, level, True, boxes, proved_boxes, outside_boxes, largest)
