"""The one definition of wrapping a periodic coordinate (angles), shared by systems and features."""

from __future__ import annotations

import torch


def wrap_periodic(x: torch.Tensor, period: float) -> torch.Tensor:
    """``x`` mapped into ``[-period/2, period/2)`` (an angle of period ``2π`` into ``[-π, π)``).

    Examples:
        >>> import math, torch
        >>> wrap_periodic(torch.tensor([math.pi, -math.pi, 3 * math.pi / 2], dtype=torch.float64), 2 * math.pi)
        tensor([-3.1416, -3.1416, -1.5708], dtype=torch.float64)
    """
    half = 0.5 * period
    return torch.remainder(x + half, period) - half
