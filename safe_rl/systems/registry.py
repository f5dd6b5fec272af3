"""Names for systems: ``make_system("pendulum")``; a new system adds one ``register_system`` line."""

from __future__ import annotations

import re
import sys
from collections.abc import Sequence
from pathlib import Path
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


def resolve_system(name: str, *, folders: Sequence[str | Path] | None = None) -> Callable[..., ControlAffineSystem]:
    """The factory for ``name``, registering it on first use if it is not registered yet.

    ``name`` is a registered name (``"pendulum"``), an ``"package.module:ClassName"`` to import
    (the class is registered under that string), or the name of an entry point in the group
    :data:`ENTRY_POINT_GROUP` of an installed package.

    An import path's module (its first dotted part: a ``module.py`` or a package folder) is
    looked for in ``folders`` first, in order (default: the current folder; a config file's
    names its own folder, then the current one, see :func:`~safe_rl.training.load_experiment`),
    then on ``sys.path``; no ``PYTHONPATH`` is needed for a module beside the config. The folder
    it is found in stays on ``sys.path`` (at the end), so that what the module imports later,
    unpickling its objects, and Ray workers (which take the driver's ``sys.path``) find it too.
    A module imported already is used as it is.

    An import path or entry point must name a concrete subclass of :class:`ControlAffineSystem`;
    anything else (a function, an instance, another class, ``os:system``) is refused *before*
    anything is called, so a config can name a system and nothing else. Trust model: importing
    a module runs its top-level code, as for any plugin; name only modules you would import (a
    config can import a module beside it: run configs you trust as you would their folder's code).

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
        factory = _import_system_class(name, name, _search_folders(folders))
    else:
        from importlib.metadata import entry_points

        found = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == name]
        if not found:
            raise ValueError(f"unknown system {name!r}; known systems: {', '.join(sorted(SYSTEMS))}, an installed "
                             f"package's '{ENTRY_POINT_GROUP}' entry point, or 'package.module:ClassName'")
        factory = _import_system_class(found[0].value, name, ())  # an installed package: its own path
    register_system(name, factory)
    return factory


#: ``package.module:ClassName`` (dotted module, one class name): nothing else is looked up
_IMPORT_PATH = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*:[A-Za-z_][A-Za-z0-9_]*")


def _search_folders(folders: Sequence[str | Path] | None) -> list[str]:
    """The folders to look in before ``sys.path``, absolute, without repeats (default: the current one)."""
    found: list[str] = []
    for folder in ("",) if folders is None else folders:
        try:
            entry = str(Path(folder).resolve())  # "" and "." are the current folder
        except OSError:  # a current folder that was removed: nothing to look in there
            continue
        if entry not in found:
            found.append(entry)
    return found


def _import_module(module_name: str, folders: Sequence[str]):
    """``importlib.import_module(module_name)``, its top-level module looked for in ``folders`` first.

    Only a module file or a regular package counts as found in a folder (not a namespace
    portion, which any subfolder of that name would be); the folder is on the front of
    ``sys.path`` during the import, and stays at its end afterwards.
    """
    import importlib
    import importlib.machinery

    top = module_name.partition(".")[0]
    if top not in sys.modules:
        for folder in folders:
            spec = importlib.machinery.PathFinder.find_spec(top, [folder])
            if spec is None or not spec.has_location:
                continue
            sys.path.insert(0, folder)
            try:
                return importlib.import_module(module_name)
            finally:
                sys.path.remove(folder)  # the first occurrence: the one inserted above
                if folder not in sys.path:
                    sys.path.append(folder)
    return importlib.import_module(module_name)


def _import_system_class(target: str, name: str, folders: Sequence[str] = ()) -> type[ControlAffineSystem]:
    """Import ``module:Class`` and return the class, refusing anything but a concrete system class.

    Only the module's import runs code; the attribute is looked up and checked, never called.
    ``folders`` are looked in for the module before ``sys.path`` (see :func:`resolve_system`).
    """
    import inspect

    if not _IMPORT_PATH.fullmatch(target.strip()):
        raise ValueError(f"system {name!r}: {target!r} is not of the form 'package.module:ClassName'")
    module_name, _, attr = target.strip().partition(":")
    try:
        module = _import_module(module_name, folders)
    except ImportError as err:
        where = ", ".join([*folders, "sys.path"])
        raise ValueError(f"system {name!r}: cannot import module {module_name!r} ({err}; looked in {where})") from None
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
