"""Checks shared by the systems' parameter dataclasses (one error line naming the field).

Every built-in system validates its constants with the validators below, one per kind of value,
so that each kind has one range everywhere:

* :func:`require_positive`: a real number in ``[MIN_MAGNITUDE, MAX_MAGNITUDE]`` (or up to a
  smaller ``most``): masses, lengths, bounds, gains, weights, sizes of the goal;
* :func:`require_nonnegative`: zero, or a real number in ``[MIN_MAGNITUDE, MAX_MAGNITUDE]``
  (friction, gains that may be switched off);
* :func:`require_finite`: zero, or a real number whose magnitude lies in
  ``[MIN_MAGNITUDE, MAX_MAGNITUDE]`` (positions);
* :func:`require_positive_int`: an integer in ``[1, MAX_STEPS]`` (or up to a smaller ``most``).

So every nonzero constant lies within twelve orders of magnitude of 1. The systems combine a
handful of constants in products, squares and quotients (``m·l²``, ``(2·m·g·l)²``, ``1/E₀²``,
...), and within that span none of them comes near float64's limits, whereas a finite ``1e308``
overflows (Python's ``1e308**2`` raises ``OverflowError``) and a product of two ``1e-300``
underflows to a division by zero.

:func:`resolve_params` also checks each field's *type* against the dataclass's annotation
(``bool``: ``True``/``False`` only; ``int``: an integer; ``float``: a real number, not a flag),
so a YAML ``taper: "no"`` is refused instead of being read as true.
"""

from __future__ import annotations

import math
import numbers
import typing
from dataclasses import fields, replace
from typing import TypeVar

P = TypeVar("P")

#: the largest magnitude a real-valued system constant may have (see the module)
MAX_MAGNITUDE = 1e12
#: the smallest a positive one may have
MIN_MAGNITUDE = 1e-12
#: the longest trial in decisions: the records hold every run's parameter at each step of the last trial
MAX_STEPS = 1_000_000
#: the longest decision interval in seconds: one env step integrates this long, and a longer
#: interval of fast dynamics makes a single step run for minutes
MAX_DECISION_INTERVAL = 60.0


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, _numpy_bool()))


def _is_integer(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, _numpy_bool()))


def _numpy_bool() -> type:
    try:
        import numpy as np
    except ImportError:  # pragma: no cover  (numpy is a dependency)
        return bool
    return np.bool_


def _magnitude(params, name: str, most: float, *, zero: bool, negative: bool, what: str) -> None:
    """The one range rule: ``MIN_MAGNITUDE <= |value| <= most``, or ``value == 0`` where ``zero``,
    a negative value only where ``negative``."""
    value = getattr(params, name)
    ok = _is_real(value) and math.isfinite(value) and (
        (zero and value == 0) or ((negative or value > 0) and MIN_MAGNITUDE <= abs(value) <= most))
    if not ok:
        raise ValueError(f"{name} must be {what} within [{MIN_MAGNITUDE:g}, {most:g}], got {value!r}")


def require_positive(params, *names: str, most: float = MAX_MAGNITUDE) -> None:
    """Raise ``ValueError`` naming the first field that is not a finite number > 0 in
    ``[MIN_MAGNITUDE, most]``.

    Examples:
        >>> from safe_rl.systems import PendulumParams
        >>> require_positive(PendulumParams(goal_radius=1e308), "goal_radius")
        Traceback (most recent call last):
        ...
        ValueError: goal_radius must be a finite number > 0 within [1e-12, 1e+12], got 1e+308
    """
    for name in names:
        _magnitude(params, name, most, zero=False, negative=False, what="a finite number > 0")


def require_nonnegative(params, *names: str, most: float = MAX_MAGNITUDE) -> None:
    """Raise ``ValueError`` naming the first field that is neither 0 nor a finite number in
    ``[MIN_MAGNITUDE, most]``."""
    for name in names:
        _magnitude(params, name, most, zero=True, negative=False, what="0 or a finite number")


def require_finite(params, *names: str, most: float = MAX_MAGNITUDE) -> None:
    """Raise ``ValueError`` naming the first field that is neither 0 nor a finite number whose
    magnitude lies in ``[MIN_MAGNITUDE, most]``."""
    for name in names:
        _magnitude(params, name, most, zero=True, negative=True, what="0 or a finite number of magnitude")


def require_positive_int(params, *names: str, most: int = MAX_STEPS) -> None:
    """Raise ``ValueError`` naming the first field that is not an integer in ``[1, most]``."""
    for name in names:
        value = getattr(params, name)
        if not (_is_integer(value) and 1 <= value <= most):
            raise ValueError(f"{name} must be an integer within [1, {most}], got {value!r}")


def check_field_types(params) -> None:
    """Raise ``ValueError`` naming the first field whose value is not of its annotated type.

    ``bool`` fields take ``True``/``False`` only, ``int`` fields an integer (not a flag, not
    ``2.0``), ``float`` fields a real number (not a flag); fields of other annotations are left
    to the dataclass's ``validate``.

    Examples:
        >>> from safe_rl.systems import PendulumParams
        >>> check_field_types(PendulumParams(taper="no"))
        Traceback (most recent call last):
        ...
        ValueError: taper must be true or false, got 'no'
    """
    hints = typing.get_type_hints(type(params))
    for f in fields(params):
        kind, value = hints.get(f.name), getattr(params, f.name)
        if kind is bool and not isinstance(value, (bool, _numpy_bool())):
            raise ValueError(f"{f.name} must be true or false, got {value!r}")
        if kind is int and not _is_integer(value):
            raise ValueError(f"{f.name} must be an integer, got {value!r}")
        if kind is float and not _is_real(value):
            raise ValueError(f"{f.name} must be a number, got {value!r}")


def _normalised(params: P) -> P:
    """``params`` with every ``float`` field a Python float, every ``int`` one a Python int and
    every ``bool`` one a Python bool (a numpy scalar or an integer for a float is accepted above)."""
    hints = typing.get_type_hints(type(params))
    cast = {float: float, int: int, bool: bool}
    changes = {f.name: cast[hints[f.name]](getattr(params, f.name)) for f in fields(params)
               if hints.get(f.name) in cast and type(getattr(params, f.name)) is not hints[f.name]}
    return replace(params, **changes) if changes else params


def resolve_params(params: P | None, default: type[P], overrides: dict) -> P:
    """``params`` (or the defaults) with keyword ``overrides`` applied, type-checked, then validated.

    Examples:
        >>> from safe_rl.systems import PendulumParams
        >>> resolve_params(None, PendulumParams, {"mass": 2}).mass  # an integer is a number
        2.0
        >>> resolve_params(None, PendulumParams, {"taper": "no"})
        Traceback (most recent call last):
        ...
        ValueError: taper must be true or false, got 'no'
    """
    params = params or default()
    if overrides:
        known = [f.name for f in fields(default)]
        unknown = sorted(set(overrides) - set(known))
        if unknown:
            raise ValueError(f"unknown parameter {unknown[0]!r} of {default.__name__} (known: {', '.join(known)})")
        params = replace(params, **overrides)
    check_field_types(params)
    params = _normalised(params)
    params.validate()
    return params
