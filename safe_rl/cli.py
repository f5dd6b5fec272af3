"""The ``safe-rl`` command line."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import sys
import time
from pathlib import Path


def _finite_or_none(x: float) -> float | None:
    """Standard JSON has no NaN or inf: they become null."""
    return x if math.isfinite(x) else None


def _output_file(option: str, path: str, overwrite: bool) -> None:
    """Check ``path`` as a file the command may write (before any work), or raise ``ValueError``
    naming ``option``: its folder must exist, and it must not be a directory or a special file
    (a FIFO would block the write); an existing file is replaced only with ``--overwrite``."""
    import os

    from safe_rl.files import special_file_kind

    if not path.strip():
        raise ValueError(f"{option} must name a file, got ''")
    out = Path(path)
    try:
        kind = special_file_kind(os.stat(out).st_mode)
    except FileNotFoundError:
        kind = None
    except OSError as err:
        raise ValueError(f"{option} {out}: cannot use it ({err.strerror})") from None
    else:
        if kind is not None:
            raise ValueError(f"{option} {out} is {kind}; name a file to write")
        if not overwrite:
            raise ValueError(f"{option} {out} exists; --overwrite replaces it")
    if not out.parent.is_dir():
        raise ValueError(f"{option} {out}: no folder {out.parent}")


def _evaluate(args: argparse.Namespace) -> int:
    if not math.isfinite(args.w):  # a person typed it: say what the library would do instead of doing it
        raise ValueError(f"--w must be a finite number, got {args.w!r}; the env would map it (NaN to the system's "
                         "fallback parameter, -inf and +inf to the ends of its range): pass the number you mean")
    if args.plot is not None:
        _output_file("--plot", args.plot, args.overwrite)
    from safe_rl.evaluation import plot_rollout, rollout_constant
    from safe_rl.integration.integrator import IntegratorConfig

    cfg = IntegratorConfig(method=args.integrator, rtol=args.rtol, atol=args.atol, substeps=args.substeps,
                           chunk=1)
    cfg.validate()
    summary = rollout_constant(args.system, args.w, integrator=cfg)
    if args.plot:
        plot_rollout(summary, args.plot)
    if args.json:
        data = {k: _finite_or_none(v) if isinstance(v, float) else v for k, v in summary.as_dict().items()}
        print(json.dumps(data, allow_nan=False))
    else:
        end = "truncated" if summary.truncated else f"{summary.end_time:.4f} s"
        print(f"system        {summary.system}")
        print(f"w             {summary.w:g} (applied {summary.applied_w:g})")
        print(f"end_time      {end}")
        print(f"steps         {summary.steps}")
        print(f"min_lyapunov  {summary.min_lyapunov:.6g}")
        print(f"violations    {summary.violations}")
        print(f"corrections   {summary.corrections}")
        if args.plot:
            print(f"plot          {args.plot}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from safe_rl.execution.runner import experiment_paths
    from safe_rl.training import load_experiment, train

    cfg = load_experiment(args.config)
    if args.quick:
        cfg = cfg.quick()
    if args.no_compile:
        cfg.integrator.compile = False
        cfg = dataclasses.replace(cfg, compile=False)
    overrides = {k: getattr(args, k) for k in ("runs", "trials", "seed") if getattr(args, k) is not None}
    if overrides:
        cfg = dataclasses.replace(cfg, **overrides)
        try:
            cfg.validate()
        except ValueError as err:
            raise ValueError(f"--{str(err).split(' ')[0]}: {err}") from None
    if args.out is not None and not args.out.strip():
        raise ValueError("--out must name a folder, got ''")
    out = Path(DEFAULT_TRAIN_OUT if args.out is None else args.out)
    records_path, ckpt = experiment_paths(out, cfg.name)
    if args.resume and args.overwrite:
        raise ValueError("--resume continues the run in the folder and --overwrite replaces it; give one")
    if args.resume and not ckpt.is_file():
        raise ValueError(f"--resume: no checkpoint at {ckpt}")
    if not (args.resume or args.overwrite) and (ckpt.exists() or records_path.exists()):
        raise ValueError(f"{records_path.parent} holds a run already; --resume continues it, --overwrite replaces it")
    if not args.no_check and _quick_check([cfg]):  # before anything is written
        return 1
    if args.out is None:
        print(f"safe-rl train: no --out given; writing to {records_path.parent}/", file=sys.stderr)
    try:
        records_path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"--out {out}: cannot create {records_path.parent} ({err.strerror})") from None
    # the config this run trains, overrides included (written before training: an interrupted run has it too)
    from safe_rl.files import write_atomically

    text = json.dumps(dataclasses.asdict(cfg), indent=2) + "\n"
    write_atomically(records_path.parent / "config.json", lambda fh: fh.write(text.encode()))
    logger = _make_logger(args.logger, cfg.name, records_path.parent / "logs") if args.logger else None
    earlier, complete = _earlier_train_seconds(records_path.parent) if args.resume else (0.0, True)
    _write_train_seconds(records_path.parent, earlier, False)  # a call killed from here on leaves "at least"
    start = time.perf_counter()
    try:
        result = train(cfg, checkpoint=ckpt, resume=args.resume, progress=not args.no_progress, logger=logger)
    finally:  # (an interrupted call's time counts too: a later --resume adds to it)
        whole = earlier + time.perf_counter() - start
        _write_train_seconds(records_path.parent, whole, complete)
    result.records.save_npz(records_path)
    s = result.records.summary()
    summary = {"experiment": cfg.name, **s, "paper": cfg.paper_end_time, "seconds": round(result.seconds, 2),
               "seconds_whole_run": round(whole, 2), "seconds_whole_run_complete": complete,
               "env_steps": result.env_steps, "lane_steps": result.lane_steps, "records": str(records_path)}
    if args.json:
        print(json.dumps(summary))
    else:
        paper = "" if cfg.paper_end_time is None else f" (paper {cfg.paper_end_time:.2f} s)"
        took = f"in {result.seconds:.1f} s"
        if args.resume:
            took += (f" (this call; {whole:.1f} s over the whole run)" if complete else
                     " (this call; the time before --resume is not known)" if earlier == 0 else
                     f" (this call; at least {whole:.1f} s over the whole run: a call before it was killed)")
        print(f"{cfg.name}: last-trial end-time {s['mean']:.2f} ± {s['std']:.2f} s over {s['runs']} runs{paper}; "
              f"violations {s['violations']}, corrections {s['corrections']}, "
              f"{result.env_steps} batched steps ({result.lane_steps} lane-steps) {took} -> {records_path}")
    if args.strict and s["violations"]:
        print(f"safe-rl: --strict: the audit counted {s['violations']} violations (steps where L rose past the "
              f"tolerance or began outside the certified set); records in {records_path}", file=sys.stderr)
        return 1
    return 0


def _quick_check(configs) -> bool:
    """Run the quick :func:`~safe_rl.check.check_system` on each distinct system of ``configs``;
    on the first failure print it in one line on stderr and return True."""
    from safe_rl.check import check_system

    seen = set()
    for cfg in configs:
        key = (cfg.system, json.dumps(cfg.system_params, sort_keys=True))
        if key in seen:
            continue
        seen.add(key)
        report = check_system(cfg.system, quick=True, system_params=cfg.system_params)
        if not report.passed:
            print(f"safe-rl: the check of system {cfg.system} failed, nothing trained: "
                  f"{report.failures[0].line(report.state_names)}; `safe-rl check --system {cfg.system}` runs "
                  "every check, --no-check trains anyway", file=sys.stderr)
            return True
    return False


def _check(args: argparse.Namespace) -> int:
    from safe_rl.check import check_system

    report = check_system(args.system, quick=args.quick, seed=args.seed)
    print(json.dumps(report.as_dict(), allow_nan=False) if args.json else report)
    return 0 if report.passed else 1


#: where ``safe-rl train`` writes without ``--out`` (it says so)
DEFAULT_TRAIN_OUT = "runs"
#: a run folder's record of its training time over every call of ``safe-rl train`` (``--resume`` adds to it)
TRAIN_SECONDS_FILE = "train_seconds.json"


def _earlier_train_seconds(folder: Path) -> tuple[float, bool]:
    """``(seconds, complete)``: the training time of the earlier calls on ``folder``, and whether it
    covers them all (``False`` where one was killed before it could write it, or none was recorded)."""
    from safe_rl.files import read_regular_file

    try:
        data = json.loads(read_regular_file(folder / TRAIN_SECONDS_FILE, 10_000))
        seconds, complete = float(data["seconds"]), data["complete"]
        if not (math.isfinite(seconds) and seconds >= 0 and isinstance(complete, bool)):
            raise ValueError("not a time")
    except (OSError, ValueError, KeyError, TypeError):  # none, or not one this command wrote
        return 0.0, False
    return seconds, complete


def _write_train_seconds(folder: Path, seconds: float, complete: bool) -> None:
    from safe_rl.files import write_atomically

    text = json.dumps({"seconds": round(seconds, 3), "complete": complete}) + "\n"
    write_atomically(folder / TRAIN_SECONDS_FILE, lambda fh: fh.write(text.encode()))


def _make_logger(kind: str, name: str, folder):
    """A TorchRL logger writing under ``folder`` (``csv`` needs nothing; ``tensorboard`` its package)."""
    from torchrl.record.loggers import CSVLogger

    if kind == "csv":
        return CSVLogger(exp_name=name, log_dir=str(folder))
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        raise ValueError("--logger tensorboard needs the tensorboard package (pip install tensorboard)") from None
    from torchrl.record.loggers import TensorboardLogger

    return TensorboardLogger(exp_name=name, log_dir=str(folder))


def _reproduce(args: argparse.Namespace) -> int:
    from safe_rl.reproduction import reproduce

    from safe_rl.execution.storage import Storage

    with Storage(args.out) as out, _ray_lines_to_stderr():
        summary = reproduce(args.config, out, quick=args.quick, resume=args.resume, workers=args.workers,
                            progress=not args.no_progress, address=args.address, node_wait=args.node_wait)
        table = (out.local / "table1.md").read_text()
    print(table, end="")
    print(f"training {summary['train_seconds']:.1f} s (this call {summary['train_seconds_this_call']:.1f} s), "
          f"total of this call {summary['total_seconds']:.1f} s; "
          f"wrote {out}/table1.csv, table1.md, fig2.png, fig3.png, fig4.png")
    return 0


def _search(args: argparse.Namespace) -> int:
    """``safe-rl sweep`` of a file with a ``search:`` section: Ray Tune samples its configs."""
    from safe_rl.sweeps.search import run_search
    from safe_rl.sweeps.search_spec import load_search

    if args.resume:
        raise ValueError(f"--resume: {args.sweep} is a search, and a search does not resume (Tune would train every "
                         "unfinished sample again from its first trial); run it into a new folder")
    spec = load_search(args.sweep)
    if not args.no_check and _quick_check([spec.base]):
        return 1
    from safe_rl.execution.storage import Storage

    with Storage(args.out) as storage, _ray_lines_to_stderr():
        out = run_search(spec, storage, address=args.address, workers=args.workers, progress=not args.no_progress)
        table = (storage.local / "search.md").read_text()
    folder = args.out
    if args.json:
        print(json.dumps(out, allow_nan=False))
    else:
        print(table, end="")
        print(f"{len(out['rows'])} samples; wrote {folder}/search.csv, search.md, best.yaml and the records of each "
              "sample trained to the end")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from safe_rl.execution.ray_session import check_workers
    from safe_rl.sweeps import run_sweep
    from safe_rl.sweeps.search_spec import is_search

    check_workers(args.workers)
    if is_search(args.sweep):
        return _search(args)
    if not args.no_check:
        from safe_rl.sweeps.spec import load_sweep

        if _quick_check([p.config for p in load_sweep(args.sweep).points]):
            return 1
    from safe_rl.execution.storage import Storage

    with Storage(args.out) as out, _ray_lines_to_stderr():
        rows = run_sweep(args.sweep, out, resume=args.resume, address=args.address, workers=args.workers,
                         progress=not args.no_progress, node_wait=args.node_wait)
        summary = (out.local / "summary.md").read_text()
    if args.json:
        print(json.dumps([{k: v for k, v in r.items() if k != "curve"} for r in rows], allow_nan=False))
    else:
        print(summary, end="")
        print(f"{len(rows)} points; wrote {out}/summary.csv, summary.md, effects.png and each point's records")
    return 0


def _learner_end_times(path: Path):
    """The ``(runs, trials)`` end-times of a records file for ``bound --records`` (only that field
    is read: a file of ``safe-rl train``, or one holding just ``end_time``); ``ValueError`` naming
    the file for anything else, including a special file and an archive that unpacks too large."""
    import numpy as np

    from safe_rl.files import open_regular_file
    from safe_rl.training.records import read_npz_arrays

    if not path.exists():
        raise ValueError(f"--records: no such file {path}")
    try:
        fh = open_regular_file(path)
    except ValueError as err:
        raise ValueError(f"--records: {err}") from None
    with fh:
        try:
            end = np.asarray(read_npz_arrays(fh, ["end_time"])["end_time"], dtype=np.float64)
            if end.ndim != 2 or end.shape[1] < 1:
                raise ValueError(f"end_time has shape {end.shape}, expected (runs, trials)")
        except (OSError, ValueError, TypeError) as err:
            raise ValueError(f"--records: {path} is not a records file of safe-rl train ({err})") from None
    return end


#: the most each size option of ``safe-rl bound`` may ask for (minutes of work at most here)
BOUND_LIMITS = {"intervals": 2000, "directions": 1_000_000, "family_values": 257}
#: the largest per-row time budget ``safe-rl bound --budget`` takes, in seconds (a day)
BOUND_BUDGET_MOST = 86_400


def _bound(args: argparse.Namespace) -> int:
    import numpy as np

    from safe_rl.price_of_safety.bounds import Bound
    from safe_rl.price_of_safety import price_of_safety
    from safe_rl.price_of_safety.result_cache import ResultCache

    for name, most in BOUND_LIMITS.items():  # each bounds the work (and memory) of one part
        value = getattr(args, name)
        if value is not None and not 1 <= value <= most:
            raise ValueError(f"--{name.replace('_', '-')} must lie in [1, {most}], got {value}")
    if not 2 <= args.grid <= 10_000:
        raise ValueError(f"--grid must lie in [2, 10000], got {args.grid}")
    if args.budget is not None and not (0 <= args.budget <= BOUND_BUDGET_MOST):
        raise ValueError(f"--budget must lie in [0, {BOUND_BUDGET_MOST}] seconds (0: no limit), got {args.budget}")
    budget = "auto" if args.budget is None else (args.budget or None)
    learners = []
    for path in args.records:  # read first: a bad file fails before minutes of computing
        path = Path(path)
        end = _learner_end_times(path)
        last = end[:, -1]
        learners.append(Bound(f"learner {path.parent.name}, trial {end.shape[1]} (mean of {end.shape[0]} runs)",
                              float(np.nanmean(last)), "achieved", f"std {np.nanstd(last):.3f} s", "learner"))

    def progress(msg: str) -> None:
        print(f"safe-rl bound: {msg}", file=sys.stderr, flush=True)

    rows = price_of_safety(args.system, grid=args.grid, shooting=args.shooting, intervals=args.intervals,
                           directions=args.directions, family_values=args.family_values, cache=not args.no_cache,
                           budget=budget, progress=None if args.quiet else progress) + learners
    if args.json:
        print(json.dumps({"system": args.system, "cache": str(ResultCache("bounds").folder),
                          "rows": [{**r.__dict__, "end_time": _finite_or_none(r.end_time)} for r in rows]}))
        return 0
    print(f"price of safety, {args.system}: end-time from the start state to the goal")
    width = max(len(r.label) for r in rows)
    for r in rows:  # a failed or skipped row has no time; its detail says why, on its one line
        time_ = f"{r.end_time:9.4f} s" if math.isfinite(r.end_time) or r.kind == "achieved" else f"{'—':>9}  "
        print(f"  {r.label:<{width}}  {time_}  {r.kind:<14}  {' '.join(r.detail.split())}")
    return 0


def _plot(args: argparse.Namespace) -> int:
    from safe_rl.reproduction.report import plot_learning_curve
    from safe_rl.files import open_regular_file
    from safe_rl.training.records import TrialRecords

    refs = []
    for item in args.ref:
        label, _, value = item.rpartition("=")
        try:
            if not label:
                raise ValueError
            refs.append((label, float(value)))
        except ValueError:
            raise ValueError(f"--ref expects LABEL=SECONDS, got {item!r}") from None
    path = Path(args.records)
    _output_file("--out", args.out, args.overwrite)
    with open_regular_file(path) as fh:  # a directory, FIFO or device is refused by name
        try:
            records = TrialRecords.load_npz(fh)
        except (OSError, KeyError, ValueError) as err:
            raise ValueError(f"{path} is not a records file of safe-rl train ({err})") from None
    plot_learning_curve(records, args.out, args.title or path.parent.name, refs)
    s = records.summary()
    print(f"{args.out}: {s['runs']} runs x {records.end_time.shape[1]} trials, last trial {s['mean']:.3f} s, "
          f"violations {s['violations']}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for the docs and the tests)."""
    systems = "a registered system: pendulum, double_integrator, cart_pole, or your own"

    parser = argparse.ArgumentParser(prog="safe-rl", description="Safe RL with control Lyapunov functions.")
    parser.add_argument("--threads", type=int, default=1, metavar="N",
                        help="torch intra-op threads of this process (default 1: a step's tensors are small, and "
                             "more threads than free cores slow every step down; Ray tasks use one each)")
    sub = parser.add_subparsers(dest="command", required=True)
    ev = sub.add_parser("evaluate", help="roll out a constant-parameter base controller from the start state")
    ev.add_argument("--system", default="pendulum", metavar="NAME", help=systems)
    ev.add_argument("--w", type=float, required=True,
                    help="controller parameter the agent sends every step (finite: the env would map NaN and "
                         "±inf, the command refuses them)")
    ev.add_argument("--integrator", default="dopri5", choices=("dopri5", "rk4"))
    ev.add_argument("--rtol", type=float, default=1e-6, help="dopri5 relative tolerance")
    ev.add_argument("--atol", type=float, default=1e-9, help="dopri5 absolute tolerance")
    ev.add_argument("--substeps", type=int, default=40, help="rk4 steps per decision interval")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.add_argument("--plot", metavar="PNG",
                    help="write each state coordinate (named as the system names them), the torque u and L "
                         "against time to this file")
    ev.add_argument("--overwrite", action="store_true", help="replace --plot if it exists")
    ev.set_defaults(func=_evaluate)

    tr = sub.add_parser("train", help="train one experiment from a YAML config")
    tr.add_argument("config", help="experiment file, e.g. configs/cacla.yaml")
    tr.add_argument("--out", default=None,
                    help="output folder: records and checkpoint under OUT/NAME/ (default: ./runs, said on stderr)")
    tr.add_argument("--quick", action="store_true", help="a few runs x a few trials (smoke test)")
    tr.add_argument("--resume", action="store_true", help="continue from OUT/NAME/checkpoint.pt")
    tr.add_argument("--overwrite", action="store_true", help="replace a run already in OUT/NAME/")
    tr.add_argument("--logger", choices=["csv", "tensorboard"], default=None,
                    help="write every trial's scalars with a TorchRL logger under OUT/NAME/logs")
    tr.add_argument("--runs", type=int, default=None, help="override the config's runs")
    tr.add_argument("--trials", type=int, default=None,
                    help="override the config's trials (at least 2: exploration falls from its start value at the "
                         "first trial to its end value at the last, which is the greedy one)")
    tr.add_argument("--seed", type=int, default=None, help="override the config's seed")
    tr.add_argument("--no-compile", action="store_true",
                    help="compile nothing: the training step and the integrator run eagerly (same numbers to rounding)")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    tr.add_argument("--no-check", action="store_true",
                    help="skip the quick check of the system's CLF conditions before training (see safe-rl check)")
    tr.add_argument("--strict", action="store_true",
                    help="exit with status 1 if the audit counts any violation during training")
    tr.set_defaults(func=_train)

    rp = sub.add_parser("reproduce", help="the paper's Table 1 and Figures 2-4")
    rp.add_argument("--config", default="configs/table1.yaml", help="suite file naming the experiments")
    rp.add_argument("--out", default="out/reproduction",
                    help="output folder, or a storage URI every node reaches (file://, s3://, gs://, ...)")
    rp.add_argument("--quick", action="store_true", help="a few runs x a few trials of each (smoke test)")
    rp.add_argument("--resume", action="store_true", help="continue each experiment from its checkpoint")
    rp.add_argument("--workers", type=int, default=None, help="cores of the local Ray (default: all)")
    rp.add_argument("--address", default=None, metavar="ADDR",
                    help="join a running Ray cluster (e.g. auto or ray://host:10001) instead of a local one")
    rp.add_argument("--no-progress", action="store_true", help="no progress bars")
    _cluster_options(rp)
    rp.set_defaults(func=_reproduce)

    sw = sub.add_parser("sweep", help="train every point of a sweep file on Ray, then tabulate",
                        description="Train every point of a sweep (a base config plus vary/grid/random over dotted "
                                    "keys) as Ray tasks; a killed sweep continues with --resume. A file with a "
                                    "search: section instead has Ray Tune sample the configs (random or Optuna, "
                                    "ASHA stopping poor samples early; it does not resume).")
    sw.add_argument("sweep", help="sweep file, e.g. configs/sweeps/smoke.yaml")
    sw.add_argument("--out", required=True, help="output folder, or a storage URI every node reaches (file://, "
                    "s3://, gs://, ...): one folder per point, summary.csv/.md, effects.png")
    sw.add_argument("--resume", action="store_true", help="continue the sweep in --out; finished points stay as they are")
    sw.add_argument("--address", default=None, metavar="ADDR",
                    help="join a running Ray cluster (e.g. auto or ray://host:10001) instead of a local one")
    sw.add_argument("--workers", type=int, default=None, help="cores of the local Ray (default: all)")
    sw.add_argument("--no-progress", action="store_true", help="no progress bars")
    sw.add_argument("--json", action="store_true",
                    help="print the rows as one JSON list (a search: one JSON object with its rows, best and savings)")
    sw.add_argument("--no-check", action="store_true",
                    help="skip the quick check of each point's system before training (see safe-rl check)")
    _cluster_options(sw)
    sw.set_defaults(func=_sweep)

    ck = sub.add_parser("check", help="try to falsify a system's CLF conditions before training",
                        description="Falsify the CLF conditions of a system and its controller family over the "
                                    "certified set: L descends for every w, lyapunov_grad matches autograd, the "
                                    "controller keeps the torque bounds, the start lies in the set, the feature box "
                                    "holds the trials, and some constant w reaches the goal. Exit 0: no "
                                    "counterexample found; 1: a check failed (it prints the state and w).")
    ck.add_argument("--system", required=True, metavar="NAME", help=systems)
    ck.add_argument("--quick", action="store_true", help="the cheap form train and sweep run first (about a second)")
    ck.add_argument("--seed", type=int, default=0, help="seed of the sampling")
    ck.add_argument("--json", action="store_true", help="print one JSON object: every check with its counterexample")
    ck.set_defaults(func=_check)

    bd = sub.add_parser("bound", help="the price of safety: time-optimal bound against the safe controllers")
    bd.add_argument("--system", default="pendulum", metavar="NAME", help=systems)
    bd.add_argument("--grid", type=int, default=16, help="constant parameters scanned (then refined)")
    bd.add_argument("--records", nargs="*", default=[], metavar="NPZ",
                    help="records.npz files of safe-rl train: add each learner's last-trial end-time")
    bd.add_argument("--shooting", "--cross-check", action=argparse.BooleanOptionalAction, default=None,
                    help="cross-check the extremal scan by multiple shooting and solve the held-torque optimum "
                         "(default: for the two-dimensional states of the built-in systems; for a system of "
                         "your own it is skipped, and said so, unless asked: minutes on some systems)")
    bd.add_argument("--budget", type=float, default=None, metavar="SECONDS",
                    help="the most seconds each row may compute before it is a failed row saying so (default: "
                         "35 for a system of your own, none for the built-in ones; 0: no limit)")
    bd.add_argument("--intervals", type=int, default=None,
                    help="torque intervals of the shooting cross-check (default: at least 100)")
    bd.add_argument("--directions", type=int, default=None,
                    help="costate directions of the extremal scan (default: 20000 in 2-D, else 4096)")
    bd.add_argument("--family-values", type=int, default=17,
                    help="candidate parameters per decision of the safe-family rollout")
    bd.add_argument("--no-cache", action="store_true",
                    help="recompute every row (cached under ~/.cache/safe_rl/bounds, or $SAFE_RL_CACHE/bounds)")
    bd.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    bd.add_argument("--json", action="store_true", help="print one JSON object: the system, the cache folder, the rows")
    bd.set_defaults(func=_bound)

    pl = sub.add_parser("plot", help="learning curve (min/mean/max end-time per trial) of a records file")
    pl.add_argument("records", help="records.npz written by safe-rl train")
    pl.add_argument("--out", required=True, help="PNG to write")
    pl.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    pl.add_argument("--title", default=None)
    pl.add_argument("--ref", action="append", default=[], metavar="LABEL=SECONDS",
                    help="a horizontal reference line (repeatable), e.g. 'best constant w=2.91'")
    pl.set_defaults(func=_plot)
    return parser


@contextlib.contextmanager
def _ray_lines_to_stderr():
    """Ray prints its workers' and nodes' lines (e.g. a task retried after its node died) on
    stdout: while a command runs on Ray they go to stderr, and Ray is disconnected before the
    command prints, so that stdout holds only its result."""
    with contextlib.redirect_stdout(sys.stderr):
        try:
            yield
        finally:
            ray = sys.modules.get("ray")
            if ray is not None and ray.is_initialized():
                ray.shutdown()


def _seconds(text: str) -> float:
    """A positive, finite number of seconds (argparse reports anything else as a usage error)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive, finite number of seconds, got {text!r}")
    return value


def _cluster_options(parser: argparse.ArgumentParser) -> None:
    """The options of a command that runs groups on a Ray cluster."""
    from safe_rl.execution.faults import NODE_WAIT_SECONDS

    parser.add_argument("--node-wait", type=_seconds, default=NODE_WAIT_SECONDS, metavar="SECONDS",
                        help="on a cluster: how long unfinished groups may wait for a live node with a CPU before "
                             f"the run stops with a list of what is unfinished (default {NODE_WAIT_SECONDS:g}; "
                             "a search stops at its first failed sample instead)")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    from safe_rl.errors import CheckpointError, NonFiniteStateError
    from safe_rl.execution.faults import ClusterError
    from safe_rl.execution.storage import StorageError

    args = build_parser().parse_args(argv)
    if args.threads < 1:
        print(f"safe-rl: error: --threads must be >= 1, got {args.threads}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(args.threads)
    try:
        return args.func(args)
    except (ValueError, CheckpointError) as err:  # ConfigError is a ValueError
        print(f"safe-rl: error: {err}", file=sys.stderr)
        return 2
    except (NonFiniteStateError, ClusterError, StorageError) as err:  # not the user's input: the run went wrong
        print(f"safe-rl: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("safe-rl: interrupted; rerun with --resume to continue from the last checkpoint", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
