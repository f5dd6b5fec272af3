"""Run the experiments of a suite (two worker processes by default) and keep their records."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import time
from pathlib import Path

from safe_rl.training.config import ExperimentConfig
from safe_rl.training.lane_groups import group_configs, group_name, merged_config
from safe_rl.training.records import TrialRecords

log = logging.getLogger(__name__)


def experiment_paths(out_dir: Path, name: str) -> tuple[Path, Path]:
    """``(records.npz, checkpoint.pt)`` of one experiment under ``out_dir``."""
    return out_dir / name / "records.npz", out_dir / name / "checkpoint.pt"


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


def _worker(args) -> list[dict]:
    group, out_dir, resume, device, progress, position = args
    return run_experiment(group, out_dir, resume=resume, device=device, progress=progress, position=position,
                          threads=1)


def expected_cost(group: list[ExperimentConfig]) -> float:
    """A relative cost estimate for scheduling: the slowest member's paper end-time × trials,
    plus a quarter for every further block of lanes (measured: 60 lanes cost ≈1.4× 20)."""
    slowest = max((c.paper_end_time or 0.0) for c in group)
    return slowest * group[0].trials * (1.0 + 0.25 * (len(group) - 1))


def run_suite(configs: list[ExperimentConfig], out_dir: str | Path, *, resume: bool = False,
              workers: int | None = None, device: str = "cpu", progress: bool = True,
              share_lanes: bool = True) -> list[dict]:
    """Run every experiment (longest first over ``workers`` processes); returns timings.

    With ``share_lanes`` experiments that differ only in seed, values and name (SARSA 1, 3
    and 4 of Table 1) train as blocks of lanes of one env (:func:`~safe_rl.training.train_lanes`):
    the same records as alone, for less than the per-step overhead of separate runs.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    workers = workers or max(1, os.cpu_count() or 1)
    groups = group_configs(configs) if share_lanes else [[c] for c in configs]
    if share_lanes and workers > 1:  # (Table 1: SARSA 2's 263k sequential steps are the critical path)
        groups = _keep_longest_alone(groups)
    workers = min(workers, len(groups))
    order = sorted(groups, key=lambda g: -expected_cost(g))  # longest first: the workers finish together
    jobs = [(g, out_dir, resume, device, progress, i % max(workers, 1)) for i, g in enumerate(order)]
    start = time.perf_counter()
    if workers == 1:
        per_job = [_worker(j) for j in jobs]
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers) as pool:
            per_job = pool.map(_worker, jobs, chunksize=1)
    timings = [t for job in per_job for t in job]
    timings.sort(key=lambda t: [c.name for c in configs].index(t["name"]))
    log.info("suite finished in %.1f s", time.perf_counter() - start)
    return timings


def _keep_longest_alone(groups: list[list[ExperimentConfig]]) -> list[list[ExperimentConfig]]:
    """Take the experiment with the longest expected trials out of its group.

    Its steps are sequential whatever the lanes, so it bounds the suite's wall time; sharing
    its env would only make each of those steps dearer.
    """
    everything = [c for g in groups for c in g]
    longest = max(everything, key=lambda c: c.paper_end_time or 0.0)
    out = []
    for g in groups:
        rest = [c for c in g if c is not longest]
        if len(rest) < len(g):
            out.append([longest])
        if rest:
            out.append(rest)
    return out


def load_records(out_dir: str | Path, configs: list[ExperimentConfig]) -> dict[str, TrialRecords]:
    """The records of every experiment of a finished suite."""
    return {c.name: TrialRecords.load_npz(experiment_paths(Path(out_dir), c.name)[0]) for c in configs}


def quick_configs(configs: list[ExperimentConfig], runs: int = 2, trials: int = 5) -> list[ExperimentConfig]:
    """The ``--quick`` variant of each experiment."""
    return [c.quick(runs, trials) for c in configs]
