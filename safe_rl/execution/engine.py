"""Ray as the execution engine: groups of experiments as Ray tasks, one core each.

:func:`run_groups` is what ``safe-rl reproduce`` and ``safe-rl sweep`` run on. Each group (one
experiment, or lane-compatible experiments that share one env, see
:mod:`safe_rl.training.lane_groups`) is one Ray task that trains through
:func:`safe_rl.training.train_lanes` and checkpoints under ``out_dir``; its records come back to
this process, which writes them (so a cluster's nodes need ``out_dir`` on a shared filesystem
only for mid-run resumes, not for the results).

Ray runs locally by default or joins a running cluster (:mod:`safe_rl.execution.ray_session`).
If the driver is killed, Ray ends its tasks with it, so a ``--resume``
never races an orphaned worker on the same checkpoint.

A group whose node (or worker process) dies is started again by Ray on another node and resumes
from its last checkpoint (so the checkpoints must lie on storage every node reaches, see
:mod:`safe_rl.execution.storage`); its records equal an uninterrupted run's. What else it
survives, and the error that names what it could not finish: :mod:`safe_rl.execution.faults`.

Progress and per-trial metrics (the recent end-time, violations and corrections of each group, as
a TorchRL-style logger inside the task sees them) reach the driver through a small Ray actor on
the driver's node, which every task updates and which counts each group's attempts; the driver
shows them on the progress bars.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from safe_rl.execution.faults import NODE_WAIT_SECONDS, RETRIES, ClusterError
from safe_rl.execution.ray_session import connect, prepare_worker, worker_context
from safe_rl.execution.storage import Storage
from safe_rl.training.config import ExperimentConfig
from safe_rl.training.lane_groups import group_name, merged_config
from safe_rl.training.records import TrialRecords

log = logging.getLogger(__name__)

#: seconds between two progress reports of a task (and between two polls of the driver)
PROGRESS_SECONDS = 0.5


@dataclass
class MemberResult:
    """What one experiment of a finished group brings back."""

    config: ExperimentConfig
    records: TrialRecords
    seconds: float  # the group's wall time (the members of a group share it)
    env_steps: int
    lane_steps: int
    trained_with: str  # the group's name
    node: str = ""  # the Ray node id of the attempt that finished
    attempt: int = 1  # 1, or more after the group's node died and Ray started it again
    resumed_from: int = 0  # trials of the whole group (all its runs) the finishing attempt found in its checkpoint


def _coordinator():
    """The actor every task reports to, pinned to the driver's node (a worker node may be lost)."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    @ray.remote(num_cpus=0)
    class Coordinator:
        """``name → (done, total, metrics)`` of every running group, each group's attempts and
        whether it has written a checkpoint in this run."""

        def __init__(self) -> None:
            self.state: dict[str, tuple[int, int, dict]] = {}
            self.attempts: dict[str, int] = {}
            self.checkpoints: set[str] = set()

        def begin(self, name: str) -> int:
            """Count an attempt of group ``name``; returns its number (2 and up: a retry)."""
            self.attempts[name] = self.attempts.get(name, 0) + 1
            return self.attempts[name]

        def wrote(self, name: str) -> None:
            """An attempt of group ``name`` wrote (and pushed) a checkpoint in this run."""
            self.checkpoints.add(name)

        def checkpointed(self, name: str) -> bool:
            return name in self.checkpoints

        def update(self, name: str, done: int, total: int, metrics: dict) -> None:
            self.state[name] = (done, total, metrics)

        def snapshot(self) -> dict[str, tuple[int, int, dict]]:
            return dict(self.state)

    here = NodeAffinitySchedulingStrategy(node_id=ray.get_runtime_context().get_node_id(), soft=False)
    return Coordinator.options(scheduling_strategy=here).remote()


class TrialMetrics:
    """A logger for :func:`~safe_rl.training.train_lanes` (``log_scalar`` as TorchRL's loggers have
    it) that keeps what a progress line shows: the mean end-time of the last finished trials, and
    the violations and corrections summed over every finished trial."""

    def __init__(self, window: int = 40) -> None:
        self.window = window
        self.recent: list[float] = []
        self.violations = 0
        self.corrections = 0

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        field = name.rsplit("/", 1)[-1]
        if field == "end_time" and math.isfinite(value):
            self.recent = (self.recent + [value])[-self.window:]
        elif field == "violations":
            self.violations += int(value)
        elif field == "corrections":
            self.corrections += int(value)

    def as_dict(self) -> dict:
        end = sum(self.recent) / len(self.recent) if self.recent else None
        return {"end_time": end, "violations": self.violations, "corrections": self.corrections}


def train_group(group: Sequence[ExperimentConfig], checkpoint: Path, *, resume: bool, device: str,
                progress: Callable[[int, int], None] | bool = False, logger=None,
                storage: Storage | None = None,
                on_checkpoint: Callable[[Path], None] | None = None) -> list[MemberResult]:
    """Train one group in this process (what a task runs); resumes from ``checkpoint`` if asked
    and it exists. With a URI ``storage``, the checkpoint is fetched from it first (only when
    resuming) and every checkpoint written is pushed to it, then ``on_checkpoint(path)`` is called."""
    from safe_rl.training.loop import train_lanes

    checkpoint.parent.mkdir(parents=True, exist_ok=True)
    found = resume and (storage.fetch(checkpoint) if storage is not None else checkpoint.is_file())

    def written(path: Path) -> None:
        if storage is not None:
            storage.push(path)
        if on_checkpoint is not None:
            on_checkpoint(path)

    results = train_lanes(list(group), device=device, checkpoint=checkpoint, resume=found, progress=progress,
                          logger=logger, on_checkpoint=written)
    return [MemberResult(r.config, r.records, r.seconds, r.env_steps, r.lane_steps, group_name(group),
                         resumed_from=r.resumed_from) for r in results]


def _task(group, checkpoint: str, resume: bool, device: str, coordinator, driver_path: list[str],
          systems: dict[str, bytes], storage_uri: str | None) -> list[MemberResult]:
    """The body of a Ray task: the driver's import path and plug-in systems, one thread, train.

    ``checkpoint`` is a path, or with ``storage_uri`` a path relative to it: the task then works
    on a temporary folder of its node, fetching and pushing the checkpoint (see :mod:`.storage`).
    A retry (Ray starts the task again after its node died) resumes from the group's checkpoint
    whatever ``resume`` says if an earlier attempt of this run wrote one (the coordinator is told
    of every checkpoint written); otherwise it starts over, as the first attempt did, and never
    takes a checkpoint an earlier run left.

    ``driver_path`` and ``systems`` come from :func:`worker_context`.
    """
    import ray
    import torch

    prepare_worker(driver_path, systems)
    torch.set_num_threads(1)
    name = group_name(group)
    attempt = ray.get(coordinator.begin.remote(name))
    total = merged_config(group).runs * merged_config(group).trials
    last = [0.0]
    metrics = TrialMetrics()

    def report(done: int, total_: int) -> None:
        now = time.monotonic()
        if now - last[0] >= PROGRESS_SECONDS or done == total_:
            last[0] = now
            coordinator.update.remote(name, done, total_, metrics.as_dict())

    coordinator.update.remote(name, 0, total, metrics.as_dict())
    resume = resume or (attempt > 1 and ray.get(coordinator.checkpointed.remote(name)))
    with tempfile.TemporaryDirectory(prefix="safe_rl-task-") as scratch:
        storage = Storage(storage_uri, local=scratch) if storage_uri is not None else None
        path = storage.local / checkpoint if storage is not None else Path(checkpoint)
        results = train_group(group, path, resume=resume, device=device, progress=report, logger=metrics,
                              storage=storage, on_checkpoint=lambda _: coordinator.wrote.remote(name))
    node = ray.get_runtime_context().get_node_id()
    return [dataclasses.replace(r, node=node, attempt=attempt) for r in results]


def _cluster_cpus() -> float:
    """The CPUs of the cluster's live nodes."""
    import ray

    return sum(n["Resources"].get("CPU", 0.0) for n in ray.nodes() if n.get("Alive"))


def run_groups(groups: Sequence[Sequence[ExperimentConfig]], checkpoints: Sequence[Path], *,
               resume: bool = False, device: str = "cpu", progress: bool = True, address: str | None = None,
               cpus: int | None = None, on_result: Callable[[list[MemberResult]], None] | None = None,
               alongside: Sequence[Callable[[], object]] = (), retries: int = RETRIES,
               node_wait: float = NODE_WAIT_SECONDS, storage: Storage | None = None) -> list[MemberResult]:
    """Train every group as a Ray task, in the order given (:func:`~safe_rl.execution.schedule.start_order`).

    ``checkpoints[i]`` is group ``i``'s checkpoint file. ``on_result`` is called in this
    process with each group's results as soon as the group finishes (e.g. to write its records:
    a later ``--resume`` then need not redo it). ``alongside`` is this process's own work (the
    reproduction's reference rows): jobs run one after another in a thread. On local Ray each
    takes a core like a group, with one torch thread, since a third process on busy cores slows
    every one of them (:func:`side_job_may_start`: the first job the first core free once the
    longest groups run, the groups not yet started waiting for the next; each later job a core
    that frees when no group waits for one). With a cluster at ``address`` they run at once (and
    with no group, after none). A job's error is raised here after the groups, and the jobs after
    it do not run. A failing group
    cancels the others and its error is raised here as the original exception.

    A group whose node or worker process dies is started again up to ``retries`` times, from its
    checkpoint. :class:`ClusterError` (naming the unfinished groups) ends the run when that is
    spent, or when groups wait ``node_wait`` seconds with no live node that has a CPU. With a URI
    ``storage``, the checkpoints (below ``storage.local``) live at the URI: tasks fetch and push them.
    """
    import ray

    if len(groups) != len(checkpoints):
        raise ValueError(f"{len(groups)} groups but {len(checkpoints)} checkpoints")
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ValueError(f"retries must be an integer >= 0, got {retries!r}")
    if not (isinstance(node_wait, (int, float)) and math.isfinite(node_wait) and node_wait > 0):
        raise ValueError(f"--node-wait must be a positive number of seconds, got {node_wait!r}")
    cores = max(1, int(connect(address, cpus).get("CPU", 1)))
    driver_path, systems = worker_context(c.system for g in groups for c in g)
    coordinator = _coordinator()
    remote = ray.remote(num_cpus=1, max_retries=retries)(_task)
    queue = list(zip(groups, checkpoints))
    pending: dict = {}
    bars = _Bars() if progress else None
    results: list[MemberResult] = []
    local = not address
    jobs = list(alongside)
    side: _Alongside | None = None  # the side job running, if any
    finished_side: list[_Alongside] = []
    if jobs and not local:
        side, jobs = _Alongside(_one_after_another(jobs), one_thread=False), []
    no_cpu_since: float | None = None
    try:
        while queue or pending or side is not None:
            if side is not None and not side.running:
                finished_side.append(side)
                side = None
                if finished_side[-1].error is not None:
                    jobs = []  # a later job reads what the failed one would have found
            busy = len(pending) + (side is not None)
            if (local and jobs and side is None
                    and side_job_may_start(first=len(finished_side) == 0, free=cores - busy,
                                           started=len(groups) - len(queue), groups=len(groups),
                                           cores=cores)):
                side = _Alongside(jobs.pop(0), one_thread=True)
                busy += 1
            while queue and (not local or busy < cores):
                g, ckpt = queue.pop(0)
                path, uri = storage.for_task(ckpt) if storage is not None else (str(ckpt), None)
                pending[remote.remote(list(g), path, resume, device, coordinator, driver_path, systems, uri)] = g
                busy += 1
            if not pending:  # only this process's own work is left
                if side is not None:
                    side.wait(PROGRESS_SECONDS)
                continue
            done, _ = ray.wait(list(pending), num_returns=1, timeout=PROGRESS_SECONDS)
            for ref in done:
                group = pending.pop(ref)
                try:
                    member_results = ray.get(ref)
                except ray.exceptions.RayTaskError as err:
                    raise err.as_instanceof_cause() from None
                except ray.exceptions.RayError as err:  # the node or process died more often than retried
                    pending[ref] = group
                    cause = (str(err).strip().splitlines() or [""])[0]
                    raise ClusterError(_unfinished(f"group {group_name(group)} was lost {retries + 1} times "
                                                   f"({type(err).__name__}: {cause})", pending, queue)) from None
                first = member_results[0]
                if first.attempt > 1:
                    how = (f"resumed from its checkpoint ({first.resumed_from} trials of its runs done)"
                           if first.resumed_from else "started over (it had written no checkpoint)")
                    log.warning("group %s: its node or process was lost; attempt %d %s", first.trained_with,
                                first.attempt, how)
                results += member_results
                if on_result is not None:
                    on_result(member_results)
            if pending and not local:
                if _cluster_cpus() >= 1:
                    no_cpu_since = None
                elif no_cpu_since is None:
                    no_cpu_since = time.monotonic()
                elif time.monotonic() - no_cpu_since > node_wait:
                    raise ClusterError(_unfinished(f"no live node of the cluster at {address} has a CPU "
                                                   f"(waited {node_wait:g} s)", pending, queue))
            if bars is not None:
                bars.show(ray.get(coordinator.snapshot.remote()))
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        if bars is not None:
            bars.close()
    if jobs:  # nothing was left to train beside them
        finished_side.append(_Alongside(_one_after_another(jobs), one_thread=False))
    for job in finished_side:
        job.join()  # (the first failed job raises; the later ones did not run)
    return results


def side_job_may_start(*, first: bool, free: int, started: int, groups: int, cores: int) -> bool:
    """Whether this process's next side job may take a free core now: the first one once the
    longest groups run (one started per core, or every group), before any group still waiting;
    a later one only when no group waits (``started == groups``), so that the side work does
    not hold back a group it could run beside.

    Examples:
        >>> side_job_may_start(first=True, free=1, started=2, groups=3, cores=2)  # CACLA's core freed
        True
        >>> side_job_may_start(first=False, free=1, started=2, groups=3, cores=2)  # a group waits
        False
        >>> side_job_may_start(first=False, free=1, started=3, groups=3, cores=2)
        True
    """
    if free < 1:
        return False
    if first:
        return started >= min(cores, groups)
    return started >= groups


def _one_after_another(jobs: Sequence[Callable[[], object]]) -> Callable[[], None]:
    """One callable that runs ``jobs`` in order."""
    def run() -> None:
        for job in jobs:
            job()
    return run


def _unfinished(reason: str, pending: dict, queue: list) -> str:
    names = [group_name(g) for g in pending.values()] + [group_name(g) for g, _ in queue]
    return (f"{reason}; unfinished: {', '.join(names)}. What finished is written; start nodes and run the "
            f"same command with --resume to finish from the checkpoints")


class _Alongside:
    """``fn()`` in a daemon thread; :meth:`join` waits for it and raises its error, if any."""

    def __init__(self, fn: Callable[[], object], *, one_thread: bool) -> None:
        import threading

        self.error: BaseException | None = None

        def run() -> None:
            import torch

            threads = torch.get_num_threads()
            if one_thread:
                torch.set_num_threads(1)
            try:
                fn()
            except BaseException as err:  # noqa: BLE001  (raised again in join)
                self.error = err
            finally:
                torch.set_num_threads(threads)

        self.thread = threading.Thread(target=run, name="safe_rl-alongside", daemon=True)
        self.thread.start()

    @property
    def running(self) -> bool:
        return self.thread.is_alive()

    def wait(self, seconds: float) -> None:
        """Wait for ``fn`` to finish, at most ``seconds``."""
        self.thread.join(seconds)

    def join(self) -> None:
        self.thread.join()
        if self.error is not None:
            raise self.error


class _Bars:
    """One tqdm bar per group, created when the group reports first."""

    def __init__(self) -> None:
        self.bars: dict[str, object] = {}

    def show(self, state: dict[str, tuple[int, int, dict]]) -> None:
        from tqdm import tqdm

        for name, (done, total, metrics) in state.items():
            if name not in self.bars:
                self.bars[name] = tqdm(total=total, desc=f"{name:>7}", unit="trial", position=len(self.bars),
                                       dynamic_ncols=True, smoothing=0.05, leave=True)
            bar = self.bars[name]
            if metrics.get("end_time") is not None:
                bar.set_postfix_str(f"end {metrics['end_time']:.2f} s, violations {metrics['violations']}, "
                                    f"corrections {metrics['corrections']}", refresh=False)
            bar.update(done - bar.n)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
