"""CACLA and SARSA as TorchRL loss modules."""

from safe_rl.objectives.cacla import CACLALoss
from safe_rl.objectives.sarsa import SARSALoss

__all__ = ["CACLALoss", "SARSALoss"]
