"""Radial-basis-function networks on a grid (paper eq. 17–18), as an ``nn.Module``.

Units sit on the Cartesian product of per-dimension centre grids; a unit's activation is the
product of one Gaussian per dimension, ``ρ = Π_j exp(−(x_j − c_j)² / σ_j)``, so the
``Π_j n_j`` activations are an outer product of ``Σ_j n_j`` exponentials. Periodic dimensions
(angles) measure the distance the short way round. The output is linear in the weights:
``f(x) = W · φ(x)``, with one weight tensor per output (e.g. one per discrete action).

With ``num_lanes=L`` the module holds ``L`` independent weight sets and expects inputs with a
leading lane dimension of size ``L`` (lane ``i`` uses weights ``i``): ``L`` runs train as lanes
of one batched env. Without it, it is one ordinary network on inputs of any batch shape.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from safe_rl.periodic import wrap_periodic

#: total exponent beyond which an activation is flushed to exactly zero: e^-700 ≈ 1e-304 is still a
#: normal float64, so no product of per-dimension factors can become a (slow) denormal
_FLUSH = 700.0


def check_grid_options(width_scale: float, periodic_offset: float) -> None:
    """The one check of the grid's shape options: ``width_scale > 0`` (finite) and
    ``periodic_offset ∈ [0, 1)``; ``ValueError`` naming the first that is not.

    Examples:
        >>> check_grid_options(1.0, 1.0)
        Traceback (most recent call last):
        ...
        ValueError: periodic_offset must lie in [0, 1), got 1.0
    """
    if not 0 < width_scale < math.inf:
        raise ValueError(f"width_scale must be a finite number > 0, got {width_scale!r}")
    if not 0.0 <= periodic_offset < 1.0:
        raise ValueError(f"periodic_offset must lie in [0, 1), got {periodic_offset!r}")


class RBFNetwork(nn.Module):
    """A grid of Gaussian units with a linear read-out.

    Args:
        low: per-dimension lower end of the centres' range.
        high: per-dimension upper end. For a periodic dimension, ``low`` and ``high`` are the
            period's ends (e.g. ``-π, π``): its ``n`` centres are spaced ``(high − low)/n`` apart
            around the circle; otherwise ``n`` centres span ``[low, high]`` inclusively.
        num_centers: centres per dimension.
        periods: per dimension, the period or ``None``.
        width_scale: ``σ_j = (width_scale·Δ_j)²`` in eq. 18, with ``Δ_j`` the centre spacing.
        num_outputs: number of linear outputs.
        num_lanes: if given, hold that many independent weight sets (leading lane dimension).
        normalize: divide the activations by their sum (a normalized RBF network).
        init: initial value of every weight.
        periodic_offset: for periodic dimensions, where the first centre sits, as a fraction of
            the spacing past ``low`` (0: on ``low``; 0.5: halfway between two grid points).

    Examples:
        >>> import math, torch
        >>> from safe_rl.modules import RBFNetwork
        >>> net = RBFNetwork(low=[-math.pi, -3], high=[math.pi, 3], num_centers=[34, 31],
        ...                  periods=[2 * math.pi, None])
        >>> net.num_units
        1054
        >>> net(torch.zeros(5, 2, dtype=torch.float64)).shape
        torch.Size([5, 1])
    """

    def __init__(self, low: Sequence[float], high: Sequence[float], num_centers: Sequence[int],
                 periods: Sequence[float | None] | None = None, *, width_scale: float = 1.0,
                 num_outputs: int = 1, num_lanes: int | None = None, normalize: bool = False,
                 init: float = 0.0, periodic_offset: float = 0.0, dtype: torch.dtype = torch.float64,
                 device: torch.device | str | None = None) -> None:
        super().__init__()
        dims = len(num_centers)
        periods = list(periods) if periods is not None else [None] * dims
        if not (len(low) == len(high) == dims == len(periods)) or dims == 0:
            raise ValueError("low, high, num_centers and periods must have one entry per input dimension")
        if any(int(n) != n or n < 1 for n in num_centers):
            raise ValueError(f"num_centers must be positive integers, got {list(num_centers)}")
        if any(not h > l for l, h in zip(low, high)):
            raise ValueError(f"high must exceed low in every dimension, got low={list(low)}, high={list(high)}")
        check_grid_options(width_scale, periodic_offset)
        if num_outputs < 1:
            raise ValueError(f"num_outputs must be >= 1, got {num_outputs!r}")
        if num_lanes is not None and num_lanes < 1:
            raise ValueError(f"num_lanes must be >= 1, got {num_lanes!r}")
        self.num_centers = [int(n) for n in num_centers]
        self.periods = periods
        self.num_outputs = num_outputs
        self.num_lanes = num_lanes
        self.normalize = normalize
        for j, (lo, hi, n, period) in enumerate(zip(low, high, self.num_centers, periods)):
            if period is not None:
                spacing = (hi - lo) / n
                c = lo + spacing * (torch.arange(n, dtype=dtype) + periodic_offset)
            else:
                spacing = (hi - lo) / max(n - 1, 1)
                c = torch.linspace(lo, hi, n, dtype=dtype)
            self.register_buffer(f"centers_{j}", c.to(device))
            self.register_buffer(f"inv_width_{j}", torch.tensor(1.0 / (width_scale * spacing) ** 2, dtype=dtype,
                                                                device=device))
        shape = (num_outputs, self.num_units) if num_lanes is None else (num_lanes, num_outputs, self.num_units)
        self.weight = nn.Parameter(torch.full(shape, float(init), dtype=dtype, device=device))

    @property
    def num_units(self) -> int:
        """Number of Gaussian units, ``Π_j n_j``."""
        return math.prod(self.num_centers)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Activations ``φ(x)``, shape ``(..., num_units)`` (row-major over the grid)."""
        phi = None
        flush = _FLUSH / len(self.periods)  # per dimension, so the product stays >= e^-700
        for j, period in enumerate(self.periods):
            d = x[..., j:j + 1] - getattr(self, f"centers_{j}")  # (..., n_j)
            if period is not None:
                d = wrap_periodic(d, period)
            arg = d * d * getattr(self, f"inv_width_{j}")
            far = arg > flush
            if arg.requires_grad:  # (autograd needs exp's output untouched)
                g = torch.exp(-arg).masked_fill(far, 0.0)
            else:  # the same numbers, in place: exp(-arg), 0 beyond the flush
                g = arg.neg_().exp_().masked_fill_(far, 0.0)
            phi = g if phi is None else (phi.unsqueeze(-1) * g.unsqueeze(-2)).flatten(-2)
        if self.normalize:
            phi = phi / phi.sum(-1, keepdim=True).clamp_min(1e-300)
        return phi

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Outputs ``(..., num_outputs)``."""
        return self.readout(self.features(x))

    def readout(self, phi: torch.Tensor) -> torch.Tensor:
        """The linear layer: ``W · φ`` per output (and per lane)."""
        if self.num_lanes is None:
            return phi @ self.weight.transpose(0, 1)
        if phi.shape[0] != self.num_lanes:
            raise ValueError(f"expected {self.num_lanes} lanes in the leading dimension, got {phi.shape[0]}")
        # (L, B, U) @ (L, U, O): one batched GEMM, several times faster than the equivalent
        # einsum at 20 lanes, and each lane's result does not depend on the other lanes
        lanes, units = self.num_lanes, phi.shape[-1]
        out = torch.matmul(phi.reshape(lanes, -1, units), self.weight.transpose(1, 2))
        return out.reshape(*phi.shape[:-1], self.num_outputs)
