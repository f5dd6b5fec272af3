"""Safety as a composable TorchRL transform: the agent's action becomes a safe CLF parameter.

``LyapunovConstraint`` sits between any agent and a :class:`~safe_rl.envs.CLFEnv`. On the way
in (``_inv_call``) it maps whatever the agent sends into the base controller family's
effective range ``[w_min, w_max]`` (NaN → ``system.param_fallback``, ``+inf`` and too-large
values → ``w_max``, ``−inf``, ``≤ 0`` and too-small values → ``w_min``) and flags the step as
corrected; the env's integrator then evaluates ``κ(x, w)`` at every stage. On the way out
(``_step``) it audits the step: ``L(s)``, ``L(s')``, the decrease and a violation flag.

A step violates the constraint unless ``L(s') ≤ max(L(s), 0) + tolerance``: outside the CLF's
goal region (``L ≤ 0``) ``L`` must not rise; inside it, ``L`` may rise up to the region's
boundary (the pendulum's dissipation law bleeds excess energy there). The audit fails closed:
a non-finite state (before or after), applied action or ``L`` counts as a violation, since
nothing can be certified about it (the env is stateless, so a caller can hand it any state).
A step that starts outside the set the safety claims cover (the system's bounded certified
set: ``L(s)`` within ``[certified_floor, certified_level]``, the start's level set capped where
``L`` is unbounded below) is flagged ``outside_certified_set``: it is still
mapped and audited, but no guarantee speaks for it.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from safe_rl.systems.base import ControlAffineSystem, within_certified_range
from safe_rl.transforms.attachment import FreshCopies, base_env_of

#: keys written into every ``next`` tensordict (and at reset)
AUDIT_KEYS = ("lyapunov_before", "lyapunov", "lyapunov_decrease", "lyapunov_violation",
              "action_corrected", "applied_param", "outside_certified_set")


def uncovered_step(entries) -> torch.Tensor:
    """Steps no guarantee speaks for: the audit's violation, or a start outside the certified set.

    What training and ``safe-rl evaluate`` count as violations; ``entries`` are a step's audit
    entries (a ``next`` tensordict or the dict :meth:`LyapunovConstraint.audit` returns).

    Examples:
        >>> import torch
        >>> entries = {"lyapunov_violation": torch.tensor([False, True, False]),
        ...            "outside_certified_set": torch.tensor([False, False, True])}
        >>> uncovered_step(entries).tolist()
        [False, True, True]
    """
    return entries["lyapunov_violation"] | entries["outside_certified_set"]


def sanitize_param(action: torch.Tensor, low: float, high: float, fallback: float):
    """Map any action into ``[low, high]``; returns ``(w, corrected)``.

    NaN becomes ``fallback``, ``±inf`` and everything outside the range the nearer bound; a value
    inside is kept and not ``corrected``. The one mapping of an action into the family's range:
    :meth:`LyapunovConstraint.map_action`, :meth:`~safe_rl.envs.CLFEnv.clamp_param` and the safety
    filter's nominal torque all call it.

    Examples:
        >>> import torch
        >>> a = torch.tensor([[float("nan")], [-1.0], [0.2], [9.0]], dtype=torch.float64)
        >>> w, c = sanitize_param(a, 0.01, 0.45, 0.225)
        >>> w.squeeze(-1).tolist(), c.squeeze(-1).tolist()
        ([0.225, 0.01, 0.2, 0.45], [True, True, False, True])
    """
    inside = (action >= low) & (action <= high)  # False for NaN
    w = torch.where(torch.isnan(action), torch.full_like(action, fallback), action)
    return w.clamp(low, high), ~inside


class LyapunovConstraint(FreshCopies, Transform):
    """Accept any action, apply a Lyapunov-descending one, and audit every step.

    Args:
        system: the env's system (gives the range, the fallback and ``L``).
        tolerance: allowed rise of ``L`` per step from integration error (default ``5e-5``).
            The worst rise measured from states straddling the pendulum's separatrix, where the
            stiff dissipation law acts, is about ``5e-6`` under dopri5 (``rtol=1e-6``) and rk4
            with 40 substeps; rk4 with 20 substeps is unstable there and is flagged (tests).
        action_key: the agent's action entry.
        observation_key: the state entry ``L`` is computed from.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from safe_rl.envs import CLFEnv
        >>> from safe_rl.systems import Pendulum
        >>> from safe_rl.transforms import LyapunovConstraint
        >>> p = Pendulum()
        >>> env = TransformedEnv(CLFEnv(p, num_envs=2), LyapunovConstraint(p))
        >>> td = env.reset()
        >>> td["action"] = torch.tensor([[float("nan")], [-3.0]], dtype=torch.float64)
        >>> out = env.step(td)["next"]
        >>> out["action_corrected"].squeeze(-1).tolist(), out["lyapunov_violation"].any().item()
        ([True, True], False)
    """

    def __init__(self, system: ControlAffineSystem, *, tolerance: float = 5e-5,
                 action_key: NestedKey = "action", observation_key: NestedKey = "observation") -> None:
        if not tolerance >= 0:
            raise ValueError(f"tolerance must be >= 0, got {tolerance!r}")
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.system = system
        self.tolerance = float(tolerance)
        self.certified_level = float(system.certified_level)
        self.certified_floor = float(system.certified_floor)
        self.action_key = action_key
        self.observation_key = observation_key

    def _init_args(self) -> tuple[tuple, dict[str, Any]]:
        return (self.system,), {"tolerance": self.tolerance, "action_key": self.action_key,
                                "observation_key": self.observation_key}

    # ---- inverse: agent -> env --------------------------------------------------------------
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        dtype = getattr(base_env_of(self), "dtype", None)
        if not isinstance(dtype, torch.dtype):  # e.g. a batched env underneath: the action as it comes
            dtype = None
        w, corrected = self.map_action(tensordict.get(self.action_key), dtype)
        tensordict.set(self.action_key, w)
        tensordict.set("action_corrected", corrected)
        return tensordict

    def map_action(self, action: torch.Tensor, dtype: torch.dtype | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(w, corrected)``: any action mapped into the family's range (what the inverse writes).

        ``dtype``: the env's; an action of another dtype (a float32 policy's) is cast to it first,
        so the applied parameter the audit logs is the one the env integrates.
        """
        if dtype is not None and action.dtype != dtype:
            action = action.to(dtype)
        s = self.system
        return sanitize_param(action, s.param_low, s.param_high, s.param_fallback)

    def audit(self, state: torch.Tensor, next_state: torch.Tensor, applied: torch.Tensor,
              corrected: torch.Tensor) -> dict[str, torch.Tensor]:
        """The audit entries of a step from ``state`` to ``next_state`` (what :meth:`_step` writes)."""
        states = torch.stack((state, next_state))
        l_before, l_after = self.system.lyapunov(states).unsqueeze(-1).unbind(0)  # one pass for both
        # fails closed: a NaN L, a non-finite state or applied action is a violation too
        descended = l_after <= torch.clamp_min(l_before, 0.0) + self.tolerance  # False for NaN
        finite = (torch.isfinite(state).all(-1, keepdim=True) & torch.isfinite(next_state).all(-1, keepdim=True)
                  & torch.isfinite(applied).all(-1, keepdim=True) & torch.isfinite(l_before)
                  & torch.isfinite(l_after))  # an overflowing L (inf ≤ inf) certifies nothing either
        violation = ~(descended & finite)
        return {"lyapunov_before": l_before, "lyapunov": l_after, "lyapunov_decrease": l_before - l_after,
                "lyapunov_violation": violation, "action_corrected": corrected, "applied_param": applied,
                "outside_certified_set": self._outside(l_before, state)}

    def _outside(self, lyapunov: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Not in the system's certified set (:meth:`~safe_rl.systems.ControlAffineSystem.in_certified_set`):
        ``L`` outside ``[certified_floor, certified_level]`` (within the tolerance), or not finite."""
        inside = within_certified_range(lyapunov, self.certified_floor, self.certified_level, self.tolerance)
        return ~(inside & torch.isfinite(state).all(-1, keepdim=True))

    # ---- forward: audit the step ------------------------------------------------------------
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(self.observation_key)
        corrected = tensordict.get("action_corrected", None)
        if corrected is None:  # the inverse did not run (e.g. a replay of stored steps)
            corrected = torch.zeros(*state.shape[:-1], 1, dtype=torch.bool, device=state.device)
        next_tensordict.update(self.audit(state, next_tensordict.get(self.observation_key),
                                          tensordict.get(self.action_key), corrected))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        tensordict_reset.update(self.reset_audit(tensordict_reset.get(self.observation_key)))
        return tensordict_reset

    def reset_audit(self, state: torch.Tensor) -> dict[str, torch.Tensor]:
        """The audit entries at a reset state (what :meth:`_reset` writes), for every lane of ``state``.

        A partial reset (``_reset`` in the input) restarts some lanes; TorchRL's ``env.reset``
        then takes every entry of the other lanes from the tensordict handed in (its
        ``_update_during_reset``; zeros for entries it lacks), after this transform has run.
        :class:`~safe_rl.envs.ConstrainedEnv` (what ``make_env`` builds) then audits those lanes
        too (:meth:`audit_kept`); in a plain ``TransformedEnv`` a kept lane carries the audit it
        came with. Whatever state a kept lane holds, the next step audits it afresh.
        """
        lyap = self.system.lyapunov(state).unsqueeze(-1)
        false = torch.zeros_like(lyap, dtype=torch.bool)
        invalid = ~(torch.isfinite(lyap) & torch.isfinite(state).all(-1, keepdim=True))  # fails closed
        return {"lyapunov_before": lyap, "lyapunov": lyap, "lyapunov_decrease": torch.zeros_like(lyap),
                "lyapunov_violation": invalid, "action_corrected": false,
                "applied_param": torch.zeros_like(lyap), "outside_certified_set": self._outside(lyap, state)}

    def audit_kept(self, tensordict: TensorDictBase, kept: torch.Tensor) -> dict[str, torch.Tensor]:
        """The audit entries of a partial reset's result once the lanes it keeps (``kept``, ``(N, 1)``)
        are audited at the state each holds: ``lyapunov`` becomes that state's ``L``;
        ``lyapunov_violation`` and ``outside_certified_set`` are raised where the state is not
        finite or not certified, never cleared. The restarted lanes are left as they are."""
        state = tensordict.get(self.observation_key)
        dtype = getattr(base_env_of(self), "dtype", None)
        fresh = self.reset_audit(state.to(dtype) if isinstance(dtype, torch.dtype) else state)
        out = {}
        for key in ("lyapunov", "lyapunov_violation", "outside_certified_set"):
            old = tensordict.get(key)
            new = fresh[key].to(old.dtype)
            out[key] = torch.where(kept, new if key == "lyapunov" else old | new, old)
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Outside an env (e.g. on stored data) the transform only sanitizes the action."""
        if self.action_key in tensordict.keys(include_nested=True):
            return self._inv_call(tensordict)
        return tensordict

    # ---- specs ------------------------------------------------------------------------------
    def transform_action_spec(self, action_spec: Composite) -> Composite:
        # the range a policy should aim for (SAC/PPO users read their bounds here); anything outside
        # it, NaN included, is still accepted and mapped in by the inverse
        action_spec = action_spec.clone()
        spec = action_spec[self.action_key]
        s = self.system
        action_spec[self.action_key] = Bounded(low=s.param_low, high=s.param_high, shape=spec.shape,
                                               dtype=spec.dtype, device=spec.device)
        return action_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs = observation_spec[self.observation_key]
        shape = (*obs.shape[:-1], 1)
        dev, dt = obs.device, obs.dtype
        for key in ("lyapunov_before", "lyapunov", "lyapunov_decrease", "applied_param"):
            observation_spec[key] = Unbounded(shape, dtype=dt, device=dev)
        for key in ("lyapunov_violation", "action_corrected", "outside_certified_set"):
            observation_spec[key] = Categorical(2, shape, dtype=torch.bool, device=dev)
        return observation_spec

    def __repr__(self) -> str:
        s = self.system
        return (f"{type(self).__name__}(range=[{s.param_low:.4g}, {s.param_high:.4g}], "
                f"fallback={s.param_fallback:.4g}, tolerance={self.tolerance:g})")
