"""The gymnasium ids of safe_rl, registered without importing torch (the env loads on ``make``).

* ``safe_rl/Pendulum-v0``: the paper's pendulum.
* ``safe_rl/CLF-v0``: any system, named by ``system=`` (required): a registered name
  (``"double_integrator"``, ``"cart_pole"``, one of ``register_system``), ``"module:ClassName"``
  (looked for in the current folder first, then on the import path) or a ``safe_rl.systems``
  entry point, e.g. ``gymnasium.make("safe_rl/CLF-v0", system="my_system:MySystem")``.

Every other keyword goes to :func:`safe_rl.make_env`; the defaults, the integrator's among them,
are listed in :class:`safe_rl.envs.gym_adapter.GymCLFEnv`.
"""

from __future__ import annotations

#: the generic id: any system, by ``system=``
GENERIC_ID = "safe_rl/CLF-v0"

#: id -> keyword arguments of :class:`safe_rl.envs.gym_adapter.GymCLFEnv`
GYM_IDS = {"safe_rl/Pendulum-v0": {"system": "pendulum"}, GENERIC_ID: {"system": None}}


def register_gym_envs() -> None:
    """Register every id in :data:`GYM_IDS` (idempotent; nothing happens without gymnasium)."""
    try:
        import gymnasium as gym
    except ImportError:  # gymnasium is a dependency, but the maths need not break without it
        return
    for env_id, kwargs in GYM_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="safe_rl.envs.gym_adapter:GymCLFEnv", kwargs=dict(kwargs))
