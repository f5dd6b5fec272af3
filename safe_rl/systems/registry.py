"""Names for systems: ``make_system("pendulum")``; a new system adds one ``register_system`` line."""

from __future__ import annotations

from typing import Callable

from safe_rl.systems.base import ControlAffineSystem

SYSTEMS: dict[str, Callable[..., ControlAffineSystem]] = {}


def register_system(name: str, factory: Callable[..., ControlAffineSystem]) -> None:
    """Make ``factory(**kwargs)`` available as ``make_system(name, **kwargs)``."""
    if not name or not isinstance(name, str):
        raise ValueError(f"name must be a non-empty string, got {name!r}")
    SYSTEMS[name] = factory


def make_system(name: str, **kwargs) -> ControlAffineSystem:
    """Build a registered system by name; unknown names list the known ones."""
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}; known systems: {', '.join(sorted(SYSTEMS))}")
    return SYSTEMS[name](**kwargs)


def _register_builtins() -> None:
    from safe_rl.systems.cart_pole import CartPole
    from safe_rl.systems.double_integrator import DoubleIntegrator
    from safe_rl.systems.pendulum import Pendulum

    register_system("pendulum", Pendulum)
    register_system("double_integrator", DoubleIntegrator)
    register_system("cart_pole", CartPole)


_register_builtins()
