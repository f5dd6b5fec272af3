"""A CLF safety filter for any TorchRL agent that outputs a torque.

``CLFSafetyFilter`` goes on a :class:`~safe_rl.envs.CLFEnv` whose action is the system's torque
(``make_env(..., action="torque")``, a :class:`~safe_rl.systems.torque_filter.RawTorque`
system). Attached, it makes the env integrate the *filtered* closed loop: at every integrator
stage the applied torque is the admissible one closest to the agent's nominal torque,

    ``u = clip(u_nom, lo(x), hi(x))``,  ``[lo, hi] = {u ∈ [low, high] : L_f L + L_g L·u ≤ −α·L}``,

(with ``α`` where ``L > 0``; inside the goal region ``L ≤ 0`` the rate is ``inside_rate``, so
``L`` may rise toward 0 but never past it), in closed form, or, where that set is empty, the
bound that decreases ``L`` the most (counted as infeasible). The guarantee therefore holds along the whole interval, exactly like the base
controllers' (see :class:`~safe_rl.systems.torque_filter.CLFFilteredTorque`, which does the
maths). Every step it logs, at the decision instant: ``filter_nominal`` (the agent's torque,
after :class:`LyapunovConstraint` mapped it into the bounds), ``filter_applied``,
``filter_intervened``, ``filter_size = |applied − nominal|`` and ``filter_infeasible``; running
totals are in :attr:`CLFSafetyFilter.totals`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from safe_rl.systems.torque_filter import CLFFilteredTorque, RawTorque

#: keys written into every ``next`` tensordict (and at reset)
FILTER_KEYS = ("filter_nominal", "filter_applied", "filter_intervened", "filter_size", "filter_infeasible")


class CLFSafetyFilter(Transform):
    """Project any policy's torque onto the CLF-admissible set, inside the integrator, and log it.

    Args:
        alpha: required decay rate where ``L > 0``, ``L̇ ≤ −α·L`` (``0`` forbids any rise of ``L``;
            the pendulum's CLF cannot fall at rest, so it needs ``0``).
        inside_rate: ``β`` of ``L̇ ≤ −β·L`` inside the goal region ``L ≤ 0``, where ``L`` may rise
            toward 0 but not past it (see :class:`~safe_rl.systems.torque_filter.CLFFilteredTorque`).
        band: the blending band of the filter (see :class:`~safe_rl.systems.torque_filter.CLFFilteredTorque`);
            ``None``: the system's ``filter_band`` (1.0 for the cart-pole, 0 for the others).
        action_key: the torque entry.
        observation_key: the state entry.

    Examples:
        >>> import torch
        >>> import safe_rl
        >>> env = safe_rl.make_env("double_integrator", num_envs=2, action="torque", safety_filter=0.25)
        >>> td = env.reset()
        >>> td["action"] = torch.tensor([[1.0], [-1.0]], dtype=torch.float64)  # push away / toward the origin
        >>> out = env.step(td)["next"]
        >>> out["filter_intervened"].squeeze(-1).tolist(), out["lyapunov_violation"].any().item()
        ([True, False], False)
        >>> round(out["filter_applied"][0].item(), 4)  # the admissible torque closest to +1
        -0.2165
    """

    def __init__(self, alpha: float = 0.0, *, inside_rate: float = 1.0, band: float | None = None,
                 action_key: NestedKey = "action", observation_key: NestedKey = "observation") -> None:
        if not alpha >= 0:
            raise ValueError(f"alpha must be >= 0, got {alpha!r}")
        if not inside_rate > 0:
            raise ValueError(f"inside_rate must be > 0, got {inside_rate!r}")
        super().__init__(in_keys=[], out_keys=[])
        self.alpha = float(alpha)
        self.inside_rate = float(inside_rate)
        self.band = band
        self.action_key = action_key
        self.observation_key = observation_key
        self._filter: CLFFilteredTorque | None = None
        self.register_buffer("_totals", torch.zeros(4, dtype=torch.float64))

    # ---- attaching to the env ---------------------------------------------------------------
    def _filtered_system(self) -> CLFFilteredTorque:
        """Install the filtered closed loop in the base env (once) and return it."""
        if self._filter is not None:
            return self._filter
        base = getattr(self.parent, "base_env", None)
        system = getattr(base, "system", None)
        if not hasattr(base, "replace_feedback") or type(system) is not RawTorque:
            raise TypeError("CLFSafetyFilter needs a CLFEnv whose action is the raw torque, e.g. "
                            "safe_rl.make_env(system, action='torque', safety_filter=alpha); got "
                            f"{type(base).__name__} with {type(system).__name__}")
        band = getattr(system.system, "filter_band", 0.0) if self.band is None else self.band
        self._filter = CLFFilteredTorque(system.system, self.alpha, self.inside_rate, band)
        base.replace_feedback(self._filter)
        return self._filter

    @property
    def totals(self) -> dict[str, float]:
        """Running totals since construction: lane-steps, interventions, infeasible steps, summed size."""
        steps, interventions, infeasible, size = self._totals.tolist()
        return {"lane_steps": int(steps), "interventions": int(interventions), "infeasible": int(infeasible),
                "total_size": size}

    # ---- the TorchRL hooks -----------------------------------------------------------------
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        flt = self._filtered_system()
        nominal = tensordict.get(self.action_key).clamp(flt.param_low, flt.param_high)
        info = flt.intervention(tensordict.get(self.observation_key), nominal)
        applied = info["applied"]
        infeasible = ~info["feasible"]
        next_tensordict.update({"filter_nominal": nominal, "filter_applied": applied,
                                "filter_intervened": info["intervened"], "filter_size": info["size"],
                                "filter_infeasible": infeasible})
        with torch.no_grad():
            counts = (nominal.new_tensor(nominal.numel()), info["intervened"].sum(), infeasible.sum(), info["size"].sum())
            self._totals += torch.stack([c.to(self._totals) for c in counts])
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._filtered_system()
        obs = tensordict_reset.get(self.observation_key)
        zero = obs.new_zeros((*obs.shape[:-1], 1))
        false = torch.zeros_like(zero, dtype=torch.bool)
        tensordict_reset.update({"filter_nominal": zero, "filter_applied": zero.clone(),
                                 "filter_intervened": false, "filter_size": zero.clone(),
                                 "filter_infeasible": false.clone()})
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs = observation_spec[self.observation_key]
        shape = (*obs.shape[:-1], 1)
        for key in ("filter_nominal", "filter_applied", "filter_size"):
            observation_spec[key] = Unbounded(shape, dtype=obs.dtype, device=obs.device)
        for key in ("filter_intervened", "filter_infeasible"):
            observation_spec[key] = Categorical(2, shape, dtype=torch.bool, device=obs.device)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(alpha={self.alpha:g}, inside_rate={self.inside_rate:g})"
