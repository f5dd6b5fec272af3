"""Branches over lanes that a compiled graph traces unconditionally."""

from __future__ import annotations

import torch


def any_lane(mask: torch.Tensor) -> bool:
    """Whether any lane is set; always ``True`` while compiling (the branch is then traced
    unconditionally, which changes no lane: the guarded code is a ``where`` on ``mask``)."""
    return torch.compiler.is_compiling() or bool(mask.any())
