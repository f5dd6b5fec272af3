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


#: installed packages offer systems under this entry-point group: ``name = "package.module:Class"``
ENTRY_POINT_GROUP = "safe_rl.systems"


def resolve_system(name: str) -> Callable[..., ControlAffineSystem]:
    """The factory for ``name``, registering it on first use if it is not registered yet.

    ``name`` is a registered name (``"pendulum"``), an ``"package.module:ClassName"`` to import
    (the module must be importable; the class is registered under that string), or the name of
    an entry point in the group :data:`ENTRY_POINT_GROUP` of an installed package.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"a system name must be a non-empty string, got {name!r}")
    if name in SYSTEMS:
        return SYSTEMS[name]
    if ":" in name:
        factory = _import_factory(name, name)
    else:
        from importlib.metadata import entry_points

        found = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
        if not found:
            raise ValueError(f"unknown system {name!r}; known systems: {', '.join(sorted(SYSTEMS))}, an installed "
                             f"package's '{ENTRY_POINT_GROUP}' entry point, or 'package.module:ClassName'")
        factory = _import_factory(found[0].value, name)
    register_system(name, factory)
    return factory


def _import_factory(target: str, name: str) -> Callable[..., ControlAffineSystem]:
    import importlib

    module_name, _, attr = target.partition(":")
    try:
        obj = getattr(importlib.import_module(module_name), attr)
    except ImportError as err:
        raise ValueError(f"system {name!r}: cannot import module {module_name!r} ({err})") from None
    except AttributeError:
        raise ValueError(f"system {name!r}: module {module_name!r} has no {attr!r}") from None
    if not (isinstance(obj, type) and issubclass(obj, ControlAffineSystem)) and not callable(obj):
        raise ValueError(f"system {name!r}: {target} is not a ControlAffineSystem class or factory")
    if isinstance(obj, type) and not issubclass(obj, ControlAffineSystem):
        raise ValueError(f"system {name!r}: {target} is not a subclass of ControlAffineSystem")
    return obj


def make_system(name: str, **kwargs) -> ControlAffineSystem:
    """Build a system by name (see :func:`resolve_system`); unknown names list the known ones."""
    return resolve_system(name)(**kwargs)


def _register_builtins() -> None:
    from safe_rl.systems.cart_pole import CartPole
    from safe_rl.systems.double_integrator import DoubleIntegrator
    from safe_rl.systems.pendulum import Pendulum

    register_system("pendulum", Pendulum)
    register_system("double_integrator", DoubleIntegrator)
    register_system("cart_pole", CartPole)


_register_builtins()
