"""One online training loop for any CLF-constrained env and either loss.

This layer owns a run's bookkeeping around the step: the per-trial records, checkpoints and
resuming, progress, the logger, and blocks of lanes (several lane-compatible experiments in one
env; one experiment is a group of one). Every lane is an independent run with its own trial
counter and exploration schedule; the arithmetic of a step — act, the constrained env step, the
loss module's update, the running totals, the partial reset — is
:class:`~safe_rl.training.step.TrainingStep`'s. Checkpoints are taken whenever the slowest lane
passes a multiple of ``checkpoint_every`` trials; ``resume=True`` continues from the last one
and reaches exactly the result of an uninterrupted run with the same seed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

import torch

from safe_rl.envs.factory import make_env
from safe_rl.errors import NonFiniteStateError
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.modules.exploration import LaneGenerators, RandomStream
from safe_rl.training.agents import Agent, build_agent
from safe_rl.training.checkpoint import (CheckpointError, check_run_meaning, check_run_state, load_checkpoint,
                                        save_checkpoint)
from safe_rl.training.config import ExperimentConfig
from safe_rl.training.lane_groups import lane_slices, merged_config
from safe_rl.training.records import TrialRecords
from safe_rl.systems.base import ControlAffineSystem
from safe_rl.training.step import ACCUMULATORS, RECORD_COLUMNS, LaneState, StepOutcome, TrainingStep

if TYPE_CHECKING:
    from torchrl.record.loggers import Logger

log = logging.getLogger(__name__)

STEPS = ACCUMULATORS.index("steps")


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    config: ExperimentConfig
    records: TrialRecords
    env_steps: int  # batched steps
    lane_steps: int  # sum over lanes
    seconds: float
    resumed_from: int = 0  # finished trials (over all runs) the run found in its checkpoint


def fingerprint(cfg: ExperimentConfig | Sequence[ExperimentConfig]) -> str:
    """A hash of every config value: a checkpoint only resumes the experiment(s) that wrote it."""
    data = dataclasses.asdict(cfg) if isinstance(cfg, ExperimentConfig) else [dataclasses.asdict(c) for c in cfg]
    blob = json.dumps(data, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


#: a run of at least this many trials compiles the torch interval of a system without a native
#: kernel (when the experiment compiles its step): the compile (tens of seconds, once: docs/speed.md)
#: is repaid over the run by the cheaper steps; shorter runs (smoke tests, ``--quick``) stay eager
AUTO_COMPILE_TRIALS = 50


def training_integrator(merged: ExperimentConfig, system: ControlAffineSystem) -> IntegratorConfig:
    """The experiment's integrator, with the torch interval compiled where it pays: ``compile``
    set when the experiment compiles its step, runs :data:`AUTO_COMPILE_TRIALS` trials or more,
    and no native kernel will run (none asked for, or the system has none)."""
    integrator = dataclasses.replace(merged.integrator)
    no_native = not integrator.native or system.native_system() is None
    if merged.compile and not integrator.compile and no_native and merged.trials >= AUTO_COMPILE_TRIALS:
        integrator.compile = True
        log.info("integrator: %d trials and no native kernel for %s: compiling the torch %s interval",
                 merged.trials, type(system).__name__, integrator.method)
    return integrator


def make_training_env(cfg: ExperimentConfig | Sequence[ExperimentConfig], device):
    """The constrained env of an experiment (discrete parameters for SARSA).

    Given several lane-compatible experiments (see :mod:`safe_rl.training.lane_groups`), one
    env with all their runs as lanes and, for SARSA, a per-lane table of parameter values.
    """
    blocks = [cfg] if isinstance(cfg, ExperimentConfig) else list(cfg)
    merged = merged_config(blocks)
    from safe_rl.systems.registry import make_system

    system = make_system(merged.system, **merged.system_params)
    values = None
    if merged.algorithm == "sarsa":
        unit = system.param_unit
        if len(blocks) == 1:
            values = [v * unit for v in merged.sarsa.values]
        else:
            values = torch.tensor([[v * unit for v in b.sarsa.values] for b in blocks for _ in range(b.runs)],
                                  dtype=torch.float64)
    return make_env(merged.system, num_envs=merged.runs, integrator=training_integrator(merged, system),
                    device=device, discrete_values=values, **merged.system_params)


class _Run:
    """The mutable state of one training run (everything a checkpoint holds).

    With several lane-compatible experiments (blocks of lanes), a block whose runs have all
    finished their trials is dropped from the env (:meth:`drop_finished_blocks`): its records
    are final, and the others no longer pay for its idle lanes. Every lane's arithmetic is
    independent of the other lanes, so this changes no result (tested).
    """

    def __init__(self, cfg: ExperimentConfig | Sequence[ExperimentConfig], device, logger=None) -> None:
        self.logger = logger  # a torchrl.record.loggers.Logger, or None
        self.all_blocks = [cfg] if isinstance(cfg, ExperimentConfig) else list(cfg)
        self.device = torch.device(device)
        self.finished: dict[str, TrialRecords] = {}  # blocks done and dropped from the env
        self._streams = {b.name: RandomStream(torch.Generator(device=self.device).manual_seed(b.seed))
                         for b in self.all_blocks}
        self._build(self.all_blocks)
        cfg = self.cfg
        self._records = TrialRecords.empty(cfg.runs, cfg.trials, self.env.base_env.max_steps, self.device)
        self._unwritten: list[torch.Tensor] = []  # steps' record rows not yet written (see _write_records)
        self.env_steps = 0
        self.next_checkpoint = cfg.checkpoint_every
        self.lanes = self.step_fn.start()
        self._trials_updated()

    def _build(self, blocks: list[ExperimentConfig]) -> None:
        """Env, generator(s), agent and step for ``blocks`` (fresh weights)."""
        self.blocks = list(blocks)
        self.cfg = merged_config(self.blocks)
        self.env = make_training_env(self.blocks, self.device)
        self.system = self.env.base_env.system
        self.generator = LaneGenerators([self._streams[b.name] for b in self.blocks], [b.runs for b in self.blocks])
        self.agent: Agent = build_agent(self.cfg, self.system, self.generator, self.device)
        self.step_fn = TrainingStep(self.env, self.agent, self.cfg.trials, compile=self.cfg.compile)

    @property
    def records(self) -> TrialRecords:
        """Every trial's records so far (the rows of recent steps written first)."""
        self._write_records()
        return self._records

    @records.setter
    def records(self, records: TrialRecords) -> None:
        self._unwritten.clear()
        self._records = records

    @property
    def trial(self) -> torch.Tensor:
        """Trials finished by each live lane."""
        return self.lanes.trial

    # ---- blocks ----------------------------------------------------------------------------------
    def trials_done(self) -> int:
        """Trials finished over all runs (dropped blocks included)."""
        dropped = sum(r.end_time.numel() for r in self.finished.values())
        return dropped + sum(min(c, self.cfg.trials) for c in self.trial_counts)

    def drop_finished_blocks(self) -> bool:
        """Take the blocks whose runs all finished out of the env (not the last one)."""
        if len(self.blocks) < 2:
            return False
        self._write_records()  # (the kept rows are laid out by the current lanes)
        slices = lane_slices(self.blocks)
        done = [b.name for b, lanes in zip(self.blocks, slices)
                if all(c >= self.cfg.trials for c in self.trial_counts[lanes])]
        if not done or len(done) == len(self.blocks):
            return False
        for b, lanes in zip(self.blocks, slices):
            if b.name in done:
                self.finished[b.name] = self.records.lanes(lanes)
        keep = torch.cat([torch.arange(lanes.start, lanes.stop, device=self.device)
                          for b, lanes in zip(self.blocks, slices) if b.name not in done])
        old_agent = self.agent
        self._build([b for b in self.blocks if b.name not in done])
        self.agent.take_lanes(old_agent, keep)
        self.lanes = LaneState(*(v[keep] for v in self.lanes))
        self.records = TrialRecords.from_dict({k: v[keep] for k, v in self.records.as_dict().items()})
        self._trials_updated()
        return True

    def block_results(self) -> list[tuple[ExperimentConfig, TrialRecords]]:
        """Every experiment's records, in the order given."""
        live = dict(zip([b.name for b in self.blocks], lane_slices(self.blocks)))
        return [(b, self.finished[b.name] if b.name in self.finished else self.records.lanes(live[b.name]))
                for b in self.all_blocks]

    def _trials_updated(self) -> None:
        """Refresh what depends only on the trial counters (they change when trials end)."""
        #: trials finished by each live lane, as Python ints (read once, with one device sync)
        self.trial_counts: list[int] = self.trial.tolist()
        self.all_done = min(self.trial_counts) >= self.cfg.trials
        self._any_in_last_trial = self.cfg.trials - 1 in self.trial_counts
        self.trials_changed = True  # for the loop: progress, dropping blocks, checkpoints

    # ---- one step ---------------------------------------------------------------------------
    def step(self) -> None:
        before = self.lanes
        self.lanes, out, (_, any_ended, any_violation) = self.step_fn(before)
        self.env_steps += 1
        if self._any_in_last_trial:  # (a Python flag: no device sync on most steps)
            self._record_last_trial(before.trial, out)
        if any_violation:  # (a NaN state would make every later step unsafe)
            self._stop_if_not_finite(out, before)
        if any_ended:
            self._record_trials(out)
            self._trials_updated()

    def _record_last_trial(self, trial: torch.Tensor, out: StepOutcome) -> None:
        """Each decision's applied ``w`` in a lane's last trial (Figure 4)."""
        rec = self._records  # (no trial rows needed: last_trial_w is written at once)
        last = trial == self.cfg.trials - 1
        col = (out.totals[:, STEPS] - 1).long().clamp_max(rec.last_trial_w.shape[1] - 1)
        lanes = torch.arange(trial.shape[0], device=self.device)
        rec.last_trial_w[lanes[last], col[last]] = out.applied[last]

    #: steps' record rows kept before they are written at once (bounds the memory they hold);
    #: with a logger, the rows of this many steps (its scalars lag by no more)
    UNWRITTEN_STEPS = 256
    UNWRITTEN_STEPS_LOGGED = 8

    def _record_trials(self, out: StepOutcome) -> None:
        """Keep the step's record rows (``out.record``); they are written into :attr:`records` (and
        to the logger) in batches (:meth:`_write_records`), whenever the records are read or
        enough have gathered."""
        self._unwritten.append(out.record)
        if len(self._unwritten) >= (self.UNWRITTEN_STEPS if self.logger is None else self.UNWRITTEN_STEPS_LOGGED):
            self._write_records()

    def _write_records(self) -> None:
        """Write the kept rows of every trial that ended into the per-trial records."""
        if not self._unwritten:
            return
        rows = torch.cat(self._unwritten)
        self._unwritten.clear()
        lane, rows = self._records.write_rows(rows, RECORD_COLUMNS)
        if self.logger is not None:
            self._log_trials(lane, rows)

    #: the fields each finished trial logs
    LOGGED = ("end_time", "ret", "mean_w", "steps", "violations", "corrections")

    def _log_trials(self, lanes: torch.Tensor, rows: torch.Tensor) -> None:
        """Each finished trial's scalars, as ``run<lane>/<field>`` at step = trial index (from 1)."""
        columns = [RECORD_COLUMNS.index(f) for f in ("trial", *self.LOGGED)]
        for lane, (trial, *values) in zip(lanes.tolist(), rows[:, columns].tolist()):
            for field, value in zip(self.LOGGED, values):
                self.logger.log_scalar(f"run{lane}/{field}", value, step=int(trial) + 1)

    def _stop_if_not_finite(self, out: StepOutcome, before: LaneState) -> None:
        """Raise :class:`NonFiniteStateError` naming the first lane whose state or ``L`` is not finite."""
        if bool(out.not_finite.any()):
            self._write_records()  # (the trials finished so far are kept and logged)
            lane = int(out.not_finite.nonzero()[0, 0])
            raise NonFiniteStateError(
                f"training stopped: lane {lane} (run {lane}) reached a non-finite state or Lyapunov value at step "
                f"{int(before.acc[lane, STEPS]) + 1} of trial {int(before.trial[lane]) + 1} (batched step "
                f"{self.env_steps}); nothing about it can be certified safe (the integrators end a lane whose "
                f"step cannot keep L from rising: an integrator too coarse for the system, or a controller "
                f"family that does not descend; `safe-rl check` tests the latter)")

    # ---- checkpoints --------------------------------------------------------------------------
    @property
    def fingerprint(self) -> str:
        return fingerprint(self.all_blocks[0] if len(self.all_blocks) == 1 else self.all_blocks)

    def state(self) -> dict:
        lanes = self.lanes
        state = {
            "fingerprint": self.fingerprint,
            "lanes": {"x": lanes.x.contiguous(), "t": lanes.t.contiguous(), "action": lanes.action.contiguous(),
                      "phi": lanes.phi.contiguous()},
            "networks": {k: v.state_dict() for k, v in self.agent.networks.items()},
            "generator": self.generator.get_state(),
            "trial": lanes.trial, "acc": {k: v.clone() for k, v in zip(ACCUMULATORS, lanes.acc.unbind(-1))},
            "records": self.records.as_dict(),
            "env_steps": self.env_steps, "next_checkpoint": self.next_checkpoint,
        }
        if self.finished:
            state["finished"] = {name: r.as_dict() for name, r in self.finished.items()}
        return state

    def load(self, data: dict) -> None:
        finished = data.get("finished", {})
        if finished:  # the checkpoint was taken after some blocks were dropped: drop them too
            names = [b.name for b in self.all_blocks]
            if not (isinstance(finished, dict) and set(finished) < set(names)):
                raise CheckpointError(f"checkpoint names finished experiments {sorted(map(str, finished))} not in "
                                      f"{names}")
            self._build([b for b in self.all_blocks if b.name not in finished])
        check_run_state(data, self.cfg.runs, self.cfg.trials, self.env.base_env.max_steps, ACCUMULATORS)
        fresh = self.step_fn.start()  # shapes and dtypes the saved lanes must have
        saved = data["lanes"]
        for name in ("x", "t", "action", "phi"):
            like, got = getattr(fresh, name), saved.get(name) if isinstance(saved, dict) else None
            if not (isinstance(got, torch.Tensor) and got.shape == like.shape and got.dtype == like.dtype):
                raise CheckpointError(f"checkpoint's lanes.{name} is not {like.dtype} of shape {tuple(like.shape)}")
        # every value against what this experiment can produce (before anything is loaded)
        check_run_meaning(data, agent=self.agent, env=self.env.base_env, blocks=self.all_blocks,
                          tolerance=self.step_fn.transition.constraint.tolerance)
        self.finished = {k: TrialRecords.from_dict({f: v.to(self.device) for f, v in r.items()})
                         for k, r in finished.items()}
        try:
            for k, net in self.agent.networks.items():
                net.load_state_dict(data["networks"][k])
            self.generator.set_state(data["generator"])
        except (RuntimeError, KeyError, TypeError, ValueError) as err:
            raise CheckpointError(f"checkpoint does not fit this experiment ({str(err).splitlines()[0]})") from None
        acc = torch.stack([data["acc"][k].to(self.device, torch.float64) for k in ACCUMULATORS], -1)
        self.lanes = LaneState(*(saved[k].to(self.device) for k in ("x", "t", "action", "phi")),
                               data["trial"].to(self.device), acc)
        self.records = TrialRecords.from_dict({k: v.to(self.device) for k, v in data["records"].items()})
        self.env_steps = int(data["env_steps"])
        self.next_checkpoint = int(data["next_checkpoint"])
        self._trials_updated()


def train(cfg: ExperimentConfig, *, device: str | torch.device = "cpu", checkpoint: str | Path | None = None,
          resume: bool = False, progress: bool | Callable[[int, int], None] = True,
          max_env_steps: int | None = None, logger: Logger | None = None) -> TrainResult:
    """Train ``cfg.runs`` independent runs of ``cfg`` for ``cfg.trials`` trials each.

    Args:
        cfg: the experiment.
        device: where the env, networks and records live.
        checkpoint: file for periodic checkpoints (none if ``None``).
        resume: continue from ``checkpoint`` (it must exist and match ``cfg``).
        progress: show a tqdm bar (trials/s, ETA) on stderr, or a callback ``(done, total)``.
        max_env_steps: stop early after this many batched steps (for tests of resuming).
        logger: a TorchRL logger (``torchrl.record.loggers.CSVLogger``, ``TensorboardLogger``,
            ...): every finished trial's end-time, return, mean ``w``, steps, violations and
            corrections as ``run<i>/<field>`` scalars at step = the trial's number.

    Examples:
        >>> from safe_rl.training import ExperimentConfig, train
        >>> cfg = ExperimentConfig(algorithm="sarsa", runs=2, trials=2)
        >>> cfg.integrator.compile = False
        >>> result = train(cfg, progress=False)
        >>> result.records.end_time.shape
        torch.Size([2, 2])
    """
    return train_lanes([cfg], device=device, checkpoint=checkpoint, resume=resume, progress=progress,
                       max_env_steps=max_env_steps, logger=logger)[0]


def train_lanes(configs: Sequence[ExperimentConfig], *, device: str | torch.device = "cpu",
                checkpoint: str | Path | None = None, resume: bool = False,
                progress: bool | Callable[[int, int], None] = True, max_env_steps: int | None = None,
                logger: Logger | None = None,
                on_checkpoint: Callable[[Path], None] | None = None) -> list[TrainResult]:
    """Train several lane-compatible experiments as blocks of lanes of one env.

    Each experiment keeps its own seed and random stream, so its records equal those of
    :func:`train` on it alone (tested); they differ in wall time only. Which experiments are
    compatible: :func:`safe_rl.training.lane_groups.check_compatible`. Arguments as for
    :func:`train`; one checkpoint holds the whole group, and ``on_checkpoint(path)`` is called
    after each one is written (e.g. to copy it to storage other machines reach).

    Examples:
        >>> from safe_rl.training import ExperimentConfig, train_lanes
        >>> a = ExperimentConfig(name="a", algorithm="sarsa", runs=2, trials=2, seed=1)
        >>> b = ExperimentConfig(name="b", algorithm="sarsa", runs=1, trials=2, seed=2)
        >>> b.sarsa.values = [0.5, 1.0]
        >>> [r.records.end_time.shape[0] for r in train_lanes([a, b], progress=False)]
        [2, 1]
    """
    blocks = list(configs)
    for c in blocks:
        c.validate()
    start = time.perf_counter()
    run = _Run(blocks, device, logger=logger)
    cfg = run.cfg
    if resume:
        if checkpoint is None:
            raise ValueError("resume needs a checkpoint path")
        run.load(load_checkpoint(checkpoint, run.fingerprint))
        log.info("resumed %s at %d steps", cfg.name, run.env_steps)
    total = cfg.runs * cfg.trials
    bar = _progress(total, cfg.name) if progress is True else None
    callback = progress if callable(progress) else None
    done_before = resumed_from = run.trials_done()
    if bar is not None:
        bar.update(done_before)
    while not run.all_done:
        if max_env_steps is not None and run.env_steps >= max_env_steps:
            break
        run.trials_changed = False
        run.step()
        if not run.trials_changed:  # (a flag, so most steps pay for no device sync here)
            continue
        done_now = run.trials_done()
        run.drop_finished_blocks()
        if bar is not None:
            bar.update(done_now - done_before)
        if callback is not None:
            callback(done_now, total)
        done_before = done_now
        if checkpoint is not None and min(run.trial_counts) >= run.next_checkpoint:
            run.next_checkpoint += cfg.checkpoint_every
            save_checkpoint(checkpoint, run.state())
            if on_checkpoint is not None:
                on_checkpoint(Path(checkpoint))
    if bar is not None:
        bar.close()
    if checkpoint is not None:
        save_checkpoint(checkpoint, run.state())
        if on_checkpoint is not None:
            on_checkpoint(Path(checkpoint))
    seconds = time.perf_counter() - start
    if len(blocks) == 1:
        return [TrainResult(config=blocks[0], records=run.records, env_steps=run.env_steps,
                            lane_steps=int(run.records.steps.sum()), seconds=seconds, resumed_from=resumed_from)]
    results = []
    for block, records in run.block_results():
        # the batched steps this block needed alone: until its slowest lane finished
        env_steps = min(run.env_steps, int(records.steps.sum(1).max()))
        results.append(TrainResult(config=block, records=records, env_steps=env_steps,
                                   lane_steps=int(records.steps.sum()), seconds=seconds, resumed_from=resumed_from))
    return results


def _progress(total: int, name: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=name, unit="trial", dynamic_ncols=True, smoothing=0.05)
