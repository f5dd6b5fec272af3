"""Per-trial records of a training run: one row per lane (run), one column per trial."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from safe_rl.files import write_atomically

#: the most a records file may unpack to (1000 trials × 20 runs is about 1 MB)
MAX_RECORDS_BYTES = 1 << 30
FLOAT_FIELDS = ("end_time", "ret", "mean_w")
INT_FIELDS = ("steps", "violations", "corrections")
BOOL_FIELDS = ("truncated",)


@dataclass
class TrialRecords:
    """``(runs, trials)`` tensors; ``end_time`` is NaN where the trial was truncated.

    ``last_trial_w`` holds the applied ``w`` of every decision of each run's last trial
    (``(runs, max_steps)``, NaN-padded), for Figure 4.
    """

    end_time: torch.Tensor
    ret: torch.Tensor
    mean_w: torch.Tensor
    steps: torch.Tensor
    violations: torch.Tensor
    corrections: torch.Tensor
    truncated: torch.Tensor
    last_trial_w: torch.Tensor

    @classmethod
    def empty(cls, runs: int, trials: int, max_steps: int, device) -> TrialRecords:
        """All-NaN / zero records."""
        f = lambda: torch.full((runs, trials), float("nan"), dtype=torch.float64, device=device)  # noqa: E731
        i = lambda: torch.zeros(runs, trials, dtype=torch.int64, device=device)  # noqa: E731
        return cls(end_time=f(), ret=f(), mean_w=f(), steps=i(), violations=i(), corrections=i(),
                   truncated=torch.zeros(runs, trials, dtype=torch.bool, device=device),
                   last_trial_w=torch.full((runs, max_steps), float("nan"), dtype=torch.float64, device=device))

    def write_rows(self, rows: torch.Tensor, columns: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Write the trials of stacked per-lane rows; return ``(lanes, rows)`` of those written.

        ``rows``: steps' ``(runs, len(columns))`` blocks one after the other; ``columns`` name
        them and include ``ended`` (> 0 where the lane's trial ended in that step), ``trial`` (its
        index) and every per-trial field (:data:`FLOAT_FIELDS`, :data:`INT_FIELDS`,
        :data:`BOOL_FIELDS`, as float64: counts are exact).
        """
        runs = self.end_time.shape[0]
        lane = torch.arange(runs, device=rows.device).repeat(rows.shape[0] // runs)
        ended = rows[:, columns.index("ended")] > 0
        rows, lane = rows[ended], lane[ended]
        col = rows[:, columns.index("trial")].long()
        for name in (*FLOAT_FIELDS, *INT_FIELDS, *BOOL_FIELDS):
            field = getattr(self, name)
            field[lane, col] = rows[:, columns.index(name)].to(field.dtype)
        return lane, rows

    def lanes(self, index: slice) -> TrialRecords:
        """The records of some runs (rows), e.g. one experiment's block of a shared env."""
        return TrialRecords(**{k: v[index].clone() for k, v in self.as_dict().items()})

    def as_dict(self) -> dict[str, torch.Tensor]:
        """Field name → tensor."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: dict[str, torch.Tensor]) -> TrialRecords:
        """Inverse of :meth:`as_dict`."""
        return cls(**{f.name: data[f.name] for f in fields(cls)})

    def check_consistent(self, trials_done: torch.Tensor, *, max_steps: int, dt: float, param_low: float,
                         param_high: float, current_steps: torch.Tensor | None = None) -> None:
        """Raise ``ValueError`` naming the first field whose values a training run cannot have written.

        A run that finished ``trials_done[i]`` trials holds a record in each of its first
        ``trials_done[i]`` columns and nothing (NaN, 0, ``False``) after them. A record is one
        trial of the env: 1 to ``max_steps`` decisions of reward −1 each (so ``ret = −steps``),
        at most one violation and one correction per decision, a mean ``w`` inside
        ``[param_low, param_high]``, and either the goal's entry time inside the last decision
        interval or a truncation at exactly ``max_steps`` decisions (``end_time`` NaN).
        ``last_trial_w`` holds the applied ``w`` of each decision of a run's last trial: the
        finished one's ``steps``, or ``current_steps[i]`` of the one in progress (``None``: no
        trial in progress), and NaN after them.

        Examples:
            >>> import torch
            >>> rec = TrialRecords.empty(1, 2, 4, "cpu")
            >>> rec.check_consistent(torch.tensor([0]), max_steps=4, dt=0.25, param_low=0.0, param_high=1.0)
            >>> rec.check_consistent(torch.tensor([1]), max_steps=4, dt=0.25, param_low=0.0, param_high=1.0)
            Traceback (most recent call last):
            ...
            ValueError: records.steps: run 0, trial 1: 0 decisions, expected 1 to 4
        """
        runs, trials = self.end_time.shape
        device = self.end_time.device
        done = torch.arange(trials, device=device) < trials_done.to(device).reshape(runs, 1)  # the filled columns
        steps = self.steps.to(torch.float64)
        # rounding of sums of decision intervals and of applied parameters: far below one interval or w
        t_tol = 1e-9 * max_steps * dt
        w_tol = 1e-9 * max(1.0, abs(param_low), abs(param_high))

        def refuse(name: str, bad: torch.Tensor, what) -> None:
            if bool(bad.any()):
                i, j = (int(v) for v in bad.nonzero()[0])
                raise ValueError(f"records.{name}: run {i}, trial {j + 1}: {what(i, j)}")

        refuse("steps", done & ((self.steps < 1) | (self.steps > max_steps)),
               lambda i, j: f"{int(self.steps[i, j])} decisions, expected 1 to {max_steps}")
        refuse("ret", done & (self.ret != -steps),  # (NaN too) every decision is rewarded -1
               lambda i, j: f"return {self.ret[i, j].item()!r} after {int(self.steps[i, j])} decisions of reward -1")
        for name in ("violations", "corrections"):
            count = getattr(self, name)
            refuse(name, done & ((count < 0) | (count > self.steps)),
                   lambda i, j, c=count: f"{int(c[i, j])}, expected 0 to the trial's {int(self.steps[i, j])} decisions")
        refuse("mean_w", done & ~((self.mean_w >= param_low - w_tol) & (self.mean_w <= param_high + w_tol)),
               lambda i, j: f"{self.mean_w[i, j].item()!r} outside the family's range [{param_low:g}, {param_high:g}]")
        nan_end = torch.isnan(self.end_time)
        refuse("truncated", done & (self.truncated != nan_end),
               lambda i, j: f"{bool(self.truncated[i, j])} with end_time {self.end_time[i, j].item()!r}")
        refuse("truncated", done & self.truncated & (self.steps != max_steps),
               lambda i, j: f"truncated after {int(self.steps[i, j])} decisions, not at the limit of {max_steps}")
        hit = done & ~self.truncated
        inside = (self.end_time > (steps - 1) * dt - t_tol) & (self.end_time <= steps * dt + t_tol)
        refuse("end_time", hit & ~inside,
               lambda i, j: f"{self.end_time[i, j].item()!r} s, not inside its last decision interval "
                            f"({(int(self.steps[i, j]) - 1) * dt:g}, {int(self.steps[i, j]) * dt:g}] s")
        empty = ~done
        for name in (*FLOAT_FIELDS, *INT_FIELDS, *BOOL_FIELDS):
            field = getattr(self, name)
            unset = torch.isnan(field) if name in FLOAT_FIELDS else field == 0
            refuse(name, empty & ~unset, lambda i, j, n=name: f"{getattr(self, n)[i, j].item()!r} in a trial not yet "
                                                              f"finished (trial counter {int(trials_done[i])})")
        # last_trial_w: the decisions of the last trial so far
        counter = trials_done.to(device).reshape(runs)
        filled = torch.zeros(runs, dtype=torch.int64, device=device)
        filled = torch.where(counter >= trials, self.steps[:, -1], filled)
        if current_steps is not None:
            filled = torch.where(counter == trials - 1, current_steps.to(device).reshape(runs).long(), filled)
        w = self.last_trial_w
        cols = torch.arange(w.shape[1], device=device) < filled.unsqueeze(-1)
        in_range = (w >= param_low - w_tol) & (w <= param_high + w_tol)
        bad = (cols & ~in_range) | (~cols & ~torch.isnan(w))
        if bool(bad.any()):
            i, j = (int(v) for v in bad.nonzero()[0])
            raise ValueError(f"records.last_trial_w: run {i}, decision {j + 1}: {w[i, j].item()!r}; the run's last "
                             f"trial has {int(filled[i])} decisions so far, each a w in "
                             f"[{param_low:g}, {param_high:g}]")

    def save_npz(self, path: str | Path) -> None:
        """Write every field as a numpy array, atomically (:func:`safe_rl.files.write_atomically`:
        a reader sees the old file or the new one); :meth:`load_npz` reads it."""
        arrays = {k: v.cpu().numpy() for k, v in self.as_dict().items()}
        write_atomically(path, lambda fh: np.savez(fh, **arrays))

    @classmethod
    def load_npz(cls, path: str | Path) -> TrialRecords:
        """Read a file written by :meth:`save_npz` (no pickles).

        Raises ``ValueError`` naming the problem for anything else: not an npz archive, a field
        missing or of the wrong kind or shape, or more than :data:`MAX_RECORDS_BYTES` unpacked.
        """
        arrays = read_npz_arrays(path, [f.name for f in fields(cls)])
        _check_schema(arrays)
        return cls(**{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()})

    def summary(self) -> dict[str, float]:
        """Last-trial statistics over the runs, and totals over all trials."""
        last = self.end_time[:, -1]
        ok = last[~torch.isnan(last)]
        stat = (lambda fn: float(fn(ok)) if ok.numel() else float("nan"))
        return {
            "runs": int(self.end_time.shape[0]),
            "mean": stat(torch.mean), "std": stat(lambda t: t.std(unbiased=False)), "min": stat(torch.min),
            "max": stat(torch.max), "truncated_last": int(torch.isnan(last).sum()),
            "truncated_all": int(self.truncated.sum()), "violations": int(self.violations.sum()),
            "corrections": int(self.corrections.sum()), "steps": int(self.steps.sum()),
        }


def read_npz_arrays(source, names: list[str]) -> dict[str, np.ndarray]:
    """The arrays ``names`` of the npz archive ``source`` (a path or an open binary file), no pickles.

    The archive's unpacked size is checked against :data:`MAX_RECORDS_BYTES` before any array is
    read (a small file may unpack to gigabytes). Raises ``ValueError`` naming the problem: not an
    npz archive, a name missing, too large unpacked.
    """
    import zipfile

    try:
        data = np.load(source, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError("a single array, not an npz archive of fields")
        with data:
            unpacked = sum(info.file_size for info in data.zip.infolist())
            if unpacked > MAX_RECORDS_BYTES:
                raise ValueError(f"unpacks to {unpacked:,} bytes, more than the {MAX_RECORDS_BYTES:,} allowed")
            missing = [name for name in names if name not in data.files]
            if missing:
                raise ValueError(f"missing {missing}")
            return {name: data[name] for name in names}
    except (zipfile.BadZipFile, EOFError) as err:
        raise ValueError(f"not an npz archive ({err})") from None


def _check_schema(arrays: dict[str, np.ndarray]) -> None:
    """Every per-trial field ``(runs, trials)`` of its kind; ``last_trial_w`` ``(runs, steps)`` float."""
    shape = arrays["end_time"].shape
    if len(shape) != 2 or shape[0] < 1 or shape[1] < 1:
        raise ValueError(f"end_time has shape {shape}, expected (runs, trials) with at least one of each")
    kinds = {**{k: "f" for k in FLOAT_FIELDS}, **{k: "iu" for k in INT_FIELDS}, **{k: "b" for k in BOOL_FIELDS}}
    for key, kind in kinds.items():
        a = arrays[key]
        if a.shape != shape or a.dtype.kind not in kind:
            raise ValueError(f"{key} is {a.dtype} of shape {a.shape}, expected {shape} like end_time "
                             f"({'float' if kind == 'f' else 'integer' if kind == 'iu' else 'bool'})")
    w = arrays["last_trial_w"]
    if w.ndim != 2 or w.shape[0] != shape[0] or w.dtype.kind != "f":
        raise ValueError(f"last_trial_w is {w.dtype} of shape {w.shape}, expected float ({shape[0]}, steps)")
