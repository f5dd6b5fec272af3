"""The package's own exceptions, importable without torch (the CLI catches them before any work)."""

from __future__ import annotations


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, foreign, or belongs to another experiment."""


class NonFiniteStateError(RuntimeError):
    """A lane's state, applied parameter or ``L`` became NaN or infinite during training."""
