"""Run the experiments of a suite (two worker processes by default) and keep their records."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import threading
import time
from pathlib import Path
from typing import Callable

from safe_rl.reproduction.schedule import plan
from safe_rl.training.config import ExperimentConfig
from safe_rl.training.lane_groups import group_name, merged_config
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


def run_experiment(cfg: ExperimentConfig | list[ExperimentConfig], out_dir: Path, *, resume: bool = False,
                   device: str = "cpu", progress: bool = True, position: int = 0,
                   threads: int | None = None) -> list[dict]:
    """Train one experiment (or a lane-compatible group as one env), write each one's records.

    Returns one timing summary per experiment; a group's members share its seconds.
    """
    import torch

    from safe_rl.training.loop import train_lanes

    if threads is not None:
        torch.set_num_threads(threads)
    group = [cfg] if isinstance(cfg, ExperimentConfig) else list(cfg)
    _, ckpt = experiment_paths(out_dir, group_name(group))
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    resume_now = resume and ckpt.is_file()
    merged = merged_config(group)
    bar = _bar(merged, position) if progress else False
    results = train_lanes(group, device=device, checkpoint=ckpt, resume=resume_now, progress=bar or False)
    if bar:
        bar.close()
    timings = []
    for result in results:
        records_path, _ = experiment_paths(out_dir, result.config.name)
        records_path.parent.mkdir(parents=True, exist_ok=True)
        result.records.save_npz(records_path)
        timings.append({"name": result.config.name, "seconds": result.seconds, "env_steps": result.env_steps,
                        "lane_steps": result.lane_steps, "trained_with": group_name(group)})
    return timings


def _bar(cfg: ExperimentConfig, position: int):
    from tqdm import tqdm

    bar = tqdm(total=cfg.runs * cfg.trials, desc=f"{cfg.name:>7}", unit="trial", position=position,
               dynamic_ncols=True, smoothing=0.05, leave=True)
    return _BarCallback(bar)


class _BarCallback:
    """Adapts a tqdm bar to ``train``'s ``progress(done, total)`` callback."""

    def __init__(self, bar) -> None:
        self.bar = bar

    def __call__(self, done: int, total: int) -> None:
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        self.bar.close()


def _exit_with_parent(parent: int | None = None, poll_seconds: float = 1.0) -> None:
    """End this worker when the process that started it (pid ``parent``) dies, e.g. on
    ``kill -9`` of the suite; given the pid, a parent that died before this call counts too.

    Otherwise an orphaned worker would go on training and writing checkpoints while a
    ``--resume`` of the suite starts new workers on the same files.
    """
    parent = os.getppid() if parent is None else parent

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(poll_seconds)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _worker(args) -> list[dict]:
    groups, out_dir, resume, device, progress, position, parent = args
    if parent != os.getpid():  # a pool process (a single job runs in the suite's own process)
        _exit_with_parent(parent)
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(cores) > 1:  # one core per worker: no migrations, each keeps its caches warm
        os.sched_setaffinity(0, {cores[position % len(cores)]})
    timings = []
    for group in groups:  # one after the other, each group one env
        timings += run_experiment(group, out_dir, resume=resume, device=device, progress=progress,
                                  position=position, threads=1)
    return timings


def run_suite(configs: list[ExperimentConfig], out_dir: str | Path, *, resume: bool = False,
              workers: int | None = None, device: str = "cpu", progress: bool = True,
              share_lanes: bool = True, while_waiting: Callable[[], object] | None = None) -> list[dict]:
    """Run every experiment over ``workers`` processes (one thread each); returns timings.

    The schedule (:func:`safe_rl.reproduction.schedule.plan`) chooses which experiments train
    as blocks of lanes of one env (:func:`~safe_rl.training.train_lanes`: the same records as
    alone) and which worker runs which group, for the smallest predicted wall time;
    ``share_lanes=False`` runs every experiment in its own env. ``while_waiting`` is called
    once in this process as soon as the first worker is done and others still run (a core is
    free then); with one worker it is not called.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    schedule = plan(configs, workers or max(1, os.cpu_count() or 1), share_lanes=share_lanes)
    for i, groups in enumerate(schedule):
        log.info("worker %d: %s", i, " then ".join(group_name(g) for g in groups))
    jobs = [(groups, out_dir, resume, device, progress, i, os.getpid()) for i, groups in enumerate(schedule)]
    start = time.perf_counter()
    if len(jobs) == 1:
        per_job = [_worker(j) for j in jobs]
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(len(jobs)) as pool:
            per_job = []
            for result in pool.imap_unordered(_worker, jobs, chunksize=1):
                per_job.append(result)
                if while_waiting is not None and len(per_job) == 1 < len(jobs):
                    while_waiting()
    timings = [t for job in per_job for t in job]
    timings.sort(key=lambda t: [c.name for c in configs].index(t["name"]))
    log.info("suite finished in %.1f s", time.perf_counter() - start)
    return timings


def load_records(out_dir: str | Path, configs: list[ExperimentConfig]) -> dict[str, TrialRecords]:
    """The records of every experiment of a finished suite."""
    return {c.name: TrialRecords.load_npz(experiment_paths(Path(out_dir), c.name)[0]) for c in configs}


def quick_configs(configs: list[ExperimentConfig], runs: int = 2, trials: int = 5) -> list[ExperimentConfig]:
    """The ``--quick`` variant of each experiment."""
    return [c.quick(runs, trials) for c in configs]
