"""Raw-torque action spaces for any one-input system: filtered by its CLF, or not at all.

Both wrap a :class:`ControlAffineSystem` and turn its torque into the agent's action, so that any
policy (DDPG, SAC, PPO, …) can drive it through the same env, transforms and audit:

* :class:`CLFFilteredTorque`: at every integrator stage the applied torque is the admissible
  torque closest to the agent's nominal one, ``u = clip(u_nom, lo(x), hi(x))`` with
  ``[lo, hi] = {u ∈ bounds : L_f L + L_g L·u ≤ −α·L}`` in closed form
  (:func:`~safe_rl.systems.clf_interval.admissible_interval`); where that set is empty the torque
  that decreases ``L`` the most is applied. Evaluated inside the integrator like the MEA law, so
  the guarantee holds along the whole interval, not only at its start.
* :class:`RawTorque`: the nominal torque, only clipped to the bounds (the unprotected baseline).

:meth:`CLFFilteredTorque.intervention` reports, at given states, whether the filter changes the
nominal torque, by how much, and whether the CLF condition was feasible at all.
"""

from __future__ import annotations

import torch

from safe_rl.systems.base import ControlAffineSystem
from safe_rl.systems.clf_interval import admissible_interval, boundary_torque


class RawTorque(ControlAffineSystem):
    """``system`` with its (single) torque as the action, clipped to the bounds and nothing more.

    Examples:
        >>> import torch
        >>> from safe_rl.systems import Pendulum
        >>> from safe_rl.systems.torque_filter import RawTorque
        >>> raw = RawTorque(Pendulum())
        >>> raw.controller(torch.zeros(1, 2, dtype=torch.float64), torch.tensor([[5.0]], dtype=torch.float64)).item()
        0.225
    """

    #: raw torques may raise ``L`` (the audit flags it); the filter below descends again
    descends = False

    def __init__(self, system: ControlAffineSystem) -> None:
        if system.control_dim != 1:
            raise ValueError(f"torque wrappers need a system with one control input, got {system.control_dim}")
        self.system = system
        for name in ("state_names", "periods", "decision_interval", "max_steps", "feature_box"):
            setattr(self, name, getattr(system, name))
        self.control_dim = 1
        self.param_unit = 1.0
        self._low = float(system.control_low.reshape(-1)[0])
        self._high = float(system.control_high.reshape(-1)[0])

    # everything but the action space is the wrapped system's
    def f(self, x):
        return self.system.f(x)

    def g(self, x):
        return self.system.g(x)

    @property
    def control_low(self):
        return self.system.control_low

    @property
    def control_high(self):
        return self.system.control_high

    def lyapunov(self, x):
        return self.system.lyapunov(x)

    def lyapunov_grad(self, x):
        return self.system.lyapunov_grad(x)

    def in_safe_region(self, x):
        return self.system.in_safe_region(x)

    @property
    def certified_level(self) -> float:
        return self.system.certified_level

    @property
    def certified_floor(self) -> float:
        return self.system.certified_floor

    def goal_event(self, x):
        return self.system.goal_event(x)

    def start_state(self, batch, *, dtype=torch.float64, device="cpu"):
        return self.system.start_state(batch, dtype=dtype, device=device)

    def wrap(self, x):
        return self.system.wrap(x)

    @property
    def param_low(self) -> float:
        return self._low

    @property
    def param_high(self) -> float:
        return self._high

    @property
    def param_fallback(self) -> float:
        """NaN actions become zero torque (clipped into the bounds)."""
        return min(max(0.0, self._low), self._high)

    def controller(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return w.clamp(self._low, self._high)


def check_filter_rates(alpha: float, inside_rate: float, band: float | None = 0.0) -> None:
    """The one check of the CLF filter's rates: ``alpha >= 0``, ``inside_rate > 0``, ``band >= 0``
    (``None``: the system's own band); ``ValueError`` naming the first that is not.

    Examples:
        >>> check_filter_rates(0.25, 0.0)
        Traceback (most recent call last):
        ...
        ValueError: inside_rate must be > 0, got 0.0
    """
    if not alpha >= 0:
        raise ValueError(f"alpha must be >= 0, got {alpha!r}")
    if not inside_rate > 0:
        raise ValueError(f"inside_rate must be > 0, got {inside_rate!r}")
    if band is not None and not band >= 0:
        raise ValueError(f"band must be >= 0, got {band!r}")


class CLFFilteredTorque(RawTorque):
    """``system`` with its torque as the action, projected onto the CLF's admissible interval.

    Args:
        system: a control-affine system with one input and a CLF.
        alpha: required decay rate where ``L > 0``, ``L̇ ≤ −α·L`` (``0`` only forbids any rise of ``L``).
        inside_rate: inside the CLF's goal region (``L ≤ 0``) the condition is ``L̇ ≤ −β·L`` with
            this ``β > 0``: ``L`` may rise there, but only toward 0 and never past it (a barrier
            condition, the same rule the audit of :class:`~safe_rl.transforms.LyapunovConstraint`
            applies). The pendulum needs it: its ``L`` is negative above the upright energy, and
            ``L̇ ≤ 0`` there would forbid ever braking.
        band: ``ε ≥ 0``, in units of ``L̇``. With ``ε = 0`` the torque is the exact projection
            ``clip(w, lo, hi)``, which jumps wherever ``L_g L`` changes sign with the boundary
            active on one side only (the cart-pole: ``L_g L = ẋ·b`` whenever the cart turns). With
            ``ε > 0`` the torque is blended from the boundary torque ``u_b = −(L_f L + r·L)/L_g L``
            toward the nominal ``w_c = clip(w)`` by the C¹ gate ``k = smoothstep(−e/ε)``, with
            ``e = L_f L + r·L + L_g L·w_c`` the nominal torque's excess over the required rate
            ``r``: ``u = clip(u_b + k·(w_c − u_b), lo, hi)``. *Admissible:* ``L_f L + r·L + L_g L·
            (u_b + k·(w_c − u_b)) = k·e``, which is ``0`` where ``e > 0`` (``k = 0``) and ``≤ 0``
            where ``e ≤ 0``; clipping an admissible torque into ``[lo, hi]`` keeps it admissible
            wherever the interval is non-empty. *Continuous* wherever ``L_g L ≠ 0``, and where
            ``L_f L + r·L`` and ``L_g L`` vanish together at a finite ratio (the cart-pole at
            ``ẋ = 0`` with ``α = 0``: ``u_b = −a/b``, ``e → 0``, ``u → u_b``). The price: within
            ``ε`` of the boundary the filter acts although the nominal torque was admissible.
            :class:`~safe_rl.transforms.CLFSafetyFilter` passes the system's ``filter_band``
            unless told otherwise.

    Examples:
        >>> import torch
        >>> from safe_rl.systems import DoubleIntegrator
        >>> from safe_rl.systems.torque_filter import CLFFilteredTorque
        >>> safe = CLFFilteredTorque(DoubleIntegrator(), alpha=0.25)
        >>> x = torch.tensor([[1.0, 0.0]], dtype=torch.float64)  # L̇ = 2u here, so u ≤ −0.2165
        >>> round(safe.controller(x, torch.tensor([[0.5]], dtype=torch.float64)).item(), 6)
        -0.216506
    """

    #: the filtered closed loop descends wherever the filter is feasible (a step where it is not
    #: cannot be accepted by the CLF-aware integrators and ends its lane, flagged)
    descends = True

    def __init__(self, system: ControlAffineSystem, alpha: float = 0.0, inside_rate: float = 1.0,
                 band: float = 0.0) -> None:
        super().__init__(system)
        check_filter_rates(alpha, inside_rate, band)
        self.band = float(band)
        self.alpha = float(alpha)
        self.inside_rate = float(inside_rate)

    def _filter(self, x: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The admissible torque closest to ``w``, and whether any torque was admissible."""
        lf, lg = self.system.lie_derivatives(x)
        lyap = self.system.lyapunov(x).unsqueeze(-1)
        rate = torch.where(lyap > 0, self.alpha, self.inside_rate)
        lf = lf.unsqueeze(-1)
        lo, hi, feasible = admissible_interval(lf, lg, lyap, rate, self._low, self._high)
        if self.band > 0:
            # within ``band`` of the boundary, blend continuously from the boundary torque u_b toward
            # the nominal one: keeps the feedback continuous where L_g L changes sign
            wc = w.clamp(self._low, self._high)
            excess = lf + rate * lyap + lg * wc  # L̇ + rate·L of the nominal torque
            u_b = boundary_torque(lf, lg, lyap, rate)
            keep = (-excess / self.band).clamp(0.0, 1.0)
            keep = keep * keep * (3.0 - 2.0 * keep)  # smoothstep: a C1 gate
            w = torch.where(lg == 0, wc, u_b + keep * (wc - u_b))
        return torch.minimum(torch.maximum(w, lo), hi), feasible

    def controller(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """The admissible torque closest to ``w`` (the maximal-descent bound if none is admissible)."""
        return self._filter(x, w)[0]

    def intervention(self, x: torch.Tensor, w: torch.Tensor) -> dict[str, torch.Tensor]:
        """At states ``x``: ``applied`` torque, ``intervened`` (bool), ``size`` (``|u − clip(w)|``), ``feasible``."""
        u, feasible = self._filter(x, w)
        size = (u - w.clamp(self._low, self._high)).abs()
        return {"applied": u, "intervened": size > 0, "size": size, "feasible": feasible}
