"""safe_rl: safe reinforcement learning with control Lyapunov functions, on TorchRL.

Example:
    >>> import safe_rl
    >>> env = safe_rl.make_env("pendulum", num_envs=4)
    >>> td = env.rollout(3)
    >>> bool(td["next", "lyapunov_violation"].any())
    False
"""

from safe_rl.envs import CLFEnv, make_env
from safe_rl.envs.gym_adapter import register_gym_envs
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems import (SYSTEMS, CartPole, ControlAffineSystem, DoubleIntegrator, Pendulum, make_system,
                             register_system)
from safe_rl.transforms import CLFSafetyFilter, DiscreteParameter, LyapunovConstraint

__version__ = "0.1.0"

register_gym_envs()

__all__ = ["SYSTEMS", "CLFEnv", "CLFSafetyFilter", "CartPole", "ControlAffineSystem", "DiscreteParameter",
           "DoubleIntegrator", "IntegratorConfig", "LyapunovConstraint", "Pendulum", "make_env", "make_system",
           "register_system"]
