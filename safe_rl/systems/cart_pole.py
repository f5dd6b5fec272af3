"""A force-limited cart-pole swing-up whose CLF bounds the cart: energy pumping with the cart kept on its track.

State ``(x, ẋ, θ, θ̇)``: cart position and velocity, pole angle (``θ = 0`` upright, wrapped to
``[−π, π)``) and rate; a point mass ``m`` at distance ``l`` on a massless pole, cart mass ``M``,
horizontal force ``|F| ≤ F_max`` as the control:

    ``ẍ = (F + m·l·θ̇²·sin θ − m·g·sin θ·cos θ) / (M + m·sin²θ)``,   ``θ̈ = (g·sin θ − ẍ·cos θ) / l``.

The whole system's energy ``E = ½(M+m)ẋ² + m·l·ẋ·θ̇·cos θ + ½m·l²θ̇² + m·g·l·(cos θ − 1)``
is zero on the upright (homoclinic) orbit with the cart at rest, ``−E₀ = −2·m·g·l`` hanging at
rest, and changes only by the force's power, ``Ė = F·ẋ``. The CLF (Lozano, Fantoni & Block's
energy function) is

    ``L = ½·k_E·E² + ½·k_v·ẋ² + ½·k_x·x²``,   ``L̇ = ẋ·(a(x) + b(x)·F)``,

with ``b = k_E·E + k_v/D``, ``a = k_v·q/D + k_x·x``, ``D = M + m·sin²θ`` and
``q = m·l·θ̇²·sin θ − m·g·sin θ·cos θ``. The weights are normalised, ``k_E = 1/E₀²``,
``k_v = ρ·(M+m)/E₀``, ``k_x = 1/x_max²``, so every state reachable from the start satisfies:

* **the cart stays on its track**: ``L`` never rises and ``L(x₀) < ½``, so
  ``|x| ≤ x_max·√(2·L(x₀)) < x_max`` at every instant (and ``|ẋ| ≤ √(2·L(x₀)/k_v)``);
* ``b > 0`` (since ``|E| ≤ E₀`` on the level set and ``ρ > 1``), so the base controller below
  is continuous.

The base controllers are the energy-pumping law with the *damping gain* as the agent's
parameter ``w = k_δ``:

    ``κ(x, w) = clip(−(w·ẋ + a)/b)``  into the torques with ``L̇ ≤ 0``,

which gives ``L̇ = −w·ẋ²`` wherever the force bound is not active; clipped, it is the closest
force in the admissible interval (:func:`~safe_rl.systems.clf_interval.admissible_interval`),
so ``L̇ ≤ 0`` wherever that interval is non-empty. Small ``w`` lets the cart swing wide and
pump hard; large ``w`` damps the cart and pumps gently.

**The force bound is certified.** The interval is non-empty at ``x`` exactly when ``ẋ = 0`` or
``sign(ẋ)·a/b ≤ F_max`` (``b > 0`` on the level set). The requirement
``sup sign(ẋ)·a/b`` over the start's level set is about 22.56 N with these constants; the
default ``F_max = 25 N`` is *proved* sufficient on the whole level set by
:func:`~safe_rl.systems.cart_pole_feasibility.certify_descent_feasible` (interval branch and
bound; its cost: docs/safety.md), and the constructor runs that proof for any constants,
refusing a force bound it cannot prove. So from any state with ``L ≤ L(start)`` both the
parameter-mode law and the filtered torque (``α = 0``) keep ``L̇ ≤ 0``: the level set is
invariant and ``filter_infeasible`` never occurs on it. (With 20 N the proof is refuted: at
``(0.125, 0.225, 1.963, 11.07)``, inside the level set, no admissible force exists.) Outside the level
set the law falls back to the force that decreases ``L`` the most, and
:meth:`CartPole.descent_feasible` reports where the interval is empty.

The goal is the sublevel set ``{L ≤ goal_level}``: with the cart nearly at rest and centred,
the pole's energy within ``√(2·goal_level)·E₀`` of the upright orbit, where a local
stabiliser would take over. The hanging rest state is an equilibrium of every controller of
the family (``L̇ = 0`` there), so trials start slightly off it (``start_offset``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from safe_rl.systems.base import ControlAffineSystem
from safe_rl.systems.cart_pole_feasibility import FeasibilityCertificate, certify_descent_feasible
from safe_rl.systems.clf_interval import admissible_interval
from safe_rl.systems.params import MAX_DECISION_INTERVAL, require_positive, require_positive_int, resolve_params

POSITION, VELOCITY, ANGLE, RATE = 0, 1, 2, 3


@dataclass(frozen=True)
class CartPoleParams:
    """Physical, CLF and task constants of the cart-pole swing-up."""

    cart_mass: float = 0.5
    pole_mass: float = 0.5
    #: distance from the pivot to the pole's point mass
    pole_length: float = 0.5
    gravity: float = 9.81
    #: force bound |F| ≤ force_max (newtons); the constructor proves it keeps L from rising on the
    #: whole start level set (the requirement is about 22.56 N with the other defaults)
    force_max: float = 25.0
    #: the cart must stay in |x| < track_half_length (the CLF's level set guarantees it)
    track_half_length: float = 1.0
    #: ρ > 1 in k_v = ρ·(M+m)/E₀: larger damps the cart harder (and keeps b further from 0)
    velocity_weight: float = 1.5
    #: trials start at rest this far (rad) from hanging straight down
    start_offset: float = 0.1
    #: goal: L ≤ goal_level (L ≤ ½ on the whole level set)
    goal_level: float = 0.005
    #: the agent's damping gain w lies in [gain_low, gain_high]
    gain_low: float = 0.1
    gain_high: float = 4.0
    decision_interval: float = 0.25
    max_steps: int = 400

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first impossible value."""
        require_positive(self, "cart_mass", "pole_mass", "pole_length", "gravity", "force_max", "track_half_length",
                         "velocity_weight", "start_offset", "goal_level", "gain_low", "gain_high")
        require_positive(self, "decision_interval", most=MAX_DECISION_INTERVAL)
        require_positive_int(self, "max_steps")
        if not self.velocity_weight > 1:
            raise ValueError(f"velocity_weight must be > 1 (it keeps b = k_E·E + k_v/D > 0), got {self.velocity_weight!r}")
        if not self.start_offset < math.pi:
            raise ValueError(f"start_offset must be below π, got {self.start_offset!r}")
        if not self.gain_low < self.gain_high:
            raise ValueError(f"gain_low must be below gain_high, got {self.gain_low!r} >= {self.gain_high!r}")


#: work bound of the constructor's proof, well above the boxes the defaults need (docs/safety.md)
CERTIFICATE_BOXES = 4_000_000
_CERTIFICATES: dict[CartPoleParams, FeasibilityCertificate] = {}


def _certificate(system: CartPole) -> FeasibilityCertificate:
    """The system's force-bound proof, computed once per set of constants."""
    if system.params not in _CERTIFICATES:
        _CERTIFICATES[system.params] = certify_descent_feasible(system, max_boxes=CERTIFICATE_BOXES)
    return _CERTIFICATES[system.params]


class CartPole(ControlAffineSystem):
    """The cart-pole swing-up with the energy CLF and damping-gain family (see the module).

    Examples:
        >>> import torch
        >>> from safe_rl.systems import CartPole
        >>> cp = CartPole()
        >>> x = cp.start_state(1)
        >>> round(cp.lyapunov(x).item(), 4), cp.param_low, cp.param_high
        (0.4975, 0.1, 4.0)
        >>> lf, lg = cp.lie_derivatives(x)  # at rest: L̇ = ẋ·(a + b·F) = 0 whatever the force
        >>> lf.item(), lg.squeeze(-1).item()
        (0.0, 0.0)
    """

    state_names = ("position", "velocity", "angle", "rate")
    control_dim = 1
    periods = (None, None, 2 * math.pi, None)
    param_unit = 1.0
    #: ``L_g L = ẋ·b`` changes sign whenever the cart turns, and the exact projection of a raw
    #: force onto ``L̇ ≤ 0`` jumps there; the blended filter is continuous (measured by
    #: ``benchmarks/filter_random_torques.py``: with the exact projection L rose in 728 of 1920
    #: random-force lane-steps at RK4 × 40; with this band, 0 under dopri5)
    filter_band = 1.0

    def __init__(self, params: CartPoleParams | None = None, **overrides: float) -> None:
        self.params = p = resolve_params(params, CartPoleParams, overrides)
        self.decision_interval = p.decision_interval
        self.max_steps = int(p.max_steps)
        self.e0 = 2 * p.pole_mass * p.gravity * p.pole_length
        total = p.cart_mass + p.pole_mass
        self.k_energy = 1.0 / self.e0**2
        self.k_velocity = p.velocity_weight * total / self.e0
        self.k_position = 1.0 / p.track_half_length**2
        start_level = float(self.lyapunov(self.start_state(1)))
        if not p.goal_level < start_level:
            raise ValueError(f"goal_level must be below L(start) = {start_level:.4g}, got {p.goal_level!r}")
        #: every state reached satisfies |x| ≤ cart_bound < track_half_length (L never rises)
        self.cart_bound = math.sqrt(2 * start_level / self.k_position)
        velocity_bound = math.sqrt(2 * start_level / self.k_velocity)
        # the RBF grid's box: |θ̇| at the bottom of the upright orbit is √(4g/l), padded by a quarter
        # (the level set itself reaches further, up to |θ̇| ≈ 13.9 with the defaults:
        # cart_pole_feasibility.enclosing_box holds all of it)
        rate_box = 1.25 * math.sqrt(4 * p.gravity / p.pole_length)
        self.feature_box = ((-self.cart_bound, self.cart_bound), (-velocity_bound, velocity_bound),
                            (-math.pi, math.pi), (-rate_box, rate_box))
        #: the proof that ``force_max`` keeps ``L`` from rising on ``{L ≤ L(start)}`` (see the module)
        self.certificate = _certificate(self)
        if not self.certificate.proved:
            cert = self.certificate
            if cert.counterexample:
                why = (f"refuted: no admissible force at {tuple(round(z, 4) for z in cert.counterexample)}, inside "
                       f"it (states there need at least {cert.largest_need:.2f} N)")
            else:
                why = f"not proved within the work bound of {CERTIFICATE_BOXES} boxes"
            raise ValueError(f"force_max = {p.force_max!r} N cannot be proved to keep L from rising on the start's "
                             f"level set ({why}); raise force_max")

    # ---- dynamics ------------------------------------------------------------------------------
    def _drift_terms(self, th: torch.Tensor, om: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(D, q, cos θ)`` with ``D = M + m sin²θ`` and ``q = m l θ̇² sin θ − m g sin θ cos θ``."""
        p = self.params
        s, c = torch.sin(th), torch.cos(th)
        d = p.cart_mass + p.pole_mass * s * s
        q = p.pole_mass * s * (p.pole_length * om * om - p.gravity * c)
        return d, q, c

    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift: the unforced accelerations."""
        p = self.params
        v, th, om = x[..., VELOCITY], x[..., ANGLE], x[..., RATE]
        d, q, c = self._drift_terms(th, om)
        acc = q / d
        return torch.stack((v, acc, om, (p.gravity * torch.sin(th) - acc * c) / p.pole_length), -1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input matrix ``(0, 1/D, 0, −cos θ/(l·D))ᵀ``."""
        d, _, c = self._drift_terms(x[..., ANGLE], x[..., RATE])
        zero = torch.zeros_like(d)
        return torch.stack((zero, 1 / d, zero, -c / (self.params.pole_length * d)), -1).unsqueeze(-1)

    @property
    def control_low(self) -> torch.Tensor:
        return torch.tensor([-self.params.force_max], dtype=torch.float64)

    @property
    def control_high(self) -> torch.Tensor:
        return torch.tensor([self.params.force_max], dtype=torch.float64)

    # ---- energy, CLF and goal ----------------------------------------------------------------------
    def _energy(self, v: torch.Tensor, om: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        p = self.params
        ml = p.pole_mass * p.pole_length
        return (0.5 * (p.cart_mass + p.pole_mass) * v * v + ml * v * om * c + 0.5 * ml * p.pole_length * om * om
                + ml * p.gravity * (c - 1))

    def _lyapunov(self, pos: torch.Tensor, v: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        return 0.5 * (self.k_energy * e * e + self.k_velocity * v * v + self.k_position * pos * pos)

    def energy(self, x: torch.Tensor) -> torch.Tensor:
        """Total energy ``E`` (zero on the upright orbit with the cart at rest)."""
        return self._energy(x[..., VELOCITY], x[..., RATE], torch.cos(x[..., ANGLE]))

    def lyapunov(self, x: torch.Tensor) -> torch.Tensor:
        """``L = ½k_E E² + ½k_v ẋ² + ½k_x x²``."""
        return self._lyapunov(x[..., POSITION], x[..., VELOCITY], self.energy(x))

    def lyapunov_grad(self, x: torch.Tensor) -> torch.Tensor:
        """Analytic ``∂L/∂x``."""
        p = self.params
        pos, v, th, om = x.unbind(-1)
        ml = p.pole_mass * p.pole_length
        s, c = torch.sin(th), torch.cos(th)
        ke = self.k_energy * self.energy(x)
        de_dv = (p.cart_mass + p.pole_mass) * v + ml * om * c
        de_dth = -ml * (v * om + p.gravity) * s
        de_dom = ml * (v * c + p.pole_length * om)
        return torch.stack((self.k_position * pos, ke * de_dv + self.k_velocity * v, ke * de_dth, ke * de_dom), -1)

    def goal_event(self, x: torch.Tensor) -> torch.Tensor:
        """``L − goal_level``: ≤ 0 inside the goal."""
        return self.lyapunov(x) - self.params.goal_level

    # ---- controller family -----------------------------------------------------------------------
    @property
    def param_low(self) -> float:
        return self.params.gain_low

    @property
    def param_high(self) -> float:
        return self.params.gain_high

    def _affine_terms(self, pos: torch.Tensor, v: torch.Tensor, th: torch.Tensor, om: torch.Tensor):
        """``(a, b, D, q, cos θ)`` on state columns, with ``L̇ = ẋ·(a + b·F)``."""
        d, q, c = self._drift_terms(th, om)
        e = self._energy(v, om, c)
        a = self.k_velocity * q / d + self.k_position * pos
        b = self.k_energy * e + self.k_velocity / d
        return a, b, d, q, c

    def _interval(self, v: torch.Tensor, a: torch.Tensor, b: torch.Tensor, force: float | None = None):
        """``(lo, hi, feasible)``: the forces in ``[−F, F]`` with ``L̇ = ẋ·(a + b·F) ≤ 0`` (``F``:
        ``force``, by default ``force_max``)."""
        f_max = self.params.force_max if force is None else force
        return admissible_interval(v * a, v * b, torch.zeros_like(v), 0.0, -f_max, f_max)

    def _force(self, v: torch.Tensor, a: torch.Tensor, b: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        lo, hi, _ = self._interval(v, a, b)
        nominal = -(w * v + a) / b.clamp_min(1e-12)
        return torch.minimum(torch.maximum(nominal, lo), hi)

    def descent_feasible(self, x: torch.Tensor) -> torch.Tensor:
        """Whether some ``|F| ≤ F_max`` gives ``L̇ ≤ 0`` at ``x``, shape ``(...)``."""
        pos, v, th, om = x.unbind(-1)
        a, b, *_ = self._affine_terms(pos, v, th, om)
        return self._interval(v, a, b)[2]

    def controller(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """``clip(−(w·ẋ + a)/b)`` into the admissible forces, shape ``(..., 1)``."""
        pos, v, th, om = x.split(1, -1)
        a, b, *_ = self._affine_terms(pos, v, th, om)
        return self._force(v, a, b, w)

    def closed_loop(self, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return torch.cat(self.closed_loop_columns(tuple(x.split(1, -1)), w), -1)

    def closed_loop_columns(self, cols: tuple[torch.Tensor, ...], prepared: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(ẋ, ẍ, θ̇, θ̈)`` under ``κ(x, w)`` on the columns ``(x, ẋ, θ, θ̇)``."""
        pos, v, th, om = cols
        a, b, d, q, c = self._affine_terms(pos, v, th, om)
        acc = (self._force(v, a, b, prepared) + q) / d
        return v, acc, om, (self.params.gravity * torch.sin(th) - acc * c) / self.params.pole_length

    def goal_event_columns(self, cols: tuple[torch.Tensor, ...]) -> torch.Tensor:
        pos, v, th, om = cols
        lyap = self._lyapunov(pos, v, self._energy(v, om, torch.cos(th)))
        return (lyap - self.params.goal_level).squeeze(-1)

    def start_state(self, batch: int, *, dtype: torch.dtype = torch.float64,
                    device: torch.device | str = "cpu") -> torch.Tensor:
        """Cart centred at rest, pole at rest ``start_offset`` from hanging down."""
        x = torch.zeros(batch, 4, dtype=dtype, device=device)
        x[:, ANGLE] = math.pi - self.params.start_offset
        return x
