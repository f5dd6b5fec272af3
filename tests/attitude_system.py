"""A one-axis attitude slew, written as a user would write a plug-in system (``attitude_system:AttitudeSlew``).

A rigid body turns about one axis, ``J·θ̈ = u`` with the torque ``|u| ≤ u_max``, from rest at
``θ₀`` to rest at 0. The CLF is the energy of a virtual spring ``k``,
``L = ½·J·ω² + ½·k·θ²``, so ``L̇ = ω·(u + k·θ)``. The base controllers are PD laws whose
damping is the agent's parameter, ``κ(x, w) = sat(−k·θ − w·ω)``: unsaturated ``L̇ = −w·ω²``;
saturated at ``−u_max·sgn(k·θ + w·ω)``, ``L̇ = ω·(k·θ ∓ u_max)`` is still ``≤ 0`` as long as
``k·|θ| ≤ u_max`` (the saturation's sign is then ``ω``'s). On the start's level set
``|θ| ≤ θ₀``, so ``k·θ₀ ≤ u_max`` is the condition: the constructor does not check it, which is
what ``safe-rl check`` is for (:class:`OverdrivenAttitudeSlew` breaks it).
"""

from __future__ import annotations

import math

import torch

from safe_rl import ControlAffineSystem


class AttitudeSlew(ControlAffineSystem):
    """``J·θ̈ = u``, ``|u| ≤ u_max``, with the damping-gain PD family ``sat(−k·θ − w·ω)``."""

    state_names = ("angle", "rate")
    periods = (None, None)  # the slew stays within |θ| ≤ θ₀ < π: no wrapping
    decision_interval = 0.25
    max_steps = 240  # 60 s

    def __init__(self, inertia: float = 1.0, u_max: float = 0.5, stiffness: float = 0.4, start_angle: float = 1.0,
                 goal_radius: float = 0.05) -> None:
        if not (inertia > 0 and u_max > 0 and stiffness > 0 and 0 < start_angle < math.pi and goal_radius > 0):
            raise ValueError("need inertia, u_max, stiffness, goal_radius > 0 and 0 < start_angle < π")
        self.inertia, self.u_max, self.stiffness = inertia, u_max, stiffness
        self.start_angle, self.goal_radius = start_angle, goal_radius
        rate = math.sqrt(stiffness / inertia) * start_angle  # the largest |ω| on the start's level set
        self.feature_box = ((-1.05 * start_angle, 1.05 * start_angle), (-1.05 * rate, 1.05 * rate))

    def f(self, x):
        return torch.stack((x[..., 1], torch.zeros_like(x[..., 1])), -1)

    def g(self, x):
        col = torch.stack((torch.zeros_like(x[..., 0]), torch.full_like(x[..., 0], 1.0 / self.inertia)), -1)
        return col.unsqueeze(-1)

    @property
    def control_low(self):
        return torch.tensor([-self.u_max], dtype=torch.float64)

    @property
    def control_high(self):
        return torch.tensor([self.u_max], dtype=torch.float64)

    def lyapunov(self, x):
        return 0.5 * (self.inertia * x[..., 1] ** 2 + self.stiffness * x[..., 0] ** 2)

    def lyapunov_grad(self, x):
        return torch.stack((self.stiffness * x[..., 0], self.inertia * x[..., 1]), -1)

    def goal_event(self, x):
        return x[..., 0] ** 2 + x[..., 1] ** 2 - self.goal_radius**2

    @property
    def param_low(self):
        return 0.2

    @property
    def param_high(self):
        return 4.0

    def controller(self, x, w):
        return (-self.stiffness * x[..., 0:1] - w * x[..., 1:2]).clamp(-self.u_max, self.u_max)

    def start_state(self, batch, *, dtype=torch.float64, device="cpu"):
        x = torch.zeros(batch, 2, dtype=dtype, device=device)
        x[:, 0] = self.start_angle
        return x


class OverdrivenAttitudeSlew(AttitudeSlew):
    """The broken variant: a spring ``k`` larger than the torque bound can hold at ``θ₀``
    (``k·θ₀ > u_max``), so where the PD law saturates against the motion ``L`` rises."""

    def __init__(self, stiffness: float = 2.0, **kwargs) -> None:
        super().__init__(stiffness=stiffness, **kwargs)


class MisstatedAttitudeSlew(AttitudeSlew):
    """The broken variant whose author states a certified level below the start's ``L``: every
    trial then starts outside the set its claims cover (and training counts each such step)."""

    @property
    def certified_level(self) -> float:
        return 0.5 * self.stiffness * (0.8 * self.start_angle) ** 2
