"""Fixed-step classical Runge–Kutta (RK4) over one decision interval.

The interval is split into ``substeps`` equal steps, run in chunks of ``chunk`` unrolled steps
so that one ``torch.compile``-d chunk covers many small tensor operations in one call.
"""

from __future__ import annotations

from typing import Callable

import torch

from safe_rl.integration.events import IntervalResult, first_crossing

Rhs = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def rk4_chunk(rhs: Rhs, event: Callable | None, h: float, steps: int, x, k1, w, t, hit, x_hit, t_hit):
    """``steps`` RK4 steps of size ``h`` for ``ẋ = rhs(x, w)``; the goal entry is recorded once.

    Shapes: ``x, k1, x_hit`` are ``(N, n)``, ``w`` is ``(N, p)``, ``t, t_hit`` ``(N, 1)`` and
    ``hit`` ``(N, 1)`` bool. Returns the updated ``(x, k1, t, hit, x_hit, t_hit)``.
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
            inside, s_hit, x_at = first_crossing(event, x, k1, x_new, k_new, h_t, g0)
            new = inside & ~hit
            x_hit = torch.where(new, x_at, x_hit)
            t_hit = torch.where(new, t + s_hit * h, t_hit)
            hit = hit | new
            g0 = event(x_new).unsqueeze(-1)
        x, k1, t = x_new, k_new, t + h
    return x, k1, t, hit, x_hit, t_hit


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
    x_hit, t_hit = x, torch.full_like(t, duration)
    fn = chunk_fn or (lambda *a: rk4_chunk(rhs, event, h, chunk, *a))
    for _ in range(substeps // chunk):
        x, k1, t, hit, x_hit, t_hit = fn(x, k1, w, t, hit, x_hit, t_hit)
    x = torch.where(hit, x_hit, x)
    return IntervalResult(x=x, hit=hit.squeeze(-1), hit_time=t_hit.squeeze(-1), attempts=substeps)
