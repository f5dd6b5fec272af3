"""TorchRL and gymnasium environments for CLF-constrained systems."""

from safe_rl.envs.clf_env import CLFEnv
from safe_rl.envs.constrained_env import ConstrainedEnv
from safe_rl.envs.factory import make_env

__all__ = ["CLFEnv", "ConstrainedEnv", "make_env"]
