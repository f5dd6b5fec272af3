"""The torque-limited pendulum swing-up of Perkins & Barto (paper Section 3.1–3.2).

``m·l²·θ̈ = m·g·l·sin θ − c·θ̇ + u`` with θ = 0 upright, θ wrapped to ``[-π, π)``, start
``(π, 0)`` (hanging down, stored as ``(-π, 0)`` after wrapping) and ``|u| ≤ u_max``. With the
defaults (m = l = g = 1, no damping c = 0) this is the paper's ``θ̈ = sin θ + u``.

The CLF is ``L = M_top − M`` with the mechanical energy ``M = (g/l)(1 + cos θ) + ½θ̇²``
(the paper's ``L = 2 − M``), so ``dM/dt = θ̇·(u − c·θ̇)/(m l²)``. The base controller is the
Modified Energy Ascent law MEA(θ, θ̇, w) of eq. 13–14, clipped to ``[-u_max, u_max]``; inside
the safe region G2 = {M ≥ M_top} it is replaced by the dissipation law
``u = −k·sgn(θ̇)(M − M_top)``. With damping, ``c·θ̇`` is added before the clip (it cancels the
friction wherever the torque budget allows), and ``2·c·√(g/l) < u_max`` is required so that the
clipped torque still out-pumps the friction at every speed below G2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from safe_rl.periodic import wrap_periodic
from safe_rl.systems.base import ControlAffineSystem
from safe_rl.systems.params import (MAX_DECISION_INTERVAL, require_nonnegative, require_positive,
                                    require_positive_int, resolve_params)

THETA = 0
THETA_DOT = 1


@dataclass(frozen=True)
class PendulumParams:
    """Physical and controller constants; the defaults are the paper's."""

    mass: float = 1.0
    length: float = 1.0
    gravity: float = 1.0
    #: torque bound, |u| ≤ u_max (paper: 0.225, too little for one swing)
    u_max: float = 0.225
    #: MEA's velocity threshold ε̇ (paper: 0.1)
    eps_dot: float = 0.1
    #: gain of the dissipation law inside G2 (paper: 100)
    dissipation_gain: float = 100.0
    #: taper MEA's pump to zero over the last ``|u|/k`` of energy below M_top, which makes the
    #: feedback continuous across G2's boundary (see ``Pendulum.controller``); False is the
    #: paper's law with its switch exactly at M = M_top
    taper: bool = True
    #: G1 = {‖(θ, θ̇)‖₂ ≤ goal_radius} (paper: 0.01)
    goal_radius: float = 0.01
    #: smallest controller parameter, as a fraction of u_max (see ``Pendulum.param_low``)
    param_low_fraction: float = 0.05
    #: decisions per second is 1 / decision_interval (paper: 4 Hz)
    decision_interval: float = 0.25
    #: trial limit in decisions (1600 × 0.25 s = 400 s, see Pendulum)
    max_steps: int = 1600
    #: viscous friction c (torque −c·θ̇; paper: none)
    damping: float = 0.0

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first impossible value."""
        require_positive(self, "mass", "length", "gravity", "u_max", "eps_dot", "goal_radius")
        require_positive(self, "decision_interval", most=MAX_DECISION_INTERVAL)
        require_positive(self, "param_low_fraction", most=1.0)
        require_nonnegative(self, "dissipation_gain", "damping")
        require_positive_int(self, "max_steps")
        top_speed = 2 * math.sqrt(self.gravity / self.length)  # the largest |θ̇| below G2
        if self.damping * top_speed >= self.u_max:
            raise ValueError(f"damping must stay below u_max / (2·√(g/l)) = {self.u_max / top_speed:.4g} so that "
                             f"the energy pump out-runs the friction, got {self.damping!r}")
        if 2 * self.u_max >= self.mass * self.gravity * self.length:
            raise ValueError(
                "u_max must be below half the gravity torque m·g·l so that MEA's arcsin is defined "
                f"on its whole parameter range, got u_max={self.u_max!r}"
            )


class Pendulum(ControlAffineSystem):
    """The paper's pendulum with the MEA controller family.

    The agent's parameter ``w`` is the MEA torque level. Its effective range is
    ``[param_low_fraction·u_max, 2·u_max]``: above ``2·u_max`` even MEA's half-torque branch is
    capped at ``u_max``, so a larger ``w`` changes nothing; ``w ≤ 0`` would stop or reverse the
    energy pump. The trial limit (``max_steps``, 400 s by default) lies beyond the slowest
    member of the family, ``w = 0.05·u_max`` (its end-time and the command that measures it:
    REPRODUCTION.md, choice 6).

    Examples:
        >>> import torch
        >>> from safe_rl.systems import Pendulum
        >>> p = Pendulum()
        >>> x = p.start_state(2, dtype=torch.float64, device="cpu")
        >>> p.controller(x, torch.full((2, 1), 0.225, dtype=torch.float64)).shape
        torch.Size([2, 1])
    """

    state_names = ("theta", "theta_dot")
    control_dim = 1
    periods = (2 * math.pi, None)

    def __init__(self, params: PendulumParams | None = None, **overrides: float) -> None:
        self.params = params = resolve_params(params, PendulumParams, overrides)
        self.decision_interval = params.decision_interval
        self.max_steps = int(params.max_steps)
        self._a = params.gravity / params.length  # gravity coefficient of sin θ
        self._b = 1.0 / (params.mass * params.length**2)  # torque to angular acceleration
        self._c = params.damping
        self._gravity_torque = params.mass * params.gravity * params.length
        self.energy_top = 2.0 * self._a  # M at the upright rest state
        self.param_unit = params.u_max
        self.feature_box = ((-math.pi, math.pi), (-3.0, 3.0))  # paper Section 3.3

    # ---- dynamics -------------------------------------------------------------------------
    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift ``(θ̇, (g/l) sin θ − c·θ̇/(m l²))``."""
        drift = self._a * torch.sin(x[..., THETA])
        if self._c:
            drift = drift - self._b * self._c * x[..., THETA_DOT]
        return torch.stack((x[..., THETA_DOT], drift), -1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input matrix ``(0, 1/(m l²))ᵀ``."""
        col = torch.zeros_like(x)
        col[..., THETA_DOT] = self._b
        return col.unsqueeze(-1)

    @property
    def control_low(self) -> torch.Tensor:
        return torch.tensor([-self.params.u_max], dtype=torch.float64)

    @property
    def control_high(self) -> torch.Tensor:
        return torch.tensor([self.params.u_max], dtype=torch.float64)

    # ---- energy, CLF, regions -----------------------------------------------------------------
    #: the certified set holds energies up to this multiple of M_top (see :attr:`certified_floor`)
    certified_energy_factor: float = 10.0

    @property
    def certified_floor(self) -> float:
        """``L ≥ −(factor − 1)·M_top``: the energy cap of the certified set, ``M ≤ factor·M_top``.

        ``L = M_top − M`` falls without bound as the energy grows, so the start's level set alone
        holds every fast state. Above ``M_top`` every member of the family applies the
        dissipation law, which lowers ``M``: the set below any energy cap is invariant. The cap
        is chosen well above every state a trial reaches and above the RBF feature box.
        """
        return -(self.certified_energy_factor - 1.0) * self.energy_top

    def energy(self, x: torch.Tensor) -> torch.Tensor:
        """Mechanical energy ``M = (g/l)(1 + cos θ) + ½θ̇²`` (eq. 11)."""
        return self._energy(x[..., THETA], x[..., THETA_DOT])

    def _energy(self, theta: torch.Tensor, theta_dot: torch.Tensor) -> torch.Tensor:
        """``M`` on the two state columns (the one definition :meth:`energy` and the controller use)."""
        return self._a * (1.0 + torch.cos(theta)) + 0.5 * theta_dot**2

    def lyapunov(self, x: torch.Tensor) -> torch.Tensor:
        """``L = M_top − M`` (the paper's ``2 − M``)."""
        return self.energy_top - self.energy(x)

    def lyapunov_grad(self, x: torch.Tensor) -> torch.Tensor:
        """``∂L/∂x = ((g/l) sin θ, −θ̇)``."""
        return torch.stack((self._a * torch.sin(x[..., THETA]), -x[..., THETA_DOT]), -1)

    def goal_event(self, x: torch.Tensor) -> torch.Tensor:
        """``‖(wrap θ, θ̇)‖² − r²``: ≤ 0 inside G1."""
        return self._goal_event(x[..., THETA], x[..., THETA_DOT])

    def _goal_event(self, theta_raw: torch.Tensor, theta_dot: torch.Tensor) -> torch.Tensor:
        theta = wrap_periodic(theta_raw, 2 * math.pi)
        return theta**2 + theta_dot**2 - self.params.goal_radius**2

    # ---- the MEA controller family ------------------------------------------------------------
    @property
    def param_low(self) -> float:
        return self.params.param_low_fraction * self.params.u_max

    @property
    def param_high(self) -> float:
        return 2.0 * self.params.u_max

    @property
    def param_fallback(self) -> float:
        """NaN actions become ``u_max``, Perkins & Barto's standard MEA level."""
        return self.params.u_max

    def prepare_param(self, w: torch.Tensor) -> torch.Tensor:
        """``(w, φ, ε)`` of eq. 14, computed once per interval: ``(..., 3)``."""
        ratio = w / self._gravity_torque
        phi = torch.asin(ratio)
        return torch.cat((w, phi, 0.5 * (phi - torch.asin(0.5 * ratio))), -1)

    def mea(self, theta: torch.Tensor, theta_dot: torch.Tensor, w: torch.Tensor,
            prepared: torch.Tensor | None = None) -> torch.Tensor:
        """MEA(θ, θ̇, w) of eq. 13–14 before clipping; θ must be wrapped to ``[-π, π)``.

        ``w`` is a torque; the switching sets sit where ``w`` balances gravity,
        ``φ = arcsin(w / (m g l))`` (the paper's ``arcsin w``).
        """
        p = self.prepare_param(w) if prepared is None else prepared
        phi, eps = p[..., 1:2], p[..., 2:3]
        pi = math.pi
        # E1 (closed intervals) matters while 0 < θ̇ < ε̇, E2 (half-open) while -ε̇ < θ̇ < 0
        in_e1 = ((theta - (phi - pi)).abs() <= eps) | ((theta + phi).abs() <= eps)
        d2a = theta - phi
        d2b = theta - (pi - phi)
        in_e2 = ((d2a > -eps) & (d2a <= eps)) | ((d2b > -eps) & (d2b <= eps))
        slow = theta_dot.abs() < self.params.eps_dot
        half = slow & (((theta_dot > 0) & in_e1) | ((theta_dot < 0) & in_e2))
        direction = torch.where(theta_dot == 0, torch.sign(theta), torch.sign(theta_dot))
        return direction * w * torch.where(half, 0.5, 1.0)

    def controller(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """``Γ(MEA(θ, θ̇, w))`` clipped to ``±u_max``, or the dissipation law inside G2."""
        return self.controller_prepared(x, self.prepare_param(w))

    def controller_prepared(self, x: torch.Tensor, prepared: torch.Tensor) -> torch.Tensor:
        """``Γ(MEA(θ, θ̇, w))`` clipped to ``±u_max``, or the dissipation law inside G2.

        Inside G2 (``M ≥ M_top``) the paper applies ``u = −k·sgn(θ̇)(M − M_top)``, clipped.
        With ``taper`` (the default) the same law also caps the pump just below G2:
        ``u = sgn(θ̇)·min(|MEA|, k·(M_top − M))``, so the torque falls continuously to 0 at
        ``M_top`` instead of jumping from ``w`` to 0. Energy still rises strictly
        (``dM/dt = |θ̇|·|u| ≥ 0``) and the end-time changes little (what it does to training
        is measured in REPRODUCTION.md, choice 2), but an adaptive integrator no longer has to resolve
        thousands of switches while the state slides along ``M = M_top``.
        """
        return self._control(x[..., THETA:THETA + 1], x[..., THETA_DOT:THETA_DOT + 1], prepared)

    def _control(self, theta_raw: torch.Tensor, theta_dot: torch.Tensor, prepared: torch.Tensor) -> torch.Tensor:
        """``controller_prepared`` on the two state columns (``θ`` not yet wrapped)."""
        theta = wrap_periodic(theta_raw, 2 * math.pi)
        u_max = self.params.u_max
        excess = self._energy(theta, theta_dot) - self.energy_top
        pump = self.mea(theta, theta_dot, prepared[..., 0:1], prepared).clamp(-u_max, u_max)
        k = self.params.dissipation_gain
        if self.params.taper:
            level = torch.minimum(-k * excess, pump.abs()).clamp_min(-u_max)
            direction = torch.where(theta_dot == 0, torch.sign(pump), torch.sign(theta_dot))
            law = direction * level
        else:
            bleed = -k * torch.sign(theta_dot) * excess
            law = torch.where(excess >= 0, bleed, pump).clamp(-u_max, u_max)
        if self._c:  # cancel the friction where the torque budget allows
            law = (law + self._c * theta_dot).clamp(-u_max, u_max)
        return law

    def closed_loop(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Fast path of ``f + g·κ(x, w)`` for this system."""
        return self.closed_loop_prepared(x, self.prepare_param(w))

    def closed_loop_prepared(self, x: torch.Tensor, prepared: torch.Tensor) -> torch.Tensor:
        """``closed_loop`` with ``(w, φ, ε)`` precomputed (what the integrator evaluates)."""
        return torch.cat(self.closed_loop_columns((x[..., THETA:THETA + 1], x[..., THETA_DOT:THETA_DOT + 1]),
                                                  prepared), -1)

    def closed_loop_columns(self, cols: tuple[torch.Tensor, ...], prepared: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(θ̇, (g/l) sin θ + u/(m l²))`` on the columns ``(θ, θ̇)``: no ``cat``, so it fuses."""
        theta, theta_dot = cols
        u = self._control(theta, theta_dot, prepared)
        if self._c:
            u = u - self._c * theta_dot
        return theta_dot, self._a * torch.sin(theta) + self._b * u

    def native_system(self):
        """This closed loop and goal event in C (``pendulum_native.c``) for the native RK4 kernel."""
        from safe_rl.integration.native import NativeSystem

        p = self.params
        source = (Path(__file__).with_name("pendulum_native.c")).read_text()
        constants = (self._a, self._b, self._c, p.u_max, p.eps_dot, p.dissipation_gain, self.energy_top,
                     p.goal_radius**2, 1.0 if p.taper else 0.0)
        return NativeSystem(source, constants, state_dim=2, prep_dim=3)

    def goal_event_columns(self, cols: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """``goal_event`` on the columns ``(θ, θ̇)``."""
        return self._goal_event(cols[THETA], cols[THETA_DOT]).squeeze(-1)

    def start_state(self, batch: int, *, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu") -> torch.Tensor:
        """Hanging down at rest, ``(π, 0)`` wrapped to ``(-π, 0)``."""
        x = torch.zeros(batch, 2, dtype=dtype, device=device)
        x[:, THETA] = -math.pi
        return x
