"""``safe-rl sweep`` of a file with a ``search:`` section: Ray Tune samples the configs.

Each Tune trial is one sample: one experiment (its ``runs`` as lanes of one env) trained by
:func:`safe_rl.training.train_lanes` with one torch thread. It reports to Tune
(``tune.report``) once per *training trial*, i.e. each time every run has finished one more trial:
``trials`` (ASHA's time), ``end_time`` (the metric: the mean end-time in seconds over the last
``window`` trials of every run, a trial that reached no goal counting as its time limit; lower is
better), and ``violations``, ``corrections`` and ``lane_steps`` of those trials so far. The
searcher is Tune's (``BasicVariantGenerator`` seeded, or ``OptunaSearch`` with a seeded TPE
sampler); ASHA (Tune's ``ASHAScheduler``) stops the poor samples early. A sample trained to the
end reports its records as a Tune checkpoint, which comes back to this process.

Layout of ``--out``::

    search.json            the file's digest, space and settings (written first)
    tune/search/           Tune's experiment: each sample's progress.csv, result.json, params.json
    <sample>/records.npz   per-trial records of each sample trained to the end (safe-rl plot reads them)
    search.csv, .md        one row per sample: its values, metric, training trials, stopped early or not
    best.yaml              the best sample as a complete experiment file (safe-rl train runs it)
    result.json            the rows, the best sample and what ASHA saved (written last)

A search does not resume (``--resume`` is refused): Tune would train every unfinished sample
again from its first trial, and the searcher's later proposals depend on which samples finished
first anyway; a folder holding one is never overwritten.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

from safe_rl.execution.ray_session import connect, prepare_worker, worker_context
from safe_rl.execution.faults import ClusterError
from safe_rl.execution.runner import experiment_paths
from safe_rl.execution.storage import Storage
from safe_rl.files import write_json
from safe_rl.sweeps.search_report import METRIC, TIME, best_row, savings, write_best, write_table
from safe_rl.sweeps.search_spec import SearchSpec, load_search

log = logging.getLogger(__name__)

MANIFEST = "search.json"
#: Tune's experiment folder under ``--out/tune``
TUNE_NAME = "search"


# ---- inside a trial -----------------------------------------------------------------------------
class SampleReporter:
    """A logger for :func:`~safe_rl.training.train_lanes` (``log_scalar``, as TorchRL's loggers have
    it) that calls ``report(metrics)`` each time every run has finished one more trial, up to
    ``until`` training trials.

    The metrics after ``k`` training trials depend only on the first ``k`` trials of every run
    (not on how far the other lanes are), so a sample reports the same values however its lanes
    interleave.

    Examples:
        >>> reports = []
        >>> r = SampleReporter(runs=2, window=2, decision_interval=0.25, report=reports.append, until=3)
        >>> for trial, ends in enumerate([(30.0, 40.0), (20.0, float("nan")), (10.0, 10.0)], start=1):
        ...     for lane, end in enumerate(ends):
        ...         for field, value in (("end_time", end), ("steps", 160), ("violations", 0), ("corrections", 1)):
        ...             r.log_scalar(f"run{lane}/{field}", value, step=trial)
        >>> [(m["trials"], m["end_time"], m["corrections"]) for m in reports]  # a truncated trial counts 160 x 0.25 s
        [(1, 35.0, 2), (2, 32.5, 4), (3, 20.0, 6)]
    """

    FIELDS = ("end_time", "steps", "violations", "corrections")

    def __init__(self, *, runs: int, window: int, decision_interval: float, report: Callable[[dict], None],
                 until: int) -> None:
        self.window = window
        self.dt = decision_interval
        self.report = report
        self.until = until
        self.pending: list[dict[int, dict[str, float]]] = [{} for _ in range(runs)]  # lane → trial → fields
        self.times: list[list[float]] = []  # per training trial, each run's end-time
        self.violations = self.corrections = self.lane_steps = 0

    @property
    def trials(self) -> int:
        """Training trials finished (by every run)."""
        return len(self.times)

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        run, _, field = name.rpartition("/")
        if field not in self.FIELDS or step is None:
            return
        self.pending[int(run.removeprefix("run"))].setdefault(int(step) - 1, {})[field] = value
        while self.trials < self.until and self._advance():
            self.report(self.metrics())

    def _advance(self) -> bool:
        """Count the next training trial if every run has logged it."""
        k = self.trials
        if not all(len(lane.get(k, ())) == len(self.FIELDS) for lane in self.pending):
            return False
        rows = [lane.pop(k) for lane in self.pending]
        self.times.append([r["end_time"] if math.isfinite(r["end_time"]) else r["steps"] * self.dt for r in rows])
        self.violations += sum(int(r["violations"]) for r in rows)
        self.corrections += sum(int(r["corrections"]) for r in rows)
        self.lane_steps += sum(int(r["steps"]) for r in rows)
        return True

    def metrics(self) -> dict:
        """What a report holds after :attr:`trials` training trials."""
        recent = [t for row in self.times[-self.window:] for t in row]
        return {TIME: self.trials, METRIC: sum(recent) / len(recent), "violations": self.violations,
                "corrections": self.corrections, "lane_steps": self.lane_steps}

    def finish(self, records) -> dict:
        """The metrics after the last trial, checked against the run's :class:`~safe_rl.training.TrialRecords`."""
        while self._advance():
            pass
        runs, trials = records.end_time.shape
        counted = (self.trials, self.lane_steps, self.violations)
        recorded = (trials, int(records.steps.sum()), int(records.violations.sum()))
        if counted != recorded:
            raise RuntimeError(f"the reports counted (trials, lane-steps, violations) = {counted}, the records "
                               f"{recorded}")
        return self.metrics()


def train_sample(params: dict[str, Any], spec: SearchSpec, driver_path: list[str],
                 systems: dict[str, bytes]) -> None:
    """The body of one Tune trial: the sample's experiment, trained and reported (see the module).

    ``params`` is what Tune drew (:meth:`~safe_rl.sweeps.search_spec.SearchSpec.values` checks it
    before a config is built).
    """
    import torch
    from ray import tune

    from safe_rl.systems.registry import make_system
    from safe_rl.training.loop import train_lanes

    prepare_worker(driver_path, systems)
    torch.set_num_threads(1)
    logging.getLogger("ray.train").setLevel(logging.WARNING)  # not a line per checkpoint on the driver's console
    cfg = spec.config(spec.values(params))
    system = make_system(cfg.system, **cfg.system_params)
    reporter = SampleReporter(runs=cfg.runs, window=spec.window, decision_interval=system.decision_interval,
                              report=tune.report, until=cfg.trials - 1)
    result = train_lanes([cfg], progress=False, logger=reporter)[0]
    final = reporter.finish(result.records)
    with tempfile.TemporaryDirectory() as folder:  # the last report carries the records
        result.records.save_npz(Path(folder) / "records.npz")
        tune.report(final, checkpoint=tune.Checkpoint.from_directory(folder))


# ---- the driver ---------------------------------------------------------------------------------
def tune_space(spec: SearchSpec) -> dict:
    """Tune's sample domains of the space (a ``choice`` as the index of its value; ``randint``'s
    high end included, as in the file)."""
    from ray import tune

    domains = {}
    for dotted, (kind, arg) in spec.space.items():
        if kind == "uniform":
            domains[dotted] = tune.uniform(*arg)
        elif kind == "loguniform":
            domains[dotted] = tune.loguniform(*arg)
        elif kind == "randint":
            domains[dotted] = tune.randint(arg[0], arg[1] + 1)  # Tune's high end is excluded
        else:
            domains[dotted] = tune.choice(list(range(len(arg))))
    return domains


def _searcher(spec: SearchSpec, cores: int):
    """Tune's searcher, trying at most ``cores`` samples at a time (Optuna's next proposals wait
    for results, not for a free core)."""
    if spec.algorithm == "random":
        from ray.tune.search import BasicVariantGenerator

        return BasicVariantGenerator(random_state=spec.seed, max_concurrent=cores)
    import optuna
    from ray.tune.search import ConcurrencyLimiter
    from ray.tune.search.optuna import OptunaSearch

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    searcher = OptunaSearch(sampler=optuna.samplers.TPESampler(seed=spec.seed, n_startup_trials=spec.startup))
    return ConcurrencyLimiter(searcher, max_concurrent=cores)


def _scheduler(spec: SearchSpec):
    if spec.asha is None:
        return None
    from ray.tune.schedulers import ASHAScheduler

    return ASHAScheduler(time_attr=TIME, max_t=spec.trials, grace_period=spec.asha.grace_trials,
                         reduction_factor=spec.asha.reduction_factor)


def _progress(spec: SearchSpec):
    """A Tune callback showing one bar of training trials; a sample stopped early takes its
    remaining trials off the total."""
    from ray.tune import Callback

    class SearchProgress(Callback):
        def __init__(self) -> None:
            self.bar = None
            self.seen: dict[str, int] = {}
            self.best: float | None = None

        def on_trial_result(self, iteration, trials, trial, result, **info) -> None:
            from tqdm import tqdm

            if self.bar is None:
                self.bar = tqdm(total=spec.samples * spec.trials, desc="search", unit="trial", dynamic_ncols=True)
            done = int(result.get(TIME, 0))
            self.bar.update(done - self.seen.get(trial.trial_id, 0))
            self.seen[trial.trial_id] = done
            if done == spec.trials and (self.best is None or result[METRIC] < self.best):
                self.best = result[METRIC]
            self.bar.set_postfix_str(f"best {self.best:.2f} s" if self.best is not None else "", refresh=False)

        def on_trial_complete(self, iteration, trials, trial, **info) -> None:
            if self.bar is not None:
                self.bar.total -= spec.trials - self.seen.get(trial.trial_id, 0)
                self.bar.refresh()

        def on_experiment_end(self, trials, **info) -> None:
            if self.bar is not None:
                self.bar.close()

        def __getstate__(self) -> dict:  # Tune pickles its callbacks with the experiment; not the bar
            return {"bar": None, "seen": dict(self.seen), "best": self.best}

    return SearchProgress()


def _check_out(out_dir: Path, spec: SearchSpec, shown: str) -> None:
    """Refuse a file, a folder holding a search, or any other non-empty folder (``shown``: how to
    name the folder, e.g. the URI it mirrors)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out {shown} is a file, not a folder")
    if (out_dir / MANIFEST).exists():
        raise ValueError(f"{shown} holds a search already; a search does not resume: give a new folder")
    if out_dir.is_dir() and any(out_dir.iterdir()):
        raise ValueError(f"--out {shown} is not empty; give a new folder for a new search")
    for i in range(spec.samples):  # every sample's folder inside --out, before anything is written
        experiment_paths(out_dir, sample_name(spec, i))


def sample_name(spec: SearchSpec, index: int) -> str:
    """The name of the ``index``-th sample Tune created (from 0): ``<experiment>-s000``, ..."""
    return f"{spec.base.name}-s{index:03d}"


@contextlib.contextmanager
def _quiet_tune():
    """Tune's console output off while it runs (its newer reporter prints a table at the start even
    when ``verbose=0``; the older one, with ``verbose=0``, prints nothing)."""
    before = os.environ.get("RAY_AIR_NEW_OUTPUT")
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"
    try:
        yield
    finally:
        if before is None:
            del os.environ["RAY_AIR_NEW_OUTPUT"]
        else:
            os.environ["RAY_AIR_NEW_OUTPUT"] = before


def _error_of(result):
    """The exception a Tune trial raised itself (a ``ConfigError`` stays one line naming the file and
    the sample; a ``NonFiniteStateError`` stays one), not Ray's wrapper with the remote traceback;
    a sample that Ray lost (its node or process died) is a :class:`~safe_rl.execution.faults.ClusterError`."""
    import ray

    err = result.error
    cause = getattr(err, "cause", None)  # a RayTaskError carries the trial's own exception
    if isinstance(cause, Exception):
        return cause
    if isinstance(err, ray.exceptions.RayError) and not isinstance(err, ray.exceptions.RayTaskError):
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        return ClusterError(f"a sample of the search was lost ({type(err).__name__}: {first}); a search does not "
                            "resume: run it again into a new folder")
    return err


def _created(result) -> int:
    """When Tune created a trial: its searcher's counter, which begins its ``experiment_tag``."""
    return int(str(result.metrics["experiment_tag"]).split("_", 1)[0])


def _rows(spec: SearchSpec, results, out_dir: Path) -> list[dict]:
    """One row per sample (in the order Tune created them); each finished sample's records written."""
    from safe_rl.training.records import TrialRecords

    failed = [r for r in results if r.error is not None]
    if failed:
        log.error("a sample failed: %s (Tune's folder %s)", failed[0].config, failed[0].path)
        raise _error_of(failed[0])
    rows = []
    for i, r in enumerate(sorted(results, key=_created)):
        m, name = r.metrics, sample_name(spec, i)
        row = {"sample": name, "tune_trial": Path(r.path).name,
               "values": spec.values({k: r.config[k] for k in spec.space}),
               METRIC: m[METRIC], "trials": int(m[TIME]), "stopped_early": int(m[TIME]) < spec.trials,
               "violations": int(m["violations"]), "corrections": int(m["corrections"]),
               "lane_steps": int(m["lane_steps"]), "seconds": round(float(m.get("time_total_s", 0.0)), 2),
               "records": None}
        if not row["stopped_early"]:
            if r.checkpoint is None:
                raise RuntimeError(f"sample {name} trained every trial but reported no records")
            records_path, _ = experiment_paths(out_dir, name)
            records_path.parent.mkdir(parents=True, exist_ok=True)
            with r.checkpoint.as_directory() as folder:
                TrialRecords.load_npz(Path(folder) / "records.npz").save_npz(records_path)
            row["records"] = str(records_path.relative_to(out_dir))
        rows.append(row)
    return rows


def run_search(search: str | Path | SearchSpec, out_dir: str | Path | Storage, *, address: str | None = None,
               workers: int | None = None, progress: bool = True) -> dict:
    """Run the search file ``search`` (a path, or one loaded by
    :func:`~safe_rl.sweeps.search_spec.load_search`) on Ray Tune into ``out_dir``.

    Returns ``{"rows", "best", "savings", "digest"}``: one row per sample (its values, metric,
    training trials, stopped early or not, violations, corrections, lane-steps), the best sample
    trained to the end, and what ASHA saved (:func:`savings`). Tune runs on the Ray
    :func:`~safe_rl.execution.ray_session.connect` starts (local, ``workers`` cores) or joins
    (``address``), one sample per core at a time.

    Examples:
        >>> out = run_search("configs/sweeps/search_cacla.yaml", "/tmp/search-cacla")  # doctest: +SKIP
        >>> print(out["savings"]["line"])  # doctest: +SKIP
    """
    from ray import tune

    spec = search if isinstance(search, SearchSpec) else load_search(search)
    storage = Storage.of(out_dir)
    storage.pull()
    out_dir = storage.local
    _check_out(out_dir, spec, shown=str(storage))
    cpus = workers or (None if address else max(1, os.cpu_count() or 1))
    cores = max(1, int(connect(address, workers if address else cpus).get("CPU", 1)))
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"--out {storage}: cannot create it ({err.strerror})") from None
    write_json(out_dir / MANIFEST, spec.manifest())
    storage.push(out_dir / MANIFEST)
    # Tune writes its experiment where every node reaches it: the URI itself, or the folder
    tune_path = f"{storage.out.rstrip('/')}/tune" if storage.remote else str((out_dir / "tune").resolve())
    driver_path, systems = worker_context([spec.base.system])
    trainable = tune.with_resources(
        tune.with_parameters(train_sample, spec=spec, driver_path=driver_path, systems=systems), {"cpu": 1})
    tuner = tune.Tuner(
        trainable, param_space=tune_space(spec),
        tune_config=tune.TuneConfig(metric=METRIC, mode="min", search_alg=_searcher(spec, cores),
                                    scheduler=_scheduler(spec), num_samples=spec.samples, reuse_actors=True),
        run_config=tune.RunConfig(name=TUNE_NAME, storage_path=tune_path, verbose=0,
                                  callbacks=[_progress(spec)] if progress else None,
                                  failure_config=tune.FailureConfig(max_failures=0, fail_fast=True)))
    with _quiet_tune():
        results = tuner.fit()
    rows = _rows(spec, results, out_dir)
    if len(rows) != spec.samples:
        raise RuntimeError(f"Tune ran {len(rows)} samples, the file asks for {spec.samples}")
    best = best_row(spec, rows)
    write_best(spec, best, out_dir / "best.yaml")
    saved = savings(spec, rows)
    write_table(spec, rows, best, saved, out_dir)
    out = {"digest": spec.digest, "rows": rows, "best": best, "savings": saved}
    write_json(out_dir / "result.json", out)
    storage.push_all()  # the tables, best.yaml, result.json and the records, to a URI
    return out
