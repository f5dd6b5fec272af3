"""Names for systems: ``make_system("pendulum")``; a new system adds one ``register_system`` line."""

from __future__ import annotations

import re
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

    An import path or entry point must name a concrete subclass of :class:`ControlAffineSystem`;
    anything else (a function, an instance, another class, ``os:system``) is refused *before*
    anything is called, so a config can name a system and nothing else. Trust model: importing
    a module runs its top-level code, as for any plugin; name only modules you would import.

    Examples:
        >>> resolve_system("pendulum").__name__
        'Pendulum'
        >>> resolve_system("os:system")
        Traceback (most recent call last):
        ...
        ValueError: system 'os:system': os:system is a builtin_function_or_method object, not a ControlAffineSystem subclass
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"a system name must be a non-empty string, got {name!r}")
    if name in SYSTEMS:
        return SYSTEMS[name]
    if ":" in name:
        factory = _import_system_class(name, name)
    else:
        from importlib.metadata import entry_points

        found = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
        if not found:
            raise ValueError(f"unknown system {name!r}; known systems: {', '.join(sorted(SYSTEMS))}, an installed "
                             f"package's '{ENTRY_POINT_GROUP}' entry point, or 'package.module:ClassName'")
        factory = _import_system_class(found[0].value, name)
    register_system(name, factory)
    return factory


#: ``package.module:ClassName`` (dotted module, one class name): nothing else is looked up
_IMPORT_PATH = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*:[A-Za-z_][A-Za-z0-9_]*")


def _import_system_class(target: str, name: str) -> type[ControlAffineSystem]:
    """Import ``module:Class`` and return the class, refusing anything but a concrete system class.

    Only the module's import runs code; the attribute is looked up and checked, never called.
    """
    import importlib
    import inspect

    if not _IMPORT_PATH.fullmatch(target.strip()):
        raise ValueError(f"system {name!r}: {target!r} is not of the form 'package.module:ClassName'")
    module_name, _, attr = target.strip().partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"system {name!r}: cannot import module {module_name!r} ({err})") from None
    obj = inspect.getattr_static(module, attr, None)  # no module __getattr__, no descriptors run
    if obj is None:
        raise ValueError(f"system {name!r}: module {module_name!r} has no {attr!r}")
    if not (isinstance(obj, type) and ControlAffineSystem in obj.__mro__):  # a real subclass, not a registered one
        kind = f"the class {obj.__name__}" if isinstance(obj, type) else f"a {type(obj).__name__} object"
        raise ValueError(f"system {name!r}: {target} is {kind}, not a ControlAffineSystem subclass")
    if inspect.isabstract(obj):
        missing = ", ".join(sorted(obj.__abstractmethods__))
        raise ValueError(f"system {name!r}: {target} is abstract (it does not implement {missing})")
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
