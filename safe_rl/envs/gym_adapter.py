"""A gymnasium view of one lane of a constrained env: ``gymnasium.make("safe_rl/Pendulum-v0")``, or
any system by ``gymnasium.make("safe_rl/CLF-v0", system=NAME)``."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from safe_rl.envs.factory import make_env
from safe_rl.gym_registration import GENERIC_ID, register_gym_envs  # noqa: F401  (the one definition)
from safe_rl.systems.base import ControlAffineSystem
from safe_rl.systems.registry import SYSTEMS


class GymCLFEnv(gym.Env):
    """A single-lane gymnasium env around ``make_env(system)``; any action is sanitized.

    The ids: ``safe_rl/Pendulum-v0`` (the pendulum) and ``safe_rl/CLF-v0``, which needs
    ``system=``: a registered name (``"double_integrator"``, ``"cart_pole"``, one of
    ``register_system``), ``"module:ClassName"`` (looked for in the current folder first, then on
    the import path) or a ``safe_rl.systems`` entry point; a system's constructor arguments go
    as further keywords, as for :func:`~safe_rl.envs.factory.make_env`.

    Observations are the wrapped state; the action is ``w`` in the family's effective range
    (values outside it are mapped in and reported as ``info["action_corrected"]``). With
    ``dtype="float32"`` (or ``np.float32``) the spaces, observations and actions are float32,
    the usual dtype of gymnasium agents; the system is still integrated and audited in float64
    (``make_env(..., dtype=torch.float32)``). ``info``
    also carries ``time``, ``lyapunov``, ``lyapunov_violation``, ``applied_param`` and, with
    ``action="torque", safety_filter=alpha``, the filter's ``filter_*`` entries.

    Defaults (every keyword goes to :func:`~safe_rl.envs.factory.make_env`): ``num_envs=1`` (the
    only value), ``dtype="float64"``, ``action='parameter'`` (the agent sends ``w``; ``"torque"``
    sends raw torques), ``safety_filter=None``, ``discrete_values=None``, ``tolerance=5e-05`` (the
    audit's allowed rise of ``L`` per step), ``max_steps=None`` (the system's trial limit: then
    ``truncated``), ``device='cpu'``, and ``integrator=None``: ``IntegratorConfig()``, the eager
    adaptive ``dopri5`` (``rtol=1e-6``, ``atol=1e-9``), accurate for any system but several times
    slower per step than the native RK4 of a system with a C closed loop (the pendulum):
    ``integrator={"method": "rk4", "substeps": 40, "chunk": 40, "native": True}`` is what
    training uses (``docs/config.md``).

    Examples:
        >>> import gymnasium as gym
        >>> import safe_rl  # registers the ids
        >>> env = gym.make("safe_rl/Pendulum-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape
        (2,)
        >>> gym.make("safe_rl/Pendulum-v0", dtype="float32").reset(seed=0)[0].dtype
        dtype('float32')
        >>> fast = gym.make("safe_rl/CLF-v0", system="pendulum",
        ...                 integrator={"method": "rk4", "substeps": 40, "chunk": 40, "native": True})
        >>> fast.reset(seed=0)[1]
        {'time': 0.0}
        >>> gym.make("safe_rl/CLF-v0", system="cart_pole").reset(seed=0)[0].shape
        (4,)
    """

    metadata = {"render_modes": []}

    def __init__(self, system: str | ControlAffineSystem | None = "pendulum", num_envs: int = 1,
                 dtype: Any = "float64", **kwargs: Any) -> None:
        super().__init__()
        if system is None:
            raise ValueError(f"{GENERIC_ID} needs system=NAME: a registered system ({', '.join(sorted(SYSTEMS))}), "
                             "'module:ClassName' or a safe_rl.systems entry point")
        if num_envs != 1:
            raise ValueError(f"a gymnasium env here is one lane, got num_envs={num_envs!r}; for a batch use "
                             "gymnasium.make_vec or safe_rl.make_env(..., num_envs=N)")
        try:
            self._dtype = np.dtype(str(dtype).removeprefix("torch."))
        except TypeError:
            self._dtype = None
        if self._dtype not in (np.float32, np.float64):
            raise ValueError(f"dtype must be float32 or float64, got {dtype!r}")
        torch_dtype = torch.float32 if self._dtype == np.float32 else torch.float64
        self._env = make_env(system, num_envs=1, dtype=torch_dtype, **kwargs)
        s = self._env.base_env.system
        high = np.array([math.pi if p is not None else np.inf for p in s.periods], dtype=self._dtype)
        self.observation_space = gym.spaces.Box(-high, high, dtype=self._dtype)
        self.action_space = gym.spaces.Box(s.param_low, s.param_high, shape=(1,), dtype=self._dtype)
        self._action_dtype = torch_dtype
        self._td = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._td = self._env.reset()
        return self._obs(self._td), {"time": 0.0}

    def step(self, action):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        a = torch.as_tensor(np.asarray(action, dtype=np.float64).reshape(1, 1)).to(self._action_dtype)
        td = self._env.step(self._td.set("action", a))
        nxt = td["next"]
        self._td = nxt.exclude("reward", "done", "terminated", "truncated")
        info = {
            "time": float(nxt["time"]), "lyapunov": float(nxt["lyapunov"]),
            "lyapunov_violation": bool(nxt["lyapunov_violation"]),
            "action_corrected": bool(nxt["action_corrected"]),
            "applied_param": float(nxt["applied_param"]),
            "outside_certified_set": bool(nxt["outside_certified_set"]),
        }
        for key in nxt.keys():  # the CLF filter's log, in torque mode with a filter
            if isinstance(key, str) and key.startswith("filter_"):
                value = nxt[key].reshape(-1)[0]
                info[key] = bool(value) if value.dtype == torch.bool else float(value)
        return (self._obs(nxt), float(nxt["reward"]), bool(nxt["terminated"]), bool(nxt["truncated"]), info)

    def _obs(self, td) -> np.ndarray:
        return td["observation"][0].cpu().numpy().astype(self._dtype)


