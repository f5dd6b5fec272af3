"""safe_rl: safe reinforcement learning with control Lyapunov functions, on TorchRL.

The names below load on first use, so that ``import safe_rl`` (and ``safe-rl --help``) does not
pay for torch until something needs it; ``gymnasium.make("safe_rl/Pendulum-v0")`` works after
``import safe_rl``.

Examples:
    >>> import safe_rl
    >>> env = safe_rl.make_env("pendulum", num_envs=4)
    >>> td = env.rollout(3)
    >>> bool(td["next", "lyapunov_violation"].any())
    False
"""

from __future__ import annotations

import importlib

from safe_rl.gym_registration import register_gym_envs

__version__ = "0.1.0"

#: public name -> the module that defines it
_EXPORTS = {
    "CLFEnv": "safe_rl.envs", "make_env": "safe_rl.envs", "IntegratorConfig": "safe_rl.integration.integrator",
    "SYSTEMS": "safe_rl.systems", "CartPole": "safe_rl.systems", "ControlAffineSystem": "safe_rl.systems",
    "DoubleIntegrator": "safe_rl.systems", "Pendulum": "safe_rl.systems", "make_system": "safe_rl.systems",
    "register_system": "safe_rl.systems", "CLFSafetyFilter": "safe_rl.transforms",
    "DiscreteParameter": "safe_rl.transforms", "LyapunovConstraint": "safe_rl.transforms",
    "check_system": "safe_rl.check",
}

__all__ = sorted([*_EXPORTS, "register_gym_envs"])

register_gym_envs()


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'safe_rl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
