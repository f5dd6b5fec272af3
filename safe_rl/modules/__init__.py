"""Function approximators and exploration modules."""

from safe_rl.modules.exploration import EpsilonGreedy, GaussianNoise, LaneGenerators, RandomStream
from safe_rl.modules.rbf import RBFNetwork

__all__ = ["EpsilonGreedy", "GaussianNoise", "LaneGenerators", "RBFNetwork", "RandomStream"]
