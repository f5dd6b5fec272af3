"""``make_env``: a registered system, its env and the safety transform in one call."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchrl.envs import Compose, TransformedEnv

from safe_rl.envs.clf_env import CLFEnv
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems.base import ControlAffineSystem
from safe_rl.systems.registry import make_system
from safe_rl.transforms import DiscreteParameter, LyapunovConstraint


def make_env(system: str | ControlAffineSystem = "pendulum", num_envs: int = 1, *,
             integrator: IntegratorConfig | dict | None = None, device: torch.device | str = "cpu",
             discrete_values: Sequence[float] | torch.Tensor | None = None, tolerance: float = 5e-5,
             max_steps: int | None = None, **system_kwargs) -> TransformedEnv:
    """Build the CLF-constrained env: ``CLFEnv`` + ``LyapunovConstraint`` (+ ``DiscreteParameter``).

    Args:
        system: a registered name (``"pendulum"``) or a system instance.
        num_envs: number of independent lanes (``batch_size=[num_envs]``).
        integrator: an ``IntegratorConfig`` or a dict of its fields.
        device: where every tensor lives.
        discrete_values: if given, the action is an index into these parameters.
        tolerance: the constraint's allowed rise of ``L`` per step.
        max_steps: trial limit in decisions (default: the system's).
        **system_kwargs: forwarded to the system's constructor when ``system`` is a name.

    Example:
        >>> import safe_rl
        >>> env = safe_rl.make_env("pendulum", num_envs=8)
        >>> env.batch_size
        torch.Size([8])
    """
    if isinstance(system, str):
        system = make_system(system, **system_kwargs)
    elif system_kwargs:
        raise ValueError(f"system keyword arguments {sorted(system_kwargs)} need a system name, not an instance")
    if isinstance(integrator, dict):
        integrator = IntegratorConfig(**integrator)
    base = CLFEnv(system, num_envs, integrator=integrator, device=device, max_steps=max_steps)
    transforms = [LyapunovConstraint(system, tolerance=tolerance)]
    if discrete_values is not None:
        transforms.append(DiscreteParameter(discrete_values))
    return TransformedEnv(base, Compose(*transforms))
