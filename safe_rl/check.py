"""Falsify a system's CLF conditions before training: :func:`check_system` (``safe-rl check``).

A system's safety rests on claims its author makes in code: the controller family makes the CLF
``L`` descend on the certified set ``{x : certified_floor ≤ L(x) ≤ certified_level}``, within the
torque bounds, from a start inside that set. Training only *audits* them (a rise of ``L`` is
counted as a violation after the fact); :func:`check_system` tries to *break* them first, over
the whole certified set and the family's whole parameter range:

1. ``descent``: ``L̇ = ∇L·(f + g·κ(x, w)) ≤ −α·L`` outside the safe region (``L ≤ 0``), with
   ``α`` the system's stated rate (:func:`stated_descent_rate`, 0 unless it states one), for
   every ``w`` in ``[param_low, param_high]``. ``∇L`` is autograd's of :meth:`lyapunov` (the true
   rate, whatever :meth:`lyapunov_grad` says), ``f + g·κ`` the closed loop the integrators
   evaluate. States are sampled densely in the set (rejection sampling in a box grown from the
   ``feature_box`` until it holds the set, plus points on the set's boundary by bisection), ``w``
   on a grid and at random; the worst few pairs are then sharpened by a batched local search
   toward the worst point, keeping the state in the set. Where the system carries an interval
   proof that its torque bound admits descent on the whole set (the cart-pole's
   :attr:`~safe_rl.systems.CartPole.certificate`), the check reports that proof; the samples
   still check that the controller picks an admissible torque.
2. ``gradient``: :meth:`lyapunov_grad` against autograd of :meth:`lyapunov` on the sampled states.
3. ``torque_bounds``: ``control_low ≤ κ(x, w) ≤ control_high`` (sampled and sharpened alike).
4. ``start``: the start state finite and inside the certified set, and that set bounded.
5. ``feature_box``: one finite ``(low, high)`` per state coordinate, holding every state the
   family's trials visit (rollouts from the start under constant ``w``); the share of the
   certified set inside the box is reported too (the RBF grid extrapolates outside it).
6. ``goal``: some constant ``w`` reaches the goal within ``max_steps`` decisions (those rollouts,
   through the constrained env: :func:`safe_rl.evaluation.parameter_steps`).

Sampling finds counterexamples; it proves nothing (except where a proof is reported). A check
that raises is reported failed with the error. ``quick=True`` is the cheap form ``safe-rl
train`` and ``sweep`` run before training (a second or two for the shipped systems).

Examples:
    >>> from safe_rl.check import check_system
    >>> report = check_system("pendulum", quick=True)
    >>> report.passed, [r.name for r in report.results]
    (True, ['descent', 'gradient', 'torque_bounds', 'start', 'feature_box', 'goal'])
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import torch

from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems.base import ControlAffineSystem

F64 = torch.float64

#: the order the checks run and print in
CHECKS = ("descent", "gradient", "torque_bounds", "start", "feature_box", "goal")
#: ``L̇ + α·L`` may exceed 0 by this much relative to the magnitudes of the terms it sums and of
#: ``|L_g L|`` times the torque bound (float64 rounding: the pendulum's drift terms cancel exactly in
#: theory, and a torque interpolated between the bounds is exact only to their size)
DESCENT_RELATIVE_TOLERANCE = 1e-9
#: ``lyapunov_grad`` may differ from autograd by this much relative to the gradient's magnitude
GRADIENT_RELATIVE_TOLERANCE = 1e-6
#: a torque may pass its bound by this much relative to the bound (``lo + w·(hi − lo)`` rounds)
BOUND_RELATIVE_TOLERANCE = 1e-12
#: doublings of the sampling box before the certified set is called unbounded
MAX_GROWTH = 12


@dataclass(frozen=True)
class Budget:
    """How hard :func:`check_system` looks."""

    states: int  # states sampled inside the certified set (plus a quarter more on its boundary)
    grid: int  # w on an even grid over the family's range (plus one random w per state)
    sharpen: int  # worst (state, w) pairs sharpened by local search
    iterations: int  # local search iterations
    rollouts: int  # constant w rolled out from the start
    until_first: bool  # stop the rollouts at the first goal entry


QUICK = Budget(states=2048, grid=5, sharpen=4, iterations=40, rollouts=5, until_first=True)
FULL = Budget(states=32768, grid=17, sharpen=16, iterations=200, rollouts=9, until_first=False)


@dataclass(frozen=True)
class CheckResult:
    """One check's outcome: ``worst`` is the worst value found (its meaning: ``measure``)."""

    name: str
    passed: bool
    worst: float
    measure: str
    #: ``sampled``, ``proof`` (an interval proof, the samples agreeing) or ``rollout``
    method: str
    detail: str
    #: where the check failed, if it did and a state shows it (angles wrapped)
    state: tuple[float, ...] | None = None
    w: float | None = None

    def line(self, state_names: tuple[str, ...] = ()) -> str:
        """One line: verdict, name, the worst value, what was done, and any counterexample."""
        text = f"{'ok  ' if self.passed else 'FAIL'} {self.name:<13} {self.measure} = {self.worst:.4g}  ({self.detail})"
        if self.state is not None:
            names = state_names if len(state_names) == len(self.state) else [f"x{i}" for i in range(len(self.state))]
            text += " at " + ", ".join(f"{n}={v:.6g}" for n, v in zip(names, self.state))
            if self.w is not None:
                text += f", w={self.w:.6g}"
        return text


@dataclass(frozen=True)
class CheckReport:
    """Every check's result for one system (``passed``: all of them)."""

    system: str
    quick: bool
    results: tuple[CheckResult, ...]
    seconds: float
    state_names: tuple[str, ...] = ()

    @property
    def passed(self) -> bool:
        return all(r.passed for r in self.results)

    @property
    def failures(self) -> tuple[CheckResult, ...]:
        return tuple(r for r in self.results if not r.passed)

    def __getitem__(self, name: str) -> CheckResult:
        for r in self.results:
            if r.name == name:
                return r
        raise KeyError(f"no check {name!r}; the checks are {', '.join(CHECKS)}")

    def lines(self) -> list[str]:
        """One line per check (what ``safe-rl check`` prints)."""
        return [r.line(self.state_names) for r in self.results]

    def __str__(self) -> str:
        verdict = "passed" if self.passed else f"{len(self.failures)} of {len(self.results)} checks failed"
        form = "quick" if self.quick else "full"
        return "\n".join([f"check of {self.system} ({form}, {self.seconds:.1f} s): {verdict}", *self.lines()])

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (non-finite numbers become ``None``)."""
        def clean(v):
            return None if isinstance(v, float) and not math.isfinite(v) else v

        return {"system": self.system, "quick": self.quick, "passed": self.passed, "seconds": round(self.seconds, 3),
                "state_names": list(self.state_names),
                "checks": [{k: (list(map(clean, v)) if isinstance(v, tuple) else clean(v))
                            for k, v in asdict(r).items()} for r in self.results]}


def stated_descent_rate(system: ControlAffineSystem) -> float:
    """The rate ``α`` in ``L̇ ≤ −α·L`` a system claims: its attribute ``descent_rate``, else its
    ``params.descent_rate`` (the double integrator's), else 0 (``L̇ ≤ 0``).

    Examples:
        >>> from safe_rl.systems import DoubleIntegrator, Pendulum
        >>> stated_descent_rate(DoubleIntegrator()), stated_descent_rate(Pendulum())
        (0.25, 0.0)
    """
    rate = getattr(system, "descent_rate", None)
    if rate is None:
        rate = getattr(getattr(system, "params", None), "descent_rate", None)
    rate = 0.0 if rate is None else rate
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not (math.isfinite(rate) and rate >= 0):
        raise ValueError(f"descent_rate must be a finite number >= 0, got {rate!r}")
    return float(rate)


# ---- the certified set, sampled ------------------------------------------------------------------
class _Set:
    """The certified set of ``system``: a box holding it, and samples inside and on its boundary."""

    def __init__(self, system: ControlAffineSystem, budget: Budget, gen: torch.Generator) -> None:
        self.system, self.gen = system, gen
        d = system.state_dim
        periods = tuple(system.periods) + (None,) * (d - len(system.periods))
        self.periodic = torch.tensor([p is not None for p in periods[:d]])
        start = system.start_state(1, dtype=F64, device="cpu").reshape(-1)[:d]
        box = _valid_box(system)
        lo = torch.empty(d, dtype=F64)
        hi = torch.empty(d, dtype=F64)
        for i in range(d):
            if periods[i] is not None:
                lo[i], hi[i] = -0.5 * periods[i], 0.5 * periods[i]
            elif box is not None:
                lo[i], hi[i] = box[i]
            else:
                lo[i], hi[i] = -1.0, 1.0
            if math.isfinite(float(start[i])) and periods[i] is None:  # the start belongs to the set
                lo[i], hi[i] = min(lo[i], start[i]), max(hi[i], start[i])
        self.bounded = self._grow(lo, hi, budget.states)
        inside = self._draw(budget.states)
        self.inside = inside
        self.boundary = self._boundary(inside, max(1, budget.states // 4)) if len(inside) else inside

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        return self.system.in_certified_set(x) & torch.isfinite(x).all(-1)

    def _uniform(self, n: int) -> torch.Tensor:
        return self.lo + (self.hi - self.lo) * torch.rand(n, len(self.lo), dtype=F64, generator=self.gen)

    def _grow(self, lo: torch.Tensor, hi: torch.Tensor, n: int) -> bool:
        """Widen the box until no sample of the set lies near a non-periodic edge, then fit it to
        the samples; False if the set still reaches the edge after :data:`MAX_GROWTH` doublings."""
        self.lo, self.hi = lo, hi
        n = max(n, 1024)
        found = False
        for _ in range(MAX_GROWTH):
            x = self._uniform(n)
            x = x[self.contains(x)]
            found = found or bool(len(x))
            if not len(x):  # a set too small for the box: shrink it around the start
                start = self.system.start_state(1, dtype=F64, device="cpu").reshape(-1)
                if not bool(self.contains(start.unsqueeze(0))[0]):
                    return True  # nothing to sample (the start check says why)
                half = 0.25 * (self.hi - self.lo)
                self.lo = torch.where(self.periodic, self.lo, start - half)
                self.hi = torch.where(self.periodic, self.hi, start + half)
                continue
            band = 0.05 * (self.hi - self.lo)
            low_edge = (x < self.lo + band).any(0) & ~self.periodic
            high_edge = (x > self.hi - band).any(0) & ~self.periodic
            if not bool((low_edge | high_edge).any()):
                pad = 0.05 * (self.hi - self.lo)
                fit_lo, fit_hi = x.amin(0) - pad, x.amax(0) + pad
                self.lo = torch.where(self.periodic, self.lo, torch.maximum(self.lo, fit_lo))
                self.hi = torch.where(self.periodic, self.hi, torch.minimum(self.hi, fit_hi))
                return True
            width = self.hi - self.lo
            self.lo = torch.where(low_edge, self.lo - width, self.lo)
            self.hi = torch.where(high_edge, self.hi + width, self.hi)
        return not found  # (a set no sample hit is not called unbounded: the other checks say it is empty)

    def _draw(self, n: int) -> torch.Tensor:
        found, drawn = [], 0
        while sum(len(f) for f in found) < n and drawn < 64 * n:
            x = self._uniform(4 * n)
            drawn += len(x)
            found.append(x[self.contains(x)])
        return torch.cat(found)[:n] if found else torch.empty(0, len(self.lo), dtype=F64)

    def _boundary(self, inside: torch.Tensor, n: int) -> torch.Tensor:
        """Points just inside the set's edge: bisection between samples inside and outside it."""
        outside = self._uniform(4 * n)
        outside = outside[~self.contains(outside)][:n]
        if not len(outside):
            return inside[:0]
        a = inside[torch.randint(len(inside), (len(outside),), generator=self.gen)]
        b = outside
        for _ in range(40):
            mid = 0.5 * (a + b)
            ok = self.contains(mid).unsqueeze(-1)
            a, b = torch.where(ok, mid, a), torch.where(ok, b, mid)
        return a

    def states(self) -> torch.Tensor:
        return torch.cat((self.inside, self.boundary))

    def perturb(self, x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        """``x`` moved by Gaussian steps of ``sigma`` times the box's widths (per row)."""
        return x + sigma.unsqueeze(-1) * (self.hi - self.lo) * torch.randn(x.shape, dtype=F64, generator=self.gen)


def _valid_box(system: ControlAffineSystem) -> list[tuple[float, float]] | None:
    """The ``feature_box`` as floats if it is well formed (one finite ``low < high`` per coordinate)."""
    box = system.feature_box
    try:
        out = [(float(lo), float(hi)) for lo, hi in box]
    except (TypeError, ValueError):
        return None
    if len(out) != system.state_dim or not all(math.isfinite(lo) and math.isfinite(hi) and lo < hi for lo, hi in out):
        return None
    return out


# ---- the sampled conditions ----------------------------------------------------------------------
def _lyapunov_and_grad(system: ControlAffineSystem, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(L(x), ∇L(x))`` with ``∇L`` by autograd; ``TypeError`` if ``lyapunov`` is not differentiable."""
    xg = x.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        lyap = system.lyapunov(xg)
        if not lyap.requires_grad:
            raise TypeError("lyapunov(x) is not differentiable by autograd (use torch operations on x)")
        (grad,) = torch.autograd.grad(lyap.sum(), xg, allow_unused=True)
    return lyap.detach(), torch.zeros_like(x) if grad is None else grad


class _Conditions:
    """The pointwise margins of checks 1–3: ``> 0`` is a violation (tolerances included)."""

    def __init__(self, system: ControlAffineSystem, rate: float) -> None:
        self.system, self.rate = system, rate
        self.low = system.control_low.to(F64).reshape(-1)
        self.high = system.control_high.to(F64).reshape(-1)

    def descent(self, x: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(margin, L̇ + α·L, counted)``: counted is False in the safe region (no descent needed)."""
        s = self.system
        lyap, grad = _lyapunov_and_grad(s, x)
        with torch.no_grad():
            xdot = s.closed_loop_prepared(x, s.prepare_param(w))
            terms = grad * xdot
            value = terms.sum(-1) + self.rate * lyap
            # a family's torque is exact only to rounding of the bounds' size (``lo + w·(hi − lo)``)
            lg = (grad.unsqueeze(-2) @ s.g(x).to(F64)).squeeze(-2)
            scale = (terms.abs().sum(-1) + self.rate * lyap.abs()
                     + (lg.abs() * torch.maximum(self.low.abs(), self.high.abs())).sum(-1))
            margin = value - DESCENT_RELATIVE_TOLERANCE * scale
            margin = torch.where(torch.isfinite(margin), margin, torch.full_like(margin, math.inf))
            counted = ~s.in_safe_region(x)
        return torch.where(counted, margin, torch.full_like(margin, -math.inf)), value, counted

    def gradient(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(margin, relative error)`` of ``lyapunov_grad`` against autograd."""
        _, auto = _lyapunov_and_grad(self.system, x)
        with torch.no_grad():
            given = self.system.lyapunov_grad(x).to(F64)
            if given.shape != auto.shape:
                raise ValueError(f"lyapunov_grad returned shape {tuple(given.shape)}, expected {tuple(auto.shape)}")
            err = (given - auto).abs().amax(-1)
            scale = torch.maximum(auto.abs().amax(-1), given.abs().amax(-1))
            floor = 1e-12 * float(scale[torch.isfinite(scale)].max()) if bool(torch.isfinite(scale).any()) else 0.0
            rel = err / (scale + floor + 1e-300)
            rel = torch.where(torch.isfinite(rel), rel, torch.full_like(rel, math.inf))
        return rel - GRADIENT_RELATIVE_TOLERANCE, rel

    def bounds(self, x: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(margin, excess)``: how far ``κ(x, w)`` lies outside ``[control_low, control_high]``."""
        with torch.no_grad():
            u = self.system.controller(x, w).to(F64)
            if u.shape != (x.shape[0], self.low.numel()):
                expected = (x.shape[0], self.low.numel())
                raise ValueError(f"controller returned shape {tuple(u.shape)}, expected {expected}")
            excess = torch.maximum(u - self.high, self.low - u).amax(-1)
            excess = torch.where(torch.isfinite(u).all(-1), excess, torch.full_like(excess, math.inf))
            scale = torch.maximum(self.low.abs(), self.high.abs()).max()
        return excess - BOUND_RELATIVE_TOLERANCE * scale, excess


def _pairs(states: torch.Tensor, low: float, high: float, grid: int, gen: torch.Generator):
    """Every state with every ``w`` of an even grid over ``[low, high]``, and once with a random ``w``."""
    ws = torch.linspace(low, high, grid, dtype=F64)
    x = states.repeat(grid + 1, 1)
    w = torch.cat((ws.repeat_interleave(len(states)),
                   low + (high - low) * torch.rand(len(states), dtype=F64, generator=gen))).unsqueeze(-1)
    return x, w


def _sharpen(margin: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], space: _Set, x: torch.Tensor,
             w: torch.Tensor, low: float, high: float, iterations: int,
             feasible: Callable[[torch.Tensor], torch.Tensor] | None = None
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batched (1+λ) local search from each row of ``(x, w)`` toward a larger ``margin``, the state
    kept in the set (and ``feasible``), ``w`` in ``[low, high]``, the step size adapting (grown
    after a success, shrunk after a failure). Returns the best ``(x, w, margin)`` per row."""
    offspring = 16
    best = margin(x, w)
    sigma = torch.full((len(x),), 0.05, dtype=F64)
    for _ in range(iterations):
        cx = space.perturb(x.repeat_interleave(offspring, 0), sigma.repeat_interleave(offspring))
        cw = (w.repeat_interleave(offspring, 0)
              + sigma.repeat_interleave(offspring).unsqueeze(-1) * (high - low)
              * torch.randn(len(cx), 1, dtype=F64, generator=space.gen)).clamp(low, high)
        ok = space.contains(cx) if feasible is None else space.contains(cx) & feasible(cx)
        m = torch.where(ok, margin(cx, cw), torch.full((len(cx),), -math.inf, dtype=F64))
        m = torch.where(torch.isnan(m), torch.full_like(m, -math.inf), m)
        m = m.reshape(len(x), offspring)
        top, arg = m.max(-1)
        rows = torch.arange(len(x)) * offspring + arg
        better = top > best
        x = torch.where(better.unsqueeze(-1), cx[rows], x)
        w = torch.where(better.unsqueeze(-1), cw[rows], w)
        best = torch.where(better, top, best)
        sigma = torch.where(better, (sigma * 1.5).clamp_max(0.25), (sigma * 0.7).clamp_min(1e-12))
    return x, w, best


def _worst(margins: torch.Tensor, k: int) -> torch.Tensor:
    order = torch.argsort(torch.nan_to_num(margins, nan=-math.inf), descending=True)
    return order[:k]


# ---- the checks ------------------------------------------------------------------------------------
def _descent(system, space: _Set, cond: _Conditions, budget: Budget) -> CheckResult:
    low, high = float(system.param_low), float(system.param_high)
    rate = cond.rate
    measure = "max L̇" if rate == 0 else f"max L̇ + {rate:g}·L"
    states = space.states()
    x, w = _pairs(states, low, high, budget.grid, space.gen)
    margin, value, counted = cond.descent(x, w)
    n_counted = int(counted.sum())
    picks = _worst(margin, budget.sharpen)
    sx, sw, sm = _sharpen(lambda a, b: cond.descent(a, b)[0], space, x[picks], w[picks], low, high,
                          budget.iterations, feasible=lambda a: ~system.in_safe_region(a))
    all_x, all_w = torch.cat((x, sx)), torch.cat((w, sw))
    all_m = torch.cat((margin, sm))
    i = int(torch.argmax(torch.nan_to_num(all_m, nan=math.inf)))
    worst_m, worst_v = cond.descent(all_x[i:i + 1], all_w[i:i + 1])[:2]
    worst = float(worst_v[0]) if n_counted else math.nan
    failed = bool(worst_m[0] > 0)
    detail = (f"{len(states)} states x {budget.grid + 1} w, {n_counted} pairs outside the safe region, "
              f"{budget.sharpen} sharpened")
    method = "sampled"
    proof = _descent_proof(system, space)
    if proof is not None and not failed:
        method = "proof"
        detail = f"{proof}; the controller sampled: {detail}"
    elif proof is not None:
        detail += f"; the proof ({proof}) does not cover this controller"
    if not n_counted:
        detail += "; no sampled state lies outside the safe region"
    if failed:
        return CheckResult("descent", False, worst, measure, method, detail + "; L rises",
                           _state(system, all_x[i]), float(all_w[i, 0]))
    return CheckResult("descent", True, worst, measure, method, detail)


def _descent_proof(system, space: _Set) -> str | None:
    """The interval proof that the torque bound admits descent on the whole certified set, if the
    system carries one that covers it (the cart-pole's force-bound certificate)."""
    from safe_rl.systems.cart_pole_feasibility import FeasibilityCertificate

    cert = getattr(system, "certificate", None)
    if not isinstance(cert, FeasibilityCertificate) or not cert.proved:
        return None
    level = float(system.certified_level)
    bound = float(torch.minimum(-system.control_low.reshape(-1), system.control_high.reshape(-1)).min())
    if cert.level < level or cert.force > bound:
        return None
    return (f"proved: |u| <= {cert.force:g} admits L̇ <= 0 on all of L <= {cert.level:.6g} "
            f"({cert.boxes} interval boxes)")


def _gradient(system, space: _Set, cond: _Conditions) -> CheckResult:
    states = space.states()
    margin, rel = cond.gradient(states)
    i = int(torch.argmax(torch.nan_to_num(margin, nan=math.inf)))
    detail = f"lyapunov_grad against autograd at {len(states)} states, tolerance {GRADIENT_RELATIVE_TOLERANCE:g}"
    if margin[i] > 0:
        return CheckResult("gradient", False, float(rel[i]), "max relative error", "sampled", detail,
                           _state(system, states[i]))
    return CheckResult("gradient", True, float(rel[i]), "max relative error", "sampled", detail)


def _bounds(system, space: _Set, cond: _Conditions, budget: Budget) -> CheckResult:
    low, high = float(system.param_low), float(system.param_high)
    states = space.states()
    x, w = _pairs(states, low, high, budget.grid, space.gen)
    margin, excess = cond.bounds(x, w)
    picks = _worst(margin, budget.sharpen)
    sx, sw, _ = _sharpen(lambda a, b: cond.bounds(a, b)[0], space, x[picks], w[picks], low, high, budget.iterations)
    all_x, all_w = torch.cat((x, sx)), torch.cat((w, sw))
    all_m, all_e = cond.bounds(all_x, all_w)
    i = int(torch.argmax(torch.nan_to_num(all_m, nan=math.inf)))
    bounds = ", ".join(f"[{a:g}, {b:g}]" for a, b in zip(cond.low.tolist(), cond.high.tolist()))
    detail = f"controller within {bounds} at {len(states)} states x {budget.grid + 1} w, {budget.sharpen} sharpened"
    if all_m[i] > 0:
        return CheckResult("torque_bounds", False, float(all_e[i]), "max excess", "sampled", detail,
                           _state(system, all_x[i]), float(all_w[i, 0]))
    return CheckResult("torque_bounds", True, float(all_e[i]), "max excess", "sampled", detail)


def _start(system, space: _Set) -> CheckResult:
    x0 = system.start_state(2, dtype=F64, device="cpu")
    if x0.shape != (2, system.state_dim):
        return CheckResult("start", False, math.nan, "L(start) - level", "sampled",
                           f"start_state(2) has shape {tuple(x0.shape)}, expected (2, {system.state_dim})")
    level, floor = float(system.certified_level), float(system.certified_floor)
    lyap = float(system.lyapunov(x0[:1])[0])
    worst = max(lyap - level, floor - lyap) if math.isfinite(lyap) else math.inf
    inside = bool(space.contains(x0).all())
    detail = f"L(start) = {lyap:.6g}, certified set {floor:.6g} <= L <= {level:.6g}"
    if not inside:
        return CheckResult("start", False, worst, "L(start) - level", "sampled", detail + "; the start lies outside it",
                           _state(system, x0[0]))
    if not space.bounded:
        return CheckResult("start", False, worst, "L(start) - level", "sampled",
                           detail + f"; the set still reaches the sampling box's edge after {MAX_GROWTH} doublings: "
                           "it looks unbounded (state a certified_floor, or a CLF that grows in every direction)")
    return CheckResult("start", True, worst, "L(start) - level", "sampled", detail + ", bounded")


@dataclass
class _Rollouts:
    ws: torch.Tensor  # (N,)
    end: torch.Tensor  # (N,) goal-entry times, NaN where not reached
    visited: torch.Tensor  # (M, d) every state visited, the start included
    lane: torch.Tensor  # (M,) the lane of each visited state
    steps: int  # lane-steps
    violations: int
    stopped_early: bool


def _rollouts(system, budget: Budget, integrator: IntegratorConfig) -> _Rollouts:
    from safe_rl.envs.factory import make_env
    from safe_rl.evaluation import parameter_steps, trial_end_times
    from safe_rl.transforms.lyapunov_constraint import uncovered_step

    low, high = float(system.param_low), float(system.param_high)
    ws = torch.linspace(low, high, budget.rollouts, dtype=F64)
    env = make_env(system, num_envs=len(ws), integrator=integrator)
    start = env.base_env.system.start_state(len(ws), dtype=F64, device="cpu")
    visited, lanes = [start], [torch.arange(len(ws))]
    counts = {"violations": 0}

    def record(entries: Iterator[dict[str, torch.Tensor]]) -> Iterator[dict[str, torch.Tensor]]:
        """Pass the rollout's entries on, keeping each running lane's state and audit."""
        running = torch.ones(len(ws), dtype=torch.bool)
        for nxt in entries:
            visited.append(nxt["observation"][running].to(F64))
            lanes.append(torch.arange(len(ws))[running])
            counts["violations"] += int((uncovered_step(nxt).reshape(-1) & running).sum())
            running = running & ~nxt["done"].reshape(-1)
            yield nxt

    end, spent = trial_end_times(record(parameter_steps(env, ws.unsqueeze(-1))), until_first=budget.until_first)
    stopped = budget.until_first and bool(torch.isfinite(end).any())
    return _Rollouts(ws, end, torch.cat(visited), torch.cat(lanes), spent, counts["violations"], stopped)


def _feature_box(system, space: _Set, roll: _Rollouts | None, roll_error: str | None) -> CheckResult:
    box = _valid_box(system)
    measure = "max excess / box width"
    if box is None:
        return CheckResult("feature_box", False, math.inf, measure, "rollout",
                           f"feature_box must hold one finite (low, high) with low < high per state coordinate "
                           f"({system.state_dim}), got {system.feature_box!r}")
    lo = torch.tensor([b[0] for b in box], dtype=F64)
    hi = torch.tensor([b[1] for b in box], dtype=F64)

    def excess(x: torch.Tensor) -> torch.Tensor:
        x = system.wrap(x)
        out = torch.maximum(lo - x, x - hi).clamp_min(0) / (hi - lo)
        return torch.where(torch.isfinite(x), out, torch.zeros_like(out)).amax(-1)

    certified = space.states()
    share = float((excess(certified) <= 0).double().mean()) if len(certified) else math.nan
    if roll is None:
        visited = system.start_state(1, dtype=F64, device="cpu")
        where = f"the start only (the rollouts failed: {roll_error})"
    else:
        visited = roll.visited
        where = f"{len(visited)} states visited by {len(roll.ws)} constant-w trials"
    e = excess(visited)
    i = int(torch.argmax(e))
    detail = f"{where}; it holds {100 * share:.1f} % of the certified set's samples"
    worst = float(e[i])
    if worst > 1e-9:
        w = None if roll is None else float(roll.ws[roll.lane[i]])
        return CheckResult("feature_box", False, worst, measure, "rollout", detail + "; a trial leaves the box",
                           _state(system, visited[i]), w)
    return CheckResult("feature_box", True, worst, measure, "rollout", detail)


def _goal(system, roll: _Rollouts | None, roll_error: str | None) -> CheckResult:
    if roll is None:
        return CheckResult("goal", False, math.nan, "best end-time (s)", "rollout",
                           f"the rollouts failed: {roll_error}")
    reached = torch.isfinite(roll.end)
    limit = f"{system.max_steps} decisions of {system.decision_interval:g} s"
    audit = f"{roll.violations} audit violations in {roll.steps} lane-steps"
    if bool(reached.any()):
        i = int(torch.argmin(torch.where(reached, roll.end, torch.full_like(roll.end, math.inf))))
        which = ("first entry" if roll.stopped_early
                 else f"{int(reached.sum())} of {len(roll.ws)} constant w reach it within {limit}")
        return CheckResult("goal", True, float(roll.end[i]), "best end-time (s)", "rollout",
                           f"reached at w={float(roll.ws[i]):.6g} ({which}; {audit})")
    events = system.goal_event(roll.visited)
    events = torch.where(torch.isfinite(events), events, torch.full_like(events, math.inf))
    j = int(torch.argmin(events))
    return CheckResult("goal", False, math.inf, "best end-time (s)", "rollout",
                       f"no constant w of {len(roll.ws)} in [{float(roll.ws[0]):g}, {float(roll.ws[-1]):g}] "
                       f"reaches the goal within {limit} ({audit}); closest: goal_event {float(events[j]):.4g}",
                       _state(system, roll.visited[j]), float(roll.ws[roll.lane[j]]))


def _state(system, x: torch.Tensor) -> tuple[float, ...]:
    return tuple(float(v) for v in system.wrap(x.detach().reshape(1, -1))[0])


def _failed(name: str, err: Exception) -> CheckResult:
    return CheckResult(name, False, math.nan, "error", "sampled", f"raised {type(err).__name__}: {err}")


def default_integrator(system: ControlAffineSystem) -> IntegratorConfig:
    """The rollouts' integrator when none is given: the native RK4 where the system has a C closed
    loop, else the eager dopri5 (what :meth:`ExperimentConfig.quick` trains with)."""
    if system.native_system() is not None:
        return IntegratorConfig(method="rk4", substeps=40, chunk=40, native=True)
    return IntegratorConfig(method="dopri5")


def check_system(system: ControlAffineSystem | str, *, quick: bool = False, seed: int = 0,
                 integrator: IntegratorConfig | None = None, system_params: Mapping[str, Any] | None = None,
                 budget: Budget | None = None) -> CheckReport:
    """Try to falsify ``system``'s CLF conditions over its certified set (see the module).

    Args:
        system: a system, or a name for :func:`~safe_rl.systems.make_system` (a registered name,
            ``"package.module:ClassName"`` or an entry point), built with ``system_params``.
        quick: the cheap form ``safe-rl train`` runs first (:data:`QUICK`; else :data:`FULL`).
        seed: of the sampling (the same seed, the same samples).
        integrator: of the goal rollouts (default: :func:`default_integrator`).
        budget: overrides ``quick``'s sample counts.

    Returns:
        A :class:`CheckReport`; ``report.passed`` is True when no check found a counterexample.

    Examples:
        >>> from safe_rl.check import check_system
        >>> print(check_system("double_integrator", quick=True)["descent"].measure)
        max L̇ + 0.25·L
    """
    began = time.perf_counter()
    if isinstance(system, str):
        from safe_rl.systems.registry import make_system

        name = system
        system = make_system(system, **dict(system_params or {}))
    else:
        if system_params:
            raise ValueError("system_params need a system name, not an instance")
        name = type(system).__name__
    if not isinstance(system, ControlAffineSystem):
        raise ValueError(f"check_system needs a ControlAffineSystem, got {type(system).__name__}")
    budget = budget or (QUICK if quick else FULL)
    gen = torch.Generator().manual_seed(int(seed))
    results: dict[str, CheckResult] = {}
    space = cond = None
    try:
        space = _Set(system, budget, gen)
    except Exception as err:  # a system that cannot even be sampled fails every sampled check
        for check in ("descent", "gradient", "torque_bounds", "start"):
            results[check] = _failed(check, err)
    if space is not None:
        try:
            cond = _Conditions(system, stated_descent_rate(system))
        except Exception as err:
            for check in ("descent", "gradient", "torque_bounds"):
                results[check] = _failed(check, err)
        empty = len(space.states()) == 0
        for check, run in (("descent", lambda: _descent(system, space, cond, budget)),
                           ("gradient", lambda: _gradient(system, space, cond)),
                           ("torque_bounds", lambda: _bounds(system, space, cond, budget)),
                           ("start", lambda: _start(system, space))):
            if check in results:
                continue
            if empty and check != "start":
                results[check] = CheckResult(check, False, math.nan, "states", "sampled",
                                             "no state of the certified set could be sampled")
                continue
            try:
                results[check] = run()
            except Exception as err:
                results[check] = _failed(check, err)
    roll, roll_error = None, None
    try:
        roll = _rollouts(system, budget, integrator or default_integrator(system))
    except Exception as err:
        roll_error = f"{type(err).__name__}: {err}"
    try:
        results["feature_box"] = (_feature_box(system, space, roll, roll_error) if space is not None
                                  else _failed("feature_box", ValueError("the certified set could not be sampled")))
    except Exception as err:
        results["feature_box"] = _failed("feature_box", err)
    results["goal"] = _goal(system, roll, roll_error)
    return CheckReport(name, quick, tuple(results[c] for c in CHECKS), time.perf_counter() - began,
                       tuple(system.state_names))
