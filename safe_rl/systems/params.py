"""Checks shared by the systems' parameter dataclasses (one error line naming the field)."""

from __future__ import annotations

import math
from dataclasses import fields, replace
from typing import TypeVar

P = TypeVar("P")


def require_positive(params, *names: str) -> None:
    """Raise ``ValueError`` naming the first field that is not a finite number > 0."""
    for name in names:
        value = getattr(params, name)
        if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


def require_positive_int(params, name: str) -> None:
    """Raise ``ValueError`` unless the field is a positive integer."""
    value = getattr(params, name)
    if isinstance(value, bool) or int(value) != value or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


def resolve_params(params: P | None, default: type[P], overrides: dict) -> P:
    """``params`` (or the defaults) with keyword ``overrides`` applied, then validated."""
    params = params or default()
    if overrides:
        known = [f.name for f in fields(default)]
        unknown = sorted(set(overrides) - set(known))
        if unknown:
            raise ValueError(f"unknown parameter {unknown[0]!r} of {default.__name__} (known: {', '.join(known)})")
        params = replace(params, **overrides)
    params.validate()
    return params
