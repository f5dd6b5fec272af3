"""Run the experiments of a suite on Ray (:mod:`safe_rl.execution.engine`) and keep their records."""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Callable, Sequence

from safe_rl.execution.engine import MemberResult, run_groups
from safe_rl.execution.faults import NODE_WAIT_SECONDS
from safe_rl.execution.ray_session import connect
from safe_rl.execution.schedule import plan, start_order
from safe_rl.execution.storage import Storage
from safe_rl.training.config import ExperimentConfig
from safe_rl.training.lane_groups import group_name
from safe_rl.training.records import TrialRecords

log = logging.getLogger(__name__)


def experiment_paths(out_dir: Path, name: str) -> tuple[Path, Path]:
    """``(records.npz, checkpoint.pt)`` of one experiment under ``out_dir``.

    The run's folder must lie inside ``out_dir`` (config names are checked to be plain folder
    names; this refuses anything that would still resolve elsewhere, e.g. through a link).
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out {out_dir} is a file, not a folder")
    folder = out_dir / name
    root = out_dir.resolve()
    if folder.resolve() != root and root not in folder.resolve().parents:
        raise ValueError(f"the run folder of {name!r} would lie outside --out {out_dir}")
    return folder / "records.npz", folder / "checkpoint.pt"


def write_records(storage: Storage, results: list[MemberResult]) -> None:
    """Each experiment's ``records.npz`` (:meth:`~safe_rl.training.records.TrialRecords.save_npz`:
    written whole), pushed to ``storage`` at once."""
    for r in results:
        path, _ = experiment_paths(storage.local, r.config.name)
        path.parent.mkdir(parents=True, exist_ok=True)
        r.records.save_npz(path)
        storage.push(path)


def timing(r: MemberResult) -> dict:
    """The per-experiment line of ``timings.json``."""
    return {"name": r.config.name, "seconds": r.seconds, "env_steps": r.env_steps, "lane_steps": r.lane_steps,
            "trained_with": r.trained_with, "node": r.node, "attempt": r.attempt, "resumed_from": r.resumed_from}


def train_planned(configs: list[ExperimentConfig], storage: Storage, *, workers: int | None, resume: bool,
                  device: str, progress: bool, address: str | None, share_lanes: bool = True,
                  on_result: Callable[[list[MemberResult]], None] | None = None,
                  alongside: Sequence[Callable[[], object]] = (), alongside_share: float = 0.0,
                  node_wait: float = NODE_WAIT_SECONDS) -> list[MemberResult]:
    """Group ``configs`` by :func:`~safe_rl.execution.schedule.plan` for ``workers`` cores
    and train the groups as Ray tasks, in :func:`~safe_rl.execution.schedule.start_order` (longest
    first, a step layout seen before behind the new ones), each checkpointing in ``storage``."""
    schedule = plan(configs, workers or len(configs), share_lanes=share_lanes,
                    alongside=alongside_share if alongside and not address else 0.0)
    groups = start_order([g for w in schedule for g in w])
    log.info("groups: %s", ", ".join(group_name(g) for g in groups))
    checkpoints = [experiment_paths(storage.local, group_name(g))[1] for g in groups]
    return run_groups(groups, checkpoints, resume=resume, device=device, progress=progress, address=address,
                      cpus=None if address else workers, on_result=on_result, alongside=alongside,
                      node_wait=node_wait, storage=storage)


def run_suite(configs: list[ExperimentConfig], out: str | Path | Storage, *, resume: bool = False,
              workers: int | None = None, device: str = "cpu", progress: bool = True,
              share_lanes: bool = True, address: str | None = None,
              alongside: Sequence[Callable[[], object]] = (), alongside_share: float = 0.0,
              node_wait: float = NODE_WAIT_SECONDS) -> list[dict]:
    """Run every experiment as Ray tasks (one core each); write records; return timings.

    ``out`` is a folder or a storage URI (:class:`~safe_rl.execution.storage.Storage`).

    The schedule (:func:`safe_rl.execution.schedule.plan`) chooses which experiments train
    as blocks of lanes of one env (:func:`~safe_rl.training.train_lanes`: the same records as
    alone), for the smallest predicted wall time on ``workers`` cores (default: this machine's,
    or the cluster's at ``address``); the groups go to Ray in
    :func:`~safe_rl.execution.schedule.start_order`.
    ``share_lanes=False`` runs every experiment in its own env. ``alongside`` are jobs called
    once each in this process while the experiments train (see :func:`~safe_rl.execution.engine.run_groups`);
    ``alongside_share`` is their cost as a fraction of the training's, which the schedule counts.
    """
    storage = Storage.of(out)
    if address is None:
        workers = workers or max(1, os.cpu_count() or 1)
    connect(address, workers)  # a bad --address fails before anything is written
    storage.local.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    results = train_planned(configs, storage, workers=workers, resume=resume, device=device, progress=progress,
                            address=address, share_lanes=share_lanes,
                            on_result=lambda rs: write_records(storage, rs), alongside=alongside,
                            alongside_share=alongside_share, node_wait=node_wait)
    names = [c.name for c in configs]
    timings = sorted((timing(r) for r in results), key=lambda t: names.index(t["name"]))
    log.info("suite finished in %.1f s", time.perf_counter() - start)
    return timings


def load_records(out_dir: str | Path, configs: list[ExperimentConfig]) -> dict[str, TrialRecords]:
    """The records of every experiment of a finished suite."""
    return {c.name: TrialRecords.load_npz(experiment_paths(Path(out_dir), c.name)[0]) for c in configs}


def quick_configs(configs: list[ExperimentConfig], runs: int = 2, trials: int = 5) -> list[ExperimentConfig]:
    """The ``--quick`` variant of each experiment."""
    return [c.quick(runs, trials) for c in configs]
