"""The torques that make a CLF descend at a required rate, for one control input (closed form).

For a control-affine system with one input, ``L̇ = L_f L + L_g L·u`` is affine in ``u``, so
the condition ``L̇ ≤ −α·L`` holds on a half-line of torques; intersected with the bounds
``[low, high]`` it is an interval. Shared by base-controller families built on it
(:class:`~safe_rl.systems.DoubleIntegrator`) and by safety filters.
"""

from __future__ import annotations

import torch


def boundary_torque(lf: torch.Tensor, lg: torch.Tensor, lyapunov: torch.Tensor,
                    alpha: float | torch.Tensor) -> torch.Tensor:
    """The torque with ``lf + lg·u = −α·L`` exactly, elementwise (``−(lf + α·L)`` where ``lg = 0``)."""
    safe_lg = torch.where(lg == 0, torch.ones_like(lg), lg)
    return -(alpha * lyapunov + lf) / safe_lg


def admissible_interval(lf: torch.Tensor, lg: torch.Tensor, lyapunov: torch.Tensor, alpha: float | torch.Tensor,
                        low: float, high: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``[lo, hi] = {u ∈ [low, high] : lf + lg·u ≤ −α·L}`` elementwise, and whether it is non-empty.

    When it is empty, both ends collapse onto the bound that decreases ``L`` the most
    (``low`` if ``lg > 0``, ``high`` if ``lg < 0``), so ``lo + w·(hi − lo)`` is always a valid
    torque. With ``lg = 0`` the interval is the whole box if ``lf ≤ −α·L`` (else empty, both
    ends at ``low``).

    Examples:
        >>> import torch
        >>> lo, hi, ok = admissible_interval(torch.tensor([1.0]), torch.tensor([2.0]), torch.tensor([1.0]),
        ...                                  0.5, -1.0, 1.0)
        >>> lo.item(), hi.item(), ok.item()  # 1 + 2u ≤ −0.5  ⇔  u ≤ −0.75
        (-1.0, -0.75, True)
    """
    rhs = -alpha * lyapunov - lf  # need lg·u ≤ rhs
    positive, negative = lg > 0, lg < 0
    bound = boundary_torque(lf, lg, lyapunov, alpha)
    lo = torch.full_like(bound, low)
    hi = torch.full_like(bound, high)
    lo = torch.where(negative, bound.clamp(low, high), lo)  # u ≥ bound
    hi = torch.where(positive, bound.clamp(low, high), hi)  # u ≤ bound
    feasible = torch.where(positive, bound >= low, torch.where(negative, bound <= high, rhs >= 0))
    lo = torch.where(~feasible & negative, torch.full_like(lo, high), lo)
    hi = torch.where(~feasible & ~negative, torch.full_like(hi, low), hi)
    return lo, hi, feasible
