"""CLF-constrained systems as plain batched maths, and the registry that names them."""

from safe_rl.systems.base import ControlAffineSystem
from safe_rl.systems.cart_pole import CartPole, CartPoleParams
from safe_rl.systems.double_integrator import DoubleIntegrator, DoubleIntegratorParams, minimum_time_to_origin
from safe_rl.systems.pendulum import Pendulum, PendulumParams
from safe_rl.systems.registry import SYSTEMS, make_system, register_system, resolve_system
from safe_rl.systems.torque_filter import CLFFilteredTorque, RawTorque

__all__ = ["SYSTEMS", "CartPole", "CartPoleParams", "CLFFilteredTorque", "ControlAffineSystem", "DoubleIntegrator", "DoubleIntegratorParams", "Pendulum",
           "PendulumParams", "RawTorque", "make_system", "minimum_time_to_origin", "register_system", "resolve_system"]
