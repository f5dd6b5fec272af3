"""``env.step`` without TorchRL's per-call machinery, for the standard constrained env.

On ``TransformedEnv(CLFEnv, Compose(LyapunovConstraint[, DiscreteParameter]))`` every
``env.step`` clones the tensordict, dispatches keys through each transform, runs the spec-driven
done and reward checks and merges several tensordicts: at 20 lanes that bookkeeping costs more
than integrating the interval. :class:`LeanStep` runs the same arithmetic — the transforms' and
the env's own tensor methods (:meth:`DiscreteParameter.lookup`,
:meth:`LyapunovConstraint.map_action`, :meth:`CLFEnv.step_tensors`,
:meth:`LyapunovConstraint.audit`), in TorchRL's order — and builds the same ``next`` entries
directly. It accepts only that exact stack (anything else keeps ``env.step``), and the tests
check that it gives bitwise what ``env.step`` gives. The env itself stays an ordinary TorchRL
env; this is a training-loop shortcut, not a second env.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Compose, TransformedEnv

from safe_rl.envs.clf_env import CLFEnv
from safe_rl.transforms.discrete_parameter import DiscreteParameter
from safe_rl.transforms.lyapunov_constraint import LyapunovConstraint


class LeanStep:
    """``step(td)`` with the effect of ``env.step(td)`` (``td["next"]`` set, ``td`` returned).

    Examples:
        >>> import torch
        >>> import safe_rl
        >>> from safe_rl.envs.lean_step import LeanStep
        >>> env = safe_rl.make_env("pendulum", num_envs=2)
        >>> step = LeanStep.for_env(env)
        >>> td = env.reset().set("action", torch.full((2, 1), 0.225, dtype=torch.float64))
        >>> step(td.clone())["next", "time"].squeeze(-1).tolist()
        [0.25, 0.25]
    """

    def __init__(self, env: TransformedEnv, base: CLFEnv, constraint: LyapunovConstraint,
                 discrete: DiscreteParameter | None) -> None:
        self._env, self.base, self.constraint, self.discrete = env, base, constraint, discrete

    @classmethod
    def for_env(cls, env) -> LeanStep | None:
        """A lean step for ``env`` if it is the standard stack with default keys, else ``None``."""
        if not isinstance(env, TransformedEnv) or type(env.base_env) is not CLFEnv:
            return None
        transforms = list(env.transform) if isinstance(env.transform, Compose) else [env.transform]
        kinds = [type(t) for t in transforms]
        if kinds not in ([LyapunovConstraint], [LyapunovConstraint, DiscreteParameter]):
            return None
        constraint = transforms[0]
        discrete = transforms[1] if len(transforms) == 2 else None
        if constraint.action_key != "action" or constraint.observation_key != "observation":
            return None
        if discrete is not None and discrete.action_key != "action":
            return None
        return cls(env, env.base_env, constraint, discrete)

    def reset(self, root: TensorDictBase, done: torch.Tensor) -> TensorDictBase:
        """What ``env.reset(root.set("_reset", done[:, None]))`` returns, for a partial reset.

        TorchRL merges the reset lanes into ``root`` with ``where``, padding with zeros the
        entries only one side has (the kept action of a reset lane, the done flags of a kept
        one), or, when every lane resets, updates ``root`` with the reset entries; this does the
        same, entry by entry, on a flat ``root``.
        """
        if any(isinstance(k, tuple) for k in root.keys(include_nested=True)):
            return self._env.reset(root.set("_reset", done.unsqueeze(-1)))
        n = self.base.batch_size[0]
        fresh = self.base.reset_tensors(done, (root.get("observation"), root.get("time")))
        fresh.update(self.constraint.reset_audit(fresh["observation"]))
        if bool(done.all()):  # TorchRL updates: entries only the root has stay as they are
            out = dict(root.items())
            out.update(fresh)
            return TensorDict(out, batch_size=self.base.batch_size, device=self.base.device)
        keep = ~done.reshape(n)
        out = {}
        for key in [*root.keys(), *(k for k in fresh if k not in root.keys())]:
            old, new = root.get(key, None), fresh.get(key)
            like = old if old is not None else new
            mask = keep.reshape(n, *([1] * (like.ndim - 1)))
            out[key] = torch.where(mask, old if old is not None else torch.zeros_like(new),
                                   new if new is not None else torch.zeros_like(old))
        return TensorDict(out, batch_size=self.base.batch_size, device=self.base.device)

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        base = self.base
        action = tensordict.get("action")
        if self.discrete is not None:  # the inverse transforms run last to first
            action = self.discrete.lookup(action, tensordict.batch_size)
        w, corrected = self.constraint.map_action(action)
        state = tensordict.get("observation")
        out = base.step_tensors(state, tensordict.get("time"), w)
        out.update(self.constraint.audit(state, out["observation"], w, corrected))
        return tensordict.set("next", TensorDict(out, batch_size=base.batch_size, device=base.device))
