"""Fixed-step classical Runge–Kutta (RK4) over one decision interval.

The interval is split into ``substeps`` equal steps, run in chunks of ``chunk`` unrolled steps
so that one ``torch.compile``-d chunk covers many small tensor operations in one call.
"""

from __future__ import annotations

from typing import Callable

import torch

from safe_rl.integration.events import IntervalResult, detect_entry, first_crossing

Rhs = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def rk4_chunk(rhs: Rhs, event: Callable | None, h: float, steps: int, x, k1, w, t, hit, seg_x0, seg_f0,
              seg_x1, seg_f1, seg_t):
    """``steps`` RK4 steps of size ``h`` for ``ẋ = rhs(x, w)``, branch-free (compilable).

    The step in which a lane first enters the goal is recorded (``seg_*``: its start and end
    states and vector fields and its start time) for :func:`first_crossing` to refine later.
    Shapes: ``x, k1, seg_x*, seg_f*`` are ``(N, n)``; ``t, seg_t`` ``(N, 1)``; ``hit`` bool
    ``(N, 1)``.
    """
    h_t = torch.full_like(t, h)
    g0 = event(x).unsqueeze(-1) if event is not None else None
    for _ in range(steps):
        k2 = rhs(x + (0.5 * h) * k1, w)
        k3 = rhs(x + (0.5 * h) * k2, w)
        k4 = rhs(x + h * k3, w)
        x_new = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        k_new = rhs(x_new, w)
        if event is not None:
            new = detect_entry(event, x, k1, x_new, k_new, h_t, g0) & ~hit
            seg_x0, seg_f0 = torch.where(new, x, seg_x0), torch.where(new, k1, seg_f0)
            seg_x1, seg_f1 = torch.where(new, x_new, seg_x1), torch.where(new, k_new, seg_f1)
            seg_t = torch.where(new, t, seg_t)
            hit = hit | new
            g0 = event(x_new).unsqueeze(-1)
        x, k1, t = x_new, k_new, t + h
    return x, k1, t, hit, seg_x0, seg_f0, seg_x1, seg_f1, seg_t


def integrate_rk4(rhs: Rhs, x0: torch.Tensor, w: torch.Tensor, duration: float, *,
                  event: Callable | None = None, substeps: int = 40, chunk: int = 5,
                  chunk_fn: Callable | None = None) -> IntervalResult:
    """Integrate every lane of ``x0`` over ``[0, duration]`` with ``w`` held.

    ``chunk_fn`` may be a compiled ``functools.partial(rk4_chunk, rhs, event, h, chunk)``; it
    must match ``substeps`` and ``chunk``. A lane stops at its goal entry (its state is the one
    at the located crossing).
    """
    if substeps < 1 or chunk < 1 or substeps % chunk:
        raise ValueError(f"substeps ({substeps}) must be a positive multiple of chunk ({chunk})")
    h = duration / substeps
    x = x0
    k1 = rhs(x, w)
    t = torch.zeros(x.shape[0], 1, dtype=x.dtype, device=x.device)
    hit = torch.zeros_like(t, dtype=torch.bool)
    seg = (x, k1, x, k1, t)
    fn = chunk_fn or (lambda *a: rk4_chunk(rhs, event, h, chunk, *a))
    for _ in range(substeps // chunk):
        x, k1, t, hit, *seg = fn(x, k1, w, t, hit, *seg)
    hit_time = torch.full_like(t, duration)
    if event is not None and bool(hit.any()):  # refine the rare entries once per interval
        g0 = event(seg[0]).unsqueeze(-1)
        _, s_hit, x_at = first_crossing(event, *seg[:4], torch.full_like(t, h), g0)
        x = torch.where(hit, x_at, x)
        hit_time = torch.where(hit, seg[4] + s_hit * h, hit_time)
    return IntervalResult(x=x, hit=hit.squeeze(-1), hit_time=hit_time.squeeze(-1), attempts=substeps)
