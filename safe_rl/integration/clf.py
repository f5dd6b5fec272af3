"""The CLF-aware acceptance rule the integrators share: how far ``L`` may rise within an interval.

The audit (:class:`~safe_rl.transforms.LyapunovConstraint`) flags an interval whose end state has
``L > max(L(start), 0) + tolerance``. The integrators of a closed loop that descends by
construction (``system.descends``) accept a step only if its end state lies within
:func:`descent_allowance` — the audit's bound with a ``slack`` below its tolerance, spread evenly
over the interval — and otherwise shrink it (dopri5) or refine the interval (RK4). Integration
error therefore cannot raise ``L`` past the audit's tolerance, whatever ``rtol``, ``atol`` or
substeps; a lane whose dynamics really raise ``L`` (no step is small enough) ends non-finite and
is flagged. The C kernels write the same inequality (tested equal).
"""

from __future__ import annotations

import torch

#: the slack an env built without ``make_env`` uses: half the audit's default tolerance
DEFAULT_SLACK = 2.5e-5


def descent_allowance(start_lyapunov: torch.Tensor, slack: float, elapsed: torch.Tensor,
                      duration: float) -> torch.Tensor:
    """The largest ``L`` a lane may reach ``elapsed`` seconds into an interval of ``duration`` that
    started at ``start_lyapunov``: ``max(L(start), 0) + slack·elapsed/duration`` (so ``slack`` at
    the interval's end, below the audit's tolerance).

    Examples:
        >>> import torch
        >>> start, elapsed = torch.tensor([-1.0, 2.0], dtype=torch.float64), torch.tensor([0.125, 0.25], dtype=torch.float64)
        >>> descent_allowance(start, 1e-4, elapsed, 0.25).tolist()
        [5e-05, 2.0001]
    """
    return torch.clamp_min(start_lyapunov, 0.0) + slack * (elapsed / duration)
