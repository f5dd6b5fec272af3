"""``safe-rl reproduce``: every experiment of a suite, then the table and the figures."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from safe_rl.execution.faults import NODE_WAIT_SECONDS
from safe_rl.execution.ray_session import check_workers
from safe_rl.execution.runner import load_records, quick_configs, run_suite
from safe_rl.execution.storage import Storage
from safe_rl.reproduction.report import table_rows, write_figures, write_table
from safe_rl.systems.registry import make_system
from safe_rl.training.config import load_suite

log = logging.getLogger(__name__)

#: what the reference rows cost beside Table 1's training, as a fraction of it: the
#: ``reference_rows_seconds`` of ``timings.json`` over the sum of its groups' seconds, from
#: ``bash scripts/main.sh`` with empty caches (the schedule counts this work, which shares the cores)
REFERENCE_ROWS_SHARE = 0.16


def reproduce(suite_path: str | Path, out_dir: str | Path | Storage, *, quick: bool = False, resume: bool = False,
              workers: int | None = None, progress: bool = True, device: str = "cpu",
              address: str | None = None, node_wait: float = NODE_WAIT_SECONDS) -> dict:
    """Run the suite on Ray and write ``table1.csv``, ``table1.md``, ``fig2-4.png`` and ``timings.json``
    (whose content it returns).

    Local Ray with ``workers`` cores (default: all) unless ``address`` names a running cluster.
    ``out_dir`` is a folder, a storage URI or a :class:`~safe_rl.execution.storage.Storage`.

    A few seconds with ``quick``:

    Examples:
        >>> from safe_rl.reproduction import reproduce
        >>> summary = reproduce("configs/table1.yaml", "/tmp/quick", quick=True, progress=False)  # doctest: +SKIP
    """
    check_workers(workers)  # before anything is read or written (0 must not mean every core)
    suite, configs = load_suite(suite_path)
    if quick:
        configs = quick_configs(configs)
    storage = Storage.of(out_dir)
    storage.pull()
    out_dir = storage.local
    earlier = _earlier_train_seconds(out_dir) if resume else 0.0
    start = time.perf_counter()
    # the constant-w rows and the bounds (they do not depend on training): computed while the
    # experiments train, in two jobs the engine places on cores as they free (or after the suite,
    # if there was nothing to train)
    reference = ReferenceRows(suite, configs, quick)
    timings = run_suite(configs, storage, resume=resume, workers=workers, progress=progress, device=device,
                        address=address, alongside=reference.jobs(), alongside_share=REFERENCE_ROWS_SHARE,
                        node_wait=node_wait)
    train_seconds = time.perf_counter() - start
    baselines, bounds = reference.baselines, reference.bounds()
    records = load_records(out_dir, configs)
    rows = table_rows(configs, records)
    unit = make_system(configs[0].system, **configs[0].system_params).param_unit
    write_table(rows, baselines, out_dir, bounds)
    write_figures(configs, records, out_dir, unit)
    # a resumed suite reports the training time of all its sessions, not only of the last one
    summary = {"train_seconds": earlier + train_seconds, "train_seconds_this_call": train_seconds,
               "total_seconds": time.perf_counter() - start, "reference_rows_seconds": reference.seconds,
               "experiments": timings, "rows": rows, "baselines": baselines, "bounds": bounds}
    (out_dir / "timings.json").write_text(json.dumps(summary, indent=2, default=str))
    storage.push_all()
    return summary


class ReferenceRows:
    """The constant-controller rows and the price-of-safety rows of the suite's system, as jobs.

    :meth:`jobs` are two callables to run in order: the extremal scan (with the best constant
    parameter it starts from), then everything else (its cross-checks, the safe family's
    rollout, the constant-controller rows). Between them a core can go to a group waiting to
    train. ``quick`` leaves out the time-optimal rows (a minute of work the first time) and uses
    a cheaper rollout: figures for a smoke run, not for citing.
    """

    def __init__(self, suite, configs, quick: bool = False) -> None:
        from safe_rl.price_of_safety import PriceOfSafety

        self.suite, self.system, self.params = suite, configs[0].system, configs[0].system_params
        cheap = {"time_optimal": False, "family_values": 5} if quick else {}
        self.table = PriceOfSafety(self.system, **cheap, **self.params)
        self.baselines: list[tuple[str, float]] = []
        self.seconds = 0.0  # the jobs' time, summed

    def jobs(self) -> list:
        """``[extremal scan, the rest]``: each a callable (run them in this order)."""
        def first() -> None:
            self._timed(self.table.best_constant, self.table.extremal_scan)

        def rest() -> None:
            self._timed(self.table.cross_checks, self.table.safe_family, self._constant_rows)

        return [first, rest]

    def bounds(self) -> list[tuple[str, float]]:
        """The price-of-safety rows as ``(label (kind), end-time)``, once the jobs have run."""
        return [(f"{b.label} ({b.kind})", b.end_time) for b in self.table.rows if b.key != "best_constant"]

    def _constant_rows(self) -> None:
        from safe_rl.evaluation import rollout_constant

        unit = make_system(self.system, **self.params).param_unit
        self.baselines = [(f"constant w = {frac:g}·u_max", rollout_constant(self.system, frac * unit).end_time)
                          for frac in self.suite.baselines]

    def _timed(self, *parts) -> None:
        t0 = time.perf_counter()
        for part in parts:
            part()
        self.seconds += time.perf_counter() - t0


def _earlier_train_seconds(out_dir: Path) -> float:
    """Training seconds recorded by the earlier sessions of a resumed suite (0 if none or unreadable)."""
    path = out_dir / "timings.json"
    if not path.is_file():
        return 0.0
    try:
        seconds = float(json.loads(path.read_text())["train_seconds"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        log.warning("ignoring unreadable %s (%s)", path, err)
        return 0.0
    return seconds if seconds >= 0 else 0.0
