"""Checkpoints that can be read without running code, written atomically.

A checkpoint is a nested dict of tensors, numbers and strings saved with ``torch.save`` and read
back with ``torch.load(..., weights_only=True)``, so a file from elsewhere cannot execute code.
It is written to a temporary file and renamed, so an interrupted write never leaves a half file
in place of the last good one.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

FORMAT = "safe_rl.checkpoint/1"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, foreign, or belongs to another experiment."""


def save_checkpoint(path: str | Path, payload: dict) -> None:
    """Atomically write ``payload`` (tensors, numbers, strings, nested dicts/lists)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": FORMAT, **payload}, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, fingerprint: str) -> dict:
    """Read a checkpoint safely and check that it belongs to the experiment ``fingerprint``."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint to resume from")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # corrupt, truncated, or carrying code objects
        raise CheckpointError(f"{path}: not a readable safe_rl checkpoint ({type(err).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a safe_rl checkpoint (format {data.get('format')!r})"
                              if isinstance(data, dict) else f"{path}: not a safe_rl checkpoint")
    if data.get("fingerprint") != fingerprint:
        raise CheckpointError(f"{path}: written by a different experiment config; refusing to resume")
    return data
