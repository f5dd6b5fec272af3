"""Fixed-step classical Runge–Kutta (RK4) over one decision interval, in column form.

The interval is split into ``substeps`` equal steps, run in chunks of ``chunk`` unrolled steps
so that one ``torch.compile``-d chunk covers many small tensor operations in one call.

The state travels as a tuple of ``(N, 1)`` columns rather than one ``(N, n)`` tensor: with no
``torch.cat`` between stages, inductor fuses a whole chunk (every stage, the event test and the
bookkeeping) into one loop over lanes, which is what makes a compiled interval cheap. A
right-hand side written for ``(N, n)`` tensors is adapted with :func:`as_columns`.
"""

from __future__ import annotations

from typing import Callable

import torch

from safe_rl.integration.clf import descent_allowance
from safe_rl.integration.events import IntervalResult, detect_entry, first_crossing

Columns = tuple[torch.Tensor, ...]  # one (N, 1) tensor per state dimension
ColumnRhs = Callable[[Columns, torch.Tensor], Columns]
ColumnEvent = Callable[[Columns], torch.Tensor]  # (N,) ≤ 0 inside the goal

#: RK4 substeps per decision interval (40 is the pendulum's; 10⁴ is already 250 times as much work)
MAX_SUBSTEPS = 10_000

#: a lane whose interval leaves ``L``'s allowance is integrated again with twice the substeps, up to
#: this many times (then it ends NaN): refinement only where the fixed step is too coarse
REFINEMENTS = 4


def as_columns(rhs: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> ColumnRhs:
    """Adapt ``rhs(x (N, n), w) -> (N, n)`` to the column form (correct, but not fused)."""

    def rhs_columns(cols: Columns, w: torch.Tensor) -> Columns:
        return tuple(rhs(torch.cat(cols, -1), w).split(1, -1))

    return rhs_columns


def event_as_columns(event: Callable[[torch.Tensor], torch.Tensor]) -> ColumnEvent:
    """Adapt ``event(x (N, n)) -> (N,)`` to the column form."""
    return lambda cols: event(torch.cat(cols, -1))


def check_substeps(substeps: int, chunk: int | None = None) -> None:
    """Raise ``ValueError`` unless ``substeps`` is an integer in ``[1, MAX_SUBSTEPS]`` (and a positive
    multiple of ``chunk``, if given): the one rule for RK4's step count."""
    if isinstance(substeps, bool) or not isinstance(substeps, int) or not 1 <= substeps <= MAX_SUBSTEPS:
        raise ValueError(f"substeps must be an integer in [1, {MAX_SUBSTEPS}], got {substeps!r}")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1 or substeps % chunk):
        raise ValueError(f"substeps ({substeps}) must be a positive multiple of chunk ({chunk!r})")


def _axpy(x: Columns, a: float, k: Columns) -> Columns:
    return tuple(xi + a * ki for xi, ki in zip(x, k))


def _where(mask: torch.Tensor, a: Columns, b: Columns) -> Columns:
    return tuple(torch.where(mask, ai, bi) for ai, bi in zip(a, b))


def rk4_chunk(rhs: ColumnRhs, event: ColumnEvent | None, h: float, steps: int, x: Columns, w, t, hit,
              seg_x0: Columns, seg_f0: Columns, seg_x1: Columns, seg_f1: Columns, seg_t):
    """``steps`` RK4 steps of size ``h`` for ``ẋ = rhs(x, w)``, branch-free (compilable).

    The step in which a lane first enters the goal is recorded (``seg_*``: its start and end
    states and vector fields and its start time) for :func:`rk4_refine`. ``t, seg_t`` are
    ``(N, 1)``; ``hit`` is bool ``(N, 1)``.
    """
    k1 = rhs(x, w)
    g0 = event(x).unsqueeze(-1) if event is not None else None
    h_t = torch.full_like(t, h)
    for _ in range(steps):
        k2 = rhs(_axpy(x, 0.5 * h, k1), w)
        k3 = rhs(_axpy(x, 0.5 * h, k2), w)
        k4 = rhs(_axpy(x, h, k3), w)
        x_new = tuple(xi + (h / 6.0) * (a + 2 * b + 2 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4))
        k_new = rhs(x_new, w)
        if event is not None:
            new = detect_entry(event, x, k1, x_new, k_new, h_t, g0) & ~hit
            seg_x0, seg_f0 = _where(new, x, seg_x0), _where(new, k1, seg_f0)
            seg_x1, seg_f1 = _where(new, x_new, seg_x1), _where(new, k_new, seg_f1)
            seg_t = torch.where(new, t, seg_t)
            hit = hit | new
            g0 = event(x_new).unsqueeze(-1)
        x, k1, t = x_new, k_new, t + h
    return x, t, hit, seg_x0, seg_f0, seg_x1, seg_f1, seg_t


def rk4_refine(event: ColumnEvent, h: float, duration: float, x: Columns, hit, seg_x0: Columns,
               seg_f0: Columns, seg_x1: Columns, seg_f1: Columns, seg_t):
    """Locate the entry inside each hit lane's recorded step; branch-free over all lanes.

    Returns the state at the interval's end (non-hit lanes) or at the entry (hit lanes), and
    the entry time from the interval start (``duration`` for non-hit lanes), ``(N, 1)``.
    """
    h_t = torch.full_like(seg_t, h)
    g0 = event(seg_x0).unsqueeze(-1)
    _, s_hit, x_at = first_crossing(event, seg_x0, seg_f0, seg_x1, seg_f1, h_t, g0)
    hit_time = torch.where(hit, seg_t + s_hit * h, torch.full_like(seg_t, duration))
    return _where(hit, x_at, x), hit_time


def integrate_rk4(rhs: ColumnRhs | Callable, x0: torch.Tensor, w: torch.Tensor, duration: float, *,
                  event: Callable | None = None, substeps: int = 40, chunk: int = 5,
                  chunk_fn: Callable | None = None, refine_fn: Callable | None = None,
                  columns: bool = False, lyapunov: Callable | None = None, slack: float = 0.0) -> IntervalResult:
    """Integrate every lane of ``x0`` (``(N, n)``) over ``[0, duration]`` with ``w`` held.

    ``rhs`` and ``event`` take ``(N, n)`` tensors, or columns when ``columns=True``.
    ``chunk_fn``/``refine_fn`` may be compiled ``functools.partial``s of :func:`rk4_chunk`
    (with ``h = duration / substeps`` and ``chunk``) and :func:`rk4_refine`; the refinement
    runs only in intervals where a lane entered the goal. A lane stops at its goal entry (its state is the one at the
    located crossing).

    ``lyapunov``: ``L(x) -> (N,)`` (on ``(N, n)`` tensors) of a closed loop that descends by
    construction. A lane whose end state (or goal entry) is not within
    :func:`~safe_rl.integration.clf.descent_allowance` of its ``L`` at the start with this
    ``slack`` is integrated again with twice the substeps, up to :data:`REFINEMENTS` times, and
    ends NaN (no hit) if it still is not.
    """
    check_substeps(substeps, chunk)
    if not columns:
        rhs = as_columns(rhs)
        event = event_as_columns(event) if event is not None else None
    x, hit, hit_time = _rk4_pass(rhs, event, x0, w, duration, substeps, chunk, chunk_fn, refine_fn)
    if lyapunov is not None:
        l_start = lyapunov(x0)

        def outside(x_end, elapsed):  # NaN counts as outside
            return ~(lyapunov(x_end) <= descent_allowance(l_start, slack, elapsed, duration))

        over = outside(x, hit_time)
        for refinement in range(1, REFINEMENTS + 1):
            if not bool(over.any()):
                break
            idx = over.nonzero().squeeze(-1)
            x_r, hit_r, time_r = _rk4_pass(rhs, event, x0[idx], w[idx], duration, substeps << refinement, chunk,
                                           None, None)  # (the compiled chunks are for the first pass's step)
            x, hit, hit_time = x.index_copy(0, idx, x_r), hit.index_copy(0, idx, hit_r), \
                hit_time.index_copy(0, idx, time_r)
            over = outside(x, hit_time)
        if bool(over.any()):  # no refinement keeps L within its allowance: the lane ends, flagged
            x = torch.where(over.unsqueeze(-1), torch.full_like(x, float("nan")), x)
            hit = hit & ~over
            hit_time = torch.where(over, torch.full_like(hit_time, duration), hit_time)
    return IntervalResult(x=x, hit=hit, hit_time=hit_time, attempts=substeps)


def _rk4_pass(rhs: ColumnRhs, event: ColumnEvent | None, x0: torch.Tensor, w: torch.Tensor, duration: float,
              substeps: int, chunk: int, chunk_fn: Callable | None, refine_fn: Callable | None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One RK4 pass of ``substeps`` over the interval: ``(x (N, n), hit (N,), hit_time (N,))``."""
    h = duration / substeps
    # Inputs shaped like the chunks' own outputs (contiguous, no aliasing): otherwise the first
    # chunk of every interval is a compiled graph of its own (one more cold compile)
    x = tuple(col.contiguous() for col in x0.split(1, -1))
    t = torch.zeros(x0.shape[0], 1, dtype=x0.dtype, device=x0.device)
    hit = torch.zeros_like(t, dtype=torch.bool)
    seg = (*(tuple(torch.zeros_like(t) for _ in x) for _ in range(4)), torch.zeros_like(t))
    fn = chunk_fn or (lambda *a: rk4_chunk(rhs, event, h, chunk, *a))
    for _ in range(substeps // chunk):
        x, t, hit, *seg = fn(x, w, t, hit, *seg)
    hit_time = torch.full_like(t, duration)
    # the refinement changes nothing for lanes that did not enter the goal (their state and
    # ``hit_time = duration`` pass through), so eagerly it only runs when one did; inside a
    # compiled graph it always runs (no data-dependent branch to break the graph)
    if event is not None and (torch.compiler.is_compiling() or bool(hit.any())):
        refine = refine_fn or (lambda *a: rk4_refine(event, h, duration, *a))
        x, hit_time = refine(x, hit, *seg)
    return torch.cat(x, -1), hit.squeeze(-1), hit_time.squeeze(-1)
