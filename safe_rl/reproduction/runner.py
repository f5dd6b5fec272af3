"""Run the experiments of a suite (two worker processes by default) and keep their records."""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import time
from pathlib import Path

from safe_rl.training.config import ExperimentConfig
from safe_rl.training.records import TrialRecords

log = logging.getLogger(__name__)


def experiment_paths(out_dir: Path, name: str) -> tuple[Path, Path]:
    """``(records.npz, checkpoint.pt)`` of one experiment under ``out_dir``."""
    return out_dir / name / "records.npz", out_dir / name / "checkpoint.pt"


def run_experiment(cfg: ExperimentConfig, out_dir: Path, *, resume: bool = False, device: str = "cpu",
                   progress: bool = True, position: int = 0, threads: int | None = None) -> dict:
    """Train one experiment, write its records, return its timing summary."""
    import torch

    from safe_rl.training.loop import train

    if threads is not None:
        torch.set_num_threads(threads)
    records_path, ckpt = experiment_paths(out_dir, cfg.name)
    records_path.parent.mkdir(parents=True, exist_ok=True)
    resume_now = resume and ckpt.is_file()
    bar = _bar(cfg, position) if progress else False
    result = train(cfg, device=device, checkpoint=ckpt, resume=resume_now, progress=bar or False)
    if bar:
        bar.close()
    result.records.save_npz(records_path)
    return {"name": cfg.name, "seconds": result.seconds, "env_steps": result.env_steps,
            "lane_steps": result.lane_steps}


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


def _worker(args) -> dict:
    cfg, out_dir, resume, device, progress, position = args
    return run_experiment(cfg, out_dir, resume=resume, device=device, progress=progress, position=position,
                          threads=1)


def run_suite(configs: list[ExperimentConfig], out_dir: str | Path, *, resume: bool = False,
              workers: int | None = None, device: str = "cpu", progress: bool = True) -> list[dict]:
    """Run every experiment (longest first over ``workers`` processes); returns timings."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    workers = workers or min(len(configs), max(1, (os.cpu_count() or 1)))
    # longest expected first (the paper's end-time x runs x trials), so the workers finish together
    order = sorted(configs, key=lambda c: -(c.paper_end_time or 0.0) * c.runs * c.trials)
    jobs = [(cfg, out_dir, resume, device, progress, i % max(workers, 1)) for i, cfg in enumerate(order)]
    start = time.perf_counter()
    if workers == 1:
        timings = [_worker(j) for j in jobs]
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers) as pool:
            timings = pool.map(_worker, jobs, chunksize=1)
    timings.sort(key=lambda t: [c.name for c in configs].index(t["name"]))
    log.info("suite finished in %.1f s", time.perf_counter() - start)
    return timings


def load_records(out_dir: str | Path, configs: list[ExperimentConfig]) -> dict[str, TrialRecords]:
    """The records of every experiment of a finished suite."""
    return {c.name: TrialRecords.load_npz(experiment_paths(Path(out_dir), c.name)[0]) for c in configs}


def quick_configs(configs: list[ExperimentConfig], runs: int = 2, trials: int = 5) -> list[ExperimentConfig]:
    """The ``--quick`` variant of each experiment."""
    return [c.quick(runs, trials) for c in configs]
