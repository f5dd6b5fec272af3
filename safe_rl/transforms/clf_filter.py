"""A CLF safety filter for any TorchRL agent that outputs a torque.

``CLFSafetyFilter`` goes on a :class:`~safe_rl.envs.CLFEnv` whose action is the system's torque
(``make_env(..., action="torque")``, a :class:`~safe_rl.systems.torque_filter.RawTorque`
system). Attached, it makes the env integrate the *filtered* closed loop: at every integrator
stage the applied torque is the admissible one closest to the agent's nominal torque,

    ``u = clip(u_nom, lo(x), hi(x))``,  ``[lo, hi] = {u ∈ [low, high] : L_f L + L_g L·u ≤ −α·L}``,

(with ``α`` where ``L > 0``; inside the goal region ``L ≤ 0`` the rate is ``inside_rate``, so
``L`` may rise toward 0 but never past it), in closed form, or, where that set is empty, the
bound that decreases ``L`` the most (counted as infeasible). The guarantee therefore holds along
the whole interval, exactly like the base controllers' (see
:class:`~safe_rl.systems.torque_filter.CLFFilteredTorque`, which does the maths). Every step it
logs, at the decision instant: ``filter_nominal`` (the agent's torque as the env takes it: mapped
into the bounds, by :class:`LyapunovConstraint` where it comes first, NaN to zero torque
otherwise), ``filter_applied``, ``filter_intervened``, ``filter_size = |applied − nominal|`` and
``filter_infeasible``; running totals are in :attr:`CLFSafetyFilter.totals`.

The coupling to the env's dynamics is explicit and per step: the filter's inverse hands the env
the filtered closed loop with each step's input (under the env's
:attr:`~safe_rl.envs.CLFEnv.feedback_key`), and the env integrates the feedback it is handed,
its own raw-torque loop otherwise. Nothing is installed in the env, so whichever env a filter sits
in integrates the filtered loop on exactly the steps that pass through it: a ``clone()`` or
``deepcopy`` (a fresh filter with its own totals) filters the env it is attached to, and removing
the filter (``env.transform.pop``) leaves the env unfiltered. One filter instance belongs to one
env at a time: attaching it to a second while it sits in another is refused (TorchRL's
"parent of transform ... already set"; attach ``flt.clone()`` instead).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from safe_rl.systems.base import ControlAffineSystem
from safe_rl.systems.torque_filter import CLFFilteredTorque, RawTorque, check_filter_rates
from safe_rl.transforms.attachment import FreshCopies, base_env_of
from safe_rl.transforms.lyapunov_constraint import sanitize_param

#: keys written into every ``next`` tensordict (and at reset)
FILTER_KEYS = ("filter_nominal", "filter_applied", "filter_intervened", "filter_size", "filter_infeasible")


def _described(system: ControlAffineSystem) -> str:
    """A system's class and parameters, as compared between the filter's and its env's."""
    return f"{type(system).__name__}({getattr(system, 'params', '')})"


class CLFSafetyFilter(FreshCopies, Transform):
    """Project any policy's torque onto the CLF-admissible set, inside the integrator, and log it.

    Args:
        alpha: required decay rate where ``L > 0``, ``L̇ ≤ −α·L`` (``0`` forbids any rise of ``L``;
            the pendulum's CLF cannot fall at rest, so it needs ``0``).
        inside_rate: ``β`` of ``L̇ ≤ −β·L`` inside the goal region ``L ≤ 0``, where ``L`` may rise
            toward 0 but not past it (see :class:`~safe_rl.systems.torque_filter.CLFFilteredTorque`).
        band: the blending band of the filter (see :class:`~safe_rl.systems.torque_filter.CLFFilteredTorque`);
            ``None``: the system's ``filter_band`` (1.0 for the cart-pole, 0 for the others).
        system: the system whose torque is filtered, for use outside an env (:meth:`forward` on
            stored steps); attached, the filter uses its env's system (and refuses one of another
            type or parameters).
        action_key: the torque entry.
        observation_key: the state entry.

    ``clone()`` and ``copy.deepcopy`` give a fresh filter (zero totals, not attached); TorchRL
    clones a lone transform when ``insert_transform`` wraps it in a ``Compose``, so read the totals
    from the filter the env holds (``env.transform[i]``).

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

        Outside an env, on stored steps (e.g. a replay buffer's), it recomputes the log:

        >>> flt = safe_rl.CLFSafetyFilter(0.25, system=env.base_env.system)
        >>> flt(td.clone())["next", "filter_applied"].equal(out["filter_applied"])
        True
    """

    def __init__(self, alpha: float = 0.0, *, inside_rate: float = 1.0, band: float | None = None,
                 system: ControlAffineSystem | None = None, action_key: NestedKey = "action",
                 observation_key: NestedKey = "observation") -> None:
        check_filter_rates(alpha, inside_rate, band)
        if isinstance(system, RawTorque):
            system = system.system
        if system is not None and not isinstance(system, ControlAffineSystem):
            raise TypeError(f"system must be a ControlAffineSystem, got {type(system).__name__}")
        super().__init__(in_keys=[], out_keys=[])
        self.alpha = float(alpha)
        self.inside_rate = float(inside_rate)
        self.band = None if band is None else float(band)
        self.system = system
        self.action_key = action_key
        self.observation_key = observation_key
        self._filter: CLFFilteredTorque | None = None  # built for one system; rebuilt for another
        self.register_buffer("_totals", torch.zeros(4, dtype=torch.float64))

    def _init_args(self) -> tuple[tuple, dict[str, Any]]:
        return (self.alpha,), {"inside_rate": self.inside_rate, "band": self.band, "system": self.system,
                               "action_key": self.action_key, "observation_key": self.observation_key}

    # ---- the system filtered and the env it acts in ------------------------------------------
    def _base_env(self):
        """The env that integrates this filter's steps, checked; ``None`` outside an env."""
        base = base_env_of(self)
        if base is None:
            return None
        system = getattr(base, "system", None)
        if type(system) is not RawTorque or not isinstance(getattr(base, "feedback_key", None), str):
            raise TypeError("CLFSafetyFilter acts inside a CLFEnv whose action is the raw torque (in each worker of a "
                            "batched env), e.g. safe_rl.make_env(system, action='torque', safety_filter=alpha); got "
                            f"{type(base).__name__} with {type(system).__name__}")
        if self.system is not None and _described(self.system) != _described(system.system):
            raise ValueError(f"CLFSafetyFilter was given {_described(self.system)} but its env integrates "
                             f"{_described(system.system)}")
        return base

    def _filtered(self, system: ControlAffineSystem) -> CLFFilteredTorque:
        flt = self._filter
        if flt is None or flt.system is not system:
            band = getattr(system, "filter_band", 0.0) if self.band is None else self.band
            flt = self._filter = CLFFilteredTorque(system, self.alpha, self.inside_rate, band)
        return flt

    @property
    def filtered_system(self) -> CLFFilteredTorque:
        """The filtered closed loop the filter hands its env (for its env's system, or ``system``)."""
        base = self._base_env()
        if base is None and self.system is None:
            raise ValueError("CLFSafetyFilter has no system: attach it to an env or pass system=")
        return self._filtered(self.system if base is None else base.system.system)

    @property
    def totals(self) -> dict[str, float]:
        """Running totals since construction: lane-steps, interventions, infeasible steps, summed size."""
        steps, interventions, infeasible, size = self._totals.tolist()
        return {"lane_steps": int(steps), "interventions": int(interventions), "infeasible": int(infeasible),
                "total_size": size}

    # ---- the TorchRL hooks -----------------------------------------------------------------
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Hand the env the filtered closed loop with the step's input (outside an env: nothing)."""
        base = self._base_env()
        if base is not None:
            tensordict.set_non_tensor(base.feedback_key, self._filtered(base.system.system))
        return tensordict

    def _log(self, flt: CLFFilteredTorque, state: torch.Tensor, nominal: torch.Tensor) -> dict[str, torch.Tensor]:
        """The entries of a step from ``state`` with the torque ``nominal`` (already in the bounds)."""
        info = flt.intervention(state, nominal)
        return {"filter_nominal": nominal, "filter_applied": info["applied"], "filter_intervened": info["intervened"],
                "filter_size": info["size"], "filter_infeasible": ~info["feasible"]}

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        base = self._base_env()
        flt = self._filtered(base.system.system)
        nominal = base.clamp_param(tensordict.get(self.action_key))  # what the env applies as the nominal torque
        entries = self._log(flt, tensordict.get(self.observation_key).to(nominal.dtype), nominal)
        next_tensordict.update(entries)
        with torch.no_grad():
            counts = (nominal.new_tensor(nominal.numel()), entries["filter_intervened"].sum(),
                      entries["filter_infeasible"].sum(), entries["filter_size"].sum())
            self._totals += torch.stack([c.to(self._totals) for c in counts])
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._base_env()
        obs = tensordict_reset.get(self.observation_key)
        zero = obs.new_zeros((*obs.shape[:-1], 1))
        false = torch.zeros_like(zero, dtype=torch.bool)
        tensordict_reset.update({"filter_nominal": zero, "filter_applied": zero.clone(),
                                 "filter_intervened": false, "filter_size": zero.clone(),
                                 "filter_infeasible": false.clone()})
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Outside an env (stored steps, a replay buffer's samples): the log of each step from its
        ``observation`` under its ``action``, written into ``next`` where the tensordict has one (as
        ``env.step`` writes it), beside them otherwise. Needs ``system``; the totals are not counted."""
        if self.system is None:
            raise ValueError("CLFSafetyFilter.forward outside an env needs the system: "
                             "CLFSafetyFilter(alpha, system=...)")
        flt = self._filtered(self.system)
        state = tensordict.get(self.observation_key)
        nominal = sanitize_param(tensordict.get(self.action_key).to(state.dtype), flt.param_low, flt.param_high,
                                 flt.param_fallback)[0]  # the env's mapping of a torque into the bounds
        entries = self._log(flt, state, nominal)
        target = tensordict.get("next") if "next" in tensordict.keys() else tensordict
        target.update(entries)
        return tensordict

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
