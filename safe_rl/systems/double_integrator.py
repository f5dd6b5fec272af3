"""A double integrator ``p̈ = u``, ``|u| ≤ u_max``, with the CLF from the Riccati equation.

The CLF is the LQR cost-to-go ``L = xᵀPx`` with ``P`` from the continuous algebraic Riccati
equation ``AᵀP + PA − PBR⁻¹BᵀP + Q = 0``. The base controllers pick a torque inside the
*admissible interval* ``U(x) = {u ∈ [−u_max, u_max] : L̇(x, u) ≤ −α·L(x)}`` (closed form,
:func:`~safe_rl.systems.clf_interval.admissible_interval`):

    ``κ(x, w) = lo(x) + w·(hi(x) − lo(x))``,   ``w ∈ [0, 1]``,

so ``w = 0`` is the most negative admissible torque, ``w = 1`` the most positive, and every
``w`` makes ``L`` fall at least at rate ``α``: ``L(t) ≤ L(0)·e^{−αt}``.

Why ``U(x)`` is never empty on the level set the start lies in: with ``s = BᵀPx``, the Riccati
equation gives ``L_f L = s²/r − xᵀQx`` and ``L_g L = 2s``, so the bang ``u = −u_max·sgn(s)``
yields ``L̇ = s²/r − 2·u_max·|s| − xᵀQx ≤ −xᵀQx`` wherever ``|s| ≤ 2·r·u_max``. On
``{L ≤ c*}``, ``c* = (2·r·u_max)² / BᵀPB``, that bound holds everywhere (the largest ``|bᵀx|``
on ``{xᵀPx ≤ c}`` is ``√(c·bᵀP⁻¹b)``), and ``xᵀQx ≥ (λ_min(Q)/λ_max(P))·L``; so any
``α < λ_min(Q)/λ_max(P)`` is feasible there (checked at construction), and the set is invariant.

The time-optimal control under ``|u| ≤ u_max`` alone is bang-bang with one switch, and its
minimum time to the origin is known in closed form (:func:`minimum_time_to_origin`): an exact
check of the price-of-safety bound. The family contains both bangs wherever they are
admissible, so a learner switching ``w`` from 0 to 1 can come close to it, while every
constant ``w`` is several times slower.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.linalg import solve_continuous_are

from safe_rl.systems.base import ControlAffineSystem
from safe_rl.systems.clf_interval import admissible_interval
from safe_rl.systems.params import (MAX_DECISION_INTERVAL, require_finite, require_positive, require_positive_int,
                                    resolve_params)

POSITION = 0
VELOCITY = 1


@dataclass(frozen=True)
class DoubleIntegratorParams:
    """Constants of the double-integrator task."""

    #: torque (acceleration) bound
    u_max: float = 1.0
    #: LQR state weights Q = diag(q_position, q_velocity) and control weight r
    q_position: float = 1.0
    q_velocity: float = 1.0
    r: float = 1.0
    #: every trial starts at rest at this position
    start_position: float = 1.0
    #: goal: ‖(p, v)‖₂ ≤ goal_radius
    goal_radius: float = 0.05
    #: required descent rate α of L̇ ≤ −α·L (must stay below λ_min(Q)/λ_max(P), checked)
    descent_rate: float = 0.25
    decision_interval: float = 0.1
    max_steps: int = 300

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first impossible value."""
        require_positive(self, "u_max", "q_position", "q_velocity", "r", "goal_radius", "descent_rate")
        require_positive(self, "decision_interval", most=MAX_DECISION_INTERVAL)
        require_finite(self, "start_position")
        require_positive_int(self, "max_steps")


def minimum_time_to_origin(position: float, velocity: float, u_max: float = 1.0) -> float:
    """Closed-form minimum time from ``(p, v)`` to the origin with ``|u| ≤ u_max``.

    The switching curve is ``p = −v|v|/(2·u_max)``; above it the optimal control is
    ``−u_max`` then ``+u_max``, below it the reverse.

    Examples:
        >>> minimum_time_to_origin(1.0, 0.0)  # 2·√(p/u_max) from rest
        2.0
    """
    p, v, u = float(position), float(velocity), float(u_max)
    sigma = p + v * abs(v) / (2 * u)
    if sigma > 0:
        return (v + 2 * math.sqrt(u * p + 0.5 * v * v)) / u
    if sigma < 0:
        return (-v + 2 * math.sqrt(-u * p + 0.5 * v * v)) / u
    return abs(v) / u


class DoubleIntegrator(ControlAffineSystem):
    """``p̈ = u`` with the admissible-interval family ``κ(x, w) = lo + w·(hi − lo)`` (see the module).

    Examples:
        >>> import torch
        >>> from safe_rl.systems import DoubleIntegrator
        >>> di = DoubleIntegrator()
        >>> x = di.start_state(2)
        >>> bool((di.lyapunov(x) < di.safe_level).all())
        True
        >>> di.controller(x, torch.tensor([[0.0], [1.0]], dtype=torch.float64)).squeeze(-1).tolist()
        [-1.0, -0.2165063509461097]
    """

    state_names = ("position", "velocity")
    control_dim = 1
    periods = (None, None)
    param_unit = 1.0

    def __init__(self, params: DoubleIntegratorParams | None = None, **overrides: float) -> None:
        self.params = params = resolve_params(params, DoubleIntegratorParams, overrides)
        self.decision_interval = params.decision_interval
        self.max_steps = int(params.max_steps)
        a = np.array([[0.0, 1.0], [0.0, 0.0]])
        b = np.array([[0.0], [1.0]])
        p = solve_continuous_are(a, b, np.diag([params.q_position, params.q_velocity]), np.array([[params.r]]))
        self.P = torch.tensor(p, dtype=torch.float64)
        self._p = tuple(float(v) for v in p.reshape(-1))  # P00, P01, P10, P11 as floats (column fast path)
        #: the invariant level set {L ≤ safe_level} on which the admissible interval is never empty
        self.safe_level = (2 * params.r * params.u_max) ** 2 / float(p[1, 1])
        max_rate = min(params.q_position, params.q_velocity) / float(np.linalg.eigvalsh(p).max())
        if not params.descent_rate < max_rate:
            raise ValueError(f"descent_rate must be below λ_min(Q)/λ_max(P) = {max_rate:.4g} to be feasible on the "
                             f"whole invariant set, got {params.descent_rate!r}")
        x0 = torch.tensor([params.start_position, 0.0], dtype=torch.float64)
        if not float(x0 @ self.P @ x0) < self.safe_level:
            raise ValueError(f"start_position {params.start_position!r} lies outside the invariant level set "
                             f"L ≤ {self.safe_level:.4g} on which a descending torque always exists")
        extent = [math.sqrt(float(x0 @ self.P @ x0) * float(torch.linalg.inv(self.P)[i, i])) for i in range(2)]
        #: the ellipse {L ≤ L(x0)} that trajectories never leave, padded by 5 %
        self.feature_box = tuple((-1.05 * e, 1.05 * e) for e in extent)

    # ---- dynamics ------------------------------------------------------------------------------
    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift ``(v, 0)``."""
        return torch.stack((x[..., VELOCITY], torch.zeros_like(x[..., VELOCITY])), -1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input matrix ``(0, 1)ᵀ``."""
        col = torch.zeros_like(x)
        col[..., VELOCITY] = 1.0
        return col.unsqueeze(-1)

    @property
    def control_low(self) -> torch.Tensor:
        return torch.tensor([-self.params.u_max], dtype=torch.float64)

    @property
    def control_high(self) -> torch.Tensor:
        return torch.tensor([self.params.u_max], dtype=torch.float64)

    # ---- CLF and goal ----------------------------------------------------------------------------
    def lyapunov(self, x: torch.Tensor) -> torch.Tensor:
        """``L = xᵀPx``."""
        P = self.P.to(x)
        return torch.einsum("...i,ij,...j->...", x, P, x)

    def lyapunov_grad(self, x: torch.Tensor) -> torch.Tensor:
        """``∂L/∂x = 2Px``."""
        return 2 * x @ self.P.to(x)

    def goal_event(self, x: torch.Tensor) -> torch.Tensor:
        """``p² + v² − r_goal²``: ≤ 0 inside the goal ball."""
        return x[..., POSITION] ** 2 + x[..., VELOCITY] ** 2 - self.params.goal_radius**2

    def goal_event_columns(self, cols: tuple[torch.Tensor, ...]) -> torch.Tensor:
        return (cols[POSITION] ** 2 + cols[VELOCITY] ** 2 - self.params.goal_radius**2).squeeze(-1)

    # ---- controller family -----------------------------------------------------------------------
    @property
    def param_low(self) -> float:
        return 0.0

    @property
    def param_high(self) -> float:
        return 1.0

    def controller(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """``lo(x) + w·(hi(x) − lo(x))`` inside the admissible interval, shape ``(..., 1)``."""
        return self._control(x[..., POSITION:POSITION + 1], x[..., VELOCITY:VELOCITY + 1], w)

    def _control(self, p: torch.Tensor, v: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        p00, p01, p10, p11 = self._p
        px0, px1 = p00 * p + p01 * v, p10 * p + p11 * v  # P x
        lyap = p * px0 + v * px1
        lf, lg = 2 * px0 * v, 2 * px1  # ∇L = 2Px; f = (v, 0), g = (0, 1)
        u_max = self.params.u_max
        lo, hi, _ = admissible_interval(lf, lg, lyap, self.params.descent_rate, -u_max, u_max)
        return lo + w * (hi - lo)

    def closed_loop(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return torch.cat(self.closed_loop_columns(tuple(x.split(1, -1)), w), -1)

    def closed_loop_columns(self, cols: tuple[torch.Tensor, ...], prepared: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(v, κ(x, w))`` on the columns ``(p, v)``."""
        p, v = cols
        return v, self._control(p, v, prepared)

    def start_state(self, batch: int, *, dtype: torch.dtype = torch.float64,
                    device: torch.device | str = "cpu") -> torch.Tensor:
        """At rest at ``start_position``."""
        x = torch.zeros(batch, 2, dtype=dtype, device=device)
        x[:, POSITION] = self.params.start_position
        return x
