"""CLF-constrained systems as plain batched maths, and the registry that names them."""

from safe_rl.systems.base import ControlAffineSystem
from safe_rl.systems.pendulum import Pendulum, PendulumParams
from safe_rl.systems.registry import SYSTEMS, make_system, register_system

__all__ = ["SYSTEMS", "ControlAffineSystem", "Pendulum", "PendulumParams", "make_system",
           "register_system"]
