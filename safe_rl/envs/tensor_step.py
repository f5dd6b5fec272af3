"""The constrained env's step and partial reset on plain tensors, composed from its own layers.

``env.step(td)`` on ``TransformedEnv(CLFEnv, Compose(LyapunovConstraint[, DiscreteParameter]))``
runs the inverse transforms last to first (index → ``w``, then ``w`` mapped into the safe
range), the env's interval, then the forward transforms (the audit). Each of those TorchRL
hooks is a thin wrapper over a tensor method — :meth:`DiscreteParameter.lookup`,
:meth:`LyapunovConstraint.map_action`, :meth:`CLFEnv.step_tensors`,
:meth:`LyapunovConstraint.audit` — and :class:`ConstrainedStep` calls the same methods in the
same order, without the tensordicts around them, so that a training step built on it can be
compiled as one graph. A reset is :meth:`CLFEnv.reset_tensors`. The tests hold it to
``env.step`` (TorchRL's own result for the same input).
"""

from __future__ import annotations

import torch
from torchrl.envs import TransformedEnv

from safe_rl.envs.clf_env import CLFEnv
from safe_rl.transforms.attachment import transforms_of
from safe_rl.transforms.discrete_parameter import DiscreteParameter
from safe_rl.transforms.lyapunov_constraint import LyapunovConstraint


class ConstrainedStep:
    """``(x, t, action) -> next entries`` of the standard constrained env, on tensors.

    Args:
        env: what :func:`safe_rl.make_env` builds in parameter mode (a ``CLFEnv`` under a
            ``LyapunovConstraint``, optionally followed by a ``DiscreteParameter``), with the
            default keys. Anything else is refused with a ``ValueError``.

    Examples:
        >>> import torch
        >>> import safe_rl
        >>> from safe_rl.envs.tensor_step import ConstrainedStep
        >>> env = safe_rl.make_env("pendulum", num_envs=2)
        >>> step = ConstrainedStep(env)
        >>> x, t = env.base_env.system.start_state(2), torch.zeros(2, 1, dtype=torch.float64)
        >>> step(x, t, torch.full((2, 1), 0.225, dtype=torch.float64))["time"].squeeze(-1).tolist()
        [0.25, 0.25]
    """

    def __init__(self, env: TransformedEnv) -> None:
        transforms = transforms_of(env) if isinstance(env, TransformedEnv) else []
        kinds = [type(t) for t in transforms]
        if (not isinstance(env, TransformedEnv) or type(env.base_env) is not CLFEnv
                or kinds not in ([LyapunovConstraint], [LyapunovConstraint, DiscreteParameter])):
            raise ValueError("ConstrainedStep needs CLFEnv under LyapunovConstraint[, DiscreteParameter] "
                             f"(what make_env builds in parameter mode), got {env!r}")
        self.base: CLFEnv = env.base_env
        self.constraint: LyapunovConstraint = transforms[0]
        self.discrete: DiscreteParameter | None = transforms[1] if len(transforms) == 2 else None
        if self.constraint.action_key != "action" or self.constraint.observation_key != "observation" or (
                self.discrete is not None and self.discrete.action_key != "action"):
            raise ValueError("ConstrainedStep needs the transforms' default keys ('action', 'observation')")

    def __call__(self, x: torch.Tensor, t: torch.Tensor, action: torch.Tensor) -> dict[str, torch.Tensor]:
        """The ``next`` entries ``env.step`` writes for states ``x``, times ``t`` and ``action``."""
        if self.discrete is not None:  # the inverse transforms run last to first
            action = self.discrete.lookup(action, self.base.batch_size)
        w, corrected = self.constraint.map_action(action, self.base.dtype)  # cast as the inverse casts
        out = self.base.step_tensors(x, t, w)
        out.update(self.constraint.audit(x, out["observation"], w, corrected))
        return out

    def reset(self, done: torch.Tensor, x: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(x, t)`` with the lanes where ``done`` (``(N,)`` bool) back at the start."""
        fresh = self.base.reset_tensors(done, (x, t))
        return fresh["observation"], fresh["time"]
