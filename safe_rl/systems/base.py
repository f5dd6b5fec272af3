"""The abstraction every CLF-constrained system implements.

A system is plain batched maths on tensors (no TorchRL here):

* control-affine dynamics ``ẋ = f(x) + g(x)·u`` with box torque bounds ``low ≤ u ≤ high``;
* a control Lyapunov function ``L(x)`` with its gradient, and the *safe goal region* (``L ≤ 0``
  for the pendulum's G2) inside which ``L`` need not descend;
* a terminal *goal* given by an event function ``goal_event(x)`` (``≤ 0`` inside the goal);
* a one-parameter family of Lyapunov-descending base controllers ``u = κ(x, w)`` whose
  parameter ``w ∈ [param_low, param_high]`` is the learning agent's action.

Shapes: ``x`` is ``(..., state_dim)``, ``u`` is ``(..., control_dim)``, ``w`` is ``(..., 1)``;
scalar functions (``L``, events) return ``(...)``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import torch

from safe_rl.periodic import wrap_periodic


def within_certified_range(lyapunov: torch.Tensor, floor: float, level: float, tolerance: float) -> torch.Tensor:
    """``floor − tolerance ≤ L ≤ level + tolerance`` and finite: the one rule of the certified set.

    Examples:
        >>> import torch
        >>> L = torch.tensor([0.5, 2.0, -5.0, float("nan"), float("-inf")], dtype=torch.float64)
        >>> within_certified_range(L, -1.0, 1.0, 0.0).tolist()
        [True, False, False, False, False]
    """
    return torch.isfinite(lyapunov) & (lyapunov <= level + tolerance) & (lyapunov >= floor - tolerance)


class ControlAffineSystem(ABC):
    """Base class for a control-affine system with a CLF and a base-controller family.

    Subclasses set the class attributes and implement the abstract methods. Everything must
    be batched over leading dimensions and use only differentiable torch operations where a
    gradient is meaningful (``lyapunov`` is checked against autograd in the tests).
    """

    state_names: tuple[str, ...] = ()
    """Names of the state coordinates, e.g. ``("theta", "theta_dot")``; their number is
    :attr:`state_dim`, and plots and ``safe-rl evaluate --plot`` label the state with them."""
    control_dim: int = 1
    """Number of control inputs (the time-optimal rows of ``safe-rl bound`` need 1)."""
    periods: tuple[float | None, ...] = ()
    """Per state coordinate, its period if it wraps (an angle: ``2π``), else ``None``; periodic
    coordinates are wrapped into ``[-period/2, period/2)`` and the RBF grid wraps around them."""
    decision_interval: float = 0.25
    """Seconds between two decisions of the agent: ``w`` is held this long, the reward is −1 per
    decision and ``gamma`` discounts per decision."""
    max_steps: int = 1000
    """Trial limit in decisions: a trial that has not reached the goal after this many is
    truncated (``max_steps · decision_interval`` seconds)."""
    param_unit: float = 1.0
    """The unit configs express controller parameters in: ``sarsa.values``, ``cacla.actor_init``
    and a suite's ``baselines`` are multiplied by it to give ``w`` (the pendulum's is its torque
    bound ``u_max``). ``cacla.sigma_start``/``sigma_end`` are not scaled: they are in ``w``'s units."""
    feature_box: tuple[tuple[float, float], ...] = ()
    """Per state coordinate, the ``(low, high)`` box the RBF grid (``rbf.centers``) covers; it
    should hold the states the trials visit (``safe-rl check`` tests it; outside the box the grid
    extrapolates)."""
    filter_band: float = 0.0
    """The CLF safety filter's blending band, in units of ``L̇`` (0: the exact projection), see
    :class:`~safe_rl.systems.torque_filter.CLFFilteredTorque`."""
    descends: bool = True
    """Whether the closed loop descends by construction (``L̇ ≤ 0``, or ``L`` rises only toward 0
    where it is negative): then the integrators accept a step only if ``L`` stays within the
    audit's allowance (:func:`safe_rl.integration.clf.descent_allowance`), so integration error
    cannot make it rise. ``False`` for a closed loop that may raise ``L`` (raw torques)."""

    @property
    def state_dim(self) -> int:
        """Number of state coordinates."""
        return len(self.state_names)

    # ---- dynamics --------------------------------------------------------------------------
    @abstractmethod
    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift ``f(x)``, shape ``(..., state_dim)``."""

    @abstractmethod
    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input matrix ``g(x)``, shape ``(..., state_dim, control_dim)``."""

    def dynamics(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``ẋ = f(x) + g(x)·u`` for ``u`` of shape ``(..., control_dim)``."""
        return self.f(x) + (self.g(x) @ u.unsqueeze(-1)).squeeze(-1)

    @property
    @abstractmethod
    def control_low(self) -> torch.Tensor:
        """Lower torque bound, shape ``(control_dim,)``."""

    @property
    @abstractmethod
    def control_high(self) -> torch.Tensor:
        """Upper torque bound, shape ``(control_dim,)``."""

    # ---- Lyapunov function and regions --------------------------------------------------------
    @abstractmethod
    def lyapunov(self, x: torch.Tensor) -> torch.Tensor:
        """The control Lyapunov function ``L(x)``, shape ``(...)``."""

    @abstractmethod
    def lyapunov_grad(self, x: torch.Tensor) -> torch.Tensor:
        """Analytic ``∂L/∂x``, shape ``(..., state_dim)``."""

    def lie_derivatives(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(L_f L, L_g L)``: shapes ``(...)`` and ``(..., control_dim)``."""
        grad = self.lyapunov_grad(x)
        lf = (grad * self.f(x)).sum(-1)
        lg = (grad.unsqueeze(-2) @ self.g(x)).squeeze(-2)
        return lf, lg

    @property
    def certified_level(self) -> float:
        """``L(start)``: the top of the certified set, ``L ≤`` this level.

        The start's level set is where every trial lives (``L`` never rises), and where the
        adversarial tests sample their states; the audit flags a step that begins outside the
        certified set (``outside_certified_set``). A system whose claims cover a larger set
        overrides this.
        """
        return float(self.lyapunov(self.start_state(1, dtype=torch.float64, device="cpu")).reshape(-1)[0])

    @property
    def certified_floor(self) -> float:
        """The bottom of the certified set, ``L ≥`` this level (``-inf``: no floor).

        The certified set is ``{x finite : certified_floor ≤ L(x) ≤ certified_level}``. It must be
        bounded: a CLF that grows without bound (``xᵀPx``, the cart-pole's) bounds it from above
        alone; one that falls without bound in some direction (the pendulum's ``M_top − M`` as the
        energy grows) states a floor, chosen where the controllers keep ``L`` from falling (an
        invariant set), so that a state far out (``θ̇ = 1e60``) is never called certified.
        """
        return -math.inf

    def in_certified_set(self, x: torch.Tensor, tolerance: float = 0.0) -> torch.Tensor:
        """Whether each state lies in the certified set (within ``tolerance`` of ``L``), shape ``(...)``.

        Examples:
            >>> import torch
            >>> from safe_rl.systems import Pendulum
            >>> p = Pendulum()
            >>> x = torch.tensor([[-3.1, 0.0], [0.0, 1e60], [float("nan"), 0.0]], dtype=torch.float64)
            >>> p.in_certified_set(x).tolist()
            [True, False, False]
        """
        return torch.isfinite(x).all(-1) & within_certified_range(
            self.lyapunov(x), self.certified_floor, self.certified_level, tolerance)

    def in_safe_region(self, x: torch.Tensor) -> torch.Tensor:
        """The CLF's goal region, where ``L`` no longer has to descend (``L ≤ 0``)."""
        return self.lyapunov(x) <= 0

    @abstractmethod
    def goal_event(self, x: torch.Tensor) -> torch.Tensor:
        """Terminal-goal event function: ``≤ 0`` inside the goal, shape ``(...)``.

        It must be continuous along trajectories so that the entry time can be located by
        root finding inside an integration step.
        """

    # ---- base controllers ---------------------------------------------------------------------
    @property
    @abstractmethod
    def param_low(self) -> float:
        """Smallest parameter of the controller family the agent may use."""

    @property
    @abstractmethod
    def param_high(self) -> float:
        """Largest effective parameter: beyond it the controller does not change."""

    @property
    def param_fallback(self) -> float:
        """The parameter used when an agent sends NaN; inside ``[param_low, param_high]``."""
        return 0.5 * (self.param_low + self.param_high)

    @abstractmethod
    def controller(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """The base controller ``κ(x, w)``, already within the torque bounds.

        ``w`` has shape ``(..., 1)`` and lies in ``[param_low, param_high]``; the result has
        shape ``(..., control_dim)`` and makes ``L`` descend outside the safe region.
        """

    # ---- states -------------------------------------------------------------------------------
    @abstractmethod
    def start_state(self, batch: int, *, dtype: torch.dtype, device: torch.device | str) -> torch.Tensor:
        """The state every trial starts from, shape ``(batch, state_dim)``."""

    def wrap(self, x: torch.Tensor) -> torch.Tensor:
        """Map periodic coordinates into ``[-period/2, period/2)``."""
        if not any(p is not None for p in self.periods):
            return x
        cols = []
        for i, period in enumerate(self.periods):
            xi = x[..., i]
            if period is not None:
                xi = wrap_periodic(xi, period)
            cols.append(xi)
        return torch.stack(cols, -1)

    def closed_loop(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Closed-loop vector field ``f(x) + g(x)·κ(x, w)`` with ``w`` held."""
        return self.dynamics(x, self.controller(x, w))

    def prepare_param(self, w: torch.Tensor) -> torch.Tensor:
        """Per-interval precomputation from ``w`` (held over the interval); identity by default."""
        return w

    def closed_loop_prepared(self, x: torch.Tensor, prepared: torch.Tensor) -> torch.Tensor:
        """``closed_loop`` taking ``prepare_param(w)``; what the integrator evaluates per stage."""
        return self.closed_loop(x, prepared)

    def native_system(self):
        """The closed loop and goal event in C for ``integrator.native`` (``None``: not provided).

        Return a :class:`~safe_rl.integration.native.NativeSystem`; the RK4 interval then runs
        as one C loop over lanes instead of compiled ``torch`` chunks (CPU only). It must be
        the same arithmetic as :meth:`closed_loop_prepared` and :meth:`goal_event`.
        """
        return None

    def closed_loop_columns(self, cols: tuple[torch.Tensor, ...], prepared: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``closed_loop_prepared`` on a tuple of ``(N, 1)`` state columns (what RK4 evaluates).

        The default concatenates and splits, which is correct for any system. Overriding it
        with column arithmetic (no ``torch.cat``) lets a compiled RK4 chunk fuse into a single
        loop over lanes, several times cheaper per interval (see :class:`Pendulum`).
        """
        return tuple(self.closed_loop_prepared(torch.cat(cols, -1), prepared).split(1, -1))

    def goal_event_columns(self, cols: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """``goal_event`` on a tuple of ``(N, 1)`` state columns; returns ``(N,)``."""
        return self.goal_event(torch.cat(cols, -1))
