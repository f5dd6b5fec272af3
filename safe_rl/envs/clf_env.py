"""A batched TorchRL environment for any CLF-constrained system.

The action is the base controller's parameter ``w``; each step integrates the closed loop
``ẋ = f(x) + g(x)·κ(x, w)`` over one decision interval with ``w`` held and the feedback law
evaluated at every integrator stage. The env is stateless (the state travels in the
tensordict), lanes reset independently, and the trial's time in seconds is an output.
"""

from __future__ import annotations

import logging

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from safe_rl.integration import Integrator
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems.base import ControlAffineSystem
from safe_rl.transforms.lyapunov_constraint import sanitize_param

log = logging.getLogger(__name__)


def _available_device(device: torch.device | str) -> torch.device:
    """``device`` as a ``torch.device``, or a one-line ``ValueError`` if this machine has none of it."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"device {device!r} is not a torch device ({err})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r}: no CUDA device is available here (torch.cuda.is_available() is False)")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device {device!r}: MPS is not available here")
    return dev


class CLFEnv(EnvBase):
    """``batch_size=[num_envs]`` lanes of ``system`` under its base controller family.

    Keys: ``observation`` (the wrapped state, ``(N, n)``), ``time`` (seconds since the lane's
    reset, ``(N, 1)``; on the step that reaches the goal it is the precise end-time),
    ``action`` (``w``, ``(N, 1)``, bounded to the family's effective range), ``reward``
    (−1 per step), ``terminated`` (entered the goal), ``truncated`` (``system.max_steps``
    decisions without reaching it).

    The env itself clamps ``w`` into range and maps NaN to ``system.param_fallback`` as a last
    line of defence; wrap it in :class:`~safe_rl.transforms.LyapunovConstraint` (as
    :func:`safe_rl.make_env` does) to accept any action and count the corrections.

    The env integrates its own ``system``'s closed loop, unless a step's input carries another
    feedback law under :attr:`feedback_key` (a non-tensor entry): then that step integrates it.
    This is how :class:`~safe_rl.transforms.CLFSafetyFilter` acts inside the integrator: its
    inverse hands the filtered loop to every step that passes through it, and nothing is
    installed in the env, so a step integrates the filtered loop exactly when a filter is in the
    stack that steps (clones, copies, ``Compose``, inserting or popping transforms, several
    stacks on one env).

    Examples:
        >>> import torch
        >>> from safe_rl.envs import CLFEnv
        >>> from safe_rl.systems import Pendulum
        >>> env = CLFEnv(Pendulum(), num_envs=4)
        >>> td = env.reset()
        >>> td["action"] = torch.full((4, 1), 0.225, dtype=torch.float64)
        >>> env.step(td)["next", "time"].squeeze(-1).tolist()
        [0.25, 0.25, 0.25, 0.25]
    """

    #: the step-input entry that carries a feedback law for that step (see :meth:`step_tensors`)
    feedback_key = "_feedback"

    def __init__(self, system: ControlAffineSystem, num_envs: int = 1, *,
                 integrator: IntegratorConfig | None = None, device: torch.device | str = "cpu",
                 dtype: torch.dtype = torch.float64, max_steps: int | None = None) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if not system.decision_interval > 0:
            raise ValueError(f"dt (system.decision_interval) must be > 0, got {system.decision_interval!r}")
        max_steps = system.max_steps if max_steps is None else max_steps
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating-point dtype, got {dtype}")
        device = _available_device(device)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.system = system
        self.dt = float(system.decision_interval)
        self.max_steps = max_steps
        self.dtype = dtype
        self._integrator_config = integrator
        self.integrator = self._build_integrator(system)
        self._make_specs()

    def _build_integrator(self, system: ControlAffineSystem) -> Integrator:
        cfg = self._integrator_config
        native = system.native_system() if cfg is not None and cfg.native else None
        # a closed loop that descends by construction is integrated CLF-aware (safe_rl.integration.clf)
        return Integrator(system.closed_loop_prepared, system.goal_event, self.dt, cfg,
                          prepare=system.prepare_param, rhs_columns=system.closed_loop_columns,
                          event_columns=system.goal_event_columns, native=native, device=self.device,
                          dtype=self.dtype, lyapunov=system.lyapunov if system.descends else None)

    def _feedback_integrator(self, system: ControlAffineSystem) -> Integrator:
        """The integrator of ``system``'s closed loop for a step handed it under :attr:`feedback_key`.

        ``system`` must share the env's states, interval and action range (the env's specs, lanes
        and limits stay the env's own). One integrator is kept, for the last feedback seen.
        """
        cached = self.__dict__.get("_feedback")
        if cached is not None and cached[0] is system:
            return cached[1]
        old = self.system
        same = (isinstance(system, ControlAffineSystem) and system.state_names == old.state_names
                and system.decision_interval == old.decision_interval
                and (system.param_low, system.param_high) == (old.param_low, old.param_high))
        if not same:
            raise ValueError(f"the feedback {type(system).__name__} handed in under {self.feedback_key!r} does not "
                             f"share the states, interval and action range of {type(old).__name__}")
        integrator = self._build_integrator(system)
        self.__dict__["_feedback"] = (system, integrator)
        return integrator

    # ---- specs ------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        n, dev, dt = self.batch_size[0], self.device, self.dtype
        sys_ = self.system
        self.observation_spec = Composite(
            observation=Unbounded((n, sys_.state_dim), dtype=dt, device=dev),
            time=Unbounded((n, 1), dtype=dt, device=dev),
            shape=(n,), device=dev,
        )
        self.action_spec = Bounded(low=sys_.param_low, high=sys_.param_high, shape=(n, 1), dtype=dt,
                                   device=dev)
        self.reward_spec = Unbounded((n, 1), dtype=dt, device=dev)
        self.done_spec = Composite(
            done=Categorical(2, (n, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, (n, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, (n, 1), dtype=torch.bool, device=dev),
            shape=(n,), device=dev,
        )

    # ---- EnvBase hooks ----------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        """Start state for the lanes in ``_reset`` (all lanes without it); keep the others."""
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None or "observation" not in tensordict.keys():
            out = self.reset_tensors()
        else:
            out = self.reset_tensors(mask, (tensordict.get("observation"), tensordict.get("time")))
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def reset_tensors(self, mask: torch.Tensor | None = None,
                      kept: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """The arithmetic of :meth:`_reset`: start states where ``mask`` (all lanes if ``None``),
        the ``kept`` ``(observation, time)`` elsewhere, and cleared done flags."""
        n = self.batch_size[0]
        x0 = self.system.start_state(n, dtype=self.dtype, device=self.device)
        t0 = torch.zeros(n, 1, dtype=self.dtype, device=self.device)
        if mask is not None:
            mask = mask.reshape(n, 1)
            x0 = torch.where(mask, x0, kept[0])
            t0 = torch.where(mask, t0, kept[1])
        false = torch.zeros(n, 1, dtype=torch.bool, device=self.device)
        return {"observation": x0, "time": t0, "done": false, "terminated": false.clone(), "truncated": false.clone()}

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Integrate one decision interval for every lane with its ``w`` held (under the feedback
        handed in with the step, if any: see :attr:`feedback_key`)."""
        feedback = tensordict.get_non_tensor(self.feedback_key, None)
        out = self.step_tensors(tensordict.get("observation"), tensordict.get("time"), tensordict.get("action"),
                                feedback=feedback)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def step_tensors(self, x: torch.Tensor, t: torch.Tensor, action: torch.Tensor, *,
                     feedback: ControlAffineSystem | None = None) -> dict[str, torch.Tensor]:
        """The arithmetic of :meth:`_step` on plain tensors: the ``next`` entries by key.

        ``feedback``: integrate that system's closed loop for this step instead of the env's own
        (it must share the env's states, interval and action range).
        """
        if action.shape != x.shape[:-1] + (1,):
            raise ValueError(f"action must have shape {tuple(x.shape[:-1]) + (1,)}, got {tuple(action.shape)}")
        x, t = x.to(self.dtype), t.to(self.dtype)  # a float32 view of the env hands in rounded states
        w = self.clamp_param(action)
        integrator = self.integrator if feedback is None else self._feedback_integrator(feedback)
        result = integrator(x, w)
        hit = result.hit.unsqueeze(-1)
        t_next = t + torch.where(hit, result.hit_time.unsqueeze(-1), torch.full_like(t, self.dt))
        truncated = ~hit & (t_next >= (self.max_steps - 0.5) * self.dt)
        return {"observation": self.system.wrap(result.x), "time": t_next, "reward": torch.full_like(t, -1.0),
                "done": hit | truncated, "terminated": hit, "truncated": truncated}

    def clamp_param(self, w: torch.Tensor) -> torch.Tensor:
        """Last line of defence: NaN to the fallback, everything else clamped into range (in the
        env's dtype), by :func:`~safe_rl.transforms.sanitize_param`, the transform's own mapping."""
        s = self.system
        return sanitize_param(w.to(self.dtype), s.param_low, s.param_high, s.param_fallback)[0]

    def _set_seed(self, seed: int | None) -> None:
        """Seed torch's global generator, which random actions (``rand_action``, ``rollout``
        without a policy) draw from; the dynamics and the start state are deterministic."""
        self._seed = seed
        if seed is not None:
            torch.manual_seed(seed)
