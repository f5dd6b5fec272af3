"""``ConstrainedEnv``: a ``TransformedEnv`` whose partial reset audits every lane it returns."""

from __future__ import annotations

from torchrl.envs import TransformedEnv

from safe_rl.transforms.attachment import transforms_of
from safe_rl.transforms.lyapunov_constraint import LyapunovConstraint


class ConstrainedEnv(TransformedEnv):
    """A ``TransformedEnv`` over a CLF env that audits the lanes a partial reset keeps.

    TorchRL's ``env.reset(td)`` with a ``"_reset"`` mask restarts the masked lanes and returns
    every other lane as it was handed in (``_update_during_reset``, after the transforms ran), so
    in a plain ``TransformedEnv`` a kept lane whose state the caller changed (NaN, or outside the
    certified set) carries the audit of the state it had. Here each
    :class:`~safe_rl.transforms.LyapunovConstraint` of the stack audits the kept lanes once the
    merge is done (:meth:`~safe_rl.transforms.LyapunovConstraint.audit_kept`): ``lyapunov`` is
    the ``L`` of the state the lane holds, and ``lyapunov_violation`` / ``outside_certified_set``
    are raised for a state that is not finite or not certified (never cleared). A lane the env
    stepped itself comes back unchanged. :func:`~safe_rl.make_env` builds this class; it takes
    the arguments of ``TransformedEnv``.

    Examples:
        >>> import math, torch
        >>> import safe_rl
        >>> env = safe_rl.make_env("pendulum", num_envs=2)
        >>> td = env.reset()
        >>> td["observation"][0, 1] = math.nan  # a lane the caller broke and keeps
        >>> out = env.reset(td.set("_reset", torch.tensor([[False], [True]])))
        >>> out["lyapunov_violation"].squeeze(-1).tolist()
        [True, False]
    """

    def _reset_proc_data(self, tensordict, tensordict_reset):
        mask = None if tensordict is None else tensordict.get("_reset", None)
        out = super()._reset_proc_data(tensordict, tensordict_reset)
        if mask is None or bool(mask.all()):
            return out  # every lane restarted: the transforms' own reset audit covers them all
        kept = ~mask.reshape(*out.batch_size, 1)
        for constraint in self._constraints():
            out.update(constraint.audit_kept(out, kept))
        return out

    def _constraints(self) -> list[LyapunovConstraint]:
        return [t for t in transforms_of(self) if isinstance(t, LyapunovConstraint)]
