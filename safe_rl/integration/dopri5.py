"""Batched Dormand–Prince RK5(4) with per-lane adaptive steps (MATLAB ode45's method).

Every lane integrates ``ẋ = rhs(x, w)`` over the same interval with its own step size and the
standard error-per-step controller; a lane whose accepted step enters the goal stops at the
crossing located on the step's Hermite interpolant (``events.first_crossing``).
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import torch

from safe_rl.integration.clf import descent_allowance
from safe_rl.integration.events import IntervalResult, detect_entry, first_crossing
from safe_rl.integration.masks import any_lane

Rhs = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

# Dormand & Prince (1980): stage matrix, 5th-order weights, error weights E = B5 − B4.
_A = (
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
)
_B5 = (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84)
_E = (71 / 57600, 0.0, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525, -1 / 40)

SAFETY = 0.9
MIN_FACTOR = 0.2
MAX_FACTOR = 5.0
#: the smallest step tried; a lane whose step is rejected at this size cannot proceed at all
MIN_STEP = 1e-12
#: step attempts one lane may spend on one interval before it ends non-finite: ten times what the
#: stiffest intervals of the shipped systems need (``tests/test_certified_set.py`` holds them to it)
MAX_ATTEMPTS = 1_000
#: past a tenth of its budget a lane must keep pace: after ``n`` attempts it must have covered at
#: least ``n / max_attempts`` of the interval (:func:`behind_pace`), so a lane that crawls (a
#: state far outside every certified set, whose error allows only minute steps) ends after about
#: a tenth of the budget instead of all of it, while a lane that needs many attempts but advances
#: runs to the full budget
PACE_START = 10
#: the step factor after a step rejected because ``L`` would leave its allowance (the error
#: controller's factor if that is smaller)
CLF_SHRINK = 0.5


def behind_pace(t, spent, duration: float, max_attempts: int):
    """Lanes past a tenth of ``max_attempts`` that have covered less of the interval than their share
    of the budget: ``spent·PACE_START > max_attempts`` and ``t·max_attempts < duration·spent``
    (``t``: time reached, ``spent``: attempts, both ``(N, 1)``; the C kernel writes the same test)."""
    spent = spent.to(t.dtype)
    return (spent * PACE_START > max_attempts) & (t * max_attempts < duration * spent)


def dopri5_attempt(rhs: Rhs, event: Callable | None, rtol: float, atol: float, x, k1, w, h, g0):
    """One trial step of size ``h`` (``(N, 1)``) from ``x`` with ``k1 = rhs(x, w)``.

    Returns ``(x_new, k7, error_norm, inside)``: the 5th-order solution, the vector field there
    (first stage of the next step), the scaled RMS error (``≤ 1`` accepts) and whether the step
    enters the goal (``detect_entry``; all ``False`` without an event).
    """
    ks = [k1]
    for row in _A:
        incr = sum(a * k for a, k in zip(row, ks) if a != 0.0)
        ks.append(rhs(x + h * incr, w))
    x_new = x + h * sum(b * k for b, k in zip(_B5, ks) if b != 0.0)
    k7 = rhs(x_new, w)
    ks.append(k7)
    err = h * sum(e * k for e, k in zip(_E, ks) if e != 0.0)
    scale = atol + rtol * torch.maximum(x.abs(), x_new.abs())
    error_norm = (err / scale).pow(2).mean(-1, keepdim=True).sqrt()  # (N, 1)
    if event is None:
        return x_new, k7, error_norm, torch.zeros_like(h, dtype=torch.bool)
    return x_new, k7, error_norm, detect_entry(event, x, k1, x_new, k7, h, g0)


class Dopri5Lanes(NamedTuple):
    """What every lane of :func:`integrate_dopri5` carries from one step attempt to the next (lanes first)."""

    x: torch.Tensor  # (N, n) state reached
    k1: torch.Tensor  # (N, n) the vector field there (the next attempt's first stage)
    t: torch.Tensor  # (N, 1) time reached
    h: torch.Tensor  # (N, 1) the next step size to try
    g0: torch.Tensor | None  # (N, 1) the goal event at x (None without an event)
    l_start: torch.Tensor | None  # (N, 1) L at the interval's start (None without CLF-aware acceptance)
    active: torch.Tensor  # (N, 1) still integrating
    hit: torch.Tensor  # (N, 1) entered the goal
    x_hit: torch.Tensor  # (N, n) where it entered
    t_hit: torch.Tensor  # (N, 1) when (duration where it did not)
    spent: torch.Tensor  # (N, 1) int64 attempts spent


def dopri5_start(rhs: Rhs, x0: torch.Tensor, w: torch.Tensor, duration: float, event: Callable | None,
                 lyapunov: Callable | None) -> Dopri5Lanes:
    """Every lane of ``x0`` at the interval's start, ready for its first attempt."""
    t = torch.zeros(x0.shape[0], 1, dtype=x0.dtype, device=x0.device)
    h = torch.full_like(t, duration / 4)
    x = x0
    k1 = rhs(x, w)
    g0 = event(x).unsqueeze(-1) if event is not None else None
    # a lane whose state or derivative is not finite cannot be integrated by any step size: its end
    # state is NaN at once (the audit fails closed on it) instead of attempts until max_attempts
    finite = (torch.isfinite(x).all(-1, keepdim=True) & torch.isfinite(k1).all(-1, keepdim=True))
    l_start = None
    if lyapunov is not None:
        l_start = lyapunov(x).unsqueeze(-1)
        finite = finite & torch.isfinite(l_start)
    active = finite.clone()
    x = torch.where(finite, x, torch.full_like(x, float("nan")))
    hit = torch.zeros_like(active)
    # (x_hit a copy of x, not x itself: a compiled attempt would be compiled again for the alias)
    return Dopri5Lanes(x, k1, t, h, g0, l_start, active, hit, x.clone(), torch.full_like(t, duration),
                       torch.zeros_like(t, dtype=torch.int64))


def dopri5_advance(rhs: Rhs, event: Callable | None, rtol: float, atol: float, duration: float, max_attempts: int,
                   lyapunov: Callable | None, slack: float, w: torch.Tensor, lanes: Dopri5Lanes) -> Dopri5Lanes:
    """One step attempt of every active lane (:func:`dopri5_attempt`), accepted or rejected by the
    error and (with ``lyapunov``) the CLF allowance, and the step size controlled. A lane that is
    not active is left exactly as it is, so attempts past a lane's end change nothing. The rare branches run only where a lane needs them: the
    goal entry's location, most of an attempt's work, as a ``torch.cond`` branch under
    ``torch.compile``; the hit and cannot-proceed updates (a ``where`` each, changing only the
    lanes their masks select) unconditionally there."""
    x, k1, t, h, g0, l_start, active, hit, x_hit, t_hit, spent = lanes
    spent = spent + active.to(torch.int64)
    h_try = torch.minimum(h, duration - t).clamp_min(MIN_STEP)
    x_new, k7, err, inside = dopri5_attempt(rhs, event, rtol, atol, x, k1, w, h_try, g0)
    accept = active & (err <= 1.0)
    enter = accept & inside
    # where an accepted step leaves the lane; the entry is located only in the rare attempts that
    # enter the goal (under torch.compile as a branch of the graph: it is most of an attempt's work)
    operands = (enter, x, k1, x_new, k7, h_try, t, g0)
    if event is not None and torch.compiler.is_compiling():
        x_end, t_end = torch.cond(enter.any(), functools.partial(_enter_goal, event),
                                  functools.partial(_stay_outside, event), operands)
    elif event is not None and bool(enter.any()):
        x_end, t_end = _enter_goal(event, *operands)
    else:  # (no attempt entered the goal, or there is none)
        x_end, t_end = x_new, t + h_try
    clf_reject = None
    if lyapunov is not None:  # L must stay within its allowance, or the step is rejected
        within = lyapunov(x_end).unsqueeze(-1) <= descent_allowance(l_start, slack, t_end, duration)
        clf_reject = accept & ~within
        accept = accept & within
    new = accept & inside
    if any_lane(new):
        x_hit = torch.where(new, x_end, x_hit)
        t_hit = torch.where(new, t_end, t_hit)
        hit = hit | new
    x = torch.where(accept, x_new, x)
    k1 = torch.where(accept, k7, k1)
    t = torch.where(accept, t + h_try, t)
    if event is not None:
        g0 = torch.where(accept, event(x_new).unsqueeze(-1), g0)
    # a non-finite error shrinks the step the most (it is a rejection like any other)
    err = torch.where(torch.isnan(err), torch.full_like(err, float("inf")), err)
    factor = (SAFETY * err.clamp_min(1e-10).pow(-0.2)).clamp(MIN_FACTOR, MAX_FACTOR)
    if clf_reject is not None:
        factor = torch.where(clf_reject, factor.clamp_max(CLF_SHRINK), factor)
    h = torch.where(active, h_try * factor, h)
    active = active & ~hit & (t < duration * (1 - 1e-12))
    # cannot proceed: the controller asks for a step no larger than the smallest one, or the
    # lane falls behind pace (which includes having spent its attempts)
    stuck = active & ((h <= MIN_STEP) | behind_pace(t, spent, duration, max_attempts))
    if any_lane(stuck):  # lanes that cannot proceed end NaN; the others go on
        x = torch.where(stuck, torch.full_like(x, float("nan")), x)
        active = active & ~stuck
    return Dopri5Lanes(x, k1, t, h, g0, l_start, active, hit, x_hit, t_hit, spent)


def _enter_goal(event, enter, x, k1, x_new, k7, h, t, g0):
    """Where each lane's accepted attempt ends: at the located goal entry where it ``enter``s."""
    _, s_hit, x_at = first_crossing(event, x, k1, x_new, k7, h, g0)
    return torch.where(enter, x_at, x_new), torch.where(enter, t + s_hit * h, t + h)


def _stay_outside(event, enter, x, k1, x_new, k7, h, t, g0):
    """Where each lane's accepted attempt ends when none enters the goal: its end."""
    return x_new.clone(), t + h


def dopri5_functions(rhs: Rhs, duration: float, *, event: Callable | None, rtol: float, atol: float,
                     max_attempts: int = MAX_ATTEMPTS, lyapunov: Callable | None = None,
                     slack: float = 0.0) -> tuple[Callable, Callable]:
    """``(start, advance)`` of :func:`integrate_dopri5` for these settings: ``start(x0, w)`` is
    :func:`dopri5_start`, ``advance(w, lanes)`` one :func:`dopri5_advance`."""
    start = functools.partial(dopri5_start, rhs, duration=duration, event=event, lyapunov=lyapunov)
    advance = functools.partial(dopri5_advance, rhs, event, rtol, atol, duration, max_attempts, lyapunov, slack)
    return start, advance


#: the fields of :class:`Dopri5Lanes` no attempt changes: a compiled loop closes over them instead
#: of carrying them (torch's ``while_loop`` refuses a carried value returned unchanged, an alias)
_LOOP_INVARIANT = ("l_start",)


def dopri5_interval(start: Callable, advance: Callable, x0: torch.Tensor, w: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One interval of :func:`dopri5_functions`' ``start`` and ``advance``: ``(x, hit, hit_time,
    attempts)``, the end state (the goal entry where a lane entered), ``(N,)`` whether and when,
    and the slowest lane's attempts (a 0-d tensor: each loop pass is one attempt of every lane
    still active, so the passes are the slowest lane's attempts).

    Eagerly, the attempts run in a Python loop; under ``torch.compile`` as a ``torch.while_loop``
    of the same ``advance``, so the whole interval is one graph (one call, whatever the attempts).
    """
    lanes = start(x0, w)
    if torch.compiler.is_compiling():
        lanes = _while_active(advance, w, lanes)
    else:
        while bool(lanes.active.any()):
            lanes = advance(w, lanes)
    x = torch.where(lanes.hit, lanes.x_hit, lanes.x)
    attempts = lanes.spent.max() if lanes.spent.numel() else lanes.spent.new_zeros(())  # (no lanes: none)
    return x, lanes.hit.squeeze(-1), lanes.t_hit.squeeze(-1), attempts


def _while_active(advance: Callable, w: torch.Tensor, lanes: Dopri5Lanes) -> Dopri5Lanes:
    """``advance`` until no lane is active, as a ``torch.while_loop`` (the fields that are
    ``None`` or loop-invariant are closed over, not carried)."""
    fixed = {k: v for k, v in lanes._asdict().items() if v is None or k in _LOOP_INVARIANT}
    carried = [k for k in Dopri5Lanes._fields if k not in fixed]

    def whole(values) -> Dopri5Lanes:
        return Dopri5Lanes(**fixed, **dict(zip(carried, values)))

    def active(*values):
        return whole(values).active.any()

    def attempt(*values):
        new = advance(w, whole(values))
        return tuple(getattr(new, k) for k in carried)

    return whole(torch.while_loop(active, attempt, tuple(getattr(lanes, k) for k in carried)))


def integrate_dopri5(rhs: Rhs, x0: torch.Tensor, w: torch.Tensor, duration: float, *,
                     event: Callable | None = None, rtol: float = 1e-6, atol: float = 1e-9,
                     max_attempts: int = MAX_ATTEMPTS, interval_fn: Callable | None = None,
                     lyapunov: Callable | None = None,
                     slack: float = 0.0) -> IntervalResult:
    """Integrate every lane of ``x0`` (``(N, n)``) over ``[0, duration]`` with ``w`` held.

    Args:
        rhs: batched vector field ``(x, w) -> ẋ``; it may switch discontinuously (the step
            controller then shrinks the step around the switch).
        x0: initial states; ``w``: the held controller parameters, ``(N, p)``.
        duration: interval length in seconds.
        event: optional goal event ``(N, n) -> (N,)``, ``≤ 0`` inside the goal.
        rtol, atol: error tolerances (MATLAB's ode45 defaults are 1e-3 and 1e-6).
        max_attempts: step attempts a lane may spend on the interval. A lane that cannot proceed
            ends NaN (the audit fails closed on it), lane by lane, never as a batch-wide error: one
            whose state or derivative is not finite at once; one whose next step would be no
            larger than :data:`MIN_STEP` (the error cannot be met); one that falls behind pace
            (:func:`behind_pace`: it crawls, as a state far outside every certified set does) or
            spends ``max_attempts``. The interval's cost is bounded whatever the state.
        interval_fn: :func:`dopri5_interval` of :func:`dopri5_functions` for the same settings,
            e.g. compiled (given, it carries the settings: ``interval_fn(x0, w)``).
        lyapunov: ``L(x) -> (N,)`` of a closed loop that descends by construction: a step is then
            accepted only if its end state (or goal entry) lies within
            :func:`~safe_rl.integration.clf.descent_allowance` of the lane's ``L`` at the interval's
            start with this ``slack``; otherwise it is rejected and shrunk (by :data:`CLF_SHRINK` at
            least). A lane whose ``L`` at the start is not finite ends NaN at once.
    """
    interval = interval_fn
    if interval is None:
        start, advance = dopri5_functions(rhs, duration, event=event, rtol=rtol, atol=atol,
                                          max_attempts=max_attempts, lyapunov=lyapunov, slack=slack)
        interval = functools.partial(dopri5_interval, start, advance)
    x, hit, hit_time, attempts = interval(x0, w)
    return IntervalResult(x=x, hit=hit, hit_time=hit_time, attempts=int(attempts))
