"""Checkpoints that can be read without running code, written atomically.

A checkpoint is a nested dict of tensors, numbers and strings saved with ``torch.save`` and read
back with ``torch.load(..., weights_only=True)``, so a file from elsewhere cannot execute code.
It is written to a temporary file and renamed, so an interrupted write never leaves a half file
in place of the last good one. It carries a SHA-256 digest of its content (every key, every
tensor's dtype, shape and bytes), checked on load: a damaged or altered file is refused with a
clear message instead of resuming from a silently changed state.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import torch

FORMAT = "safe_rl.checkpoint/3"


from safe_rl.errors import CheckpointError  # noqa: E402  (re-exported here)


def content_digest(payload) -> str:
    """SHA-256 over a nested structure of dicts, lists, tensors, numbers and strings."""
    h = hashlib.sha256()

    def walk(obj) -> None:
        if isinstance(obj, dict):
            h.update(b"{%d" % len(obj))
            for key in sorted(obj, key=str):
                h.update(b"k" + repr(key).encode())
                walk(obj[key])
        elif isinstance(obj, (list, tuple)):
            h.update(b"[%d" % len(obj))
            for item in obj:
                walk(item)
        elif isinstance(obj, torch.Tensor):
            t = obj.detach().cpu()
            h.update(f"t{t.dtype}{tuple(t.shape)}".encode())
            # a fresh dense copy: (a size-1 dimension may keep any stride, which view() refuses)
            flat = torch.empty(t.numel(), dtype=t.dtype).copy_(t.reshape(-1))
            h.update(flat.view(torch.uint8).numpy().tobytes())
        else:
            h.update(b"v" + repr(obj).encode())

    walk(payload)
    return h.hexdigest()


def save_checkpoint(path: str | Path, payload: dict) -> None:
    """Atomically write ``payload`` (tensors, numbers, strings, nested dicts/lists) with its digest."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": FORMAT, "digest": content_digest(payload), "payload": payload}, tmp)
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
        found = data.get("format") if isinstance(data, dict) else None
        if isinstance(found, str) and found.startswith("safe_rl.checkpoint/"):
            raise CheckpointError(f"{path}: written by another version of safe_rl (format {found!r}; this one reads "
                                  f"{FORMAT!r}); start the run afresh")
        raise CheckpointError(f"{path}: not a safe_rl checkpoint (format {found!r})" if isinstance(data, dict)
                              else f"{path}: not a safe_rl checkpoint")
    payload = data.get("payload")
    if not isinstance(payload, dict) or data.get("digest") != content_digest(payload):
        raise CheckpointError(f"{path}: its content does not match its digest (the file was damaged or altered); "
                              "refusing to resume")
    if payload.get("fingerprint") != fingerprint:
        raise CheckpointError(f"{path}: written by a different experiment config; refusing to resume")
    return payload


def check_run_state(data: dict, runs: int, trials: int, max_steps: int, accumulators: tuple[str, ...]) -> None:
    """Refuse a training run's checkpoint whose entries lack the run's keys, shapes and ranges.

    The digest catches damage; this catches a well-formed file that does not describe this run
    (written by other code, or edited and re-digested).
    """
    from safe_rl.training.records import TrialRecords

    missing = {"lanes", "networks", "generator", "trial", "acc", "records", "env_steps", "next_checkpoint"} - set(data)
    if missing:
        raise CheckpointError(f"checkpoint lacks {sorted(missing)}")
    trial = data["trial"]
    if not (isinstance(trial, torch.Tensor) and trial.dtype == torch.int64 and trial.shape == (runs,)):
        raise CheckpointError(f"checkpoint's trial counters are not int64 of shape ({runs},)")
    if bool(((trial < 0) | (trial > trials)).any()):
        raise CheckpointError(f"checkpoint's trial counters leave [0, {trials}]")
    acc = data["acc"]
    if not (isinstance(acc, dict) and set(acc) == set(accumulators)
            and all(isinstance(v, torch.Tensor) and v.shape == (runs,) for v in acc.values())):
        raise CheckpointError(f"checkpoint's running totals are not {list(accumulators)} of shape ({runs},)")
    records = data["records"]
    for key, ref in TrialRecords.empty(runs, trials, max_steps, "cpu").as_dict().items():
        got = records.get(key) if isinstance(records, dict) else None
        if not (isinstance(got, torch.Tensor) and got.shape == ref.shape and got.dtype == ref.dtype):
            raise CheckpointError(f"checkpoint's records.{key} is not {ref.dtype} of shape {tuple(ref.shape)}")
    networks = data["networks"]
    if not (isinstance(networks, dict) and all(isinstance(v, dict) for v in networks.values())):
        raise CheckpointError("checkpoint's networks are not state dicts")
    for name, weights in networks.items():
        if any(isinstance(v, torch.Tensor) and not bool(torch.isfinite(v).all()) for v in weights.values()):
            raise CheckpointError(f"checkpoint's {name} weights are not finite")
    if not (isinstance(data["env_steps"], int) and data["env_steps"] >= 0):
        raise CheckpointError("checkpoint's step count is not a non-negative integer")
