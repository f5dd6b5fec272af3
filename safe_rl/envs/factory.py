"""``make_env``: a registered system, its env and the safety transform in one call."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, Literal

import torch
from torchrl.envs import Compose, DoubleToFloat

from safe_rl.envs.clf_env import CLFEnv
from safe_rl.envs.constrained_env import ConstrainedEnv
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems.base import ControlAffineSystem
from safe_rl.systems.registry import make_system
from safe_rl.systems.torque_filter import RawTorque
from safe_rl.transforms import CLFSafetyFilter, DiscreteParameter, LyapunovConstraint


def make_env(system: str | ControlAffineSystem = "pendulum", num_envs: int = 1, *,
             integrator: IntegratorConfig | dict | None = None, device: torch.device | str = "cpu",
             discrete_values: Sequence[float] | torch.Tensor | None = None, tolerance: float = 5e-5,
             max_steps: int | None = None, action: Literal["parameter", "torque"] = "parameter",
             safety_filter: float | None = None, dtype: torch.dtype = torch.float64,
             **system_kwargs: Any) -> ConstrainedEnv:
    """Build the CLF-constrained env: ``CLFEnv`` + ``LyapunovConstraint`` (+ ``DiscreteParameter``),
    as a :class:`~safe_rl.envs.ConstrainedEnv` (a ``TransformedEnv`` whose partial reset audits
    every lane it returns).

    With ``action="torque"`` the agent sends the torque itself instead of the base controller's
    parameter (any TorchRL policy: DDPG, SAC, PPO, …): unprotected, only clipped to the bounds,
    unless ``safety_filter=alpha`` adds :class:`~safe_rl.transforms.CLFSafetyFilter`, which
    applies the closest torque with ``L̇ ≤ −α·L`` inside the integrator. ``LyapunovConstraint``
    audits both.

    Args:
        system: a registered name (``"pendulum"``) or a system instance.
        num_envs: number of independent lanes (``batch_size=[num_envs]``).
        integrator: an ``IntegratorConfig`` or a dict of its fields.
        device: where every tensor lives.
        discrete_values: if given, the action is an index into these parameters.
        tolerance: the constraint's allowed rise of ``L`` per step. The integrators of a closed loop
            that descends by construction keep ``L`` within the integrator's ``lyapunov_slack``
            (half this tolerance unless set; never more), so integration error cannot pass the audit.
        max_steps: trial limit in decisions (default: the system's).
        action: ``"parameter"`` (the base controller's ``w``, safe by construction) or ``"torque"``.
        safety_filter: the CLF filter's ``α`` (torque actions only); ``None`` for no filter.
        dtype: of the specs, observations, rewards and actions the caller sees. The system is
            integrated and audited in float64 either way; ``torch.float32`` adds TorchRL's
            ``DoubleToFloat`` as the last transform (a float32 policy plugs in directly), and each
            step starts from the float32-rounded state it is handed back.
        **system_kwargs: forwarded to the system's constructor when ``system`` is a name.

    Examples:
        >>> import safe_rl
        >>> env = safe_rl.make_env("pendulum", num_envs=8)
        >>> env.batch_size
        torch.Size([8])
    """
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype!r}")
    if isinstance(system, str):
        system = make_system(system, **system_kwargs)
    elif system_kwargs:
        raise ValueError(f"system keyword arguments {sorted(system_kwargs)} need a system name, not an instance")
    if isinstance(integrator, dict):
        integrator = IntegratorConfig(**integrator)
    if action not in ("parameter", "torque"):
        raise ValueError(f"action must be 'parameter' or 'torque', got {action!r}")
    if action == "torque":
        if discrete_values is not None:
            raise ValueError("discrete_values index the base controller's parameter; use action='parameter'")
        system = RawTorque(system)
    elif safety_filter is not None:
        raise ValueError("safety_filter filters raw torques; use action='torque' (the base controllers are safe already)")
    constraint = LyapunovConstraint(system, tolerance=tolerance)  # (it checks the tolerance)
    integrator = dataclasses.replace(integrator or IntegratorConfig())  # (the caller's config is left alone)
    if integrator.lyapunov_slack is None:  # the integrators keep L within half the audit's tolerance
        integrator.lyapunov_slack = 0.5 * constraint.tolerance
    elif not integrator.lyapunov_slack <= constraint.tolerance:
        raise ValueError(f"integrator lyapunov_slack ({integrator.lyapunov_slack!r}) must not exceed the audit's "
                         f"tolerance ({tolerance!r}): integration error could then pass the audit")
    base = CLFEnv(system, num_envs, integrator=integrator, device=device, max_steps=max_steps)
    transforms = [constraint]
    if safety_filter is not None:
        transforms.append(CLFSafetyFilter(safety_filter))
    if discrete_values is not None:
        transforms.append(DiscreteParameter(discrete_values))
    if dtype == torch.float32:
        transforms.append(DoubleToFloat())
    return ConstrainedEnv(base, Compose(*transforms))
