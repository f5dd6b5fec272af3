"""The gymnasium ids of safe_rl, registered without importing torch (the env loads on ``make``)."""

from __future__ import annotations

#: id -> keyword arguments of :class:`safe_rl.envs.gym_adapter.GymCLFEnv`
GYM_IDS = {"safe_rl/Pendulum-v0": {"system": "pendulum"}}


def register_gym_envs() -> None:
    """Register every id in :data:`GYM_IDS` (idempotent; nothing happens without gymnasium)."""
    try:
        import gymnasium as gym
    except ImportError:  # gymnasium is a dependency, but the maths need not break without it
        return
    for env_id, kwargs in GYM_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="safe_rl.envs.gym_adapter:GymCLFEnv", kwargs=dict(kwargs))
